"""Shimmer3 units on real ptys (the byte-exact simulator) through the link's state machine.

Each unit gets its own pty and thread, as with `rfcomm bind`; faults are
injected per unit and the healthy units must go on undisturbed.
"""
from __future__ import annotations

import os
import time

import numpy as np
import pytest

from conftest import pty_with_number, wait_for
from wimu_ros.core import shimmer3 as s3
from wimu_ros.core import simulate
from wimu_ros.core.health import ERROR, OK
from wimu_ros.core.shimmer3_sim import Shimmer3Faults, Shimmer3Unit
from wimu_ros.core.shimmer3_unit import Shimmer3UnitCore
from wimu_ros.links.shimmer3_link import Shimmer3PortLink
from wimu_ros.links.shimmer3_pty import Shimmer3PtySim


class Rig:
    """n simulated units on ptys, each read by its own port link and unit core."""

    def __init__(self, faults, tmp_path=None, protocol='free', rate=51.2, stamp_source='packet',
                 noise=True, clock_start=None, vanish=None, reappear=None, timeout=0.5):
        self.epoch = time.monotonic()
        sensors = simulate.default_sensors(len(faults))
        self.units = [Shimmer3Unit(s, protocol=protocol, epoch=self.epoch, faults=f, noise=noise, seed=4,
                                   clock_start=(clock_start if clock_start is not None else 1000 * i))
                      for i, (s, f) in enumerate(zip(sensors, faults))]
        links = [str(tmp_path / f'rfcomm{i}') for i in range(len(faults))] if tmp_path else None
        self.sim = Shimmer3PtySim(self.units, links=links, vanish_after=vanish, reappear_after=reappear)
        self.logs: list[tuple[str, str]] = []
        self.got = [[] for _ in faults]
        self.cores, self.links = [], []
        for i, (port, s) in enumerate(zip(self.sim.ports, sensors)):
            core = Shimmer3UnitCore(i + 1, s.name, port, rate, stamp_source=stamp_source,
                                    log=self._log, stale_timeout=1.0)
            self.cores.append(core)
            self.links.append(Shimmer3PortLink(core, self.got[i].extend, self._log, timeout=timeout,
                                               stream_timeout=1.0, backoff_initial=0.1, backoff_max=1.0))

    def _log(self, level, msg):
        self.logs.append((level, msg))

    def lines(self, level, text):
        return [m for lv, m in self.logs if lv == level and text in m]

    def __enter__(self):
        self.sim.start()
        for link in self.links:
            link.start()
        return self

    def __exit__(self, *exc):
        for link in self.links:
            link.stop()
        self.sim.stop()


def truth_by_ts(unit):
    return {ts: (a, g, m) for ts, a, g, m in unit.truth}


def test_values_equal_truth_within_resolution_and_24bit_wrap():
    # no noise: the host's R^-1 K^-1 (u - b) must give the simulated truth back to within
    # half a count of each channel; the clock starts 1.5 s before its 24-bit wrap
    start = s3.TIMESTAMP_MOD - 640 * 77
    with Rig([Shimmer3Faults()], noise=False, clock_start=start) as rig:
        assert rig.links[0].wait_streaming(10)
        time.sleep(3.0)
    core, unit, got = rig.cores[0], rig.units[0], rig.got[0]
    assert len(got) >= 140 and core.wraps == 1 and core.health.lost == 0
    truth = truth_by_ts(unit)
    cal = core.device
    # one count of each channel, through the inverse alignment and sensitivity
    res = {'accel': np.abs(np.linalg.inv(cal.accel.alignment)).sum(1) / cal.accel.sensitivity.min(),
           'gyro': np.abs(np.linalg.inv(cal.gyro.alignment)).sum(1) / cal.gyro.sensitivity.min() * s3.DEG,
           'mag': np.abs(np.linalg.inv(cal.mag.alignment)).sum(1) / cal.mag.sensitivity.min() * s3.GAUSS}
    for r in got:
        ts = int(round(unit.clock_start + (r.stamp - got[0].stamp) * s3.CLOCK_HZ)) % s3.TIMESTAMP_MOD
        a, g, m = truth[ts]
        assert np.all(np.abs(r.accel - a) <= 0.5 * res['accel'] + 1e-12)
        assert np.all(np.abs(r.gyro - g) <= 0.5 * res['gyro'] + 1e-12)
        assert np.all(np.abs(r.mag - m) <= 0.5 * res['mag'] + 1e-15)
    # packet stamps: exactly one period apart, across the wrap
    np.testing.assert_allclose(np.diff([r.stamp for r in got]), 640 / 32768, atol=1e-9)
    assert max(np.abs(g).max() for _, _, g, _ in unit.truth) > 0.02   # the arm really moved
    assert 44e-6 < np.mean([np.linalg.norm(r.mag) for r in got]) < 46e-6   # tesla
    assert rig.lines('error', '') == []


