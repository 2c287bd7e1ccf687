"""Vectorised CDR (little-endian XCDR1, as rosbags and ROS 2 write it) for fixed layouts.

A message type whose fields are numbers, fixed arrays, nested messages,
strings and sequences of numbers or strings has, once its strings and
sequence lengths are fixed, one byte layout: every number sits at a known
offset. ``Layout`` is that layout (a numpy structured dtype with explicit
offsets, plus a template holding the constant bytes: encapsulation header,
string lengths and contents, sequence counts), built from the type store's
field definitions, so the same code serves sensor_msgs/Imu, MagneticField,
JointState, geometry_msgs/Vector3Stamped and wimu_ros/WimuPacket.

* ``encode(layout, n, values)``: n messages as one bytes block (``split``
  cuts it into messages), byte for byte what rosbags' ``serialize_cdr`` gives.
* ``decode(msgtype, raws)``: messages grouped by layout (same length, same
  strings and counts: checked on every message, vectorised) as structured
  arrays. A message the fast path cannot take (big-endian, a layout this
  module does not handle, trailing bytes) goes through rosbags and back, so
  it decodes exactly as rosbags decodes it, or fails as rosbags fails.

CDR alignment: each number is aligned to its size (8 at most) counted from the
end of the 4-byte encapsulation header; a sequence count is a uint32; the
elements of an empty sequence are not aligned; a string is a uint32 length
(bytes + NUL) and its bytes; no padding after the last field.
"""
from __future__ import annotations

import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Callable

import numpy as np

from wimu_ros.bag.typestore import store_for, typestore

CDR_LE = b'\x00\x01\x00\x00'
_SIZES = {'bool': 1, 'byte': 1, 'char': 1, 'int8': 1, 'uint8': 1, 'int16': 2, 'uint16': 2,
          'int32': 4, 'uint32': 4, 'int64': 8, 'uint64': 8, 'float32': 4, 'float64': 8}
_NUMPY = {'bool': '?', 'byte': 'u1', 'char': 'u1', 'int8': 'i1', 'uint8': 'u1', 'int16': '<i2',
          'uint16': '<u2', 'int32': '<i4', 'uint32': '<u4', 'int64': '<i8', 'uint64': '<u8',
          'float32': '<f4', 'float64': '<f8'}
BASE, NAME, ARRAY, SEQUENCE = 1, 2, 3, 4


class Unsupported(ValueError):
    """The message's layout is not one this module handles (use rosbags)."""


@dataclass(frozen=True)
class Layout:
    """The byte layout of one message type with given strings and sequence lengths."""

    msgtype: str
    strings: tuple[str, ...]
    counts: tuple[int, ...]
    size: int
    dtype: np.dtype
    """Structured dtype of one message: its numbers by dotted field path, at their offsets."""
    template: np.ndarray
    """uint8 (size,): the constant bytes (header, strings, counts), zeros elsewhere."""
    const_at: np.ndarray
    """Offsets of the constant bytes a message of this layout must hold."""


def _field_of(desc: Any) -> tuple[int, Any]:
    kind, spec = desc
    return int(getattr(kind, 'value', kind)), spec


