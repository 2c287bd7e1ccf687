"""Memory does not grow with the bag: `wimu process`, `wimu simulate`, and how it is measured.

Python heap peaks (tracemalloc) on a short and a 4x longer recording must be
equal within a margin far below what keeping anything per message would add;
the benchmark's peak RSS must be the measured child's own, not its parent's.
"""
from __future__ import annotations

import io
import os
import subprocess
import sys
import tracemalloc
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from wimu_ros.bag import writer as wr
from wimu_ros.bag.processor import ProcessOptions, Progress, process
from wimu_ros.bag.reader import BagReader
from wimu_ros.bag.simulated import REFERENCE_TOPIC, session_chunks, write_session
from wimu_ros.bag.typestore import WIMU_PACKET, has_type
from wimu_ros.core.simulate import sample_times, simulate_session

REPO = Path(__file__).resolve().parent.parent
RATE = 20.0
SHORT_S, LONG_S = 30.0, 120.0
MARGIN = 0.5 * 2**20
"""Allowed heap-peak difference, bytes: the long runs handle ~20000 messages more, so
keeping even one small int per message (~36 B) would exceed it."""


def traced_peak(fn: Callable[[], object]) -> int:
    """Peak traced Python allocation (bytes) while ``fn`` runs."""
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def short_and_long(bags: dict[float, Path], tmp_path: Path, opts: ProcessOptions) -> tuple[int, int, dict]:
    """Heap peaks of ``process`` on the short and the long bag (after a warm-up run: first-use
    caches such as the type store and scipy's modules), and the two reports."""
    quiet = Progress(1, io.StringIO())
    process(bags[SHORT_S], tmp_path / 'warm', opts, quiet)
    reports: dict = {}

    def run(seconds: float) -> int:
        return traced_peak(lambda: reports.__setitem__(
            seconds, process(bags[seconds], tmp_path / f'out_{seconds:g}', opts, quiet)))

    return run(SHORT_S), run(LONG_S), reports


def short_and_long_bags(folder: Path, gyro: bool) -> dict[float, Path]:
    """The short and the long 2-sensor session bag (with or without gyroscope)."""
    out = {}
    for seconds in (SHORT_S, LONG_S):
        out[seconds] = folder / f'free_{seconds:g}s'
        write_session(out[seconds], simulate_session('free', seconds, RATE, 2, gyro=gyro, seed=4))
    return out


@pytest.fixture(scope='module')
def bags(tmp_path_factory) -> dict[float, Path]:
    return short_and_long_bags(tmp_path_factory.mktemp('memory'), gyro=False)


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_process_heap_peak_is_flat_in_the_bag_length(bags, tmp_path, storage):
    short, long, reports = short_and_long(bags, tmp_path, ProcessOptions(chunk=100, storage=storage))
    samples = int(LONG_S * RATE)
    assert reports[LONG_S].pairs == {'upper_arm': samples, 'forearm': samples}
    assert reports[LONG_S].counts['/arm/joint_states'] == samples
    assert reports[LONG_S].read == 4 * reports[SHORT_S].read
    assert abs(long - short) < MARGIN, (short, long)


@pytest.fixture(scope='module')
def gyro_bags(tmp_path_factory) -> dict[float, Path]:
    return short_and_long_bags(tmp_path_factory.mktemp('memory_gyro'), gyro=True)


@pytest.mark.parametrize('extra', [
    {'method': 'fused'},
    # the elbow with its axes estimated from the data (no axes given): the axis estimate's
    # samples, the window estimates, the constraint's queues and diagnostics
    {'method': 'fused', 'constraints': ['/wimu/upper_arm:/wimu/forearm:elbow']},
    {'method': 'fused', 'constraints': ['/wimu/upper_arm:/wimu/forearm:elbow:0,1,0:1,0,0']}],
    ids=['fused', 'elbow_estimated_axes', 'elbow_given_axes'])
def test_process_heap_peak_is_flat_fused_and_constraint(gyro_bags, tmp_path, extra):
    """As the default run's: the heap peak of a 4x longer bag within MARGIN of the short one's."""
    short, long, reports = short_and_long(gyro_bags, tmp_path, ProcessOptions(chunk=100, **extra))
    samples = int(LONG_S * RATE)
    assert reports[LONG_S].pairs == {'upper_arm': samples, 'forearm': samples}
    assert reports[LONG_S].counts['/arm/joint_states'] == samples
    if extra.get('constraints', [''])[0].endswith(':1,0,0'):  # the joint's /diagnostics, all along
        assert reports[LONG_S].counts['/diagnostics'] > reports[SHORT_S].counts['/diagnostics'] > 0
    # and within 15 % of it (peaks of 0.4-1.2 MiB at chunk=100, the long ones 0-8 % above the
    # short ones, measured): 32 bytes kept per sample (a float64 quaternion) add 112 KiB, 20 %
    assert abs(long - short) < MARGIN and long < 1.15 * short, (short, long)