@pytest.mark.parametrize('rate', [51.2, 102.4])
def test_rest_gives_g_and_rate_is_set(rate):
    with Rig([Shimmer3Faults()] * 2, protocol='static', rate=rate, stamp_source='receive') as rig:
        assert all(link.wait_streaming(10) for link in rig.links)
        time.sleep(2.0)
    for unit, core, got in zip(rig.units, rig.cores, rig.got):
        assert unit.divider == s3.divider_for(rate) and core.inquiry.rate_hz == pytest.approx(rate)
        assert unit.commands[:2] == [s3.STOP_STREAMING_COMMAND, s3.INQUIRY_COMMAND]
        assert s3.SET_SENSORS_COMMAND in unit.commands
        assert abs(np.mean([np.linalg.norm(r.accel) for r in got]) - 9.81) < 0.03
        assert len(got) >= 1.6 * rate and core.health.lost == 0
        assert np.all(np.diff([r.stamp for r in got]) > 0)


def test_faulty_units_never_stop_the_healthy_one():
    faults = [Shimmer3Faults(), Shimmer3Faults(never_answers=True), Shimmer3Faults(garbage_answers=True),
              Shimmer3Faults(ack_delay=0.7), Shimmer3Faults(stop_after=1.0, hang_for=2.5),
              Shimmer3Faults(short_every=10)]
    with Rig(faults, timeout=0.5) as rig:
        assert rig.links[0].wait_streaming(10)
        time.sleep(6.5)
        now = time.time()
        status = [c.status(now) for c in rig.cores]
        for u in rig.units:            # freeze the units, let what they sent be read
            u.streaming, u.hung_since = False, time.monotonic()
        time.sleep(0.5)
        sent = [u.packets_sent for u in rig.units]
    healthy, never, garbage, late, stops, short = rig.cores
    # the healthy unit: streaming all along, nothing lost, nothing rejected
    assert status[0].level == OK and healthy.failures == 0 and healthy.health.lost == 0
    assert healthy.rejected_bytes == 0 and len(rig.got[0]) >= 0.95 * 51.2 * 5.5
    # never answers: ERROR naming the state, logged once for that failure
    assert status[1].level == ERROR and status[1].message.startswith('inquiry: no inquiry response')
    assert len(rig.lines('error', 'forearm (')) == 1 and never.failures >= 3
    # garbage: every byte of it counted in rejected runs, ERROR
    # (an ack and inquiry response of junk: 19 bytes for each inquiry after the first)
    assert status[2].level == ERROR and rig.got[2] == []
    assert garbage.rejected_bytes >= 19 and garbage.rejected_runs >= 1 and garbage.failures >= 3
    # late acks: refused at first (one log line), then taken with the longer timeout
    assert late.connects == 1 and status[3].level == OK and len(rig.got[3]) > 20
    assert len([m for m in rig.lines('error', f'{late.name} (') if 'waited 0.5 s' in m]) == 1
    # stops mid-stream: the loss and the silence after it are logged once each, then it streams again
    assert stops.connects == 2 and stops.state == "streaming" and status[4].level < ERROR
    assert len(rig.lines('error', f'{stops.name} ({stops.port}): streaming failed')) == 1
    assert len(rig.lines('error', f'{stops.name} ({stops.port}): inquiry failed')) == 1
    # short packets: every one rejected as a run of its own bytes, the rest decoded
    sent_short = sent[5] // 10
    assert short.rejected_runs in (sent_short, sent_short - 1)
    assert short.rejected_bytes == short.rejected_runs * (1 + 21 - 2)
    assert short.resyncs == short.rejected_runs
    assert len(rig.got[5]) >= sent[5] - sent_short - 2


