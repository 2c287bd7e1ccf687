"""The interactive calibration flows: scripted input, simulated poses, real links and bags."""
from __future__ import annotations

import io
import os
import re
import socket
import subprocess
import threading
import time
from argparse import Namespace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from test_calibration import B_WORLD, FIELD_T, TruthSensor, ecompass_errors, tumble
from wimu_ros import cli
from wimu_ros.commands import calibrate as cmd
from wimu_ros.core import calib_procedure as proc
from wimu_ros.core import calibration as cal
from wimu_ros.core import shimmer
from wimu_ros.core.frames import G0
from wimu_ros.core.framing import SF_HANDSHAKE, encode_am, frame_am, sf_encode
from wimu_ros.core.layout import PacketDecoder
from wimu_ros.core.types import RawSample

REPO = Path(__file__).resolve().parent.parent
UP = np.array([0.0, 0.0, 1.0])


def pose_rotation(pose: proc.Pose, rng, hold_error_deg: float = 0.3) -> Rotation:
    """A world->sensor rotation holding ``pose`` up to a small hand error, random twist."""
    world = UP if pose.field == 'accel' else B_WORLD / np.linalg.norm(B_WORLD)
    e = pose.expected_direction()
    rot = Rotation.align_vectors(e[None, :], world[None, :])[0]
    twist = Rotation.from_rotvec(e * rng.uniform(-np.pi, np.pi))
    wobble = Rotation.from_rotvec(np.radians(hold_error_deg) * rng.normal(size=3) / np.sqrt(3))
    return wobble * twist * rot


class TruthPoseSource:
    """The TruthSensor held by a simulated user in whatever pose the procedure asks.

    After each flush the sensor moves for ``settle`` samples; ``wrong_first`` names
    a pose index whose first attempt is held in the wrong orientation; ``bump_at``
    (pose index, sample) shakes the sensor once during averaging.
    """

    def __init__(self, truth: TruthSensor, node_id: int = 2, settle: int = 30, seed: int = 0,
                 wrong_first: int | None = None, bump_at: tuple[int, int] | None = None) -> None:
        self.truth, self.node_id, self.settle = truth, node_id, settle
        self.rng = np.random.default_rng(seed)
        self.procedure: proc.TwelvePoseProcedure | None = None
        self.wrong_first, self.bump_at = wrong_first, bump_at
        self.attempts: dict[int, int] = {}
        self._moving, self._count, self._rot = 0, 0, None
        self._since_still = 0

    def flush(self) -> None:
        idx = self.procedure.index
        self.attempts[idx] = self.attempts.get(idx, 0) + 1
        self._moving = self.settle
        self._rot = pose_rotation(self.procedure.pose, self.rng)
        if idx == self.wrong_first and self.attempts[idx] == 1:
            self._rot = Rotation.from_euler('x', 90, degrees=True) * self._rot
        self._since_still = 0

    def state(self) -> Rotation:
        if self._moving > 0:
            self._moving -= 1
            return Rotation.random(random_state=self.rng)
        self._since_still += 1
        idx = self.procedure.index
        if self.bump_at and self.bump_at[0] == idx and self._since_still == self.bump_at[1] \
                and self.attempts.get(idx) == 1:
            self._moving = 5
        return self._rot

    def read(self) -> RawSample:
        rot = self.state()
        a, m, g = self.truth.counts(rot.apply(UP) * G0, rot.apply(B_WORLD))
        self._count += 1
        return RawSample(self.node_id, self._count, None, a[0], m[0], g[0])


def scripted(*answers: str) -> io.StringIO:
    return io.StringIO(''.join(a + '\n' for a in answers))


def run_flow(truth: TruthSensor, inp: io.StringIO, **kw):
    src = TruthPoseSource(truth, **{k: kw.pop(k) for k in ('wrong_first', 'bump_at', 'seed') if k in kw})
    out = io.StringIO()
    p = proc.TwelvePoseProcedure(src, inp, out, node_id=2, field_strength_T=FIELD_T, **kw)
    src.procedure = p
    return p, src, out


