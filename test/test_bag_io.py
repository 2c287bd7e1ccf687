"""Bag writer, reader and type store: exact round trips, ROS 1 input, clear errors."""
from __future__ import annotations

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.typesys import Stores, get_typestore

from wimu_ros.bag import reader as rd
from wimu_ros.bag import writer as wr
from wimu_ros.bag.typestore import typestore

NAMES = [f'right_{j}' for j in ('shoulder_elevation', 'shoulder_direction',
                                 'shoulder_rotation', 'elbow_flexion', 'forearm_rotation')]


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_write_read_round_trip(tmp_path, storage):
    out = tmp_path / 'a.bag'
    t0 = 1_700_000_000_123_456_789
    with wr.BagWriter(out, storage) as bag:
        for k in range(30):
            t = t0 + k * 10_000_000
            bag.write('/wimu/forearm/imu/data_raw', wr.IMU, t,
                      wr.imu_msg(t, 'forearm', [0.1 * k, -9.8, 0.25], [k, 2.0, -3.0]))
            bag.write('/wimu/forearm/imu/mag', wr.MAG, t, wr.mag_msg(t, 'forearm', [2e-5, -4e-5, k * 1e-6]))
            bag.write('/arm/joint_states', wr.JOINT_STATE, t,
                      wr.joint_state_msg(t, NAMES, np.arange(5) * 0.1 + k))
        bag.write('/wimu/forearm/rpy', wr.VECTOR3_STAMPED, t0, wr.vector3_stamped_msg(t0, 'forearm', [1, 2, 3]))
        assert bag.counts == {'/wimu/forearm/imu/data_raw': 30, '/wimu/forearm/imu/mag': 30,
                              '/arm/joint_states': 30, '/wimu/forearm/rpy': 1}
    with rd.BagReader(out) as bag:
        assert not bag.is_ros1
        assert {t: i.count for t, i in bag.topics.items()} == {
            '/wimu/forearm/imu/data_raw': 30, '/wimu/forearm/imu/mag': 30,
            '/arm/joint_states': 30, '/wimu/forearm/rpy': 1}
        assert bag.start_time == t0 and bag.end_time == t0 + 29 * 10_000_000
        imus = [(t, m) for _, _, t, m in bag.messages(['/wimu/forearm/imu/data_raw'])]
        assert [t for t, _ in imus] == [t0 + k * 10_000_000 for k in range(30)]
        t, m = imus[7]
        assert wr.stamp_ns(m.header) == t and m.header.frame_id == 'forearm'
        assert (m.linear_acceleration.x, m.linear_acceleration.y) == (0.1 * 7, -9.8)
        assert m.angular_velocity.x == 7.0
        assert m.orientation_covariance[0] == -1.0  # REP 145: no orientation
        js = [m for _, _, _, m in bag.messages(['/arm/joint_states'])]
        assert js[3].name == NAMES
        np.testing.assert_array_equal(js[3].position, np.arange(5) * 0.1 + 3)
        mags = [m for _, _, _, m in bag.messages(['/wimu/forearm/imu/mag'])]
        assert mags[29].magnetic_field.z == 29e-6
        # time order across topics
        times = [t for _, _, t, _ in bag.raw_messages()]
        assert times == sorted(times) and len(times) == 91


def test_writer_errors(tmp_path):
    out = tmp_path / 'x.bag'
    with wr.BagWriter(out) as bag:
        bag.write('/arm/joint_states', wr.JOINT_STATE, 1, wr.joint_state_msg(1, ['a'], [0.5]))
        with pytest.raises(ValueError, match='/arm/joint_states.*already written as'):
            bag.add_topic('/arm/joint_states', wr.IMU)
        with pytest.raises(KeyError, match='/x.*no_pkg/msg/Nope'):
            bag.add_topic('/x', 'no_pkg/msg/Nope')
    with pytest.raises(FileExistsError, match='x.bag'):
        wr.BagWriter(out)
    with pytest.raises(ValueError, match="storage 'zip'"):
        wr.BagWriter(tmp_path / 'y.bag', 'zip')
    with pytest.raises(ValueError, match='2 names but 3 positions'):
        wr.joint_state_msg(0, ['a', 'b'], [1, 2, 3])
    with pytest.raises(FileNotFoundError, match='nothing.bag'):
        rd.BagReader(tmp_path / 'nothing.bag')
    # the bag written before the errors is intact
    with rd.BagReader(out) as bag:
        assert bag.topics['/arm/joint_states'].count == 1


