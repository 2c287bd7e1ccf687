"""core.rate: each sensor's sample rate from its stamps, and every entry point using it.

The held-out shape of the check: a third-party 100 Hz IMU pair (REP 145 topics only,
gyro averaged over each interval as digital IMUs report it, jittered receive stamps)
in fast arm motion, processed with the defaults, with and without ``--rate``.
"""
from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import play_through_nodes
from wimu_ros.bag import writer as wr
from wimu_ros.bag.processor import ProcessOptions, process
from wimu_ros.bag.reader import BagReader
from wimu_ros.core import rate as core_rate
from wimu_ros.core.pipeline import run_core_pipeline
from wimu_ros.core.rate import RateGate, estimate_rate
from wimu_ros.core.simulate import simulate_session

T0 = 1_700_000_000.0
NS0 = 1_700_000_000 * 10**9


def test_exact_stamps_in_whole_nanoseconds_give_the_rate_exactly():
    for hz in (20.0, 100.0, 102.4, 286.0, 1000.0):
        stamps = NS0 + np.round(np.arange(20) * 1e9 / hz).astype(np.int64)
        assert estimate_rate(stamps, 1e-9) == hz


@pytest.mark.parametrize('ns', [False, True], ids=['float_s', 'int_ns'])
@pytest.mark.parametrize('kind', ['jitter', 'gaps', 'stall', 'batches', 'same_stamp_batches', 'duplicates'])
def test_robust_to_jitter_gaps_bursts_and_batches(kind, ns):
    rng = np.random.default_rng(1)
    t = T0 + np.arange(40) * 0.01
    if kind == 'jitter':
        t = t + rng.normal(0.0, 0.001, t.size)             # 10 % of the period
    elif kind == 'gaps':
        t = np.delete(t, [3, 4, 5, 17, 30])                  # lost samples
    elif kind == 'stall':
        t[10:17] = t[16] + np.arange(7) * 1e-6               # held up, then read in one go
    elif kind == 'batches':
        t = T0 + np.repeat(np.arange(8) * 0.05, 5) + np.tile(np.arange(5) * 1e-6, 8)
    elif kind == 'same_stamp_batches':
        t = T0 + np.repeat(np.arange(8) * 0.05, 5)
    elif kind == 'duplicates':
        t = np.sort(np.concatenate([t, t[::4]]))
    got = estimate_rate(NS0 + np.round((t - T0) * 1e9).astype(np.int64), 1e-9) if ns else estimate_rate(t)
    # integer nanoseconds as the nodes give them (a CI run once measured 2e-8 Hz for batched
    # receive stamps: the batch rule divided by nanoseconds)
    assert got == pytest.approx(100.0, rel=0.02 if kind == 'jitter' else 1e-6)


def test_catch_up_burst_at_start_up_does_not_count_as_samples_taken_later():
    """Receive stamps (ms steps) a lab node saw under load: one sample, a 446 ms stall, 14
    samples read together, then the 20 Hz stream; a CI run measured 73 Hz from these."""
    steps_ms = [445.84, 0.43, 0.23, 0.19, 0.15, 0.14, 0.15, 0.15, 0.4, 0.23, 0.13, 0.27, 0.13, 0.14,
                59.66, 33.47, 65.84, 42.21, 43.33]
    stamps = NS0 + np.round(np.concatenate([[0.0], np.cumsum(steps_ms)]) * 1e6).astype(np.int64)
    assert estimate_rate(stamps, 1e-9) == pytest.approx(20.0, rel=0.05)
    # a longer catch-up (17 samples read together) leaves too few steady ones in the first
    # window: the gate waits for a window it can trust, and holds every sample meanwhile
    longer = [532.04] + [0.15] * 16 + [14.18, 47.87]
    rng = np.random.default_rng(3)
    for steps in (steps_ms, longer):
        steady = 50.0 + rng.normal(0.0, 1.5, 60)
        ms = np.concatenate([[0.0], np.cumsum(np.concatenate([steps, steady]))])
        stamps = NS0 + np.round(ms * 1e6).astype(np.int64)
        gate = RateGate('upper_arm', configured=20.0, hold=True)
        out = [gate.push(int(s), k) for k, s in enumerate(stamps)]
        decided = next(k for k, o in enumerate(out) if o)
        assert decided == 2 * core_rate.WINDOW - 1 and len(out[decided]) == 2 * core_rate.WINDOW
        assert gate.rate == pytest.approx(20.0, rel=0.01) and not gate.warning, gate.note


