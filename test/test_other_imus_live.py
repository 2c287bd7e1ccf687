"""Other labs' REP 145 IMUs live: the orientation node's input checks (units, non-finite
numbers, a sensor's own clock) are wimu process's (core.units.SampleCheck, core.clocks),
over real DDS, and the joint states equal `wimu process` of the same messages."""
from __future__ import annotations

import math
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from wimu_ros.bag import writer as wr
from wimu_ros.bag.reader import BagReader
from wimu_ros.core import clocks, units
from wimu_ros.core import twoseg as sc

from conftest import wait_recorded, wait_recording

REPO = Path(__file__).resolve().parent.parent
PA, PB = '/lab/a', '/lab/b'
BOOT = 1234.5
"""s: B's header stamps are seconds since its power-on, from this at the first sample."""
RATE = 25.0
"""Hz of the live test's IMUs: a period (40 ms) long against what a loaded machine makes of a
clock decision live (the node's and the recorder's smallest delivery of the first second
differed by 9 ms once beside a CPU hog at load 11; at 100 Hz, with 4 ms pairs, that paired
B with A's next sample live and not offline)."""
SKEW = 0.015
"""s: the joint merge's max_skew, B's sample is paired with A's of the same instant."""
CLIP = 4.0 * 9.80665
"""m/s^2: A's accelerometer range in the live test's shocks (x at it: clipped)."""
CLIP_SHOCKS = (120, 220, 340, 440)
"""A's samples where a shock starts (three at the range, then its tail)."""


# ---- the rules, one sample at a time and in bulk -------------------------------------------

def _rows(rng, n):
    accel = rng.normal(0.0, 1.0, (n, 3)) + [0.0, 0.0, 9.81]
    gyro = rng.normal(0.0, 0.5, (n, 3))
    mag = rng.normal(0.0, 2e-6, (n, 3)) + [0.0, 2e-5, -4e-5]
    for arr in (accel, gyro, mag):
        bad = rng.random(n) < 0.05
        arr[bad, rng.integers(0, 3, int(bad.sum()))] = rng.choice([np.nan, np.inf, -np.inf], int(bad.sum()))
    return accel, gyro, mag


@pytest.mark.parametrize('seed, scale', [(0, (1.0, 1.0, 1.0)), (1, (9.80665 ** -1, 57.3, 1e6)),
                                         (2, (1.0, 1.0, 1e4)), (3, (1000 / 9.80665, 1.0, 1e9))])
def test_sample_check_one_by_one_equals_bulk(seed, scale):
    """SampleCheck row by row (the node) and in chunks (wimu process): the same rows kept,
    the same counts of dropped samples per field, the same notes in the same words."""
    rng = np.random.default_rng(seed)
    n = 400
    accel, gyro, mag = _rows(rng, n)
    accel, gyro, mag = accel * scale[0], gyro * scale[1], mag * scale[2]
    provided = rng.random(n) > 0.1
    acc_provided = rng.random(n) > 0.05
    stamps = np.arange(n, dtype=np.int64) * 10_000_000 + 5
    one = units.SampleCheck('/x/imu/data_raw', '/x/imu/mag')
    kept = [one.imu(int(s), tuple(a), tuple(g) if p else None, bool(q))
            for s, a, g, p, q in zip(stamps, accel, gyro, provided, acc_provided)]
    kept_mag = [one.mag(int(s), tuple(m)) for s, m in zip(stamps, mag)]
    bulk = units.SampleCheck('/x/imu/data_raw', '/x/imu/mag')
    got, got_mag = [], []
    for a, b in ((0, 7), (7, 19), (19, 150), (150, n)):
        got += bulk.imu_rows(stamps[a:b], accel[a:b], gyro[a:b], provided[a:b], acc_provided[a:b]).tolist()
        got_mag += bulk.mag_rows(stamps[a:b], mag[a:b]).tolist()
    assert got == kept and got_mag == kept_mag
    assert one.dropped == bulk.dropped and one.first_dropped == bulk.first_dropped
    assert one.notes == bulk.notes and one.dropped_notes() == bulk.dropped_notes()
    bad_a = ~np.isfinite(accel).all(axis=1)
    bad_g = provided & ~np.isfinite(gyro).all(axis=1) & ~bad_a
    assert one.dropped == {'linear_acceleration': int(bad_a.sum()), 'angular_velocity': int(bad_g.sum()),
                           'magnetic_field': int((~np.isfinite(mag).all(axis=1)).sum())}
    assert kept == (~(bad_a | bad_g)).tolist()
    said = ' | '.join(one.notes)
    assert ('looks like g (' in said) == (seed == 1) and ('looks like milli-g' in said) == (seed == 3)
    assert ('microtesla' in said) == (seed == 1) and ('gauss' in said) == (seed == 2)
    assert ('nanotesla' in said) == (seed == 3) and ('deg/s' in said) == (seed == 1)
    assert (seed == 0) == (not one.notes)