class _Walk:
    """One pass over a type's fields; strings and counts come from ``take_string``/``take_count``."""

    def __init__(self, take_string: Callable[[int], tuple[str, bytes]],
                 take_count: Callable[[int], int]) -> None:
        self.pos = 0  # data offset (after the encapsulation header)
        self.fields: list[tuple[str, str, int, tuple[int, ...]]] = []  # path, dtype, offset, shape
        self.consts: list[tuple[int, bytes]] = []
        self.strings: list[str] = []
        self.counts: list[int] = []
        self.take_string = take_string
        self.take_count = take_count
        self.fielddefs: dict[str, Any] | None = None  # the store of the first message's type

    def align(self, size: int) -> None:
        self.pos = (self.pos + size - 1) & -size

    def number(self, path: str, base: str, shape: tuple[int, ...] = ()) -> None:
        size = _SIZES.get(base)
        if size is None:
            raise Unsupported(f'field {path}: type {base}')
        n = int(np.prod(shape)) if shape else 1
        if n:
            self.align(size)
        self.fields.append((path, _NUMPY[base], self.pos, shape))
        self.pos += size * n

    def string(self) -> None:
        self.align(4)
        text, raw = self.take_string(self.pos)
        self.strings.append(text)
        self.consts.append((self.pos, len(raw).to_bytes(4, 'little') + raw))
        self.pos += 4 + len(raw)

    def count(self) -> int:
        self.align(4)
        n = self.take_count(self.pos)
        self.counts.append(n)
        self.consts.append((self.pos, n.to_bytes(4, 'little')))
        self.pos += 4
        return n

    def message(self, msgtype: str, prefix: str) -> None:
        if self.fielddefs is None:
            self.fielddefs = store_for(msgtype).fielddefs
        if msgtype not in self.fielddefs:
            raise Unsupported(f'type {msgtype} is not in the type store')
        for name, desc in self.fielddefs[msgtype][1]:
            self.field(prefix + name, desc)

    def field(self, path: str, desc: Any) -> None:
        kind, spec = _field_of(desc)
        if kind == NAME:
            self.message(spec, path + '.')
        elif kind == BASE:
            if spec[0] == 'string':
                self.string()
            else:
                self.number(path, spec[0])
        elif kind in (ARRAY, SEQUENCE):
            sub, length = spec
            sub_kind, sub_spec = _field_of(sub)
            if kind == SEQUENCE:
                length = self.count()
            if sub_kind == BASE and sub_spec[0] == 'string':
                for _ in range(length):
                    self.string()
            elif sub_kind == BASE:
                self.number(path, sub_spec[0], (length,))
            else:
                raise Unsupported(f'field {path}: arrays of messages')
        else:
            raise Unsupported(f'field {path}: node type {kind}')


def _build(msgtype: str, walk: _Walk) -> Layout:
    walk.message(msgtype, '')
    size = 4 + walk.pos
    names, formats, offsets = [], [], []
    for path, fmt, off, shape in walk.fields:
        names.append(path)
        formats.append((fmt, shape) if shape else fmt)
        offsets.append(4 + off)
    dtype = np.dtype({'names': names, 'formats': formats, 'offsets': offsets, 'itemsize': size})
    template = np.zeros(size, np.uint8)
    template[:4] = np.frombuffer(CDR_LE, np.uint8)
    const = [np.arange(2)]  # the representation id; the options bytes are not checked
    for off, raw in walk.consts:
        template[4 + off: 4 + off + len(raw)] = np.frombuffer(raw, np.uint8)
        const.append(np.arange(4 + off, 4 + off + len(raw)))
    return Layout(msgtype, tuple(walk.strings), tuple(walk.counts), size, dtype, template,
                  np.concatenate(const))


@lru_cache(maxsize=256)
def layout(msgtype: str, strings: tuple[str, ...] = (), counts: tuple[int, ...] = ()) -> Layout:
    """The layout of ``msgtype`` with these strings and sequence lengths, in field order.

    Strings inside string sequences and the sequences' own counts are listed
    too: JointState with names (a, b) and 2 positions is
    ``strings=(frame_id, 'a', 'b'), counts=(2, 2, 0, 0)``.
    """
    s_iter, c_iter = iter(strings), iter(counts)

    def take_string(_pos: int) -> tuple[str, bytes]:
        text = next(s_iter)
        return text, text.encode() + b'\x00'

    def take_count(_pos: int) -> int:
        return int(next(c_iter))

    try:
        out = _build(msgtype, _Walk(take_string, take_count))
    except StopIteration:
        raise ValueError(f'{msgtype}: too few strings or counts for its layout') from None
    if next(s_iter, None) is not None or next(c_iter, None) is not None:
        raise ValueError(f'{msgtype}: more strings or counts than its layout has')
    return out


