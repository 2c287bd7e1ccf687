"""The joint_angles node in its own process: mounting capture on request
(~/capture_reference), refusal while moving, ~/clear_mounting, the mounting file
read at start, and start-up errors that name the parameter, file and field."""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from wimu_ros.core import arm
from wimu_ros.core import mounting as mt

HELD_DEG = [30.0, 20.0, 10.0, 40.0, -20.0]
OTHER = np.radians([75.0, -40.0, 30.0, 90.0, 60.0])
M = {'upper_arm': Rotation.from_rotvec([0.02, -0.03, 0.05]).as_matrix(),
     'forearm': Rotation.from_rotvec([-0.04, 0.01, 0.02]).as_matrix()}


OFF = {s: f'{math.degrees(Rotation.from_matrix(R).magnitude()):.2f}' for s, R in M.items()}  # 3.53, 2.63


def sensor_rotations(angles_rad) -> dict[str, np.ndarray]:
    """What the two orientation topics carry for a posture, with the sensors mounted by M."""
    S_u, S_f = mt.segment_rotations(angles_rad, 0.0)
    return {'upper_arm': S_u @ M['upper_arm'].T, 'forearm': S_f @ M['forearm'].T}


def start_node(ros_env, log_path, *params):
    args = [sys.executable, '-m', 'wimu_ros.nodes.joint_angles', '--ros-args', '-p', 'max_skew:=0.001']
    for p in params:
        args += ['-p', p]
    return subprocess.Popen(args, env=ros_env, stdout=open(log_path, 'w'), stderr=subprocess.STDOUT,
                            start_new_session=True)


class Harness:
    """This test's own node: publishes the two sensors' orientations, receives joint states."""

    def __init__(self, proc, log_path):
        import rclpy
        from sensor_msgs.msg import Imu, JointState
        from std_srvs.srv import Trigger

        self.rclpy, self.Imu, self.Trigger = rclpy, Imu, Trigger
        self.proc, self.log_path = proc, log_path
        self.node = rclpy.create_node('joint_angles_harness')
        self.out = []
        self.node.create_subscription(JointState, '/arm/joint_states', self.out.append, 1000)
        self.pubs = {s: self.node.create_publisher(Imu, f'/wimu/{s}/imu/data', 1000) for s in M}
        self.clients = {n: self.node.create_client(Trigger, f'/wimu_joint_angles/{n}')
                        for n in ('capture_reference', 'clear_mounting')}
        self.t_ns = 1_700_000_000 * 10**9
        deadline = time.monotonic() + 30
        while not (all(self.node.count_subscribers(f'/wimu/{s}/imu/data') for s in M)
                   and self.node.count_publishers('/arm/joint_states')
                   and all(c.service_is_ready() for c in self.clients.values())):
            assert time.monotonic() < deadline and proc.poll() is None, self.log()
            rclpy.spin_once(self.node, timeout_sec=0.05)

    def log(self) -> str:
        return open(self.log_path).read()

    def send(self, rotations: list[dict[str, np.ndarray]], expect: int | None = None) -> list[np.ndarray]:
        """One sample of each sensor per entry, 50 ms apart; the joint states they give
        (``expect``: how many, default one per entry)."""
        expect = len(rotations) if expect is None else expect
        first = len(self.out)
        for rots in rotations:
            self.t_ns += 50_000_000
            for s, R in rots.items():
                msg = self.Imu()
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(self.t_ns, 10**9)
                msg.header.frame_id = s
                o = msg.orientation
                o.x, o.y, o.z, o.w = ((float('nan'),) * 4 if R is None
                                      else (float(v) for v in Rotation.from_matrix(R).as_quat()))
                msg.orientation_covariance[0] = 1e-3
                self.pubs[s].publish(msg)
            self.rclpy.spin_once(self.node, timeout_sec=0.005)
        deadline = time.monotonic() + 15
        while len(self.out) < first + expect and time.monotonic() < deadline:
            self.rclpy.spin_once(self.node, timeout_sec=0.05)
        if expect < len(rotations):
            end = time.monotonic() + 0.5  # nothing more comes (not a timing assertion: counted after)
            while time.monotonic() < end:
                self.rclpy.spin_once(self.node, timeout_sec=0.05)
        assert len(self.out) == first + expect, (len(self.out) - first, self.log())
        return [np.array(m.position) for m in self.out[first:]]

    def call(self, name: str):
        """The service's reply. Asked again (both services are idempotent) when none comes:
        Fast DDS may drop a reply sent before the client's reply reader is matched
        ("failed to send response (timeout)"), although service_is_ready() was true."""
        for _ in range(3):
            future = self.clients[name].call_async(self.Trigger.Request())
            deadline = time.monotonic() + 5
            while not future.done() and time.monotonic() < deadline:
                self.rclpy.spin_once(self.node, timeout_sec=0.05)
            if future.done():
                return future.result()
            self.clients[name].remove_pending_request(future)
        raise AssertionError(f'no reply from {name} in 3 tries:\n{self.log()}')


