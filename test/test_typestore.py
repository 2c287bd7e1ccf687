"""The small type store (``common_typestore``) against the full one (rosbags' Jazzy store)."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from wimu_ros.bag import typestore as ts
from wimu_ros.bag import writer as wr


def _common_names():
    return sorted(ts.common_typestore().fielddefs)


def test_common_types_are_rosbags_jazzy_types_field_by_field():
    full, common = ts.typestore(), ts.common_typestore()
    names = _common_names()
    assert set(ts.COMMON_FIELDDEFS) <= set(names) and ts.WIMU_PACKET in names
    for name in names:
        assert common.fielddefs[name] == full.fielddefs[name], name
        assert common.generate_msgdef(name, ros_version=2) == full.generate_msgdef(name, ros_version=2), name
        assert common.hash_rihs01(name) == full.hash_rihs01(name), name
        assert ts.store_for(name) is common
    # what the bag tools write, whole: every type they hold is there too
    for name in (wr.IMU, wr.MAG, wr.JOINT_STATE, wr.VECTOR3_STAMPED, wr.DIAGNOSTIC_ARRAY, wr.CLOCK):
        assert ts._known(common, name), name


@pytest.mark.parametrize('name', ['geometry_msgs/msg/PoseStamped', 'sensor_msgs/msg/Image',
                                  'no_such_msgs/msg/Thing'])
def test_other_types_come_from_the_full_store(name):
    assert ts.store_for(name) is ts.typestore()
    assert not ts._known(ts.common_typestore(), name)


def test_a_type_holding_an_unknown_one_is_not_taken_from_the_small_store():
    common = ts.common_typestore()
    common.fielddefs['wimu_test/msg/Holder'] = ([], [('pose', (ts.T.NAME, 'geometry_msgs/msg/Pose'))])
    try:
        assert ts.store_for('wimu_test/msg/Holder') is ts.typestore()
    finally:
        del common.fielddefs['wimu_test/msg/Holder']


def _imu(store):
    t = store.types
    return t[wr.IMU](header=t['std_msgs/msg/Header'](stamp=t['builtin_interfaces/msg/Time'](sec=17, nanosec=5),
                                                    frame_id='forearm'),
                     orientation=t['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.6, w=0.8),
                     orientation_covariance=np.full(9, 0.5),
                     angular_velocity=t['geometry_msgs/msg/Vector3'](x=1.0, y=2.0, z=3.0),
                     angular_velocity_covariance=np.zeros(9),
                     linear_acceleration=t['geometry_msgs/msg/Vector3'](x=0.0, y=0.0, z=9.81),
                     linear_acceleration_covariance=np.zeros(9))


def test_messages_serialise_the_same_in_both_stores():
    full, common = ts.typestore(), ts.common_typestore()
    data = bytes(common.serialize_cdr(_imu(common), wr.IMU))
    assert data == bytes(full.serialize_cdr(_imu(full), wr.IMU))
    back = full.deserialize_cdr(data, wr.IMU)
    assert back.header.frame_id == 'forearm' and back.linear_acceleration.z == 9.81
    assert common.deserialize_cdr(data, wr.IMU).orientation.z == 0.6


def test_wimu_process_does_not_build_the_full_store(tmp_path):
    """``wimu process`` of a simulated bag (sensor, raw, reference topics) writes its bag from the
    small store alone: rosbags' per-distro store modules are never imported."""
    from wimu_ros.bag.simulated import write_session
    from wimu_ros.core.simulate import simulate_session

    bag = tmp_path / 'in'
    write_session(bag, simulate_session('free', 5.0, 20.0, 2, gyro=True, seed=3))
    code = ('import json, sys\nfrom wimu_ros import cli\n'
            f'rc = cli.main(["process", {str(bag)!r}, {str(tmp_path / "out")!r}])\n'
            'print(json.dumps([rc, sorted(m for m in sys.modules if m.startswith("rosbags.typesys.stores."))]))')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, check=True, timeout=300)
    rc, stores = json.loads(out.stdout.strip().splitlines()[-1])
    assert rc == 0 and stores == []
    assert (tmp_path / 'out' / 'metadata.yaml').is_file()