def parse_layout(msgtype: str, raw: bytes | memoryview) -> Layout:
    """The layout of one serialised message (raises ``Unsupported`` when it has none here)."""
    buf = memoryview(raw)
    if bytes(buf[:2]) != CDR_LE[:2]:
        raise Unsupported('not little-endian CDR')
    data = buf[4:]

    def u32(pos: int) -> int:
        if pos + 4 > len(data):
            raise Unsupported(f'message ends at byte {len(data) + 4}, inside a length at {pos + 4}')
        return int.from_bytes(data[pos:pos + 4], 'little')

    def take_string(pos: int) -> tuple[str, bytes]:
        n = u32(pos)
        if n < 1 or pos + 4 + n > len(data):
            raise Unsupported(f'string length {n} at byte {pos + 4}')
        raw_s = bytes(data[pos + 4: pos + 4 + n])
        try:
            text = raw_s[:-1].decode()
        except UnicodeDecodeError as exc:
            raise Unsupported(f'string at byte {pos + 4}: {exc}') from exc
        return text, raw_s

    def take_count(pos: int) -> int:
        n = u32(pos)
        if n > len(data):
            raise Unsupported(f'sequence count {n} at byte {pos + 4}')
        return n

    walk = _Walk(take_string, take_count)
    walk.message(msgtype, '')
    if 4 + walk.pos != len(buf):
        raise Unsupported(f'{len(buf)} bytes, layout has {4 + walk.pos}')
    return layout(msgtype, tuple(walk.strings), tuple(walk.counts))


def encode(lay: Layout, n: int, values: Mapping[str, Any]) -> bytes:
    """``n`` messages of layout ``lay`` as one bytes block (n * lay.size bytes).

    ``values`` maps field paths ('header.stamp.sec', 'linear_acceleration.x',
    'position', ...) to arrays of n values (or one value for all); numbers not
    given are 0.
    """
    return encode_buffer(lay, n, values).tobytes()


def encode_buffer(lay: Layout, n: int, values: Mapping[str, Any]) -> np.ndarray:
    """``encode``'s block as the uint8 array it is built in (no copy into bytes: SQLite and
    ``BagWriter.write_block`` take it as it is)."""
    buf = np.tile(lay.template, n)
    rec = buf.view(lay.dtype)
    for path, v in values.items():
        rec[path] = v
    return buf


def encode_records(lay: Layout, rec: np.ndarray) -> bytes:
    """Messages from a structured array with (a subset of) ``lay.dtype``'s fields."""
    return encode(lay, len(rec), {k: rec[k] for k in rec.dtype.names})


def split(block: bytes, size: int) -> list[bytes]:
    """Cut ``encode``'s block into messages of ``size`` bytes."""
    return [block[i:i + size] for i in range(0, len(block), size)]


def encode_list(lay: Layout, n: int, values: Mapping[str, Any]) -> list[bytes]:
    """``encode`` cut into messages."""
    return split(encode(lay, n, values), lay.size)


@dataclass
class Group:
    """Messages of one layout: their positions in the input and their numbers."""

    layout: Layout
    index: np.ndarray
    rec: np.ndarray


def _rosbags_roundtrip(msgtype: str, raw: bytes | memoryview) -> bytes:
    """The message as rosbags reads it, written again as canonical little-endian CDR."""
    store = typestore()
    return bytes(store.serialize_cdr(store.deserialize_cdr(raw, msgtype), msgtype))


def decode(msgtype: str, raws: Sequence[bytes | memoryview],
           undecodable: Callable[[int, Exception], None] | None = None) -> list[Group]:
    """Messages of ``msgtype`` in groups of one layout each (every message in exactly one).

    A message rosbags cannot read either raises what rosbags raises, or, with
    ``undecodable``, is left out of every group and reported as (position,
    exception). ``Unsupported`` for a type with fields this module cannot lay out.
    """
    n = len(raws)
    if n == 0:
        return []
    lengths = np.fromiter(map(len, raws), dtype=np.int64, count=n)
    groups: list[Group] = []
    order = np.argsort(lengths, kind='stable')
    bounds = np.flatnonzero(np.diff(lengths[order])) + 1
    for idx in np.split(order, bounds):
        size = int(lengths[idx[0]])
        same = len(idx) == n  # one length (the usual case): the messages in their own order
        rows = np.frombuffer(b''.join(raws if same else [raws[i] for i in idx]), np.uint8).reshape(len(idx), size)
        left = np.arange(len(idx))
        while len(left):
            first = int(left[0])
            try:
                lay = parse_layout(msgtype, raws[idx[first]])
            except Unsupported:
                lay = None
            if lay is not None:
                sub = rows if len(left) == len(rows) else rows[left]
                ok = np.all(sub[:, lay.const_at] == lay.template[lay.const_at], axis=1)
            if lay is None or not ok[0]:
                try:
                    canon = _rosbags_roundtrip(msgtype, raws[idx[first]])
                except Exception as exc:  # noqa: BLE001 - rosbags serde errors are of several types
                    if undecodable is None:
                        raise
                    undecodable(int(idx[first]), exc)
                else:
                    lay = parse_layout(msgtype, canon)  # canonical CDR: Unsupported only for the type
                    groups.append(Group(lay, idx[[first]], np.frombuffer(canon, lay.dtype).copy()))
                left = left[1:]
                continue
            if ok.all():
                take, got = left, sub
            else:
                take = left[ok]
                got = sub[ok]
            groups.append(Group(lay, idx[take], got.view(lay.dtype).reshape(len(take))))
            left = left[~ok]
    return groups