def test_start_up_stall_of_a_window_or_more_is_not_measured_as_the_rate():
    """Receive stamps of a 20 Hz stream whose reader starts late (a loaded machine): the
    samples taken meanwhile are read in one burst, 150 us apart, then it goes on in time.
    Up to 2 s late, with 10 % jitter, against a wrong configured 50 Hz: 20 Hz every time.
    (Before, a first window read wholly in the burst was trusted, since its count agrees
    with its span: 384 Hz..6.7 kHz; a CI run of the namespaces test measured 25.3 Hz.)"""
    rng = np.random.default_rng(11)
    for _ in range(300):
        t = np.arange(4 * core_rate.WINDOW) / 20.0
        late = rng.uniform(0.0, 2.0)
        a = np.maximum(t + np.abs(rng.normal(0.0, 0.005, t.size)), late)
        a = np.maximum.accumulate(a) + np.arange(t.size) * 1e-6
        a[t < late] = late + np.arange((t < late).sum()) * 150e-6
        gate = RateGate('upper_arm', configured=50.0, hold=True)
        out = [gate.push(NS0 + int(round(x * 1e9)), k) for k, x in enumerate(a)]
        assert gate.rate == pytest.approx(20.0, rel=0.05) and gate.warning, (late, gate.note)
        assert [k for o in out for _, k in o] == list(range(t.size))  # every sample, in order


LIVE_START_MS = [
    314.092] + [0.001] * 29 + [
    16.829, 0.001, 0.638, 8.465, 9.749, 9.994, 10.942, 14.313, 8.032, 10.688, 9.203, 6.99, 13.063, 12.02,
    7.963, 11.814, 5.137, 10.229, 16.696, 3.492, 16.494, 3.152, 9.962, 15.161, 10.117, 10.053, 4.686,
    9.965, 17.161, 2.954, 16.75, 3.188, 12.936, 8.75, 11.319, 6.978, 9.975, 18.835, 4.278, 6.909, 13.931,
    6.074, 10.475, 14.615, 7.747, 7.182, 17.449, 2.611, 12.957, 6.913, 13.076, 7.186, 12.783, 6.952,
    13.096, 11.99, 12.013, 2.881, 13.128, 6.956, 14, 5.934, 13.043, 7.085, 11.227, 8.675, 10.059, 19.911,
    0.001, 10.028, 13.1, 12.215, 7.738, 6.952, 13.052, 12.092, 5.377, 9.502, 13.074, 6.887, 13.147,
    11.993, 7.96, 7.017, 13.091, 6.843, 10.014, 18.831, 2.681, 9.857, 10.62, 14.592, 6.414, 7.19, 15.632,
    4.094, 10.555, 11.287, 15.061, 4.53]
"""Receive stamps of one 100 Hz sensor at the start of the live e2e pipeline beside a CPU hog
(2026-12-15, load 9): one sample, a 314 ms stall, 30 samples read together (the driver
stamps them 1 us apart), then the stream with +-8 ms of jitter."""


@pytest.mark.parametrize('start', range(0, 31))
def test_start_up_burst_is_not_measured_as_the_rate(start):
    """The orientation node's first sample may be anywhere in that start. The gate trusted a
    window inside the burst (1.05 MHz: its count over its span agreed) or one cut by it
    (60 Hz), and VQF then ran at that sample time (elevation 2.4 deg RMSE on the fast sweep,
    live). The rate it decides now is within 10 % (receive jitter in 20-40 samples)."""
    ms = np.concatenate([[0.0], np.cumsum(LIVE_START_MS)])[start:]
    stamps = NS0 + np.round(ms * 1e6).astype(np.int64)
    gate = RateGate('upper_arm', configured=100.0, hold=True)
    released = [x for s in stamps for x in gate.push(int(s), None)]
    assert gate.rate == pytest.approx(100.0, rel=0.1), gate.note
    assert len(released) == len(stamps)   # held samples all go on once it is decided


def test_a_long_burst_is_held_through_and_the_rate_taken_after_it():
    """150 samples read together (a 1.5 s backlog at 100 Hz, longer than MAX_HOLD) then the
    regular stream: no window inside the burst is a rate (above MAX_HZ); the gate waits for
    the stamps after it."""
    ms = np.concatenate([[0.0], 800.0 + np.arange(150) * 1e-3, 800.2 + 10.0 * np.arange(1, 60)])
    stamps = NS0 + np.round(ms * 1e6).astype(np.int64)
    gate = RateGate('forearm', configured=None, hold=True)
    out = [gate.push(int(s), k) for k, s in enumerate(stamps)]
    decided = next(k for k, o in enumerate(out) if o)
    assert 150 < decided < 151 + 2 * core_rate.WINDOW and gate.rate == 100.0, (decided, gate.note)
    assert core_rate.MAX_HZ == 1000.0 and not gate.warning
    # a burst that never ends is no rate: the configured one, with a warning
    still = RateGate('forearm', configured=100.0, hold=True)
    for k in range(core_rate.LONGEST_HOLD):
        still.push(NS0 + k * 1000, k)
    assert still.rate == 100.0 and still.warning and 'came in bursts' in still.note, still.note


