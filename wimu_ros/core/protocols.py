"""Packet protocols by name: how a link's bytes become sensor samples (no rclpy).

``PROTOCOLS`` maps a name to a ``Protocol`` entry, as rosbags' ``STORAGE_PLUGINS``
maps storage names to plugins. The driver's ``protocol`` parameter takes its
choices from it (``CHOICES``). An entry is driven by one of two cores (``core``):

* ``packets``: ``core.driver_core.DriverCore``. ``make(layout)`` builds a
  ``PacketProtocol`` object; DriverCore only calls its five members, so a new
  framing or packet format is one class and one ``register`` call, and
  DriverCore stays as it is (``PROTOCOLS.register(Protocol(...))``):

  - ``deframer(on_reject)``: a streaming deframer with ``feed(bytes) -> frames``
    (each frame has ``offset``, its first byte in the stream), ``stats``
    (reject reason -> count) and ``frames_ok``; ``on_reject(offset, reason)``
    is called for each rejected run;
  - ``frame_packet(frame) -> bytes | None``: the packet a frame carries, None
    for a control frame (counted as ``ack_frames``);
  - ``parse(packet: bytes)``: a packet record, or ``PacketError`` (``reason``);
  - ``sensor_id(record) -> int``: the node id the sensor is known by;
  - ``decode(record) -> list[RawSample]``: its samples in counts, or
    ``PacketError``;
  - optional, for ``DriverCore.feed_reads`` (many reads at once): ``bulk_key(record)``,
    the group a record decodes in at once (None: ``decode`` only), and
    ``decode_many(key, records)``, per field (values, known) arrays of one sample each.

* ``units``: the Shimmer3 host protocol, where each unit is configured and
  streamed by a core of its own (``core.shimmer3_unit.Shimmer3UnitCore``, one
  serial port each); ``make`` is None.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Protocol as TypingProtocol

from .framing import PROTO_PACKET_ACK, PROTO_PACKET_NOACK, Deframer, Frame, parse_am
from .layout import PacketDecoder
from .registry import Registry
from .types import AmPacket, RawSample

PACKETS, UNITS = 'packets', 'units'
"""The two cores a protocol can be driven by (module docstring)."""


class PacketProtocol(TypingProtocol):
    """What DriverCore needs of a protocol (module docstring)."""

    def deframer(self, on_reject: Callable[[int, str], None]) -> Any: ...

    def frame_packet(self, frame: Any) -> bytes | None: ...

    def parse(self, packet: bytes) -> Any: ...

    def sensor_id(self, record: Any) -> int: ...

    def decode(self, record: Any) -> list[RawSample]: ...


class TinyOsProtocol:
    """TinyOS serial frames (HDLC-like, CRC-16) carrying Active Messages; the node id is
    the AM source address and the payload is decoded by a layout (``core.layout``)."""

    def __init__(self, decoder: PacketDecoder):
        self.decoder = decoder

    def deframer(self, on_reject: Callable[[int, str], None]) -> Deframer:
        return Deframer(on_reject=on_reject)

    def frame_packet(self, frame: Frame) -> bytes | None:
        return frame.packet if frame.proto in (PROTO_PACKET_NOACK, PROTO_PACKET_ACK) else None

    def parse(self, packet: bytes) -> AmPacket:
        return parse_am(packet)

    def sensor_id(self, record: AmPacket) -> int:
        return record.src

    def decode(self, record: AmPacket) -> list[RawSample]:
        return self.decoder.decode(record)

    # optional, for DriverCore.feed_reads: many single-sample packets decoded at once
    def bulk_key(self, record: AmPacket) -> Any:
        """The group ``decode_many`` decodes ``record`` in (its layout), None: ``decode`` only."""
        return self.decoder.bulk_layout(record)

    def decode_many(self, key: Any, records: list[AmPacket]) -> dict[str, tuple[Any, Any]]:
        """The records of one ``bulk_key`` decoded at once (``PacketDecoder.decode_many``)."""
        return self.decoder.decode_many(key, [r.payload for r in records])


def as_protocol(protocol: PacketProtocol | PacketDecoder) -> PacketProtocol:
    """A PacketDecoder stands for the TinyOS protocol with its layouts."""
    return TinyOsProtocol(protocol) if isinstance(protocol, PacketDecoder) else protocol


@dataclass(frozen=True)
class Protocol:
    """One registry entry: a protocol by name."""

    name: str
    help: str
    core: str
    """``packets`` (DriverCore) or ``units`` (a core per Shimmer3 unit)."""
    make: Callable[[str | None], PacketProtocol] | None = None
    """``packets``: layout file or name (None: the protocol's own) -> the protocol object."""


def _tinyos(layout: str) -> Callable[[str | None], PacketProtocol]:
    return lambda given=None: TinyOsProtocol(PacketDecoder.from_config(given or layout))


class _Protocols(Registry):
    def register(self, entry: Protocol) -> Protocol:
        if entry.core not in (PACKETS, UNITS):
            raise ValueError(f'protocol {entry.name!r}: core must be {PACKETS!r} or {UNITS!r}, '
                             f'got {entry.core!r}')
        if (entry.make is None) != (entry.core == UNITS):
            raise ValueError(f'protocol {entry.name!r}: a {entry.core} protocol '
                             + ('needs make' if entry.core == PACKETS else 'has no make'))
        return super().register(entry)


PROTOCOLS = _Protocols('packet protocol', (
    Protocol('wimu', 'TinyOS serial frames, the WIMU packet (AM 0x80 accel + mag, 0x81 + gyro; '
             'layouts/wimu.yaml)', PACKETS, _tinyos('wimu')),
    Protocol('simple_accel_gyro', 'TinyOS serial frames, Shimmer2r SimpleAccelGyro (7 accel + gyro '
             'samples per packet; layouts/shimmer_simple_accel_gyro.yaml)', PACKETS,
             _tinyos('shimmer_simple_accel_gyro')),
    Protocol('shimmer3', 'Shimmer3 LogAndStream/BtStream over Bluetooth serial, one port per unit',
             UNITS),
))
"""The packet protocols; ``PROTOCOLS.register(Protocol(...))`` adds one."""
AUTO = 'auto'
"""The driver's ``protocol`` value meaning the source's own (``links.registry.protocol_for``)."""
CHOICES = PROTOCOLS.names((AUTO,))
"""The driver's ``protocol`` choices."""


def packet_protocol(name: str = AUTO, layout: str | None = None) -> PacketProtocol:
    """The protocol object of a ``packets`` protocol by name (``auto``: wimu, the TinyOS
    sources' own) with a layout (empty: its own); ValueError for a ``units`` one."""
    entry = PROTOCOLS.entry('wimu' if name == AUTO else name)
    if entry.core != PACKETS:
        raise ValueError(f'protocol {entry.name!r} has a core of its own ({entry.core}), not DriverCore')
    return entry.make(layout or None)