def test_clock_feed_decides_on_the_samples_wimu_process_does():
    """ClockFeed sample by sample: undecided (the node holds the sensor's samples) until the
    sample stamped LEARN_S (1 s) after its first (at 100 Hz; at most LEARN samples), then the
    shift ClockAligner gives the same samples as a first batch; a 10 Hz sensor there too, on
    the MIN_SAMPLES before it (not after LEARN samples, 20 s); one that pauses is decided on what it sent
    (``settle``: at least MIN_SAMPLES, else nothing); a sensor
    sharing the clock takes the first one's shift; later the smallest receive - stamp of each
    FOLLOW_LIVE samples (a 600 ppm drift followed)."""
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 60.0, 0.01)
    recv = np.round((1.7e9 + t + 0.002 + np.abs(rng.normal(0, 0.003, len(t)))) * 1e9).astype(np.int64)
    own = np.round((BOOT + t * (1 + 600e-6)) * 1e9).astype(np.int64)
    ref = clocks.ClockAligner()
    want = ref.shift('s', own[:2000], recv[:2000])
    live = clocks.ClockAligner()
    feed, twin = clocks.ClockFeed(live, 's'), clocks.ClockFeed(live, 't')
    first = int(np.argmax(own >= own[0] + clocks.LEARN_S * 1e9))
    assert first == 100
    decided = [feed.push(int(s), int(r)) for s, r in zip(own[:first + 1], recv[:first + 1])]
    assert decided == [False] * first + [True] and feed.shift_ns == want
    assert live.notes == ref.notes and 'a clock of its own' in live.notes[0]
    for s, r in zip(own[:first + 1], recv[:first + 1]):
        twin.push(int(s) + 3_000_000, int(r))
    assert twin.shift_ns == want and '(the same clock)' in live.notes[1]
    shifts = []
    d = first + 1
    for s, r in zip(own[d:], recv[d:]):
        feed.push(int(s), int(r))
        shifts.append(feed.shift_ns)
    k = clocks.FOLLOW_LIVE
    assert shifts[k - 2] == want and shifts[k - 1] == int(np.min(recv[d:d + k] - own[d:d + k]))
    last = d + (len(t) - d) // k * k
    assert shifts[-1] == int(np.min(recv[last - k:last] - own[last - k:last]))
    assert abs(shifts[-1] - want + 600e-6 * t[last - k] * 1e9) < 0.004e9      # 600 ppm: 33 ms followed
    assert 'the pairing followed it' in feed.drift_note()
    slow = clocks.ClockFeed(clocks.ClockAligner(), 'slow')
    ten = np.arange(0, 400, 10)
    pushed = [slow.push(int(own[k]), int(recv[k])) for k in ten]
    m = clocks.MIN_SAMPLES
    assert pushed.index(True) == m and slow.shift_ns == int(np.min(recv[ten[:m]] - own[ten[:m]]))
    assert clocks.ClockAligner().shift('slow', own[ten], recv[ten]) == slow.shift_ns
    paused = clocks.ClockFeed(clocks.ClockAligner(), 'p')
    assert not any(paused.push(int(own[j]), int(recv[j])) for j in range(30))
    paused.settle()
    assert paused.shift_ns == clocks.ClockAligner().shift('p', own[:30], recv[:30]) == int(np.min(recv[:30] - own[:30]))
    few = clocks.ClockFeed(clocks.ClockAligner(), 'f')
    for j in range(m - 1):
        few.push(int(own[j]), int(recv[j]))
    few.settle()
    assert few.shift_ns is None and few.clock is None
    assert not any(few.push(int(own[j]), int(recv[j])) for j in range(m - 1, 2 * m - 2))  # a window again


