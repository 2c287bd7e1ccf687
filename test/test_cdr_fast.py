"""The vectorised CDR codec (bag/cdr_fast.py) against rosbags' own serializer, byte for byte."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wimu_ros.bag import cdr_fast as cf
from wimu_ros.bag import writer as wr
from wimu_ros.bag.typestore import WIMU_PACKET, has_type, typestore

TYPES = [wr.IMU, wr.MAG, wr.VECTOR3_STAMPED, wr.JOINT_STATE]
if has_type(WIMU_PACKET):
    TYPES.append(WIMU_PACKET)

_RANGES = {'int8': (-128, 127), 'uint8': (0, 255), 'byte': (0, 255), 'char': (0, 255),
           'int16': (-2**15, 2**15 - 1), 'uint16': (0, 2**16 - 1), 'int32': (-2**31, 2**31 - 1),
           'uint32': (0, 2**32 - 1), 'int64': (-2**63, 2**63 - 1), 'uint64': (0, 2**64 - 1)}
TEXT = st.text(st.characters(blacklist_categories=('Cs',), blacklist_characters='\x00'), max_size=12)


def _number(base):
    if base == 'bool':
        return st.booleans()
    if base.startswith('float'):
        width = 32 if base == 'float32' else 64
        return st.floats(width=width, allow_nan=False)
    lo, hi = _RANGES[base]
    return st.integers(lo, hi)


def _kind(desc):
    kind, spec = desc
    return int(getattr(kind, 'value', kind)), spec


def build(draw, msgtype, strings, counts, values, prefix=''):
    """A random rosbags message of ``msgtype``; records its strings, counts and leaf values
    (by cdr_fast's dotted paths) as it goes."""
    store = typestore()
    fields = {}
    for name, desc in store.fielddefs[msgtype][1]:
        path = prefix + name
        kind, spec = _kind(desc)
        if kind == cf.NAME:
            fields[name] = build(draw, spec, strings, counts, values, path + '.')
        elif kind == cf.BASE and spec[0] == 'string':
            text = draw(TEXT)
            strings.append(text)
            fields[name] = text
        elif kind == cf.BASE:
            v = draw(_number(spec[0]))
            values[path] = v
            fields[name] = v
        else:
            sub, length = spec
            sub_kind, sub_spec = _kind(sub)
            if kind == cf.SEQUENCE:
                length = draw(st.integers(0, 6))
                counts.append(length)
            if sub_spec[0] == 'string':
                texts = [draw(TEXT) for _ in range(length)]
                strings.extend(texts)
                fields[name] = texts
            else:
                dtype = np.dtype(cf._NUMPY[sub_spec[0]])
                arr = np.array([draw(_number(sub_spec[0])) for _ in range(length)], dtype=dtype)
                values[path] = arr
                fields[name] = arr
    return store.types[msgtype](**fields)


@st.composite
def messages(draw, msgtype):
    strings, counts, values = [], [], {}
    msg = build(draw, msgtype, strings, counts, values)
    return msg, tuple(strings), tuple(counts), values


@pytest.mark.parametrize('msgtype', TYPES)
@settings(max_examples=50, deadline=None)
@given(data=st.data())
def test_encode_equals_rosbags_and_decodes_back(msgtype, data):
    n = data.draw(st.integers(1, 4))
    msgs = [data.draw(messages(msgtype)) for _ in range(n)]
    store = typestore()
    expected = [bytes(store.serialize_cdr(m, msgtype)) for m, *_ in msgs]
    for (msg, strings, counts, values), want in zip(msgs, expected):
        lay = cf.layout(msgtype, strings, counts)
        assert cf.encode(lay, 1, {k: np.asarray(v)[None] for k, v in values.items()}) == want
        assert cf.parse_layout(msgtype, want) == lay
    # decoding a mix of them: every message in one group, numbers and strings as sent
    groups = cf.decode(msgtype, expected)
    assert sorted(np.concatenate([g.index for g in groups]).tolist()) == list(range(n))
    for g in groups:
        for k, rec in zip(g.index.tolist(), g.rec):
            _, strings, counts, values = msgs[k]
            assert g.layout.strings == strings and g.layout.counts == counts
            for path, v in values.items():
                np.testing.assert_array_equal(rec[path], v)
            assert cf.encode_records(g.layout, g.rec[[g.index.tolist().index(k)]]) == expected[k]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2**31 * 10**9 - 1), st.sampled_from(['upper_arm', 'forearm', '', 'é']),
                          st.lists(st.floats(allow_nan=False, width=64), min_size=6, max_size=6)),
                min_size=1, max_size=30))
def test_bulk_builders_equal_the_writer_builders(rows):
    """The bulk sample messages (``reading_messages``' encoders) are the per-message builders' bytes."""
    store = typestore()
    stamps = np.array([r[0] for r in rows], dtype=np.int64)
    frames = [r[1] for r in rows]
    v = np.array([r[2] for r in rows])
    imu = cf.encode_by_frame(wr.IMU, frames, {
        **cf.stamp_fields(stamps), 'orientation.w': 1.0, 'orientation_covariance': wr.COV_NOT_PROVIDED,
        **cf.vec3('angular_velocity', v[:, 3:]), **cf.vec3('linear_acceleration', v[:, :3])})
    for k, (s, f, x) in enumerate(rows):
        assert imu[k] == bytes(store.serialize_cdr(wr.imu_msg(s, f, x[:3], x[3:]), wr.IMU))
    names = ['a', 'bc', 'def', 'g', 'hi']
    joints = cf.joint_states(stamps, names, np.resize(v, (len(rows), 5)))
    for k, (s, _, _) in enumerate(rows):
        want = wr.joint_state_msg(s, names, np.resize(v, (len(rows), 5))[k])
        assert joints[k] == bytes(store.serialize_cdr(want, wr.JOINT_STATE))


