"""TinyOS serial framing (HDLC-like), CRC and AM header; SerialForwarder codec.

No rclpy. See shared/protocol/TINYOS_SERIAL.md for the facts used here.
"""
from __future__ import annotations

import binascii
from dataclasses import dataclass
from typing import Callable

from .types import AmPacket, PacketError

FLAG = 0x7E
ESCAPE = 0x7D
XOR = 0x20
PROTO_ACK = 0x43
PROTO_PACKET_ACK = 0x44
PROTO_PACKET_NOACK = 0x45
PROTO_UNKNOWN = 0xFF
DISPATCH_AM = 0x00
AM_HEADER_LEN = 7
DEFAULT_GROUP = 0x22
MTU = 256


def crc16(data: bytes) -> int:
    """CRC-16/XMODEM, the TinyOS serial CRC (check value 0x31C3)."""
    return binascii.crc_hqx(data, 0)


_FLAG_B, _ESCAPE_B = bytes([FLAG]), bytes([ESCAPE])
_FLAG_ESCAPED, _ESCAPE_ESCAPED = bytes([ESCAPE, FLAG ^ XOR]), bytes([ESCAPE, ESCAPE ^ XOR])


def escape(data: bytes) -> bytes:
    """Escape flag and escape bytes (7E -> 7D 5E, 7D -> 7D 5D): the escape bytes first, so
    those the flags' escapes bring in stay as they are (two bytes.replace: a tenth of the
    time of the loop over the bytes that was a third of ``wimu simulate``'s framing)."""
    return bytes(data).replace(_ESCAPE_B, _ESCAPE_ESCAPED).replace(_FLAG_B, _FLAG_ESCAPED)


def encode_am(pkt: AmPacket) -> bytes:
    """dispatch + 7-byte AM header + payload (what a SerialForwarder carries)."""
    return bytes([pkt.dispatch & 0xFF, (pkt.dest >> 8) & 0xFF, pkt.dest & 0xFF,
                  (pkt.src >> 8) & 0xFF, pkt.src & 0xFF, pkt.length & 0xFF,
                  pkt.group & 0xFF, pkt.am_type & 0xFF]) + bytes(pkt.payload)


def encode_frame(packet: bytes, proto: int = PROTO_PACKET_NOACK, seq: int | None = None) -> bytes:
    """A complete serial frame: 7E proto [seq] packet crc_lo crc_hi 7E, escaped.

    ``packet`` is dispatch + AM header + payload (``encode_am``). Base stations
    send proto 0x45 with no sequence byte; 0x44 carries ``seq``.
    """
    body = bytearray([proto])
    if proto == PROTO_PACKET_ACK:
        body.append((seq or 0) & 0xFF)
    body += packet
    crc = crc16(bytes(body))
    body += bytes([crc & 0xFF, crc >> 8])
    return bytes([FLAG]) + escape(bytes(body)) + bytes([FLAG])


def frame_am(pkt: AmPacket, proto: int = PROTO_PACKET_NOACK, seq: int | None = None) -> bytes:
    """Shortcut: the serial frame of one AM packet."""
    return encode_frame(encode_am(pkt), proto, seq)


# --------------------------------------------------------------------------- deframing

KNOWN_PROTOS = (PROTO_ACK, PROTO_PACKET_ACK, PROTO_PACKET_NOACK)
MIN_FRAME = 4  # unescaped bytes between flags; shorter frames are ignored (TinyOS)
REJECT_REASONS = ('garbage_bytes', 'too_short', 'too_long', 'bad_escape', 'bad_crc',
                  'unknown_proto')


class FrameError(PacketError):
    """A packet or frame that cannot be used; names the field, offset and reason key."""

    def __init__(self, message: str, reason: str, field: str = '', offset: int = -1):
        super().__init__(message)
        self.reason = reason
        self.field = field
        self.offset = offset


@dataclass(frozen=True)
class Frame:
    """One frame with a good CRC.

    ``packet`` is dispatch + AM header + payload (empty for ack frames);
    ``offset`` is the stream offset of its opening flag, ``size`` the number of
    stream bytes from that flag through the closing flag.
    """

    proto: int
    seq: int | None
    packet: bytes
    offset: int
    size: int


RejectCallback = Callable[[int, str], None]


def unescape(raw: bytes) -> bytes | None:
    """Undo HDLC escaping (7D x -> x ^ 0x20); None if the data ends in a lone 7D."""
    if ESCAPE not in raw:
        return raw
    out = bytearray()
    i = 0
    n = len(raw)
    while True:
        j = raw.find(ESCAPE, i)
        if j < 0:
            out += raw[i:]
            return bytes(out)
        if j + 1 >= n:
            return None
        out += raw[i:j]
        out.append(raw[j + 1] ^ XOR)
        i = j + 2


