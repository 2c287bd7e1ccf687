"""Mounting alignment per segment of a chain (core.mounting on core.chain): with the
arm_hand chain a held posture aligns the hand sensor too (and the trunk when heard),
in one mounting file that earlier two-sensor files still read as; the reference posture
has one angle per joint angle of the chain. A simulated three-segment recording with
strapped sensors: the capture recovers the hand's known mounting and the wrist angles
the truth, offline (`wimu process`) and through the live joint_angles node over DDS."""
from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from conftest import REPO, run_cli, seen_by
from wimu_ros.bag.reader import BagReader
from wimu_ros.bag import writer as wr
from wimu_ros.core import chain as core_chain
from wimu_ros.core import frames
from wimu_ros.core import mounting as mt
from wimu_ros.core.settings import SettingError
from wimu_ros.resources import data_path

HAND_CHAIN = data_path('config', 'chains', 'arm_hand.yaml')
POSTURE_DEG = (30.0, 20.0, 10.0, 40.0, -20.0, 25.0, -10.0)
OTHER_DEG = (75.0, -40.0, 30.0, 90.0, 60.0, -35.0, 12.0)
WINDOW = (0.5, 2.5)
"""s after the first joint output: the simulated fast session rests 3 s at its start posture."""


def hand_chain() -> core_chain.Chain:
    return core_chain.load(HAND_CHAIN)


def angle_between(A, B) -> float:
    return math.degrees(float(Rotation.from_matrix(np.asarray(A).T @ np.asarray(B)).magnitude()))


def sensors_in(chain, angles_rad, heading, mountings, n=1, noise=0.0, seed=0) -> dict[str, np.ndarray]:
    """{segment: (n, 3, 3)} the sensors (mounted by ``mountings`` {sensor: M}) give holding the posture."""
    rng = np.random.default_rng(seed)
    out = {}
    for seg, S in chain.pose(angles_rad, heading).items():
        jitter = Rotation.from_rotvec(rng.normal(0.0, noise, (n, 3))).as_matrix()
        out[seg] = jitter @ (S @ mountings[chain.sensors[seg]].T)
    return out


def random_mountings(chain, deg=15.0, seed=1) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    out = {}
    for name in chain.sensors.values():
        axis = rng.normal(size=3)
        out[name] = Rotation.from_rotvec(math.radians(deg) * axis / np.linalg.norm(axis)).as_matrix()
    return out


@pytest.mark.parametrize('trunk', [True, False])
def test_pose_is_the_inverse_of_the_chains_exact_angles(trunk):
    chain = hand_chain() if trunk else hand_chain().without_reference()
    a = np.radians(POSTURE_DEG)
    np.testing.assert_allclose(chain.angles('exact', chain.pose(a, 0.0)), a, atol=1e-12)
    turned = chain.angles('exact', chain.pose(a, math.radians(25.0)))
    # with a trunk the shoulder is relative to it (turned with the subject); without, to north
    np.testing.assert_allclose(turned, a + (0.0 if trunk else np.radians([0, 25, 0, 0, 0, 0, 0])), atol=1e-12)
    with pytest.raises(ValueError, match=r'expected 7 finite joint angles \(shoulder_elevation, .*wrist_deviation\)'):
        chain.pose(a[:5])