def test_decode_takes_what_the_fast_path_cannot_through_rosbags():
    store = typestore()
    msg = wr.mag_msg(1_700_000_000_123_456_789, 'forearm', [1e-5, -2e-5, 3e-5])
    le = bytes(store.serialize_cdr(msg, wr.MAG))
    be = bytes(store.serialize_cdr(msg, wr.MAG, little_endian=False))
    assert be[:2] == b'\x00\x00' and be != le
    odd = le[:16] + b'X' + le[17:]      # a changed frame_id of the same length: its own group
    groups = cf.decode(wr.MAG, [le, be, odd, le])
    got = {k: g for g in groups for k in g.index.tolist()}
    assert got[0] is got[3] and got[0] is not got[2]
    for k in range(4):
        rec = got[k].rec[got[k].index.tolist().index(k)]
        np.testing.assert_array_equal(cf.vec3_of(rec, 'magnetic_field'), [1e-5, -2e-5, 3e-5])
        assert int(cf.stamps_of(rec)) == 1_700_000_000_123_456_789
    assert got[2].layout.strings == ('Xorearm',)
    with pytest.raises(Exception):
        cf.decode(wr.MAG, [le[:-3]])     # rosbags cannot read it either


@settings(max_examples=60, deadline=None)
@given(stamp=st.integers(0, 2**31 * 10**9 - 1), frame=TEXT,
       v=st.lists(st.floats(allow_nan=False, width=64), min_size=13, max_size=13),
       gyro=st.booleans(), pad=st.sampled_from([b'', b'\x00' * 4]))
def test_live_readers_and_writers_equal_rosbags(stamp, frame, v, gyro, pad):
    """The nodes' per-message paths: the driver's SampleOut, the orientation node's ImuIn /
    mag_in (imu/data and rpy out), the joint node's vector3_in and JointStateOut."""
    store = typestore()
    sec, nsec = divmod(stamp, 10**9)
    out = cf.SampleOut(frame)
    g = v[3:6] if gyro else None
    raw = out.imu(sec, nsec, g, v[:3])
    assert raw == bytes(store.serialize_cdr(wr.imu_msg(stamp, frame, v[:3], g), wr.IMU))
    mag = out.mag(sec, nsec, v[6:9])
    assert mag == bytes(store.serialize_cdr(wr.mag_msg(stamp, frame, v[6:9]), wr.MAG))
    imu = cf.ImuIn.of(raw + pad)    # a DDS sample may carry end padding
    assert imu.stamp_ns == stamp and imu.accel == tuple(v[:3]) and imu.gyro == (tuple(g) if gyro else None)
    m = cf.mag_in(mag)
    assert m.stamp_ns == stamp and m.vector == tuple(v[6:9])
    q = v[9:13]
    cov = [float(k) for k in range(9)]
    want = wr.imu_msg(stamp, frame, v[:3], g, orientation=q, orientation_cov=cov)
    assert imu.with_orientation(q, cov) == bytes(store.serialize_cdr(want, wr.IMU))
    rpy = imu.vector3_stamped(v[:3])
    assert rpy == bytes(store.serialize_cdr(wr.vector3_stamped_msg(stamp, frame, v[:3]), wr.VECTOR3_STAMPED))
    r = cf.vector3_in(rpy)
    assert r.stamp_ns == stamp and r.vector == tuple(v[:3])
    assert cf.imu_orientation(cf.ImuIn.of(imu.with_orientation(q, cov))) == (tuple(q), 0.0)
    names = ['a', 'bc', frame or 'x']
    js = cf.JointStateOut(names)(stamp, v[:3])
    assert js == bytes(store.serialize_cdr(wr.joint_state_msg(stamp, names, v[:3]), wr.JOINT_STATE))
    # not plain little-endian CDR (or not this type): None, the node's caller then asks rclpy
    assert cf.ImuIn.of(b'\x00\x00' + raw[2:]) is None and cf.ImuIn.of(raw[:-1]) is None
    assert cf.mag_in(raw) is None


@pytest.mark.parametrize('frame', ['upper_arm', 'sensor_7', 'ä'])
def test_prepare_makes_the_offsets_the_readers_then_use(frame):
    """A node prepares a frame_id's offsets at start (cdr_fast.prepare): the reader of the first
    message with that frame_id takes those very offsets and reads it as without them."""
    off = cf.prepare(cf.IMU, frame)
    assert off is not None and off.frame_id == frame
    raw = cf.SampleOut(frame).imu(12, 345, [0.5, -0.25, 2.0], [1.0, 2.0, -9.8])
    imu = cf.ImuIn.of(raw)
    assert imu.off is off
    assert (imu.stamp_ns, imu.accel, imu.gyro) == (12_000_000_345, (1.0, 2.0, -9.8), (0.5, -0.25, 2.0))
    cf.prepare_imu(frame, rpy=True)
    assert imu.vector3_stamped((1.0, 2.0, 3.0)) == bytes(typestore().serialize_cdr(
        wr.vector3_stamped_msg(12_000_000_345, frame, [1.0, 2.0, 3.0]), wr.VECTOR3_STAMPED))
    mag_off = cf.prepare(cf.MAG, frame)
    assert mag_off is not None and mag_off is not off
    m = cf.mag_in(cf.SampleOut(frame).mag(12, 345, [1e-5, 2e-5, -3e-5]))
    assert (m.stamp_ns, m.vector) == (12_000_000_345, (1e-5, 2e-5, -3e-5))
    v = cf.prepare(cf.VECTOR3_STAMPED, frame)
    assert v is not None and v.frame_id == frame
