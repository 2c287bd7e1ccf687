"""joint_angles node: the chain's sensor orientations -> /arm/joint_states.

Publishes sensor_msgs/JointState with the chain's joint angles (rad; the default
chain, the arm: the five public ones) on every update of any of its sensors once
all have been heard (``core.joint_merge``), on ``arm/joint_states`` (relative:
``/arm/joint_states`` in the default namespace). ``chain``: a chain
configuration file (``core.chain``: segments with their sensors, joints, e.g.
a hand sensor and the wrist); '' = the arm of ``shoulder_sensor``,
``elbow_sensor`` and ``trunk_sensor``. ``definition``:
- ``paper``: the paper's definitions from the sensors' rpy topics
  (alpha = pitch, yaw, roll of the upper arm; sigma1 = angle between the
  two (pitch, yaw) directions; sigma2 = roll2 - roll1);
- ``exact``: the same angles computed exactly from the two orientations;
- ``isb``: ISB-style shoulder and elbow angles from the two orientations;
- ``auto`` (default): ``paper`` when ``method`` is paper, else ``exact``.

Mounting alignment (``exact`` and ``isb``; wimu_ros.core.mounting): each
sensor's constant rotation off its segment, every segment of the chain (a hand
too; the trunk when heard during the capture), from a held reference posture
(``reference_posture_deg``, the exact angles of the pose, one per joint angle of
the chain, default all zero: arm hanging at the side, elbow and wrist straight;
another length stops the node, exit 2). It is read from ``mounting_file`` at
start, captured over ``reference_window`` [t0, t1) s after the first output
(the rest at the start of a session), or captured on request from the last
``reference_duration`` s by the ``~/capture_reference`` service
(std_srvs/Trigger; ``~/clear_mounting`` removes it). A capture is saved to
``mounting_file`` when that is set.
Trunk sensor (``trunk_sensor``, default ``trunk``; ``exact`` and ``isb``): once
its ``imu/data`` is heard, shoulder angles are relative to the thorax
(``core.arm.angles_for(..., trunk=...)``), so they stay right when the subject
turns or walks; a trunk sample arriving also publishes (with the newest arm
samples). A trunk silent for more than ``trunk_timeout`` s leaves the angles
relative to magnetic north again. With ``max_skew`` > 0 a trunk in use must
have a sample within max_skew too (one output per instant, when its last
sample arrives). The ``paper`` definition ignores the trunk.
The maths is wimu_ros.core.arm; this node only subscribes and publishes.
"""
from __future__ import annotations

import math
import threading
from pathlib import Path

import numpy as np
from geometry_msgs.msg import Vector3Stamped
from rclpy.node import Node
from sensor_msgs.msg import Imu, JointState
from std_srvs.srv import Trigger

from wimu_ros.bag import cdr_fast
from wimu_ros.core import arm
from wimu_ros.core import chain as core_chain
from wimu_ros.core import mounting as core_mounting
from wimu_ros.core import orientation as core_orientation
from wimu_ros.core.joint_merge import JointMerge
from wimu_ros.core.settings import JointSettings, OrientationSettings
from wimu_ros.core.types import ns_to_stamp
from wimu_ros.nodes.params import ParameterValueError, declare_all, read_raw
from wimu_ros.nodes.qos import QOS


PARAMS = [
    *JointSettings.params('side', 'shoulder_sensor', 'elbow_sensor', 'chain'),
    OrientationSettings.declaration('method'),  # of the orientation node: the definition 'auto' follows it
    *JointSettings.params('definition', 'namespace', 'trunk_sensor', 'trunk_timeout', 'max_skew', 'mounting_file',
                          'reference_posture_deg', 'reference_heading_deg', 'reference_estimate_heading',
                          'reference_window', 'reference_duration', 'reference_max_motion_deg'),
]


