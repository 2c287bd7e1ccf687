"""DriverCore: bytes -> SI readings, unknown nodes, faults, stamps, health."""
from __future__ import annotations

import numpy as np
import pytest

from wimu_ros.core.driver_core import DriverCore
from wimu_ros.core.settings import DriverSettings
from wimu_ros.core.framing import encode_am, encode_frame, frame_am
from wimu_ros.core.health import OK, STALE, WARN
from wimu_ros.core.layout import PacketDecoder
from wimu_ros.core.types import AmPacket

SENSORS = {1: 'upper_arm', 2: 'forearm'}
WIMU = PacketDecoder.from_config()


def frames(node: int, numbers, am_type=0x81, rssi=-60) -> bytes:
    return b''.join(frame_am(WIMU.encode(node, am_type, n, rssi, [2048 + 101, 2048, 2048 - 202],
                                         [580, -1160, 290], [1843 + 273, 1843, 1843]))
                    for n in numbers)


def test_readings_are_si_with_names_and_raw_packet():
    logs = []
    core = DriverCore(DriverSettings.for_sensors(SENSORS, rate_hz=20.0), WIMU, log=lambda lv, m: logs.append((lv, m)))
    (r,) = core.feed(frames(2, [7]), rx_time=100.0)
    assert (r.node_id, r.sensor, r.frame_id, r.packet_number, r.rssi, r.stamp) == (
        2, 'forearm', 'forearm', 7, -60, 100.0)
    # chip axes -> sensor axes: accel R = diag(-1, -1, 1)
    np.testing.assert_allclose(r.accel, [-1.0, 0.0, -2.0])
    np.testing.assert_allclose(r.mag, np.array([1.0, -2.0, -0.5]) * 1e-4)   # tesla
    np.testing.assert_allclose(r.gyro, [0.0, -np.deg2rad(100.0), 0.0])
    assert r.packet.src == 2 and r.raw.accel.tolist() == [2149, 2048, 1846]
    assert logs == []


def test_unknown_node_published_or_dropped_and_reported_once():
    logs = []
    core = DriverCore(DriverSettings.for_sensors(SENSORS, rate_hz=20.0), WIMU, log=lambda lv, m: logs.append((lv, m)))
    # published once it has sent 5 consistent packets (numbers 1..8 apart); the first 4 are held back
    out = core.feed(frames(9, [0, 1, 3, 4, 5, 6, 7]), 1.0)
    assert [(r.sensor, r.packet_number) for r in out] == [('sensor_9', n) for n in (5, 6, 7)]
    assert logs == [('warn', 'unknown node id 9 (not in sensors): publishing it as sensor_9 '
                             '(after 5 consistent packets)')]
    assert [s.name for s in core.diagnostics(1.0)][-1] == 'wimu_driver: sensor_9'
    assert core.link_counts() == {'unconfirmed_node': 4}
    logs.clear()
    core = DriverCore(DriverSettings.for_sensors(SENSORS, rate_hz=20.0, unknown_sensors='drop'), WIMU,
                      log=lambda lv, m: logs.append((lv, m)))
    assert core.feed(frames(9, range(3)) + frames(1, [0]), 1.0)[0].sensor == 'upper_arm'
    assert len(logs) == 1 and 'dropping' in logs[0][1]
    assert core.link_counts() == {'unknown_node': 3}


def test_faults_counted_and_only_their_frame_lost():
    good = [frames(1, [i]) for i in range(6)]
    wrong_dispatch = encode_frame(b'\x01' + encode_am(WIMU.encode(1, 0x80, 50, -60, [0, 0, 0], [0, 0, 0]))[1:])
    wrong_type = frame_am(AmPacket(0, 1, 15, 0x22, 0x33, bytes(15)))
    pkt = WIMU.encode(1, 0x80, 52, -60, [0, 0, 0], [0, 0, 0])
    lying = encode_frame(encode_am(pkt)[:5] + b'\x30' + encode_am(pkt)[6:])
    short_payload = frame_am(AmPacket(0, 1, 10, 0x22, 0x80, bytes(10)))
    bad_crc = bytearray(frames(1, [53]))
    bad_crc[5] ^= 0xFF
    stream = (b'junk' + good[0] + wrong_dispatch + good[1] + wrong_type + good[2] + lying +
              good[3] + short_payload + good[4] + bytes(bad_crc) + good[5])
    logs = []
    core = DriverCore(DriverSettings.for_sensors(SENSORS, rate_hz=20.0), WIMU, log=lambda lv, m: logs.append((lv, m)))
    out = [r for i in range(0, len(stream), 5) for r in core.feed(stream[i:i + 5], 1.0)]
    assert [r.packet_number for r in out] == list(range(6))
    assert core.link_counts() == {'garbage_bytes': 4, 'bad_dispatch': 1, 'bad_length': 1,
                                  'bad_crc': 1}
    h = core.health[1]
    assert h.rejected == {'unknown_am_type': 1, 'bad_payload_length': 1}
    assert h.packets == 6 and h.lost == 0
    assert sum(1 for lv, _ in logs if lv == 'warn') == 6
    assert any('dispatch byte at offset 0 is 0x01' in m for _, m in logs)


