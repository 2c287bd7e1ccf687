"""`wimu simulate`'s bulk path (DriverCore.feed_reads, arrays encoded at once) writes the bag
the per-packet path writes (DriverCore.feed of each wire item, the live driver's decoding):
the same files, byte for byte, for the simulator's protocols, rates, options and faults."""
from __future__ import annotations

import filecmp
from pathlib import Path

import pytest

from wimu_ros.bag.reader import BagReader
from wimu_ros.bag.simulated import REFERENCE_TOPIC, session_chunks, write_session
from wimu_ros.core.simulate import Faults

CASES = {
    'free 20 Hz, accel + mag': dict(protocol='free', duration=7.0, rate_hz=20.0),
    'elevation 50 Hz, gyro, drops': dict(protocol='elevation', duration=6.0, rate_hz=50.0, gyro=True,
                                          faults=Faults(drop_prob=0.1), seed=3),
    'cycle left, 3 sensors, heading': dict(protocol='cycle', duration=5.0, rate_hz=33.0, sensors=3, side='left',
                                           heading=0.5),
    'fast 100 Hz, garbage, bad CRC, outage': dict(protocol='free', speed='fast', duration=4.0, rate_hz=100.0,
                                                  gyro=True, seed=2,
                                                  faults=Faults(drop_prob=0.02, garbage_prob=0.05, bad_crc_prob=0.05,
                                                                outages=((1.0, 1.3, 2),),
                                                                weak_signal=((2.0, 2.5, -95.0),))),
    'the lab: field, soft tissue, straps, trunk, hand': dict(protocol='free', speed='fast', duration=3.0,
                                                             rate_hz=100.0, gyro=True, field_model='disturbed',
                                                             soft_tissue=3.0, strap='random', trunk='walking',
                                                             hand=True),
    'hinge chain, static, 1 sensor at 7 Hz': dict(protocol='static', chain='hinge', duration=9.0, rate_hz=7.0,
                                                   sensors=1, faults=Faults(drop_prob=0.3)),
}


def write(folder: Path, bulk: bool, case: dict, **options) -> dict[str, int]:
    folder.mkdir()
    case = dict(case)
    chunks = session_chunks(case.pop('protocol'), case.pop('duration'), case.pop('rate_hz'), chunk_seconds=2.0,
                            **case)
    return write_session(folder / 'x.bag', chunks, bulk=bulk, **options)


def same_folders(a: Path, b: Path) -> None:
    names = sorted(p.name for p in a.iterdir())
    assert names == sorted(p.name for p in b.iterdir())
    match, mismatch, errors = filecmp.cmpfiles(a, b, names, shallow=False)
    assert mismatch == [] and errors == [] and match == names


@pytest.mark.parametrize('name', sorted(CASES))
def test_bulk_bag_equals_per_packet_bag(tmp_path: Path, name: str) -> None:
    case = CASES[name]
    options = dict(reference_orientations=name.startswith('the lab'),
                   storage='mcap' if 'garbage' in name else 'sqlite3', raw=not name.startswith('cycle'))
    counts = write(tmp_path / 'bulk', True, case, truth_file=tmp_path / 'bulk' / 'truth.yaml', **options)
    assert counts == write(tmp_path / 'each', False, case, truth_file=tmp_path / 'each' / 'truth.yaml', **options)
    same_folders(tmp_path / 'bulk' / 'x.bag', tmp_path / 'each' / 'x.bag')
    assert (tmp_path / 'bulk' / 'truth.yaml').read_bytes() == (tmp_path / 'each' / 'truth.yaml').read_bytes()
    samples = round(case['duration'] * case['rate_hz'])
    assert counts[REFERENCE_TOPIC] == samples
    sensors = case.get('sensors', 2) + bool(case.get('trunk')) + bool(case.get('hand'))
    faults = case.get('faults')
    if faults is None:   # every packet arrives: one data_raw and mag per sample and sensor
        assert sum(v for k, v in counts.items() if k.endswith('/data_raw')) == samples * sensors
    else:
        got = sum(v for k, v in counts.items() if k.endswith('/data_raw'))
        assert 0 < got < samples * sensors
    assert ('/wimu/raw' in counts) == options['raw']
    with BagReader(tmp_path / 'bulk' / 'x.bag') as reader:   # a real bag, read back
        assert reader.message_count == sum(counts.values()) == sum(1 for _ in reader.raw_messages())