def test_capture_aligns_the_hand_and_the_trunk_and_the_file_keeps_every_sensor(tmp_path):
    chain = hand_chain()
    M = random_mountings(chain)
    posture = mt.Posture.from_degrees(POSTURE_DEG, 25.0)
    held = sensors_in(chain, posture.angles, posture.heading, M, n=50, noise=math.radians(0.2), seed=2)
    m = mt.estimate_chain(held, posture, chain)
    assert list(m.rotations) == ['upper_arm', 'forearm', 'trunk', 'hand']
    for name, Mc in m.rotations.items():  # 50 samples, 0.2 deg noise per axis
        assert angle_between(Mc, M[name]) < 0.1, name
    assert m.samples == 50 and len(m.posture) == 7
    assert re.match(r'mounting upper_arm 1[45]\.\d\d deg, forearm 1[45]\.\d\d deg, trunk 1[45]\.\d\d deg, hand '
                    r'1[45]\.\d\d deg off \(from 50 samples, motion (0\.\d\d / ){3}0\.\d\d deg, heading 25\.0 deg\)$',
                    m.describe()), m.describe()
    # noise-free: another posture, other heading, comes out exactly (the shoulder relative to the trunk)
    exact = mt.estimate_chain(sensors_in(chain, posture.angles, posture.heading, M, n=3), posture, chain)
    other = np.radians(OTHER_DEG)
    al = mt.Alignment(exact, chain=chain)
    aligned, event = al.align(0.0, {s: R[0] for s, R in sensors_in(chain, other, 1.0, M).items()})
    assert event is None and aligned['hand'].shape == (3, 3)
    np.testing.assert_allclose(chain.angles('exact', aligned), other, atol=1e-9)
    raw = chain.angles('exact', {s: R[0] for s, R in sensors_in(chain, other, 1.0, M).items()})
    assert np.max(np.abs(frames.wrap_pi(raw - other))[5:]) > math.radians(5.0)  # the wrist without alignment
    # the trunk not heard during the capture: the others are aligned, the trunk is left out
    no_trunk = {s: R for s, R in held.items() if s != 'trunk'}
    m2 = mt.estimate_chain({**no_trunk, 'trunk': np.full((50, 3, 3), np.nan)}, posture, chain)
    assert list(m2.rotations) == ['upper_arm', 'forearm', 'hand'] and angle_between(m2.rotations['hand'], M['hand']) < 0.1
    # the heading estimated from the sensors (small mountings): the one held
    small = random_mountings(chain, deg=2.0)
    est = mt.estimate_chain(sensors_in(chain, posture.angles, posture.heading, small, n=3),
                            mt.Posture(posture.angles, None), chain)
    assert abs(math.degrees(est.heading) - 25.0) < 1.0
    # one file: every sensor's entry, read back whole
    path = mt.save(m, tmp_path / 'mounting.yaml')
    doc = yaml.safe_load(path.read_text())
    assert list(doc['sensors']) == ['upper_arm', 'forearm', 'trunk', 'hand'] and len(doc['posture_deg']) == 7
    back = mt.load(path)
    for name, Mc in m.rotations.items():
        np.testing.assert_allclose(back.rotations[name], Mc, atol=1e-11)
    assert back.motions == pytest.approx(m.motions)
    # a bad hand entry is named
    doc['sensors']['hand']['quaternion_xyzw'] = [0.0, 0.0, 0.0, 2.0]
    bad = tmp_path / 'bad.yaml'
    bad.write_text(yaml.safe_dump(doc))
    with pytest.raises(mt.MountingError, match=rf'{bad}: sensors.hand.quaternion_xyzw: is not a unit quaternion'):
        mt.load(bad)


def test_an_earlier_two_sensor_file_aligns_the_arm_and_leaves_the_hand(tmp_path):
    chain = hand_chain().without_reference()
    M = random_mountings(chain)
    pair = mt.Posture.from_degrees(POSTURE_DEG[:5])
    arm = mt.segment_rotations(pair.angles)
    old = mt.save(mt.estimate(arm[0][None] @ M['upper_arm'].T, arm[1][None] @ M['forearm'].T, pair),
                  tmp_path / 'old.yaml')
    assert list(yaml.safe_load(old.read_text())['sensors']) == ['upper_arm', 'forearm']
    al = mt.make_alignment('exact', chain, mt.Posture(), window=None, mounting_file=str(old))
    other = np.radians(OTHER_DEG)
    sensors = {s: R[0] for s, R in sensors_in(chain, other, 0.0, M).items()}
    aligned, _ = al.align(0.0, sensors)
    np.testing.assert_allclose(chain.angles('exact', aligned)[:5], other[:5], atol=1e-9)
    np.testing.assert_array_equal(aligned['hand'], sensors['hand'])
    # a capture on that chain then writes the hand beside them
    window = mt.make_alignment('exact', chain, mt.Posture.from_degrees(POSTURE_DEG), window=(0.0, 0.2),
                               mounting_file=str(old))
    held = sensors_in(chain, np.radians(POSTURE_DEG), 0.0, M, n=6)
    _, event = window.align(np.arange(6) * 0.05, held)
    assert isinstance(event, mt.Mounting) and angle_between(event.rotations['hand'], M['hand']) < 1e-6
    mt.save(event, old)
    assert list(yaml.safe_load(old.read_text())['sensors']) == ['upper_arm', 'forearm', 'hand']