def test_session_chunks_continue_one_session():
    chunks = list(session_chunks('free', 5.0, RATE, chunk_seconds=2.0, seed=3))
    full = simulate_session('free', 5.0, RATE, seed=3)
    assert [len(c.t) for c in chunks] == [40, 40, 20]
    t = np.concatenate([c.t for c in chunks])
    np.testing.assert_allclose(t, sample_times(5.0, RATE), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.concatenate([c.angles for c in chunks]), full.angles,
                               rtol=0, atol=1e-12)
    for nid in (1, 2):
        numbers = np.concatenate([c.raw[nid].packet_number for c in chunks])
        assert numbers.tolist() == list(range(100))
    # the first chunk is the start of the whole session; a short session is one chunk
    first = simulate_session('free', 2.0, RATE, seed=3)
    assert [w.data for w in chunks[0].wire] == [w.data for w in first.wire]
    (only,) = session_chunks('free', 2.0, RATE, chunk_seconds=2.0, seed=3)
    assert [w.data for w in only.wire] == [w.data for w in first.wire]
    # later chunks draw their own noise
    assert [w.data for w in chunks[1].wire] != [w.data for w in full.wire[80:160]]
    with pytest.raises(ValueError, match='holds no sample'):
        next(session_chunks('free', 5.0, RATE, chunk_seconds=0.01))


def test_chunked_bag_is_one_recording(tmp_path):
    t0 = 1_700_000_000.0
    counts = write_session(tmp_path / 'chunked', session_chunks('free', 5.0, RATE, chunk_seconds=2.0,
                                                                 seed=3), t0)
    for name in ('upper_arm', 'forearm'):
        assert counts[f'/wimu/{name}/imu/data_raw'] == 100
        assert counts[f'/wimu/{name}/imu/mag'] == 100
    assert counts[REFERENCE_TOPIC] == 100
    if has_type(WIMU_PACKET):
        assert counts[wr.RAW_TOPIC] == 200
    expected = [wr.seconds_to_ns(t0 + k / RATE) for k in range(100)]
    truth = simulate_session('free', 5.0, RATE, seed=3).angles
    with BagReader(tmp_path / 'chunked') as bag:
        ref = list(bag.messages([REFERENCE_TOPIC]))
        imu = [m for _, _, _, m in bag.messages(['/wimu/forearm/imu/data_raw'])]
    assert [wr.stamp_ns(m.header) for _, _, _, m in ref] == expected
    assert [t for _, _, t, _ in ref] == expected
    np.testing.assert_allclose([m.position for _, _, _, m in ref], truth, rtol=0, atol=1e-12)
    assert [wr.stamp_ns(m.header) for m in imu] == expected
    with pytest.raises(ValueError, match='no session'):
        write_session(tmp_path / 'empty', iter(()))


def test_simulate_heap_peak_is_flat_in_the_duration(tmp_path):
    def write(seconds: float, name: str) -> None:
        write_session(tmp_path / name, session_chunks('free', seconds, RATE, chunk_seconds=5.0))

    write(5.0, 'warm')
    short = traced_peak(lambda: write(20.0, 'short'))
    long = traced_peak(lambda: write(80.0, 'long'))
    assert abs(long - short) < MARGIN, (short, long)


def test_benchmark_peak_rss_is_the_childs_own():
    sys.path.insert(0, str(REPO / 'benchmarks'))
    try:
        import memory
    finally:
        sys.path.remove(str(REPO / 'benchmarks'))
    ballast = np.ones(150 * 2**20 // 8)  # this process: at least 150 MiB resident
    child = [sys.executable, '-c',
             'import sys; b = bytearray(60 * 2**20); b[::4096] = b"x" * len(b[::4096]); '
             'sys.stderr.write("done"); sys.exit(3)']
    res = memory.measured_run(child)
    assert ballast.sum() == ballast.size
    assert res['returncode'] == 3 and res['stderr'] == 'done'
    assert 60 * 1024 <= res['peak_rss_kib'] < 100 * 1024, res
    # a direct child of this process reports (at least) this process's size instead
    p = subprocess.Popen(child, stderr=subprocess.DEVNULL)
    assert os.wait4(p.pid, 0)[2].ru_maxrss >= 150 * 1024