def test_twelve_poses_recover_max_min_within_half_percent_with_redo():
    truth = TruthSensor(seed=21, cross=0.004)
    # pose 5 is first held wrongly; the user sees the warning and types r at pose 6
    inp = scripted(*[''] * 5, 'r', *[''] * 8, '')
    p, src, out = run_flow(truth, inp, wrong_first=4, seed=1)
    result = p.run()
    text = out.getvalue()
    assert text.count('Pose 5/12 (accel, z along): point the sensor +z axis straight DOWN') == 2
    assert text.count('Pose 6/12') == 2 and text.count('Pose 1/12') == 1
    assert re.search(r'z along: mean \d+\.\d counts, spread \d\.\d\d\n'
                     r'  warning: the reading is (8[7-9]|9[0-3]) deg away from this pose', text)
    assert text.count('warning') == 1
    assert text.count('  pose [####################] 100/100') == 13
    assert 'overall [####################] 12/12 poses' in text
    assert 'Pose 7/12 (mag, x along): point the sensor +x axis along the magnetic field' in text
    assert src.attempts[4] == 2
    assert [r.samples for r in result.poses] == [100] * 12
    for fld in cal.FIELDS:
        along, against = truth.expected_along_against(fld)
        span = np.abs(along - against)
        got_al, got_ag = getattr(result, f'{fld}_along'), getattr(result, f'{fld}_against')
        assert np.all(np.abs(got_al - along) < 0.005 * span), fld
        assert np.all(np.abs(got_ag - against) < 0.005 * span), fld
    # spread is the noise of the held sensor (1 count), not of the motion before it
    spreads = np.array([r.spread for r in result.poses])
    assert np.all(spreads < 3.0) and np.all(spreads > 0.3)
    np.testing.assert_allclose(result.gyro_bias, truth.gyro_bias, atol=np.radians(0.05))
    # after calibration ecompass is within 1 degree at rest, 50 random orientations
    assert ecompass_errors(result, truth).max() < 1.0


def test_movement_during_averaging_restarts_the_pose():
    truth = TruthSensor(seed=4)
    p, src, out = run_flow(truth, scripted(*[''] * 13), bump_at=(2, 40), samples_per_pose=60)
    result = p.run()
    text = out.getvalue()
    assert text.count('moved: hold still, restarting this pose') == 1
    assert result.poses[2].samples == 60 and result.poses[2].spread.max() < 3.0
    along, against = truth.expected_along_against('accel')
    assert abs(result.accel_along[1] - along[1]) < 0.005 * abs(along[1] - against[1])


def test_never_still_gives_up_and_asks_again():
    truth = TruthSensor(seed=4)
    p, src, out = run_flow(truth, scripted('', 'q'), max_wait=50)
    src.settle = 10_000
    with pytest.raises(proc.Aborted, match='quit by the user'):
        p.run()
    text = out.getvalue()
    assert 'not still after 50 samples: steady the sensor and try again' in text
    assert text.count('Pose 1/12') == 2


def test_redo_after_the_last_pose_and_closed_input():
    truth = TruthSensor(seed=5)
    p, src, out = run_flow(truth, scripted(*[''] * 12, 'r', ''), samples_per_pose=20)
    with pytest.raises(proc.Aborted, match='input closed'):
        p.run()
    assert out.getvalue().count('Pose 12/12') == 2 and src.attempts[11] == 2
    assert len(p.records) == 12    # all recorded, but never confirmed: nothing returned


def _args(tmp_path, **kw) -> Namespace:
    parser = cli.build_parser()
    args = parser.parse_args(['calibrate', '--calibration-dir', str(tmp_path)])
    for k, v in kw.items():
        setattr(args, k, v)
    return args


def test_command_sim_writes_the_file_and_quit_writes_nothing(tmp_path, capsys):
    args = _args(tmp_path, source='sim', node_id=[3], samples_per_pose=25)
    assert cmd.run(args, scripted('', '', 'q'), io.StringIO()) == 1
    assert 'calibration aborted, nothing written for this sensor: quit by the user' in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
    out = io.StringIO()
    assert cmd.run(args, scripted(*[''] * 13), out) == 0
    c = cal.load_for_node(tmp_path, 3)
    assert c.method == 'minmax' and c.samples_per_pose == 25 and len(c.poses) == 12
    assert f'wrote {tmp_path}/sensor_3.yaml' in out.getvalue()
    # the ideal simulated sensor: min/max equal the Shimmer2r defaults within noise
    raw = shimmer.ACCEL_1_5G.to_raw(np.array([[3.0, -4.0, 8.0]]))
    np.testing.assert_allclose(c.accel_si(raw), [[3.0, -4.0, 8.0]], atol=0.02)


def _packets(truth: TruthSensor, rot: Rotation, node_id: int, n: int, start: int):
    dec = PacketDecoder.from_config()
    a, m, g = truth.counts(rot.apply(UP) * G0, rot.apply(B_WORLD), n)
    return [dec.encode(node_id, 0x81, start + k, -60, a[k], m[k], g[k]) for k in range(n)]


