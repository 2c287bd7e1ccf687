"""Bags as other labs record them (written with rosbags itself, not the package's writer),
through `wimu process --constraint`: what the package's own bags never have."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from wimu_ros.bag.reader import BagReader
from wimu_ros.bag.writer import stamp_ns as wr_stamp
from wimu_ros.core import twoseg as sc

TS = get_typestore(Stores.ROS2_JAZZY)
IMU, MAG = 'sensor_msgs/msg/Imu', 'sensor_msgs/msg/MagneticField'
T0 = 1_700_000_000.0
PA, PB = '/lab/a', '/lab/b'
AXIS_A, AXIS_B = (0.2, 0.9, 0.3), (-0.4, 0.8, 0.1)
SPEC = f'{PA}:{PB}:hinge:0.2,0.9,0.3:-0.4,0.8,0.1'
LATENCY = 0.004
"""s: each message's receive (log) time after its sample."""


@pytest.fixture(scope='module')
def chain():
    return sc.make_chain('hinge', duration=30.0, seed=4, axis_a=AXIS_A, axis_b=AXIS_B)


def _v3(v):
    return TS.types['geometry_msgs/msg/Vector3'](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _header(stamp_ns: int, frame: str):
    T = TS.types
    return T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](
        sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000), frame_id=frame)


def write_lab_bag(path: Path, ch: sc.TwoSegmentData, storage: str = 'sqlite3', imu_topic: str = 'imu/data_raw',
                  mag: bool = True, offsets=(0.0, 0.0), receive=None, orientation=False,
                  scale=(1.0, 1.0, 1.0), drop=None, drift=(0.0, 0.0)) -> None:
    """A two-sensor bag as ``ros2 bag record`` of other IMUs' drivers writes it: receive (log)
    times LATENCY s after each sample (``receive``: a function of the sample time instead),
    header stamps on each sensor's own clock (``offsets`` s added), frame ids ``imu_link``,
    the IMU's own orientation in the message when ``orientation`` (or on ``imu/data``); ``scale``:
    the (gyro, accel, mag) numbers times these (another unit); ``drop`` (prefix, t0, t1): that
    sensor sends nothing from t0 to t1 s; ``drift``: each sensor's clock runs this much (relative) fast."""
    T = TS.types
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    with Writer(path, version=8, storage_plugin=plugin) as w:
        conns = {}
        for p in (PA, PB):
            conns[p, 'imu'] = w.add_connection(f'{p}/{imu_topic}', IMU, typestore=TS)
            if mag:
                conns[p, 'mag'] = w.add_connection(f'{p}/imu/mag', MAG, typestore=TS)
        own = orientation or imu_topic == 'imu/data'
        for k, t in enumerate(ch.t.tolist()):
            log = int(round(1e9 * (T0 + (receive(t) if receive else t + LATENCY))))
            for p, off, dr, g, a, m, R in zip((PA, PB), offsets, drift, (ch.gyr_a, ch.gyr_b), (ch.acc_a, ch.acc_b),
                                              (ch.mag_a, ch.mag_b), (ch.R_a, ch.R_b)):
                if drop is not None and p == drop[0] and drop[1] <= t < drop[2]:
                    continue
                h = _header(int(round(1e9 * (T0 + t * (1.0 + dr) + off))), 'imu_link')
                q = sc.Rotation.from_matrix(R[k]).as_quat() if own else (0.0, 0.0, 0.0, 1.0)
                msg = T[IMU](header=h, orientation=T['geometry_msgs/msg/Quaternion'](
                    x=q[0], y=q[1], z=q[2], w=q[3]),
                    orientation_covariance=np.array([0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.01] if own else [-1.0] + [0.0] * 8),
                    angular_velocity=_v3(scale[0] * g[k]), angular_velocity_covariance=np.zeros(9),
                    linear_acceleration=_v3(scale[1] * a[k]), linear_acceleration_covariance=np.zeros(9))
                w.write(conns[p, 'imu'], log, TS.serialize_cdr(msg, IMU))
                if mag:
                    w.write(conns[p, 'mag'], log, TS.serialize_cdr(T[MAG](
                        header=h, magnetic_field=_v3(scale[2] * m[k]), magnetic_field_covariance=np.zeros(9)), MAG))


