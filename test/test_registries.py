"""Registries (core.registry): a protocol, a method and the storages are looked up by name, and
the choices of the CLI and the node parameters come from them."""
from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np
import pytest

from wimu_ros.bag.storages import STORAGES
from wimu_ros.core import arm, protocols
from wimu_ros.core.driver_core import DriverCore
from wimu_ros.core.settings import DriverSettings
from wimu_ros.core.orientation import ORIENTATION_METHODS, EcompassMethod, Method, make_method
from wimu_ros.core.types import PacketError, RawSample
from wimu_ros.links.registry import SOURCES, protocol_for

from conftest import REPO

FREE = REPO / 'bags' / 'free_10s.bag'


# ---------------------------------------------------------------- a toy protocol, all its own
@dataclass
class ToyFrame:
    offset: int
    body: bytes


class ToyDeframer:
    """Lines ``<body>;<sum of the body's bytes mod 256, 2 hex digits>\\n``; ``?`` alone is a
    control line. A line whose sum is wrong is rejected (``bad_sum``)."""

    def __init__(self, on_reject):
        self.on_reject, self.buf, self.pos = on_reject, b'', 0
        self.stats = {'bad_sum': 0}
        self.frames_ok = 0

    def feed(self, data: bytes) -> list[ToyFrame]:
        self.buf += data
        out = []
        while b'\n' in self.buf:
            line, self.buf = self.buf.split(b'\n', 1)
            offset, self.pos = self.pos, self.pos + len(line) + 1
            body, _, check = line.rpartition(b';')
            if line == b'?':
                out.append(ToyFrame(offset, b''))
            elif check == b'%02x' % (sum(body) % 256):
                self.frames_ok += 1
                out.append(ToyFrame(offset, body))
            else:
                self.stats['bad_sum'] += 1
                self.on_reject(offset, 'bad_sum')
        return out


class ToyError(PacketError):
    def __init__(self, message: str, reason: str):
        super().__init__(message)
        self.reason = reason


class ToyProtocol:
    """Packet ``ID,NUMBER,ax,ay,az,gx,gy,gz`` (ASCII integers); two samples when it has 14 values."""

    def deframer(self, on_reject):
        return ToyDeframer(on_reject)

    def frame_packet(self, frame: ToyFrame) -> bytes | None:
        return frame.body or None

    def parse(self, packet: bytes) -> list[int]:
        try:
            return [int(v) for v in packet.split(b',')]
        except ValueError:
            raise ToyError(f'not integers: {packet!r}', 'not_integers') from None

    def sensor_id(self, record: list[int]) -> int:
        return record[0]

    def decode(self, record: list[int]) -> list[RawSample]:
        values = record[2:]
        if len(values) not in (6, 12):
            raise ToyError(f'{len(values)} values', 'bad_length')
        rows = np.reshape(np.array(values, float), (-1, 6))
        return [RawSample(record[0], record[1], None, accel=r[:3], mag=None, gyro=r[3:], am_type=0,
                          sample_index=k, samples_per_packet=len(rows)) for k, r in enumerate(rows)]


class Scale:
    """A calibration: counts / 100 (accel m/s^2, gyro rad/s)."""

    accel_si = gyro_si = mag_si = staticmethod(lambda counts: np.asarray(counts) / 100.0)


def toy_line(body: str) -> bytes:
    b = body.encode()
    return b + b';%02x\n' % (sum(b) % 256)


@pytest.fixture
def toy():
    entry = protocols.PROTOCOLS.register(protocols.Protocol(
        'toy', 'ASCII lines with a byte sum (a test)', protocols.PACKETS, lambda layout=None: ToyProtocol()))
    yield entry
    del protocols.PROTOCOLS['toy']


