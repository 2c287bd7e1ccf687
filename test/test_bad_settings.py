"""Bad settings and hostile links: one line naming what is wrong, exit status 2, nothing written.

Numeric flags and node parameters share their ranges (core.limits); calibration files are
checked for plausibility; unknown parameter names are warned with the closest known one;
a SerialForwarder that accepts and closes is backed off; random packets make no sensors.
"""
from __future__ import annotations

import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from wimu_ros.core import calibration as cal
from wimu_ros.core import limits
from wimu_ros.core.driver_core import DriverCore
from wimu_ros.core.settings import DriverSettings
from wimu_ros.core.framing import SF_HANDSHAKE, encode_am
from wimu_ros.core.layout import PacketDecoder

REPO = Path(__file__).resolve().parent.parent
WIMU = PacketDecoder.from_config()


def wimu(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'wimu_ros.cli', *args], text=True, env=env,
                          capture_output=True, timeout=120, cwd=REPO)


def node(module: str, *params: str, env: dict, timeout: float = 60) -> subprocess.CompletedProcess:
    cmd = [sys.executable, '-m', module, '--ros-args']
    for p in params:
        cmd += ['-p', p]
    return subprocess.run(cmd, text=True, env=env, capture_output=True, timeout=timeout, cwd=REPO)


@pytest.fixture(scope='module')
def session(tmp_path_factory) -> Path:
    bag = tmp_path_factory.mktemp('settings') / 'in'
    assert wimu('simulate', str(bag), '--duration', '4').returncode == 0
    return bag


@pytest.mark.parametrize('flags, words', [
    (['--rate', '-1'], "argument --rate: '-1' is not allowed: expected a finite number in [0, 1000] Hz"),
    (['--rate', 'nan'], "argument --rate: 'nan' is not allowed"),
    (['--max-skew', '-1'], "argument --max-skew: '-1' is not allowed: expected a finite number in [0, 10] s"),
    (['--max-skew', 'nan'], "argument --max-skew: 'nan' is not allowed"),
    (['--inclination', '200'], "argument --inclination: '200' is not allowed: expected a finite number in [-90, 90] deg"),
    (['--history-size', '0'], "argument --history-size: '0' is not allowed: expected an integer"),
    (['--reference-heading', 'inf'], "argument --reference-heading: 'inf' is not allowed"),
])
def test_process_refuses_bad_numbers_in_one_line(session, tmp_path, flags, words):
    res = wimu('process', str(session), str(tmp_path / 'out'), *flags)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert lines[0].startswith(f'wimu process: error: {words}'), lines
    assert 'Traceback' not in res.stderr and not (tmp_path / 'out').exists()


def test_other_commands_refuse_bad_numbers(session, tmp_path):
    for cmd, flag in ((['demo', '--rate', '-5'], '--rate'),
                      (['play', str(session), '--rate', '0'], '--rate'),
                      (['simulate', str(tmp_path / 's'), '--drop', '1.5'], '--drop'),
                      (['evaluate', str(session), '--max-gap', 'nan'], '--max-gap'),
                      (['record', str(tmp_path / 'r'), '--duration', '-1'], '--duration')):
        res = wimu(*cmd)
        lines = res.stderr.strip().splitlines()
        assert res.returncode == 2 and len(lines) == 1 and f'argument {flag}:' in lines[0], (cmd, res.stderr)
    assert not (tmp_path / 's').exists() and not (tmp_path / 'r').exists()


def test_play_start_offset_beyond_the_end_is_an_error(session, ros_env):
    res = wimu('play', str(session), '--start-offset', '1000', env=ros_env)
    assert res.returncode == 1
    assert 'start offset 1000.0 s is beyond the end of the bag (3.950 s long)' in res.stderr