def test_payloads_encoded_at_once_are_the_interface_bytes() -> None:
    """INTERFACE.md's default WIMU payload, big-endian: >H b 3H 3h [3H]."""
    import struct

    import numpy as np

    from wimu_ros.core.simulate import encode_payload, encode_payloads

    rng = np.random.default_rng(5)
    n = 50
    numbers, rssi = rng.integers(0, 70000, n), rng.integers(-127, 128, n)
    accel, mag, gyro = rng.integers(0, 4096, (n, 3)), rng.integers(-2048, 2048, (n, 3)), rng.integers(0, 4096, (n, 3))
    want = b''.join(struct.pack('>Hb3H3h3H', numbers[k] % 65536, rssi[k], *accel[k], *mag[k], *gyro[k]) for k in range(n))
    assert encode_payloads(numbers, rssi, accel, mag, gyro) == want
    assert encode_payload(70000, -5, [1, 2, 3], [-4, 5, -6]) == struct.pack('>Hb3H3h', 70000 - 65536, -5, 1, 2, 3, -4, 5, -6)
    with pytest.raises(ValueError, match='payload mag: -40000..5 does not fit'):
        encode_payload(1, 0, [1, 2, 3], [-40000, 5, 0])


def test_raw_packet_messages_in_bulk_are_rosbags_bytes_of_each() -> None:
    """wimu_packet_messages (columns of the driver core's arrays) == rosbags' serialisation of
    wimu_packet_msg of each packet (the live driver's raw recorder), both AM types, no RSSI."""
    import numpy as np

    from wimu_ros.bag import writer as wr
    from wimu_ros.bag.typestore import WIMU_PACKET, typestore
    from wimu_ros.core.driver_core import DriverCore
    from wimu_ros.core.framing import frame_am
    from wimu_ros.core.layout import PacketDecoder
    from wimu_ros.core.settings import DriverSettings

    wimu = PacketDecoder.from_config()
    reads = [frame_am(wimu.encode(1 + k % 2, 0x80 + k % 2, k, None if k == 3 else -50 - k, [2000 + k, 2048, 1900],
                                  [5 * k, -7, 300], [1800, 1843 + k, 1850])) for k in range(8)]
    core = DriverCore(DriverSettings.for_sensors({1: 'upper_arm', 2: 'forearm'}, rate_hz=20.0), wimu)
    a = core.feed_reads(reads, [5.0 + 0.05 * k for k in range(8)])
    stamps = [wr.seconds_to_ns(t) for t in a.stamp.tolist()]
    got = wr.wimu_packet_messages(stamps, a, np.arange(len(a)))
    core = DriverCore(DriverSettings.for_sensors({1: 'upper_arm', 2: 'forearm'}, rate_hz=20.0), wimu)
    each = [r for k, data in enumerate(reads) for r in core.feed(data, 5.0 + 0.05 * k)]
    store = typestore()
    want = [bytes(store.serialize_cdr(wr.wimu_packet_msg(t, r.frame_id, r.packet, r.raw), WIMU_PACKET))
            for t, r in zip(stamps, each)]
    assert got == want and len(set(got)) == 8
    msg = store.deserialize_cdr(got[3], WIMU_PACKET)
    assert (msg.node_id, msg.am_type, msg.packet_number, msg.rssi, msg.has_gyro) == (2, 0x81, 3, -128, True)