def test_receive_stamps_for_multi_sample_packets():
    d = PacketDecoder.from_config('shimmer_simple_accel_gyro')
    rows = np.full((7, 3), 2048.0)
    data = frame_am(d.encode(1, 0x7F, 10, None, rows, None, rows))
    core = DriverCore(DriverSettings.for_sensors(SENSORS, rate_hz=20.0), d)
    out = core.feed(data, 50.0)
    assert [r.sample_index for r in out] == list(range(7))
    assert [r.stamp for r in out] == pytest.approx([50.0 - (6 - k) * 0.05 for k in range(7)])
    assert core.health[1].samples == 7 and core.health[1].packets == 1


def test_receive_stamps_of_a_burst_stay_apart_per_sensor():
    """Frames held up by a stall and read together: each sensor's samples one period apart
    ending at the read (as the samples of one packet), so each gets its period as dt, and
    strictly increasing (1 us apart at least) after the sensor's last stamp, so imu and mag
    of one sample still pair by stamp; the clock set far back starts them again."""
    from wimu_ros.core.pairing import DtRule
    core = DriverCore(DriverSettings.for_sensors(SENSORS, rate_hz=20.0), WIMU)
    burst = core.feed(frames(1, [1, 2, 3]) + frames(2, [1, 2]), 7.0)
    by = {name: [r.stamp for r in burst if r.sensor == name] for name in ('upper_arm', 'forearm')}
    assert by['upper_arm'] == pytest.approx([6.9, 6.95, 7.0], abs=1e-9)
    assert by['forearm'] == pytest.approx([6.95, 7.0], abs=1e-9)
    assert [r.stamp for r in core.feed(frames(1, [4]), 7.05)] == [7.05]
    # a stall of 0.2 s, then its 4 samples read together: dt one period each (1 us apart they
    # gave the first one the stall's 0.2 s and the others 1 us: the gyro turned by the first
    # sample's rate over the whole stall)
    dt = DtRule(20.0)
    stalled = [r.stamp for r in core.feed(frames(1, [5, 6, 7, 8]), 7.25)]
    assert stalled == pytest.approx([7.1, 7.15, 7.2, 7.25], abs=1e-9)
    assert [dt(s) for s in [7.05] + stalled][1:] == pytest.approx([0.05] * 4, abs=1e-9)
    # read too soon after the last stamp to go back a period each: kept after it
    assert [r.stamp for r in core.feed(frames(1, [9, 10, 11]), 7.27)] == pytest.approx(
        [7.250001, 7.250002, 7.27], abs=1e-9)
    core = DriverCore(DriverSettings.for_sensors(SENSORS, rate_hz=20.0), WIMU)
    assert [r.stamp for r in core.feed(frames(1, [4]), 7.05)] == [7.05]
    assert [r.stamp for r in core.feed(frames(1, [5]), 7.0)] == pytest.approx([7.050001])  # a little back
    assert [r.stamp for r in core.feed(frames(1, [6]), 3.0)] == [3.0]  # far back: started again