def test_limits_are_the_same_for_flags_and_parameters():
    assert limits.RATE_HZ.check(20, "parameter 'rate_hz'") == 20.0
    for bad in (0, -1, 1e9, float('nan'), float('inf'), 'fast', True):
        with pytest.raises(limits.LimitError, match=r"^parameter 'rate_hz' = .* is not allowed: "
                                                    r'expected a finite number in \(0, 1000\] Hz$'):
            limits.RATE_HZ.check(bad, "parameter 'rate_hz'")
    assert limits.HISTORY_SIZE.check(5.0, 'n') == 5
    with pytest.raises(limits.LimitError):
        limits.HISTORY_SIZE.check(2.5, 'n')


def test_nodes_refuse_bad_numbers_and_warn_unknown_names(ros_env):
    res = node('wimu_ros.nodes.driver', 'source:=sim', 'rate_hz:=1e9', env=ros_env)
    assert res.returncode == 2
    assert ("parameter 'rate_hz' = 1000000000.0 is not allowed: expected a finite number in (0, 1000] Hz"
            in res.stderr), res.stderr
    res = node('wimu_ros.nodes.orientation', 'rate_hz:=.nan', env=ros_env)
    assert res.returncode == 2 and "parameter 'rate_hz' = nan is not allowed" in res.stderr
    res = node('wimu_ros.nodes.joint_angles', 'max_skew:=-1.0', env=ros_env)
    assert res.returncode == 2 and "parameter 'max_skew' = -1.0 is not allowed: expected a finite number in [0, 10] s" in res.stderr
    res = node('wimu_ros.nodes.orientation', 'magnetic_inclination_deg:=200.0', env=ros_env)
    assert res.returncode == 2 and "'magnetic_inclination_deg' = 200.0 is not allowed" in res.stderr
    # a typo: warned with the closest known name, the node runs on
    proc = subprocess.Popen([sys.executable, '-m', 'wimu_ros.nodes.orientation', '--ros-args', '-p',
                             'metod:=fused'], env=ros_env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=REPO)
    lines = []
    end = time.monotonic() + 30
    while time.monotonic() < end:
        line = proc.stdout.readline()
        lines.append(line)
        if 'unknown parameter' in line or not line:
            break
    proc.send_signal(signal.SIGINT)
    out = ''.join(lines) + proc.communicate(timeout=20)[0]
    assert proc.returncode == 0
    assert "unknown parameter 'metod' ignored; did you mean 'method'?" in out, out


def test_wimu_calibrate_bad_parameter_exits_2(ros_env):
    for param, words in (('method:=magic', "parameter 'method' = 'magic' is not allowed"),
                         ('samples_per_pose:=0', "parameter 'samples_per_pose' = 0 is not allowed: expected an integer in [1, 1000000000]")):
        res = subprocess.run([sys.executable, '-m', 'wimu_ros.nodes.calibrate', '--ros-args', '-p', param],
                             text=True, env=ros_env, capture_output=True, timeout=60, cwd=REPO)
        assert res.returncode == 2 and words in res.stderr, res.stderr


def test_wimu_calibrate_refuses_a_port_that_does_not_exist(tmp_path, ros_env):
    """--port is a device path that must exist (no pyserial URL): one line naming the option
    (the parameter for the node), exit 2, nothing written; where no port is read (--from-bag,
    --source sim) it is not looked at."""
    from conftest import run_cli
    expected = ('is not allowed: expected the path of an existing serial device (e.g. /dev/ttyUSB0, '
                '/dev/rfcomm0, a pty); pyserial URLs are not taken')
    for port, source in ((str(tmp_path / 'ttyUSB9'), 'serial'), ('loop://', 'serial'),
                         ('socket://127.0.0.1:9', 'serial'), (str(tmp_path / 'rfcomm9'), 'shimmer3')):
        rc, err = run_cli(['calibrate', '--source', source, '--port', port, '--out', str(tmp_path / 'c.yaml')])
        assert rc == 2 and err == f'wimu calibrate: error: argument --port: {port!r} {expected}\n', err
    assert not (tmp_path / 'c.yaml').exists()
    res = subprocess.run([sys.executable, '-m', 'wimu_ros.nodes.calibrate', '--ros-args', '-p',
                          f'port:={tmp_path / "ttyUSB9"}'], text=True, env=ros_env, capture_output=True,
                         timeout=60, cwd=REPO, stdin=subprocess.DEVNULL)
    assert res.returncode == 2, res.stderr
    assert res.stderr.strip().splitlines() == [f"[FATAL] parameter 'port' = '{tmp_path / 'ttyUSB9'}' {expected}"]
    # --from-bag reads no port: its own error (the bag), not the port's
    rc, err = run_cli(['calibrate', '--method', 'ellipsoid', '--port', 'loop://', '--from-bag',
                       str(tmp_path / 'none.bag'), '--prefix', '/wimu/forearm', '--out', str(tmp_path / 'c.yaml')])
    assert rc == 1 and '--port' not in err and 'none.bag' in err, err


