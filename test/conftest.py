"""Shared test fixtures.

Every ROS test runs with localhost-only discovery and a domain id of its own,
so tests never see each other or anything off this machine. Set
WIMU_TEST_DOMAIN_BASE to move the block of ids (default 100..139).
"""
from __future__ import annotations

import itertools
import os
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / 'shared'
BROAD = SHARED / 'broad'

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')

_BASE = int(os.environ.get('WIMU_TEST_DOMAIN_BASE', '100'))
_IDS = itertools.cycle(range(_BASE, _BASE + 40))


def next_domain_id() -> int:
    return next(_IDS)


@pytest.fixture
def ros_env(monkeypatch):
    """Environment for ROS processes of one test: its own domain, localhost only.

    Also applied to this process (for in-process rclpy), and returned as a
    dict for subprocess.Popen(env=...).
    """
    domain = str(next_domain_id())
    monkeypatch.setenv('ROS_DOMAIN_ID', domain)
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env = dict(os.environ)
    env['PYTHONUNBUFFERED'] = '1'
    env['PYTHONPATH'] = str(REPO) + os.pathsep + env.get('PYTHONPATH', '')
    return env


@pytest.fixture
def python_exe() -> str:
    return sys.executable


@pytest.fixture
def broad_dir() -> Path:
    if not BROAD.is_dir() or not any(BROAD.glob('*.hdf5')):
        pytest.skip(f'BROAD data not found at {BROAD}')
    return BROAD


def stop_process(proc, timeout: float = 15.0) -> int:
    """SIGINT to a process started with start_new_session (its whole group), SIGKILL after
    ``timeout`` s; its exit status."""
    import signal
    import subprocess

    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
    try:
        return proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        return proc.wait()


def driver_output(proc, count: int = 20, timeout: float = 30.0):
    """The first ``count`` messages a driver process (source sim, started with
    start_new_session and stdout piped) publishes on /wimu/forearm/imu/data_raw, read
    over DDS; then the process is stopped with SIGINT. Returns (messages, its output)."""
    import signal

    import rclpy
    from sensor_msgs.msg import Imu

    rclpy.init()
    got = []
    try:
        node = rclpy.create_node('driver_check')
        node.create_subscription(Imu, '/wimu/forearm/imu/data_raw', got.append, 50)
        deadline = time.monotonic() + timeout
        while len(got) < count and time.monotonic() < deadline and proc.poll() is None:
            rclpy.spin_once(node, timeout_sec=0.1)
        node.destroy_node()
    finally:
        rclpy.shutdown()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
        out = proc.communicate(timeout=20)[0]
    return got, out


