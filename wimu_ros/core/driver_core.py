"""The driver's pure core: link bytes -> calibrated per-sample readings (no rclpy).

``DriverCore.feed(bytes, rx_time)`` deframes the bytes, parses each packet,
maps its sensor id to a sensor name, decodes its samples, converts counts to SI
units with the sensor's calibration, stamps every sample and keeps per-sensor
link health. ``feed_packet`` takes an already deframed packet (from a
SerialForwarder). Framing, packet and sensor id are the protocol's
(``core.protocols``: TinyOS frames and AM packets decoded by a layout when
given a ``PacketDecoder``).

Time stamps (``stamp_source``):

* ``receive`` (default): host receive time of the read. The packets of one read
  are grouped per sensor and each sample is stamped once, by one rule
  (``core.pairing.receive_stamps``): a sensor's samples of the read (one packet of
  n, or the packets of a burst after a stall) a period apart ending at ``rx_time``
  (sample k of one packet ``rx_time - (n - 1 - k) / rate_hz``), leaving room for
  packets lost inside the read when it fits; a sensor's stamps stay 1 us after its
  last one unless the host clock was set back (``core.pairing.receive_stamp``, the
  rule ``DtRule`` uses too).
* ``packet``: from the packet number and ``rate_hz``. The first packet of a
  sensor anchors its clock at the receive time; each next packet advances it
  by exactly n / rate_hz per packet number, so stamps have no host jitter.
  The anchor is reset to the receive time after a gap in the packet numbers,
  a sensor restart, or when the stamp drifts more than ``PACKET_CLOCK_MAX_SKEW`` seconds
  from the receive time; stamps never go backwards.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Optional, Sequence

import numpy as np

from .calibration import DefaultCalibration, shimmer_default
from .health import HealthStatus, SensorHealth
from .layout import PacketDecoder
from .pairing import receive_stamp, receive_stamps
from .packet_numbers import FIRST, NEXT, packet_step
from .protocols import PacketProtocol, as_protocol, packet_protocol
from .settings import DriverSettings
from .types import PacketError, RawSample

LogFn = Callable[[str, str], None]


@dataclass
class Reading:
    """One calibrated sample of one sensor, ready to publish."""

    node_id: int
    sensor: str
    frame_id: str
    stamp: float
    packet_number: int
    rssi: Optional[int]
    sample_index: int
    samples_per_packet: int
    accel: Optional[np.ndarray]   # m/s^2 (specific force)
    mag: Optional[np.ndarray]     # tesla
    gyro: Optional[np.ndarray]    # rad/s
    packet: Any                   # the protocol's packet record (TinyOS: AmPacket)
    raw: RawSample


@dataclass
class ReadingArrays:
    """Readings as arrays, in order (``DriverCore.feed_reads``): row k is one Reading.

    ``read``: the index of the read it came from; ``sensor`` its name (= frame_id).
    Vectors (n, 3) with ``has_*`` False where the Reading has None (zeros there); ``rssi``
    valid where ``has_rssi``; ``raw_*`` the sample's counts (``Reading.raw``, chip axes);
    ``packets`` each reading's packet record (TinyOS: AmPacket).
    """

    read: np.ndarray
    node_id: np.ndarray
    sensor: list[str]
    stamp: np.ndarray
    packet_number: np.ndarray
    rssi: np.ndarray
    has_rssi: np.ndarray
    sample_index: np.ndarray
    samples_per_packet: np.ndarray
    accel: np.ndarray
    has_accel: np.ndarray
    mag: np.ndarray
    has_mag: np.ndarray
    gyro: np.ndarray
    has_gyro: np.ndarray
    raw_accel: np.ndarray
    raw_mag: np.ndarray
    raw_gyro: np.ndarray
    packets: list[Any]

    def __len__(self) -> int:
        return len(self.stamp)

    @classmethod
    def empty(cls, n: int) -> ReadingArrays:
        ints = [np.zeros(n, dtype=np.int64) for _ in range(6)]
        flags = [np.zeros(n, dtype=bool) for _ in range(4)]
        vecs = [np.zeros((n, 3)) for _ in range(6)]
        return cls(ints[0], ints[1], [''] * n, np.zeros(n), ints[2], ints[3], flags[0], ints[4], ints[5],
                   vecs[0], flags[1], vecs[1], flags[2], vecs[2], flags[3], vecs[3], vecs[4], vecs[5], [None] * n)

    @classmethod
    def of(cls, readings: Sequence[Reading], reads: Sequence[int]) -> ReadingArrays:
        """The arrays of Reading objects (``reads``: each one's read index)."""
        a = cls.empty(len(readings))
        for k, r in enumerate(readings):
            a.read[k], a.node_id[k], a.sensor[k], a.stamp[k] = reads[k], r.node_id, r.sensor, r.stamp
            a.packet_number[k], a.sample_index[k], a.samples_per_packet[k] = \
                r.packet_number, r.sample_index, r.samples_per_packet
            a.has_rssi[k] = r.rssi is not None
            a.rssi[k] = r.rssi if r.rssi is not None else 0
            for name in ('accel', 'mag', 'gyro'):
                si, raw = getattr(r, name), getattr(r.raw, name)
                getattr(a, 'has_' + name)[k] = si is not None
                if si is not None:
                    getattr(a, name)[k] = si
                if raw is not None:
                    getattr(a, 'raw_' + name)[k] = raw
            a.packets[k] = r.packet
        return a

    @classmethod
    def join(cls, parts: Sequence[ReadingArrays]) -> ReadingArrays:
        """Several arrays as one, in read order (each read's rows in one part, in their order)."""
        order = np.argsort(np.concatenate([p.read for p in parts]), kind='stable')
        fields = {}
        for name in cls.__dataclass_fields__:
            cols = [getattr(p, name) for p in parts]
            if isinstance(cols[0], list):
                flat = [v for c in cols for v in c]
                fields[name] = [flat[k] for k in order.tolist()]
            else:
                fields[name] = np.concatenate(cols)[order]
        return cls(**fields)


def _decoded(protocol: Any, records: list[Any], groups: dict[int, tuple[Any, list[int]]]) -> ReadingArrays:
    """One-sample readings (counts only: ``feed_reads`` adds the rest) of ``records``, decoded
    per ``bulk_key`` group at once (``decode_many``)."""
    a = ReadingArrays.empty(len(records))
    a.samples_per_packet[:] = 1
    a.packets[:] = records
    for key, pos in groups.values():
        ix = np.asarray(pos)
        got = protocol.decode_many(key, [records[k] for k in pos])
        numbers, _ = got['packet_number']
        a.packet_number[ix] = numbers.astype(np.int64)
        if 'rssi' in got:
            values, known = got['rssi']
            a.rssi[ix] = np.where(known, values, 0).astype(np.int64)
            a.has_rssi[ix] = known
        for name in ('accel', 'mag', 'gyro'):
            if name in got:
                getattr(a, 'raw_' + name)[ix] = got[name][0]
                getattr(a, 'has_' + name)[ix] = True
    return a


class _PacketClock:
    """Packet-number time base of one sensor (see module docstring)."""

    def __init__(self, rate_hz: float, max_skew: float):
        self.rate = rate_hz
        self.max_skew = max_skew
        self.anchor_time = 0.0
        self.anchor_count = 0
        self.count: int | None = None   # unwrapped packet number
        self.last_number: int | None = None
        self.last_stamp = -np.inf
        self.anchors = 0

    def first_stamp(self, packet_number: int, n: int, rx_time: float) -> float:
        """Stamp of sample 0 of a packet of n samples received at rx_time."""
        rx_first = rx_time - (n - 1) / self.rate
        step = packet_step(self.last_number, packet_number)
        self.last_number = packet_number
        self.count = packet_number if self.count is None else self.count + step.diff
        predicted = self.anchor_time + (self.count - self.anchor_count) * n / self.rate
        if step.kind != NEXT or abs(predicted - rx_first) > self.max_skew:
            # first packet, gap, duplicate, restart or drift: re-anchor, never backwards
            self.anchor_time = max(rx_first, self.last_stamp + 1.0 / self.rate)
            self.anchor_count = self.count
            self.anchors += 1
            predicted = self.anchor_time
        self.last_stamp = predicted + (n - 1) / self.rate
        return predicted


PACKET_CLOCK_MAX_SKEW = 0.5
"""s: ``stamp_source: packet`` re-anchors a sensor's clock when its stamp drifts this far
from the receive time."""

UNKNOWN_CONFIRM = 5
"""Packets a node id not in ``sensors`` must send, each decoding and numbered 1..MAX_STEP
after the one before, before it is published as ``sensor_<id>``: random bytes that pass
the CRC by chance (1 in 65536) never make a phantom sensor."""
UNKNOWN_MAX_STEP = 8



class DriverCore:
    """Bytes or packets in, calibrated and stamped ``Reading`` objects out."""

    def __init__(self, settings: DriverSettings, protocol: PacketProtocol | PacketDecoder | None = None,
                 calibrations: dict[int, Any] | Callable[[int], Any] | None = None,
                 log: LogFn | None = None, start_time: float = 0.0):
        """``settings``: the driver stage's (core.settings.DriverSettings: sensors, rate_hz,
        stamp_source, unknown_sensors, rssi_warn_dbm, stale_timeout); ``protocol``: the
        packet protocol (a PacketDecoder stands for TinyOS with its layouts; default:
        ``settings.protocol`` with ``settings.layout``, ``core.protocols.packet_protocol``); ``calibrations``: per node id, a mapping or a function
        (default: the Shimmer2r defaults); ``log(level, text)``; ``start_time``: when the
        link opened (health)."""
        self.settings = settings
        self.protocol = as_protocol(protocol if protocol is not None else
                                    packet_protocol(settings.protocol, settings.layout))
        self.sensors = settings.sensor_map()
        self.rate_hz = float(settings.rate_hz)
        self.calibrations = calibrations if calibrations is not None else {}
        self.stamp_source = settings.stamp_source
        self.unknown_policy = settings.unknown_sensors
        self.log = log or (lambda level, msg: None)
        self.rssi_warn_dbm = float(settings.rssi_warn_dbm)
        self.stale_timeout = float(settings.stale_timeout)
        self.max_skew = PACKET_CLOCK_MAX_SKEW
        self.start_time = start_time
        self.deframer = self.protocol.deframer(self._on_frame_reject)
        # packet-level rejects not attributable to a known sensor, and ack frames
        self.link_stats: dict[str, int] = {}
        self.unknown_nodes: set[int] = set()
        self._candidates: dict[int, tuple[int, int]] = {}  # node id -> (good packets, last number)
        self.packets_in = 0  # packets handed over already deframed (SerialForwarder)
        self.extra_counts: Callable[[], dict[str, int]] = dict
        """Reject counts of the transport below (e.g. SfLink.counts), merged into link_counts."""
        self.health: dict[int, SensorHealth] = {nid: self._new_health(nid, name)
                                                for nid, name in self.sensors.items()}
        self._cal_cache: dict[int, Any] = {}
        self._clocks: dict[int, _PacketClock] = {}
        self._last_rx: dict[int, float] = {}  # receive stamps: the last one per node id
        self._warned: set[str] = set()

    # ------------------------------------------------------------------ input
    def feed(self, data: bytes, rx_time: float) -> list[Reading]:
        """Serial bytes (any split) received at ``rx_time`` -> readings."""
        return self._frames(self.deframer.feed(data), rx_time)

    def feed_reads(self, datas: Sequence[bytes], rx_times: Sequence[float]) -> ReadingArrays:
        """``feed`` of each read (bytes ``datas[i]`` received at ``rx_times[i]``) in turn, in
        bulk: the same readings, as arrays, and the same state after (health, stamps, counts).

        The reads' bytes are deframed at once (each frame belongs to the read holding its
        closing flag). A read of one frame carrying one packet of a configured sensor that
        the protocol decodes in bulk (``bulk_key``/``decode_many``: TinyOS, a single-sample
        layout) with ``stamp_source: receive`` is decoded with the others of its layout at
        once and calibrated per sensor at once; its health and stamp go by the same rules,
        in read order (``SensorHealth.packet_batch`` for each sensor's packets of a run of such
        reads, ``receive_stamp`` read by read, as ``_stamped`` stamps a read of one one-sample
        packet). Any other read (several frames, an ack, a
        packet that does not parse or decode, an unknown node id, the packet clock) goes
        through ``feed``'s own path at its place. Calibrations other than the Shimmer2r
        defaults convert per reading, as ``feed`` does (a matrix product of one row and of
        many may round differently in the last bit). Log lines of rejected frames come
        before the others of the reads (``feed``: in read order), and bytes before the
        stream's first flag cut over several reads are one debug line, not one per read.
        """
        rx = [float(t) for t in rx_times]
        if len(rx) != len(datas):
            raise ValueError(f'feed_reads: {len(datas)} reads but {len(rx)} receive times')
        base = self.deframer.bytes_in
        ends = np.cumsum([len(d) for d in datas]) + base
        frames = self.deframer.feed(b''.join(datas))
        closing = np.fromiter((f.offset + f.size - 1 for f in frames), dtype=np.int64, count=len(frames))
        where = np.searchsorted(ends, closing, side='right')
        alone = (np.bincount(where, minlength=len(datas))[where] == 1).tolist()   # the read's only frame
        protocol, sensors = self.protocol, self.sensors
        bulk_key = getattr(protocol, 'bulk_key', None)
        bulk = bulk_key is not None and self.stamp_source != 'packet'
        plan: list[tuple[int, list | None]] = []   # (read, its frames for feed's path | None: bulk)
        records: list[Any] = []
        nodes: list[int] = []
        groups: dict[int, tuple[Any, list[int]]] = {}   # id(key) -> (key, positions in records)
        for frame, r, one in zip(frames, where.tolist(), alone):
            if bulk and one:
                packet = protocol.frame_packet(frame)
                try:
                    record = None if packet is None else protocol.parse(packet)
                except PacketError:
                    record = None
                if record is not None:
                    node = protocol.sensor_id(record)
                    key = bulk_key(record) if node in sensors else None
                    if key is not None:
                        groups.setdefault(id(key), (key, []))[1].append(len(records))
                        records.append(record)
                        nodes.append(node)
                        plan.append((r, None))
                        continue
            if plan and plan[-1][0] == r and plan[-1][1] is not None:
                plan[-1][1].append(frame)   # a read of several frames
            else:
                plan.append((r, [frame]))
        fast = _decoded(protocol, records, groups)
        fast.node_id[:] = nodes
        numbers = fast.packet_number.tolist()
        rssi = [v if ok else None for v, ok in zip(fast.rssi.tolist(), fast.has_rssi.tolist())]
        stamps: list[float] = []
        reads: list[int] = []
        slow: list[ReadingArrays] = []
        last_rx = self._last_rx
        counted = 0   # bulk reads before this one are in their sensors' health

        def count(upto: int) -> None:   # health of the bulk reads so far, per sensor at once
            part = fast.node_id[counted:upto]
            for node in dict.fromkeys(nodes[counted:upto]):
                ix = (counted + np.flatnonzero(part == node)).tolist()
                self.health[node].packet_batch([numbers[i] for i in ix], [rssi[i] for i in ix],
                                          [rx[reads[i]] for i in ix])

        for r, fr in plan:
            if fr is not None:
                if counted < len(reads):   # the other path may count this read's sensors too
                    count(len(reads))
                    counted = len(reads)
                readings = self._frames(fr, rx[r])
                if readings:
                    slow.append(ReadingArrays.of(readings, [r] * len(readings)))
                continue
            node = nodes[len(reads)]
            last_rx[node] = stamp = receive_stamp(rx[r], last_rx.get(node, -np.inf))
            stamps.append(stamp)
            reads.append(r)
        count(len(reads))
        fast.stamp[:] = stamps
        fast.read[:] = reads
        fast.sensor = [self.sensors[n] for n in nodes]
        for node in dict.fromkeys(nodes):
            self._calibrate(fast, np.flatnonzero(fast.node_id == node), self._calibration(node))
        return ReadingArrays.join([fast] + slow) if slow else fast

    def _calibrate(self, a: ReadingArrays, ix: np.ndarray, cal: Any) -> None:
        """SI units of the rows ``ix`` of ``a`` (one sensor's) from their counts: at once for
        the Shimmer2r defaults (per element exact), else row by row as ``_record``."""
        for raw, si, has, fn in ((a.raw_accel, a.accel, a.has_accel, cal.accel_si),
                                 (a.raw_mag, a.mag, a.has_mag, cal.mag_si),
                                 (a.raw_gyro, a.gyro, a.has_gyro, cal.gyro_si)):
            rows = ix[has[ix]]
            if not len(rows):
                continue
            if type(cal) is DefaultCalibration:
                si[rows] = np.asarray(fn(raw[rows]), dtype=float)
            else:
                for j in rows.tolist():
                    si[j] = self._convert(fn, [raw[j]])[0]

    def _frames(self, frames: list, rx_time: float) -> list[Reading]:
        """The readings of the frames of one read received at ``rx_time``."""
        read: list[Reading] = []
        parts: list[tuple] = []
        for frame in frames:
            packet = self.protocol.frame_packet(frame)
            if packet is None:
                self._count('ack_frames')
                continue
            self._packet(packet, f'frame at byte {frame.offset}', rx_time, read, parts)
        return self._stamped(read, parts, rx_time)

    def feed_packet(self, packet: bytes, rx_time: float) -> list[Reading]:
        """One deframed packet (TinyOS: dispatch + AM header + payload) -> readings."""
        return self.feed_packets([packet], rx_time)

    def feed_packets(self, packets: list[bytes], rx_time: float) -> list[Reading]:
        """Deframed packets received together at ``rx_time`` (one read of a SerialForwarder
        connection) -> readings, stamped as one read (module docstring)."""
        read: list[Reading] = []
        parts: list[tuple] = []
        for packet in packets:
            self.packets_in += 1
            self._packet(packet, 'packet', rx_time, read, parts)
        return self._stamped(read, parts, rx_time)

    def feed_record(self, record: Any, rx_time: float) -> list[Reading]:
        """One packet as the protocol parses it (TinyOS: an AmPacket, as a bag's WimuPacket
        holds it) -> readings, without encoding it to bytes first."""
        self.packets_in += 1
        read: list[Reading] = []
        parts: list[tuple] = []
        self._record(record, 'packet', rx_time, read, parts)
        return self._stamped(read, parts, rx_time)

    # ------------------------------------------------------------------ reports
    def diagnostics(self, now: float, link_up: bool = True) -> list[HealthStatus]:
        """One status per sensor (configured ones first, then unknown ones published)."""
        stats = self.link_counts()
        return [h.status(now, link_up, stats) for h in self.health.values()]

    def link_counts(self) -> dict[str, int]:
        """Link-wide reject counts (deframer and packet level), non-zero only."""
        merged = {k: v for k, v in self.deframer.stats.items() if v}
        for k, v in list(self.link_stats.items()) + list(self.extra_counts().items()):
            if v:
                merged[k] = merged.get(k, 0) + v
        return merged

    def summary(self) -> str:
        """The shutdown log line: per-sensor counts and link-wide rejects."""
        parts = [h.summary() for h in self.health.values()]
        link = ', '.join(f'{v} {k}' for k, v in sorted(self.link_counts().items())) or 'no rejects'
        good = (f'{self.deframer.frames_ok} good frames' if not self.packets_in else
                f'{self.packets_in} packets' + (f' and {self.deframer.frames_ok} good frames'
                                                if self.deframer.frames_ok else ''))
        return f'{good}; link: {link}; ' + '; '.join(parts)

    # ------------------------------------------------------------------ internals
    def _new_health(self, node_id: int, name: str) -> SensorHealth:
        return SensorHealth(name, node_id, self.rate_hz, self.rssi_warn_dbm,
                            self.stale_timeout, start_time=self.start_time)

    def _count(self, reason: str) -> None:
        self.link_stats[reason] = self.link_stats.get(reason, 0) + 1

    def _warn_once(self, key: str, msg: str) -> None:
        if key in self._warned:
            self.log('debug', msg)
        else:
            self._warned.add(key)
            self.log('warn', msg + ' (further ones counted, logged at debug level)')

    def _on_frame_reject(self, offset: int, reason: str) -> None:
        self._warn_once(f'frame:{reason}', f'serial frame rejected at byte {offset}: {reason}')

    def _calibration(self, node_id: int) -> Any:
        cal = self._cal_cache.get(node_id)
        if cal is None:
            if callable(self.calibrations):
                cal = self.calibrations(node_id)
            else:
                cal = self.calibrations.get(node_id)
            if cal is None:
                cal = shimmer_default()
            self._cal_cache[node_id] = cal
        return cal

    def _sensor_name(self, pkt: Any, node_id: int) -> str | None:
        name = self.sensors.get(node_id)
        if name is not None:
            return name
        if self.unknown_policy == 'drop':
            if node_id not in self.unknown_nodes:
                self.unknown_nodes.add(node_id)
                self.log('warn', f'unknown node id {node_id} (not in sensors): dropping its packets')
            self._count('unknown_node')
            return None
        if not self._confirmed(pkt, node_id):
            self._count('unconfirmed_node')
            return None
        self.unknown_nodes.add(node_id)
        self.log('warn', f'unknown node id {node_id} (not in sensors): publishing it as '
                 f'sensor_{node_id} (after {UNKNOWN_CONFIRM} consistent packets)')
        name = f'sensor_{node_id}'
        self.health[node_id] = self._new_health(node_id, name)
        self.sensors[node_id] = name
        return name

    def _packet(self, packet: bytes, where: str, rx_time: float, read: list[Reading],
                packets: list[tuple]) -> None:
        try:
            pkt = self.protocol.parse(packet)
        except PacketError as exc:
            self._count(exc.reason)
            self._warn_once(f'am:{exc.reason}', f'{where}: {exc}')
            return
        self._record(pkt, where, rx_time, read, packets)

    def _record(self, pkt: Any, where: str, rx_time: float, read: list[Reading],
                packets: list[tuple]) -> None:
        """Decode one packet, count it in its sensor's health, append its readings to
        ``read`` (not stamped yet: ``_stamped`` stamps a read's packets once, per sensor)
        and (node id, index of its first reading, samples, packets lost before it) to
        ``packets``."""
        node_id = self.protocol.sensor_id(pkt)
        name = self._sensor_name(pkt, node_id)
        if name is None:
            return
        health = self.health[node_id]
        try:
            samples = self.protocol.decode(pkt)
        except PacketError as exc:
            health.reject(exc.reason)
            self._warn_once(f'layout:{node_id}:{exc.reason}', f'{where}: {exc}')
            return
        n = len(samples)
        lost = health.packet(samples[0].packet_number, samples[0].rssi, rx_time, n)
        packets.append((node_id, len(read), n, lost))
        cal = self._calibration(node_id)
        accel = self._convert(cal.accel_si, [s.accel for s in samples])
        mag = self._convert(cal.mag_si, [s.mag for s in samples])
        gyro = self._convert(cal.gyro_si, [s.gyro for s in samples])
        read += [Reading(node_id=node_id, sensor=name, frame_id=name, stamp=0.0,
                         packet_number=s.packet_number, rssi=s.rssi, sample_index=s.sample_index,
                         samples_per_packet=s.samples_per_packet,
                         accel=accel[k], mag=mag[k], gyro=gyro[k], packet=pkt, raw=s)
                 for k, s in enumerate(samples)]

    def _stamped(self, read: list[Reading], packets: list[tuple], rx_time: float) -> list[Reading]:
        """The readings of one read, each stamped once: by its sensor's packet clock
        (``stamp_source: packet``), or with the sensor's other packets of this read
        (``core.pairing.receive_stamps``)."""
        if not packets:
            return read
        rate = self.rate_hz
        if self.stamp_source == 'packet':
            for node_id, i, n, _ in packets:
                clock = self._clocks.get(node_id)
                if clock is None:
                    clock = self._clocks[node_id] = _PacketClock(rate, self.max_skew)
                t0 = clock.first_stamp(read[i].packet_number, n, rx_time)
                for k in range(n):
                    read[i + k].stamp = t0 + k / rate
        elif len(packets) == 1:
            self._receive_stamps(read, packets, rx_time)
        else:
            by_node: dict[int, list[tuple]] = {}
            for p in packets:
                by_node.setdefault(p[0], []).append(p)
            for group in by_node.values():
                self._receive_stamps(read, group, rx_time)
        return read

    def _receive_stamps(self, read: list[Reading], group: list[tuple], rx_time: float) -> None:
        """Stamp one sensor's packets of one read (``group``), after its last stamp."""
        node_id = group[0][0]
        last = self._last_rx.get(node_id, -np.inf)
        if len(group) == 1 and group[0][2] == 1:   # one sample: receive_stamps' rule, inline
            stamp = read[group[0][1]].stamp = receive_stamp(rx_time, last)
        else:
            stamps = receive_stamps([p[2] for p in group], [p[3] for p in group], rx_time,
                                    self.rate_hz, last)
            j = 0
            for _, i, n, _ in group:
                for k in range(n):
                    read[i + k].stamp = stamps[j]
                    j += 1
            stamp = stamps[-1]
        self._last_rx[node_id] = stamp

    def _confirmed(self, pkt: Any, node_id: int) -> bool:
        """A packet of an unknown node id: True once it has sent UNKNOWN_CONFIRM consistent ones."""
        try:
            number = self.protocol.decode(pkt)[0].packet_number
        except (PacketError, IndexError):
            self._candidates.pop(node_id, None)
            return False
        good, last = self._candidates.get(node_id, (0, None))
        step = packet_step(last, number)
        good = good + 1 if step.kind == FIRST or (step.newer and step.diff <= UNKNOWN_MAX_STEP) else 1
        self._candidates[node_id] = (good, number)
        if good < UNKNOWN_CONFIRM:
            return False
        del self._candidates[node_id]
        return True

    @staticmethod
    def _convert(fn: Callable, rows: list) -> list:
        if rows[0] is None:
            return [None] * len(rows)
        return list(np.asarray(fn(np.array(rows, dtype=float)), dtype=float))  # rows (3,): np.vstack's (n, 3)