def test_the_reference_posture_has_the_chains_length():
    chain, arm = hand_chain(), core_chain.ARM
    for c, good, bad in ((chain, POSTURE_DEG, POSTURE_DEG[:5]), (arm, POSTURE_DEG[:5], POSTURE_DEG)):
        mt.check_posture_setting(c, list(good))
        n = len(good)
        with pytest.raises(SettingError, match=rf"^setting 'reference_posture_deg' = \[.*\] is not allowed: expected "
                                               rf"{n} numbers, one per joint angle of the chain \(shoulder_elevation"):
            mt.check_posture_setting(c, list(bad))
        with pytest.raises(mt.MountingError, match=rf'posture: expected {n} finite joint angles'):
            mt.PostureWindow(mt.Posture.from_degrees(bad), 0.0, 1.0, chain=c)
    # the default (all zeros, five) is the zero posture of any chain: arm hanging, wrist straight
    mt.check_posture_setting(chain, [0.0] * 5)
    assert mt.Posture().for_chain(chain).angles == (0.0,) * 7
    assert mt.PostureWindow(mt.Posture(), 0.0, 1.0, chain=chain).names == ('upper_arm', 'forearm')


def test_a_posture_that_does_not_fit_the_chain_is_exit_2_naming_the_setting(tmp_path, ros_env):
    bag = tmp_path / 'hand.bag'
    code, err = run_cli(['simulate', str(bag), '--duration', '1', '--hand', '--no-raw'])
    assert code == 0, err
    code, err = run_cli(['process', str(bag), str(tmp_path / 'out.bag'), '--chain', str(HAND_CHAIN),
                         '--reference-window', '0', '1', '--reference-posture', '10', '20', '30', '40', '50'])
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, err
    assert lines[0] == ("wimu process: setting 'reference_posture_deg' = [10.0, 20.0, 30.0, 40.0, 50.0] is not "
                        'allowed: expected 7 numbers, one per joint angle of the chain (shoulder_elevation, '
                        'shoulder_direction, shoulder_rotation, elbow_flexion, forearm_rotation, wrist_flexion, '
                        'wrist_deviation), or all zeros'), lines
    res = subprocess.run([sys.executable, '-m', 'wimu_ros.nodes.joint_angles', '--ros-args', '-p',
                          f'chain:={HAND_CHAIN}', '-p', 'reference_posture_deg:=[10.0,20.0,30.0,40.0,50.0]'],
                         text=True, env=ros_env, capture_output=True, timeout=60)
    assert res.returncode == 2 and 'Traceback' not in res.stderr, res.stderr
    assert ("parameter 'reference_posture_deg' = [10.0, 20.0, 30.0, 40.0, 50.0] is not allowed: expected 7 numbers"
            in res.stderr), res.stderr


# -------------------------------------------------- a simulated three-segment recording

