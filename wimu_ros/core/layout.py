"""Payload layout language: AM payload bytes <-> RawSample counts (no rclpy).

A layout file maps AM types to packet layouts::

    byte_order: big                 # default for every field below
    types:
      0x80:
        name: wimu_accel_mag
        fields:                     # in payload order
          - {name: packet_number, type: uint16}
          - {name: rssi, type: int8, unknown: -128}
          - {name: accel, type: uint16, count: 3}
          - {name: mag, type: int16, count: 3, scale: 1.0}
        samples:                    # optional block repeated `count` times
          count: 7
          fields: [...]

Field keys: ``name``, ``type`` (int8, uint8, int16, uint16, int32, uint32,
float32, or ``pad`` with ``size`` bytes), ``count`` (1 or 3), ``byte_order``
(big | little), ``scale`` (counts = stored value * scale), ``unknown`` (a
stored value meaning "not measured": decoded as None, as a float field's NaN or
inf is; ``FieldSpec.counts``). ``packet_number`` is an integer type without
``unknown``: every packet is counted and stamped by it. The names
``packet_number``, ``rssi``, ``accel``, ``mag``, ``gyro`` fill the RawSample
fields; any other scalar goes to ``RawSample.extra``. A layout compiles to a
numpy structured dtype whose size must equal the payload length.
"""
from __future__ import annotations

from functools import cached_property
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from .types import PACKET_MOD, AmPacket, PacketError, RawSample

TYPES = {'int8': 'i1', 'uint8': 'u1', 'int16': 'i2', 'uint16': 'u2', 'int32': 'i4',
         'uint32': 'u4', 'float32': 'f4'}
ORDERS = {'big': '>', 'little': '<'}
VECTORS = ('accel', 'mag', 'gyro')
DEFAULT_LAYOUT = 'wimu'
AM_ACCEL_MAG = 0x80
AM_ACCEL_MAG_GYRO = 0x81


class LayoutError(PacketError):
    """A bad layout description, or a payload that does not fit its layout.

    ``reason`` is a short key: ``bad_layout``, ``unknown_am_type``, ``bad_payload_length``.
    """

    def __init__(self, message: str, reason: str = 'bad_layout'):
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class FieldSpec:
    """One compiled field: numpy dtype string, element count, scale, unknown sentinel."""

    name: str
    dtype: str
    count: int = 1
    scale: float = 1.0
    unknown: float | None = None

    @cached_property
    def is_pad(self) -> bool:
        return self.dtype.startswith('V')

    @cached_property
    def is_float(self) -> bool:
        return self.dtype.lstrip('<>')[0] == 'f'

    @cached_property
    def always_known(self) -> bool:
        """A vector, or an integer scalar without ``unknown``: ``counts`` never says unknown."""
        return self.count > 1 or (self.unknown is None and not self.is_float)

    def counts(self, stored):
        """The one rule of a field's numbers: (counts, known) of its stored values, one
        record's (a numpy scalar or (3,) array) or many records' ((n,) or (n, 3) arrays):
        counts = stored value * scale as float64; known False where a scalar's stored value
        is its ``unknown`` or, in a float field, no finite number (NaN, inf); a vector is
        always known (True for all)."""
        values = (stored.astype(float) if isinstance(stored, np.ndarray) else float(stored)) * self.scale
        if self.always_known:
            return values, True
        known = True if self.unknown is None else stored != self.unknown
        return values, (known & np.isfinite(values)) if self.is_float else known


@dataclass(frozen=True)
class Layout:
    """A compiled packet layout: header fields, optional repeated sample block."""

    name: str
    am_type: int
    fields: tuple[FieldSpec, ...]
    sample_fields: tuple[FieldSpec, ...] = ()
    samples: int = 1

    @cached_property
    def dtype(self) -> np.dtype:
        spec = _dtype_list(self.fields)
        if self.sample_fields:
            spec.append(('samples', np.dtype(_dtype_list(self.sample_fields)), (self.samples,)))
        return np.dtype(spec)

    @property
    def size(self) -> int:
        return self.dtype.itemsize

    def names(self) -> list[str]:
        return [f.name for f in (*self.fields, *self.sample_fields) if not f.is_pad]


