"""joint_angles node: two sensors' orientations -> /arm/joint_states.

Publishes sensor_msgs/JointState with the five joint angles (rad) on every
update of either sensor once both have been heard. ``definition``:
- ``paper``: the paper's definitions from the sensors' rpy topics
  (alpha = pitch, yaw, roll of the upper arm; sigma1 = angle between the
  two (pitch, yaw) directions; sigma2 = roll2 - roll1);
- ``exact``: the same angles computed exactly from the two orientations;
- ``isb``: ISB-style shoulder and elbow angles from the two orientations;
- ``auto`` (default): ``paper`` when ``method`` is paper, else ``exact``.
The maths is wimu_ros.core.arm; this node only subscribes and publishes.
"""
from __future__ import annotations

from collections import deque

import numpy as np
from geometry_msgs.msg import Vector3Stamped
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Imu, JointState

from wimu_ros.core import arm
from wimu_ros.core import orientation as core_orientation
from wimu_ros.core.pipeline import resolve_definition
from wimu_ros.nodes.params import Param, declare_all

# deep queues: a busy machine may stall a node for a moment; nothing is lost
QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
DEFINITIONS = ('auto', 'paper', 'exact', 'isb')

PARAMS = [
    Param('side', 'right', 'which arm: joint names start with it', choices=('right', 'left')),
    Param('shoulder_sensor', 'upper_arm', 'sensor on the lower upper arm',
          check=lambda v: bool(v) and str(v).replace('_', '').isalnum(), allowed='a sensor name'),
    Param('elbow_sensor', 'forearm', 'sensor on the lower forearm',
          check=lambda v: bool(v) and str(v).replace('_', '').isalnum(), allowed='a sensor name'),
    Param('method', 'ecompass', 'orientation method of the orientation node',
          choices=core_orientation.METHODS),
    Param('definition', 'auto', 'joint angle definitions', choices=DEFINITIONS),
    Param('namespace', '/wimu', 'where the sensors publish (<namespace>/<sensor>/...)',
          check=lambda v: str(v).startswith('/'), allowed="a namespace starting with '/'"),
    Param('max_skew', 0.0, 'publish only when the two samples are at most this far apart (s); '
          '0 = on every update with the other sensor\'s latest sample (the paper)',
          check=lambda v: float(v) >= 0.0, allowed='>= 0.0'),
]


class JointAnglesNode(Node):
    def __init__(self, **kwargs):
        super().__init__('wimu_joint_angles', **kwargs)
        cfg = declare_all(self, PARAMS)
        self.definition = resolve_definition(cfg['definition'], cfg['method'])
        self.side = cfg['side']
        self.names = arm.joint_names(cfg['side'])
        # recent samples per sensor: (stamp ns, rpy or rotation matrix)
        self.history = {'upper': deque(maxlen=16), 'forearm': deque(maxlen=16)}
        self.max_skew_ns = int(round(float(cfg['max_skew']) * 1e9))
        self.pub = self.create_publisher(JointState, '/arm/joint_states', QOS)
        ns = cfg['namespace'].rstrip('/')
        for role, sensor in (('upper', cfg['shoulder_sensor']), ('forearm', cfg['elbow_sensor'])):
            if self.definition == 'paper':
                self.create_subscription(Vector3Stamped, f'{ns}/{sensor}/rpy',
                                         lambda m, r=role: self.on_rpy(r, m), QOS)
            else:
                self.create_subscription(Imu, f'{ns}/{sensor}/imu/data',
                                         lambda m, r=role: self.on_imu(r, m), QOS)
        self.count = 0
        self.get_logger().info(f'{self.definition} joint angles from {ns}/{cfg["shoulder_sensor"]} '
                               f'and {ns}/{cfg["elbow_sensor"]}')

    def on_rpy(self, role: str, msg: Vector3Stamped) -> None:
        self.on_sample(role, msg.header.stamp, np.array([msg.vector.x, msg.vector.y, msg.vector.z]))

    def on_imu(self, role: str, msg: Imu) -> None:
        o = msg.orientation
        if msg.orientation_covariance[0] == -1.0 or not (o.x or o.y or o.z or o.w):
            return  # no orientation in this sample
        R = np.array(core_orientation.quat_to_matrix9(o.x, o.y, o.z, o.w)).reshape(3, 3)
        self.on_sample(role, msg.header.stamp, R)

    def on_sample(self, role: str, stamp, value) -> None:
        """One sensor sample in. With max_skew 0, publish with the other sensor's latest
        sample, stamped as this one. With max_skew > 0, publish once per pair of samples
        at most max_skew apart, when the second of them arrives (in whatever order DDS
        delivers the two topics), stamped with the later of the two."""
        t = stamp.sec * 1_000_000_000 + stamp.nanosec
        other = 'forearm' if role == 'upper' else 'upper'
        self.history[role].append((t, value))
        if not self.history[other]:
            return
        if self.max_skew_ns == 0:
            t_other, v_other = self.history[other][-1]
            out_stamp = stamp
        else:
            t_other, v_other = min(self.history[other], key=lambda e: abs(e[0] - t))
            if abs(t_other - t) > self.max_skew_ns:
                return
            out_stamp = stamp if t >= t_other else self._stamp(t_other)
        up, fo = (value, v_other) if role == 'upper' else (v_other, value)
        self.publish(out_stamp, up, fo)

    @staticmethod
    def _stamp(t_ns: int):
        from builtin_interfaces.msg import Time
        return Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)

    def publish(self, stamp, up, fo) -> None:
        angles = arm.angles_for(self.definition, up, fo, self.side)
        msg = JointState()
        msg.header.stamp = stamp
        msg.header.frame_id = ''
        msg.name = self.names
        msg.position = np.asarray(angles, dtype=float).reshape(5).tolist()
        self.pub.publish(msg)
        self.count += 1


def main(args=None) -> int:
    from wimu_ros.nodes.params import run_node
    return run_node(JointAnglesNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