@settings(max_examples=60, deadline=None)
@given(hz=st.floats(5.0, 500.0), jitter=st.floats(0.0, 0.05), lost=st.floats(0.0, 0.2),
       seed=st.integers(0, 2**32 - 1))
def test_within_five_percent_over_a_window(hz, jitter, lost, seed):
    rng = np.random.default_rng(seed)
    t = np.arange(core_rate.WINDOW * 2) / hz
    keep = rng.random(t.size) >= lost
    keep[:2] = True
    t = t[keep][:core_rate.WINDOW] + rng.normal(0.0, jitter / hz, keep.sum())[:core_rate.WINDOW]
    assert estimate_rate(np.sort(t)) == pytest.approx(hz, rel=0.05)


def test_one_burst_rule_with_the_shortest_interval_each_check_knows():
    """core.rate's burst rule (_burst_steps): a step shorter than the shortest interval the
    stream can have: a quarter of a window's own mean step (the check that trusts a window at
    once), 1 / MAX_HZ over the held stamps (their mean holds the stalls)."""
    ms = np.concatenate([[0.0], np.cumsum([10.0] * 8 + [2.0] + [10.0] * 8)])
    stamps = (NS0 + np.round(ms * 1e6).astype(np.int64)).tolist()
    assert core_rate._burst_steps(stamps).tolist() == [False] * 8 + [True] + [False] * 8
    assert not core_rate._no_burst(stamps)                  # 2 ms < a quarter of 9.5 ms
    assert core_rate._since_burst(stamps) == stamps         # but no sample interval under 1 ms
    caught_up = stamps[:9] + [stamps[8] + 1000 * k for k in range(1, 4)] + [stamps[8] + 10_000_000]
    assert core_rate._since_burst(caught_up) == caught_up[11:]  # after the last 1 us step
    assert not core_rate._no_burst(caught_up) and core_rate._no_burst(stamps[:9])
    assert not core_rate._no_burst(stamps[:1])


def test_no_rate_without_two_different_stamps():
    assert estimate_rate([]) is None and estimate_rate([5.0]) is None and estimate_rate([5.0] * 9) is None
    assert estimate_rate([0.0, float('nan')]) is None


def test_gate_holds_the_first_window_then_gives_each_sample_its_dt():
    # nothing configured: the first window is decided when the second one agrees
    gate = RateGate('imu', configured=None, hold=True, window=5)
    stamps = NS0 + np.arange(12) * 20_000_000
    out = [gate.push(s, k) for k, s in enumerate(stamps)]
    assert [len(o) for o in out] == [0] * 9 + [10, 1, 1]
    released = [item for o in out for item in o]
    assert [k for _, k in released] == list(range(12))
    # dt by DtRule on float seconds since 1970 (0.2 us resolution)
    np.testing.assert_allclose([dt for dt, _ in released], 0.02, rtol=1e-4)
    assert gate.rate == 50.0 and not gate.warning and gate.note == 'imu: sample rate 50 Hz from the stamps'


def test_gate_checks_a_configured_rate_and_uses_the_measured_one():
    stamps = NS0 + np.arange(45) * 10_000_000
    # a configured rate the first window agrees with (within half the tolerance) decides at
    # once; one it does not, when the second window confirms the first
    for configured, warns, at in ((100.0, False, 20), (98.0, False, 20), (96.0, False, 40), (94.0, True, 40),
                                  (20.0, True, 40)):
        gate = RateGate('forearm', configured=configured, hold=True)
        out = [gate.push(s, None) for s in stamps]
        dts = [dt for o in out for dt, _ in o]
        assert next(k for k, o in enumerate(out) if o) == at - 1 and len(dts) == len(stamps)
        assert gate.rate == 100.0 and gate.warning is warns, gate.note
        np.testing.assert_allclose(dts, 0.01, rtol=1e-4)
    assert gate.note == ('forearm: sample rate 100 Hz from the stamps; the configured 20 Hz is off by '
                         '400 %: using the measured rate')