def test_vanishing_port_reconnects(tmp_path):
    with Rig([Shimmer3Faults()], tmp_path=tmp_path, vanish={0: 1.5}, reappear={0: 1.5}) as rig:
        assert rig.links[0].wait_streaming(10)
        time.sleep(2.2)
        during = rig.cores[0].status(time.time())
        time.sleep(3.5)
        after = rig.cores[0].status(time.time())
    core = rig.cores[0]
    # after: streaming again (WARN at most: the 5 s rate window still holds the outage)
    assert during.level == ERROR and after.level < ERROR and core.state == 'streaming'
    assert core.connects == 2
    assert rig.lines('error', 'streaming failed: port lost') or rig.lines('error', 'no data for')
    assert len(rig.lines('error', 'port does not exist')) == 1
    assert len(rig.lines('info', 'streaming at 51.2 Hz')) == 2


def test_a_vanished_pty_number_given_to_another_pty_is_not_opened():
    """A unit's pty path (/dev/pts/N, no link) after the unit vanished: the next pty opened on
    the machine gets N; the unit's link must not open it (it would send that program the
    unit's commands and read its stream)."""
    with Rig([Shimmer3Faults()], vanish={0: 1.0}) as rig:
        path = rig.sim.ports[0]
        assert rig.links[0].wait_streaming(10)
        assert wait_for(lambda: rig.lines('error', 'port does not exist'), 15)
        master, slave = pty_with_number(path)
        try:
            before = rig.links[0].attempts
            assert wait_for(lambda: rig.links[0].attempts >= before + 3, 15)
            try:
                sent = os.read(master, 4096)
            except BlockingIOError:
                sent = b''
            assert sent == b''                        # no command written to it
            assert rig.cores[0].connects == 1
            refused = rig.lines('error', 'now leads to another pseudo-terminal')
            assert len(refused) == 1 and refused[0].startswith(f'{rig.cores[0].name} ({path}): '), rig.logs
        finally:
            os.close(master)
            os.close(slave)


def test_calibration_files_on_top_of_the_unit_calibration(tmp_path):
    """Ellipsoid and 12-pose results made on a unit's SI output (domain: device) apply on top of
    the unit's own calibration; any other file is refused for a Shimmer3 unit."""
    from wimu_ros.core import calibration as cal
    from wimu_ros.core.frames import G0
    from wimu_ros.core.shimmer3_unit import OnDevice
    from scipy.spatial.transform import Rotation

    # a unit whose own accel calibration is 4 % hot on x with an offset: |a| != g when tumbled
    true_dev = {'accel': s3.KinematicCalibration(np.full(3, 2047.0), np.full(3, 83.0), np.eye(3))}
    told = s3.KinematicCalibration(np.array([2060.0, 2047, 2040]), np.array([79.8, 83, 84]), np.eye(3))
    R = Rotation.random(3000, random_state=1).as_matrix()
    f_true = np.einsum('nji,j->ni', R, [0, 0, G0])
    b_true = np.einsum('nji,j->ni', R, [0, 20e-6, -40e-6])
    counts = true_dev['accel'].counts(f_true)
    device = s3.DeviceCalibration(told, s3.default_calibration('gyro'), s3.default_calibration('mag'))
    dev_acc = device.accel_si(counts)
    dev_mag = b_true * 1.03 + 2e-6                          # the unit's mag, a little off too
    assert np.abs(np.linalg.norm(dev_acc, axis=1) - G0).max() > 0.2
    fit = cal.ellipsoid_from_samples(dev_acc, dev_mag, domain='device', node_id=1,
                                     field_strength_T=np.linalg.norm([0, 20e-6, -40e-6]))
    path = cal.save(fit, tmp_path / 'sensor_1.yaml')
    loaded = cal.load(path)
    assert loaded.domain == 'device'
    cal.require_device_domain(loaded, str(path))
    on = OnDevice(loaded, device)
    corrected = on.accel_si(counts)
    assert np.abs(np.linalg.norm(corrected, axis=1) / G0 - 1).max() < 0.01
    mag_norm = np.linalg.norm(on.file.device_mag(dev_mag), axis=1)
    assert np.abs(mag_norm / np.linalg.norm([0, 20e-6, -40e-6]) - 1).max() < 0.01

    # 12-pose on the unit's SI axes: along / against = the unit's readings with each axis down / up
    along = np.array([dev_acc[:, 0].min(), dev_acc[:, 1].min(), dev_acc[:, 2].min()])
    against = np.array([dev_acc[:, 0].max(), dev_acc[:, 1].max(), dev_acc[:, 2].max()])
    mm = cal.MinMaxCalibration(node_id=1, accel_along=along, accel_against=against,
                               mag_along=-np.full(3, 45e-6), mag_against=np.full(3, 45e-6), domain='device')
    mm_loaded = cal.load(cal.save(mm, tmp_path / 'minmax.yaml'))
    assert mm_loaded.domain == 'device'
    on = OnDevice(mm_loaded, device)
    assert np.abs(np.linalg.norm(on.accel_si(counts), axis=1) / G0 - 1).max() < 0.02
    # a Shimmer2r file is refused, naming the file
    other = cal.save(cal.shimmer_default(node_id=1), tmp_path / 'sensor_2.yaml')
    with pytest.raises(cal.CalibrationError, match=f'^{other}: domain: is None'):
        cal.require_device_domain(cal.load(other), str(other))