def gather(groups: Sequence[Group], n: int, path: str) -> np.ndarray:
    """Field ``path`` of all n messages in input order (same shape in every group)."""
    first = groups[0].rec.dtype.fields[path][0]
    out = np.empty((n, *first.shape), dtype=first.base)
    for g in groups:
        out[g.index] = g.rec[path]
    return out


def diagnostic_array(stamp: int, statuses: Sequence[Any], hardware_id: str = '') -> bytes:
    """diagnostic_msgs/DiagnosticArray (stamp in integer ns, frame_id '') of records with
    level, name, message and values ((key, value), ...), each status with ``hardware_id``, in
    CDR: what rosbags' ``serialize_cdr`` gives for ``writer.diagnostic_array_msg``
    (test_diagnostics_cdr), at a few times its speed (``wimu process`` with a constraint writes
    one a second per joint). Written out by the rules above, not through a ``Layout``: its
    strings change with every message, and a layout is built per strings."""
    out = bytearray(CDR_LE)
    pack = struct.pack

    def text(s: str) -> None:
        out.extend(b'\x00' * (-len(out) % 4))  # (the 4-byte header keeps the alignment)
        b = s.encode()
        out.extend(pack('<I', len(b) + 1))
        out.extend(b)
        out.append(0)

    out.extend(pack('<iI', *split_stamp(stamp)))
    text('')
    out.extend(b'\x00' * (-len(out) % 4))
    out.extend(pack('<I', len(statuses)))
    for s in statuses:
        out.extend(pack('<b', int(s.level)))  # (a byte: rosbags packs it signed)
        text(s.name)
        text(s.message)
        text(hardware_id)
        out.extend(b'\x00' * (-len(out) % 4))
        out.extend(pack('<I', len(s.values)))
        for k, v in s.values:
            text(k)
            text(v)
    return bytes(out)


# --- the wimu_ros message shapes ---------------------------------------------------------

IMU = 'sensor_msgs/msg/Imu'
MAG = 'sensor_msgs/msg/MagneticField'
JOINT_STATE = 'sensor_msgs/msg/JointState'
VECTOR3_STAMPED = 'geometry_msgs/msg/Vector3Stamped'


def split_stamp(stamp_ns: int) -> tuple[int, int]:
    """(sec, nanosec) of a time in integer nanoseconds."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return sec, nsec


def stamp_fields(stamps_ns: np.ndarray) -> dict[str, np.ndarray]:
    """header.stamp.sec / nanosec of integer-ns stamps (``split_stamp`` in bulk)."""
    sec, nsec = np.divmod(np.asarray(stamps_ns, dtype=np.int64), 1_000_000_000)
    return {'header.stamp.sec': sec, 'header.stamp.nanosec': nsec}


def stamps_of(rec: np.ndarray) -> np.ndarray:
    """Integer-ns stamps of a structured array with a header."""
    return (rec['header.stamp.sec'].astype(np.int64) * 1_000_000_000
            + rec['header.stamp.nanosec'].astype(np.int64))


def vec3(prefix: str, v: np.ndarray) -> dict[str, np.ndarray]:
    """A Vector3/Point field's x, y, z from an (n, 3) array."""
    v = np.asarray(v, dtype=np.float64)
    return {f'{prefix}.x': v[..., 0], f'{prefix}.y': v[..., 1], f'{prefix}.z': v[..., 2]}


def vec3_of(rec: np.ndarray, prefix: str) -> np.ndarray:
    return np.stack([rec[f'{prefix}.x'], rec[f'{prefix}.y'], rec[f'{prefix}.z']], axis=-1)