def test_a_read_of_two_sensors_with_a_gap_is_stamped_once_per_sensor():
    """One read holding two sensors' packets interleaved and a packet-number gap: each
    sensor's samples are stamped once, together (core.pairing.receive_stamps), a period
    apart ending at the read, with room for the packets lost inside the read; the other
    sensor's packets between them change nothing; each packet stamped on its own and then
    re-stamped as part of the burst (two rules) gave the gap's time to the wrong sample."""
    from wimu_ros.core.pairing import DtRule
    core = DriverCore(DriverSettings.for_sensors(SENSORS, rate_hz=20.0), WIMU)
    assert [r.stamp for r in core.feed(frames(1, [1]) + frames(2, [1]), 6.0)] == [6.0, 6.0]
    read = (frames(1, [2]) + frames(2, [2]) + frames(1, [3]) + frames(2, [3, 4]) + frames(1, [6])
            + frames(2, [5]))
    out = core.feed(read, 7.0)
    assert [(r.sensor, r.packet_number) for r in out] == [
        ('upper_arm', 2), ('forearm', 2), ('upper_arm', 3), ('forearm', 3), ('forearm', 4),
        ('upper_arm', 6), ('forearm', 5)]   # read order kept
    by = {name: [r.stamp for r in out if r.sensor == name] for name in ('upper_arm', 'forearm')}
    # upper_arm: 2, 3, (4, 5 lost), 6 -> 6 at 7.0, 3 three periods before it
    assert by['upper_arm'] == pytest.approx([6.8, 6.85, 7.0], abs=1e-9)
    assert by['forearm'] == pytest.approx([6.85, 6.9, 6.95, 7.0], abs=1e-9)
    assert core.health[1].lost == 2 and core.health[2].lost == 0
    dt = DtRule(20.0)
    assert [dt(t) for t in [6.0] + by['upper_arm']][1:] == pytest.approx([0.8, 0.05, 0.15], abs=1e-9)
    # each sensor alone gives the same stamps: the grouping is per sensor
    alone = DriverCore(DriverSettings.for_sensors(SENSORS, rate_hz=20.0), WIMU)
    alone.feed(frames(1, [1]), 6.0)
    assert [r.stamp for r in alone.feed(frames(1, [2, 3, 6]), 7.0)] == by['upper_arm']
    # no room for the gap after the last stamp (7.0): a period apart, as without it
    assert [r.stamp for r in core.feed(frames(1, [7, 10]), 7.08)] == pytest.approx([7.03, 7.08], abs=1e-9)
    # one packet of several samples is stamped by the same rule as several packets of one:
    # read too soon after the last stamp, each kept 1 us after the one before, ending at the read
    d = PacketDecoder.from_config('shimmer_simple_accel_gyro')
    rows = np.full((7, 3), 2048.0)
    multi = DriverCore(DriverSettings.for_sensors(SENSORS, rate_hz=20.0), d)
    one = [r.stamp for r in multi.feed(frame_am(d.encode(1, 0x7F, 10, None, rows, None, rows)), 7.0)]
    assert one == pytest.approx(7.0 - 0.05 * np.arange(6, -1, -1), abs=1e-9)
    soon = [r.stamp for r in multi.feed(frame_am(d.encode(1, 0x7F, 11, None, rows, None, rows)), 7.06)]
    assert soon == pytest.approx([7.000001, 7.000002, 7.000003, 7.000004, 7.000005, 7.01, 7.06], abs=1e-9)
    # two such packets with one lost between them, read after a stall: 14 samples and room
    # for the lost packet's 7 (20 periods from the first to the read)
    burst = multi.feed(b''.join(frame_am(d.encode(1, 0x7F, n, None, rows, None, rows)) for n in (12, 14)), 9.0)
    assert [r.stamp for r in burst] == pytest.approx(
        np.r_[8.0 + 0.05 * np.arange(7), 8.7 + 0.05 * np.arange(7)], abs=1e-9)
    assert [r.sample_index for r in burst] == list(range(7)) * 2


def test_serial_forwarder_reads_are_stamped_as_serial_reads():
    """Packets a SerialForwarder connection gives in one read (feed_packets) are stamped as
    the same frames read from a serial port (feed): a burst a period apart, not 1 us."""
    numbers = {1: [1, 2, 3, 5], 2: [1, 2]}
    packets = [frame_am(WIMU.encode(node, 0x81, n, -60, [2048] * 3, [0] * 3, [1843] * 3))
               for node in (1, 2) for n in numbers[node]]
    serial = DriverCore(DriverSettings.for_sensors(SENSORS, rate_hz=20.0), WIMU)
    sf = DriverCore(DriverSettings.for_sensors(SENSORS, rate_hz=20.0), WIMU)
    from wimu_ros.core.framing import Deframer
    bodies = [f.packet for f in Deframer().feed(b''.join(packets))]
    a = [(r.sensor, r.packet_number, r.stamp) for r in serial.feed(b''.join(packets), 3.0)]
    b = [(r.sensor, r.packet_number, r.stamp) for r in sf.feed_packets(bodies, 3.0)]
    assert a == b
    assert [t for name, _, t in a if name == 'upper_arm'] == pytest.approx([2.8, 2.85, 2.9, 3.0])
    assert sf.packets_in == 6 and sf.health[1].lost == 1


