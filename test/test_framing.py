"""Deframer, AM header parsing and SerialForwarder codec: golden bytes, faults, oracle, fuzz."""
from __future__ import annotations

import random

import pytest
from hypothesis import given, settings, strategies as st

from wimu_ros.core import framing as fr
from wimu_ros.core.types import AmPacket

GOLDEN_1 = bytes.fromhex('7e44420000010000057d5d7f017d5e7d5d02ff70ba7e')
GOLDEN_2 = bytes.fromhex('7e440900beef0000057d5d060102030405 7c077e'.replace(' ', ''))
SF_GOLDEN = bytes.fromhex('0c00ffff0007047d0a7e7d0045')


def am(src=1, am_type=0x80, payload=b'\x01\x02\x03', dest=0, group=0x22) -> AmPacket:
    return AmPacket(dest=dest, src=src, length=len(payload), group=group, am_type=am_type,
                    payload=payload)


def test_golden_frames_decode_byte_exactly():
    d = fr.Deframer()
    frames = d.feed(GOLDEN_1 + GOLDEN_2)
    assert [(f.proto, f.seq, f.offset, f.size) for f in frames] == [
        (0x44, 0x42, 0, 22), (0x44, 0x09, 22, 20)]
    assert frames[0].packet == bytes.fromhex('0000010000057d7f017e7d02ff')
    p1, p2 = (fr.parse_am(f.packet) for f in frames)
    assert (p1.dest, p1.src, p1.length, p1.group, p1.am_type, p1.payload) == (
        1, 0, 5, 0x7D, 0x7F, bytes([1, 0x7E, 0x7D, 2, 0xFF]))
    assert (p2.dest, p2.src, p2.length, p2.group, p2.am_type, p2.payload) == (
        0xBEEF, 0, 5, 0x7D, 6, bytes([1, 2, 3, 4, 5]))
    assert fr.encode_frame(frames[0].packet, 0x44, 0x42) == GOLDEN_1
    assert fr.frame_am(p2, 0x44, 9) == GOLDEN_2
    assert d.frames_ok == 2 and sum(d.stats.values()) == 0


def test_byte_by_byte_feed_keeps_state():
    d = fr.Deframer()
    frames = [f for b in GOLDEN_1 + GOLDEN_2 for f in d.feed(bytes([b]))]
    assert [f.offset for f in frames] == [0, 22]
    assert fr.parse_am(frames[1].packet).dest == 0xBEEF


def test_proto_45_and_ack_frames():
    good = fr.frame_am(am(src=3))
    ack = fr.encode_frame(b'', fr.PROTO_ACK)   # 43 with no seq: body 43 crc crc -> too short
    ack_ok = bytes([0x7E]) + fr.escape(bytes([0x43, 0x07]) + _crc(bytes([0x43, 0x07]))) + b'\x7e'
    d = fr.Deframer()
    frames = d.feed(good + ack + ack_ok)
    assert [(f.proto, f.seq, f.packet) for f in frames] == [
        (0x45, None, fr.encode_am(am(src=3))), (0x43, 0x07, b'')]
    assert d.stats['too_short'] == 1


def _crc(body: bytes) -> bytes:
    c = fr.crc16(body)
    return bytes([c & 0xFF, c >> 8])


def test_crc_check_value():
    assert fr.crc16(b'123456789') == 0x31C3


def test_every_fault_loses_only_its_frame_with_exact_counts():
    good = [fr.frame_am(am(src=i, payload=bytes([i, 0x7E, 0x7D]))) for i in range(1, 9)]
    bad_crc = bytearray(fr.frame_am(am(src=50)))
    bad_crc[-2] ^= 0x01
    truncated = fr.frame_am(am(src=51))[:-6]          # cut mid-frame: no closing flag
    unknown_proto = b'\x7e' + fr.escape(b'\x99\x00\x01' + _crc(b'\x99\x00\x01')) + b'\x7e'
    proto_ff = b'\x7e' + fr.escape(b'\xff\x00\x01' + _crc(b'\xff\x00\x01')) + b'\x7e'
    bad_escape = b'\x7e\x45\x00\x01\x7d\x7e'
    too_short = b'\x7e\x45\x00\x7e'
    too_long = b'\x7e' + bytes(range(1, 0x7D)) * 5 + b'\x7e'
    stream = (b'\x00\x11\x22' + good[0] + bad_crc + good[1] + truncated + good[2] +
              unknown_proto + good[3] + bad_escape + good[4] + too_short + good[5] +
              too_long + good[6] + proto_ff + good[7])
    rejects = []
    d = fr.Deframer(on_reject=lambda off, why: rejects.append((off, why)))
    frames = d.feed(stream)
    assert [fr.parse_am(f.packet).src for f in frames] == list(range(1, 9))
    assert [fr.parse_am(f.packet).payload for f in frames] == [bytes([i, 0x7E, 0x7D]) for i in range(1, 9)]
    # the truncated frame swallows up to good[2]'s opening flag: a bad CRC
    assert d.stats == {'garbage_bytes': 3, 'too_short': 1, 'too_long': 1, 'bad_escape': 1,
                       'bad_crc': 2, 'unknown_proto': 2}
    assert rejects[0] == (0, 'garbage_bytes')
    off = 3 + len(good[0])
    assert rejects[1] == (off, 'bad_crc')
    assert stream[frames[0].offset:frames[0].offset + frames[0].size] == good[0]


def test_garbage_between_frames_costs_no_good_frame():
    rng = random.Random(7)
    good = [fr.frame_am(am(src=i)) for i in range(20)]
    stream = b''
    for g in good:
        stream += g + bytes(rng.choice([0x00, 0x41, 0x7D, 0xFF]) for _ in range(rng.randint(0, 9)))
    d = fr.Deframer()
    frames = d.feed(stream)
    assert [fr.parse_am(f.packet).src for f in frames] == list(range(20))


