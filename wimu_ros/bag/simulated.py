"""Simulated sessions as bags: what the driver would have published, plus the truth.

The session's wire bytes go through the driver's own core (``DriverCore``,
default layout, the Shimmer2r defaults of each sensor's accelerometer range,
receive stamps = simulated time; a chunk's wire items at once, ``feed_reads``,
the same readings as ``feed`` of each item, which ``bulk=False`` uses), so the
sensor topics hold exactly what the driver node publishes for those bytes:
``/wimu/<sensor>/imu/mag`` and ``imu/data_raw`` per sample, ``/wimu/raw``
(WimuPacket) per packet when that type is installed, and
``/reference/joint_states`` (the true joint angles) per sample instant.

Long sessions are simulated and written in chunks (``session_chunks``), so
memory stays flat however long the recording.

``reference_orientations`` adds each sensor's true orientation per sample
(sensor_msgs/Imu, only the orientation: the chips' frame -> ENU, what a
perfect orientation filter would put on ``imu/data``) on
``/reference/wimu/<sensor>/imu/data``; ``write_truth`` writes what else
evaluation needs (straps, mountings, joint axes in the sensors' frames) to a
YAML file.
"""
from __future__ import annotations

import itertools
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from wimu_ros.bag import cdr_fast
from wimu_ros.bag import writer as wr
from wimu_ros.bag.typestore import WIMU_PACKET, has_type
from wimu_ros.core import shimmer
from wimu_ros.core.calibration import shimmer_default
from wimu_ros.core.driver_core import DriverCore, ReadingArrays
from wimu_ros.core.settings import DriverSettings, SessionSettings
from wimu_ros.core.layout import PacketDecoder
from wimu_ros.core.simulate import Session, default_duration, stream_sessions
from wimu_ros.core.types import COV_NOT_PROVIDED

REFERENCE_TOPIC = '/reference/joint_states'
REFERENCE_PREFIX = '/reference/wimu'
TRUTH_FORMAT = 'wimu_sim_truth'
DEFAULT_T0 = SessionSettings.declaration('t0').default  # epoch s of the first sample (`wimu simulate --t0`)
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
        duration = default_duration(protocol, **kwargs)
    yield from stream_sessions(protocol, chunk_seconds, rate_hz, total=duration, **kwargs)


def reference_orientation_topic(name: str) -> str:
    """Topic of a sensor's true orientation."""
    return f'{REFERENCE_PREFIX}/{name}/imu/data'


def write_session(out: str | Path, session: Session | Iterable[Session], t0: float = DEFAULT_T0,
                  storage: str = 'sqlite3', raw: bool = True, reference_orientations: bool = False,
                  truth_file: str | Path | None = None, bulk: bool = True) -> dict[str, int]:
    """Write a session (or its consecutive chunks, in order) to a new bag; messages per topic.

    Bag (log) times equal the header stamps. One driver core decodes all
    chunks, as one live driver would. ``raw`` adds /wimu/raw when
    WimuPacket.msg is installed (silently skipped otherwise: see
    ``has_type(WIMU_PACKET)``). ``reference_orientations``, ``truth_file``:
    see the module docstring (the truth file is written from the first chunk).
    ``bulk=False`` decodes wire item by wire item (``DriverCore.feed``, as the live driver
    does) instead of a chunk's items at once (``DriverCore.feed_reads``): the same bag.
    """
    chunks = iter([session] if isinstance(session, Session) else session)
    first = next(chunks, None)
    if first is None:
        raise ValueError(f'{out}: no session to write')
    names = {s.node_id: s.name for s in first.sensors}
    core = DriverCore(DriverSettings.for_sensors(names, rate_hz=first.rate_hz), PacketDecoder.from_config(),
                      calibrations=driver_calibrations(first))
    with_raw = raw and has_type(WIMU_PACKET)
    joint_names = first.joint_names
    truth = truth_dict(first) if truth_file is not None else None
    chunks = itertools.chain([first], chunks)
    del first  # each chunk is freed once written
    write = _write_chunk if bulk else _write_chunk_per_packet
    with wr.BagWriter(out, storage, durable=False) as bag:
        for part in chunks:
            write(bag, core, part, t0, joint_names, with_raw, reference_orientations)
            del part  # before the next chunk is simulated
        counts = dict(bag.counts)
    if truth is not None:
        Path(truth_file).write_text(yaml.safe_dump(truth, sort_keys=False))
    return counts


