"""The orientation node in its own process reads any REP 145 IMU namespace
(`prefixes`), pairs data_raw with mag by stamp, and publishes the exact
orientation of a sensor held still in a known attitude."""
import os
import signal
import subprocess
import sys
import time

import numpy as np
from scipy.spatial.transform import Rotation

from conftest import seen_by
from wimu_ros.core import frames

TRUE = dict(pitch=np.radians(70.0), yaw=np.radians(-35.0), roll=np.radians(20.0))


def test_orientation_node_on_a_foreign_imu_namespace(ros_env, tmp_path):
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from sensor_msgs.msg import Imu, MagneticField

    R = frames.rotation_from_angles(**TRUE)
    accel = R.T @ np.array([0.0, 0.0, frames.G0])            # specific force, sensor frame
    mag = R.T @ frames.earth_field(np.radians(60.0), 48e-6)  # tesla, sensor frame

    log = open(tmp_path / 'orientation.log', 'w')
    proc = subprocess.Popen([sys.executable, '-m', 'wimu_ros.nodes.orientation', '--ros-args',
                             '-p', "prefixes:=['/']", '-p', 'method:=ecompass', '-p', 'publish_rpy:=always'],
                            env=ros_env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    rclpy.init()
    node = rclpy.create_node('foreign_imu')
    out, rpy = [], []
    sub_out = node.create_subscription(Imu, '/imu/data', out.append, 100)
    sub_rpy = node.create_subscription(Vector3Stamped, '/rpy', rpy.append, 100)
    pub_imu = node.create_publisher(Imu, '/imu/data_raw', 100)
    pub_mag = node.create_publisher(MagneticField, '/imu/mag', 100)
    try:
        deadline = time.monotonic() + 30
        # this node's writers matched the node's readers (reliable: what they publish from now
        # on is kept until the node's readers, matched in turn, have acknowledged it), its
        # readers matched the node's writers, and (seen_by) the node's writers matched them
        while (pub_imu.get_subscription_count() == 0 or pub_mag.get_subscription_count() == 0
               or sub_out.get_publisher_count() == 0 or sub_rpy.get_publisher_count() == 0):
            assert time.monotonic() < deadline and proc.poll() is None, (tmp_path / 'orientation.log').read_text()
            rclpy.spin_once(node, timeout_sec=0.05)
        seen_by(node, '/wimu_orientation', alive=lambda: proc.poll() is None)
        for k in range(30):
            stamp = node.get_clock().now().to_msg()
            m = MagneticField()
            m.header.stamp, m.header.frame_id = stamp, 'other_imu'
            m.magnetic_field.x, m.magnetic_field.y, m.magnetic_field.z = (float(v) for v in mag)
            i = Imu()
            i.header.stamp, i.header.frame_id = stamp, 'other_imu'
            i.orientation_covariance[0] = -1.0
            i.angular_velocity_covariance[0] = -1.0
            i.linear_acceleration.x, i.linear_acceleration.y, i.linear_acceleration.z = (float(v) for v in accel)
            # alternate which topic goes first: pairing is by stamp, not by order
            for msg, pub in ((i, pub_imu), (m, pub_mag))[::(1 if k % 2 else -1)]:
                pub.publish(msg)
            rclpy.spin_once(node, timeout_sec=0.02)
        deadline = time.monotonic() + 10
        while (len(out) < 30 or len(rpy) < 30) and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        node.destroy_node()
        rclpy.shutdown()
        os.killpg(proc.pid, signal.SIGINT)
        code = proc.wait(timeout=15)
    assert code == 0
    assert len(out) == 30 and len(rpy) == 30, (len(out), len(rpy), (tmp_path / "orientation.log").read_text())
    last = out[-1]
    assert last.header.frame_id == 'other_imu'
    assert last.orientation_covariance[0] > 0
    q = [last.orientation.x, last.orientation.y, last.orientation.z, last.orientation.w]
    err = Rotation.from_matrix(R).inv() * Rotation.from_quat(q)
    assert err.magnitude() < 1e-6
    v = rpy[-1].vector
    np.testing.assert_allclose([v.x, v.y, v.z], [TRUE['pitch'], TRUE['yaw'], TRUE['roll']], atol=1e-6)


def test_constraint_prefixes_follow_the_prefixes_rule():
    """A relative prefix in ``constraints`` is resolved in the node's namespace, as ``prefixes``
    is (it was refused: "must start with '/'"); absolute ones as given; unknown ones named."""
    import pytest
    from wimu_ros.nodes.orientation import ParameterValueError, constraint_specs
    cfg = {'constraints': ['lab/a:/ns/lab/b/:hinge:0,0,1'], 'constraint': 'none', 'method': 'fused',
           'shoulder_sensor': 'upper_arm', 'elbow_sensor': 'forearm', 'trunk_sensor': ''}
    where = lambda p: '/ns/' + p  # noqa: E731 (the node in namespace /ns)
    (spec,) = constraint_specs(cfg, ['/ns/lab/a', '/ns/lab/b'], where)
    assert (spec.parent, spec.child, spec.kind, spec.axis_a) == ('/ns/lab/a', '/ns/lab/b', 'hinge', (0.0, 0.0, 1.0))
    with pytest.raises(ParameterValueError, match=r"parameter 'constraints' 'lab/a:/ns/lab/b/:hinge:0,0,1': "
                                                  r"unknown prefix '/ns/lab/a'; sensors: /lab/a, /ns/lab/b"):
        constraint_specs(cfg, ['/lab/a', '/ns/lab/b'], where)