def _dtype_list(fields: Iterable[FieldSpec]) -> list:
    out: list = []
    for i, f in enumerate(fields):
        name = f'_pad{i}' if f.is_pad else f.name
        out.append((name, f.dtype, (f.count,)) if f.count > 1 else (name, f.dtype))
    return out


def _compile_field(raw: Any, where: str, order: str) -> FieldSpec:
    if not isinstance(raw, dict):
        raise LayoutError(f'{where}: a field must be a mapping, got {raw!r}')
    unknown_keys = set(raw) - {'name', 'type', 'count', 'byte_order', 'scale', 'unknown', 'size'}
    if unknown_keys:
        raise LayoutError(f'{where}: unknown key(s) {sorted(unknown_keys)}')
    typ = raw.get('type')
    if typ == 'pad':
        size = raw.get('size')
        if not isinstance(size, int) or size < 1:
            raise LayoutError(f'{where}: pad needs a positive integer size, got {size!r}')
        return FieldSpec(str(raw.get('name', 'pad')), f'V{size}')
    name = raw.get('name')
    if not isinstance(name, str) or not name.isidentifier():
        raise LayoutError(f'{where}: field name must be an identifier, got {name!r}')
    where = f'{where} ({name!r})'
    if not isinstance(typ, str) or typ not in TYPES:
        raise LayoutError(f'{where}: unknown type {typ!r}; one of {sorted(TYPES)} or pad')
    bo = raw.get('byte_order', order)
    if not isinstance(bo, str) or bo not in ORDERS:
        raise LayoutError(f'{where}: byte_order must be big or little, got {bo!r}')
    count = raw.get('count', 1)
    want = 3 if name in VECTORS else 1
    if count != want:
        raise LayoutError(f'{where}: count must be {want}, got {count!r}')
    scale = raw.get('scale', 1.0)
    if not isinstance(scale, (int, float)) or isinstance(scale, bool) or scale == 0:
        raise LayoutError(f'{where}: scale must be a non-zero number, got {scale!r}')
    unknown = raw.get('unknown')
    if unknown is not None and not isinstance(unknown, (int, float)):
        raise LayoutError(f'{where}: unknown must be a number, got {unknown!r}')
    if name == 'packet_number':  # every packet is counted and stamped by its number
        if unknown is not None:
            raise LayoutError(f'{where}: a packet number cannot be unknown (no unknown key)')
        if typ == 'float32':
            raise LayoutError(f'{where}: must be an integer type, got {typ!r}')
    dt = TYPES[typ] if typ.endswith('8') else ORDERS[bo] + TYPES[typ]
    return FieldSpec(name, dt, count, float(scale), unknown)


def _compile_fields(raw: Any, where: str, order: str) -> tuple[FieldSpec, ...]:
    if not isinstance(raw, list):
        raise LayoutError(f'{where}: fields must be a list')
    out = tuple(_compile_field(f, f'{where}[{i}]', order) for i, f in enumerate(raw))
    names = [f.name for f in out if not f.is_pad]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise LayoutError(f'{where}: duplicate field name(s) {sorted(dup)}')
    return out


def _am_key(key: Any, where: str) -> int:
    try:
        value = int(key, 0) if isinstance(key, str) else int(key)
    except (TypeError, ValueError, OverflowError):
        raise LayoutError(f'{where}: AM type {key!r} is not an integer') from None
    if not 0 <= value <= 255:
        raise LayoutError(f'{where}: AM type {value} out of 0..255')
    return value


