"""Payload layout language: default WIMU packet, SimpleAccelGyro, errors naming the field."""
from __future__ import annotations

import struct

import numpy as np
import pytest

from wimu_ros.core.layout import LayoutError, PacketDecoder, layout_path
from wimu_ros.core.types import AmPacket


def pkt(am_type: int, payload: bytes, src: int = 1) -> AmPacket:
    return AmPacket(dest=0, src=src, length=len(payload), group=0x22, am_type=am_type,
                    payload=payload)


def test_default_layout_matches_interface_table():
    d = PacketDecoder.from_config()
    assert layout_path().name == 'wimu.yaml' and layout_path().exists()
    payload = struct.pack('>Hb3H3h3H', 65535, -71, 1, 2048, 4095, -300, 0, 299, 1843, 7, 9)
    (s,) = d.decode(pkt(0x81, payload, src=2))
    assert (s.node_id, s.packet_number, s.rssi, s.am_type, s.sample_index) == (2, 65535, -71, 0x81, 0)
    assert s.accel.tolist() == [1, 2048, 4095]
    assert s.mag.tolist() == [-300, 0, 299]
    assert s.gyro.tolist() == [1843, 7, 9]
    (s,) = d.decode(pkt(0x80, payload[:15]))
    assert s.gyro is None and s.mag.tolist() == [-300, 0, 299]
    (s,) = d.decode(pkt(0x80, struct.pack('>Hb3H3h', 5, -128, 0, 0, 0, 0, 0, 0)))
    assert s.rssi is None


def test_encode_is_exact_inverse_and_clips():
    d = PacketDecoder.from_config()
    p = d.encode(3, 0x81, 70000, -60, [1, 2, 3], [-4, 5, -6], [7, 8, 9.4])
    assert p.payload == struct.pack('>Hb3H3h3H', 70000 % 65536, -60, 1, 2, 3, -4, 5, -6, 7, 8, 9)
    assert (p.src, p.length, p.am_type) == (3, 21, 0x81)
    p = d.encode(3, 0x80, 1, None, [-5, 5000, 100], [40000, 0, 0])
    (s,) = d.decode(p)
    assert s.accel.tolist() == [0, 5000, 100] and s.mag[0] == 32767 and s.rssi is None


def test_simple_accel_gyro_multi_sample():
    d = PacketDecoder.from_config('shimmer_simple_accel_gyro')
    rows = np.arange(49, dtype=np.uint16).reshape(7, 7) + 1000
    payload = struct.pack('>H', 513) + rows.astype('<u2').tobytes()
    samples = d.decode(pkt(0x7F, payload, src=4))
    assert len(samples) == 7 and d.samples_per_packet(0x7F) == 7
    assert [s.sample_index for s in samples] == list(range(7))
    assert all(s.packet_number == 513 and s.rssi is None and s.mag is None for s in samples)
    assert samples[6].accel.tolist() == [1042, 1043, 1044]
    assert samples[6].gyro.tolist() == [1045, 1046, 1047]
    assert samples[6].extra['battery'] == pytest.approx(1048 * 6 / 4095)
    back = d.encode(4, 0x7F, 513, None, rows[:, :3], None, rows[:, 3:6],
                    extra={'battery': rows[:, 6] * 6 / 4095})
    assert back.payload == payload


def test_payload_length_that_does_not_fit():
    d = PacketDecoder.from_config()
    with pytest.raises(LayoutError, match=r"payload of 14 bytes does not fit layout 'wimu_accel_mag' \(15 bytes\)") as e:
        d.decode(pkt(0x80, bytes(14)))
    assert e.value.reason == 'bad_payload_length'
    with pytest.raises(LayoutError, match='AM type 0x42 has no layout') as e:
        d.decode(pkt(0x42, bytes(15)))
    assert e.value.reason == 'unknown_am_type'