class JointAnglesNode(Node):
    def __init__(self, direct: bool = False, **kwargs):
        """``direct`` (the lab node): no subscriptions; the orientation stage calls ``on_direct``."""
        super().__init__('wimu_joint_angles', **kwargs)
        self.lock = threading.Lock()  # lab: samples come from the driver's thread, services here
        cfg = declare_all(self, PARAMS)
        self.definition = arm.resolve_definition(cfg['definition'], cfg['method'])
        self.side = cfg['side']
        self.trunk_timeout = float(cfg['trunk_timeout'])
        self.pub = self.create_publisher(JointState, 'arm/joint_states', QOS)
        ns = cfg['namespace'].rstrip('/')
        if not cfg['chain'] and cfg['trunk_sensor'] in (cfg['shoulder_sensor'], cfg['elbow_sensor']) \
                and self.definition != 'paper':
            raise ParameterValueError(f"parameter 'trunk_sensor': {cfg['trunk_sensor']!r} is already the "
                                      'shoulder or elbow sensor')
        try:
            self.chain = core_chain.from_settings(cfg['chain'], cfg['shoulder_sensor'], cfg['elbow_sensor'],
                                                  cfg['trunk_sensor']).for_definition(self.definition)
        except core_chain.ChainError as exc:
            raise ParameterValueError(f"parameter 'chain': {exc}") from None
        self.names = self.chain.names(self.side)
        ref = self.chain.reference
        self.trunk_name = self.chain.sensors[ref] if ref else ''
        self.merge = JointMerge.of_seconds(self.chain.required, (ref,) if ref else (), float(cfg['max_skew']),
                                           self.trunk_timeout)
        self.out = cdr_fast.JointStateOut(self.names)
        # lab: the orientation stage's outputs by the resolved prefix of their topics
        self.role_of = {self.resolve_topic_name(f'{ns}/{sensor}/imu/data')[:-len('/imu/data')]: role
                        for role, sensor in self.chain.sensors.items()}
        for role, sensor in self.chain.sensors.items():  # raw subscriptions: read in place (bag.cdr_fast)
            # the reader's offsets for the frame_id the driver gives the sensor (its name), now:
            # the first samples do not wait for them (cdr_fast.prepare)
            cdr_fast.prepare(cdr_fast.VECTOR3_STAMPED if self.definition == 'paper' else cdr_fast.IMU, sensor)
            if direct:
                continue
            if self.definition == 'paper':
                self.create_subscription(Vector3Stamped, f'{ns}/{sensor}/rpy',
                                         lambda m, r=role: self.on_rpy(r, m), QOS, raw=True)
            else:
                self.create_subscription(Imu, f'{ns}/{sensor}/imu/data',
                                         lambda m, r=role: self.on_imu(r, m), QOS, raw=True)
        self.count = 0
        topics = [self.resolve_topic_name(f'{ns}/{self.chain.sensors[s]}') for s in self.chain.required]
        self.get_logger().info(f'{self.definition} joint angles from {", ".join(topics)} -> {self.pub.topic_name}')
        self._setup_alignment(cfg)

    def _setup_alignment(self, cfg: dict) -> None:
        """Mounting file, start window and capture services (module docstring)."""
        self.mounting_file = cfg['mounting_file']
        core_mounting.scipy_rotation()  # imported now: a capture must not stall the callbacks for it
        joints = JointSettings.from_values(cfg)   # the rules of wimu process's too (core.settings)
        core_mounting.check_posture_setting(self.chain, joints.reference_posture_deg,
                                            "parameter 'reference_posture_deg'")
        self.posture = core_mounting.Posture.of_settings(joints)
        self.max_motion_deg = float(joints.reference_max_motion_deg)
        window = joints.capture_window
        file_there = bool(self.mounting_file) and Path(self.mounting_file).exists()
        if self.definition == 'paper' and (file_there or window):
            raise ParameterValueError("mounting alignment ('mounting_file', 'reference_window') needs "
                                      "'definition' exact or isb; the paper definition uses the rpy topics")
        try:
            self.alignment = core_mounting.make_alignment(
                self.definition, self.chain, self.posture, self.max_motion_deg, window,
                self.mounting_file, missing_file_ok=True)
        except core_mounting.MountingError as exc:
            raise ParameterValueError(f"parameter 'mounting_file': {exc}") from None
        if self.alignment.mounting is not None:
            unaligned = [s for s in self.chain.sensors.values() if s not in self.alignment.mounting.rotations]
            self.get_logger().info(f'{self.mounting_file}: {self.alignment.mounting.describe()}'
                                   + (f' (not in the file, not aligned: {", ".join(unaligned)})' if unaligned else ''))
        elif self.mounting_file:
            self.get_logger().info(f'{self.mounting_file} does not exist yet: a capture will write it')
        self.recent = core_mounting.RecentPairs(float(cfg['reference_duration']), self.chain)
        self.create_service(Trigger, '~/capture_reference', self.on_capture)
        self.create_service(Trigger, '~/clear_mounting', self.on_clear)

    def on_capture(self, request, response):
        """Capture the mounting from the last reference_duration seconds of samples."""
        with self.lock:
            return self._capture(response)

    def _capture(self, response):
        if self.definition == 'paper':
            response.success, response.message = False, 'mounting alignment needs definition exact or isb'
            return response
        try:
            axes = () if self.alignment.mounting is None else self.alignment.mounting.joint_axes
            m = self.recent.capture(self.posture, self.max_motion_deg, axes)
        except ValueError as exc:  # MountingError, or numpy's on degenerate input: a reply, not a crash
            response.success, response.message = False, str(exc)
            self.get_logger().warning(f'capture refused: {exc}')
            return response
        response.success, response.message = True, self._use(m)  # replaces a capture still waiting at start
        return response

    def on_clear(self, request, response):
        with self.lock:
            self.alignment.use(None)
        response.success, response.message = True, 'mounting alignment cleared (file left as it is)'
        self.get_logger().info(response.message)
        return response

    def _use(self, m: core_mounting.Mounting) -> str:
        """Make ``m`` the mounting in use, save it when a file is set; the log line."""
        self.alignment.use(m)
        text = m.describe()
        if self.mounting_file:
            try:
                core_mounting.save(m, self.mounting_file)
            except OSError as exc:
                text += f'; in use but NOT saved to {self.mounting_file}: {exc}'
                self.get_logger().warning(text)
                return text
            text += f'; saved to {self.mounting_file}'
        self.get_logger().info(text)
        return text

    def on_direct(self, prefix: str, data: bytes, rpy: bytes | None) -> None:
        """lab: one output of the orientation stage for the sensor whose topics start with
        ``prefix`` (resolved): imu/data, and rpy for the paper definition."""
        role = self.role_of.get(prefix)
        if role is None:
            return
        with self.lock:
            if self.definition == 'paper':
                if rpy is not None:
                    self.on_rpy(role, rpy)
            else:
                self.on_imu(role, data)

    def on_rpy(self, role: str, raw: bytes) -> None:
        msg = read_raw(raw, Vector3Stamped, cdr_fast.vector3_in)
        if msg is not None:
            self.on_sample(role, msg.stamp_ns, np.array(msg.vector))

    def on_imu(self, role: str, raw: bytes) -> None:
        msg = read_raw(raw, Imu, cdr_fast.ImuIn.of)
        if msg is None:
            return
        (x, y, z, w), cov0 = cdr_fast.imu_orientation(msg)
        if cov0 == -1.0 or not (x or y or z or w) or not math.isfinite(x + y + z + w):
            return  # no orientation in this sample
        R = np.array(core_orientation.quat_to_matrix9(x, y, z, w)).reshape(3, 3)
        self.on_sample(role, msg.stamp_ns, R)

    def on_sample(self, role: str, t: int, value) -> None:
        """One segment sample in: the joint merge (core.joint_merge) says when to publish
        and with which samples (at start, samples that came before another segment's first
        one go out with it)."""
        waiting = self.merge.waiting is not None
        outs = self.merge.update(role, t, value)
        if waiting and self.merge.waiting is None:
            self.get_logger().info(f'every segment heard ({role} last): {len(outs)} joint states from the '
                                   f'{self.merge.waited} samples come by then, in stamp order')
        if self.merge.changes:
            for _, use, _ in self.merge.changes:
                if use:
                    self.get_logger().info(f'trunk sensor {self.trunk_name!r} heard: shoulder angles relative '
                                           'to the thorax')
                else:
                    self.get_logger().warning(f'trunk sensor {self.trunk_name!r} silent for more than '
                                              f'{self.trunk_timeout:g} s: shoulder angles relative '
                                              'to magnetic north')
            self.merge.changes.clear()
        for out in outs:
            self.publish(*out)

    def publish(self, stamp_ns: int, values: dict) -> None:
        """One joint state from the segments' samples ``values`` (core.chain)."""
        if self.definition != 'paper':
            t = ns_to_stamp(stamp_ns)
            self.recent.add_segments(t, values)
            if self.alignment.active:
                values, event = self.alignment.align(t, values)
                if isinstance(event, core_mounting.Mounting):
                    self._use(event)
                elif event is not None:
                    kept = 'none' if self.alignment.mounting is None else self.alignment.mounting.describe()
                    self.get_logger().error(f'{event}; the mounting in use stays: {kept}')
        angles = self.chain.angles(self.definition, values, self.side)
        self.pub.publish(self.out(stamp_ns, np.asarray(angles, dtype=float).reshape(len(self.names)).tolist()))
        self.count += 1


def main(args=None) -> int:
    from wimu_ros.nodes.params import run_node
    return run_node(JointAnglesNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
