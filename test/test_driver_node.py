"""The driver node in its own process: a real pty or a real SerialForwarder on
loopback in, sensor topics, /diagnostics and a raw-packet bag out, with
injected link faults counted exactly."""
import os
import re
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import stop_process, wait_for
from wimu_ros.core import simulate
from wimu_ros.links.pty_sim import PtySimulator

RATE = 20.0


def start_driver(env, log_path, **params):
    cmd = [sys.executable, '-m', 'wimu_ros.nodes.driver', '--ros-args']
    for k, v in params.items():
        cmd += ['-p', f'{k}:={v}']
    log = open(log_path, 'w')
    return subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)




def stop(proc) -> int:
    return stop_process(proc)


class Listener:
    """Subscriber to the driver's outputs, spun by the test."""

    def __init__(self):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import Imu, MagneticField

        rclpy.init()
        self.node = rclpy.create_node('driver_check')
        self.imu = {'upper_arm': [], 'forearm': []}
        self.mag = {'upper_arm': [], 'forearm': []}
        self.diag = []
        for s in self.imu:
            self.node.create_subscription(Imu, f'/wimu/{s}/imu/data_raw', self.imu[s].append, 5000)
            self.node.create_subscription(MagneticField, f'/wimu/{s}/imu/mag', self.mag[s].append, 5000)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self.diag.append, 100)

    def spin(self, seconds=0.0):
        import rclpy
        end = time.monotonic() + seconds
        while True:
            rclpy.spin_once(self.node, timeout_sec=0.02)
            if time.monotonic() >= end:
                return

    def wait_matched(self, topic: str) -> None:
        """Until the driver's writers have matched this node's readers, so that nothing the
        driver publishes from now on is missed. This node's publisher count only says that
        it has matched the driver (reader side); a /diagnostics message from the driver says
        the driver has matched this node's /diagnostics reader, created after the sample
        readers and so announced after them over the (ordered, reliable) discovery."""
        assert wait_for(lambda: self.node.count_publishers(topic) > 0 and self.diag, 30, self.spin), \
            'driver not matched in 30 s'

    def counts(self) -> dict[str, int]:
        """Samples per sensor, when both its topics have as many; else -1 for it."""
        return {s: len(v) if len(v) == len(self.mag[s]) else -1 for s, v in self.imu.items()}

    def all_stale(self) -> bool:
        """The last diagnostics say both sensors are silent (STALE)."""
        return bool(self.diag) and all(self.status().get(s, (0,))[0] == 3 for s in self.imu)

    def status(self, k=-1):
        """{sensor name: (level, message, values)} of the k-th diagnostics message."""
        arr = self.diag[k]
        return {st.name.split(': ')[-1]: (st.level[0] if isinstance(st.level, bytes) else st.level,
                                          st.message, {kv.key: kv.value for kv in st.values})
                for st in arr.status}

    def close(self):
        import rclpy
        self.node.destroy_node()
        rclpy.shutdown()


@pytest.fixture
def listener(ros_env):
    lst = Listener()
    yield lst
    lst.close()


def test_serial_faults_diagnostics_and_raw_bag(tmp_path, ros_env, listener):
    faults = simulate.Faults(garbage_prob=0.08, bad_crc_prob=0.05, drop_prob=0.03,
                             weak_signal=((2.0, 6.0, -97.0),))  # 4 s of the 5 s RSSI window: WARNed at any phase
    session = simulate.simulate_session('static', duration=6.0, rate_hz=RATE, seed=7, faults=faults)
    good = {nid: sum(1 for w in session.wire if w.kind == 'frame' and w.node_id == nid) for nid in (1, 2)}
    injected = session.faults
    assert injected.garbage_bursts > 0 and injected.bad_crc > 0 and injected.dropped > 0

    pty = PtySimulator(session, realtime=True)
    raw_bag = tmp_path / 'raw'
    driver = start_driver(ros_env, tmp_path / 'driver.log', port=pty.port, stale_timeout=1.0,
                          rssi_warn_dbm=-85, raw_bag=str(raw_bag))
    try:
        log = lambda: (tmp_path / 'driver.log').read_text()  # noqa: E731
        assert wait_for(lambda: 'connected' in log(), 30, listener.spin), log()
        listener.wait_matched('/wimu/forearm/imu/data_raw')
        pty.start()
        assert pty.wait(timeout=30)
        # every good frame out, then > stale_timeout of silence after the last one: STALE
        assert wait_for(lambda: listener.counts() == {'upper_arm': good[1], 'forearm': good[2]}
                        and listener.all_stale(), 30, listener.spin), (listener.counts(), good)
    finally:
        code = stop(driver)
        pty.stop()
    out = (tmp_path / 'driver.log').read_text()
    assert code == 0, out

    # every good frame became exactly one sample on both topics; no others
    assert {s: len(v) for s, v in listener.imu.items()} == {'upper_arm': good[1], 'forearm': good[2]}
    assert {s: len(v) for s, v in listener.mag.items()} == {'upper_arm': good[1], 'forearm': good[2]}
    msg = listener.imu['forearm'][0]
    assert msg.header.frame_id == 'forearm'
    assert msg.orientation_covariance[0] == -1.0 and msg.angular_velocity_covariance[0] == -1.0
    acc = np.array([[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z]
                    for m in listener.imu['upper_arm']])
    assert abs(np.linalg.norm(acc.mean(axis=0)) - 9.81) < 0.3       # at rest: 1 g, m/s^2
    mag = np.array([[m.magnetic_field.x, m.magnetic_field.y, m.magnetic_field.z]
                    for m in listener.mag['upper_arm']])
    assert 35e-6 < np.linalg.norm(mag.mean(axis=0)) < 55e-6         # ~45 uT, in tesla

    # diagnostics at 1 Hz with exact counts
    assert len(listener.diag) >= 6
    final = listener.status()
    for nid, name in ((1, 'upper_arm'), (2, 'forearm')):
        level, message, values = final[name]
        assert int(values['packets received']) == good[nid]
        # lost = gaps in the packet numbers of what arrived (dropped and bad-CRC frames)
        numbers = session.raw[nid].packet_number[
            [i for i, t in enumerate(session.t) if any(
                w.kind == 'frame' and w.node_id == nid and w.t == t for w in session.wire)]]
        assert int(values['packets lost']) == int(numbers[-1] - numbers[0] + 1 - len(numbers)) > 0
        assert level == 3 and 'no packets' in message            # STALE after the silence
        link_rejects = sum(int(v) for k, v in values.items() if k.startswith('link: ')
                           and k != 'link: garbage_bytes')
        assert link_rejects == injected.garbage_bursts + injected.bad_crc
    # during the weak-signal window the sensors were WARNed for RSSI
    assert any('RSSI' in st[1] and st[0] == 1 for k in range(len(listener.diag))
               for st in listener.status(k).values())

    # the shutdown line carries the same counts
    line = re.search(r'shutdown: (\d+) good frames', out)
    assert line and int(line.group(1)) == good[1] + good[2]

    # the raw packets went to a bag as well, one per good frame
    from rosbags.highlevel import AnyReader
    from wimu_ros.bag.typestore import typestore
    with AnyReader([raw_bag], default_typestore=typestore()) as reader:
        counts = {}
        for conn, _, data in reader.messages():
            m = reader.deserialize(data, conn.msgtype)
            counts[m.node_id] = counts.get(m.node_id, 0) + 1
    assert counts == {1: good[1], 2: good[2]}