def _link_args(**kw) -> Namespace:
    """`wimu calibrate`'s parsed defaults with ``kw`` (a link's settings)."""
    args = cli.build_parser().parse_args(['calibrate'])
    for k, v in kw.items():
        setattr(args, k, v)
    return args


def test_twelve_poses_over_a_serial_pty(tmp_path):
    """A base station on a real pty: frames of node 2 mixed with node 7 and line noise."""
    truth = TruthSensor(seed=8, cross=0.004)
    master, slave = os.openpty()
    source = cmd.open_link(_link_args(source='serial', port=os.ttyname(slave)), node_id=2)
    p = proc.TwelvePoseProcedure(source, scripted(*[''] * 13), io.StringIO(), node_id=2,
                                 samples_per_pose=20, window=10, field_strength_T=FIELD_T)
    stop = threading.Event()
    rng = np.random.default_rng(3)
    held = {i: pose_rotation(pose, rng, 0.0) for i, pose in enumerate(proc.POSES)}

    def base_station():
        count = 0
        while not stop.is_set():
            rot = held.get(p.index, Rotation.identity())
            chunk = b''.join(frame_am(pk) for pk in _packets(truth, rot, 2, 5, count))
            chunk += frame_am(_packets(truth, rot, 7, 1, count)[0]) + b'\x00\x13garbage'
            count += 5
            try:
                os.write(master, chunk)
            except OSError:
                return
            time.sleep(0.002)
    writer = threading.Thread(target=base_station, daemon=True)
    writer.start()
    try:
        result = p.run()
    finally:
        stop.set()
        writer.join(5)
        source.close()
        os.close(master)
        os.close(slave)
    assert {r.samples for r in result.poses} == {20}
    for fld in cal.FIELDS:
        along, against = truth.expected_along_against(fld)
        span = np.abs(along - against)
        assert np.all(np.abs(result.__dict__[f'{fld}_along'] - along) < 0.005 * span)
        assert np.all(np.abs(result.__dict__[f'{fld}_against'] - against) < 0.005 * span)


def test_ellipsoid_over_serialforwarder_tcp(tmp_path):
    """Free rotation streamed by a SerialForwarder on loopback; offsets and scales within 1%."""
    truth = TruthSensor(seed=12, cross=0.02, symmetric=True)
    server = socket.create_server(('127.0.0.1', 0))
    port = server.getsockname()[1]
    Rs = Rotation.random(150, random_state=4)
    greeting = []

    def forwarder():
        conn, _ = server.accept()
        with conn:
            greeting.append(conn.recv(2))
            conn.sendall(SF_HANDSHAKE)
            i = 0
            while True:     # streams like a live base station until the client leaves
                R = Rs[i % len(Rs)]
                pk = _packets(truth, R, 2, 4, 4 * i) + _packets(truth, R, 9, 1, i)
                try:
                    conn.sendall(b''.join(sf_encode(encode_am(x)) for x in pk))
                except OSError:
                    return
                i += 1
                time.sleep(0.001)
    t = threading.Thread(target=forwarder, daemon=True)
    t.start()
    source = cmd.open_link(_link_args(source='sf', sf_port=port), node_id=2)
    out = io.StringIO()
    fr = proc.FreeRotationProcedure(source, scripted(''), out, n_samples=600, node_id=2,
                                    field_strength_T=FIELD_T)
    try:
        result = fr.run()
    finally:
        source.close()
        t.join(5)
        server.close()
    assert greeting == [b'U ']
    assert '[####################] 600/600 samples, coverage' in out.getvalue()
    assert 'accel: residual' in out.getvalue() and 'mag: residual' in out.getvalue()
    for fit, b, T, mag_of in ((result.accel, truth.acc_b, truth.acc_T, G0),
                              (result.mag, truth.mag_b, truth.mag_T, FIELD_T)):
        assert np.all(np.abs(fit.offset - b) < 0.01 * np.linalg.norm(T, axis=1) * mag_of)
    assert ecompass_errors(result, truth).max() < 1.0


def test_link_that_stops_aborts_cleanly(capsys, tmp_path):
    server = socket.create_server(('127.0.0.1', 0))
    port = server.getsockname()[1]

    truth = TruthSensor(seed=1)

    def forwarder():   # a few samples of node 2, then the connection closes
        conn, _ = server.accept()
        conn.recv(2)
        conn.sendall(SF_HANDSHAKE)
        conn.sendall(b''.join(sf_encode(encode_am(x)) for x in _packets(truth, Rotation.identity(), 2, 5, 0)))
        conn.close()
    t = threading.Thread(target=forwarder, daemon=True)
    t.start()
    args = _args(tmp_path, source='sf', sf_port=port, node_id=[2], timeout=2.0)
    assert cmd.run(args, scripted(''), io.StringIO()) == 1
    t.join(5)
    server.close()
    assert 'nothing written for this sensor: the sensor stopped sending data' in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ bags