def wimu_process(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'wimu_ros.cli', 'process', *map(str, args)],
                          capture_output=True, text=True, timeout=300)


def process(src: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    r = wimu_process(src, out, '--method', 'fused', '--fused-preset', 'default', '--prefix', PA,
                     '--prefix', PB, '--constraint', SPEC, *extra)
    assert r.returncode == 0, r.stderr
    return r


def outputs(path: Path, prefix: str) -> tuple[np.ndarray, np.ndarray]:
    """(header stamps ns, quaternions) of P/imu/data in OUT."""
    stamps, quats = [], []
    with BagReader(path) as bag:
        for _, _, _, m in bag.messages([f'{prefix}/imu/data']):
            stamps.append(m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)
            o = m.orientation
            quats.append((o.x, o.y, o.z, o.w))
    return np.array(stamps), np.array(quats)


def rmse_after(ch: sc.TwoSegmentData, out: Path, skip_s: float = 10.0) -> float:
    (_, qa), (_, qb) = outputs(out, PA), outputs(out, PB)
    assert len(qa) == len(qb) == len(ch.t)
    e = sc.relative_error_deg(ch.R_a, ch.R_b, qa, qb)[ch.t >= skip_s]
    return float(np.sqrt(np.mean(e ** 2)))


@pytest.fixture(scope='module')
def reference(chain, tmp_path_factory):
    """The plain recording (imu/data_raw + imu/mag, one clock, SQLite) processed."""
    d = tmp_path_factory.mktemp('ref')
    write_lab_bag(d / 'in.bag', chain)
    process(d / 'in.bag', d / 'out.bag')
    return d / 'out.bag'


def test_the_plain_recording_is_right(chain, reference):
    assert rmse_after(chain, reference) < 2.0


@pytest.mark.parametrize('storage, imu_topic, mag', [
    ('mcap', 'imu/data_raw', True),     # MCAP, as ros2 bag record writes by default since Iron
    ('sqlite3', 'imu/data', True),      # only imu/data (the IMU's own filter output) and imu/mag
    ('mcap', 'imu/data', False),        # only imu/data, no magnetometer topic
])
def test_other_storage_and_topics_give_the_same_orientations(chain, reference, tmp_path, storage, imu_topic, mag):
    """The same samples in MCAP, or on imu/data with the IMU's own orientation in them (before:
    'no imu/data_raw topic under prefix /lab/a, /lab/b', exit 1): bit for bit the plain
    recording's orientations (the constraint runs 6D, so no magnetometer changes nothing)."""
    write_lab_bag(tmp_path / 'in', chain, storage=storage, imu_topic=imu_topic, mag=mag)
    r = process(tmp_path / 'in', tmp_path / 'out.bag')
    for p in (PA, PB):
        s_ref, q_ref = outputs(reference, p)
        s, q = outputs(tmp_path / 'out.bag', p)
        assert np.array_equal(s, s_ref) and np.array_equal(q, q_ref)
    if imu_topic == 'imu/data':
        assert (f"wimu process: {PB}/imu/data: read as the samples ({PB} has no imu/data_raw); its "
                "orientation is replaced by this method's") in r.stderr.splitlines()
        assert f'replaced input topics: {PA}/imu/data, {PB}/imu/data' in r.stderr


def test_own_orientation_beside_raw_data_is_not_used(chain, reference, tmp_path):
    write_lab_bag(tmp_path / 'in.bag', chain, orientation=True)
    process(tmp_path / 'in.bag', tmp_path / 'out.bag')
    assert np.array_equal(outputs(tmp_path / 'out.bag', PB)[1], outputs(reference, PB)[1])


def test_sensor_clocks_seconds_apart_are_paired_on_the_receive_clock(chain, reference, tmp_path):
    """B's header stamps 3 s ahead of A's (its own clock), receive times right: before, the
    constraint paired B with A's samples of 3 s earlier (47 deg RMSE after 10 s on a 60 s
    recording, no warning); now one warning naming the topic, the stamps written as they
    came, and the orientations within 0.5 deg of the one-clock recording's."""
    write_lab_bag(tmp_path / 'in.bag', chain, offsets=(0.0, 3.0))
    r = process(tmp_path / 'in.bag', tmp_path / 'out.bag')
    warn = [ln for ln in r.stderr.splitlines() if 'warning' in ln]
    assert warn == [f"wimu process: warning: {PB}/imu/data_raw: header.stamp 2.996 s ahead of the receive "
                    'times (a clock of its own): paired with the other sensors on the receive clock (its stamps '
                    'moved by -2.996 s from imu/data on; imu/data_raw keeps its own)'], r.stderr
    # imu/data on the receive clock, as the joint states; imu/data_raw copied as it came
    own = np.round(1e9 * (T0 + chain.t + 3.0)).astype(np.int64)
    shift = int(np.min(np.round(1e9 * (T0 + chain.t + LATENCY)).astype(np.int64) - own))
    s, _ = outputs(tmp_path / 'out.bag', PB)
    assert np.array_equal(s, own + shift) and abs(shift + 2.996e9) < 1e3
    with BagReader(tmp_path / 'out.bag') as bag:
        raw = [wr_stamp(m.header) for _, _, _, m in bag.messages([f'{PB}/imu/data_raw'])]
    assert np.array_equal(raw, own)
    (_, qa), (_, qb) = outputs(tmp_path / 'out.bag', PA), outputs(tmp_path / 'out.bag', PB)
    (_, ra), (_, rb) = outputs(reference, PA), outputs(reference, PB)
    late = chain.t >= 10.0
    diff = sc.relative_error_deg(sc.Rotation.from_quat(ra).as_matrix(), sc.Rotation.from_quat(rb).as_matrix(),
                                 qa, qb)[late]
    assert float(np.sqrt(np.mean(diff ** 2))) < 0.5
    assert rmse_after(chain, tmp_path / 'out.bag') < 2.0


def test_sensors_sharing_a_clock_off_the_receive_clock_keep_their_timing(chain, reference, tmp_path):
    """Both sensors' stamps 7 s off the receive clock (one system's synchronised clock, the
    recording PC's set wrong): both are moved by the same shift, so every orientation is the
    one-clock recording's (to the rounding of dt from other float stamps)."""
    write_lab_bag(tmp_path / 'in.bag', chain, offsets=(7.0, 7.0))
    r = process(tmp_path / 'in.bag', tmp_path / 'out.bag')
    assert f'{PB}/imu/data_raw: header.stamp 6.996 s ahead' in r.stderr and '(the same clock)' in r.stderr
    for p in (PA, PB):
        assert np.allclose(outputs(tmp_path / 'out.bag', p)[1], outputs(reference, p)[1], rtol=0, atol=1e-6)


def test_a_drifting_clock_is_followed(chain, reference, tmp_path):
    """B's clock 3 s ahead and running 3000 ppm fast (90 ms over the 30 s): the warning says how
    far it drifted, and the pairing follows it batch by batch (the constant offset of the start
    left B's last samples paired 90 ms off: RMSE after 10 s 1.6 deg against 1.0 now)."""
    write_lab_bag(tmp_path / 'in.bag', chain, offsets=(0.0, 3.0), drift=(0.0, 3e-3))
    r = process(tmp_path / 'in.bag', tmp_path / 'out.bag')
    assert f'{PB}/imu/data_raw: header stamps drift -' in r.stderr and 'the pairing followed it' in r.stderr
    assert rmse_after(chain, tmp_path / 'out.bag') < rmse_after(chain, reference) + 0.3


def test_clock_aligner_follows_a_drift_and_shares_a_clock():
    """core.clocks on batches: a sensor 3 s ahead whose clock runs 200 ppm fast gets, batch
    by batch, the smallest receive - stamp of that batch as its shift; a second sensor on the
    same clock (offsets within 20 ms) takes the first one's shift every time; a host-stamped
    one (4 ms latency) stays unmoved; a batch of fewer than FOLLOW_SAMPLES leaves the shift."""
    from wimu_ros.core.clocks import FOLLOW_SAMPLES, LEARN, LEARN_S, ClockAligner
    ca = ClockAligner()
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 600.0, 0.01)
    recv = np.round((T0 + t + 0.004 + np.abs(rng.normal(0, 0.003, len(t)))) * 1e9).astype(np.int64)
    own = np.round((T0 + 3.0 + t * (1 + 200e-6)) * 1e9).astype(np.int64)
    host = np.round((T0 + t) * 1e9).astype(np.int64)
    for k, sl in enumerate([slice(a, a + 2000) for a in range(0, len(t), 2000)]):
        got = ca.shift('a', own[sl], recv[sl]), ca.shift('b', own[sl] + 5_000_000, recv[sl]), ca.shift('h', host[sl], recv[sl])
        w = min(LEARN, int(np.sum(own[:LEARN] < own[0] + LEARN_S * 1e9)))  # the first window: 1 s
        first = int(np.min(recv[:w] - own[:w])) if k == 0 else None
        want = first if k == 0 else int(np.min(recv[sl] - own[sl]))
        assert got == (want, want, 0), k
    last = ca.clocks['a'].shift_ns
    assert abs(last - (-3.0 - 598.0 * 200e-6 + 0.004) * 1e9) < 2e6  # the drift's 0.12 s followed
    assert ca.shift('a', own[-FOLLOW_SAMPLES + 1:] - 50_000_000, recv[-FOLLOW_SAMPLES + 1:]) == last
    assert [n.split(':')[0] for n in ca.notes] == ['a', 'b'] and '(the same clock)' in ca.notes[1]
    assert len(ca.drift_notes()) == 2 and 'the pairing followed it' in ca.drift_notes()[0]