def driver_calibrations(session: Session) -> dict[int, Any]:
    """The Shimmer2r defaults of each simulated sensor's accelerometer range, as a live
    driver set up for that range (``accel_range: 6g`` for the fast protocols) decodes them."""
    ranges = {id(model): name for name, model in shimmer.ACCEL_RANGES.items()}
    return {s.node_id: shimmer_default(ranges[id(s.accel_model)], node_id=s.node_id)
            for s in session.sensors}


def truth_dict(session: Session) -> dict[str, Any]:
    """The session's static truth as plain data (``write_truth``'s YAML)::

        format: wimu_sim_truth
        chain: arm                      # or hinge
        joint_names: [...]
        sensors:
          upper_arm: {node_id: 1, segment: upper_arm, strap_quaternion_xyzw: [...],
                      misalignment_quaternion_xyzw: [...], mounting_quaternion_xyzw: [...]}
        joint_axes:                     # unit vectors in each sensor's data frame
          elbow: {upper_arm: [x, y, z], forearm: [x, y, z]}

    ``mounting`` is ``core.mounting``'s: R_segment = R_data @ mounting.
    """
    def quat(M: np.ndarray) -> list[float]:
        return [round(float(v), 12) for v in Rotation.from_matrix(M).as_quat()]

    sensors = {}
    for s in session.sensors:
        strap = np.eye(3) if s.strap is None else s.strap
        sensors[s.name] = {'node_id': int(s.node_id), 'segment': s.segment, 'strap_quaternion_xyzw': quat(strap),
                           'misalignment_quaternion_xyzw': quat(s.misalignment),
                           'mounting_quaternion_xyzw': quat(s.mounting)}
    axes = {joint: {name: [round(float(v), 12) for v in a] for name, a in parts.items()}
            for joint, parts in session.joint_axes().items()}
    return {'format': TRUTH_FORMAT, 'chain': session.chain, 'joint_names': list(session.joint_names),
            'sensors': sensors, 'joint_axes': axes}


def _references(part: Session, t0: float, joint_names: list[str], orientations: bool
                ) -> tuple[list[float], np.ndarray, list[bytes], dict[str, list[bytes]]]:
    """A chunk's reference messages: (times, stamps ns, /reference/joint_states CDR, the
    sensors' true orientations per sensor name: ``wr.imu_msg(stamp, name, None, None,
    orientation=q)`` as CDR when ``orientations``)."""
    ref_t = [float(t) for t in part.t]
    ref_stamps = np.array([wr.seconds_to_ns(t0 + t) for t in ref_t], dtype=np.int64)
    refs = cdr_fast.joint_states(ref_stamps, joint_names, np.asarray(part.angles)) if ref_t else []
    truth: dict[str, list[bytes]] = {}
    if orientations and ref_t:
        for name, st in part.truth().items():
            truth[name] = cdr_fast.encode_list(cdr_fast.layout(wr.IMU, (name,)), len(ref_t), {
                **cdr_fast.stamp_fields(ref_stamps), **cdr_fast.quat('orientation', Rotation.from_matrix(st.R).as_quat()),
                'angular_velocity_covariance': COV_NOT_PROVIDED, 'linear_acceleration_covariance': COV_NOT_PROVIDED})
    return ref_t, ref_stamps, refs, truth


def _sample_messages(a: ReadingArrays) -> tuple[list[int], list[tuple[str, str, int, bytes]]]:
    """Header stamps (ns) of driver-core readings and their sample messages (``wr.reading_messages``)."""
    stamps = [wr.seconds_to_ns(t) for t in a.stamp.tolist()]
    arrays = wr.SampleArrays(np.array(a.sensor, dtype=object), a.sensor, np.array(stamps, dtype=np.int64),
                             a.accel, a.has_accel, a.gyro, a.has_gyro, a.mag, a.has_mag)
    return stamps, wr.reading_messages(arrays)


