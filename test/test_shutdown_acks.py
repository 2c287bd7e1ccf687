"""At shutdown a node waits (bounded) for its reliable subscribers to acknowledge what it
published (nodes.params.flush_nodes, nodes.qos.wait_for_acks): a subscriber seconds
behind when the driver stops still gets every sample. Real processes over DDS, a real pty."""
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from conftest import seen_by, stop_process, wait_for
from wimu_ros.core.framing import frame_am
from wimu_ros.core.layout import PacketDecoder
from wimu_ros.links.pty_sim import PtySimulator

N = 200  # samples per sensor: under the driver's queue depth (1000), so none is overwritten
TOPICS = [f'/wimu/{s}/imu/{t}' for s in ('upper_arm', 'forearm') for t in ('data_raw', 'mag')]

SUBSCRIBER = r'''
import json, sys, time
sys.path.insert(0, sys.argv[1])
import rclpy
from conftest import seen_by
from sensor_msgs.msg import Imu, MagneticField
from wimu_ros.nodes.qos import QOS

rclpy.init()
node = rclpy.create_node('slow_subscriber')
counts = {t: 0 for t in sys.argv[2:]}

def counter(topic):
    def take(msg):
        counts[topic] += 1
    return take

for t in counts:
    node.create_subscription(Imu if t.endswith('data_raw') else MagneticField, t, counter(t), QOS)
seen_by(node, '/wimu_driver', timeout=60.0)
print('ready', flush=True)
last, said = None, 0.0
while True:
    rclpy.spin_once(node, timeout_sec=0.1)
    if counts != last and time.monotonic() - said > 0.25:
        last, said = dict(counts), time.monotonic()
        print(json.dumps(last), flush=True)
'''


def burst_items():
    """N WIMU frames of each of sensors 1 and 2, interleaved, 20 frames a write."""
    dec = PacketDecoder.from_config()
    frames = [frame_am(dec.encode(node, 0x81, n, -60, [2048, 2048, 2048 + 400], [580, -1160, 290],
                                  [1843, 1843, 1843])) for n in range(1, N + 1) for node in (1, 2)]
    return [(0.0, b''.join(frames[i:i + 20])) for i in range(0, len(frames), 20)]


class Lines:
    """A process's stdout lines, read by a thread."""

    def __init__(self, proc):
        self.q: queue.Queue = queue.Queue()
        self.last = None
        threading.Thread(target=self._read, args=(proc.stdout,), daemon=True).start()

    def _read(self, stream):
        for line in stream:
            self.q.put(line.strip())

    def take(self) -> None:
        while True:
            try:
                self.last = self.q.get_nowait()
            except queue.Empty:
                return


def spin(node, seconds: float = 0.1) -> None:
    """Take every message that comes in ``seconds``."""
    import rclpy
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.01)


@pytest.mark.parametrize('cpu_hog', [False, True], ids=['idle', 'beside_a_cpu_hog'])
def test_a_subscriber_behind_at_stop_gets_every_sample(tmp_path, ros_env, cpu_hog):
    """The slow subscriber (its own process) is stopped (SIGSTOP: a loaded machine) while the
    driver publishes N samples of two sensors; the driver is told to stop (SIGINT) once this
    test's own subscriber has all of them, and the slow one resumes: it gets all 4 x N, as
    the driver waits for its acknowledgements (without the wait it got none: 0 of 4 x 100
    and of 4 x 500 in two runs; the writer went before it could send them again)."""
    import rclpy
    from sensor_msgs.msg import Imu, MagneticField
    from wimu_ros.nodes.qos import QOS

    hog = subprocess.Popen([sys.executable, '-c', 'while 1: pass']) if cpu_hog else None
    pty = PtySimulator(burst_items(), realtime=False)
    log = open(tmp_path / 'driver.log', 'w')
    driver = subprocess.Popen([sys.executable, '-m', 'wimu_ros.nodes.driver', '--ros-args', '-p',
                               f'port:={pty.port}', '-p', 'rate_hz:=100.0'], env=ros_env, stdout=log,
                              stderr=subprocess.STDOUT, start_new_session=True)
    slow = subprocess.Popen([sys.executable, '-c', SUBSCRIBER, str(Path(__file__).parent)] + TOPICS,
                            env=ros_env, stdout=subprocess.PIPE, text=True, start_new_session=True)
    lines = Lines(slow)
    rclpy.init()
    node = rclpy.create_node('fast_subscriber')
    got = {t: [] for t in TOPICS}
    try:
        for t in TOPICS:
            node.create_subscription(Imu if t.endswith('data_raw') else MagneticField, t, got[t].append, QOS)
        seen_by(node, '/wimu_driver', timeout=60.0, alive=lambda: driver.poll() is None)
        assert wait_for(lambda: (lines.take(), lines.last)[1] is not None, 60.0), 'slow subscriber not ready'
        os.killpg(slow.pid, signal.SIGSTOP)
        pty.start()
        assert wait_for(lambda: all(len(v) >= N for v in got.values()), 60.0, lambda: spin(node)), \
            {t: len(v) for t, v in got.items()}
        assert {t: len(v) for t, v in got.items()} == {t: N for t in TOPICS}
        os.killpg(driver.pid, signal.SIGINT)
        os.killpg(slow.pid, signal.SIGCONT)
        assert driver.wait(timeout=30) == 0
        want = {t: N for t in TOPICS}
        assert wait_for(lambda: (lines.take(), lines.last)[1] != 'ready'
                        and json.loads(lines.last) == want, 120.0), \
            (lines.last, (tmp_path / 'driver.log').read_text()[-600:])
        # (the driver may still have warned 'not acknowledged': the subscriber acknowledges at
        # the next heartbeat, which can come after the last repaired sample and the 5 s)
        assert 'shutdown: 400 good frames' in (tmp_path / 'driver.log').read_text()
    finally:
        if slow.poll() is None:
            os.killpg(slow.pid, signal.SIGCONT)
        stop_process(slow)
        stop_process(driver)
        pty.stop()
        node.destroy_node()
        rclpy.shutdown()
        if hog is not None:
            hog.kill()
            hog.wait()