def _write_bag(path: Path, prefix: str, acc_si: np.ndarray, mag_si: np.ndarray, gyro_si: np.ndarray):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    Imu, Mag = ts.types['sensor_msgs/msg/Imu'], ts.types['sensor_msgs/msg/MagneticField']
    Header, Time = ts.types['std_msgs/msg/Header'], ts.types['builtin_interfaces/msg/Time']
    V3, Q = ts.types['geometry_msgs/msg/Vector3'], ts.types['geometry_msgs/msg/Quaternion']
    cov = np.zeros(9)
    with Writer(path, version=8) as w:
        ci = w.add_connection(f'{prefix}/imu/data_raw', Imu.__msgtype__, typestore=ts)
        cm = w.add_connection(f'{prefix}/imu/mag', Mag.__msgtype__, typestore=ts)
        for k in range(len(acc_si)):
            t = 1_000_000_000 + k * 50_000_000
            h = Header(stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id='forearm')
            imu = Imu(header=h, orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0), orientation_covariance=cov,
                      angular_velocity=V3(*gyro_si[k]), angular_velocity_covariance=cov,
                      linear_acceleration=V3(*acc_si[k]), linear_acceleration_covariance=cov)
            w.write(ci, t, ts.serialize_cdr(imu, Imu.__msgtype__))
            w.write(cm, t, ts.serialize_cdr(Mag(header=h, magnetic_field=V3(*mag_si[k]),
                                                magnetic_field_covariance=cov), Mag.__msgtype__))


def test_ellipsoid_from_bag_via_wimu_cli(tmp_path, capsys):
    truth = TruthSensor(seed=31, cross=0.02, symmetric=True)
    acc, mag, gyro = tumble(truth, 48, seed=6, hold=25)
    d = cal.shimmer_default()
    bag = tmp_path / 'session'
    _write_bag(bag, '/wimu/forearm', d.accel_si(acc), d.mag_si(mag), d.gyro_si(gyro))
    out = tmp_path / 'forearm.yaml'
    rc = cli.main(['calibrate', '--method', 'ellipsoid', '--from-bag', str(bag), '--prefix',
                   '/wimu/forearm', '--out', str(out), '--node-id', '2', '--field-strength', str(FIELD_T)])
    assert rc == 0
    assert f'{bag} /wimu/forearm: 1200 IMU and 1200 mag samples' in capsys.readouterr().out
    c = cal.load(out)
    assert c.method == 'ellipsoid' and c.domain == 'si' and c.node_id == 2 and c.sensor == 'forearm'
    assert 'default' in c.note
    assert ecompass_errors(c, truth).max() < 1.0
    np.testing.assert_allclose(c.gyro_bias, truth.gyro_bias, atol=np.radians(0.1))

    # a missing prefix and a bag without enough orientations: clear refusals, no file
    rc = cli.main(['calibrate', '--method', 'ellipsoid', '--from-bag', str(bag), '--prefix', '/imu',
                   '--out', str(tmp_path / 'x.yaml')])
    assert rc == 2        # a bad setting, as wimu process's and calibrate-axes' --prefix
    assert capsys.readouterr().err.splitlines() == [
        f'wimu calibrate: error: --prefix /imu: {bag} has no /imu/imu/data_raw (IMU prefixes in it: /wimu/forearm)']
    flat = tmp_path / 'flat'
    Rs = Rotation.from_euler('z', np.linspace(0, 6, 200)[:, None]).as_matrix()
    acc, mag, gyro = tumble(truth, 200, rotations=Rs, hold=1)
    _write_bag(flat, '', d.accel_si(acc), d.mag_si(mag), d.gyro_si(gyro))
    rc = cli.main(['calibrate', '--method', 'ellipsoid', '--from-bag', str(flat), '--out',
                   str(tmp_path / 'flat.yaml')])
    assert rc == 1
    err = capsys.readouterr().err
    assert 'accel: orientation coverage' in err and 'turn the sensor slowly through all orientations' in err
    assert not (tmp_path / 'flat.yaml').exists()


# ------------------------------------------------------------------ the node