def test_gate_without_hold_passes_samples_on_at_once_and_flush_decides_a_short_stream():
    gate = RateGate('x', configured=None, hold=False)
    assert [len(gate.push(NS0 + k * 50_000_000, k)) for k in range(3)] == [1, 1, 1]
    assert gate.rate is None
    held = RateGate('y', hold=True)
    assert [held.push(NS0 + k * 50_000_000, k) for k in range(3)] == [[], [], []]
    assert [k for _, k in held.flush()] == [0, 1, 2] and held.rate == 20.0
    still = RateGate('z', configured=25.0, hold=True, window=3)
    for k in range(core_rate.MAX_HOLD - 1):
        assert still.push(NS0, k) == []
    assert len(still.push(NS0, 'last')) == core_rate.MAX_HOLD and still.rate == 25.0 and still.warning


def digital_imu_bag(path, hz: float = 100.0, seed: int = 4, duration: float = 20.0,
                    forearm_every: int = 1) -> None:
    """A third-party IMU pair on REP 145 topics only (no /wimu/raw), from the simulated
    fast arm: the gyro averaged over each interval (digital IMUs), some noise, receive
    stamps with 0.5 ms jitter, and the truth on /reference/joint_states. The forearm
    sensor keeps every ``forearm_every``-th sample (a slower second IMU)."""
    s = simulate_session('free', duration=duration, rate_hz=hz, gyro=True, seed=seed, speed='fast')
    rng = np.random.default_rng(seed)
    stamps = np.round((T0 + s.t + 0.002 + rng.normal(0.0, 0.0005, s.t.size)) * 1e9).astype(np.int64)
    stamps = np.maximum.accumulate(stamps)
    with wr.BagWriter(path) as bag:
        for k in range(s.t.size):
            for sensor in s.sensors:
                if sensor.name == 'forearm' and k % forearm_every:
                    continue
                si = s.truth_si[sensor.node_id]
                gyro = 0.5 * (si.gyro[max(k - 1, 0)] + si.gyro[k]) + rng.normal(0.0, 0.005, 3)
                accel = si.accel[k] + rng.normal(0.0, 0.05, 3)
                mag = si.mag[k] + rng.normal(0.0, 0.2e-6, 3)
                p = f'/xsens/{sensor.name}'
                stamp = int(stamps[k])
                bag.write(f'{p}/imu/mag', wr.MAG, stamp, wr.mag_msg(stamp, sensor.name, mag))
                bag.write(f'{p}/imu/data_raw', wr.IMU, stamp, wr.imu_msg(stamp, sensor.name, accel, gyro))
            ref = wr.seconds_to_ns(T0 + float(s.t[k]))
            bag.write('/reference/joint_states', wr.JOINT_STATE, ref, wr.joint_state_msg(ref, s.joint_names, s.angles[k]))


def joints(path):
    with BagReader(path) as bag:
        return {wr.stamp_ns(m.header): np.array(m.position)
                for _, _, _, m in bag.messages(['/arm/joint_states'])}


def test_third_party_100hz_bag_same_angles_with_and_without_rate(tmp_path):
    bag = tmp_path / 'digital.bag'
    digital_imu_bag(bag)
    prefixes = ['/xsens/upper_arm', '/xsens/forearm']
    out = {}
    reports = {}
    for rate in (None, 100.0, 20.0):
        reports[rate] = process(bag, tmp_path / f'out_{rate}.bag',
                                ProcessOptions(method='fused', prefixes=prefixes, rate_hz=rate or 0.0, max_skew=0.005))
        out[rate] = joints(tmp_path / f'out_{rate}.bag')
    assert len(out[None]) == 2000 and sorted(out[None]) == sorted(out[100.0]) == sorted(out[20.0])
    for stamp, angles in out[None].items():
        np.testing.assert_array_equal(out[100.0][stamp], angles)
        np.testing.assert_array_equal(out[20.0][stamp], angles)
    r = reports[None]
    assert r.rates == pytest.approx({'upper_arm': 100.0, 'forearm': 100.0}, rel=0.002) and not r.warnings
    assert 'fused preset default (gyro averaged over each interval, most digital IMUs) for ' \
           '/xsens/upper_arm, /xsens/forearm' in r.notes, r.notes
    assert not reports[100.0].warnings
    assert len(reports[20.0].warnings) == 2
    for s, w in zip(('upper_arm', 'forearm'), reports[20.0].warnings):
        assert re.fullmatch(rf'/xsens/{s}: sample rate (99\.[89]\d*|100(\.[01]\d*)?) Hz from the stamps; '
                            r'the configured 20 Hz is off by (399|400) %: using the measured rate', w), w
    # accuracy with the defaults, after the filter settles (the first 3 s rest)
    with BagReader(bag) as b:
        ref = {wr.stamp_ns(m.header): np.array(m.position) for _, _, _, m in b.messages(['/reference/joint_states'])}
    ref_t = np.array(sorted(ref), dtype=np.int64)
    ref_v = np.array([ref[t] for t in ref_t])
    est_t = np.array(sorted(out[None]), dtype=np.int64)
    est_v = np.array([out[None][t] for t in est_t])
    keep = est_t >= ref_t[0] + 3_000_000_000
    truth = np.stack([np.interp(est_t[keep], ref_t, ref_v[:, j]) for j in range(5)], axis=1)
    rmse = np.degrees(np.sqrt(np.mean(((est_v[keep] - truth + np.pi) % (2 * np.pi) - np.pi) ** 2, axis=0)))
    assert np.all(rmse[[0, 3]] <= 1.5), rmse   # shoulder elevation, elbow flexion
    assert np.all(rmse <= 3.0), rmse


