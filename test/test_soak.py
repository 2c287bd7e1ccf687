"""wimu soak: the pure checks (RSS trend, summary parsing, count bookkeeping) and a 2-minute run."""
from __future__ import annotations

import itertools
import re
import subprocess
import sys
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wimu_ros.commands import soak
from wimu_ros.commands.soak import packet_number, wire_ticks
from wimu_ros.core import simulate
from wimu_ros.core.driver_core import DriverCore
from wimu_ros.core.settings import DriverSettings
from wimu_ros.core.layout import PacketDecoder
from wimu_ros.links.prefetch import prefetched
from wimu_ros.core.soak_check import (WrittenFrames, compare_counts, parse_driver_summary,
                                      read_vmrss_kb, rss_trend)


@settings(max_examples=30, deadline=None)
@given(st.floats(-500, 500), st.floats(50, 500), st.integers(8, 200))
def test_rss_trend_recovers_the_second_half_slope(slope_mb_h, base_mb, n):
    t = np.linspace(0, 1800, n)
    rss_mb = base_mb + slope_mb_h * t / 3600
    rss_mb[: n // 2] += 40.0 * np.exp(-t[: n // 2] / 60)  # start-up bump, left out of the fit
    tr = rss_trend(t, rss_mb * 1e3)  # kB
    assert tr.slope_mb_per_h == pytest.approx(slope_mb_h, abs=1e-6)
    assert tr.samples == n
    assert tr.end_mb == pytest.approx(rss_mb[-1])


def test_rss_trend_refuses_too_few_samples():
    with pytest.raises(ValueError, match='at least 4'):
        rss_trend([0, 1, 2], [1, 2, 3])


def test_read_vmrss():
    text = 'Name:\tpython\nVmPeak:\t  200 kB\nVmRSS:\t  123456 kB\nThreads:\t4\n'
    assert read_vmrss_kb(text) == 123456
    with pytest.raises(ValueError, match='no VmRSS'):
        read_vmrss_kb('Name:\tkworker\n')


def feed_driver(session: simulate.Session, names: dict[int, str]) -> DriverCore:
    core = DriverCore(DriverSettings.for_sensors(names, rate_hz=session.rate_hz), PacketDecoder.from_config(None))
    for t, data, _parts in wire_ticks(iter([session])):
        core.feed(data, 1000.0 + t)
    return core


def written_of(session: simulate.Session) -> WrittenFrames:
    w = WrittenFrames()
    for _t, _data, parts in wire_ticks(iter([session])):
        for kind, node_id, number in parts:
            if kind == 'frame':
                w.add_good(node_id, number)
            else:
                w.add_bad()
    return w


FAULTS = simulate.Faults(garbage_prob=0.03, bad_crc_prob=0.03, drop_prob=0.03, outages=((2.0, 3.0),))


def test_driver_summary_matches_what_was_written():
    """Real DriverCore over faulty frames: its summary agrees with the simulator's bookkeeping."""
    s = simulate.simulate_session('free', 8.0, 50.0, sensors=3, faults=FAULTS, seed=5,
                                  packet_start=65300)  # packet numbers wrap
    names = {sim.node_id: sim.name for sim in s.sensors}
    summary = parse_driver_summary('[INFO] [1.0] [wimu_driver]: shutdown: '
                                   + feed_driver(s, names).summary())
    w = written_of(s)
    n = len(s.t)
    assert sum(w.good.values()) == 3 * n - s.faults.bad_crc - s.faults.dropped - s.faults.outage
    assert w.bad == s.faults.bad_crc + s.faults.garbage_bursts
    assert summary.good_frames == sum(w.good.values())
    assert summary.link['bad_crc'] >= s.faults.bad_crc
    bag = {f'/wimu/{name}/imu/data_raw': summary.sensors[name].samples for name in names.values()}
    assert compare_counts(w, summary, bag, names) == []
    assert sum(w.lost.values()) >= s.faults.outage  # the silence is seen as lost packets
    # one message missing from the bag is named
    bag['/wimu/forearm/imu/data_raw'] -= 1
    problems = compare_counts(w, summary, bag, names)
    assert len(problems) == 1 and problems[0].startswith('forearm: bag has')


def test_packet_number_of_simulated_frames():
    s = simulate.simulate_session('static', 0.2, 20.0, sensors=2, packet_start=0xFFFE)
    numbers = [packet_number(w.data) for w in s.wire]
    assert numbers == [0xFFFE, 0xFFFE, 0xFFFF, 0xFFFF, 0, 0, 1, 1]


def test_written_frames_refuses_backwards_numbers():
    w = WrittenFrames()
    w.add_good(1, 10)
    w.add_good(1, 13)
    assert w.lost == {1: 2} and w.good == {1: 2}
    with pytest.raises(ValueError, match='node 1: packet 12 after 13'):
        w.add_good(1, 12)


def test_tick_feed_segments_of_a_prefetched_stream_are_the_plain_stream():
    """The soak computes sessions ahead in a thread; the segments still hold every tick once, in order."""
    def ticks():
        return soak.wire_ticks(simulate.stream_sessions('free', duration=1.0, rate_hz=50.0, seed=3, sensors=2))
    plain = list(itertools.islice(ticks(), 200))
    feed = soak.TickFeed(soak.wire_ticks(prefetched(
        simulate.stream_sessions('free', duration=1.0, rate_hz=50.0, seed=3, sensors=2), depth=2)))
    stop = threading.Event()
    feed.prime()
    feed.prime()  # the first tick is taken once
    first, second = list(feed.until(1.5, stop)), list(feed.until(4.0, stop))
    feed.close()
    assert [t for t, _, _ in first] == [t for t, _, _ in plain[:75]]
    assert first + second == plain[:200]
    assert {kind for _, _, parts in first for kind, _, _ in parts} >= {'frame'}


def test_overflow_text_says_where_and_how_far_behind():
    text = soak.overflow_text([(201.44, 64, 160, 1.25)])
    assert text == '160 of 224 bytes of the write at t = 201.44 s (the writer 1.25 s behind its clock then)'
    many = soak.overflow_text([(float(i), 0, 224, 0.0) for i in range(7)], most=5)
    assert many.count(' of 224 bytes') == 5 and many.endswith('; and 2 more writes')


def test_parse_driver_summary_needs_the_line():
    with pytest.raises(ValueError, match='no shutdown summary'):
        parse_driver_summary('[INFO] [1.0] [wimu_driver]: serial port /dev/x: connected\n')


def test_soak_two_minutes(ros_env, tmp_path):
    """`wimu soak --minutes 2`: 8 sensors x 100 Hz with faults, a hang-up and two silences."""
    out = subprocess.run([sys.executable, '-m', 'wimu_ros.cli', 'soak', '--minutes', '2',
                          '--workdir', str(tmp_path)], env=ros_env, capture_output=True, text=True,
                         timeout=600)
    report = out.stdout + out.stderr
    assert out.returncode == 0, report
    assert 'PASS: every good frame is in the bag' in report
    for name in ('upper_arm', 'forearm', 'upper_arm_3', 'forearm_8'):
        m = re.search(rf'^  {name}\s+written\s+(\d+)\s+driver\s+(\d+)\s+bag\s+(\d+)\s+lost\s+(\d+)', report, re.M)
        assert m, report
        written, driver, bag, lost = map(int, m.groups())
        assert written == driver == bag
        assert written > 0.9 * 100 * 110  # 120 s less two 5 s silences, at 100 Hz
        assert lost >= 2 * 5 * 100  # the two silences
    m = re.search(r'driver: \d+ good frames, link rejects \{.*\'bad_crc\': (\d+)', report)
    assert m and int(m.group(1)) > 0, report


def test_rss_growth_over_the_second_half():
    t = np.arange(0.0, 120.0, 5.0)
    rss_kb = np.full(len(t), 100e3)
    rss_kb[t >= 90] += 3e3  # a step in the second half (a queue's high-water mark)
    tr = rss_trend(t, rss_kb)
    assert tr.half_mb == pytest.approx(100.0)  # t = 60 s: kB are 1e3 bytes, MB 1e6
    assert tr.growth_mb == pytest.approx(3.0)
    assert tr.slope_mb_per_h > 60.0  # what the old 60 MB/h limit of short runs would have failed


def short_run_verdict(step_kb: float, leak_b_per_msg: float, msgs_per_s: float = 800.0,
                      minutes: float = 2.0, limit: float | None = None):
    """trend_lines of a run whose one process has a step and a steady leak."""
    from types import SimpleNamespace

    from wimu_ros.commands import soak

    t = np.arange(0.0, minutes * 60 + 1, 5.0)
    kb = 100e3 + (t >= minutes * 40) * step_kb + leak_b_per_msg * msgs_per_s * t / 1e3
    run = SimpleNamespace(procs={'orientation': SimpleNamespace(name='orientation', rss=list(zip(t, kb)))},
                          self_rss=list(zip(t, kb + 5e4)))
    return soak.trend_lines(run, limit)


def test_short_run_checks_growth_not_trend():
    """A 2-minute run: a 5 MB high-water step passes (a 150 MB/h "trend"); a leak of 200 B
    of every message at 800 messages/s (9.6 MB over the second minute) fails, by name."""
    lines, problems = short_run_verdict(step_kb=5e3, leak_b_per_msg=0.0)
    assert problems == [], lines
    lines, problems = short_run_verdict(step_kb=0.0, leak_b_per_msg=200.0)
    assert len(problems) == 1 and problems[0].startswith('RSS of orientation grew 9.6 MB'), problems
    assert 'grew 9.6 MB > 8 MB' in lines[0]


def test_long_run_checks_the_trend():
    """30 minutes (make soak): a steady 10 B a message (28.8 MB/h) fails the 20 MB/h trend,
    which the 8 MB growth bound of short runs would let through (7.2 MB over 15 minutes)."""
    lines, problems = short_run_verdict(step_kb=0.0, leak_b_per_msg=10.0, minutes=30, limit=20.0)
    assert len(problems) == 1 and problems[0].startswith('RSS of orientation grows 28.8 MB/h'), problems
    lines, problems = short_run_verdict(step_kb=3e3, leak_b_per_msg=0.0, minutes=30, limit=20.0)
    assert problems == [], lines  # one 3 MB high-water step within 15 minutes stays under 20 MB/h
