"""Crash-safe recording: writers killed with SIGKILL, `wimu reindex`, and what survives.

Real processes over real DDS: `wimu play` publishes a simulated session, `wimu record`
records it and is killed outright; after `wimu reindex` every topic must hold exactly the
first n messages of the session (byte for byte: nothing lost or changed in between), and
the last of them must have been received less than 1 s before the kill.
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from wimu_ros.bag import repair
from wimu_ros.bag.reader import BagReader
from wimu_ros.bag.writer import FLUSH_PERIOD

REPO = Path(__file__).resolve().parent.parent


def wimu(*args: str, env: dict | None = None, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'wimu_ros.cli', *args], env=env, text=True,
                          capture_output=True, timeout=120, **kw)


def recorded(bag: Path, probe: Path) -> dict[str, int]:
    """Messages per topic that a bag being written holds on disk now (a copy of it, reindexed
    as after a crash; {} while it holds none that can be read)."""
    shutil.rmtree(probe, ignore_errors=True)
    try:
        shutil.copytree(bag, probe, ignore=shutil.ignore_patterns('metadata.yaml'))
        return repair.reindex(probe)['counts']
    except Exception:  # noqa: BLE001 (a file caught mid-write: not readable yet)
        return {}


def wait_recorded(bag: Path, probe: Path, least: int, proc, timeout: float = 120.0) -> None:
    """Until every topic of the bag holds at least ``least`` messages on disk (``proc``, the
    writer, must stay alive meanwhile): a loaded machine starts and discovers slowly."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else proc.returncode
        counts = recorded(bag, probe)
        if counts and min(counts.values()) >= least:
            return
        time.sleep(0.2)  # polling the files, not waiting for anything to happen
    raise AssertionError(f'{bag}: {recorded(bag, probe)} messages after {timeout:g} s (wanted {least} per topic)')