@pytest.fixture(scope='module')
def hand_session(tmp_path_factory):
    """`wimu simulate --hand --strap 20`: each sensor strapped 20 deg off its segment about a
    random axis (seeded), fast free motion after a 3 s rest at its start posture, 50 Hz, gyro."""
    work = tmp_path_factory.mktemp('hand')
    bag, truth = work / 'hand.bag', work / 'truth.yaml'
    code, err = run_cli(['simulate', str(bag), '--protocol', 'free', '--speed', 'fast', '--gyro', '--hand',
                         '--strap', '20', '--duration', '12', '--rate', '50', '--seed', '4', '--no-raw',
                         '--truth', str(truth)])
    assert code == 0, err
    doc = yaml.safe_load(truth.read_text())
    mountings = {n: Rotation.from_quat(e['mounting_quaternion_xyzw']).as_matrix() for n, e in doc['sensors'].items()}
    ref = joint_states(bag, '/reference/joint_states')
    start = [math.degrees(a) for a in ref[min(ref)][1]]
    return bag, mountings, start, ref


def joint_states(path, topic='/arm/joint_states') -> dict[int, tuple[list[str], np.ndarray]]:
    with BagReader(path) as r:
        return {wr.stamp_ns(m.header): (list(m.name), np.array(m.position)) for _, _, _, m in r.messages([topic])}


COMMON = ['--method', 'fused', '--fused-preset', 'shimmer', '--max-skew', '0.001']
ECOMPASS = ['--method', 'ecompass', '--max-skew', '0.001']



def aligned_offline(hand_session, tmp_path, common=COMMON):
    bag, _, start, _ = hand_session
    out, saved = tmp_path / 'aligned.bag', tmp_path / 'offline_mounting.yaml'
    code, err = run_cli(['process', str(bag), str(out), '--chain', str(HAND_CHAIN), *common,
                         '--reference-window', *map(str, WINDOW), '--reference-posture', *map(str, start),
                         '--save-mounting', str(saved)])
    assert code == 0, err
    return out, saved, err


def wrist_rmse(est, ref, since_ns) -> np.ndarray:
    stamps = [t for t in sorted(est) if t >= since_ns]
    e = np.array([frames.wrap_pi(est[t][1] - ref[t][1]) for t in stamps])
    return np.degrees(np.sqrt(np.mean(e ** 2, axis=0)))


def test_offline_capture_recovers_the_hand_mounting_and_the_wrist_angles(hand_session, tmp_path):
    bag, truth, start, ref = hand_session
    assert len(start) == 7
    out, saved, err = aligned_offline(hand_session, tmp_path)
    assert 'wimu process: mounting upper_arm ' in err and ', hand ' in err, err
    m = mt.load(saved)
    assert list(m.rotations) == ['upper_arm', 'forearm', 'hand']
    errors = {n: angle_between(M, truth[n]) for n, M in m.rotations.items()}
    offsets = {n: math.degrees(Rotation.from_matrix(M).magnitude()) for n, M in truth.items()}
    print(f'\nmounting error (deg) {errors}; the straps (deg) {offsets}')
    assert all(o > 15.0 for o in offsets.values())  # ~20 deg straps (+ the 1 deg misalignment)
    assert all(e < 0.3 for e in errors.values()), errors
    est = joint_states(out)
    assert sorted(est) == sorted(ref) and len(est) == 600
    after = min(est) + int(4e9)  # from 1 s after the window on
    aligned = wrist_rmse(est, ref, after)
    plain_out = tmp_path / 'plain.bag'
    code, err = run_cli(['process', str(bag), str(plain_out), '--chain', str(HAND_CHAIN), *COMMON])
    assert code == 0, err
    plain = wrist_rmse(joint_states(plain_out), ref, after)
    print(f'joint angle RMSE (deg) aligned {aligned.round(2)}; not aligned {plain.round(2)}')
    assert np.all(aligned < 1.0), aligned
    assert np.all(plain[5:] > 3.0), plain  # the 20 deg hand strap shows in the wrist angles without it


LIVE_METHODS = {'ecompass': (ECOMPASS, ['method:=ecompass'], 7.0),
                'fused': (COMMON, ['method:=fused', 'fused_preset:=shimmer'], 1.0)}