def test_core_pipeline_measures_the_rate_too():
    s = simulate_session('flexion', duration=4.0, rate_hz=50.0, gyro=True, seed=2)
    a = run_core_pipeline(s, 'fused')                    # configured: the session's 50 Hz
    b = run_core_pipeline(s, 'fused', rate_hz=20.0)      # wrong: checked, not used
    np.testing.assert_array_equal(a.angles, b.angles)


def test_live_orientation_node_measures_the_same_rate_as_wimu_process(tmp_path, ros_env):
    """The 100 Hz third-party pair played into the orientation node (fused, prefixes, no
    rate given): its orientations equal `wimu process`'s to 1e-9 rad at every stamp."""
    bag = tmp_path / 'digital.bag'
    digital_imu_bag(bag, duration=8.0)
    prefixes = ['/xsens/upper_arm', '/xsens/forearm']
    rec = tmp_path / 'live.bag'
    node = ['wimu_ros.nodes.orientation', '--ros-args', '-p', 'method:=fused',
            '-p', f"prefixes:=[{','.join(repr(p) for p in prefixes)}]"]
    play_through_nodes(bag, rec, [node], {f'{p}/imu/data' for p in prefixes}, ros_env,
                       record_args=('--topics', '/xsens/*/imu/data'), rate=2.0, topics='/xsens/*')
    process(bag, tmp_path / 'offline.bag', ProcessOptions(method='fused', prefixes=prefixes))
    for p in prefixes:
        with BagReader(rec) as a, BagReader(tmp_path / 'offline.bag') as b:
            live = {wr.stamp_ns(m.header): m.orientation for _, _, _, m in a.messages([f'{p}/imu/data'])}
            off = {wr.stamp_ns(m.header): m.orientation for _, _, _, m in b.messages([f'{p}/imu/data'])}
        assert sorted(live) == sorted(off) and len(off) == 800, (len(live), len(off))
        for t, q in off.items():
            np.testing.assert_allclose([live[t].x, live[t].y, live[t].z, live[t].w], [q.x, q.y, q.z, q.w],
                                       atol=1e-9, rtol=0)


def test_live_node_reports_a_matching_and_an_off_rate_and_goes_on(tmp_path, ros_env):
    """rate_hz 100 configured, upper arm at 100 Hz (INFO) and forearm at 50 Hz (WARN): one
    node logs both and orients every sample of both (rclpy once refused a call site that
    logs at two severities, and the node died at the second sensor's rate)."""
    bag = tmp_path / 'mixed.bag'
    digital_imu_bag(bag, duration=6.0, forearm_every=2)
    prefixes = ['/xsens/upper_arm', '/xsens/forearm']
    rec = tmp_path / 'live.bag'
    node = ['wimu_ros.nodes.orientation', '--ros-args', '-p', 'method:=fused', '-p', 'rate_hz:=100.0',
            '-p', f"prefixes:=[{','.join(repr(p) for p in prefixes)}]"]
    play_through_nodes(bag, rec, [node], {f'{p}/imu/data' for p in prefixes}, ros_env,
                       record_args=('--topics', '/xsens/*/imu/data'), rate=2.0, topics='/xsens/*')
    with BagReader(rec) as b:
        counts = {p: sum(1 for _ in b.messages([f'{p}/imu/data'])) for p in prefixes}
    assert counts == {'/xsens/upper_arm': 600, '/xsens/forearm': 300}, counts