def test_clock_aligner_decides_on_the_first_batch_long_enough():
    """A sensor whose first batch holds fewer than MIN_SAMPLES samples (it starts at the end of
    one of wimu process's chunks) is decided on its next batch, not left unmoved for good."""
    from wimu_ros.core.clocks import MIN_SAMPLES, ClockAligner
    ca = ClockAligner()
    t = np.arange(0.0, 30.0, 0.01)
    recv = np.round((T0 + t + 0.004) * 1e9).astype(np.int64)
    own = np.round((T0 + 3.0 + t) * 1e9).astype(np.int64)
    k = MIN_SAMPLES - 1
    assert ca.shift('a', own[:k], recv[:k]) == 0
    assert ca.shift('a', own[k:k + 2000], recv[k:k + 2000]) == int(np.min(recv[k:k + 200] - own[k:k + 200]))
    assert abs(ca.clocks['a'].shift_ns + 2.996e9) < 1e6 and len(ca.notes) == 1


def test_receive_times_that_are_no_clock_move_nothing(chain, reference, tmp_path):
    """A bag converted from files: every receive time within 0.1 s (the moment of writing), B's
    stamps 3 s off: nothing is moved (a note says why), as before."""
    write_lab_bag(tmp_path / 'in.bag', chain, offsets=(0.0, 3.0), receive=lambda t: 50.0 + t / 300.0)
    r = process(tmp_path / 'in.bag', tmp_path / 'out.bag')
    assert f'{PB}/imu/data_raw: header stamps' in r.stderr and 'no receive clock' in r.stderr
    assert 'a clock of its own' not in r.stderr
    assert rmse_after(chain, tmp_path / "out.bag") > 3.0 > rmse_after(chain, reference) + 1.0  # paired 3 s off