def test_clock_set_back_one_rule_for_driver_stamps_and_dt():
    """At 10 Hz a 0.7 s set-back of the host clock: the driver starts its receive stamps
    again and DtRule starts its clock again too (one rule), so the gyro is not frozen
    (dt = 0 or 1 us) for the ~7 samples until the clock catches up."""
    from wimu_ros.core.pairing import CLOCK_SET_BACK, DtRule, set_back
    core, dt = DriverCore(DriverSettings.for_sensors(SENSORS, rate_hz=10.0), WIMU), DtRule(10.0)
    rx = [10.0 + 0.1 * k for k in range(5)] + [10.4 - 0.7 + 0.1 * k for k in range(1, 10)]
    stamps = [core.feed(frames(1, [k + 1]), t)[0].stamp for k, t in enumerate(rx)]
    assert stamps == pytest.approx(rx, abs=1e-12)  # restarted at the set-back, not held at last + 1 us
    dts = [dt(s) for s in stamps]
    assert dts[5] == pytest.approx(0.1)            # set back: nominal, the clock starts again
    assert dts[1:] == pytest.approx([0.1] * 13)   # never 0: the gyro is integrated throughout
    assert set_back(stamps[5], stamps[4]) and CLOCK_SET_BACK == 0.5
    # a step back within the rule is held by both: 1 us later stamps, dt 0 then the true step
    core2, dt2 = DriverCore(DriverSettings.for_sensors(SENSORS, rate_hz=10.0), WIMU), DtRule(10.0)
    s2 = [core2.feed(frames(1, [k + 1]), t)[0].stamp for k, t in enumerate([10.0, 10.1, 9.7, 10.3])]
    assert s2 == pytest.approx([10.0, 10.1, 10.100001, 10.3], abs=1e-9)
    assert [dt2(s) for s in s2] == pytest.approx([0.1, 0.1, 0.000001, 0.199999], abs=1e-9)


def test_packet_stamps_monotonic_no_jitter_reanchor_after_gap():
    core = DriverCore(DriverSettings.for_sensors(SENSORS, rate_hz=20.0, stamp_source='packet'), WIMU)
    rng = np.random.default_rng(1)
    numbers = list(range(65530, 65536)) + list(range(0, 4)) + list(range(10, 14))
    stamps = []
    for i, n in enumerate(numbers):
        jitter = rng.uniform(0, 0.03)
        t = 10.0 + (i if n >= 65530 or n < 4 else i + 6) * 0.05 + jitter
        stamps += [r.stamp for r in core.feed(frames(1, [n]), t)]
    first = stamps[0]
    # wrap-around keeps the exact 50 ms spacing
    assert stamps[:10] == pytest.approx([first + k * 0.05 for k in range(10)])
    assert all(b > a for a, b in zip(stamps, stamps[1:]))
    assert stamps[11] - stamps[10] == pytest.approx(0.05)
    assert core.health[1].lost == 6
    assert core._clocks[1].anchors == 2


def test_health_levels_and_summary():
    core = DriverCore(DriverSettings.for_sensors(SENSORS, rate_hz=20.0, rssi_warn_dbm=-80, stale_timeout=1.0), WIMU)
    for i in range(120):                # 6 s at 20 Hz, every 4th packet lost, weak signal
        if i % 4:
            core.feed(frames(1, [i], rssi=-90 + i % 3), 10.0 + i * 0.05)
    st = {s.name: s for s in core.diagnostics(10.0 + 119 * 0.05)}
    up = st['wimu_driver: upper_arm']
    assert up.level == WARN
    assert 'rate 15.0 Hz below expected 20.0 Hz' in up.message
    assert 'RSSI' in up.message and 'lost' in up.message
    vals = dict(up.values)
    assert vals['packets received'] == '90' and vals['packets lost'] == '29'
    assert vals['rssi min (dBm)'] == '-90' and vals['rssi last (dBm)'] == '-88'
    assert st['wimu_driver: forearm'].level == STALE
    assert core.diagnostics(30.0)[0].level == STALE
    assert 'upper_arm (node 1): 90 packets' in core.summary()
    core2 = DriverCore(DriverSettings.for_sensors(SENSORS, rate_hz=20.0), WIMU)
    for i in range(10):
        core2.feed(frames(1, [i]), i * 0.05)
    assert core2.diagnostics(0.5)[0].level == OK
    assert core2.diagnostics(0.5, link_up=False)[0].level == 2