@pytest.fixture
def rclpy_context(ros_env):
    import rclpy
    rclpy.init()
    yield
    rclpy.shutdown()


def stop(proc) -> int:
    os.killpg(proc.pid, signal.SIGINT)
    return proc.wait(timeout=15)


def test_capture_on_request_refusal_clear_and_file(ros_env, rclpy_context, tmp_path):
    mfile = tmp_path / 'mounting.yaml'
    # whole numbers for float parameters, as users type them
    params = [f'mounting_file:={mfile}', 'reference_duration:=0.5', 'reference_heading_deg:=0',
              'reference_posture_deg:=[' + ','.join(str(int(a)) for a in HELD_DEG) + ']']
    proc = start_node(ros_env, tmp_path / 'node.log', *params)
    h = Harness(proc, tmp_path / 'node.log')
    try:
        refused = h.call('capture_reference')
        assert not refused.success and 'no joint samples in the last 0.5 s' in refused.message
        held = sensor_rotations(np.radians(HELD_DEG))
        # a NaN orientation is dropped: its stamp gives no joint state, the node goes on
        assert h.send([{'upper_arm': None, 'forearm': held['forearm']}], expect=0) == []
        before = h.send([held] * 20)
        # not aligned yet: the sensors' 2-3 deg mounting is in the angles
        assert np.max(np.abs(before[-1] - np.radians(HELD_DEG))) > math.radians(1.0)
        ok = h.call('capture_reference')
        assert ok.success, ok.message
        assert ok.message.startswith(f"mounting upper_arm {OFF['upper_arm']} deg, forearm {OFF['forearm']} deg "
                                     'off (from 11 samples, motion 0.00 / 0.00 deg, heading 0.0 deg)')
        assert ok.message.endswith(f'saved to {mfile}')
        saved = mt.load(mfile)
        for s, Mc in zip(M, (saved.upper, saved.forearm)):
            assert Rotation.from_matrix(Mc.T @ M[s]).magnitude() < 1e-7
        after = h.send([sensor_rotations(OTHER)] * 3)
        np.testing.assert_allclose(after, [OTHER] * 3, atol=1e-6)
        # moving during the last 0.5 s: refused, the mounting in use stays
        turn = [{s: Rotation.from_rotvec([0, 0, 0.02 * k]).as_matrix() @ R for s, R in held.items()}
                for k in range(12)]
        h.send(turn)
        moved = h.call('capture_reference')
        assert not moved.success and "sensor 'upper_arm' moved" in moved.message, moved.message
        np.testing.assert_allclose(h.send([sensor_rotations(OTHER)]), [OTHER], atol=1e-6)
        cleared = h.call('clear_mounting')
        assert cleared.success
        raw = h.send([sensor_rotations(OTHER)])[0]
        np.testing.assert_allclose(raw, arm.joint_angles(*sensor_rotations(OTHER).values()), atol=1e-6)
        assert np.max(np.abs(raw - OTHER)) > math.radians(1.0)
    finally:
        h.node.destroy_node()
        code = stop(proc)
    assert code == 0, h.log()
    # a new node reads the file at start: aligned from its first output on
    proc = start_node(ros_env, tmp_path / 'node2.log', *params)
    h = Harness(proc, tmp_path / 'node2.log')
    try:
        np.testing.assert_allclose(h.send([sensor_rotations(OTHER)] * 2), [OTHER] * 2, atol=1e-6)
    finally:
        h.node.destroy_node()
        code = stop(proc)
    assert code == 0 and f"{mfile}: mounting upper_arm {OFF['upper_arm']} deg" in h.log(), h.log()


def test_start_up_errors_name_parameter_file_and_field(ros_env, tmp_path):
    bad = tmp_path / 'bad.yaml'
    posture = mt.Posture.from_degrees(HELD_DEG)
    rots = sensor_rotations(posture.angles)
    mt.save(mt.estimate(rots['upper_arm'][None], rots['forearm'][None], posture), bad)
    doc = yaml.safe_load(bad.read_text())
    del doc['sensors']['forearm']
    bad.write_text(yaml.safe_dump(doc))
    cases = [
        ([f'mounting_file:={bad}'],
         f"parameter 'mounting_file': {bad}: sensors.forearm: missing (the file has: upper_arm)"),
        (['method:=paper', 'reference_window:=[1.0,3.0]'],
         "mounting alignment ('mounting_file', 'reference_window') needs 'definition' exact or isb"),
        (['reference_window:=[3.0,1.0]'], "parameter 'reference_window' = "),
        (['reference_posture_deg:=[1.0,2.0]'], "parameter 'reference_posture_deg' = "),
        (['reference_heading_deg:=north'], "parameter 'reference_heading_deg' has the wrong type: expected a "
                                           "number like 0.0, got 'north'"),
        (['reference_window:=[1.0,.inf]'], "parameter 'reference_window' = "),
    ]
    for k, (params, message) in enumerate(cases):
        log = tmp_path / f'err{k}.log'
        proc = start_node(ros_env, log, *params)
        code = proc.wait(timeout=60)
        assert code == 2 and message in log.read_text(), (params, code, log.read_text())