"""method: wimu process's flags, the nodes' parameters, the live wrist RMSE bound after the
capture (deg; ecompass in the fast motion, up to 2 g: a few degrees; fused offline: 0.3, the
test above; not aligned the 20 deg hand strap puts the wrist flexion 37 deg off)."""


@pytest.mark.parametrize('method', LIVE_METHODS)
def test_live_node_captures_the_hand_mounting_as_wimu_process(hand_session, tmp_path, ros_env, method):
    """The orientation and joint_angles nodes in their own processes over DDS, `wimu play`
    of the recording (three sensors: upper arm, forearm, hand); this test counts the joint
    states until every one is in. Each equals `wimu process`'s to 1e-9 rad, and so do the
    mounting files. Fused: the orientation node holds a sensor's first ``core.rate.WINDOW``
    (20) samples to measure the rate and publishes them at once, so one segment runs ahead
    of the others by up to 20 samples; the joint merge keeps ``core.joint_merge.HISTORY``
    (1024) of each (with 16 it lost 3-4 of the first instants, so only ecompass was tested)."""
    import rclpy
    from sensor_msgs.msg import JointState

    from wimu_ros.nodes.qos import QOS

    bag, truth, start, ref = hand_session
    flags, params, bound = LIVE_METHODS[method]
    offline_bag, offline_file, _ = aligned_offline(hand_session, tmp_path, flags)
    offline = joint_states(offline_bag)
    live_file = tmp_path / 'live_mounting.yaml'
    nodes = [['wimu_ros.nodes.orientation', '--ros-args', *sum((['-p', a] for a in params), []),
              '-p', "sensors:=['1:upper_arm', '2:forearm', '3:hand']"],
             ['wimu_ros.nodes.joint_angles', '--ros-args', '-p', params[0], '-p', f'chain:={HAND_CHAIN}',
              '-p', 'max_skew:=0.001', '-p', f'reference_window:=[{WINDOW[0]},{WINDOW[1]}]',
              '-p', 'reference_posture_deg:=[' + ','.join(repr(float(a)) for a in start) + ']',
              '-p', f'mounting_file:={live_file}']]
    logs = [tmp_path / f'node{k}.log' for k in range(len(nodes))]
    procs = [subprocess.Popen([sys.executable, '-m', *args], env=ros_env, cwd=str(REPO), stdout=open(log, 'w'),
                              stderr=subprocess.STDOUT, start_new_session=True) for args, log in zip(nodes, logs)]
    got: list = []
    rclpy.init()
    try:
        node = rclpy.create_node('chain_mounting_check')
        node.create_subscription(JointState, '/arm/joint_states', got.append, QOS)

        def wait(cond, what, timeout=120.0):
            deadline = time.monotonic() + timeout
            while not cond():
                assert time.monotonic() < deadline and all(p.poll() is None for p in procs), \
                    f'{what() if callable(what) else what}:\n' + '\n'.join(log.read_text() for log in logs)
                rclpy.spin_once(node, timeout_sec=0.05)

        wait(lambda: node.count_publishers('/arm/joint_states') >= 1
             and node.count_subscribers('/wimu/hand/imu/data') >= 1
             and node.count_subscribers('/wimu/hand/imu/data_raw') >= 1, 'the nodes did not come up')
        # the joint_angles node's writer matched this node's reader; the played topics' one
        # subscriber is the orientation node
        seen_by(node, '/wimu_joint_angles', timeout=120.0, alive=lambda: all(p.poll() is None for p in procs))
        play_log = tmp_path / 'play.log'
        play = subprocess.Popen([sys.executable, '-m', 'wimu_ros.cli', 'play', str(bag), '--rate', '4',
                                 '--topics', '/wimu/*', '--wait-for-subscribers', '120', '--min-subscribers', '1'],
                                env=ros_env, cwd=str(REPO), stdout=subprocess.DEVNULL, stderr=open(play_log, 'w'))
        wait(lambda: play.poll() is not None, 'wimu play did not end', timeout=300)
        assert play.returncode == 0, play_log.read_text()
        wait(lambda: len(got) >= len(offline), lambda: f'{len(got)} of {len(offline)} joint states', timeout=300)
        end = time.monotonic() + 1.0  # nothing more comes (counted after, not a timing assertion)
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
        node.destroy_node()
    finally:
        rclpy.shutdown()
        codes = []
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGINT)
            try:
                codes.append(p.wait(timeout=30))
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                codes.append(p.wait())
    log = logs[1].read_text()
    assert codes == [0, 0], '\n'.join(x.read_text() for x in logs)
    live = {m.header.stamp.sec * 10**9 + m.header.stamp.nanosec: np.array(m.position) for m in got}
    assert len(got) == len(live) == len(offline) == 600 and sorted(live) == sorted(offline)
    for t in live:
        assert len(offline[t][0]) == 7
        np.testing.assert_allclose(live[t], offline[t][1], atol=1e-9, rtol=0)
    assert f'saved to {live_file}' in log and ', hand ' in log, log
    a, b = mt.load(live_file), mt.load(offline_file)
    assert list(a.rotations) == list(b.rotations) == ['upper_arm', 'forearm', 'hand']
    for name in a.rotations:
        np.testing.assert_allclose(a.rotations[name], b.rotations[name], atol=1e-9)
        assert angle_between(a.rotations[name], truth[name]) < 0.3, name
    after = min(offline) + int(4e9)
    rmse = wrist_rmse({t: (None, v) for t, v in live.items()}, ref, after)
    print(f'\nlive {method}: joint angle RMSE (deg) after the capture {rmse.round(2)}')
    assert np.all(rmse[5:] < bound), rmse