def test_a_stalled_receiver_is_still_a_receive_clock():
    """The first window's last 40 samples received 0.4 s late at once (a node stalled beside a
    CPU hog): still the receive clock, the sensor moved by its smallest offset (the spans'
    ratio said 'no receive clock' here and left it 3 s off); receive times that do not
    advance (every log time the moment a converted bag was written) are still none."""
    t = np.arange(0.0, 2.0, 0.01)
    own = np.round((BOOT + t) * 1e9).astype(np.int64)
    recv = np.round((1.7e9 + t + 0.001) * 1e9).astype(np.int64)
    recv[60:100] = recv[100]
    recv[60:100] += 400_000_000
    ca = clocks.ClockAligner()
    assert ca.shift('s', own, recv) == int(np.min(recv[:100] - own[:100])) and 'a clock of its own' in ca.notes[0]
    flat = clocks.ClockAligner()
    assert flat.shift('f', own, np.full(len(t), int(1.7e18))) == 0 and 'no receive clock' in flat.notes[0]


def test_receive_time_with_use_sim_time_is_the_ros_clock():
    """``with_receive_time`` with the node's clock (use_sim_time): the ROS clock's time at the
    take (a replay's /clock), and the middleware's received_timestamp while that clock is at 0
    (no /clock yet); without it always the received_timestamp. Both call forms (the Python
    executors' two arguments, the EventsExecutor's one tuple)."""
    from rclpy.clock import ROSClock
    from rclpy.time import Time

    from wimu_ros.nodes.params import with_receive_time

    clock = ROSClock()
    clock._set_ros_time_is_active(True)  # what use_sim_time:=true does to the node's clock
    got, plain = [], []
    sim_cb = with_receive_time(lambda raw, ns: got.append((raw, ns)), clock)
    sys_cb = with_receive_time(lambda raw, ns: plain.append((raw, ns)))
    info = {'received_timestamp': 1_797_000_000_123_456_789}
    sim_cb(b'a', info)
    sys_cb(b'a', info)
    clock.set_ros_time_override(Time(nanoseconds=1_797_000_000_000_000_000 - 3600 * 10**9 + 7))
    sim_cb((b'b', info))
    sys_cb((b'b', info))
    assert got == [(b'a', info['received_timestamp']), (b'b', 1_797_000_000_000_000_000 - 3600 * 10**9 + 7)]
    assert plain == [(b'a', info['received_timestamp']), (b'b', info['received_timestamp'])]


# ---- the nodes over DDS --------------------------------------------------------------------

PUBLISHER = r'''
"""Two REP 145 IMUs' drivers, as another lab's: A stamps on the host clock, B on its own
(seconds since power-on); mag then data_raw per sample, B first, in real time."""
import sys, time
import numpy as np
import rclpy
from sensor_msgs.msg import Imu, MagneticField
from wimu_ros.nodes.qos import QOS, wait_for_acks

d = np.load(sys.argv[1])
boot = float(sys.argv[2])
period = int(round(1e9 / float(sys.argv[3])))
rclpy.init()
node = rclpy.create_node('other_lab_driver')
pubs = {p: (node.create_publisher(Imu, f'{p}/imu/data_raw', QOS), node.create_publisher(MagneticField, f'{p}/imu/mag', QOS))
        for p in ('/lab/a', '/lab/b')}
deadline = time.monotonic() + 120
while any(i.get_subscription_count() < 2 or m.get_subscription_count() < 2 for i, m in pubs.values()):
    assert time.monotonic() < deadline, 'no subscribers'
    time.sleep(0.05)
time.sleep(1.0)
start = time.time_ns() + 200_000_000
for k in range(len(d['t'])):
    at = start + k * period
    wait = (at - time.time_ns()) * 1e-9
    if wait > 0:
        time.sleep(wait)
    for p, own in (('/lab/b', int(round((boot + d['t'][k]) * 1e9))), ('/lab/a', at)):
        s = p[-1]
        mag = MagneticField()
        mag.header.stamp.sec, mag.header.stamp.nanosec = divmod(own, 1_000_000_000)
        mag.header.frame_id = f'imu_{s}'
        mag.magnetic_field.x, mag.magnetic_field.y, mag.magnetic_field.z = map(float, d[f'mag_{s}'][k])
        imu = Imu()
        imu.header = mag.header
        imu.orientation_covariance[0] = -1.0
        imu.angular_velocity.x, imu.angular_velocity.y, imu.angular_velocity.z = map(float, d[f'gyr_{s}'][k])
        imu.linear_acceleration.x, imu.linear_acceleration.y, imu.linear_acceleration.z = map(float, d[f'acc_{s}'][k])
        pubs[p][1].publish(mag)
        pubs[p][0].publish(imu)
late = wait_for_acks([q for pair in pubs.values() for q in pair], 30.0)
print('published', len(d['t']), 'late', late, flush=True)
node.destroy_node()
rclpy.shutdown()
'''


