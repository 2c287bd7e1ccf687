"""The rosbags type store used by every bag tool: ROS 2 Jazzy plus wimu_ros's own types.

Custom message types are read from ``msg_defs/*.msg`` (the source tree, or
``share/wimu_ros/msg_defs`` of an install) and registered as
``wimu_ros/msg/<Name>``.

``COMMON_FIELDDEFS`` restates 13 definitions rosbags' Jazzy store has, so that the bag tools
that write and read only those (``wimu process``) never import rosbags' store modules:
``rosbags.typesys.stores.ros2_jazzy`` imports the store of every distro before it (iron,
humble, galactic, foxy, eloquent, dashing). Measured against a lazy ``get_typestore(
Stores.ROS2_JAZZY)`` in ``store_for`` instead (2026-12-15 19:01-19:05 UTC, main ddd6715, load
11-14, CPU time user+sys, 12 interleaved runs each): ``import wimu_ros.bag.processor`` and
``store_for`` of the five message types 0.440 s against 0.534 s (median; +0.094 s, every
run's difference +0.03 to +0.13 s), a short ``wimu process --method fused`` (40 s, two
sensors at 100 Hz, 16,000 messages) 0.601 s against 0.702 s (+0.10 s). Above the ~0.03 s
worth a second copy, so the copy stays (test_typestore checks it against Jazzy's).
"""
from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path

from rosbags.interfaces import Nodetype as T
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

PACKAGE = 'wimu_ros'
WIMU_PACKET = 'wimu_ros/msg/WimuPacket'
"""Type name of the raw radio packet message (msg_defs/WimuPacket.msg)."""


def msg_def_dirs() -> list[Path]:
    """Folders that may hold wimu_ros's .msg files, most specific first: WIMU_MSG_DEFS,
    then package data, share dirs and the source tree (``wimu_ros.resources``)."""
    from wimu_ros.resources import candidates

    dirs = candidates('msg_defs')
    env = os.environ.get('WIMU_MSG_DEFS')
    if env:
        dirs.insert(0, Path(env))
    return dirs


def custom_msg_files() -> dict[str, Path]:
    """Map type name -> .msg file for wimu_ros's own types (first folder wins)."""
    found: dict[str, Path] = {}
    for folder in msg_def_dirs():
        if not folder.is_dir():
            continue
        for path in sorted(folder.glob('*.msg')):
            found.setdefault(f'{PACKAGE}/msg/{path.stem}', path)
    return found


@lru_cache(maxsize=1)
def typestore() -> Typestore:
    """The shared type store (built once per process).

    Raises ValueError naming the file when a .msg definition does not parse.
    """
    return _with_custom(get_typestore(Stores.ROS2_JAZZY))


def _with_custom(store: Typestore) -> Typestore:
    for name, path in custom_msg_files().items():
        try:
            types = get_types_from_msg(path.read_text(encoding='utf-8'), name)
        except Exception as exc:  # rosbags raises several parser error types
            raise ValueError(f'{path}: cannot parse message definition: {exc}') from exc
        store.register(types)
    return store