def quat(prefix: str, q: np.ndarray) -> dict[str, np.ndarray]:
    """A Quaternion field from an (n, 4) array (x, y, z, w)."""
    q = np.asarray(q, dtype=np.float64)
    return {f'{prefix}.{c}': q[..., k] for k, c in enumerate('xyzw')}


def joint_state_layout(names: Sequence[str], frame_id: str = '') -> Layout:
    """JointState with ``names``, one position each, no velocity or effort."""
    return layout(JOINT_STATE, (frame_id, *names), (len(names), len(names), 0, 0))


def joint_states(stamps_ns: np.ndarray, names: Sequence[str], positions: np.ndarray,
                 frame_id: str = '') -> list[bytes]:
    """JointState messages (``writer.joint_state_msg``'s) for n stamps and (n, len(names)) positions."""
    lay = joint_state_layout(names, frame_id)
    pos = np.asarray(positions, dtype=np.float64).reshape(len(stamps_ns), len(names))
    return encode_list(lay, len(stamps_ns), {**stamp_fields(stamps_ns), 'position': pos})


def encode_by_frame(msgtype: str, frame_ids: Sequence[str], values: Mapping[str, Any]) -> list[bytes]:
    """Messages with a header, one per frame_id given (any mix), in that order.

    ``values`` as for ``encode``, arrays of len(frame_ids) (or one value for all).
    """
    n = len(frame_ids)
    where: dict[str, list[int]] = {}
    for k, f in enumerate(frame_ids):
        where.setdefault(f, []).append(k)
    if len(where) == 1:
        (f,), = [tuple(where)]
        return encode_list(layout(msgtype, (f,)), n, values)
    out: list[bytes] = [b''] * n
    fields = layout(msgtype, (frame_ids[0],)).dtype.fields
    per_message = {k for k, v in values.items()
                   if np.ndim(v) == len(fields[k][0].shape) + 1}  # (n, *field shape)
    for f, idx in where.items():
        ix = np.asarray(idx)
        part = {k: (np.asarray(v)[ix] if k in per_message else v) for k, v in values.items()}
        for k, msg in zip(idx, encode_list(layout(msgtype, (f,)), len(idx), part)):
            out[k] = msg
    return out


# --- one message at a time (the live nodes' raw subscriptions) ---------------------------

_D1 = struct.Struct('<d')
_D3 = struct.Struct('<3d')
_D4 = struct.Struct('<4d')
_D9 = struct.Struct('<9d')
_STAMP = struct.Struct('<iI')


class _Offsets:
    """Field offsets of one layout (message type + header frame_id) for struct access."""

    def __init__(self, msgtype: str, frame_id: str) -> None:
        self.layout = layout(msgtype, (frame_id,))
        self.frame_id = frame_id
        self.at = {name: off for name, (_, off) in self.layout.dtype.fields.items()}
        self.header_end = 16 + len(frame_id.encode()) + 1   # sec, nanosec, length, bytes + NUL
        self.size = self.layout.size
        self.template = self.layout.template.tobytes()
        self.first = {name.split('.')[0]: off for name, off in sorted(self.at.items(), key=lambda x: -x[1])}
        """Offset of each top-level field's first number (e.g. 'linear_acceleration')."""


_OFFSETS: dict[tuple[str, bytes], _Offsets | None] = {}


def _offsets_of(msgtype: str, raw: bytes) -> _Offsets | None:
    """The offsets of a little-endian CDR message with a std_msgs/Header first (by its
    frame_id); None when the bytes are not one."""
    if len(raw) < 17 or raw[0] != 0 or raw[1] != 1:
        return None
    n = int.from_bytes(raw[12:16], 'little')
    key = (msgtype, raw[12:16 + n])
    off = _OFFSETS.get(key, False)
    if off is False:
        off = None
        if n >= 1 and 16 + n <= len(raw) and raw[15 + n] == 0:
            try:
                off = _Offsets(msgtype, raw[16:15 + n].decode())
            except (UnicodeDecodeError, ValueError):
                off = None
        if len(_OFFSETS) < 256:
            _OFFSETS[key] = off
    if off is None or not off.size <= len(raw) <= off.size + 8:  # DDS may pad the end
        return None
    return off