def test_numbers_in_another_unit_get_one_line_each(chain, tmp_path):
    """A magnetometer in gauss (its driver forgot the 1e-4), a gyroscope in deg/s: one warning
    per sensor and field naming the topic and the unit it looks like. The field's unit does not
    change the 9D orientation (VQF takes its direction; its disturbance checks are relative):
    the same as in tesla to 1e-9."""
    write_lab_bag(tmp_path / 't.bag', chain)
    write_lab_bag(tmp_path / 'g.bag', chain, scale=(1.0, 1.0, 1e4))
    base = ('--method', 'fused', '--fused-preset', 'default', '--prefix', PA, '--prefix', PB)
    assert wimu_process(tmp_path / 't.bag', tmp_path / 't.out', *base).returncode == 0
    r = wimu_process(tmp_path / 'g.bag', tmp_path / 'g.out', *base)
    assert r.returncode == 0, r.stderr
    warn = [ln for ln in r.stderr.splitlines() if 'warning' in ln]
    assert len(warn) == 2 and all(f'{p}/imu/mag: magnetic_field norm ' in w and 'it looks like gauss' in w
                                  for p, w in zip((PA, PB), warn)), r.stderr
    for p in (PA, PB):
        assert np.allclose(outputs(tmp_path / 'g.out', p)[1], outputs(tmp_path / 't.out', p)[1], rtol=0, atol=1e-9)
    write_lab_bag(tmp_path / 'd.bag', chain, scale=(180.0 / np.pi, 1.0, 1.0))
    r = wimu_process(tmp_path / 'd.bag', tmp_path / 'd.out', *base)
    warn = [ln for ln in r.stderr.splitlines() if 'warning' in ln]
    assert len(warn) == 2 and all(f'{p}/imu/data_raw: angular_velocity norm ' in w and 'deg/s' in w
                                  for p, w in zip((PA, PB), warn)), r.stderr


