"""Simulated sessions as bags: what the driver would have published, plus the truth.

The session's wire bytes go through the driver's own core (``DriverCore``,
default layout and calibration, receive stamps = simulated time), so the
sensor topics hold exactly what the driver node publishes for those bytes:
``/wimu/<sensor>/imu/mag`` and ``imu/data_raw`` per sample, ``/wimu/raw``
(WimuPacket) per packet when that type is installed, and
``/reference/joint_states`` (the true joint angles) per sample instant.

Long sessions are simulated and written in chunks (``session_chunks``), so
memory stays flat however long the recording.
"""
from __future__ import annotations

import itertools
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from wimu_ros.bag import writer as wr
from wimu_ros.bag.typestore import WIMU_PACKET, has_type
from wimu_ros.core.driver_core import DriverCore
from wimu_ros.core.layout import PacketDecoder
from wimu_ros.core.simulate import ArmTrajectory, Session, stream_sessions

REFERENCE_TOPIC = '/reference/joint_states'
DEFAULT_T0 = 1_700_000_000.0
"""Default session start (epoch seconds) so stamps look like a real recording."""
CHUNK_SECONDS = 60.0
"""Longest stretch ``session_chunks`` simulates at once (a session up to this long is
one ``simulate_session``)."""


def sensor_topics(name: str) -> tuple[str, str]:
    """(data_raw, mag) topics of a sensor."""
    return f'/wimu/{name}/imu/data_raw', f'/wimu/{name}/imu/mag'


def session_chunks(protocol: str = 'free', duration: float | None = None, rate_hz: float = 20.0,
                   chunk_seconds: float = CHUNK_SECONDS, **kwargs: Any) -> Iterator[Session]:
    """One session of ``duration`` s (default: the protocol's) as consecutive chunks of
    ``chunk_seconds`` (``core.simulate.stream_sessions`` with ``total``).

    ``kwargs`` go to ``simulate_session``. Together the chunks hold exactly the
    samples of ``simulate_session(protocol, duration, rate_hz, ...)``, on one
    continuous trajectory with continuing packet numbers; the first chunk
    equals the first ``chunk_seconds`` of that session, later ones draw their
    own noise. Same arguments, same chunks.
    """
    if duration is None:
        duration = ArmTrajectory(protocol, kwargs.get('speed', 'slow'), kwargs.get('side', 'right'),
                                 kwargs.get('heading', 0.0), kwargs.get('start_rest')).default_duration
    yield from stream_sessions(protocol, chunk_seconds, rate_hz, total=duration, **kwargs)


def write_session(out: str | Path, session: Session | Iterable[Session], t0: float = DEFAULT_T0,
                  storage: str = 'sqlite3', raw: bool = True) -> dict[str, int]:
    """Write a session (or its consecutive chunks, in order) to a new bag; messages per topic.

    Bag (log) times equal the header stamps. One driver core decodes all
    chunks, as one live driver would. ``raw`` adds /wimu/raw when
    WimuPacket.msg is installed (silently skipped otherwise: see
    ``has_type(WIMU_PACKET)``).
    """
    chunks = iter([session] if isinstance(session, Session) else session)
    first = next(chunks, None)
    if first is None:
        raise ValueError(f'{out}: no session to write')
    names = {s.node_id: s.name for s in first.sensors}
    core = DriverCore(PacketDecoder.from_config(), names, first.rate_hz)
    with_raw = raw and has_type(WIMU_PACKET)
    joint_names = first.joint_names
    chunks = itertools.chain([first], chunks)
    del first  # each chunk is freed once written
    with wr.BagWriter(out, storage) as bag:
        for part in chunks:
            _write_chunk(bag, core, part, t0, joint_names, with_raw)
            del part  # before the next chunk is simulated
        return dict(bag.counts)


def _write_chunk(bag: wr.BagWriter, core: DriverCore, part: Session, t0: float,
                 joint_names: list[str], with_raw: bool) -> None:
    """One chunk's wire bytes through the driver core, with its reference joint states."""
    reference = iter(zip(part.t, part.angles))
    next_ref = next(reference, None)

    def write_reference_until(t: float | None) -> None:
        nonlocal next_ref
        while next_ref is not None and (t is None or next_ref[0] <= t):
            stamp = wr.seconds_to_ns(t0 + float(next_ref[0]))
            bag.write(REFERENCE_TOPIC, wr.JOINT_STATE, stamp,
                      wr.joint_state_msg(stamp, joint_names, next_ref[1]))
            next_ref = next(reference, None)

    for item in part.wire:
        write_reference_until(item.t)
        for r in core.feed(item.data, t0 + item.t):
            stamp = wr.seconds_to_ns(r.stamp)
            data_raw, mag = sensor_topics(r.sensor)
            if with_raw and r.sample_index == 0:
                bag.write(wr.RAW_TOPIC, WIMU_PACKET, stamp,
                          wr.wimu_packet_msg(stamp, r.frame_id, r.packet, r.raw))
            if r.mag is not None:
                bag.write(mag, wr.MAG, stamp, wr.mag_msg(stamp, r.frame_id, r.mag))
            bag.write(data_raw, wr.IMU, stamp, wr.imu_msg(stamp, r.frame_id, r.accel, r.gyro))
    write_reference_until(None)
