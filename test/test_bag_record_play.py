"""`wimu record` and `wimu play` over DDS, between real processes (localhost, own domain)."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from wimu_ros.bag import writer as wr
from wimu_ros.bag.reader import BagReader

# Publishes JointState messages on the topics given as JSON {topic: count}, after
# each topic (or those in the JSON list argv[2]) has a subscriber; position[0] = message index. Waits for the
# subscriber's acks, prints "done". With count -1: publishes at 200 Hz forever.
PUBLISHER = textwrap.dedent('''
    import json, sys, time
    import rclpy, rclpy.duration
    from sensor_msgs.msg import JointState
    plan = json.loads(sys.argv[1])
    awaited = json.loads(sys.argv[2]) if len(sys.argv) > 2 else list(plan)
    pause = float(sys.argv[3]) if len(sys.argv) > 3 else 0.005  # s after every 50 messages
    rclpy.init()
    node = rclpy.create_node('test_publisher')
    pubs = {t: node.create_publisher(JointState, t, 1000) for t in plan}
    end = time.monotonic() + 30
    while any(pubs[t].get_subscription_count() == 0 for t in awaited) and time.monotonic() < end:
        time.sleep(0.05)
    k = 0
    while True:
        live = [t for t, n in plan.items() if n < 0 or k < n]
        if not live:
            break
        for t in live:
            m = JointState()
            m.header.stamp.sec = k
            m.name = ['j']
            m.position = [float(k)]
            pubs[t].publish(m)
        k += 1
        if k % 50 == 0 or any(n < 0 for n in plan.values()):
            time.sleep(pause)
    for p in pubs.values():
        p.wait_for_all_acked(rclpy.duration.Duration(seconds=10))
    print('done', flush=True)
''')

# Subscribes to the topics in argv[1] (JSON list) until argv[2] messages in all
# arrived (or 120 s: a loaded machine may take tens of seconds to start the player and
# match it); prints JSON {topic: [[recv_monotonic, position0, stamp_sec], ...]}.
SUBSCRIBER = textwrap.dedent('''
    import json, sys, time
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from rosgraph_msgs.msg import Clock
    topics, want = json.loads(sys.argv[1]), int(sys.argv[2])
    rclpy.init()
    node = rclpy.create_node('test_subscriber')
    got = {t: [] for t in topics}
    def cb(topic):
        def f(m):
            if topic == '/clock':
                got[topic].append([time.monotonic(), m.clock.sec * 1e9 + m.clock.nanosec, 0])
            else:
                got[topic].append([time.monotonic(), m.position[0], m.header.stamp.sec])
        return f
    subs = [node.create_subscription(Clock if t == '/clock' else JointState, t, cb(t),
                                     QoSProfile(depth=1000)) for t in topics]
    print('ready', flush=True)
    end = time.monotonic() + 120
    while sum(len(v) for t, v in got.items() if t != '/clock') < want and time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    print(json.dumps(got), flush=True)
''')


def wimu(args: list[str], env: dict) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, '-m', 'wimu_ros.cli', *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_line(proc: subprocess.Popen, stream: str, text: str, timeout: float = 30) -> None:
    """Read lines from the process's stream until one contains ``text``."""
    end = time.monotonic() + timeout
    pipe = getattr(proc, stream)
    while time.monotonic() < end:
        line = pipe.readline()
        if not line:
            raise AssertionError(f'process ended before printing {text!r}')
        if text in line:
            return
    raise AssertionError(f'no {text!r} within {timeout} s')


def parse_counts(stdout: str) -> dict[str, int]:
    rows = [line.rsplit(None, 1) for line in stdout.strip().splitlines()]
    return {k.strip(): int(v) for k, v in rows}