def prepare(msgtype: str, frame_id: str) -> _Offsets | None:
    """Build and keep the offsets the one-message readers (``ImuIn.of``, ``mag_in``,
    ``vector3_in``) use for ``msgtype`` messages with this header frame_id, and the type
    store under them. A live node calls it at start for the frame_ids it expects: the first
    message then does not wait for them (loading the type store takes about 0.3 s, longer on
    a busy machine, and its samples would queue up behind it)."""
    return _offsets_of(msgtype, layout(msgtype, (frame_id,)).template.tobytes())


class ImuIn:
    """One sensor_msgs/Imu as CDR bytes (a raw subscription's message), read in place.

    ``ImuIn.of(raw)`` is None when the bytes are not plain little-endian CDR of
    an Imu (the caller then goes through rclpy's deserialisation).
    """

    __slots__ = ('raw', 'off', 'stamp_ns', 'accel', 'gyro')

    def __init__(self, raw: bytes, off: _Offsets) -> None:
        self.raw = raw
        self.off = off
        sec, nsec = _STAMP.unpack_from(raw, 4)
        self.stamp_ns = sec * 1_000_000_000 + nsec
        first = off.first
        self.accel = _D3.unpack_from(raw, first['linear_acceleration'])
        cov0 = _D1.unpack_from(raw, first['angular_velocity_covariance'])[0]
        self.gyro = None if cov0 == -1.0 else _D3.unpack_from(raw, first['angular_velocity'])

    @classmethod
    def of(cls, raw: bytes) -> ImuIn | None:
        off = _offsets_of(IMU, raw)
        return None if off is None else cls(raw, off)

    def with_orientation(self, quat: Sequence[float], cov: Sequence[float]) -> bytes:
        """This message with ``quat`` (x, y, z, w) and orientation covariance ``cov``: imu/data."""
        out = bytearray(self.raw[:self.off.size])
        _D4.pack_into(out, self.off.first['orientation'], *quat)
        _D9.pack_into(out, self.off.first['orientation_covariance'], *cov)
        return bytes(out)

    def with_vectors(self, accel: Sequence[float], gyro: Sequence[float] | None) -> ImuIn:
        """This message with other linear_acceleration (and angular_velocity unless None)."""
        out = bytearray(self.raw[:self.off.size])
        _D3.pack_into(out, self.off.first['linear_acceleration'], *accel)
        if gyro is not None:
            _D3.pack_into(out, self.off.first['angular_velocity'], *gyro)
        return ImuIn(bytes(out), self.off)

    def with_stamp(self, stamp_ns: int) -> ImuIn:
        """This message with another header stamp (a clock moved, core.clocks)."""
        out = bytearray(self.raw[:self.off.size])
        sec, nsec = divmod(stamp_ns, 1_000_000_000)
        _STAMP.pack_into(out, 4, sec, nsec)
        return ImuIn(bytes(out), self.off)

    def accel_provided(self) -> bool:
        """linear_acceleration_covariance[0] is not -1 (REP 145: the field is measured)."""
        return _D1.unpack_from(self.raw, self.off.first['linear_acceleration_covariance'])[0] != -1.0

    def vector3_stamped(self, v: Sequence[float]) -> bytes:
        """geometry_msgs/Vector3Stamped with this message's header and vector ``v`` (rpy)."""
        off = _vector3_offsets(self.off)
        end = self.off.header_end
        out = bytearray(off.template)
        out[4:end] = self.raw[4:end]
        _D3.pack_into(out, off.first['vector'], *v)
        return bytes(out)


@lru_cache(maxsize=64)
def _vector3_offsets(imu: _Offsets) -> _Offsets:
    return _Offsets(VECTOR3_STAMPED, imu.frame_id)


def prepare_imu(frame_id: str, rpy: bool = False) -> None:
    """``prepare`` the Imu (and, with ``rpy``, its Vector3Stamped copy's) offsets of a frame_id."""
    off = prepare(IMU, frame_id)
    if rpy and off is not None:
        _vector3_offsets(off)