def test_calibrate_node_with_ros_parameters(tmp_path, ros_env, python_exe):
    cmdline = [python_exe, '-m', 'wimu_ros.nodes.calibrate', '--ros-args', '-p', 'source:=sim',
               '-p', 'node_id:=5', '-p', f'calibration_dir:={tmp_path}', '-p', 'samples_per_pose:=15']
    done = subprocess.run(cmdline, input='\n' * 13, capture_output=True, text=True, env=ros_env,
                          timeout=60, cwd=REPO)
    assert done.returncode == 0, done.stderr
    assert f'wrote {tmp_path}/sensor_5.yaml' in done.stdout
    c = cal.load_for_node(tmp_path, 5)
    assert c.method == 'minmax' and c.samples_per_pose == 15
    bad = subprocess.run([*cmdline[:3], '--ros-args', '-p', 'method:=magic'], capture_output=True,
                         text=True, env=ros_env, timeout=60, cwd=REPO)
    assert bad.returncode != 0
    assert "parameter 'method' = 'magic' is not allowed; allowed values: minmax, ellipsoid" in bad.stderr


def test_calibrate_flags_and_node_parameters_come_from_one_declaration():
    """core.settings.CalibrationSettings makes both the wimu calibrate flags and the node's parameters."""
    import argparse

    from wimu_ros.commands.calibrate import add_arguments
    from wimu_ros.core.settings import CalibrationSettings
    from wimu_ros.nodes.calibrate import PARAMS
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    actions = {a.dest: a for a in parser._actions if a.dest != 'help'}
    decls = CalibrationSettings.declarations()
    assert list(actions) == list(decls) == [p.name for p in PARAMS]
    for name, decl in decls.items():
        a = actions[name]
        assert a.option_strings == [decl.option] and a.setting is decl
        assert a.default == decl.cli_default
    args = parser.parse_args(['--samples-per-pose', '15', '--node-id', '5'])
    assert (args.samples_per_pose, args.node_id, args.method) == (15, [5], 'minmax')


def test_a_driver_source_calibration_cannot_open_is_refused_by_name(tmp_path, capsys):
    """Every source of links.registry is a `wimu calibrate --source` choice, opened by its
    factory as the driver opens it; one whose factory gives no link (or fails on what the
    driver node gives it) is refused with one line naming it."""
    from wimu_ros.links.registry import SOURCES, Source
    SOURCES.register(Source('toy_link', 'wimu', 'a test-only source', lambda node: None))
    SOURCES.register(Source('toy_node', 'wimu', 'a test-only source', lambda node: node.create_publisher()))
    try:
        for name, why in (('toy_link', r'cannot open this source \(its link factory gave NoneType, not a link\)'),
                          ('toy_node', r"cannot open this source \(AttributeError: '_LinkHost' object has no "
                                       r"attribute 'create_publisher'\)")):
            args = cli.build_parser().parse_args(['calibrate', '--source', name, '--timeout', '0.1',
                                                  '--calibration-dir', str(tmp_path)])
            with pytest.raises(cal.CalibrationError, match=rf'^--source {name}: wimu calibrate {why}$'):
                cmd._source(args, 1, lambda: None)
            assert cmd.run(args, scripted(''), io.StringIO()) == 1
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and err[0].startswith(f'calibration refused: --source {name}: '), err
        assert list(tmp_path.iterdir()) == []
    finally:
        del SOURCES['toy_link'], SOURCES['toy_node']


def test_a_missing_serial_port_fails_naming_the_port(tmp_path, capsys):
    """A port that does not exist is refused at start in one line naming --port (exit 2:
    test_bad_settings); one that exists but is silent: the calibration waits --timeout s
    for samples, then fails in one line naming the source and --timeout."""
    args = cli.build_parser().parse_args(['calibrate', '--source', 'serial', '--port', str(tmp_path / 'ttyNONE'),
                                          '--timeout', '0.5', '--calibration-dir', str(tmp_path)])
    assert cmd.run(args, scripted(''), io.StringIO()) == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [f"wimu calibrate: error: argument --port: '{tmp_path}/ttyNONE' is not "
                                        'allowed: expected the path of an existing serial device (e.g. '
                                        '/dev/ttyUSB0, /dev/rfcomm0, a pty); pyserial URLs are not taken'], err
    master, slave = os.openpty()
    try:
        args.port = os.ttyname(slave)
        assert cmd.run(args, scripted(''), io.StringIO()) == 1
    finally:
        os.close(master)
        os.close(slave)
    err = capsys.readouterr().err
    assert err.strip().splitlines()[-1] == ('calibration failed: --source serial: nothing received in 0.5 s '
                                             '(--timeout; the link says why above)'), err
    assert list(tmp_path.iterdir()) == []