@pytest.mark.parametrize('field, message', [
    ({'name': 'accel', 'type': 'uint12', 'count': 3}, r"types\[0x10\]\.fields\[1\] \('accel'\): unknown type 'uint12'"),
    ({'name': 'accel', 'type': 'uint16', 'count': 2}, r"fields\[1\] \('accel'\): count must be 3"),
    ({'name': 'x', 'type': 'int16', 'byte_order': 'middle'}, r"byte_order must be big or little"),
    ({'name': 'x', 'type': 'int16', 'scale': 0}, r"scale must be a non-zero number"),
    ({'name': 'x', 'type': 'int16', 'colour': 1}, r"unknown key\(s\) \['colour'\]"),
])
def test_bad_layout_errors_name_the_field(field, message):
    cfg = {'types': {0x10: {'fields': [{'name': 'packet_number', 'type': 'uint16'}, field]}}}
    with pytest.raises(LayoutError, match=message):
        PacketDecoder.from_config(cfg)


def test_bad_layout_file_named(tmp_path):
    f = tmp_path / 'broken.yaml'
    f.write_text('types:\n  0x90:\n    fields:\n      - {name: rssi, type: int8}\n')
    with pytest.raises(LayoutError, match=r'broken\.yaml: types\[0x90\]: a packet_number field is required'):
        PacketDecoder.from_config(f)
    with pytest.raises(LayoutError, match=r'nothere\.yaml: cannot read layout file'):
        PacketDecoder.from_config(tmp_path / 'nothere.yaml')


def test_pad_little_endian_and_scale():
    cfg = {'byte_order': 'little', 'types': {'0x20': {'fields': [
        {'name': 'packet_number', 'type': 'uint16'}, {'type': 'pad', 'size': 2},
        {'name': 'accel', 'type': 'int16', 'count': 3, 'scale': 0.5},
        {'name': 'temp', 'type': 'int16', 'byte_order': 'big'}]}}}
    d = PacketDecoder.from_config(cfg)
    (s,) = d.decode(pkt(0x20, struct.pack('<H2x3h', 258, -2, 4, 6) + struct.pack('>h', -3)))
    assert s.packet_number == 258 and s.accel.tolist() == [-1, 2, 3] and s.extra == {'temp': -3.0}


@pytest.mark.parametrize('field, message', [
    ({'name': 'packet_number', 'type': 'uint16', 'unknown': 65535},
     r"types\[0x10\]\.fields\[0\] \('packet_number'\): a packet number cannot be unknown"),
    ({'name': 'packet_number', 'type': 'float32'},
     r"types\[0x10\]\.fields\[0\] \('packet_number'\): must be an integer type, got 'float32'"),
])
def test_a_packet_number_that_could_be_missing_is_refused_when_loaded(field, message):
    # before: the layout loaded, and a packet holding 65535 (or a NaN float) raised TypeError /
    # ValueError out of decode (DriverCore's read, every sensor of the link), not a LayoutError
    cfg = {'types': {0x10: {'fields': [field, {'name': 'accel', 'type': 'uint16', 'count': 3}]}}}
    with pytest.raises(LayoutError, match=message) as e:
        PacketDecoder.from_config(cfg)
    assert e.value.reason == 'bad_layout'


def test_a_float_rssi_that_is_nan_decodes_as_unknown_alike_one_by_one_and_in_bulk():
    cfg = {'types': {0x10: {'fields': [{'name': 'packet_number', 'type': 'uint16'},
                                       {'name': 'rssi', 'type': 'float32'},
                                       {'name': 'accel', 'type': 'uint16', 'count': 3}]}}}
    d = PacketDecoder.from_config(cfg)
    payloads = [struct.pack('>Hf3H', 7, float('nan'), 1, 2, 3), struct.pack('>Hf3H', 8, -61.0, 4, 5, 6),
                struct.pack('>Hf3H', 9, float('inf'), 7, 8, 9)]
    one = [d.decode(pkt(0x10, p))[0] for p in payloads]   # before: ValueError on NaN
    assert [s.rssi for s in one] == [None, -61, None] and [s.packet_number for s in one] == [7, 8, 9]
    lay = d.bulk_layout(pkt(0x10, payloads[0]))
    if lay is not None:   # the bulk decode gives the same
        got = d.decode_many(lay, payloads)
        assert got['rssi'][1].tolist() == [False, True, False] and got['rssi'][0][1] == -61.0