def _ellipsoid_file(tmp_path: Path) -> tuple[Path, dict]:
    rng = np.random.default_rng(3)
    d = cal.shimmer_default()
    dirs = rng.normal(size=(300, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    acc = 2048 + dirs * 600 + rng.normal(0, 1, (300, 3))
    mag = dirs[::-1] * 400 + rng.normal(0, 1, (300, 3))
    c = cal.ellipsoid_from_samples(acc, mag, node_id=1)
    path = cal.save(c, tmp_path / 'sensor_1.yaml')
    assert d is not None
    return path, yaml.safe_load(path.read_text())


@pytest.mark.parametrize('edit, words', [
    (lambda d: d['accel'].update(offset=[1e300, 0, 0]), 'accel: gives .* within the sensor.s count range; not plausible'),
    (lambda d: d.update(field_strength_T=1e30), 'field_strength_T: 1e[+]?30 T is not plausible'),
    (lambda d: d.update(field_strength_T=45.0), 'field_strength_T: 45.0 T is not plausible'),
])
def test_implausible_calibration_is_refused_naming_the_file(tmp_path, edit, words):
    path, d = _ellipsoid_file(tmp_path)
    assert cal.load(path).node_id == 1
    edit(d)
    path.write_text(yaml.safe_dump(d))
    with pytest.raises(cal.CalibrationError, match=f'^{path}: {words}'):
        cal.load(path)


def test_random_bytes_calibration_refused_by_driver_and_process(tmp_path, session, ros_env):
    cdir = tmp_path / 'cal'
    cdir.mkdir()
    (cdir / 'sensor_1.yaml').write_bytes(random.Random(5).randbytes(2000))
    res = node('wimu_ros.nodes.driver', 'source:=sim', f'calibration_dir:={cdir}', env=ros_env)
    assert res.returncode == 2 and 'Traceback' not in res.stderr
    assert f'{cdir}/sensor_1.yaml: not a text file (byte' in res.stderr, res.stderr
    res = wimu('process', str(session), str(tmp_path / 'out'), '--calibration', str(cdir / 'sensor_1.yaml'))
    assert res.returncode == 2 and res.stderr.count('\n') == 1
    assert f'{cdir}/sensor_1.yaml: not a text file' in res.stderr and not (tmp_path / 'out').exists()
    (tmp_path / 'm.yaml').write_bytes(b'\xff\xfe' + os.urandom(300))
    res = wimu('process', str(session), str(tmp_path / 'out'), '--mounting', str(tmp_path / 'm.yaml'))
    assert res.returncode in (1, 2) and f'{tmp_path}/m.yaml: not a text file' in res.stderr, res.stderr


def test_fused_without_gyro_says_which_method_it_used(session, tmp_path):
    res = wimu('process', str(session), str(tmp_path / 'out'), '--method', 'fused')
    assert res.returncode == 0
    assert 'method fused: 80 of 80 orientations of forearm are ecompass (no usable gyroscope sample)' in res.stderr
    assert 'forearm 80 (80 as ecompass: no gyro)' in res.stderr
    plain = wimu('process', str(session), str(tmp_path / 'out2'), '--method', 'fused', '--from-raw')
    assert plain.returncode == 0 and 'as ecompass' in plain.stderr


def test_random_packets_make_no_phantom_sensors():
    """Random bytes over a SerialForwarder (no CRC there): packets of random node ids, even
    ones that decode with the layout, never become sensors; a real unknown sensor does."""
    rng = random.Random(9)
    core = DriverCore(DriverSettings.for_sensors({1: 'upper_arm', 2: 'forearm'}, rate_hz=20.0), WIMU)
    for _ in range(30000):
        core.feed_packet(rng.randbytes(rng.randrange(1, 40)), 1.0)
    for _ in range(5000):   # well formed: the right AM type and length, random ids and numbers
        pkt = WIMU.encode(rng.randrange(3, 65536), 0x80, rng.randrange(65536), -60,
                          [2048, 2048, 2048], [0, 0, 0])
        core.feed_packet(encode_am(pkt)[:], 1.0)
    assert sorted(core.sensors) == [1, 2]
    assert core.link_counts()['unconfirmed_node'] > 4000
    for n in range(6):
        core.feed_packet(encode_am(WIMU.encode(77, 0x80, 100 + n, -60, [2048] * 3, [0] * 3)), 2.0 + n)
    assert core.sensors[77] == 'sensor_77'
    assert core.summary().startswith('35006 packets; link:')


class ClosingSf:
    """A SerialForwarder that accepts, greets, sends a packet whose length byte says 255 and
    closes: counts the connections."""

    def __init__(self) -> None:
        self.sock = socket.create_server(('127.0.0.1', 0))
        self.port = self.sock.getsockname()[1]
        self.accepted: list[float] = []
        self.sock.settimeout(0.2)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except OSError:
                continue
            self.accepted.append(time.monotonic())
            with conn:
                try:
                    conn.sendall(SF_HANDSHAKE)
                    conn.recv(2)
                    conn.sendall(b'\xff' + bytes(range(20)))
                except OSError:
                    pass

    def close(self) -> None:
        self._stop.set()
        self.thread.join(5)
        self.sock.close()


def test_closing_serialforwarder_is_backed_off_and_its_cut_packets_counted(tmp_path, ros_env):
    server = ClosingSf()
    log = tmp_path / 'driver.log'
    proc = subprocess.Popen([sys.executable, '-m', 'wimu_ros.nodes.driver', '--ros-args', '-p', 'source:=sf',
                             '-p', f'sf_port:={server.port}'], env=ros_env, stdout=open(log, 'w'),
                            stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True)
    try:
        # five connections (the backoff's 0.5 + 1 + 2 + 4 s after the first), however long a
        # loaded machine takes for them
        end = time.monotonic() + 90
        while len(server.accepted) < 5 and time.monotonic() < end and proc.poll() is None:
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(20) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        server.close()
    out = log.read_text()
    # waits of 0.5, 1, 2, 4 s between connections, never shorter (a busy machine only makes
    # them longer; 5 % for reading two processes' clocks); the node was stopped before the
    # next one, 5 s later, unless stopping it took that long
    gaps = np.diff(server.accepted)
    assert len(server.accepted) in (5, 6) and np.all(gaps[:4] >= 0.95 * np.array([0.5, 1.0, 2.0, 4.0])), \
        (gaps, out)
    link_lines = [ln for ln in out.splitlines() if 'SerialForwarder 127.0.0.1' in ln]
    assert len(link_lines) <= 5, out   # connected, first cut packet, lost, up again, flapping
    assert f'{len(server.accepted)} truncated_frame' in out.splitlines()[-1], out


def test_live_fused_without_gyro_warns_once_naming_the_method_used(tmp_path, ros_env):
    """The simulated arm without gyroscopes through the real driver and orientation nodes."""
    logs = {n: tmp_path / f'{n}.log' for n in ('driver', 'orientation')}
    cmds = {'driver': ['wimu_ros.nodes.driver', '-p', 'source:=sim'],
            'orientation': ['wimu_ros.nodes.orientation', '-p', 'method:=fused']}
    procs = {n: subprocess.Popen([sys.executable, '-m', c[0], '--ros-args', *c[1:]], env=ros_env,
                                 stdout=open(logs[n], 'w'), stderr=subprocess.STDOUT, cwd=REPO,
                                 start_new_session=True) for n, c in cmds.items()}
    try:
        # both sensors' warnings (each comes once its rate is decided), then 2 s more in which
        # a repeated warning would show (and fail the count below)
        end = time.monotonic() + 60
        while time.monotonic() < end and logs['orientation'].read_text().count('method used: ecompass') < 2:
            time.sleep(0.2)
        time.sleep(2.0)
    finally:
        for p in procs.values():
            os.killpg(p.pid, signal.SIGINT)
        for p in procs.values():
            p.wait(20)
    out = logs['orientation'].read_text()
    warns = [ln for ln in out.splitlines() if 'method fused asked' in ln]
    # once per sensor, naming it
    assert sorted(w.split(']: ', 1)[1].split(':', 1)[0].lstrip('/') for w in warns) == ['wimu/forearm', 'wimu/upper_arm'], out
    assert all('[WARN]' in w and 'method used: ecompass' in w for w in warns)


def test_a_parameter_set_at_run_time_is_refused_not_silently_ignored(ros_env, tmp_path):
    """The nodes read their parameters once, at start: `ros2 param set` must say it does not
    apply (read only), not answer 'successful' and then report a value the node does not use."""
    import rclpy
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import GetParameters, SetParameters

    from conftest import seen_by, stop_process

    log = tmp_path / 'orientation.log'
    with open(log, 'w') as out:
        proc = subprocess.Popen([sys.executable, '-m', 'wimu_ros.nodes.orientation', '--ros-args',
                                 '-p', 'method:=ecompass'], env=ros_env, stdout=out,
                                stderr=subprocess.STDOUT, start_new_session=True, cwd=REPO)
    rclpy.init()
    try:
        n = rclpy.create_node('param_check')
        seen_by(n, '/wimu_orientation', 60, alive=lambda: proc.poll() is None)

        def call(client, request):
            assert client.wait_for_service(timeout_sec=30)
            for _ in range(5):      # Fast DDS may drop a first reply: ask again
                future = client.call_async(request)
                end = time.monotonic() + 5
                while not future.done() and time.monotonic() < end:
                    rclpy.spin_once(n, timeout_sec=0.05)
                if future.done():
                    return future.result()
                client.remove_pending_request(future)
            raise AssertionError('no reply')

        setter = n.create_client(SetParameters, '/wimu_orientation/set_parameters')
        getter = n.create_client(GetParameters, '/wimu_orientation/get_parameters')
        value = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value='fused')
        result = call(setter, SetParameters.Request(parameters=[Parameter(name='method', value=value)]))
        assert [r.successful for r in result.results] == [False]
        assert 'read-only' in result.results[0].reason, result.results[0].reason
        got = call(getter, GetParameters.Request(names=['method']))
        assert [v.string_value for v in got.values] == ['ecompass']
        n.destroy_node()
    finally:
        rclpy.shutdown()
        code = stop_process(proc)
    assert code == 0, log.read_text()


def test_the_shipped_config_warns_of_no_parameter_and_a_node_scoped_p_wins(ros_env, tmp_path):
    """The README's `--params-file config/wimu.yaml` for one node: its `/**` section's names
    (`method`, for orientation and joint_angles) are not 'unknown' to the driver, while a
    typo given with -p still is; a plain `-p source:=sim` loses to the file's wimu_driver
    section (ROS 2's rule), `-p wimu_driver:source:=sim` wins (what the README shows)."""
    def run(*params: str, until: str) -> tuple[int, str]:
        log = tmp_path / 'driver.log'
        with open(log, 'w') as out:
            proc = subprocess.Popen([sys.executable, '-m', 'wimu_ros.nodes.driver', '--ros-args',
                                     '--params-file', str(REPO / 'config' / 'wimu.yaml'), *params],
                                    env=ros_env, stdout=out, stderr=subprocess.STDOUT, cwd=REPO,
                                    start_new_session=True)
        try:
            end = time.monotonic() + 60
            while until not in log.read_text() and time.monotonic() < end and proc.poll() is None:
                time.sleep(0.1)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGINT)
            code = proc.wait(timeout=30)
        return code, log.read_text()

    # the file's wimu_driver section (source: serial, port: /dev/ttyUSB0) beats a plain -p
    code, text = run('-p', 'source:=sim', '-p', 'port:=/dev/nonexistent_tty', until='serial port')
    assert code == 0 and 'serial port /dev/ttyUSB0' in text and 'source sim' not in text, text
    code, text = run('-p', 'wimu_driver:source:=sim', '-p', 'stale_timout:=3.0', until='source sim')
    assert code == 0 and 'source sim: simulated arm' in text, text
    unknown = [ln.split(']: ', 1)[1] for ln in text.splitlines() if 'unknown parameter' in ln]
    assert unknown == ["unknown parameter 'stale_timout' ignored; did you mean 'stale_timeout'?"], text