def test_capture_service_aligns_the_hand_and_writes_it_to_the_file(tmp_path, ros_env):
    """~/capture_reference of the live node with the arm_hand chain: the last
    reference_duration s of the three sensors (no trunk heard) give every mounting."""
    import rclpy
    from sensor_msgs.msg import Imu

    from test_joint_angles_node import Harness, start_node, stop

    chain = hand_chain().without_reference()
    M = random_mountings(chain, deg=10.0, seed=5)
    mfile = tmp_path / 'mounting.yaml'
    proc = start_node(ros_env, tmp_path / 'node.log', f'chain:={HAND_CHAIN}', f'mounting_file:={mfile}',
                      'reference_duration:=0.5',
                      'reference_posture_deg:=[' + ','.join(repr(a) for a in POSTURE_DEG) + ']')
    rclpy.init()
    try:
        h = Harness(proc, tmp_path / 'node.log')
        h.pubs['hand'] = h.node.create_publisher(Imu, '/wimu/hand/imu/data', 1000)
        deadline = time.monotonic() + 60
        while not h.node.count_subscribers('/wimu/hand/imu/data'):
            assert time.monotonic() < deadline and proc.poll() is None, h.log()
            rclpy.spin_once(h.node, timeout_sec=0.05)

        def sensors(deg):
            return {chain.sensors[s]: R[0] for s, R in sensors_in(chain, np.radians(deg), 0.0, M).items()}

        try:
            h.send([sensors(POSTURE_DEG)] * 15)
            ok = h.call('capture_reference')
            assert ok.success, ok.message
            assert re.match(r'mounting upper_arm 10\.00 deg, forearm 10\.00 deg, hand 10\.00 deg off \(from 11 samples',
                            ok.message), ok.message
            after = h.send([sensors(OTHER_DEG)] * 3)
            np.testing.assert_allclose(after, [np.radians(OTHER_DEG)] * 3, atol=1e-6)
        finally:
            h.node.destroy_node()
            code = stop(proc)
    finally:
        rclpy.shutdown()
    assert code == 0, h.log()
    saved = mt.load(mfile)
    assert list(saved.rotations) == ['upper_arm', 'forearm', 'hand'] and len(saved.posture) == 7
    for name, Mc in saved.rotations.items():
        assert angle_between(Mc, M[name]) < 1e-5, name