def test_ros1_bag_is_read_as_ros2(tmp_path):
    store1 = get_typestore(Stores.ROS1_NOETIC)
    Imu1 = store1.types['sensor_msgs/msg/Imu']
    Header1 = store1.types['std_msgs/msg/Header']
    Time1 = store1.types['builtin_interfaces/msg/Time']
    V3 = store1.types['geometry_msgs/msg/Vector3']
    Q = store1.types['geometry_msgs/msg/Quaternion']
    path = tmp_path / 'other_imu.bag'
    with Writer1(path) as w:
        conn = w.add_connection('/imu/data_raw', 'sensor_msgs/msg/Imu', typestore=store1)
        for k in range(5):
            msg = Imu1(header=Header1(seq=k, stamp=Time1(sec=10 + k, nanosec=500), frame_id='imu_link'),
                       orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0), orientation_covariance=np.full(9, -1.0),
                       angular_velocity=V3(x=0.5 * k, y=0.0, z=0.0), angular_velocity_covariance=np.zeros(9),
                       linear_acceleration=V3(x=0.0, y=0.0, z=9.81), linear_acceleration_covariance=np.zeros(9))
            w.write(conn, (10 + k) * 1_000_000_000, store1.serialize_ros1(msg, 'sensor_msgs/msg/Imu'))
    with rd.BagReader(path) as bag:
        assert bag.is_ros1
        assert bag.topics['/imu/data_raw'].msgtype == 'sensor_msgs/msg/Imu'
        assert (bag.start_time, bag.end_time) == (10_000_000_000, 14_000_000_000)
        assert rd.imu_prefixes(bag.topics) == ['']
        raws = list(bag.raw_messages())
        assert len(raws) == 5
        # the bytes are ROS 2 CDR: the Jazzy type store decodes them
        m = typestore().deserialize_cdr(raws[3][3], 'sensor_msgs/msg/Imu')
        assert (m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id) == (13, 500, 'imu_link')
        assert m.angular_velocity.x == 1.5 and m.linear_acceleration.z == 9.81
        # and can be copied into a rosbag2 bag as they are
        with wr.BagWriter(tmp_path / 'copy.bag') as out:
            for topic, msgtype, t, raw in raws:
                out.write_raw(topic, msgtype, t, raw)
    with rd.BagReader(tmp_path / 'copy.bag') as bag:
        msgs = [m for _, _, _, m in bag.messages()]
        assert [m.header.stamp.sec for m in msgs] == [10, 11, 12, 13, 14]


def test_prefixes_and_topic_selection():
    topics = ['/wimu/upper_arm/imu/data_raw', '/wimu/upper_arm/imu/mag', '/wimu/forearm/imu/data_raw',
              '/imu/data_raw', '/arm/joint_states', '/diagnostics']
    assert rd.imu_prefixes(topics) == ['', '/wimu/forearm', '/wimu/upper_arm']
    assert rd.select_topics(topics, ['/wimu/*']) == ['/wimu/forearm/imu/data_raw',
                                                     '/wimu/upper_arm/imu/data_raw', '/wimu/upper_arm/imu/mag']
    assert rd.select_topics(topics, ['/diagnostics', '/arm/*']) == ['/arm/joint_states', '/diagnostics']
    assert rd.select_topics(topics, None) == sorted(topics)
    assert rd.normalize_prefix('/') == '' and rd.normalize_prefix('wimu/forearm/') == '/wimu/forearm'
    assert rd.prefix_topic('/', rd.DATA_RAW) == '/imu/data_raw'
    assert rd.prefix_topic('/wimu/forearm', rd.MAG) == '/wimu/forearm/imu/mag'
    assert rd.sensor_name('/wimu/forearm') == 'forearm' and rd.sensor_name('/') == 'imu'