class PoseUnit(Shimmer3Unit):
    """A unit turned by hand: it holds the pose the 12-pose procedure asks for (exactly,
    still), or tumbles (a random orientation per sample) when there is none."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.procedure = None
        self.rng_pose = np.random.default_rng(5)

    def truth_si(self, t):
        from scipy.spatial.transform import Rotation
        from wimu_ros.core import frames
        up = np.array([0.0, 0.0, 1.0])
        p = self.procedure
        pose = p.pose if p is not None and p.index < 12 else None
        n = len(t)
        if pose is None:
            rot = Rotation.random(n, random_state=self.rng_pose)
        else:
            world = up if pose.field == 'accel' else self.b_world / np.linalg.norm(self.b_world)
            rot = Rotation.align_vectors(pose.expected_direction()[None, :], world[None, :])[0]
            rot = Rotation.concatenate([rot] * n)
        truth = {'accel': rot.apply(up * frames.G0), 'gyro': np.zeros((n, 3)), 'mag': rot.apply(self.b_world)}
        return truth, np.zeros((n, 5))


def test_twelve_poses_and_ellipsoid_live_on_a_shimmer3_unit(tmp_path, monkeypatch):
    """`wimu calibrate --source shimmer3`: the 12-pose and the free-rotation procedures read a
    unit through the driver's state machine; the results say domain: device."""
    from wimu_ros import cli
    from wimu_ros.commands import calibrate as cmd
    from wimu_ros.core import calib_procedure as proc
    from wimu_ros.core import calibration as cal
    from wimu_ros.core import shimmer3_sim
    from wimu_ros.core.frames import G0
    from wimu_ros.core.shimmer3_unit import OnDevice
    import io

    monkeypatch.setattr(shimmer3_sim, 'CHUNK', 1)       # follow the pose sample by sample
    unit = PoseUnit(simulate.default_sensors(1)[0], epoch=time.monotonic(), noise=True, seed=2)
    with Shimmer3PtySim([unit]) as sim:
        args = cli.build_parser().parse_args(['calibrate', '--source', 'shimmer3', '--port', sim.ports[0],
                                              '--rate', '102.4'])
        source = cmd.open_link(args, node_id=1)   # the driver's shimmer3 link (links.registry)
        try:
            p = proc.TwelvePoseProcedure(source, io.StringIO('\n' * 13), io.StringIO(), node_id=1,
                                         samples_per_pose=20, window=10, still_std=0.05,
                                         domain='device', field_strength_T=45e-6)
            unit.procedure = p
            result = p.run()
        finally:
            source.close()
        assert result.domain == 'device'
        np.testing.assert_allclose(result.accel_along, -G0, atol=0.05)   # axis down: -g
        np.testing.assert_allclose(result.accel_against, G0, atol=0.05)
        np.testing.assert_allclose(result.mag_along, 45e-6, atol=0.5e-6)
        loaded = cal.load(cal.save(result, tmp_path / 'sensor_1.yaml'))
        device = source.core.units[0].device
        on = OnDevice(loaded, device)
        counts = device.accel.counts(np.array([[0.0, 0.0, G0], [G0, 0, 0]]))
        np.testing.assert_allclose(on.accel_si(counts), [[0, 0, G0], [G0, 0, 0]], atol=0.06)

        # the ellipsoid through the command itself (the unit tumbles: no pose asked for)
        unit.procedure = None
        args = cli.build_parser().parse_args(
            ['calibrate', '--source', 'shimmer3', '--port', sim.ports[0], '--method', 'ellipsoid',
             '--samples', '400', '--rate', '102.4', '--node-id', '2', '--calibration-dir', str(tmp_path)])
        out = io.StringIO()
        assert cmd.run(args, io.StringIO('\n'), out) == 0, out.getvalue()
    e = cal.load_for_node(tmp_path, 2)
    assert e.method == 'ellipsoid' and e.domain == 'device' and e.accel.coverage > 0.9
    np.testing.assert_allclose(e.accel.matrix, np.eye(3), atol=0.02)