def _start(args, env):
    return subprocess.Popen([sys.executable, *args], env=env, cwd=str(REPO), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _stop(procs, timeout: float = 30.0):
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    out = []
    for p in procs:
        try:
            out.append(p.communicate(timeout=timeout))
        except subprocess.TimeoutExpired:
            p.kill()
            out.append(p.communicate())
    return out


def _stop_all(nodes, rec, tmp_path: Path) -> tuple[str, str]:
    """The recorder stopped first (its bag closed), then the nodes; the orientation node's and
    the joint_angles node's stderr (the former also in orientation.log)."""
    _stop([rec], 60.0)
    (_, o_err), (_, j_err) = _stop(nodes)
    (tmp_path / 'orientation.log').write_text(o_err)
    return o_err, j_err


def _imu_data(path: Path, prefix: str):
    with BagReader(path) as bag:
        rows = [(wr.stamp_ns(m.header), (m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w),
                 m.orientation_covariance[0]) for _, _, _, m in bag.messages([f'{prefix}/imu/data'])]
    return (np.array([r[0] for r in rows], np.int64), np.array([r[1] for r in rows]), np.array([r[2] for r in rows]))


def _joints(path: Path):
    with BagReader(path) as bag:
        rows = [(wr.stamp_ns(m.header), np.asarray(m.position)) for _, _, _, m in bag.messages(['/arm/joint_states'])]
    return np.array([r[0] for r in rows], np.int64), np.array([r[1] for r in rows])


def _raw_stamps(path: Path, topic: str) -> np.ndarray:
    with BagReader(path) as bag:
        return np.array([wr.stamp_ns(m.header) for _, _, _, m in bag.messages([topic])], np.int64)


def _process(bag: Path, out: Path) -> subprocess.CompletedProcess:
    """`wimu process` of ``bag`` with the live nodes' settings (fused, A and B, the joint merge)."""
    r = subprocess.run([sys.executable, '-m', 'wimu_ros.cli', 'process', str(bag), str(out),
                        '--method', 'fused', '--rate', str(RATE), '--prefix', PA, '--prefix', PB,
                        '--shoulder-sensor', 'a', '--elbow-sensor', 'b', '--max-skew', str(SKEW)],
                       capture_output=True, text=True, timeout=600, cwd=str(REPO))
    assert r.returncode == 0, r.stderr
    return r


def test_other_lab_imus_live_equal_wimu_process(tmp_path, ros_env):
    """Another lab's two REP 145 IMUs published live by a plain rclpy driver process: A on the
    host clock, B stamped in seconds since its power-on with its field in microtesla, a few
    NaN/inf samples in A's gyro, B's accel and A's field. The orientation node (method fused,
    ``prefixes``) and the joint_angles node, each in its own process, recorded together with
    the inputs by ``wimu record`` (whose log times are the receive times, as the node's clock
    rule takes them). Then `wimu process` of that recording: the same warnings (units word
    for word; the clock's offset within SKEW), every orientation and joint state the same
    (1e-9 rad, in order; B's stamps moved onto the receive clock by the node's and by the
    offline shift, microseconds to milliseconds apart: two processes' receive times; the joint
    merge pairs within SKEW), nothing NaN, and /diagnostics saying each sensor's input state
    with its counts. A's accelerometer clips at +4 g on x in four shocks (core.saturation):
    the same samples kept out of the tilt live and offline (the orientations equal), one WARN
    live and a /diagnostics WARN with the counts, one `wimu process` warning with the spans."""
    ch = sc.make_chain('hinge', duration=20.0, rate_hz=RATE, seed=4, axis_a=(0.2, 0.9, 0.3), axis_b=(-0.4, 0.8, 0.1))
    n = len(ch.t)
    gyr_a, acc_b, mag_a = ch.gyr_a.copy(), ch.acc_b.copy(), ch.mag_a.copy()
    gyr_a[[100, 101, 330]] = [[np.nan, 0.0, 0.0], [0.0, np.inf, 0.0], [0.0, 0.0, np.nan]]
    acc_b[[150, 420]] = [[np.nan, np.nan, np.nan], [0.0, -np.inf, 9.8]]
    mag_a[[200, 201, 202]] = np.nan
    acc_a = ch.acc_a.copy()
    for k in CLIP_SHOCKS:  # three samples at the range, then the shock's tail
        acc_a[k:k + 3, 0] = CLIP
        acc_a[k + 3, 0] = 20.0
    data = tmp_path / 'chain.npz'
    np.savez(data, t=ch.t, gyr_a=gyr_a, gyr_b=ch.gyr_b, acc_a=acc_a, acc_b=acc_b, mag_a=mag_a,
             mag_b=ch.mag_b * 1e6)
    script = tmp_path / 'other_lab_driver.py'
    script.write_text(PUBLISHER)
    rec_path = tmp_path / 'live.bag'
    orient = ['-m', 'wimu_ros.nodes.orientation', '--ros-args', '-p', f'prefixes:=["{PA}","{PB}"]',
              '-p', 'method:=fused', '-p', f'rate_hz:={RATE}']
    joints = ['-m', 'wimu_ros.nodes.joint_angles', '--ros-args', '-p', 'namespace:=/lab', '-p', 'shoulder_sensor:=a',
              '-p', 'elbow_sensor:=b', '-p', 'method:=fused', '-p', f'max_skew:={SKEW}']
    nodes = [_start(orient, ros_env), _start(joints, ros_env)]
    rec = _start(['-m', 'wimu_ros.cli', 'record', str(rec_path), '--topics', '/lab/*', '/arm/joint_states',
                  '/diagnostics'], ros_env)
    try:
        wait_recording(rec, {f'{p}/imu/{t}' for p in (PA, PB) for t in ('data_raw', 'mag', 'data')}
                       | {'/arm/joint_states'})
        pub = subprocess.run([sys.executable, str(script), str(data), str(BOOT), str(RATE)], env=ros_env, cwd=str(REPO),
                             capture_output=True, text=True, timeout=300)
        assert pub.returncode == 0 and f'published {n} late []' in pub.stdout, pub.stderr
        least = n - 10
        wait_recorded(rec_path, {f'{PA}/imu/data': least, f'{PB}/imu/data': least, '/arm/joint_states': least},
                      quiet=5.0, alive=lambda: rec.poll() is None)
        time.sleep(2.5)  # two more /diagnostics after the last sample
    finally:
        o_err, j_err = _stop_all(nodes, rec, tmp_path)
    offline = tmp_path / 'offline.bag'
    r = _process(rec_path, offline)
    off_warn = [ln.split('warning: ', 1)[1] for ln in r.stderr.splitlines() if 'warning: ' in ln]
    live_warn = [ln.split(']: ', 1)[1] for ln in o_err.splitlines() if '[WARN]' in ln and ']: ' in ln]
    # units: word for word
    mag_note = [w for w in off_warn if w.startswith(f'{PB}/imu/mag: magnetic_field norm')]
    assert len(mag_note) == 1 and 'it looks like microtesla' in mag_note[0] and mag_note[0] in live_warn, o_err
    # the clock: B moved, A not; the offsets the same but for the two processes' receive times
    clock = re.compile(r'(/lab/\w)/imu/data_raw: header\.stamp ([\d.]+) s behind the receive times \(a clock of its '
                       r'own\): paired with the other sensors on the receive clock \(its stamps moved by \+([\d.]+) s')
    lc = [clock.match(w) for w in live_warn if clock.match(w)]
    oc = [clock.match(w) for w in off_warn if clock.match(w)]
    assert [m.group(1) for m in lc] == [m.group(1) for m in oc] == [PB], (o_err, r.stderr)
    assert abs(float(lc[0].group(2)) - float(oc[0].group(2))) <= SKEW
    # NaN / inf: live says each field's first, offline each field's count; the same fields
    live_nf = sorted((w.split(':')[0], w.split(': ')[1].split(' not finite')[0]) for w in live_warn
                     if 'not finite (NaN or inf)' in w)
    off_nf = {(w.split(':')[0], w.split(': ')[1].split(' not finite')[0]): w for w in off_warn
              if 'not finite (NaN or inf)' in w}
    assert live_nf == sorted(off_nf) == sorted([(f'{PA}/imu/data_raw', 'angular_velocity'), (f'{PA}/imu/mag',
                                                'magnetic_field'), (f'{PB}/imu/data_raw', 'linear_acceleration')])
    assert ' in 3 samples' in off_nf[(f'{PA}/imu/data_raw', 'angular_velocity')]
    assert ' in 2 samples' in off_nf[(f'{PB}/imu/data_raw', 'linear_acceleration')]
    assert len(live_warn) == len(set(live_warn)), live_warn    # each once
    # the clips: A's only; live once at the first, offline with the counts and the four shocks
    clip_live = [w for w in live_warn if 'accelerometer saturated' in w]
    assert clip_live == [f'{PA}/imu/data_raw: the accelerometer saturated (an axis at its range, x +39.23 m/s^2 '
                         '(up to 4.00 g)): such samples and the rest of their shocks are not used for the tilt (the '
                         'gyroscope alone turns the orientation there); counts on /diagnostics (wimu accelerometer '
                         f'{PA}/imu/data_raw)'], o_err
    clip_off = [w for w in off_warn if 'accelerometer saturated' in w]
    t = ch.t - ch.t[0]
    spans = ', '.join(f'{t[k + (2 if i == 0 else 0)]:.2f}-{t[k + 3]:.2f} s' for i, k in enumerate(CLIP_SHOCKS))
    assert clip_off == [f'{PA}/imu/data_raw: the accelerometer saturated: 10 samples with an axis at its range '
                        f'(x +39.23 m/s^2 (up to 4.00 g)) in 4 shocks ({spans} after the first sample); those and 4 '
                        'more in the same shocks were not used for the tilt (the gyroscope alone turned the '
                        'orientation there)'], r.stderr
    # orientations: the same samples in the same order, the same numbers, none NaN
    raw_b = _raw_stamps(rec_path, f'{PB}/imu/data_raw')
    assert len(raw_b) == n and raw_b[0] == round(BOOT * 1e9)
    for p, dropped in ((PA, 3), (PB, 2)):
        sl, ql, cl = _imu_data(rec_path, p)
        so, qo, co = _imu_data(offline, p)
        assert len(so) == n - dropped and len(sl) == len(so), (p, len(sl), len(so))
        np.testing.assert_allclose(ql, qo, rtol=0, atol=1e-9)
        assert np.all(np.isfinite(ql)) and np.array_equal(cl, co)
        if p == PB:   # on the receive clock, live and offline a few microseconds apart
            assert abs(int(sl[0]) - time.time_ns()) < 600e9 and np.all(np.abs(sl - so) < SKEW * 1e9)
            kept = np.setdiff1d(raw_b, [raw_b[150], raw_b[420]])
            assert len(set((so - kept).tolist())) == 1 and len(set((sl - kept).tolist())) == 1  # no follow in 20 s
        else:
            assert np.array_equal(sl, so)
    jl_t, jl = _joints(rec_path)
    jo_t, jo = _joints(offline)
    assert len(jl) == len(jo) >= n - 10 and np.all(np.abs(jl_t - jo_t) < SKEW * 1e9)
    np.testing.assert_allclose(jl, jo, rtol=0, atol=1e-9)
    assert np.all(np.isfinite(jl))
    # /diagnostics: each sensor's input, WARN with what is wrong, the counts
    with BagReader(rec_path) as bag:
        st = {}
        for _, _, _, m in bag.messages(['/diagnostics']):
            for s in m.status:
                if s.name.startswith(('wimu input ', 'wimu accelerometer ')):
                    st[s.name] = (s.level, s.message, {kv.key: kv.value for kv in s.values})
    clip = st.pop(f'wimu accelerometer {PA}/imu/data_raw')
    assert clip[0] == 1 and clip[1] == clip_off[0] and not any(k.startswith('wimu accelerometer') for k in st)
    assert clip[2] == {'accel_clipped': '10', 'accel_skipped': '14', 'shocks': '4'}
    a, b = st[f'wimu input {PA}'], st[f'wimu input {PB}']
    assert a[0] == b[0] == 1
    assert a[2]['clock'] == 'receive clock' and a[2]['stamp_shift_s'] == '0.000000'
    assert a[2]['dropped_angular_velocity'] == '3' and a[2]['dropped_magnetic_field'] == '3'
    assert b[2]['clock'] == 'own clock' and b[2]['dropped_linear_acceleration'] == '2' and b[2]['unit_notes'] == '1'
    shift = float(b[2]['stamp_shift_s'])
    assert abs(shift - (time.time() - BOOT)) < 600 and abs(shift - float(oc[0].group(3))) < SKEW
    assert 'microtesla' in b[1] and 'a clock of its own' in b[1] and 'not finite' in b[1]
    assert math.isfinite(float(a[2]['clock_offset_s']))
    assert '[WARN]' not in j_err and 'Traceback' not in o_err + j_err, (o_err, j_err)


HOUR_AGO_S = 3600.0
"""s: the replayed recording's age: its header stamps and log times this far in the past."""


def _hour_old_recording(path: Path, ch) -> int:
    """Another lab's two host-stamped IMUs recorded an hour ago (header stamps on the host
    clock, log times 2-3 ms after them): mag then data_raw per sample, B first. Returns the
    first stamp (ns)."""
    t0 = time.time_ns() - int(HOUR_AGO_S * 1e9)
    period = int(round(1e9 / RATE))
    with wr.BagWriter(path) as bag:
        for k in range(len(ch.t)):
            at = t0 + k * period
            for s in ('b', 'a'):
                p = f'/lab/{s}'
                bag.write(f'{p}/imu/mag', wr.MAG, at + 2_000_000,
                          wr.mag_msg(at, f'imu_{s}', getattr(ch, f'mag_{s}')[k]))
                bag.write(f'{p}/imu/data_raw', wr.IMU, at + 2_500_000 + 100_000 * (s == 'a'),
                          wr.imu_msg(at, f'imu_{s}', getattr(ch, f'acc_{s}')[k], getattr(ch, f'gyr_{s}')[k]))
    return t0


@pytest.mark.parametrize('sim_time', [True, False], ids=['use_sim_time', 'system_time'])
def test_replay_with_clock_and_use_sim_time_keeps_the_recordings_times(tmp_path, ros_env, sim_time):
    """A recording of another lab's two host-stamped IMUs made an hour ago, replayed by `wimu
    play --clock` into the orientation (``prefixes``, fused) and joint_angles nodes, each in
    its own process, recorded by `wimu record`. With use_sim_time:=true the node's receive
    times are the replay's /clock (the bag's log times, what `wimu process` decides on):
    every imu/data and joint stamp is the recording's own, no clock WARN, and orientations
    and joints equal `wimu process` of the same bag to 1e-9 rad. Without use_sim_time the
    receive times are the system's: both sensors' stamps moved by about an hour (the same
    shift, one clock), and the WARN of each says the replay wants --clock and use_sim_time."""
    ch = sc.make_chain('hinge', duration=10.0, rate_hz=RATE, seed=5, axis_a=(0.2, 0.9, 0.3), axis_b=(-0.4, 0.8, 0.1))
    n = len(ch.t)
    bag = tmp_path / 'hour_old.bag'
    t0 = _hour_old_recording(bag, ch)
    sim = ['-p', f'use_sim_time:={str(sim_time).lower()}']
    orient = ['-m', 'wimu_ros.nodes.orientation', '--ros-args', '-p', f'prefixes:=["{PA}","{PB}"]',
              '-p', 'method:=fused', '-p', f'rate_hz:={RATE}', *sim]
    joints = ['-m', 'wimu_ros.nodes.joint_angles', '--ros-args', '-p', 'namespace:=/lab', '-p', 'shoulder_sensor:=a',
              '-p', 'elbow_sensor:=b', '-p', 'method:=fused', '-p', f'max_skew:={SKEW}', *sim]
    rec_path = tmp_path / 'live.bag'
    nodes = [_start(orient, ros_env), _start(joints, ros_env)]
    rec = _start(['-m', 'wimu_ros.cli', 'record', str(rec_path), '--topics', '/lab/*/imu/data', '/arm/joint_states'],
                 ros_env)
    played_at = None
    try:
        wait_recording(rec, {f'{p}/imu/data' for p in (PA, PB)} | {'/arm/joint_states'})
        played_at = time.time_ns()
        play = subprocess.run([sys.executable, '-m', 'wimu_ros.cli', 'play', str(bag), '--clock',
                               '--wait-for-subscribers', '120'], env=ros_env, cwd=str(REPO),
                              capture_output=True, text=True, timeout=300)
        assert play.returncode == 0 and 'short of' not in play.stderr, play.stderr
        wait_recorded(rec_path, {f'{PA}/imu/data': n, f'{PB}/imu/data': n, '/arm/joint_states': n - 5},
                      quiet=5.0, alive=lambda: rec.poll() is None)
    finally:
        o_err, j_err = _stop_all(nodes, rec, tmp_path)
    offline = tmp_path / 'offline.bag'
    r = _process(bag, offline)
    assert 'a clock of its own' not in r.stderr, r.stderr  # the log times: host-stamped, nothing moved offline
    raw = _raw_stamps(bag, f'{PA}/imu/data_raw')
    assert len(raw) == n and raw[0] == t0
    live_warn = [ln.split(']: ', 1)[1] for ln in o_err.splitlines() if '[WARN]' in ln and ']: ' in ln]
    shifts = []
    for p in (PA, PB):
        sl, ql, cl = _imu_data(rec_path, p)
        so, qo, co = _imu_data(offline, p)
        assert len(sl) == len(so) == n, (p, len(sl), len(so))
        assert np.array_equal(so, raw)
        np.testing.assert_allclose(ql, qo, rtol=0, atol=1e-9)
        assert np.all(np.isfinite(ql)) and np.array_equal(cl, co)
        assert len(set((sl - raw).tolist())) == 1  # one shift for the whole 10 s
        shifts.append(int(sl[0] - raw[0]))
    jl_t, jl = _joints(rec_path)
    jo_t, jo = _joints(offline)
    assert len(jl) == len(jo) >= n - 5
    np.testing.assert_allclose(jl, jo, rtol=0, atol=1e-9)
    assert np.all(np.isfinite(jl))
    clock_warn = [w for w in live_warn if 'a clock of its own' in w]
    if sim_time:
        assert shifts == [0, 0] and np.array_equal(jl_t, jo_t), (shifts, o_err)
        assert not clock_warn and not any('receive' in w for w in live_warn), o_err
    else:
        # moved onto the system clock: by the recording's age and the wait before the play
        assert shifts[0] == shifts[1], shifts
        lo, hi = (played_at - t0) * 1e-9, (time.time_ns() - t0) * 1e-9
        assert lo - 1.0 < shifts[0] * 1e-9 < hi, (shifts, lo, hi)
        assert shifts[0] * 1e-9 > HOUR_AGO_S and np.array_equal(jl_t - jo_t, np.full(len(jl_t), shifts[0]))
        assert [w.split(':')[0] for w in clock_warn] == [f'{PB}/imu/data_raw', f'{PA}/imu/data_raw'] or \
            [w.split(':')[0] for w in clock_warn] == [f'{PA}/imu/data_raw', f'{PB}/imu/data_raw'], o_err
        for w in clock_warn:
            assert w.endswith('; if this is a replay, play it with --clock (wimu play or ros2 bag play) and run '
                              "the nodes with use_sim_time:=true to keep the recording's times"), w
        assert sum('(the same clock)' in w for w in clock_warn) == 1, clock_warn
    assert '[WARN]' not in j_err and 'Traceback' not in o_err + j_err, (o_err, j_err)