def test_shared_file_parameters_are_those_of_sections_for_any_node(tmp_path):
    from wimu_ros.nodes.params import shared_file_parameters

    f = tmp_path / 'p.yaml'
    f.write_text('/**:\n  ros__parameters:\n    method: fused\n    sensors: ["1:a"]\n'
                 '/**/wimu_orientation:\n  ros__parameters:\n    metod: x\n'
                 '/left_arm/*:\n  ros__parameters:\n    side: left\n'
                 'wimu_driver:\n  ros__parameters:\n    prot: 1\n')
    argv = ['node', '--ros-args', '--params-file', str(f)]
    assert shared_file_parameters(argv) == {'method', 'sensors', 'side'}
    # a name also given with -p (plain or node-scoped) is warned when unknown
    assert shared_file_parameters(argv + ['-p', 'method:=paper', '-p', 'x:side:=r']) == {'sensors'}
    assert shared_file_parameters(['node', '--ros-args', '-p', 'method:=paper']) == set()
    bad = tmp_path / 'bad.yaml'
    bad.write_bytes(b'\xff\xfe: [')
    assert shared_file_parameters(['node', '--ros-args', '--params-file', str(bad)]) == set()


def test_a_launch_files_parameters_are_this_nodes_and_a_typo_there_is_warned(tmp_path):
    """launch_ros gives a Node's ``parameters=[{...}]`` as a temporary file ``launch_params_*``
    whose one section is ``/**`` (``Node._create_params_file_from_dict``): those names are meant
    for this node, as ``-p`` is, so one it does not declare (a typo in the launch file) is
    warned. (Before: taken for a shared file's, every launch-file typo silently ignored.)"""
    from wimu_ros.nodes.params import shared_file_parameters

    f = tmp_path / 'launch_params_k2v9q1'
    f.write_text('/**:\n  ros__parameters:\n    metod: fused\n    rate_hz: 100.0\n')
    assert shared_file_parameters(['node', '--ros-args', '--params-file', str(f)]) == set()
    shared = tmp_path / 'lab.yaml'  # a params file of the lab's own (launch's parameters=['lab.yaml'] too)
    shared.write_text(f.read_text())
    assert shared_file_parameters(['node', '--ros-args', '--params-file', str(shared), '--params-file', str(f)]) \
        == {'metod', 'rate_hz'}