def messages(bag: Path) -> dict[str, list[tuple[int, bytes]]]:
    out: dict[str, list[tuple[int, bytes]]] = {}
    with BagReader(bag) as r:
        for topic, _, t, raw in r.raw_messages():
            out.setdefault(topic, []).append((t, bytes(raw)))
    return out


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_sigkill_mid_recording_keeps_all_but_the_last_second(tmp_path, ros_env, storage):
    src, rec = tmp_path / 'session', tmp_path / 'rec'
    assert wimu('simulate', str(src), '--duration', '30', '--no-raw').returncode == 0
    split = ['--max-duration', '3'] if storage == 'mcap' else []   # MCAP: in files of 3 s
    recorder = subprocess.Popen([sys.executable, '-m', 'wimu_ros.cli', 'record', str(rec),
                                 '--storage', storage, *split], env=ros_env, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
    player = None
    try:
        # the player waits for the recorder's subscriptions; it is killed once 5 s of the
        # 20 Hz session (100 messages a topic) are on disk, however long start-up took
        player = subprocess.Popen([sys.executable, '-m', 'wimu_ros.cli', 'play', str(src),
                                   '--wait-for-subscribers', '60', '--min-subscribers', '1', '--quiet'],
                                  env=ros_env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wait_recorded(rec, tmp_path / 'probe', 100, recorder)
        recorder.send_signal(signal.SIGKILL)
        killed_ns = time.time_ns()
        recorder.wait(10)
    finally:
        for p in (recorder, player):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(10)
    assert not (rec / 'metadata.yaml').exists()
    refused = wimu('evaluate', str(rec))
    assert refused.returncode == 1 and f'run `wimu reindex {rec}`' in refused.stderr
    fixed = wimu('reindex', str(rec))
    assert fixed.returncode == 0, fixed.stderr
    got, want = messages(rec), messages(src)
    assert set(got) == set(want)
    for topic, msgs in got.items():
        n = len(msgs)
        assert n >= 60, (topic, n)  # 3 s or more of the 20 Hz session were recorded
        # exactly the session's first n messages: none missing at the start or in between
        assert [m[1] for m in msgs] == [m[1] for m in want[topic][:n]], topic
        lost_s = (killed_ns - msgs[-1][0]) / 1e9
        assert 0 <= lost_s < 1.0, (topic, lost_s)
    assert f'{sum(len(m) for m in got.values())}' in fixed.stdout
    if split:   # a file per 3 s of messages
        stamps = [t for msgs in got.values() for t, _ in msgs]
        span_s = (max(stamps) - min(stamps)) / 1e9
        assert len(list(rec.glob('rec_*.mcap'))) >= max(2, int(span_s // 3)), span_s


WRITER = '''
import os, signal, sys, time
from wimu_ros.bag.split import SplitBagWriter
from wimu_ros.bag.writer import BagWriter, JOINT_STATE, joint_state_msg
if len(sys.argv) > 5:
    w = SplitBagWriter(sys.argv[1], sys.argv[2], float(sys.argv[5]), None, float(sys.argv[3]))
else:
    w = BagWriter(sys.argv[1], sys.argv[2], float(sys.argv[3]))
for i in range(10 ** 6):
    w.write('/arm/joint_states', JOINT_STATE, time.time_ns(), joint_state_msg(i, ['a'], [float(i)]))
    time.sleep(0.002)
    if i == int(sys.argv[4]):
        print(time.time_ns(), flush=True)
        os.kill(os.getpid(), signal.SIGKILL)
'''


@pytest.mark.parametrize('storage, split', [('sqlite3', None), ('mcap', None), ('sqlite3', '0.7'),
                                            ('mcap', '0.7')])
def test_killed_writer_loses_at_most_its_flush_period(tmp_path, storage, split):
    bag = tmp_path / 'b'
    proc = subprocess.run([sys.executable, '-c', WRITER, str(bag), storage, str(FLUSH_PERIOD), '1500',
                           *([split] if split else [])],
                          capture_output=True, text=True, timeout=60, cwd=REPO)
    assert proc.returncode == -signal.SIGKILL
    killed_ns = int(proc.stdout.split()[0])
    summary = repair.reindex(bag)
    msgs = messages(bag)['/arm/joint_states']
    assert summary['counts'] == {'/arm/joint_states': len(msgs)}
    assert 100 < len(msgs) <= 1501
    with BagReader(bag) as r:
        values = [m.position[0] for _, _, _, m in r.messages()]
    assert values == [float(i) for i in range(len(msgs))]  # a prefix, in order
    assert (killed_ns - msgs[-1][0]) / 1e9 < 1.0
    if split:   # finished files and the one the writer had open
        assert len(summary['files']) >= 3 and not [p for p in bag.iterdir() if p.is_dir()]


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_split_by_duration_and_size(tmp_path, storage):
    from wimu_ros.bag.split import SplitBagWriter
    from wimu_ros.bag.writer import JOINT_STATE, joint_state_msg

    t0 = 1_700_000_000_000_000_000
    with SplitBagWriter(tmp_path / 'd', storage, max_duration=1.0) as w:
        for i in range(500):   # 5 s of message time, 10 ms apart
            w.write('/arm/joint_states', JOINT_STATE, t0 + i * 10_000_000,
                    joint_state_msg(i, ['a'], [float(i)]))
    files = sorted(p.name for p in (tmp_path / 'd').iterdir())
    suffix = '.db3' if storage == 'sqlite3' else '.mcap'
    assert files == [f'd_{k}{suffix}' for k in range(5)] + ['metadata.yaml']
    with BagReader(tmp_path / 'd') as r:
        assert [m.position[0] for _, _, _, m in r.messages()] == [float(i) for i in range(500)]
        assert r.start_time == t0 and r.end_time == t0 + 499 * 10_000_000
    with SplitBagWriter(tmp_path / 's', storage, max_size=8192, flush_period=0.0) as w:
        for i in range(300):
            w.write('/arm/joint_states', JOINT_STATE, t0 + i, joint_state_msg(i, ['a'], [float(i)]))
    parts = list((tmp_path / 's').glob(f'*{suffix}'))
    assert len(parts) >= 3
    with BagReader(tmp_path / 's') as r:
        assert r.message_count == 300 and sum(1 for _ in r.messages()) == 300


def test_driver_raw_bag_survives_sigkill(tmp_path, ros_env):
    bag = tmp_path / 'raw'
    proc = subprocess.Popen([sys.executable, '-m', 'wimu_ros.nodes.driver', '--ros-args',
                             '-p', 'source:=sim', '-p', f'raw_bag:={bag}'], env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_recorded(bag, tmp_path / 'probe', 4 * 20 * 2, proc)  # 4 s of 2 sensors at 20 Hz
        proc.send_signal(signal.SIGKILL)
        killed_ns = time.time_ns()
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert wimu('reindex', str(bag)).returncode == 0
    with BagReader(bag) as r:
        pkts = [(t, m.node_id, m.packet_number) for _, _, t, m in r.messages()]
    assert len(pkts) >= 2 * 20 * 2  # 2 sensors, 20 Hz, some seconds
    for node in (1, 2):
        numbers = [p[2] for p in pkts if p[1] == node]
        assert numbers == list(range(numbers[0], numbers[0] + len(numbers))), node  # no gap
    assert (killed_ns - pkts[-1][0]) / 1e9 < 1.0


def test_reindex_refuses_what_is_not_a_crashed_bag(tmp_path):
    (tmp_path / 'empty').mkdir()
    with pytest.raises(repair.RepairError, match='not a bag'):
        repair.reindex(tmp_path / 'empty')
    with pytest.raises(repair.RepairError, match='no such bag'):
        repair.reindex(tmp_path / 'none')
    (tmp_path / 'junk').mkdir()
    (tmp_path / 'junk' / 'junk.mcap').write_bytes(os.urandom(300))
    with pytest.raises(repair.RepairError, match='not an MCAP file'):
        repair.reindex(tmp_path / 'junk')
    (tmp_path / 'db').mkdir()
    (tmp_path / 'db' / 'db.db3').write_bytes(os.urandom(5000))
    with pytest.raises(repair.RepairError, match='db.db3: not a readable sqlite3 bag'):
        repair.reindex(tmp_path / 'db')