def test_a_toy_protocol_flows_through_driver_core(toy):
    """Its own framing and packets: samples out, stamped, calibrated, with health, and a bad
    frame drops only that frame."""
    logs = []
    core = DriverCore(DriverSettings.for_sensors({7: 'wrist'}, rate_hz=10.0), toy.make(), calibrations={7: Scale()},
                      log=lambda level, msg: logs.append((level, msg)))
    first = toy_line('7,100,0,0,981,1,2,3') + b'?'
    rest = (b'\n' + toy_line('7,101,0,0,981,4,5,6,100,0,981,7,8,9')
            + b'7,102,0,0,981,0,0,0;00\n' + toy_line('7,x') + toy_line('7,104,0,0,981,0,0,1'))
    readings = core.feed(first, 1.0) + core.feed(rest, 2.0)
    assert [(r.sensor, r.packet_number, r.sample_index) for r in readings] == [
        ('wrist', 100, 0), ('wrist', 101, 0), ('wrist', 101, 1), ('wrist', 104, 0)]
    np.testing.assert_array_equal(readings[2].accel, [1.0, 0.0, 9.81])
    np.testing.assert_array_equal(readings[2].gyro, [0.07, 0.08, 0.09])
    assert readings[0].mag is None and readings[0].frame_id == 'wrist' and readings[0].node_id == 7
    # receive stamps (core.pairing.receive_stamps): the samples of the packets one read gives
    # a period apart ending at the read, with room for the two packets lost inside the read
    # (102, 103: one sample each, as 104): 104 at 2.0, 101's two at 1.6 and 1.7
    assert [r.stamp for r in readings] == pytest.approx([1.0, 1.6, 1.7, 2.0])
    health = core.health[7]
    assert (health.packets, health.samples, health.lost) == (3, 4, 2)   # 102 (bad sum) and 103 lost
    assert core.link_counts() == {'bad_sum': 1, 'not_integers': 1, 'ack_frames': 1}
    assert any('bad_sum' in m and 'byte' in m for _, m in logs)


def test_a_toy_protocol_is_a_driver_choice(toy):
    from wimu_ros.nodes import driver

    param = next(p for p in driver.PARAMS if p.name == 'protocol')
    assert param.validate('toy') == 'toy' and 'toy' in param.allowed_choices
    assert protocol_for(SOURCES['serial'], 'toy') is toy
    assert protocol_for(SOURCES['sf'], 'auto').name == 'wimu'
    with pytest.raises(ValueError, match="'toy' does not fit source 'shimmer3'; allowed: auto, shimmer3"):
        protocol_for(SOURCES['shimmer3'], 'toy')
    del protocols.PROTOCOLS['toy']
    with pytest.raises(ValueError, match="'toy' is not allowed; allowed values: auto, wimu, simple_accel_gyro, "
                                         'shimmer3$'):
        param.validate('toy')
    protocols.PROTOCOLS.register(toy)


def test_registered_protocols():
    assert tuple(protocols.PROTOCOLS) == ('wimu', 'simple_accel_gyro', 'shimmer3')
    simple = protocols.PROTOCOLS['simple_accel_gyro'].make()
    assert sorted(simple.decoder.layouts) == [0x7F] and simple.decoder.layouts[0x7F].samples == 7
    assert sorted(protocols.PROTOCOLS['wimu'].make().decoder.layouts) == [0x80, 0x81]
    with pytest.raises(ValueError, match='a packets protocol needs make'):
        protocols.PROTOCOLS.register(protocols.Protocol('x', '', protocols.PACKETS))
    with pytest.raises(ValueError, match="unknown packet protocol 'nope'; allowed: wimu, "):
        protocols.PROTOCOLS.entry('nope')


def test_driver_core_takes_the_settings_protocol(toy):
    """Without a protocol object DriverCore builds the settings' one (auto: wimu)."""
    simple = protocols.PROTOCOLS['simple_accel_gyro'].make()
    pkt = simple.decoder.encode(1, 0x7F, 9, None, accel=np.full((7, 3), 2048), gyro=np.full((7, 3), 1843))
    for name, layouts in (('auto', [0x80, 0x81]), ('wimu', [0x80, 0x81]), ('simple_accel_gyro', [0x7F])):
        core = DriverCore(DriverSettings.for_sensors({1: 'upper_arm'}, protocol=name))
        assert sorted(core.protocol.decoder.layouts) == layouts
        assert len(core.feed_record(pkt, 1.0)) == (7 if name == 'simple_accel_gyro' else 0)
    assert isinstance(DriverCore(DriverSettings.for_sensors({7: 'wrist'}, protocol='toy')).protocol, ToyProtocol)
    with pytest.raises(ValueError, match="protocol 'shimmer3' has a core of its own"):
        DriverCore(DriverSettings.for_sensors({1: 'upper_arm'}, protocol='shimmer3'))


# ---------------------------------------------------------------- orientation methods
@pytest.fixture
def still():
    entry = ORIENTATION_METHODS.register(Method(
        'still', 'ecompass on 1-sample means (a test)', lambda h, inclination, **kw: EcompassMethod(1)))
    yield entry
    del ORIENTATION_METHODS['still']


def _command(register):
    parser = argparse.ArgumentParser(prog='wimu')
    register(parser.add_subparsers(), 'x', 'x')
    return parser, parser._subparsers._group_actions[0].choices['x']


def _flag(register, flag):
    return next(a for a in _command(register)[1]._actions if flag in a.option_strings)


