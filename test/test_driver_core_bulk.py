"""DriverCore.feed_reads (many reads at once, as arrays) against feed of each read: the same
readings (every value, bit for bit), the same health, counts and stamps left behind."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from wimu_ros.core.calibration import EllipsoidCalibration, FieldFit, shimmer_default
from wimu_ros.core.driver_core import DriverCore, ReadingArrays
from wimu_ros.core.framing import PROTO_ACK, encode_frame, frame_am
from wimu_ros.core.health import SensorHealth
from wimu_ros.core.layout import PacketDecoder
from wimu_ros.core.protocols import packet_protocol
from wimu_ros.core.settings import DriverSettings
from wimu_ros.core.types import AmPacket

SENSORS = {1: 'upper_arm', 2: 'forearm'}
WIMU = PacketDecoder.from_config()


def frame(node: int, number: int, am_type: int = 0x81, rssi: int | None = -60, k: int = 0) -> bytes:
    return frame_am(WIMU.encode(node, am_type, number, rssi, [2048 + 101 + k, 2048 - 3 * k, 1846],
                                [580 - k, -1160, 290 + 2 * k], [1843 + 273, 1843 + k, 1843 - k]))


def make_core(**values) -> DriverCore:
    logs: list = []
    protocol, calibrations = values.pop('protocol', WIMU), values.pop('calibrations', None)
    core = DriverCore(DriverSettings.for_sensors(SENSORS, rate_hz=20.0, **values), protocol,
                      calibrations=calibrations, log=lambda lv, m: logs.append((lv, m)))
    core.logs = logs
    return core


def state(core: DriverCore) -> tuple:
    """What a core keeps between reads: health of every sensor, counts, last stamps; its log
    lines but the debug ones (bytes before the first flag cut over reads: one per read)."""
    health = {nid: (h.packets, h.samples, h.lost, h.duplicates, h.restarts, dict(h.rejected), h.rssi_last,
                    h.rssi_min, h.rssi_mean, h.first_rx, h.last_rx, list(h._recent))
              for nid, h in core.health.items()}
    return (health, core.link_counts(), dict(core._last_rx), dict(core.sensors), core.summary(),
            sorted(m for m in core.logs if m[0] != 'debug'), sorted(core.unknown_nodes))


def check_same(reads: list[bytes], times: list[float], **values) -> ReadingArrays:
    """feed_reads on one core, feed of each read on another: equal readings and state."""
    one, bulk = make_core(**dict(values)), make_core(**dict(values))
    readings, index = [], []
    for i, (data, t) in enumerate(zip(reads, times)):
        got = one.feed(data, t)
        readings += got
        index += [i] * len(got)
    a = bulk.feed_reads(reads, times)
    ref = ReadingArrays.of(readings, index)
    assert len(a) == len(readings)
    for name in ReadingArrays.__dataclass_fields__:
        x, y = getattr(a, name), getattr(ref, name)
        if name == 'packets':
            assert x == y
        elif isinstance(x, list):
            assert x == y, name
        else:
            assert x.dtype == y.dtype and np.array_equal(x, y), name   # bit for bit (no NaN here)
    assert state(bulk) == state(one)
    return a


def test_simulator_like_reads_equal_feed_and_give_si_values():
    reads = [frame(1 + k % 2, k // 2, k=k) for k in range(40)]
    times = [100.0 + 0.025 * k for k in range(40)]
    a = check_same(reads, times)
    assert a.sensor[:2] == ['upper_arm', 'forearm'] and a.read.tolist() == list(range(40))
    np.testing.assert_allclose(a.accel[0], [-1.0, 0.0, -2.0])        # (2149 - 2048) / 101 on -x
    np.testing.assert_allclose(a.gyro[0], [0.0, -np.deg2rad(100.0), 0.0])
    assert a.stamp.tolist() == times and a.has_rssi.all() and a.rssi[0] == -60


def test_reads_that_are_not_one_packet_go_through_feed_at_their_place():
    """Unknown node ids (held back, then published), ack frames, several frames in one read,
    frames split over reads, undecodable packets, garbage, bad CRC, unknown RSSI, both AM
    types, a clock set back, a read too soon after the last one."""
    good = [frame(1, n, 0x80 if n % 3 else 0x81, None if n == 4 else -60, k=n) for n in range(12)]
    unknown = [frame(9, n) for n in range(7)]
    ack = encode_frame(b'', PROTO_ACK, 3)
    short = frame_am(AmPacket(0, 2, 10, 0x22, 0x80, bytes(10)))
    wrong_type = frame_am(AmPacket(0, 1, 15, 0x22, 0x33, bytes(15)))
    bad_crc = bytearray(frame(2, 40))
    bad_crc[6] ^= 0xFF
    reads = [b'junk' + good[0], good[1], unknown[0], unknown[1] + unknown[2], good[2][:5], good[2][5:],
             ack, unknown[3], frame(2, 1), short, unknown[4], good[3] + frame(2, 2), unknown[5], wrong_type,
             bytes(bad_crc), good[4], b'\x01\x02', good[5], frame(2, 3), good[6], unknown[6], good[7], good[8],
             frame(2, 4), good[9], good[10], good[11]]
    times = [10.0 + 0.05 * k for k in range(len(reads))]
    times[17:] = [t - 2.0 for t in times[17:]]   # the host clock set back 2 s
    times[19] = times[18]                        # two reads at one time
    a = check_same(reads, times)
    assert 'sensor_9' in a.sensor and a.sensor.count('sensor_9') == 3
    a = check_same(reads, times, unknown_sensors='drop')
    assert 'sensor_9' not in a.sensor


def test_multi_sample_layout_packet_clock_and_own_calibration_equal_feed():
    proto = packet_protocol('simple_accel_gyro')
    lay = proto.decoder.layouts[0x7F]
    seven = [frame_am(proto.decoder.encode(1, 0x7F, n, None, np.full((7, 3), 2000.0 + n),
                                           None, np.full((7, 3), 1800.0))) for n in range(4)]
    assert lay.samples == 7
    check_same(seven, [1.0, 1.35, 1.7, 2.05], protocol=proto.decoder)
    reads = [frame(1 + k % 2, k // 2 + (5 if k > 20 else 0), k=k) for k in range(40)]
    times = [100.0 + 0.025 * k for k in range(40)]
    check_same(reads, times, stamp_source='packet')
    fit = FieldFit(offset=np.array([2040.0, 2050.0, 2047.0]),
                       matrix=np.array([[0.0101, 0.0002, -0.0003], [0.0001, 0.0099, 0.0002], [-0.0002, 0.0, 0.0102]]),
                       residual=0.01, coverage=1.0, samples=100)
    own = EllipsoidCalibration(node_id=1, accel=fit, mag=fit)
    a = check_same(reads, times, calibrations={1: own, 2: shimmer_default('6g')})
    np.testing.assert_allclose(a.accel[0], (np.array([2149.0, 2048.0, 1846.0]) - fit.offset) @ fit.matrix.T)


@settings(max_examples=40, deadline=None)
@given(st.data())
def test_any_split_of_a_stream_into_reads_equals_feed(data):
    """A simulator-like stream with faults cut into reads anywhere."""
    parts = []
    for k in range(data.draw(st.integers(1, 30))):
        kind = data.draw(st.sampled_from(['frame', 'frame', 'frame', 'lost', 'garbage', 'unknown', 'dup']))
        if kind == 'frame':
            parts.append(frame(1 + k % 2, k, 0x80 + k % 2, k=k))
        elif kind == 'unknown':
            parts.append(frame(7, k))
        elif kind == 'dup':
            parts.append(frame(1, k - 1) if k else frame(1, 0))
        elif kind == 'garbage':
            parts.append(bytes(data.draw(st.lists(st.integers(0, 255), min_size=1, max_size=8))))
    stream = b''.join(parts)
    cuts = sorted(set(data.draw(st.lists(st.integers(0, len(stream)), max_size=12))))
    reads = [stream[i:j] for i, j in zip([0] + cuts, cuts + [len(stream)])]
    steps = data.draw(st.lists(st.sampled_from([0.0, 0.05, 1e-7, -0.2, -1.0]), min_size=len(reads),
                               max_size=len(reads)))
    times = list(50.0 + np.cumsum(steps))
    check_same(reads, times)


def test_feed_reads_refuses_reads_without_times():
    with pytest.raises(ValueError, match='2 reads but 1 receive times'):
        make_core().feed_reads([b'', b''], [1.0])


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([1, 1, 1, 2, 5, 0, 40000, 65535]), st.sampled_from([-60, -90, None]),
                          st.sampled_from([0.05, 0.05, 0.0, 3.0, -0.3])), max_size=40),
       st.integers(0, 65535), st.integers(0, 3))
def test_health_packet_batch_equals_packet_by_packet(steps, start, split):
    """Lost, duplicate, restart and wrapping numbers, unknown RSSI, times that stand or go back."""
    numbers, rssi, times = [], [], []
    n, t = start, 10.0
    for step, level, dt in steps:
        n, t = (n + step) % 65536, t + dt
        numbers.append(n)
        rssi.append(level)
        times.append(t)
    one, bulk = (SensorHealth('s', 1, 20.0, window=1.0) for _ in range(2))
    for number, level, rx in zip(numbers, rssi, times):
        one.packet(number, level, rx)
    cut = len(numbers) * split // 3
    bulk.packet_batch(numbers[:cut], rssi[:cut], times[:cut])
    bulk.packet_batch(numbers[cut:], rssi[cut:], times[cut:])
    assert vars(bulk) == vars(one)
    assert bulk.summary() == one.summary()