def wait_for(cond, timeout: float = 15.0, spin=None) -> bool:
    """Poll ``cond`` (calling ``spin`` first, e.g. an rclpy spin) until true or ``timeout`` s."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if spin:
            spin()
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def seen_by(node, remote: str, timeout: float = 30.0, alive=None) -> None:
    """Until the node ``remote`` (a fully qualified name, e.g. '/wimu_orientation') has
    matched every reader ``node`` created before this call, so that nothing it publishes
    from now on is missed: its get_parameters service answers a client made now. The
    reply's writer matches the client's reader after the older readers of ``node``, since
    discovery announces a participant's readers in order over one reliable channel.
    (``node``'s own publisher count only says that ``node`` has matched ``remote``.)
    Asked again when no reply comes: Fast DDS may drop a reply sent before the client's
    reply reader is matched."""
    import rclpy
    from rcl_interfaces.srv import GetParameters

    client = node.create_client(GetParameters, f'{remote}/get_parameters')
    end = time.monotonic() + timeout
    try:
        while time.monotonic() < end:
            assert alive is None or alive(), f'{remote} ended'
            if not client.service_is_ready():
                rclpy.spin_once(node, timeout_sec=0.05)
                continue
            future = client.call_async(GetParameters.Request(names=['use_sim_time']))
            ask_end = min(end, time.monotonic() + 3.0)
            while not future.done() and time.monotonic() < ask_end:
                rclpy.spin_once(node, timeout_sec=0.05)
            if future.done():
                return
            client.remove_pending_request(future)
        raise AssertionError(f'{remote} did not answer in {timeout} s')
    finally:
        node.destroy_client(client)


def wait_recording(rec, wanted) -> None:
    """Read a ``wimu record`` process's stderr until it says it records every topic of ``wanted``."""
    wanted = set(wanted)
    while wanted:
        line = rec.stderr.readline()
        assert line, 'recorder ended early'
        if line.startswith('recording /'):
            wanted.discard(line.split()[1])


def recorded_counts(rec_path: Path) -> dict[str, int]:
    """Messages per topic a running ``wimu record`` (sqlite3 storage) has committed so far.

    The recorder commits at least every FLUSH_PERIOD (0.5 s, bag/writer.py) while it
    records, so its progress can be read from outside; {} before the first commit."""
    import sqlite3

    dbs = sorted(Path(rec_path).glob('*.db3'))
    if not dbs:
        return {}
    try:
        conn = sqlite3.connect(f'file:{dbs[0]}?mode=ro', uri=True, timeout=5.0)
        try:
            rows = conn.execute('SELECT topics.name, COUNT(messages.id) FROM topics LEFT JOIN messages '
                                'ON messages.topic_id = topics.id GROUP BY topics.name').fetchall()
        finally:
            conn.close()
    except sqlite3.Error:  # no schema yet, or the writer holds its lock past the timeout
        return {}
    return {name: n for name, n in rows}


def wait_recorded(rec_path: Path, expect: dict[str, int] | None = None, quiet: float = 2.0,
                  timeout: float = 120.0, alive=None, periodic=('/diagnostics',)) -> dict[str, int]:
    """Wait until a running ``wimu record`` has all it will get: at least ``expect[topic]``
    messages on each topic given, then no new message for ``quiet`` s (so one message too
    many still arrives and fails the caller's exact count). Replaces a fixed sleep after
    the input ended: on a loaded machine the nodes may still work through a backlog of
    seconds. ``quiet`` is 4 flush periods of the recorder, so a commit is never missed;
    ``periodic`` topics (published on a timer) do not count against the quiet;
    ``alive()`` false stops the wait early (a process died). Returns the last counts."""
    expect = expect or {}

    def data(c):
        return {t: n for t, n in c.items() if t not in periodic}
    end = time.monotonic() + timeout
    counts = recorded_counts(rec_path)
    while time.monotonic() < end and not all(counts.get(t, 0) >= n for t, n in expect.items()):
        if alive is not None and not alive():
            return counts
        time.sleep(0.2)
        counts = recorded_counts(rec_path)
    last, since = data(counts), time.monotonic()
    while time.monotonic() < end and time.monotonic() - since < quiet:
        time.sleep(0.2)
        counts = recorded_counts(rec_path)
        if data(counts) != last:
            last, since = data(counts), time.monotonic()
    return counts


def play_subscribers(bag: Path, topics: str, record_args: tuple[str, ...], node_subscribers: int) -> int:
    """How many subscriptions each topic ``wimu play --topics TOPICS`` plays of ``bag`` gets:
    ``node_subscribers`` (the nodes reading it) and the recorder ``wimu record OUT RECORD_ARGS``
    when its topics (``--topics``, else the default ones) take in the played ones. A recorder
    taking in some of them only is refused (one count is awaited on every topic)."""
    from wimu_ros import cli
    from wimu_ros.bag.reader import DEFAULT_PATTERNS, BagReader, select_topics

    with BagReader(bag) as reader:
        played = reader.select([topics])
    recorded = cli.build_parser('record').parse_args(['record', 'out', *record_args]).topics or DEFAULT_PATTERNS
    taken = select_topics(played, recorded)
    if taken and taken != played:
        raise ValueError(f'the recorder ({list(recorded)}) takes only {taken} of the played {played}')
    return node_subscribers + bool(taken)


def play_through_nodes(bag: Path, rec_path: Path, nodes: list[list[str]], wanted: set[str], env: dict,
                       record_args: tuple[str, ...] = (), rate: float = 4.0, topics: str = '/wimu/*',
                       expect: dict[str, int] | None = None, node_subscribers: int = 1) -> None:
    """bag -> ``wimu play`` (the ``topics`` pattern, default /wimu/*) -> node processes (``python -m`` args each)
    -> ``wimu record`` into ``rec_path``. The recorder is subscribed to every topic of
    ``wanted`` before anything is played, and the play starts once each played topic is
    matched by ``node_subscribers`` subscriptions of the nodes and the recorder's when it
    records the played topics (``play_subscribers``; the recorder subscribes to them only
    once it sees them in the graph, after the nodes alone could have let the play go);
    after the play the recorder is stopped once it has ``expect`` (topic: at least that
    many) and then nothing new (``wait_recorded``); every process is stopped at the end."""
    import signal
    import subprocess

    least = play_subscribers(bag, topics, record_args, node_subscribers)

    def start(args):
        return subprocess.Popen([sys.executable, '-m', *args], env=env, cwd=str(REPO),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    procs = [start(n) for n in nodes]
    rec = start(['wimu_ros.cli', 'record', str(rec_path), *record_args])
    try:
        wait_recording(rec, wanted)
        play = subprocess.run([sys.executable, '-m', 'wimu_ros.cli', 'play', str(bag), '--rate', str(rate),
                               '--topics', topics, '--wait-for-subscribers', '120', '--min-subscribers', str(least)],
                              env=env, capture_output=True, text=True, timeout=300)
        assert play.returncode == 0 and 'short of' not in play.stderr, play.stderr
        wait_recorded(rec_path, expect, alive=lambda: rec.poll() is None)
        rec.send_signal(signal.SIGINT)
        rec.communicate(timeout=60)
    finally:
        for p in procs + [rec]:
            if p.poll() is None:
                p.terminate()
        for p in procs + [rec]:
            try:
                p.communicate(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.communicate()


def run_cli(argv: list[str]) -> tuple[int, str]:
    """``wimu ARGV`` in this process: (exit status, stderr)."""
    import contextlib
    import io

    from wimu_ros import cli
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = cli.main(argv)
        except SystemExit as exc:
            rc = exc.code if isinstance(exc.code, int) else 1
    return rc, err.getvalue()


@pytest.fixture(scope='module')
def rcl():
    """An rclpy context of its own (nodes made in this process, no ROS graph needed)."""
    import rclpy
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)


def pty_with_number(path: str, tries: int = 64):
    """A new pty (master fd, slave fd) at ``path`` (/dev/pts/N, just closed), as another
    program would get it: the kernel gives the lowest free number, so ptys are opened until
    one gets N (the others closed again). Skips when another process took N first."""
    import tty

    extras, found = [], None
    try:
        for _ in range(tries):
            master, slave = os.openpty()
            if os.ttyname(slave) == path:
                found = (master, slave)
                break
            extras.append((master, slave))
    finally:
        for fds in extras:
            for fd in fds:
                os.close(fd)
    if found is None:
        pytest.skip(f'{path} was taken by another process meanwhile')
    tty.setraw(found[1])
    os.set_blocking(found[0], False)
    return found
