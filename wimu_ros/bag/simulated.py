"""Simulated sessions as bags: what the driver would have published, plus the truth.

The session's wire bytes go through the driver's own core (``DriverCore``,
default layout and calibration, receive stamps = simulated time), so the
sensor topics hold exactly what the driver node publishes for those bytes:
``/wimu/<sensor>/imu/mag`` and ``imu/data_raw`` per sample, ``/wimu/raw``
(WimuPacket) per packet when that type is installed, and
``/reference/joint_states`` (the true joint angles) per sample instant.
"""
from __future__ import annotations

from pathlib import Path

from wimu_ros.bag import writer as wr
from wimu_ros.bag.typestore import WIMU_PACKET, has_type
from wimu_ros.core.driver_core import DriverCore
from wimu_ros.core.layout import PacketDecoder
from wimu_ros.core.simulate import Session

REFERENCE_TOPIC = '/reference/joint_states'
DEFAULT_T0 = 1_700_000_000.0
"""Default session start (epoch seconds) so stamps look like a real recording."""


def sensor_topics(name: str) -> tuple[str, str]:
    """(data_raw, mag) topics of a sensor."""
    return f'/wimu/{name}/imu/data_raw', f'/wimu/{name}/imu/mag'


def write_session(out: str | Path, session: Session, t0: float = DEFAULT_T0,
                  storage: str = 'sqlite3', raw: bool = True) -> dict[str, int]:
    """Write ``session`` to a new bag; returns messages per topic.

    Bag (log) times equal the header stamps. ``raw`` adds /wimu/raw when
    WimuPacket.msg is installed (silently skipped otherwise: see
    ``has_type(WIMU_PACKET)``).
    """
    names = {s.node_id: s.name for s in session.sensors}
    core = DriverCore(PacketDecoder.from_config(), names, session.rate_hz)
    with_raw = raw and has_type(WIMU_PACKET)
    reference = iter(zip(session.t, session.angles))
    next_ref = next(reference, None)
    joint_names = session.joint_names
    with wr.BagWriter(out, storage) as bag:
        def write_reference_until(t: float | None) -> None:
            nonlocal next_ref
            while next_ref is not None and (t is None or next_ref[0] <= t):
                stamp = wr.seconds_to_ns(t0 + float(next_ref[0]))
                bag.write(REFERENCE_TOPIC, wr.JOINT_STATE, stamp,
                          wr.joint_state_msg(stamp, joint_names, next_ref[1]))
                next_ref = next(reference, None)

        for item in session.wire:
            write_reference_until(item.t)
            for r in core.feed(item.data, t0 + item.t):
                stamp = wr.seconds_to_ns(r.stamp)
                data_raw, mag = sensor_topics(r.sensor)
                if with_raw and r.sample_index == 0:
                    bag.write(wr.RAW_TOPIC, WIMU_PACKET, stamp,
                              wr.wimu_packet_msg(stamp, r.frame_id, r.packet, r.raw))
                if r.mag is not None:
                    bag.write(mag, wr.MAG, stamp, wr.mag_msg(stamp, r.frame_id, r.mag))
                bag.write(data_raw, wr.IMU, stamp,
                          wr.imu_msg(stamp, r.frame_id, r.accel, r.gyro))
        write_reference_until(None)
        return dict(bag.counts)
