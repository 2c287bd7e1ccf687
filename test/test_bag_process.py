"""Simulated bags, `wimu process`, `wimu plot`, and play -> live nodes -> record."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from rosbags.rosbag1 import Writer as Writer1
from rosbags.typesys import Stores, get_typestore

from wimu_ros.bag import writer as wr
from wimu_ros.bag.processor import AlignmentError, ProcessOptions, process
from wimu_ros.bag.reader import BagReader
from wimu_ros.bag.simulated import write_session
from wimu_ros.core import arm
from wimu_ros.core.mounting import Alignment, Posture, PostureWindow
from wimu_ros.core.mounting import load as load_mounting
from wimu_ros.core.orientation import make_method
from wimu_ros.core.pairing import DtRule
from wimu_ros.core.pipeline import run_core_pipeline
from wimu_ros.core.simulate import simulate_session
from wimu_ros.core.settings import SettingError

from conftest import play_through_nodes

BAGS = Path(__file__).resolve().parent.parent / 'bags'
FREE = BAGS / 'free_10s.bag'
SENSOR_TOPICS = ['/wimu/upper_arm/imu/data_raw', '/wimu/upper_arm/imu/mag',
                 '/wimu/forearm/imu/data_raw', '/wimu/forearm/imu/mag']


def joint_series(path: Path, topic: str) -> dict[int, np.ndarray]:
    """stamp ns -> positions of the last message with that stamp."""
    with BagReader(path) as bag:
        return {wr.stamp_ns(m.header): np.asarray(m.position) for _, _, _, m in bag.messages([topic])}


def topic_counts(path: Path) -> dict[str, int]:
    with BagReader(path) as bag:
        return {t: i.count for t, i in bag.topics.items()}


def test_simulated_bag_is_what_the_driver_publishes(tmp_path):
    counts = topic_counts(FREE)
    for topic in SENSOR_TOPICS + ['/reference/joint_states']:
        assert counts[topic] == 200, topic
    with BagReader(FREE) as bag:
        for topic, _, t, m in bag.messages(['/wimu/forearm/imu/data_raw', '/reference/joint_states']):
            assert wr.stamp_ns(m.header) == t
            if topic.endswith('data_raw'):
                assert m.header.frame_id == 'forearm' and m.orientation_covariance[0] == -1.0
                assert m.angular_velocity_covariance[0] == -1.0  # no gyro in 0x80 packets
                assert 8.0 < np.linalg.norm([m.linear_acceleration.x, m.linear_acceleration.y,
                                             m.linear_acceleration.z]) < 12.0
            else:
                assert m.name == arm.joint_names('right')
    # regenerating with the same arguments gives the same bytes
    session = simulate_session('free', 10.0, 20.0, 2, seed=2)
    write_session(tmp_path / 'again.bag', session)
    with BagReader(FREE) as a, BagReader(tmp_path / 'again.bag') as b:
        assert [x[1:] for x in a.raw_messages()] == [x[1:] for x in b.raw_messages()]


def test_fast_simulated_bag_is_decoded_in_the_6g_range(tmp_path):
    """The fast protocols simulate 6 g accelerometers; the bag's sensor topics are what a
    driver set to accel_range 6g publishes: 1 g at rest (the 1.5 g defaults give 0.25 g)."""
    session = simulate_session('elevation', 4.0, 100.0, 2, speed='fast', seed=3)
    write_session(tmp_path / 'fast.bag', session, raw=False)
    with BagReader(tmp_path / 'fast.bag') as bag:
        acc = np.array([[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z]
                        for _, _, _, m in bag.messages(['/wimu/upper_arm/imu/data_raw'])])
    rest = np.linalg.norm(acc[:100], axis=1)   # the fast protocols start with 3 s at rest
    assert len(acc) == 400 and abs(np.median(rest) - 9.81) < 0.3, np.median(rest)


def test_process_from_raw_packets_reproduces_the_sensor_topics(tmp_path):
    with BagReader(FREE) as bag:
        raws = [m for _, _, _, m in bag.messages(['/wimu/raw'])]
    assert len(raws) == 400 and raws[1].node_id == 2 and raws[1].header.frame_id == 'forearm'
    assert len(raws[0].payload) == 15 and raws[0].has_mag and not raws[0].has_gyro
    a, b = tmp_path / 'si.bag', tmp_path / 'raw.bag'
    process(FREE, a, ProcessOptions())
    report = process(FREE, b, ProcessOptions(from_raw=True))
    assert set(SENSOR_TOPICS) <= set(report.replaced)
    # same values; stamps go through float seconds (driver rule), so within a microsecond
    with BagReader(FREE) as src, BagReader(b) as out:
        for topic in SENSOR_TOPICS:
            x = [m for _, _, _, m in src.messages([topic])]
            y = [m for _, _, _, m in out.messages([topic])]
            assert len(x) == len(y) == 200
            field = 'magnetic_field' if topic.endswith('mag') else 'linear_acceleration'
            for m, n in zip(x, y):
                assert abs(wr.stamp_ns(m.header) - wr.stamp_ns(n.header)) < 1000
                assert getattr(m, field) == getattr(n, field)
    ja, jb = joint_series(a, '/arm/joint_states'), joint_series(b, '/arm/joint_states')
    assert len(ja) == len(jb) == 200
    np.testing.assert_array_equal(np.array([ja[k] for k in sorted(ja)]), np.array([jb[k] for k in sorted(jb)]))


def node_like_joint_angles(path: Path, method: str, rate_hz: float = 20.0) -> dict[int, np.ndarray]:
    """What the live nodes compute, one message at a time with update(), from the bag."""
    methods = {s: make_method(method) for s in ('upper_arm', 'forearm')}
    dts = {s: DtRule(rate_hz) for s in methods}
    mags: dict[tuple[str, int], np.ndarray] = {}
    latest: dict[str, np.ndarray] = {}
    out = {}
    with BagReader(path) as bag:
        for topic, _, _, m in bag.messages(SENSOR_TOPICS):
            sensor = topic.split('/')[2]
            stamp = wr.stamp_ns(m.header)
            v = m.magnetic_field if topic.endswith('mag') else m.linear_acceleration
            vec = np.array([v.x, v.y, v.z])
            if topic.endswith('mag'):
                mags[(sensor, stamp)] = vec
                continue
            res = methods[sensor].update(vec, mags.pop((sensor, stamp)), None, dts[sensor](stamp * 1e-9))
            if method == 'paper':
                latest[sensor] = np.array([res.pitch, res.yaw, res.roll])
            elif res.valid:
                latest[sensor] = res.quat
            if len(latest) == 2:
                fn = arm.paper_joint_angles if method == 'paper' else arm.joint_angles
                out[stamp] = fn(latest['upper_arm'], latest['forearm'])
    return out


@pytest.mark.parametrize('method', ['ecompass', 'paper'])
def test_process_matches_streaming_nodes_and_reference(tmp_path, method):
    out = tmp_path / 'out.bag'
    report = process(FREE, out, ProcessOptions(method=method, chunk=64))
    counts = topic_counts(out)
    # everything in is out, plus one orientation per sample and one joint state per stamp
    for topic, n in topic_counts(FREE).items():
        assert counts[topic] == n, topic
    assert report.read == report.copied == sum(topic_counts(FREE).values())
    for s in ('upper_arm', 'forearm'):
        assert counts[f'/wimu/{s}/imu/data'] == counts[f'/wimu/{s}/rpy'] == 200
    assert counts['/arm/joint_states'] == 200
    est = joint_series(out, '/arm/joint_states')
    live = node_like_joint_angles(FREE, method)
    assert sorted(est) == sorted(live)
    for stamp, angles in live.items():
        np.testing.assert_allclose(est[stamp], angles, atol=1e-9, rtol=0)
    if method == 'ecompass':
        ref = joint_series(out, '/reference/joint_states')
        err = np.array([est[s] - ref[s] for s in sorted(est)][10:])
        rms = np.degrees(np.sqrt((err ** 2).mean(axis=0)))
        assert np.all(rms < 5.0), rms


def test_process_any_rep145_imu_from_ros1_bag(tmp_path):
    store1 = get_typestore(Stores.ROS1_NOETIC)
    T = store1.types
    path = tmp_path / 'phone.bag'
    hdr = lambda k: T['std_msgs/msg/Header'](seq=k, stamp=T['builtin_interfaces/msg/Time'](sec=100, nanosec=k * 10_000_000), frame_id='imu')  # noqa: E731
    V = T['geometry_msgs/msg/Vector3']
    with Writer1(path) as w:
        ci = w.add_connection('/imu/data_raw', 'sensor_msgs/msg/Imu', typestore=store1)
        cm = w.add_connection('/imu/mag', 'sensor_msgs/msg/MagneticField', typestore=store1)
        for k in range(40):
            t = 100_000_000_000 + k * 10_000_000
            mag = T['sensor_msgs/msg/MagneticField'](header=hdr(k), magnetic_field=V(x=0.0, y=3e-5, z=-4e-5),
                                                      magnetic_field_covariance=np.zeros(9))
            imu = T['sensor_msgs/msg/Imu'](header=hdr(k), orientation=T['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0),
                                           orientation_covariance=np.r_[-1.0, np.zeros(8)],
                                           angular_velocity=V(x=0.0, y=0.0, z=0.0), angular_velocity_covariance=np.zeros(9),
                                           linear_acceleration=V(x=0.0, y=0.0, z=9.81), linear_acceleration_covariance=np.zeros(9))
            w.write(cm, t, store1.serialize_ros1(mag, 'sensor_msgs/msg/MagneticField'))
            w.write(ci, t, store1.serialize_ros1(imu, 'sensor_msgs/msg/Imu'))
    out = tmp_path / 'out.bag'
    report = process(path, out, ProcessOptions(prefixes=['/'], rate_hz=100.0))
    assert report.pairs == {'imu': 40}
    assert any('no joint angles' in n for n in report.notes)
    counts = topic_counts(out)
    assert counts == {'/imu/data_raw': 40, '/imu/mag': 40, '/imu/data': 40, '/rpy': 40}
    with BagReader(out) as bag:
        q = [m.orientation for _, _, _, m in bag.messages(['/imu/data'])][-1]
    # flat, z up, field north: the sensor frame is ENU, the identity
    np.testing.assert_allclose([q.x, q.y, q.z, abs(q.w)], [0, 0, 0, 1], atol=1e-12)
    with pytest.raises(SettingError) as e:  # a bad setting (exit 2): the option and the bag's prefixes
        process(path, tmp_path / 'x.bag', ProcessOptions(prefixes=['/wimu/nothing']))
    assert str(e.value) == (f"--prefix '/wimu/nothing': not in {path} (no P/imu/data_raw nor sensor_msgs/Imu "
                            "P/imu/data); its prefixes: /")
    assert not (tmp_path / 'x.bag').exists()


def test_plot_writes_one_png_per_joint(tmp_path):
    out = tmp_path / 'p.bag'
    process(FREE, out, ProcessOptions())
    proc = subprocess.run([sys.executable, '-m', 'wimu_ros.cli', 'plot', str(out), '--out',
                           str(tmp_path / 'png')], capture_output=True, text=True, timeout=120,
                          cwd=str(BAGS.parent))
    assert proc.returncode == 0, proc.stderr
    files = sorted((tmp_path / 'png').glob('*.png'))
    assert [f.stem for f in files] == sorted(arm.joint_names('right'))
    for f in files:
        assert f.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_play_nodes_record_loses_nothing_and_matches_process(tmp_path, ros_env):
    """bag -> wimu play -> orientation + joint_angles nodes -> wimu record: compared offline."""
    rec_path = tmp_path / 'live.bag'
    # max_skew: join the two sensors' samples of the same stamp only (the simulated sensors
    # sample together), so each stamp gives one joint state, whatever order DDS delivers in
    # a second joint_angles node captures the mounting over the first second (the slow free
    # motion moves, hence the motion limit) and publishes aligned angles on its own topic
    live_mounting = tmp_path / 'live_mounting.yaml'
    aligned = ['max_skew:=0.001', 'reference_window:=[0.0,1.0]', 'reference_max_motion_deg:=45.0',
               f'mounting_file:={live_mounting}']
    nodes = [['wimu_ros.nodes.orientation', '--ros-args', '-p', 'publish_rpy:=always'],
             ['wimu_ros.nodes.joint_angles', '--ros-args', '-p', 'max_skew:=0.001'],
             ['wimu_ros.nodes.joint_angles', '--ros-args', '-r', '__node:=wimu_joint_angles_aligned',
              '-r', '/arm/joint_states:=/arm/aligned/joint_states', *sum((['-p', a] for a in aligned), [])]]
    # the recorder subscribes to the nodes' outputs before anything is played
    wanted = {'/arm/joint_states', '/arm/aligned/joint_states', '/wimu/upper_arm/rpy', '/wimu/forearm/rpy',
              '/wimu/upper_arm/imu/data', '/wimu/forearm/imu/data'}
    play_through_nodes(FREE, rec_path, nodes, wanted, ros_env)
    counts = topic_counts(rec_path)
    for topic in SENSOR_TOPICS:
        assert counts[topic] == 200, (topic, counts)
    for s in ('upper_arm', 'forearm'):
        assert counts[f'/wimu/{s}/imu/data'] == 200 and counts[f'/wimu/{s}/rpy'] == 200
    live = joint_series(rec_path, '/arm/joint_states')
    offline = tmp_path / 'offline.bag'
    process(FREE, offline, ProcessOptions(max_skew=0.001))
    est = joint_series(offline, '/arm/joint_states')
    # imu/data_raw and imu/mag are paired by stamp, whatever order they arrive in
    stamps = sorted(est)
    assert sorted(live) == stamps and len(stamps) == 200
    assert counts['/arm/joint_states'] == 200
    # per sensor the live orientation node and the offline batch agree to 1e-9 rad
    for s in ('upper_arm', 'forearm'):
        topic = f'/wimu/{s}/rpy'
        with BagReader(rec_path) as a, BagReader(offline) as b:
            lv = {wr.stamp_ns(m.header): m.vector for _, _, _, m in a.messages([topic])}
            of = {wr.stamp_ns(m.header): m.vector for _, _, _, m in b.messages([topic])}
        assert sorted(lv) == sorted(of)
        for stamp in sorted(of):
            np.testing.assert_allclose([lv[stamp].x, lv[stamp].y, lv[stamp].z],
                                       [of[stamp].x, of[stamp].y, of[stamp].z], atol=1e-9, rtol=0)
    # and the joint angles equal the offline result to 1e-9 rad at every stamp
    for t in stamps:
        np.testing.assert_allclose(live[t], est[t], atol=1e-9, rtol=0)
    # the aligned node equals `wimu process` with the same window, file included
    offline_mounting = tmp_path / 'offline_mounting.yaml'
    process(FREE, tmp_path / 'aligned.bag', ProcessOptions(max_skew=0.001, reference_window=(0.0, 1.0),
                                                           reference_max_motion_deg=45.0,
                                                           save_mounting=str(offline_mounting)))
    live_aligned = joint_series(rec_path, '/arm/aligned/joint_states')
    est_aligned = joint_series(tmp_path / 'aligned.bag', '/arm/joint_states')
    assert sorted(live_aligned) == stamps
    for t in stamps:
        np.testing.assert_allclose(live_aligned[t], est_aligned[t], atol=1e-9, rtol=0)
    assert not np.allclose(live_aligned[stamps[-1]], live[stamps[-1]], atol=1e-3)
    a, b = load_mounting(live_mounting), load_mounting(offline_mounting)
    assert a.samples == b.samples == 20
    np.testing.assert_allclose(a.upper, b.upper, atol=1e-9)
    np.testing.assert_allclose(a.forearm, b.forearm, atol=1e-9)


def test_process_mounting_alignment_matches_the_core_and_its_file(tmp_path):
    """--reference-window in `wimu process` is core.pipeline's alignment; the file it
    saves, applied with --mounting, aligns from the first sample on."""
    s = simulate_session('elevation', duration=6.0, rate_hz=100.0, gyro=True, seed=5, speed='fast')
    bag = tmp_path / 'fast.bag'
    write_session(bag, s)
    posture_deg = tuple(np.degrees(s.angles[0]))
    common = dict(method='fused', fused_preset='shimmer', rate_hz=100.0, max_skew=0.005, chunk=150)
    saved = tmp_path / 'mounting.yaml'
    report = process(bag, tmp_path / 'win.bag', ProcessOptions(
        **common, reference_window=(1.0, 3.0), reference_posture_deg=posture_deg, save_mounting=str(saved)))
    assert any(re.match(r'mounting upper_arm (0.9|1.0)\d deg, forearm (0.9|1.0)\d deg off \(from 200 samples', n)
               for n in report.notes), report.notes
    win = joint_series(tmp_path / 'win.bag', '/arm/joint_states')
    core = run_core_pipeline(s, 'fused', method_params={'preset': 'shimmer'}, max_skew=0.005,
                             alignment=Alignment(window=PostureWindow(Posture(tuple(s.angles[0])), 1.0, 3.0)))
    stamps = sorted(win)
    assert len(stamps) == len(core.t) == 600
    # not to 1e-9: the bag's stamps are seconds since the epoch, the core's since 0, and
    # dt from the former is rounded to about 2e-7 s, which the gyro integration carries
    np.testing.assert_allclose(np.array([win[t] for t in stamps]), core.angles, atol=2e-5, rtol=0)
    # the saved file's mountings are the simulated sensors' 1 deg misalignments
    m = load_mounting(saved)
    for sim, M in zip(s.sensors, (m.upper, m.forearm)):
        assert np.degrees(Rotation.from_matrix(M.T @ sim.misalignment).magnitude()) < 0.2
    # applied from a file: the same angles once the window is over, aligned before it too
    process(bag, tmp_path / 'file.bag', ProcessOptions(**common, mounting_file=str(saved)))
    plain_path = tmp_path / 'plain.bag'
    process(bag, plain_path, ProcessOptions(**common))
    fil, plain = joint_series(tmp_path / 'file.bag', '/arm/joint_states'), joint_series(plain_path, '/arm/joint_states')
    end = stamps[0] + 3_000_000_000
    ref = joint_series(bag, '/reference/joint_states')

    def rmse(series, keep):
        return np.degrees(np.sqrt(np.mean([(series[t] - ref[t]) ** 2 for t in stamps if keep(t)], axis=0)))

    for t in stamps:
        if t >= end:
            np.testing.assert_allclose(fil[t], win[t], atol=1e-12)
        else:
            np.testing.assert_allclose(win[t], plain[t], atol=1e-12)
    # during the rest (after the filter's first second) only the file's run is aligned
    rest = lambda t: stamps[0] + 1_000_000_000 <= t < end  # noqa: E731
    assert rmse(fil, rest).max() < 0.2 < rmse(plain, rest).max()
    moving = lambda t: t >= end  # noqa: E731
    assert rmse(fil, moving).max() < 0.3 < rmse(plain, moving).max()


def test_process_alignment_errors_name_the_problem(tmp_path):
    # the capture fails as in the live node: the bag is written, unaligned, and the error says so
    with pytest.raises(AlignmentError, match=r"reference window \[0, 2\) s: sensor '\w+' moved .*/a\.bag is "
                                             r'complete but its joint angles are not aligned'):
        process(FREE, tmp_path / 'a.bag', ProcessOptions(reference_window=(0.0, 2.0)))
    assert topic_counts(tmp_path / 'a.bag')['/arm/joint_states'] == 200
    with pytest.raises(AlignmentError, match=r'reference window \[20, 30\) s: the joint outputs end before'):
        process(FREE, tmp_path / 'b.bag', ProcessOptions(reference_window=(20.0, 30.0)))
    # settings that cannot work are refused before anything is written
    for k, (opts, message) in enumerate([
            (dict(method='paper', reference_window=(0.0, 1.0)), 'needs the exact or isb definition, not paper'),
            (dict(mounting_file=str(tmp_path / 'absent.yaml')), 'absent.yaml: cannot read'),
            (dict(save_mounting=str(tmp_path / 'm.yaml'), mounting_file=str(tmp_path / 'absent.yaml')),
             'save_mounting needs a reference window'),
            # (the settings themselves: refused as a flag or node parameter is, core.settings)
            (dict(reference_window=(0.0, 1.0), reference_max_motion_deg=0.0),
             r"^setting 'reference_max_motion_deg' = 0.0 is not allowed: expected a finite number in \(0, 180\] deg$"),
            (dict(reference_window=(0.0, 1.0), reference_posture_deg=(0.0, float('nan'), 0.0, 0.0, 0.0)),
             r"^setting 'reference_posture_deg' = \(0.0, nan, 0.0, 0.0, 0.0\) is not allowed: expected a finite"),
            (dict(reference_window=(2.0, 1.0)),
             r"^setting 'reference_window' = \(2.0, 1.0\) is not allowed; allowed: \[t0, t1\] with 0 <= t0 < t1")]):
        with pytest.raises(ValueError, match=message):
            process(FREE, tmp_path / f'refused{k}.bag', ProcessOptions(**opts))
        assert not (tmp_path / f'refused{k}.bag').exists()