def compile_layouts(config: dict, source: str = '<dict>') -> dict[int, Layout]:
    """Check and compile a parsed layout file; errors name ``source`` and the field."""
    if not isinstance(config, dict) or not isinstance(config.get('types'), dict):
        raise LayoutError(f'{source}: expected a mapping with a "types" mapping')
    order = config.get('byte_order', 'big')
    if not isinstance(order, str) or order not in ORDERS:
        raise LayoutError(f'{source}: byte_order must be big or little, got {order!r}')
    out: dict[int, Layout] = {}
    for key, spec in config['types'].items():
        am = _am_key(key, f'{source}: types')
        where = f'{source}: types[0x{am:02X}]'
        if not isinstance(spec, dict):
            raise LayoutError(f'{where}: expected a mapping')
        fields = _compile_fields(spec.get('fields', []), f'{where}.fields', order)
        sample_fields: tuple[FieldSpec, ...] = ()
        samples = 1
        if 'samples' in spec:
            block = spec['samples']
            if not isinstance(block, dict):
                raise LayoutError(f'{where}.samples: expected a mapping with count and fields')
            samples = block.get('count')
            if not isinstance(samples, int) or samples < 1:
                raise LayoutError(f'{where}.samples.count: positive integer needed, got {samples!r}')
            sample_fields = _compile_fields(block.get('fields'), f'{where}.samples.fields', order)
            clash = {f.name for f in fields} & {f.name for f in sample_fields} - {'pad'}
            if clash:
                raise LayoutError(f'{where}: {sorted(clash)} both in fields and samples')
        lay = Layout(str(spec.get('name', f'type_0x{am:02X}')), am, fields, sample_fields, samples)
        if 'packet_number' not in lay.names():
            raise LayoutError(f'{where}: a packet_number field is required')
        if lay.size == 0 or lay.size > 255:
            raise LayoutError(f'{where}: payload size {lay.size} bytes out of 1..255')
        out[am] = lay
    return out


def layout_dir() -> Path:
    """The config/layouts folder: package data, else the ament share dir, else the source tree's
    (``wimu_ros.resources``)."""
    from wimu_ros.resources import data_path

    return data_path('config', 'layouts')


def layout_path(name: str = DEFAULT_LAYOUT) -> Path:
    """Path of a layout by name (``wimu``) or of an existing file given as a path."""
    p = Path(name)
    if p.suffix in ('.yaml', '.yml') or len(p.parts) > 1:
        return p
    return layout_dir() / f'{name}.yaml'


def _clip_round(values: np.ndarray, dtype: np.dtype) -> np.ndarray:
    if dtype.kind == 'f':
        return values
    info = np.iinfo(dtype)
    return np.clip(np.rint(values), info.min, info.max)