def test_record_exact_counts(tmp_path, ros_env):
    out = tmp_path / 'rec.bag'
    rec = wimu(['record', str(out)], ros_env)
    wait_line(rec, 'stderr', 'recording to')
    # the publisher starts after the recorder: its topics are found by the periodic refresh
    plan = {'/wimu/upper_arm/imu/rpy_test': 600, '/arm/joint_states': 450,
            '/reference/joint_states': 300, '/not_recorded': 100}
    expected = {t: n for t, n in plan.items() if t != '/not_recorded'}
    pub = subprocess.run([sys.executable, '-c', PUBLISHER, json.dumps(plan), json.dumps(list(expected))],
                         env=ros_env,
                         capture_output=True, text=True, timeout=60)
    assert pub.stdout.strip() == 'done', pub.stderr
    rec.send_signal(signal.SIGINT)
    stdout, stderr = rec.communicate(timeout=30)
    assert rec.returncode == 0, stderr
    assert parse_counts(stdout) == {**expected, 'total': 1350}
    with BagReader(out) as bag:
        assert {t: i.count for t, i in bag.topics.items()} == expected
        for topic, n in expected.items():
            pos = [m.position[0] for _, _, _, m in bag.messages([topic])]
            assert pos == [float(k) for k in range(n)], topic