def test_a_registered_method_is_a_choice_everywhere(still, capsys):
    from wimu_ros.commands import demo, process, soak
    from wimu_ros.nodes import joint_angles, orientation

    for module in (process, demo, soak):
        parser, sub = _command(module.register)
        args = ['x', 'in', 'out'] if module is process else ['x']
        assert parser.parse_args(args + ['--method', 'still']).method == 'still'
        with pytest.raises(SystemExit):
            parser.parse_args(args + ['--method', 'stil'])
        assert 'still' in capsys.readouterr().err
        assert '{paper,ecompass,fused,still}' in sub.format_help()
    assert 'still: ecompass on 1-sample means' in _flag(demo.register, '--method').help
    for params in (orientation.PARAMS, joint_angles.PARAMS):
        assert next(p for p in params if p.name == 'method').validate('still') == 'still'
    assert isinstance(make_method('still'), EcompassMethod)
    assert arm.resolve_definition('auto', 'still') == 'exact'
    ORIENTATION_METHODS.register(Method('still', 'the paper (a test)', still.make, definition='paper'))
    assert arm.resolve_definition('auto', 'still') == 'paper'


def test_a_registered_method_runs_in_wimu_process(still, tmp_path):
    """`wimu process --method still` over a bag: the method's orientations (1-sample ecompass
    here, which the 5-sample default ecompass differs from)."""
    from wimu_ros.bag.processor import ProcessOptions, process
    from wimu_ros.bag.reader import BagReader

    process(FREE, tmp_path / 'still.bag', ProcessOptions(method='still'))
    process(FREE, tmp_path / 'one.bag', ProcessOptions(method='ecompass', history_size=1))
    process(FREE, tmp_path / 'five.bag', ProcessOptions(method='ecompass'))

    def quats(path):
        with BagReader(path) as bag:
            return np.array([[m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w]
                             for _, _, _, m in bag.messages(['/wimu/forearm/imu/data'])])
    still_q, one, five = quats(tmp_path / 'still.bag'), quats(tmp_path / 'one.bag'), quats(tmp_path / 'five.bag')
    assert len(still_q) == 200
    np.testing.assert_array_equal(still_q, one)
    assert np.abs(still_q - five).max() > 1e-3


def test_unknown_method_names_the_allowed_ones():
    with pytest.raises(ValueError, match="unknown orientation method 'nope'; allowed: paper, ecompass, fused"):
        make_method('nope')


# ---------------------------------------------------------------- bag storages
def test_storage_choices_come_from_the_registry():
    from wimu_ros.commands import process, record, simulate

    assert tuple(STORAGES) == ('sqlite3', 'mcap')
    for module in (record, simulate, process):
        parser, sub = _command(module.register)
        args = ['x', 'in', 'out'] if module is process else ['x', 'out']
        assert parser.parse_args(args).storage == 'sqlite3'
        assert parser.parse_args(args + ['--storage', 'mcap']).storage == 'mcap'
        assert '{sqlite3,mcap}' in sub.format_help()
    assert 'mcap: rosbag2 MCAP file (.mcap)' in _flag(record.register, '--storage').help


def test_storage_of_a_bag_folder_by_suffix(tmp_path):
    from wimu_ros.bag.repair import RepairError, data_files

    (tmp_path / 'a').mkdir()
    (tmp_path / 'a' / 'a_0.mcap').write_bytes(b'')
    assert data_files(tmp_path / 'a') == ('mcap', [tmp_path / 'a' / 'a_0.mcap'])
    (tmp_path / 'a' / 'a_0.db3').write_bytes(b'')
    with pytest.raises(RepairError, match='holds both .db3 and .mcap files'):
        data_files(tmp_path / 'a')
    (tmp_path / 'b').mkdir()
    with pytest.raises(RepairError, match=r'no metadata.yaml and no .db3 or .mcap file'):
        data_files(tmp_path / 'b')


def test_driver_refuses_a_protocol_of_another_core(ros_env):
    """source sim carries TinyOS packets: protocol shimmer3 is refused in one line, exit 2."""
    import subprocess
    import sys

    res = subprocess.run([sys.executable, '-m', 'wimu_ros.nodes.driver', '--ros-args', '-p', 'source:=sim',
                          '-p', 'protocol:=shimmer3'], text=True, env=ros_env, capture_output=True,
                         timeout=120, cwd=REPO)
    assert res.returncode == 2, res.stderr
    assert ("parameter 'protocol' = 'shimmer3' does not fit source 'sim'; allowed: auto, wimu, "
            "simple_accel_gyro" in res.stderr), res.stderr
    assert 'Traceback' not in res.stderr