class PacketDecoder:
    """AM type -> Layout; decodes AM packets into RawSamples and encodes them back."""

    def __init__(self, layouts: dict[int, Layout], source: str = '<dict>'):
        self.layouts = dict(layouts)
        self.source = source
        self._bulk = {am: lay for am, lay in self.layouts.items() if not lay.sample_fields}   # decode_many's: one sample

    @classmethod
    def from_config(cls, config: str | Path | dict | None = None) -> 'PacketDecoder':
        """From a layout YAML file, a layout name (``wimu``), or a parsed dict."""
        if isinstance(config, dict):
            return cls(compile_layouts(config), '<dict>')
        path = layout_path(str(config)) if config is not None else layout_path()
        try:
            text = Path(path).read_text(encoding='utf-8')
        except OSError as exc:
            raise LayoutError(f'{path}: cannot read layout file ({exc.strerror})') from None
        except UnicodeDecodeError as exc:
            raise LayoutError(f'{path}: not a text file (byte {exc.start} is not UTF-8)') from None
        import yaml  # here, not at import: most users of this module read no layout file
        try:
            parsed = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise LayoutError(f'{path}: not valid YAML: {" ".join(str(exc).split())}') from None
        except (ValueError, RecursionError) as exc:
            raise LayoutError(f'{path}: not valid YAML: {exc}') from None
        return cls(compile_layouts(parsed, str(path)), str(path))

    def samples_per_packet(self, am_type: int) -> int:
        return self.layout(am_type).samples

    def layout(self, am_type: int) -> Layout:
        try:
            return self.layouts[am_type]
        except KeyError:
            known = ', '.join(f'0x{t:02X}' for t in sorted(self.layouts))
            raise LayoutError(f'AM type 0x{am_type:02X} has no layout in {self.source} '
                              f'(known: {known})', 'unknown_am_type') from None

    def decode(self, pkt: AmPacket) -> list[RawSample]:
        """One RawSample per sample in the packet (counts as float arrays)."""
        lay = self.layout(pkt.am_type)
        if len(pkt.payload) != lay.size:
            raise LayoutError(f'node {pkt.src} AM type 0x{pkt.am_type:02X}: payload of '
                              f'{len(pkt.payload)} bytes does not fit layout {lay.name!r} '
                              f'({lay.size} bytes)', 'bad_payload_length')
        rec = np.frombuffer(bytes(pkt.payload), dtype=lay.dtype, count=1)[0]
        head = _values(rec, lay.fields)
        rows = ([_values(s, lay.sample_fields) for s in rec['samples']]
                if lay.sample_fields else [{}])
        out = []
        for k, row in enumerate(rows):
            v = {**head, **row}
            rssi = v.pop('rssi', None)
            pn = v.pop('packet_number')
            out.append(RawSample(
                node_id=pkt.src, packet_number=int(pn), rssi=None if rssi is None else int(rssi),
                accel=v.pop('accel', None), mag=v.pop('mag', None), gyro=v.pop('gyro', None),
                am_type=pkt.am_type, sample_index=k, samples_per_packet=lay.samples, extra=v))
        return out

    def bulk_layout(self, pkt: AmPacket) -> Layout | None:
        """The layout ``decode_many`` decodes ``pkt`` by: its AM type's, when that has no
        sample block and the payload fits it; None when ``decode`` must take the packet
        (it then decodes it or says why not)."""
        lay = self._bulk.get(pkt.am_type)
        return lay if lay is not None and len(pkt.payload) == lay.size else None

    @staticmethod
    def decode_many(lay: Layout, payloads: list[bytes]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """The payloads of packets of one single-sample ``lay`` (``bulk_layout``), decoded at
        once: per field name (values, known), values (n,) or (n, 3) floats in counts, known (n,)
        False where the stored value is the field's ``unknown`` (``decode`` gives None there).
        The same numbers as ``decode`` of each packet (``_values``)."""
        rec = np.frombuffer(b''.join(payloads), dtype=lay.dtype, count=len(payloads))
        return _values(rec, lay.fields, many=True)

    def encode(self, node_id: int, am_type: int, packet_number: int, rssi: int | None,
               accel=None, mag=None, gyro=None, *, dest: int = 0, group: int = 0x22,
               extra: dict | None = None) -> AmPacket:
        """Counts in, an AmPacket out (the simulator's side of ``decode``).

        Vectors are (3,) or, for multi-sample layouts, (samples, 3). Values are
        divided by the field's scale, rounded and clipped to the field's range
        (an ADC saturates); ``rssi=None`` writes the field's ``unknown`` value.
        """
        lay = self.layout(am_type)
        rec = np.zeros(1, dtype=lay.dtype)
        given = {'packet_number': packet_number % PACKET_MOD if packet_number is not None else None,
                 'rssi': rssi, 'accel': accel, 'mag': mag, 'gyro': gyro, **(extra or {})}
        _fill(rec[0], lay.fields, given, None)
        if lay.sample_fields:
            for k in range(lay.samples):
                _fill(rec[0]['samples'][k], lay.sample_fields, given, k)
        payload = rec.tobytes()
        return AmPacket(dest=dest, src=node_id, length=len(payload), group=group,
                        am_type=am_type, payload=payload)


def _values(rec, fields: tuple[FieldSpec, ...], many: bool = False) -> dict:
    """A record's fields as counts (``FieldSpec.counts``: ``None`` where not known). ``many``:
    ``rec`` is an array of records (n,), each field (values, known (n,)) by the same rule."""
    out: dict = {}
    for f in fields:
        if f.is_pad:
            continue
        values, known = f.counts(rec[f.name])
        if many:
            out[f.name] = (values, np.broadcast_to(known, len(rec)))
        else:
            out[f.name] = values if known else None
    return out


def _fill(rec, fields: tuple[FieldSpec, ...], given: dict, k: int | None) -> None:
    for f in fields:
        if f.is_pad:
            continue
        value = given.get(f.name)
        if value is None:
            if f.unknown is not None:
                rec[f.name] = f.unknown
            continue
        arr = np.asarray(value, dtype=float)
        if k is not None and arr.ndim == (2 if f.count > 1 else 1):
            arr = arr[k]
        rec[f.name] = _clip_round(arr / f.scale, np.dtype(f.dtype))