def test_other_firmware_get_all_calibration_own_rate_and_no_start_ack():
    """A unit that answers only C#'s get-all calibration (0x2C), keeps its own rate and
    starts streaming without an ack is still read, with one warning about the rate."""
    f = Shimmer3Faults(unsupported=(s3.GET_LNACCEL_CALIBRATION_COMMAND, s3.GET_GYRO_CALIBRATION_COMMAND,
                                    s3.GET_MAG_CALIBRATION_COMMAND), fixed_rate=True, no_start_ack=True)
    with Rig([f], protocol='static', rate=102.4, timeout=1.0) as rig:
        assert rig.links[0].wait_streaming(15)
        time.sleep(2.0)
    core, unit = rig.cores[0], rig.units[0]
    assert s3.GET_ALL_CALIBRATION_COMMAND in unit.commands
    assert core.inquiry.rate_hz == 51.2 and core.health.expected_rate_hz == 51.2
    assert core.calibration_source() == 'unit' and core.failures == 0, rig.lines('error', '')
    np.testing.assert_allclose(core.device.gyro.sensitivity, unit.calibration['gyro'].sensitivity)
    assert len(rig.lines('warn', 'stays at 51.200 Hz')) == 1
    assert len(rig.got[0]) >= 90
    assert abs(np.mean([np.linalg.norm(r.accel) for r in rig.got[0]]) - 9.81) < 0.03


def _unit_core(stamp_source='receive'):
    """A unit core configured by the inquiry and calibration blocks of a 51.2 Hz unit, streaming."""
    inquiry = s3.Inquiry(640, 0x00210000, 1, s3.IMU_CHANNELS)
    blocks = {k: s3.encode_calibration_block(s3.default_calibration(k, inquiry), k)
              for k in ('accel', 'gyro', 'mag')}
    core = Shimmer3UnitCore(1, 'upper_arm', '/dev/rfcomm0', 51.2, stamp_source=stamp_source)
    core.configure(inquiry, blocks)
    core.start_stream()
    return core, s3.PacketLayout.from_channels(inquiry.channels)


def _packets(layout, samples):
    """Packet bytes of the unit's samples k (timestamp 640 k), then the next one's start (which
    confirms the last packet: the stream takes a packet once the next one's first bytes came)."""
    out = b''.join(s3.encode_packet(layout, 640 * k, {c: 100 for c in layout.channels}) for k in samples)
    return out + s3.encode_packet(layout, 640 * (samples[-1] + 1), {c: 100 for c in layout.channels})[:4]


def test_receive_stamps_leave_room_for_samples_the_timestamps_say_were_lost():
    """Receive stamps of a Shimmer3 read are the driver's rule for its other links
    (core.pairing.receive_stamps): a period apart ending at the read, room for the samples lost
    inside it, so the sample after the gap gets the gap's time as its dt (before: each packet a
    period before the next, the gap's two lost samples' time given to no sample, dt 0.0195 s)."""
    from wimu_ros.core.pairing import DtRule
    period = 640 / 32768
    core, layout = _unit_core()
    first = core.feed(_packets(layout, [0]), 10.0)
    assert [r.stamp for r in first] == [10.0]
    # a stall, then samples 1, 2, (3, 4 lost), 5, 6 read together at 10.2
    burst = core.feed(_packets(layout, [1, 2, 5, 6])[4:], 10.2)
    assert [r.packet_number for r in burst] == [1, 2, 5, 6]
    assert [r.stamp for r in burst] == pytest.approx(10.2 - period * np.array([5, 4, 1, 0]), abs=1e-12)
    dt = DtRule(51.2)
    dts = [dt(t) for t in [10.0] + [r.stamp for r in burst]][1:]
    assert dts[1:] == pytest.approx([period, 3 * period, period], abs=1e-12)
    assert core.health.lost == 2
    # the room does not fit after the last stamp (10.2): a period apart without it, ending at the read
    soon = core.feed(_packets(layout, [7, 10])[4:], 10.25)
    assert [r.stamp for r in soon] == pytest.approx([10.25 - period, 10.25], abs=1e-12)
    # read too soon after the last stamp: 1 us after it
    assert [r.stamp for r in core.feed(_packets(layout, [11])[4:], 10.25)] == pytest.approx([10.250001], abs=1e-9)