@pytest.mark.parametrize('who', [PA, PB])
def test_a_sensor_that_drops_out_for_seconds(chain, tmp_path, who):
    """One sensor sends nothing for 3 s (out of radio range), the other goes on. Before: its
    gyro's last rate was integrated over the 3 s (a random turn), the constraint's offset then
    jumped and followed at its 5 deg/s rate limit: 100-173 deg of the relative orientation for
    16 s after A's dropout. Now VQF starts again after it (keeping its bias and heading), the
    joint's filter starts again (one warning with the span), the first estimate at the first
    pair, and no pair takes a parent gone for the gap."""
    write_lab_bag(tmp_path / 'in.bag', chain, drop=(who, 12.0, 15.0))
    r = process(tmp_path / 'in.bag', tmp_path / 'out.bag')
    assert (f'wimu process: warning: constraint {PA}:{PB}:hinge: a sensor sent nothing between 12.0 and 15.0 s; '
            'the heading offset estimated again after it') in r.stderr.splitlines(), r.stderr
    (sa, qa), (sb, qb) = outputs(tmp_path / 'out.bag', PA), outputs(tmp_path / 'out.bag', PB)
    stamps = np.round(1e9 * (T0 + chain.t)).astype(np.int64)
    kept = ~((chain.t >= 12.0) & (chain.t < 15.0))
    assert np.array_equal(sa, stamps[kept] if who == PA else stamps) and np.array_equal(
        sb, stamps[kept] if who == PB else stamps)  # nothing else lost
    both = np.isin(stamps, sa) & np.isin(stamps, sb)
    e = sc.relative_error_deg(chain.R_a[both], chain.R_b[both], qa[np.searchsorted(sa, stamps[both])],
                              qb[np.searchsorted(sb, stamps[both])])
    t = chain.t[both]
    after = float(np.sqrt(np.mean(e[(t >= 15.0) & (t < 17.0)] ** 2)))
    late = float(np.sqrt(np.mean(e[t >= 17.0] ** 2)))
    assert after < 3.0 and late < 2.0 and np.all(np.isfinite(qa)) and np.all(np.isfinite(qb)), (after, late)