class Deframer:
    """Streaming TinyOS serial deframer: bytes in, CRC-checked frames out.

    State survives between ``feed`` calls, so frames may be split anywhere.
    Every flag closes the frame in progress and opens the next one. Rejected
    frames are counted in ``stats`` by reason, checked in this order:
    ``bad_escape`` (7D right before a flag), ``too_short`` (< 4 bytes),
    ``too_long`` (more than ``mtu`` + 4 unescaped bytes), ``bad_crc``,
    ``unknown_proto`` (good CRC, proto not 43/44/45). Bytes before the first
    flag of the stream count as ``garbage_bytes`` (bytes, not frames).
    ``on_reject(offset, reason)`` is called with the offset of the rejected
    frame's opening flag (or of the first garbage byte).
    """

    def __init__(self, on_reject: RejectCallback | None = None, mtu: int = MTU):
        self.on_reject = on_reject
        self.max_len = mtu + 4
        self._max_raw = 2 * self.max_len
        self.stats: dict[str, int] = {r: 0 for r in REJECT_REASONS}
        self.frames_ok = 0
        self.bytes_in = 0
        self._synced = False      # seen a flag yet
        self._start = 0           # stream offset of the current opening flag
        self._buf = bytearray()   # escaped bytes after the opening flag
        self._overflow = False    # current frame already rejected as too long

    def _reject(self, offset: int, reason: str, count: int = 1) -> None:
        self.stats[reason] += count
        if self.on_reject is not None:
            self.on_reject(offset, reason)

    def feed(self, data: bytes) -> list[Frame]:
        """Consume bytes; return the complete good frames they finish, in order."""
        out: list[Frame] = []
        base = self.bytes_in
        self.bytes_in += len(data)
        i = 0
        n = len(data)
        while i < n:
            j = data.find(FLAG, i)
            end = n if j < 0 else j
            if not self._synced:
                if end > i:
                    self._reject(base + i, 'garbage_bytes', end - i)
            elif not self._overflow and end > i:
                self._buf += data[i:end]
                if len(self._buf) > self._max_raw:
                    self._overflow = True
                    self._buf.clear()
                    self._reject(self._start, 'too_long')
            if j < 0:
                break
            if self._synced:
                frame = self._close(base + j)
                if frame is not None:
                    out.append(frame)
            self._synced = True
            self._start = base + j
            self._buf.clear()
            self._overflow = False
            i = j + 1
        return out

    def _close(self, flag_offset: int) -> Frame | None:
        """The frame between the current opening flag and the flag at flag_offset."""
        if self._overflow or not self._buf:
            return None  # already counted, or back-to-back flags
        start = self._start
        body = unescape(bytes(self._buf))
        if body is None:
            self._reject(start, 'bad_escape')
            return None
        if len(body) < MIN_FRAME:
            self._reject(start, 'too_short')
            return None
        if len(body) > self.max_len:
            self._reject(start, 'too_long')
            return None
        if crc16(body[:-2]) != body[-2] | (body[-1] << 8):
            self._reject(start, 'bad_crc')
            return None
        proto = body[0]
        if proto not in KNOWN_PROTOS:
            self._reject(start, 'unknown_proto')
            return None
        self.frames_ok += 1
        size = flag_offset - start + 1
        if proto == PROTO_PACKET_NOACK:
            return Frame(proto, None, body[1:-2], start, size)
        return Frame(proto, body[1], body[2:-2], start, size)


def parse_am(packet: bytes) -> AmPacket:
    """dispatch + AM header + payload -> AmPacket; FrameError names field and offset."""
    if len(packet) < 1 + AM_HEADER_LEN:
        raise FrameError(f'AM header too short: {len(packet)} bytes, need '
                         f'{1 + AM_HEADER_LEN} (dispatch + 7-byte header)',
                         'short_header', 'header', len(packet))
    if packet[0] != DISPATCH_AM:
        raise FrameError(f'dispatch byte at offset 0 is 0x{packet[0]:02X}, expected 0x00 '
                         '(Active Message)', 'bad_dispatch', 'dispatch', 0)
    length = packet[5]
    payload = bytes(packet[8:])
    if length != len(payload):
        raise FrameError(f'length field at offset 5 says {length} bytes, payload has '
                         f'{len(payload)}', 'bad_length', 'length', 5)
    return AmPacket(dest=(packet[1] << 8) | packet[2], src=(packet[3] << 8) | packet[4],
                    length=length, group=packet[6], am_type=packet[7], payload=payload,
                    dispatch=packet[0])


# --------------------------------------------------------------------------- SerialForwarder

SF_HANDSHAKE = b'U '
SF_VERSION = 0x55
SF_DEFAULT_PORT = 9002


def sf_check_handshake(reply: bytes) -> None:
    """Raise FrameError unless ``reply`` (two bytes) is a SerialForwarder greeting."""
    if len(reply) != 2 or reply[0] != SF_VERSION:
        raise FrameError(f'SerialForwarder handshake: expected 55 xx, got {reply.hex(" ")!r}',
                         'bad_handshake', 'handshake', 0)


def sf_encode(packet: bytes) -> bytes:
    """One SerialForwarder message: a length byte (1..255) then the packet."""
    if not 1 <= len(packet) <= 255:
        raise FrameError(f'SerialForwarder packet of {len(packet)} bytes: must be 1..255',
                         'bad_length', 'length', 0)
    return bytes([len(packet)]) + bytes(packet)


class SfDecoder:
    """Streaming SerialForwarder reader: ``feed(bytes) -> list[packet bytes]``.

    A zero length byte (not valid) is counted in ``stats['zero_length']`` and skipped.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.stats: dict[str, int] = {'zero_length': 0}
        self.packets = 0

    def feed(self, data: bytes) -> list[bytes]:
        self._buf += data
        out: list[bytes] = []
        i = 0
        buf = self._buf
        while i < len(buf):
            n = buf[i]
            if n == 0:
                self.stats['zero_length'] += 1
                i += 1
                continue
            if i + 1 + n > len(buf):
                break
            out.append(bytes(buf[i + 1:i + 1 + n]))
            i += 1 + n
        del buf[:i]
        self.packets += len(out)
        return out

    def pending(self) -> int:
        """Bytes of a packet begun but not complete (a connection closed now cuts it)."""
        return len(self._buf)