def _write_chunk(bag: wr.BagWriter, core: DriverCore, part: Session, t0: float,
                 joint_names: list[str], with_raw: bool, orientations: bool = False) -> None:
    """One chunk's wire bytes through the driver core in bulk (``DriverCore.feed_reads``: the
    readings of every wire item, as ``feed`` of each gives them), with its reference joint
    states (and the sensors' true orientations); serialised and written in bulk, in the order
    ``_write_chunk_per_packet`` writes them (the messages as they happen)."""
    item_t = np.array([item.t for item in part.wire], dtype=float)
    if len(item_t) and np.any(np.diff(item_t) < 0):  # not in time order: the reference path places them
        _write_chunk_per_packet(bag, core, part, t0, joint_names, with_raw, orientations)
        return
    ref_t, ref_stamps, refs, truth = _references(part, t0, joint_names, orientations)
    a = core.feed_reads([item.data for item in part.wire], [t0 + item.t for item in part.wire])
    stamps, samples = _sample_messages(a)
    items: list[tuple[str, str, int, bytes]] = []
    keys = []   # per message (slot: the wire item it comes before or with, 0 reference | 1 reading, index, order)
    # a reference goes before the first wire item at or after its time (after all when none is)
    slots = np.searchsorted(item_t, np.asarray(ref_t, dtype=float), side='left')
    j = np.arange(len(ref_t))
    for q, (name, msgs) in enumerate([(REFERENCE_TOPIC, refs)] + [(reference_orientation_topic(name), msgs)
                                                                   for name, msgs in truth.items()]):
        msgtype = wr.JOINT_STATE if q == 0 else wr.IMU
        items += [(name, msgtype, t, m) for t, m in zip(ref_stamps.tolist(), msgs)]
        keys.append((slots, np.zeros_like(j), j, np.full_like(j, q)))
    k = np.arange(len(a))
    if with_raw:
        rows = np.flatnonzero(a.sample_index == 0)
        packet_stamps = [stamps[i] for i in rows.tolist()]
        items += [(wr.RAW_TOPIC, WIMU_PACKET, t, m) for t, m in
                  zip(packet_stamps, wr.wimu_packet_messages(packet_stamps, a, rows))]
        keys.append((a.read[rows], np.ones_like(rows), rows, np.zeros_like(rows)))
    per = 1 + a.has_mag.astype(np.int64)          # reading_messages: [mag], data_raw per reading
    of = np.repeat(k, per)
    order = np.full(len(of), 2)
    order[(np.cumsum(per) - per)[a.has_mag]] = 1
    items += samples
    keys.append((a.read[of], np.ones_like(of), of, order))
    cols = [np.concatenate([np.asarray(key[c], dtype=np.int64) for key in keys]) for c in range(4)]
    bag.write_many([items[i] for i in np.lexsort(cols[::-1]).tolist()])


def _write_chunk_per_packet(bag: wr.BagWriter, core: DriverCore, part: Session, t0: float,
                            joint_names: list[str], with_raw: bool, orientations: bool = False) -> None:
    """``_write_chunk`` wire item by wire item (``DriverCore.feed``, as the live driver
    decodes them): the reference it is checked against."""
    ref_t, ref_stamps, refs, truth = _references(part, t0, joint_names, orientations)
    events: list[tuple[int, int]] = []   # (0 reference | 1 packet | 2 reading, index)
    readings, packets = [], []
    j = 0
    for item in part.wire:
        while j < len(ref_t) and ref_t[j] <= item.t:
            events.append((0, j))
            j += 1
        for r in core.feed(item.data, t0 + item.t):
            if with_raw and r.sample_index == 0:
                events.append((1, len(packets)))
                packets.append(r)
            events.append((2, len(readings)))
            readings.append(r)
    events += [(0, k) for k in range(j, len(ref_t))]
    sample_msgs = iter(wr.reading_messages(readings))
    packet_stamps = [wr.seconds_to_ns(r.stamp) for r in packets]
    packet_msgs = wr.wimu_packet_messages(packet_stamps, ReadingArrays.of(packets, [0] * len(packets)),
                                          np.arange(len(packets)))
    items = []
    for kind, k in events:
        if kind == 0:
            items.append((REFERENCE_TOPIC, wr.JOINT_STATE, int(ref_stamps[k]), refs[k]))
            for name, msgs in truth.items():
                items.append((reference_orientation_topic(name), wr.IMU, int(ref_stamps[k]), msgs[k]))
        elif kind == 1:
            items.append((wr.RAW_TOPIC, WIMU_PACKET, packet_stamps[k], packet_msgs[k]))
        else:
            if readings[k].mag is not None:
                items.append(next(sample_msgs))
            items.append(next(sample_msgs))
    bag.write_many(items)