def test_fused_after_a_dropout_batch_equals_update_and_keeps_heading_and_bias():
    """FusedMethod on a sensor at rest, tilted and turned, with a gyro bias, and a 2 s dropout
    (a dt of 2 s at 100 Hz): the filter starts again after it with the bias it had learned and
    the heading it had (the 6D output goes on within 0.01 deg: nothing moved), and the batch
    form, split anywhere, gives what update gives sample by sample (to 1e-12)."""
    from wimu_ros.core.orientation import FusedMethod
    R = sc.Rotation.from_euler('zyx', [70.0, 20.0, -35.0], degrees=True)
    n = 3000
    acc = np.tile(R.inv().apply([0.0, 0.0, 9.81]), (n, 1))
    gyr = np.tile(np.radians([0.8, -0.5, 0.3]), (n, 1))
    dt = np.full(n, 0.01)
    dt[2000] = 2.0
    one = FusedMethod(preset='default')
    rows = [one.update(acc[k], None, gyr[k], dt[k]) for k in range(n)]
    q6 = np.array([r.quat6d for r in rows])
    for cut in (1, 1999, 2000, 2001, 2500):
        two = FusedMethod(preset='default')
        b = np.concatenate([two.batch(acc[:cut], None, gyr[:cut], dt[:cut])['quat6d'],
                            two.batch(acc[cut:], None, gyr[cut:], dt[cut:])['quat6d']])
        assert np.allclose(b, q6, rtol=0, atol=1e-12), cut
    turn = sc.Rotation.from_quat(q6[2001]) * sc.Rotation.from_quat(q6[1999]).inv()
    assert turn.magnitude() < np.radians(0.01)
    three = FusedMethod(preset='default')
    three.batch(acc[:2000], None, gyr[:2000], dt[:2000])
    before = three._vqf.getBiasEstimate()[0]
    three.batch(acc[2000:2001], None, gyr[2000:2001], dt[2000:2001])
    assert np.allclose(before, gyr[0], atol=np.radians(0.2))  # learned at rest
    assert np.allclose(three._vqf.getBiasEstimate()[0], before, rtol=0, atol=np.radians(0.01))  # kept