def test_sigterm_mid_run_leaves_readable_bag(tmp_path, ros_env):
    out = tmp_path / 'term.bag'
    rec = wimu(['record', str(out), '--topics', '/arm/joint_states', '--storage', 'mcap'], ros_env)
    wait_line(rec, 'stderr', 'recording to')
    pub = subprocess.Popen([sys.executable, '-c', PUBLISHER, json.dumps({'/arm/joint_states': -1})],
                           env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_line(rec, 'stderr', 'recording /arm/joint_states')
        time.sleep(1.5)
        rec.send_signal(signal.SIGTERM)
        stdout, stderr = rec.communicate(timeout=30)
    finally:
        pub.kill()
        pub.communicate()
    assert rec.returncode == 0, stderr
    counts = parse_counts(stdout)
    n = counts['/arm/joint_states']
    assert n > 10
    with BagReader(out) as bag:
        assert bag.topics['/arm/joint_states'].count == n
        pos = [m.position[0] for _, _, _, m in bag.messages()]
    # what was recorded is a contiguous run of the publisher's sequence from its start
    assert pos == [float(k) for k in range(n)]


def make_play_bag(path: Path) -> list[int]:
    """/a: 21 messages 50 ms apart; /b: 6 messages 200 ms apart; returns /a's times."""
    t0 = 5_000_000_000
    times_a = [t0 + k * 50_000_000 for k in range(21)]
    with wr.BagWriter(path) as bag:
        for k, t in enumerate(times_a):
            bag.write('/a', wr.JOINT_STATE, t, wr.joint_state_msg(t, ['j'], [k]))
        for k in range(6):
            t = t0 + k * 200_000_000
            bag.write('/b', wr.JOINT_STATE, t, wr.joint_state_msg(t, ['j'], [100 + k]))
    return times_a


def run_player_with_subscriber(env, topics, want, play_args, wait=20):
    sub = subprocess.Popen([sys.executable, '-c', SUBSCRIBER, json.dumps(topics), str(want)],
                           env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_line(sub, 'stdout', 'ready')
    play = wimu(['play', *play_args, '--wait-for-subscribers', str(wait)], env)
    out, err = sub.communicate(timeout=180)
    return play, json.loads(out.strip().splitlines()[-1])


def test_play_delivers_everything_with_bag_timing(tmp_path, ros_env):
    bag = tmp_path / 'p.bag'
    times_a = make_play_bag(bag)
    play, got = run_player_with_subscriber(ros_env, ['/a', '/b', '/clock'], 27,
                                           [str(bag), '--rate', '2', '--clock'])
    stdout, stderr = play.communicate(timeout=30)
    assert play.returncode == 0, stderr
    assert parse_counts(stdout) == {'/a': 21, '/b': 6, 'total': 27}
    assert [p for _, p, _ in got['/a']] == list(range(21))
    assert [p for _, p, _ in got['/b']] == [100 + k for k in range(6)]
    # header stamps are the stored bytes, untouched
    assert [s for _, _, s in got['/a']] == [t // 1_000_000_000 for t in times_a]
    # at --rate 2 the 1 s of bag takes at least 0.5 s: the player waits between messages
    recv = np.array([r for r, _, _ in got['/a']])
    assert recv[-1] - recv[0] >= 0.45
    # /clock runs with the bag time; the subscriber stops at the last /a message, and
    # DDS does not order /clock against /a, so the very last tick may come after it
    clock = [c for _, c, _ in got['/clock']]
    assert clock == sorted(clock) and clock[-1] >= times_a[-2]
    assert set(times_a[:-1]) <= set(int(c) for c in clock)


def test_play_topic_filter_offset_and_loop(tmp_path, ros_env):
    bag = tmp_path / 'p.bag'
    make_play_bag(bag)
    # /a only, from 0.5 s in: messages 10..20; looped, so the subscriber sees them again
    play, got = run_player_with_subscriber(ros_env, ['/a', '/b'], 22,
                                           [str(bag), '--topics', '/a', '--start-offset', '0.5',
                                            '--rate', '4', '--loop'])
    play.send_signal(signal.SIGTERM)
    stdout, stderr = play.communicate(timeout=30)
    assert play.returncode == 0, stderr
    assert got['/b'] == []
    pos = [p for _, p, _ in got['/a']]
    assert pos[:22] == list(range(10, 21)) * 2
    counts = parse_counts(stdout)
    assert set(counts) == {'/a', 'total'} and counts['/a'] >= 22


def test_play_waits_for_min_subscribers_a_late_recorder_included(tmp_path, ros_env):
    """A subscriber made before the play, and a `wimu record` that subscribes only once it
    sees the player's topics in the graph: with --min-subscribers 2 the play starts when
    both are matched on each topic, so the recorder, too, gets every message from the
    first (with one subscriber awaited the play could start before the recorder is there)."""
    from conftest import wait_recorded
    bag = tmp_path / 'p.bag'
    make_play_bag(bag)
    out = tmp_path / 'rec.bag'
    rec = wimu(['record', str(out), '--topics', '/a', '/b'], ros_env)
    try:
        wait_line(rec, 'stderr', 'recording to')
        play, got = run_player_with_subscriber(ros_env, ['/a', '/b'], 27, [str(bag), '--min-subscribers', '2'],
                                               wait=60)
        stdout, stderr = play.communicate(timeout=60)
        assert play.returncode == 0, stderr
        assert 'short of' not in stderr, stderr
        assert parse_counts(stdout) == {'/a': 21, '/b': 6, 'total': 27}
        assert [p for _, p, _ in got['/a']] == list(range(21))
        assert [p for _, p, _ in got['/b']] == [100 + k for k in range(6)]
        assert wait_recorded(out, {'/a': 21, '/b': 6}, alive=lambda: rec.poll() is None) == {'/a': 21, '/b': 6}
        rec.send_signal(signal.SIGINT)
        rec.communicate(timeout=30)
    finally:
        if rec.poll() is None:
            rec.kill()
            rec.communicate()
    assert rec.returncode == 0
    with BagReader(out) as b:
        assert [m.position[0] for _, _, _, m in b.messages(['/a'])] == list(range(21))
        assert [m.position[0] for _, _, _, m in b.messages(['/b'])] == [100 + k for k in range(6)]


def test_play_names_the_topics_short_of_min_subscribers_at_the_timeout(tmp_path, ros_env):
    """Two subscriptions awaited, one there: after --wait-for-subscribers the play starts
    anyway (exit 0, as at the timeout of one awaited subscriber) with one line naming each
    topic short of them and its count, also with --quiet. The wait is 8 s, not less: a
    participant that misses the other's first announcements finds it at Fast DDS's next
    periodic one, 3 s later (one suite run saw 0 of 2 after a 3 s wait, at load 0.4)."""
    bag = tmp_path / 'p.bag'
    make_play_bag(bag)
    play, got = run_player_with_subscriber(ros_env, ['/a', '/b'], 27, [str(bag), '--min-subscribers', '2',
                                                                       '--quiet'], wait=8)
    stdout, stderr = play.communicate(timeout=60)
    assert play.returncode == 0, stderr
    assert stderr.splitlines() == ['wimu play: 2 topic(s) short of 2 subscriber(s) after 8 s, starting anyway: '
                                   '/a (1 of 2), /b (1 of 2)'], stderr
    assert parse_counts(stdout) == {'/a': 21, '/b': 6, 'total': 27}
    assert [p for _, p, _ in got['/a']] == list(range(21))
    # a count to wait for needs the time to wait: refused in one line, exit 2
    proc = subprocess.run([sys.executable, '-m', 'wimu_ros.cli', 'play', str(bag), '--min-subscribers', '2'],
                          env=ros_env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and proc.stderr.strip().splitlines() == [
        'wimu play: error: argument --min-subscribers: needs --wait-for-subscribers S (how long to wait for them)']
    proc = subprocess.run([sys.executable, '-m', 'wimu_ros.cli', 'play', str(bag), '--min-subscribers', '0',
                           '--wait-for-subscribers', '1'], env=ros_env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "argument --min-subscribers: '0' is not allowed" in proc.stderr, proc.stderr


def test_play_rejects_bad_input(tmp_path, ros_env):
    proc = subprocess.run([sys.executable, '-m', 'wimu_ros.cli', 'play', str(tmp_path / 'none.bag')],
                          env=ros_env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1 and 'none.bag' in proc.stderr
    bag = tmp_path / 'p.bag'
    make_play_bag(bag)
    proc = subprocess.run([sys.executable, '-m', 'wimu_ros.cli', 'play', str(bag), '--topics', '/zz'],
                          env=ros_env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1 and 'no playable topic' in proc.stderr and '/zz' in proc.stderr


SLOW_WRITE_S = 0.002
"""Per message: a disk this slow (500 messages/s) is what a busy machine's fsyncs can give."""


def test_a_slow_disk_loses_nothing(tmp_path, ros_env, monkeypatch):
    """3000 messages (3 x the subscription depth) at about 1000 a second (3x the fastest
    lab, 32 x 100 Hz, is 3200) into a recorder whose bag takes 2 ms per message (500 a
    second): every one is in the bag, in order, once the recorder is stopped.

    The burst is over (all acknowledged by the recorder's middleware) long before the bag has
    it: taking messages must not wait for the disk (else the depth-1000 queue overflows and
    drops silently), and stopping must write everything already taken or received (else a
    backlog is cut off at stop).
    """
    import threading

    from wimu_ros.bag import recorder as rec_mod

    real_raw, real_many = wr.BagWriter.write_raw, wr.BagWriter.write_many

    def slow_raw(self, *a, **k):
        time.sleep(SLOW_WRITE_S)
        return real_raw(self, *a, **k)

    def slow_many(self, items):
        time.sleep(SLOW_WRITE_S * len(items))
        return real_many(self, items)

    monkeypatch.setattr(wr.BagWriter, 'write_raw', slow_raw)
    monkeypatch.setattr(wr.BagWriter, 'write_many', slow_many)
    out, n = tmp_path / 'slow.bag', 3000
    stop, ready, result = threading.Event(), threading.Event(), {}

    def run() -> None:
        try:
            result['counts'] = rec_mod.record(str(out), ['/arm/joint_states'], stop=stop,
                                              on_ready=ready.set)
        except BaseException as exc:  # reported by the test thread
            result['error'] = exc
            ready.set()

    thread = threading.Thread(target=run)
    thread.start()
    try:
        assert ready.wait(60), 'recorder did not start'
        # paced (not the 10 kHz burst of the other tests): a writer per message would fall 1500
        # behind in the 3 s and drop 500, while taking keeps up unless starved for a second
        pub = subprocess.run([sys.executable, '-c', PUBLISHER, json.dumps({'/arm/joint_states': n}),
                              json.dumps(['/arm/joint_states']), '0.05'],
                             env=ros_env, capture_output=True, text=True, timeout=120)
        assert pub.stdout.strip() == 'done', pub.stderr
    finally:
        stop.set()
        thread.join(120)
    assert not thread.is_alive()
    assert 'error' not in result, result.get('error')
    assert result['counts'] == {'/arm/joint_states': n}
    with BagReader(out) as bag:
        pos = [m.position[0] for _, _, _, m in bag.messages()]
    assert pos == [float(k) for k in range(n)]