COMMON_FIELDDEFS = {
    'builtin_interfaces/msg/Time': ([], [
        ('sec', (T.BASE, ('int32', 0))),
        ('nanosec', (T.BASE, ('uint32', 0))),
    ]),
    'diagnostic_msgs/msg/DiagnosticArray': ([], [
        ('header', (T.NAME, 'std_msgs/msg/Header')),
        ('status', (T.SEQUENCE, ((T.NAME, 'diagnostic_msgs/msg/DiagnosticStatus'), 0))),
    ]),
    'diagnostic_msgs/msg/DiagnosticStatus': ([('OK', 'byte', 0), ('WARN', 'byte', 1), ('ERROR', 'byte', 2), ('STALE', 'byte', 3)], [
        ('level', (T.BASE, ('byte', 0))),
        ('name', (T.BASE, ('string', 0))),
        ('message', (T.BASE, ('string', 0))),
        ('hardware_id', (T.BASE, ('string', 0))),
        ('values', (T.SEQUENCE, ((T.NAME, 'diagnostic_msgs/msg/KeyValue'), 0))),
    ]),
    'diagnostic_msgs/msg/KeyValue': ([], [
        ('key', (T.BASE, ('string', 0))),
        ('value', (T.BASE, ('string', 0))),
    ]),
    'geometry_msgs/msg/Quaternion': ([], [
        ('x', (T.BASE, ('float64', 0))),
        ('y', (T.BASE, ('float64', 0))),
        ('z', (T.BASE, ('float64', 0))),
        ('w', (T.BASE, ('float64', 0))),
    ]),
    'geometry_msgs/msg/Vector3': ([], [
        ('x', (T.BASE, ('float64', 0))),
        ('y', (T.BASE, ('float64', 0))),
        ('z', (T.BASE, ('float64', 0))),
    ]),
    'geometry_msgs/msg/Vector3Stamped': ([], [
        ('header', (T.NAME, 'std_msgs/msg/Header')),
        ('vector', (T.NAME, 'geometry_msgs/msg/Vector3')),
    ]),
    'rosgraph_msgs/msg/Clock': ([], [
        ('clock', (T.NAME, 'builtin_interfaces/msg/Time')),
    ]),
    'sensor_msgs/msg/Imu': ([], [
        ('header', (T.NAME, 'std_msgs/msg/Header')),
        ('orientation', (T.NAME, 'geometry_msgs/msg/Quaternion')),
        ('orientation_covariance', (T.ARRAY, ((T.BASE, ('float64', 0)), 9))),
        ('angular_velocity', (T.NAME, 'geometry_msgs/msg/Vector3')),
        ('angular_velocity_covariance', (T.ARRAY, ((T.BASE, ('float64', 0)), 9))),
        ('linear_acceleration', (T.NAME, 'geometry_msgs/msg/Vector3')),
        ('linear_acceleration_covariance', (T.ARRAY, ((T.BASE, ('float64', 0)), 9))),
    ]),
    'sensor_msgs/msg/JointState': ([], [
        ('header', (T.NAME, 'std_msgs/msg/Header')),
        ('name', (T.SEQUENCE, ((T.BASE, ('string', 0)), 0))),
        ('position', (T.SEQUENCE, ((T.BASE, ('float64', 0)), 0))),
        ('velocity', (T.SEQUENCE, ((T.BASE, ('float64', 0)), 0))),
        ('effort', (T.SEQUENCE, ((T.BASE, ('float64', 0)), 0))),
    ]),
    'sensor_msgs/msg/MagneticField': ([], [
        ('header', (T.NAME, 'std_msgs/msg/Header')),
        ('magnetic_field', (T.NAME, 'geometry_msgs/msg/Vector3')),
        ('magnetic_field_covariance', (T.ARRAY, ((T.BASE, ('float64', 0)), 9))),
    ]),
    'std_msgs/msg/Header': ([], [
        ('stamp', (T.NAME, 'builtin_interfaces/msg/Time')),
        ('frame_id', (T.BASE, ('string', 0))),
    ]),
    'std_msgs/msg/String': ([], [
        ('data', (T.BASE, ('string', 0))),
    ]),
}
"""The ROS 2 Jazzy types the bag tools write and read most (the sensor, orientation, joint
and diagnostics messages, with the types they hold), field by field as rosbags' Jazzy
store has them (test_typestore compares them): ``common_typestore`` holds these alone."""


@lru_cache(maxsize=1)
def common_typestore() -> Typestore:
    """A type store of ``COMMON_FIELDDEFS`` and wimu_ros's own types only: built in a few
    milliseconds, where ``typestore()`` imports rosbags' store modules of every distro back to
    the first (0.05-0.1 s of CPU, a few per cent of ``wimu process`` on an hour's bag)."""
    store = Typestore()
    store.register(COMMON_FIELDDEFS)
    return _with_custom(store)


def _known(store: Typestore, msgtype: str) -> bool:
    """True when ``store`` defines ``msgtype`` and every type it holds."""
    todo, seen = [msgtype], set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        if name not in store.fielddefs:
            return False
        for _, desc in store.fielddefs[name][1]:
            while desc[0] in (T.ARRAY, T.SEQUENCE):
                desc = desc[1][0]
            if desc[0] == T.NAME:
                todo.append(desc[1])
    return True


def store_for(msgtype: str) -> Typestore:
    """``common_typestore()`` when it defines ``msgtype`` whole (the same definitions, message
    definition text, hash and CDR as ``typestore()``'s), else ``typestore()``."""
    common = common_typestore()
    return common if _known(common, msgtype) else typestore()


def has_type(name: str) -> bool:
    """True when the type store knows ``name`` (e.g. 'sensor_msgs/msg/Imu')."""
    return name in typestore().fielddefs