def test_calibrate_axes_reads_imu_data_too(chain, tmp_path):
    """`wimu calibrate-axes` on a bag with only imu/data (before: '--prefix /lab/a: ... has no
    /lab/a/imu/data_raw', exit 2): the axes printed are those of the same samples on imu/data_raw."""
    lines = []
    for name, topic in (('raw', 'imu/data_raw'), ('data', 'imu/data')):
        write_lab_bag(tmp_path / name, chain, imu_topic=topic, mag=False)
        r = subprocess.run([sys.executable, '-m', 'wimu_ros.cli', 'calibrate-axes', str(tmp_path / name),
                            '--prefix', PA, '--prefix', PB, '--joint', 'hinge'],
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        lines.append(r.stdout)
    assert lines[0] == lines[1] and 'hinge axes of a -> b' in lines[0]


def test_combined_mode_without_any_magnetometer_topic_says_so(chain, tmp_path):
    """6D IMUs (no imu/mag topic at all) with ``--constraint-mode combined``: one warning naming
    the option and the sensors (before: nothing said), and the constraint alone gives the
    orientations, bit for bit those of magfree; right against the truth."""
    write_lab_bag(tmp_path / 'in.bag', chain, mag=False)
    free = process(tmp_path / 'in.bag', tmp_path / 'free.bag')
    both = process(tmp_path / 'in.bag', tmp_path / 'both.bag', '--constraint-mode', 'combined')
    warn = [ln for ln in both.stderr.splitlines() if 'warning' in ln]
    assert warn == [f'wimu process: warning: constraint mode combined: no field to combine with for {p} (no imu/mag): '
                    "its joints' heading from the constraint alone, as magfree" for p in (PA, PB)], both.stderr
    assert not [ln for ln in free.stderr.splitlines() if 'warning' in ln], free.stderr
    for p in (PA, PB):
        assert np.array_equal(outputs(tmp_path / 'both.bag', p)[1], outputs(tmp_path / 'free.bag', p)[1])
    assert rmse_after(chain, tmp_path / 'both.bag') < 2.0


def test_a_gyro_bias_beyond_the_filters_limit_is_named_and_the_large_bias_preset_learns_it(tmp_path):
    """Consumer gyros: 4-5 deg/s of bias on each sensor's axes, the start held still for 10 s.
    The default preset's bias estimate stops at VQF's 2 deg/s clip (rest is not even detected,
    the gyro reading more than the clip at rest): one warning per sensor naming the topic, the
    limit and the preset that learns it (before: nothing said); ``--fused-preset large_bias``
    learns the bias at rest, no warning: RMSE of B relative to A after 10 s 17.4 -> 1.8 deg."""
    ch = sc.make_chain('hinge', duration=60.0, seed=4, axis_a=AXIS_A, axis_b=AXIS_B, gyro_bias_deg=5.0,
                       still=(0.0, 10.0))
    write_lab_bag(tmp_path / 'in.bag', ch)
    base = ('--method', 'fused', '--prefix', PA, '--prefix', PB, '--constraint', SPEC)
    r = wimu_process(tmp_path / 'in.bag', tmp_path / 'd.bag', *base, '--fused-preset', 'default')
    assert r.returncode == 0, r.stderr
    warn = [ln for ln in r.stderr.splitlines() if 'biasClip' in ln]
    assert warn == [f"wimu process: warning: {p}/imu/data_raw: the fused filter's gyro bias estimate is at its "
                    "limit, 2 deg/s (VQF biasClip; fused preset default): the gyroscope's bias is likely larger "
                    "and the 6D heading drifts; --fused-preset large_bias and a few seconds held still at the "
                    "start learn it" for p in (PA, PB)], r.stderr
    big = wimu_process(tmp_path / 'in.bag', tmp_path / 'b.bag', *base, '--fused-preset', 'large_bias')
    assert big.returncode == 0 and 'biasClip' not in big.stderr, big.stderr
    assert 'fused preset large_bias (default with the gyro bias estimate up to 6 deg/s)' in big.stderr
    before, after = rmse_after(ch, tmp_path / 'd.bag'), rmse_after(ch, tmp_path / 'b.bag')
    assert after < 2.5 and after < 0.2 * before, (before, after)  # measured 17.4 -> 1.8 deg


def test_prefix_not_in_the_bag_is_a_bad_setting_and_relative_prefixes_resolve_in_the_root(chain, reference,
                                                                                       tmp_path):
    """``--prefix /lab/c`` that the bag does not have: exit 2 (a bad setting; it was exit 1),
    one line naming the option and the bag's prefixes, no OUT. A prefix without the leading '/'
    is relative, resolved in the root namespace by ``--prefix`` and ``--constraint`` alike
    (core.types.normalize_prefix; ``--constraint`` refused it: "must start with '/'"): the same
    bytes as the absolute names."""
    write_lab_bag(tmp_path / 'in', chain)
    r = wimu_process(tmp_path / 'in', tmp_path / 'bad.bag', '--method', 'fused', '--prefix', PA,
                     '--prefix', '/lab/c', '--constraint', SPEC)
    assert r.returncode == 2
    assert r.stderr.splitlines() == [
        f"wimu process: --prefix '/lab/c': not in {tmp_path / 'in'} (no P/imu/data_raw nor sensor_msgs/Imu "
        "P/imu/data); its prefixes: /lab/a, /lab/b"]
    assert not (tmp_path / 'bad.bag').exists()
    rel = wimu_process(tmp_path / 'in', tmp_path / 'rel.bag', '--method', 'fused', '--fused-preset', 'default',
                       '--prefix', 'lab/a', '--prefix', 'lab/b/', '--constraint',
                       'lab/a:lab/b:hinge:0.2,0.9,0.3:-0.4,0.8,0.1')
    assert rel.returncode == 0, rel.stderr
    for p in (PA, PB):
        s_ref, q_ref = outputs(reference, p)
        s, q = outputs(tmp_path / 'rel.bag', p)
        assert len(s) == len(chain.t) and np.array_equal(s, s_ref) and np.array_equal(q, q_ref)