def test_parse_am_errors_name_field_and_offset():
    good = fr.encode_am(am())
    with pytest.raises(fr.FrameError, match='dispatch byte at offset 0 is 0x02') as e:
        fr.parse_am(b'\x02' + good[1:])
    assert e.value.reason == 'bad_dispatch'
    with pytest.raises(fr.FrameError, match='AM header too short: 5 bytes') as e:
        fr.parse_am(good[:5])
    assert e.value.reason == 'short_header'
    lying = good[:5] + b'\x09' + good[6:]
    with pytest.raises(fr.FrameError, match='length field at offset 5 says 9 bytes, payload has 3'):
        fr.parse_am(lying)


def test_sf_codec_golden_and_split():
    dec = fr.SfDecoder()
    assert dec.feed(SF_GOLDEN[:4]) == []
    (pkt,) = dec.feed(SF_GOLDEN[4:] + b'\x00')
    p = fr.parse_am(pkt)
    assert (p.dest, p.src, p.length, p.group, p.am_type, p.payload) == (
        0xFFFF, 7, 4, 0x7D, 0x0A, bytes([0x7E, 0x7D, 0x00, 0x45]))
    assert fr.sf_encode(pkt) == SF_GOLDEN
    assert dec.stats['zero_length'] == 1
    fr.sf_check_handshake(b'U ')
    with pytest.raises(fr.FrameError, match='handshake'):
        fr.sf_check_handshake(b'HT')
    with pytest.raises(fr.FrameError):
        fr.sf_encode(b'')


class _Sink:
    """Byte sink/source for tinyos3's HDLC class."""

    debug = False

    def __init__(self, data: bytes = b''):
        self.out: list[int] = []
        self.data = list(data)
        self._ts = None

    def putBytes(self, data):
        self.out += list(data)

    def getByte(self):
        return self.data.pop(0)

    def getTimeout(self):
        return None


def test_cross_check_with_tinyos3_on_random_packets():
    tos = pytest.importorskip('tinyos3.tos')
    rng = random.Random(2024)
    sink = _Sink()
    hdlc = tos.HDLC(sink)
    sent = []
    for _ in range(200):
        p = am(src=rng.randrange(65536), dest=rng.randrange(65536), am_type=rng.randrange(256),
               group=rng.randrange(256), payload=bytes(rng.randrange(256) for _ in range(rng.randrange(0, 40))))
        seq = rng.randrange(256)
        body = list(fr.encode_am(p)[1:])      # tinyos3 adds dispatch 0 itself
        n = len(sink.out)
        hdlc.write(body, seq)
        assert bytes(sink.out[n:]) == fr.frame_am(p, 0x44, seq)
        sent.append((seq, p))
    frames = fr.Deframer().feed(bytes(sink.out))
    assert [(f.seq, fr.parse_am(f.packet)) for f in frames] == sent
    # and tinyos3's reader decodes our frames to the same bytes
    mine = fr.frame_am(sent[0][1], 0x44, sent[0][0])
    raw = tos.HDLC(_Sink(mine)).read()
    assert bytes(raw.data) == bytes([0x44, sent[0][0]]) + fr.encode_am(sent[0][1])


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(
    st.binary(max_size=40),
    st.builds(lambda p, s: fr.encode_frame(p, 0x44, s), st.binary(max_size=30), st.integers(0, 255)),
    st.builds(lambda p: fr.encode_frame(p), st.binary(max_size=30)),
    st.sampled_from([b'\x7e', b'\x7d', b'\x7e\x7e', b'\x7d\x7e'])), max_size=12),
    st.integers(1, 17))
def test_fuzz_deframer_never_raises_never_bad_crc(chunks, split):
    data = b''.join(chunks)
    d = fr.Deframer()
    frames = []
    for i in range(0, len(data), split):
        frames += d.feed(data[i:i + split])
    for f in frames:
        raw = data[f.offset:f.offset + f.size]
        assert raw[0] == 0x7E and raw[-1] == 0x7E and 0x7E not in raw[1:-1]
        body = _oracle_unescape(raw[1:-1])
        assert fr.crc16(body[:-2]) == body[-2] | body[-1] << 8
        assert body[0] == f.proto
        assert body.endswith(f.packet + body[-2:])
    assert d.bytes_in == len(data)
    assert d.frames_ok == len(frames)


def _oracle_unescape(raw: bytes) -> bytes:
    out, it = bytearray(), iter(raw)
    for b in it:
        out.append(next(it) ^ 0x20 if b == 0x7D else b)
    return bytes(out)


def _escape_byte_by_byte(data: bytes) -> bytes:
    """HDLC escaping by its definition, one byte at a time."""
    out = bytearray()
    for b in data:
        out += bytes([0x7D, b ^ 0x20]) if b in (0x7E, 0x7D) else bytes([b])
    return bytes(out)


@given(st.binary(max_size=80) | st.lists(st.sampled_from([0x7D, 0x7E, 0x5D, 0x5E, 0x20, 0x00]),
                                         max_size=40).map(bytes))
@settings(max_examples=500, deadline=None)
def test_escape_is_the_byte_by_byte_escaping(data):
    assert fr.escape(data) == _escape_byte_by_byte(data)
    assert fr.unescape(fr.escape(data)) == data
    assert 0x7E not in fr.escape(data)


def test_escape_golden():
    assert fr.escape(b'\x7d\x7e') == b'\x7d\x5d\x7d\x5e'
    assert fr.escape(b'\x7e\x5e\x7d') == b'\x7d\x5e\x5e\x7d\x5d'
    assert fr.escape(bytearray(b'a\x7eb')) == b'a\x7d\x5eb'
