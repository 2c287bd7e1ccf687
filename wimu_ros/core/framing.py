"""TinyOS serial framing (HDLC-like), CRC and AM header; SerialForwarder codec.

No rclpy. See shared/protocol/TINYOS_SERIAL.md for the facts used here.
"""
from __future__ import annotations

import binascii

from .types import AmPacket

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


def escape(data: bytes) -> bytes:
    """Escape flag and escape bytes (7E -> 7D 5E, 7D -> 7D 5D)."""
    out = bytearray()
    for b in data:
        if b == FLAG or b == ESCAPE:
            out.append(ESCAPE)
            out.append(b ^ XOR)
        else:
            out.append(b)
    return bytes(out)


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