class StampedVector:
    """The stamp and 3-vector of one message read in place: MagneticField's magnetic_field
    (``mag_in``), Vector3Stamped's vector (``vector3_in``); None when not plain CDR."""

    __slots__ = ('stamp_ns', 'vector')

    def __init__(self, stamp_ns: int, vector: tuple[float, float, float]) -> None:
        self.stamp_ns = stamp_ns
        self.vector = vector

    @classmethod
    def read(cls, msgtype: str, field: str, raw: bytes) -> StampedVector | None:
        off = _offsets_of(msgtype, raw)
        if off is None:
            return None
        sec, nsec = _STAMP.unpack_from(raw, 4)
        return cls(sec * 1_000_000_000 + nsec, _D3.unpack_from(raw, off.first[field]))


def mag_in(raw: bytes) -> StampedVector | None:
    """sensor_msgs/MagneticField bytes: stamp and magnetic_field."""
    return StampedVector.read(MAG, 'magnetic_field', raw)


def vector3_in(raw: bytes) -> StampedVector | None:
    """geometry_msgs/Vector3Stamped bytes: stamp and vector."""
    return StampedVector.read(VECTOR3_STAMPED, 'vector', raw)


def imu_orientation(imu: ImuIn) -> tuple[tuple[float, float, float, float], float]:
    """(orientation x, y, z, w; orientation_covariance[0]) of an ImuIn (imu/data)."""
    first = imu.off.first
    return _D4.unpack_from(imu.raw, first['orientation']), _D1.unpack_from(imu.raw, first['orientation_covariance'])[0]


class JointStateOut:
    """JointState messages with fixed ``names`` (one position each), one at a time, as CDR bytes."""

    def __init__(self, names: Sequence[str], frame_id: str = '') -> None:
        lay = joint_state_layout(names, frame_id)
        self.size = lay.size
        self.template = lay.template.tobytes()
        at = {name: off for name, (_, off) in lay.dtype.fields.items()}
        self.position_at = at['position']
        self.positions = struct.Struct(f'<{len(names)}d')

    def __call__(self, stamp_ns: int, positions: Sequence[float]) -> bytes:
        out = bytearray(self.template)
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        _STAMP.pack_into(out, 4, sec, nsec)
        self.positions.pack_into(out, self.position_at, *positions)
        return bytes(out)


class SampleOut:
    """The driver's sensor_msgs/Imu (no orientation) and MagneticField of one sample, as CDR bytes.

    Orientation (0, 0, 0, 1) with covariance[0] = -1; a missing gyro or accelerometer
    gets zeros with covariance[0] = -1 (REP 145); magnetic covariance zero (unknown).
    """

    _NOT_PROVIDED = (-1.0,) + (0.0,) * 8
    _ZERO9 = (0.0,) * 9
    _ZERO3 = (0.0, 0.0, 0.0)

    def __init__(self, frame_id: str) -> None:
        self.imu_off = _Offsets(IMU, frame_id)
        self.mag_off = _Offsets(MAG, frame_id)
        t = bytearray(self.imu_off.template)
        _D1.pack_into(t, self.imu_off.first['orientation'] + 24, 1.0)   # w
        _D9.pack_into(t, self.imu_off.first['orientation_covariance'], *self._NOT_PROVIDED)
        self.imu_template = bytes(t)
        self.mag_template = self.mag_off.template

    def imu(self, sec: int, nsec: int, gyro: Sequence[float] | None, accel: Sequence[float] | None) -> bytes:
        out = bytearray(self.imu_template)
        first = self.imu_off.first
        _STAMP.pack_into(out, 4, sec, nsec)
        _D3.pack_into(out, first['angular_velocity'], *(self._ZERO3 if gyro is None else gyro))
        _D9.pack_into(out, first['angular_velocity_covariance'],
                      *(self._NOT_PROVIDED if gyro is None else self._ZERO9))
        _D3.pack_into(out, first['linear_acceleration'], *(self._ZERO3 if accel is None else accel))
        _D9.pack_into(out, first['linear_acceleration_covariance'],
                      *(self._NOT_PROVIDED if accel is None else self._ZERO9))
        return bytes(out)

    def mag(self, sec: int, nsec: int, field: Sequence[float]) -> bytes:
        out = bytearray(self.mag_template)
        _STAMP.pack_into(out, 4, sec, nsec)
        _D3.pack_into(out, self.mag_off.first['magnetic_field'], *field)
        return bytes(out)