def test_serial_forwarder_source(tmp_path, ros_env, listener):
    from wimu_ros.links.sf_server import SfServer

    session = simulate.simulate_session('elevation', duration=3.0, rate_hz=RATE, seed=3)
    pty = PtySimulator(session, realtime=True)
    server = SfServer(('serial', pty.port, 115200), host='127.0.0.1', port=0)
    server.start()
    assert server.link.wait_connected(10)
    driver = start_driver(ros_env, tmp_path / 'driver.log', source='sf', sf_host='127.0.0.1',
                          sf_port=server.address[1], expected_sensors=3)
    try:
        log = lambda: (tmp_path / 'driver.log').read_text()  # noqa: E731
        assert wait_for(lambda: 'connected' in log(), 30, listener.spin), log()
        listener.wait_matched('/wimu/upper_arm/imu/data_raw')
        pty.start()
        assert pty.wait(timeout=30)
        n = len(session.t)
        assert wait_for(lambda: listener.counts() == {'upper_arm': n, 'forearm': n}, 30, listener.spin), \
            listener.counts()
    finally:
        code = stop(driver)
        pty.stop()
        server.stop()
    out = (tmp_path / 'driver.log').read_text()
    assert code == 0, out
    # expected_sensors 3 with two in the network: one WARN, once
    assert len(re.findall(r'WARN.*expected_sensors 3: [0-2] heard after 2 s', out)) == 1, out
    n = len(session.t)
    assert len(listener.imu['upper_arm']) == n and len(listener.imu['forearm']) == n
    # the decoded accelerometer follows the simulated truth (specific force, m/s^2)
    truth = session.truth_si[1].accel
    got = np.array([[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z]
                    for m in listener.imu['upper_arm']])
    assert np.sqrt(np.mean((got - truth) ** 2)) < 0.35


def test_expected_sensors_counts_from_the_link_start_not_from_building_the_node(monkeypatch, ros_env, capfd):
    """Building the driver takes seconds on a busy machine (imports, the type store): the
    expected_sensors WARN ('0 heard after 2 s') must not fire when the link has only just
    started and both sensors are streaming."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from wimu_ros.bag import cdr_fast
    from wimu_ros.nodes.driver import DriverNode

    session = simulate.simulate_session('static', duration=30.0, rate_hz=RATE, seed=2)
    pty = PtySimulator(session, realtime=True).start()
    real = cdr_fast.SampleOut
    slow = []

    def slow_sample_out(frame_id):          # node building as slow as under load: 2.5 s
        if not slow:
            slow.append(time.sleep(2.5))
        return real(frame_id)
    monkeypatch.setattr(cdr_fast, 'SampleOut', slow_sample_out)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = None
    try:
        node = DriverNode(context=ctx, parameter_overrides=[
            Parameter('port', value=pty.port), Parameter('stale_timeout', value=2.0)])
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        linked = time.time()
        # both sensors heard, and three diagnostics ticks past the 2 s after the link started
        assert wait_for(lambda: all(h.packets > 0 for h in node.core.health.values())
                        and time.time() - linked > 3.5, 60, lambda: ex.spin_once(timeout_sec=0.05))
        assert slow and len(node.core.health) == 2
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
        rclpy.shutdown(context=ctx)
        pty.stop()
    err = capfd.readouterr().err
    assert 'expected_sensors' not in err, err
