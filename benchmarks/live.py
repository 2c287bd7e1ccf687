#!/usr/bin/env python3
"""Live pipeline benchmark: latency, loss, CPU and memory per node over DDS.

For each sensors x rate configuration a simulated base station (a plain
Python process of this file, ``--writer``: ``PtySimulator`` on a session of
``core.simulate``) writes real-time TinyOS frames to a pty; the ``driver``
(``source: serial`` on that pty), ``orientation`` (all sensors) and
``joint_angles`` nodes run as their own processes over DDS (localhost, the
domain in ROS_DOMAIN_ID). This process subscribes (raw CDR, no
deserialisation) to ``/arm/joint_states``, every ``/wimu/<name>/imu/data``
and ``/diagnostics``.

Measured per run:

- latency = DDS reception time of a message in this process (the RMW's
  ``received_timestamp``, so the monitor's own executor lag is not counted)
  minus its header stamp, which is the driver's host receive time of the
  sample that caused it. ``joint_states`` and ``imu_data`` (every sensor,
  pooled) p50 / p99 / max in ms. The first ``WARMUP_S`` of stamps are left out.
- ``from_write``: the same, but from the instant the simulator wrote the
  sample's frames to the pty: also counts bytes waiting in the pty for a busy
  driver (matched by order per sensor; only where nothing was lost).
- loss: frames written by the simulator minus samples the driver decoded
  (its /diagnostics 'samples received'), and minus imu/data messages that
  reached this process. When the pty stayed full (``overflow_bytes`` > 0, the
  table says ``ovf``) the simulator dropped bytes and counts only whole
  chunks as written, so these two are approximate.
- CPU per process (percent of one core): utime + stime from /proc/<pid>/stat
  over the writing window; RSS (VmRSS) before and after, peak (VmHWM).

- CPU per 1000 samples/s: each process's CPU % divided by the samples per
  second of the configuration (thousands): what a node costs per unit of load.

A configuration passes with zero loss everywhere and joint-state p99 < 20 ms.
``--scale`` steps through SCALE_STEPS and reports the largest passing one
(by samples per second). Full runs then add BUSY_STEPS with a CPU-bound process
(``HOG``, started by this benchmark) keeping one core busy, and LAB_STEPS with
the ``lab`` node. Goals (reported, not asserted): 16 x 100 Hz passes; 8 x 100 Hz
passes beside the busy process; the lab node passes 32 x 100 Hz.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Optional

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

PAPER = (2, 20.0)
SCALE_STEPS = ((2, 20.0), (2, 100.0), (4, 100.0), (8, 100.0), (12, 100.0), (16, 100.0), (20, 100.0),
               (16, 200.0))
GOAL = (16, 100.0)
P99_LIMIT_MS = 20.0
WARMUP_S = 1.0
STOP_GRACE_S = 2.0
DRAIN_QUIET_S = 0.7
FOREIGN_WAIT_S = 25.0
"""How long a run waits for publishers outside it to leave the domain (a killed process
stays in the DDS graph until its lease, 20 s by default, ends)."""
NODES = ('driver', 'orientation', 'joint_angles')
LAB_STEPS = ((2, 20.0), (4, 100.0), (16, 100.0), (32, 100.0))
BUSY_STEPS = ((8, 100.0),)
BUSY_GOAL = (8, 100.0)
LAB_GOAL = (32, 100.0)
"""Issue 16's other goals: 8 x 100 Hz passing beside the CPU-bound process; the lab node at
32 x 100 Hz with zero loss (its latency is reported, not part of this goal)."""
HOG = 'while True: pass'
"""The CPU-bound process of the BUSY_STEPS runs: one core busy in plain Python."""
CLK_TCK = os.sysconf('SC_CLK_TCK')


# --------------------------------------------------------------------------- /proc

def cpu_seconds(pid: int) -> float:
    """utime + stime of a process, seconds."""
    with open(f'/proc/{pid}/stat') as f:
        fields = f.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # fields 14 and 15 of stat(5)


def memory_kib(pid: int) -> dict[str, int]:
    """VmRSS and VmHWM of a process, KiB."""
    out = {}
    with open(f'/proc/{pid}/status') as f:
        for line in f:
            key, _, value = line.partition(':')
            if key in ('VmRSS', 'VmHWM'):
                out[key] = int(value.split()[0])
    return out


def has_open(pid: int, path: str) -> bool:
    """True if process ``pid`` has ``path`` open."""
    fd_dir = Path(f'/proc/{pid}/fd')
    try:
        return any(os.path.realpath(fd_dir / fd) == path for fd in os.listdir(fd_dir))
    except OSError:
        return False


def stats_ms(values_ns: list[int]) -> dict[str, float]:
    """count, p50, p99, max (ms) of nanosecond values."""
    if not values_ns:
        return {'count': 0, 'p50_ms': float('nan'), 'p99_ms': float('nan'), 'max_ms': float('nan')}
    a = np.asarray(values_ns, dtype=float) / 1e6
    return {'count': int(a.size), 'p50_ms': float(np.percentile(a, 50)),
            'p99_ms': float(np.percentile(a, 99)), 'max_ms': float(a.max())}


def summarise_stacks(text: str, top: int = 10) -> dict:
    """py-spy raw output (``frame;frame;... count`` lines) -> own and inclusive shares.

    Own = the innermost frame; inclusive = every function on the stack, once per stack.
    Functions are ``name (file)``, the line number dropped.
    """
    own: dict[str, int] = defaultdict(int)
    incl: dict[str, int] = defaultdict(int)
    total = 0
    for line in text.splitlines():
        stack, _, count = line.rpartition(' ')
        if not stack or not count.isdigit():
            continue
        n = int(count)
        total += n
        frames = [f.rsplit(':', 1)[0] + ')' if ':' in f else f for f in stack.split(';')]
        own[frames[-1]] += n
        for f in set(frames):
            incl[f] += n

    def share(d: dict[str, int]) -> list[dict]:
        return [{'function': f, 'percent': 100.0 * c / total}
                for f, c in sorted(d.items(), key=lambda kv: -kv[1])[:top]]
    return {'samples': total, 'own': share(own) if total else [],
            'inclusive': share({f: c for f, c in incl.items() if 'wimu_ros/' in f and not
                                f.startswith(('<module>', 'main ', 'run_node '))}) if total else []}


# --------------------------------------------------------------------------- writer process

def sensor_names(n: int) -> dict[int, str]:
    """Node id -> name of the simulator's default sensors."""
    from wimu_ros.core.simulate import default_sensors
    return {s.node_id: s.name for s in default_sensors(n)}


def writer_main(sensors: int, rate: float, duration: float, out: str) -> int:
    """The simulated base station: print the pty path, write on 'go', report on stdout's file."""
    from wimu_ros.core.simulate import simulate_session
    from wimu_ros.links.pty_sim import PtySimulator

    session = simulate_session('free', duration, rate, sensors, seed=3)
    write_times: list[float] = []
    sim = PtySimulator(session.ticks(), realtime=True, on_write=lambda item: write_times.append(time.time()))
    print(sim.port, flush=True)
    if sys.stdin.readline().strip() != 'go':
        return 1
    start = time.time()
    sim.start()
    sim.wait()
    if sim.error is not None:
        print(f'writer: {sim.error!r}', file=sys.stderr)
        return 1
    Path(out).write_text(json.dumps({
        'start': start, 'ticks': len(session.t), 'frames_written': sim.frames_written,
        'bytes_written': sim.bytes_written, 'overflow_bytes': sim.overflow_bytes,
        'write_times': write_times}))
    sys.stdin.readline()  # keep the pty open until the harness is done
    sim.stop()
    return 0


# --------------------------------------------------------------------------- monitor

def _stamp_ns(data: bytes) -> int:
    """Header stamp of a serialised message that starts with std_msgs/Header (CDR)."""
    fmt = '<iI' if data[1] == 1 else '>iI'
    sec, nsec = struct.unpack_from(fmt, data, 4)
    return sec * 1_000_000_000 + nsec


def driver_counts(statuses, sensors: dict[int, str]) -> dict[str, int]:
    """'samples received' per sensor from one DiagnosticArray's statuses, only from the
    statuses of this run's driver: named ``wimu_driver: <name>`` (default namespace) with
    hardware_id ``node <id>`` for a sensor of ``sensors`` (node id -> name).

    /diagnostics is shared by every node of the DDS domain: an orientation node with
    constraints (statuses without 'samples received') or another driver (the same sensor
    names, its own counts) publishing there must not stand for this run's driver.
    """
    wanted = {(f'wimu_driver: {name}', f'node {nid}'): name for nid, name in sensors.items()}
    out = {}
    for st in statuses:
        name = wanted.get((st.name, st.hardware_id))
        if name is None:
            continue
        values = {kv.key: kv.value for kv in st.values}
        if 'samples received' in values:
            out[name] = int(values['samples received'])
    return out


TAKE_EVERY_S = 0.01
"""The monitor takes what its sample subscriptions hold this often (``Monitor._spin``)."""


class Monitor:
    """Raw subscriptions: per topic a list of (stamp_ns, received_ns); per sensor the driver's
    latest 'samples received' (``driver_counts``) and when it came.

    The sample topics (every ``imu/data``, ``joint_states``) are on a node of their own that no
    executor spins: a thread takes everything they hold every TAKE_EVERY_S (``take_message``
    until empty), with no executor wait-set rebuild and no callback per message. The DDS reader
    stamps each sample as it arrives (the RMW's ``received_timestamp``), so when it is taken does
    not change the latency measured; its queue (QOS: depth 1000) holds seconds of any topic.
    ``/diagnostics`` (1 Hz) goes through a SingleThreadedExecutor as a message object.
    """

    def __init__(self, sensors: dict[int, str]):
        names = list(sensors.values())
        self.sensors = dict(sensors)
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import Imu, JointState

        from wimu_ros.nodes.qos import DIAGNOSTICS_QOS, QOS

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node('wimu_bench_monitor', context=self.context)
        self.take_node = rclpy.create_node('wimu_bench_monitor_samples', context=self.context)
        qos = QOS   # the nodes' own (nodes/qos.py)
        self.lock = threading.Lock()
        self.data: dict[str, list[tuple[int, int]]] = defaultdict(list)
        self.topics = ['/arm/joint_states'] + [f'/wimu/{n}/imu/data' for n in names]
        self.subs = [(topic, self.take_node.create_subscription(
            JointState if topic.startswith('/arm') else Imu, topic, lambda *_: None, qos, raw=True))
            for topic in self.topics]
        self.samples: dict[str, tuple[float, int]] = {}
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, DIAGNOSTICS_QOS)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._spin, daemon=True),
                         threading.Thread(target=self._spin_diagnostics, daemon=True)]
        for t in self._threads:
            t.start()

    def _spin(self) -> None:
        """Take every sample subscription until empty, every TAKE_EVERY_S."""
        while True:
            stop = self._stop.wait(TAKE_EVERY_S)
            for topic, sub in self.subs:
                rows = []
                with sub.handle:
                    take = sub.handle.take_message
                    msg_type = sub.msg_type
                    while (got := take(msg_type, True)) is not None:
                        data, info = got
                        rows.append((_stamp_ns(data), info['received_timestamp']))
                if rows:
                    with self.lock:
                        self.data[topic] += rows
            if stop:
                return

    def _spin_diagnostics(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def _on_diag(self, msg) -> None:
        now = time.time()
        counts = driver_counts(msg.status, self.sensors)
        with self.lock:
            self.samples.update({name: (now, n) for name, n in counts.items()})

    def counts(self) -> dict[str, int]:
        with self.lock:
            return {t: len(self.data[t]) for t in self.topics}

    def ready(self, names: list[str], lab: bool = False) -> bool:
        """Every node's endpoints are visible in the graph (the lab node's stages call each
        other directly: only its publishers)."""
        n = self.node
        if n.count_publishers('/arm/joint_states') < 1:
            return False
        for name in names:
            if n.count_publishers(f'/wimu/{name}/imu/data_raw') < 1 or \
                    (not lab and n.count_subscribers(f'/wimu/{name}/imu/data_raw') < 1) or \
                    n.count_publishers(f'/wimu/{name}/imu/data') < 1:
                return False
        return all(n.count_subscribers(f'/wimu/{name}/imu/data') >= (1 if lab else 2) for name in names[:2])

    def foreign(self, names: list[str]) -> list[str]:
        """Topics with more publishers than this run's processes make: a process outside the run
        in the same DDS domain (another engineer's, or a second benchmark) adds its messages to
        the counts (two benchmarks in one domain read 2720 imu/data messages too many at
        16 x 100 Hz; one /diagnostics message of another node, read as the driver's, made every
        sample look lost)."""
        n = self.node
        mine = {'/arm/joint_states': 1, '/diagnostics': 1}
        for name in names:
            mine[f'/wimu/{name}/imu/data'] = 1
        return [f'{t} ({n.count_publishers(t)} publishers)' for t, k in mine.items() if n.count_publishers(t) > k]

    def driver_samples(self, after: float, timeout: float = 5.0) -> Optional[dict[str, int]]:
        """The driver's 'samples received' per sensor, each from a /diagnostics message received
        after ``after``; None when some sensor's did not come within ``timeout`` s."""
        deadline = time.time() + timeout
        while time.time() < deadline:
            with self.lock:
                fresh = {name: n for name, (t, n) in self.samples.items() if t > after}
            if len(fresh) == len(self.sensors):
                return fresh
            time.sleep(0.1)
        return None

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self.executor.shutdown()
        self.take_node.destroy_node()
        self.node.destroy_node()
        self.context.try_shutdown()


# --------------------------------------------------------------------------- one run

def node_cmd(module: str, params: dict) -> list[str]:
    from wimu_ros.commands.demo import node_cmd as demo_node_cmd
    return demo_node_cmd(module, params)


class LiveRun:
    """Processes of one configuration; ``measure()`` returns the result dict."""

    def __init__(self, sensors: int, rate: float, duration: float, workdir: Path, env: dict,
                 profile: bool = False, lab: bool = False):
        self.sensors, self.rate, self.duration = sensors, rate, duration
        self.profile = profile
        self.lab = lab
        self.nodes = ('lab',) if lab else NODES
        self.workdir, self.env = workdir, env
        self.names = sensor_names(sensors)
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: list = []
        self.killed: list[str] = []  # did not end within STOP_GRACE_S of SIGINT

    def _popen(self, name: str, cmd: list[str], **kw) -> subprocess.Popen:
        log = open(self.workdir / f'{name}.log', 'w')
        self.logs.append(log)
        p = subprocess.Popen(cmd, env=self.env, stderr=log, start_new_session=True, **kw)
        self.procs[name] = p
        return p

    def log(self, name: str) -> str:
        path = self.workdir / f'{name}.log'
        return path.read_text()[-3000:] if path.exists() else ''

    def _check_alive(self) -> None:
        for name, p in self.procs.items():
            if p.poll() is not None:
                raise RuntimeError(f'{name} exited with {p.returncode}:\n{self.log(name)}')

    def start(self, timeout: float = 40.0) -> 'Monitor':
        result_file = self.workdir / 'writer.json'
        w = self._popen('simulator', [sys.executable, str(Path(__file__).resolve()), '--writer',
                                      '--sensors', str(self.sensors), '--rate', str(self.rate),
                                      '--duration', str(self.duration), '--out', str(result_file)],
                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        port = w.stdout.readline().strip()
        if not port:
            raise RuntimeError(f'simulator gave no port:\n{self.log("simulator")}')
        self.port = port
        entries = [f'{nid}:{name}' for nid, name in self.names.items()]
        driver = dict(source='serial', port=port, rate_hz=self.rate, sensors=entries,
                      expected_sensors=self.sensors)
        if self.lab:  # -p applies to all three nodes of the one process
            self._popen('lab', node_cmd('wimu_ros.nodes.lab', dict(driver, method='ecompass')),
                        stdout=subprocess.DEVNULL)
        else:
            self._popen('driver', node_cmd('wimu_ros.nodes.driver', driver), stdout=subprocess.DEVNULL)
            self._popen('orientation', node_cmd('wimu_ros.nodes.orientation', dict(
                sensors=entries, rate_hz=self.rate, method='ecompass')), stdout=subprocess.DEVNULL)
            self._popen('joint_angles', node_cmd('wimu_ros.nodes.joint_angles', dict(method='ecompass')),
                        stdout=subprocess.DEVNULL)
        monitor = Monitor(self.names)
        deadline = time.monotonic() + timeout
        reader = self.procs[self.nodes[0]].pid
        while not (has_open(reader, os.path.realpath(port)) and monitor.ready(list(self.names.values()), self.lab)):
            self._check_alive()
            if time.monotonic() > deadline:
                monitor.close()
                raise RuntimeError(f'pipeline not ready after {timeout:.0f} s:\n{self.log(self.nodes[0])}')
            time.sleep(0.1)
        time.sleep(1.5)  # let every pair of endpoints finish matching
        # a killed process of the run before stays in the graph until its DDS lease ends
        lease_end = time.monotonic() + FOREIGN_WAIT_S
        while (foreign := monitor.foreign(list(self.names.values()))) and time.monotonic() < lease_end:
            time.sleep(0.5)
        if foreign:
            monitor.close()
            raise RuntimeError(f'domain {self.env["ROS_DOMAIN_ID"]} has publishers outside this run: '
                               f'{", ".join(foreign)}; use a ROS_DOMAIN_ID of your own')
        return monitor

    busy = False
    """Run beside a CPU-bound process (HOG) that keeps one core busy."""

    def measure(self) -> dict:
        # a session of its own, as the nodes: with autogroup scheduling it competes with
        # them as one more program would, not inside the harness's group beside the monitor
        hog = subprocess.Popen([sys.executable, '-c', HOG], start_new_session=True) if self.busy else None
        try:
            try:
                monitor = self.start()
            except BaseException:
                self.stop()  # a pipeline that never got ready: its processes end too
                raise
            try:
                res = self._measure(monitor)
            finally:
                monitor.close()
                self.stop()
        finally:
            if hog is not None:
                hog.kill()
                hog.wait()
        res['killed_after_sigint'] = self.killed
        res['busy'] = self.busy
        return res

    def _measure(self, monitor: Monitor) -> dict:
        pids = {n: self.procs[n].pid for n in ('simulator',) + self.nodes}
        rss_start = {n: memory_kib(pid)['VmRSS'] for n, pid in pids.items()}
        cpu0 = {n: cpu_seconds(pid) for n, pid in pids.items()}
        self_cpu0 = time.process_time()
        t0 = time.time()
        writer = self.procs['simulator']
        writer.stdin.write('go\n')
        writer.stdin.flush()
        spies = self._start_profilers(pids) if self.profile else {}
        result_file = self.workdir / 'writer.json'
        deadline = time.monotonic() + self.duration * 3 + 30
        names, foreign, next_check = list(self.names.values()), [], 0.0
        while not result_file.exists():
            self._check_alive()
            if time.monotonic() > deadline:
                raise RuntimeError('simulator did not finish writing')
            if time.monotonic() > next_check:  # a process outside the run may come at any time
                foreign = foreign or monitor.foreign(names)
                next_check = time.monotonic() + 0.5
            time.sleep(0.05)
        wall = time.time() - t0
        cpu = {n: 100.0 * (cpu_seconds(pid) - cpu0[n]) / wall for n, pid in pids.items()}
        cpu['monitor'] = 100.0 * (time.process_time() - self_cpu0) / wall
        written = json.loads(result_file.read_text())
        # drain: wait until nothing new arrives for DRAIN_QUIET_S
        last, quiet = monitor.counts(), time.monotonic()
        while time.monotonic() - quiet < DRAIN_QUIET_S and time.monotonic() < deadline:
            time.sleep(0.2)
            now = monitor.counts()
            if now != last:
                last, quiet = now, time.monotonic()
        driver_samples = monitor.driver_samples(after=time.time() + 0.05)
        foreign = foreign or monitor.foreign(names)
        if foreign:
            raise RuntimeError(f'domain {self.env["ROS_DOMAIN_ID"]}: publishers outside this run appeared: '
                               f'{", ".join(foreign)}; the counts are not this run\'s')
        mem = {n: memory_kib(pid) for n, pid in pids.items() if n != 'simulator'}
        with monitor.lock:
            data = {t: list(v) for t, v in monitor.data.items()}
        res = self._result(written, driver_samples, data, cpu, rss_start, mem, wall)
        if spies:
            res['profile'] = {n: self._profile_result(n, p) for n, p in spies.items()}
        return res

    def _start_profilers(self, pids: dict[str, int]) -> dict[str, subprocess.Popen]:
        """py-spy on each node for the writing window (raw collapsed stacks, all threads)."""
        spy = Path(sys.executable).with_name('py-spy')  # installed with pip into the same environment
        return {n: subprocess.Popen(
            [str(spy), 'record', '--pid', str(pids[n]), '--duration', str(max(1, int(self.duration))),
             '--rate', '200', '--nonblocking', '--format', 'raw', '--output',
             str(self.workdir / f'{n}.spy')], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            for n in self.nodes}

    def _profile_result(self, name: str, proc: subprocess.Popen) -> dict:
        try:
            proc.wait(timeout=self.duration + 20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        path = self.workdir / f'{name}.spy'
        return summarise_stacks(path.read_text()) if path.exists() else {'error': 'py-spy wrote nothing'}

    def _result(self, written: dict, driver_samples: Optional[dict], data: dict, cpu: dict,
                rss_start: dict, mem: dict, wall: float) -> dict:
        ticks = written['ticks']
        frames = written['frames_written']
        names = list(self.names.values())
        skip_before = int((written['start'] + WARMUP_S) * 1e9)
        write_ns = np.asarray(written['write_times'], dtype=float) * 1e9
        imu_lat, imu_from_write = [], []
        tick_of_stamp: dict[int, int] = {}
        received = {}
        for name in names:
            rows = data.get(f'/wimu/{name}/imu/data', [])
            received[name] = len(rows)
            imu_lat += [r - s for s, r in rows if s >= skip_before]
            if len(rows) == ticks and len(write_ns) == ticks:
                for j, (s, r) in enumerate(rows):
                    tick_of_stamp[s] = j
                    if s >= skip_before:
                        imu_from_write.append(r - int(write_ns[j]))
        joints = data.get('/arm/joint_states', [])
        joint_lat = [r - s for s, r in joints if s >= skip_before]
        joint_from_write = [r - int(write_ns[tick_of_stamp[s]]) for s, r in joints
                            if s >= skip_before and s in tick_of_stamp]
        decoded = sum(driver_samples.values()) if driver_samples is not None else None
        lost_driver = None if decoded is None else frames - decoded
        lost_pipeline = frames - sum(received.values())
        joint = stats_ms(joint_lat)
        ok = (lost_driver == 0 and lost_pipeline == 0 and written['overflow_bytes'] == 0
              and frames == ticks * self.sensors and joint['p99_ms'] < P99_LIMIT_MS)
        return {
            'sensors': self.sensors, 'rate_hz': self.rate, 'duration_s': self.duration,
            'processes': 'lab' if self.lab else 'nodes',
            'samples_per_s': self.sensors * self.rate, 'window_s': wall, 'load_average': os.getloadavg(),
            'frames_written': frames, 'frames_expected': ticks * self.sensors,
            'overflow_bytes': written['overflow_bytes'], 'bytes_per_s': written['bytes_written'] / wall,
            'driver_samples': decoded, 'lost_driver': lost_driver,
            'imu_data_received': sum(received.values()), 'lost_pipeline': lost_pipeline,
            'joint_states_received': len(joints),
            'latency': {'joint_states': joint, 'imu_data': stats_ms(imu_lat)},
            'from_write': {'joint_states': stats_ms(joint_from_write), 'imu_data': stats_ms(imu_from_write)},
            'cpu_percent': cpu,
            'cpu_percent_per_1000_samples_per_s': {n: v / (self.sensors * self.rate / 1000.0)
                                                   for n, v in cpu.items()},
            'memory_kib': {n: {'rss_start': rss_start[n], 'rss_end': m['VmRSS'], 'peak': m['VmHWM']}
                           for n, m in mem.items()},
            'passed': bool(ok),
        }

    def stop(self) -> None:
        w = self.procs.get('simulator')
        if w is not None and w.poll() is None and w.stdin:
            try:
                w.stdin.write('stop\n')
                w.stdin.flush()
            except OSError:
                pass
        for p in self.procs.values():
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGINT)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + STOP_GRACE_S
        for name, p in self.procs.items():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.killed.append(name)
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        for log in self.logs:
            log.close()


def bench_env() -> dict:
    """DDS on this machine only, in ROS_DOMAIN_ID if set, else a random domain 10..99."""
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.setdefault('ROS_DOMAIN_ID', str(random.randint(10, 99)))
    env.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    env['PYTHONUNBUFFERED'] = '1'
    env['PYTHONPATH'] = str(REPO) + os.pathsep + env.get('PYTHONPATH', '')
    os.environ.update({k: env[k] for k in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID',
                                           'RMW_IMPLEMENTATION')})
    return env


def run_config(sensors: int, rate: float, duration: float, env: Optional[dict] = None,
               profile: bool = False, lab: bool = False, busy: bool = False) -> dict:
    """One configuration in fresh processes (``profile``: py-spy on each; ``lab``: the one-process
    node; ``busy``: beside a CPU-bound process, HOG)."""
    env = env or bench_env()
    with tempfile.TemporaryDirectory(prefix='wimu-bench-live-') as tmp:
        live_run = LiveRun(sensors, rate, duration, Path(tmp), env, profile, lab)
        live_run.busy = busy
        return live_run.measure()


def _attempt(sensors: int, rate: float, duration: float, env: dict, lab: bool = False,
             busy: bool = False) -> dict:
    """run_config, with a failure to run reported as a row."""
    what = ('lab node' if lab else 'three nodes') + (', one core kept busy' if busy else '')
    print(f'live: {sensors} sensors x {rate:g} Hz, {what}, {duration:g} s ...', file=sys.stderr, flush=True)
    try:
        return run_config(sensors, rate, duration, env, lab=lab, busy=busy)
    except RuntimeError as exc:
        return {'sensors': sensors, 'rate_hz': rate, 'samples_per_s': sensors * rate,
                'processes': 'lab' if lab else 'nodes', 'busy': busy, 'error': str(exc), 'passed': False}


def run(quick: bool = False, duration: Optional[float] = None, steps=None,
        profile: Optional[bool] = None, lab_steps=None, busy_steps=None) -> dict:
    """The paper's configuration, then the scale steps; the largest passing one.

    A step that fails is run once more, except in quick runs (the second
    result counts; the first is kept in ``first_attempt``). A step at least
    as hard (sensors and rate) as one that failed is skipped, except the
    goal's. ``profile`` (default: when the goal was run and missed) runs the
    goal's configuration once more with py-spy on every node. Full runs add
    LAB_STEPS with the ``lab`` node (all three in one process), what a
    user might run instead; ``lab_steps`` overrides them.
    """
    env = bench_env()
    duration = duration or (3.0 if quick else 12.0)
    if lab_steps is None:
        lab_steps = () if quick or steps else LAB_STEPS
    if busy_steps is None:
        busy_steps = () if quick or steps else BUSY_STEPS
    steps = steps or ((PAPER,) if quick else SCALE_STEPS)
    runs: list[dict] = []
    failed: list[tuple[int, float]] = []
    for sensors, rate in steps:
        harder = [f for f in failed if f[0] <= sensors and f[1] <= rate]
        if harder and (sensors, rate) != GOAL:
            runs.append({'sensors': sensors, 'rate_hz': rate, 'samples_per_s': sensors * rate,
                         'skipped': f'at least as hard as {harder[0][0]}x{harder[0][1]:g}, which failed',
                         'passed': False})
            continue
        r = _attempt(sensors, rate, duration, env)
        if not quick and not r['passed'] and 'error' not in r:  # once more: a busy moment of a shared machine
            first = r
            r = _attempt(sensors, rate, duration, env)
            r['first_attempt'] = {k: first.get(k) for k in ('lost_driver', 'lost_pipeline', 'load_average')}
            r['first_attempt']['joint_p99_ms'] = first['latency']['joint_states']['p99_ms']
        runs.append(r)
        if not r['passed']:
            failed.append((sensors, rate))
    busy_runs = [_attempt(sensors, rate, duration, env, busy=True) for sensors, rate in busy_steps]
    lab_runs = [_attempt(sensors, rate, duration, env, lab=True) for sensors, rate in lab_steps]
    passing = [r for r in runs if r['passed']]
    best = max(passing, key=lambda r: r['samples_per_s']) if passing else None
    goal = next((r for r in runs if (r['sensors'], r['rate_hz']) == GOAL and 'skipped' not in r), None)
    met = None if goal is None else goal['passed']
    prof = None
    want_profile = profile or (profile is None and met is False)
    if want_profile and not Path(sys.executable).with_name('py-spy').exists():
        prof = {'error': f'py-spy not installed beside {sys.executable} (pip install py-spy)'}
    elif want_profile:
        print(f'live: profiling {GOAL[0]} x {GOAL[1]:g} Hz with py-spy ...', file=sys.stderr, flush=True)
        try:
            prof = run_config(*GOAL, duration, env, profile=True).get('profile')
        except RuntimeError as exc:
            prof = {'error': str(exc)}
    def found(rows, cfg):
        return next((r for r in rows if (r['sensors'], r['rate_hz']) == cfg and 'skipped' not in r), None)
    busy_goal, lab_goal = found(busy_runs, BUSY_GOAL), found(lab_runs, LAB_GOAL)
    goals = {
        f'{GOAL[0]}x{GOAL[1]:g}, three nodes: zero loss, joint p99 < {P99_LIMIT_MS:g} ms': met,
        f'{BUSY_GOAL[0]}x{BUSY_GOAL[1]:g} beside a CPU-bound process: zero loss, joint p99 < {P99_LIMIT_MS:g} ms':
            None if busy_goal is None else busy_goal['passed'],
        f'{LAB_GOAL[0]}x{LAB_GOAL[1]:g}, lab node: zero loss':
            None if lab_goal is None or 'error' in lab_goal else
            lab_goal['lost_driver'] == 0 and lab_goal['lost_pipeline'] == 0 and lab_goal['overflow_bytes'] == 0,
    }
    return {'runs': runs, 'busy_runs': busy_runs, 'lab_runs': lab_runs, 'domain_id': env['ROS_DOMAIN_ID'],
            'goals': goals,
            'load_average': os.getloadavg(),
            'largest_passing': None if best is None else {'sensors': best['sensors'], 'rate_hz': best['rate_hz']},
            'goal': {'sensors': GOAL[0], 'rate_hz': GOAL[1], 'p99_limit_ms': P99_LIMIT_MS, 'met': met},
            'profile': prof}


def _row(r: dict) -> str:
    cfg = f"{r['sensors']}x{r['rate_hz']:g}"
    if 'error' in r or 'skipped' in r:
        why = f"error: {r['error'].splitlines()[0]}" if 'error' in r else f"skipped: {r['skipped']}"
        return f"  {cfg:>9s}  {why}"
    j, jw, i = r['latency']['joint_states'], r['from_write']['joint_states'], r['latency']['imu_data']
    procs = ('lab',) if r.get('processes') == 'lab' else NODES
    cpu = '/'.join(f"{r['cpu_percent'][n]:.0f}" for n in procs + ('monitor',))
    peak = '/'.join(f"{r['memory_kib'][n]['peak'] / 1024:.0f}" for n in procs)
    lost = f"{r['lost_driver']}/{r['lost_pipeline']}"
    if r['overflow_bytes']:  # the simulator dropped bytes nobody read: counts are approximate
        lost = f"ovf {lost}"
    return (f"  {cfg:>9s} {lost:>9s} {j['p50_ms']:6.1f} /{j['p99_ms']:6.1f} /{j['max_ms']:6.1f} "
            f"{jw['p50_ms']:6.1f} /{jw['p99_ms']:6.1f} {i['p99_ms']:12.1f} {cpu:>22s} {peak:>21s}   "
            f"{'yes' if r['passed'] else 'NO ':4s} {r['load_average'][0]:5.1f}")


def table(res: dict) -> str:
    head = [f"  {'config':>9s} {'lost':>9s} {'joint latency ms':>20s} {'from write ms':>14s} "
            f"{'imu/data ms':>12s} {'CPU % {procs}/mon':>22s} {'peak MiB':>21s}  pass  load",
            f"  {'':>9s} {'drv/pipe':>9s} {'p50 / p99 / max':>20s} {'p50 / p99':>14s} {'p99':>12s}"]
    lines = ['Live pipeline: driver, orientation, joint_angles, one process each (DDS, localhost)',
             head[0].replace('{procs}', 'drv/ori/jnt'), head[1]]
    lines += [_row(r) for r in res['runs']]
    if res.get('busy_runs'):
        lines += ['  the same beside a CPU-bound process keeping one core busy:']
        lines += [_row(r) for r in res['busy_runs']]
    if res.get('lab_runs'):
        lines += ['  the same with the lab node (all three in one process):',
                  head[0].replace('{procs}', 'lab'), head[1]]
        lines += [_row(r) for r in res['lab_runs']]
    per = [r for r in res['runs'] + res.get('lab_runs', []) if 'cpu_percent_per_1000_samples_per_s' in r]
    if per:
        lines.append('  CPU % of one core per 1000 samples/s, per process:')
        for r in per:
            c = r['cpu_percent_per_1000_samples_per_s']
            lines.append(f"    {r['sensors']}x{r['rate_hz']:g} " + ('lab' if r.get('processes') == 'lab' else '')
                         + ' ' + ', '.join(f'{n} {v:.1f}' for n, v in c.items() if n != 'simulator'))
    if res.get('load_average'):
        lines.append(f"  load average at the end (1, 5, 15 min): {[round(x, 2) for x in res['load_average']]}")
    best = res['largest_passing']
    g = res['goal']
    largest = 'none' if best is None else f"{best['sensors']} x {best['rate_hz']:g} Hz"
    lines.append(f"  largest passing (zero loss, joint p99 < {g['p99_limit_ms']:g} ms): {largest}")
    for what, ok in (res.get('goals') or {}).items():
        lines.append(f"  goal {what}: {'not run' if ok is None else 'met' if ok else 'MISSED'}")
    for node, prof in (res.get('profile') or {}).items():
        if isinstance(prof, dict) and prof.get('own'):
            top = ', '.join(f"{p['function']} {p['percent']:.0f}%" for p in prof['own'][:4])
            lines.append(f"  py-spy {node} ({prof['samples']} samples), own time: {top}")
    return '\n'.join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--quick', action='store_true', help='only the paper configuration, 3 s')
    p.add_argument('--duration', type=float, help='seconds of data per configuration')
    p.add_argument('--config', action='append', metavar='NxHZ',
                   help='run these configurations instead (repeatable, e.g. 16x100)')
    p.add_argument('--profile', action='store_true', help='also profile the goal configuration (py-spy)')
    p.add_argument('--lab', action='append', metavar='NxHZ',
                   help='configurations for the lab node (default with no --config: LAB_STEPS)')
    p.add_argument('--busy', action='append', metavar='NxHZ',
                   help='configurations beside a CPU-bound process (default with no --config: BUSY_STEPS)')
    p.add_argument('--json', metavar='FILE', help='also write the result as JSON')
    p.add_argument('--writer', action='store_true', help=argparse.SUPPRESS)
    p.add_argument('--sensors', type=int, help=argparse.SUPPRESS)
    p.add_argument('--rate', type=float, help=argparse.SUPPRESS)
    p.add_argument('--out', help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.writer:
        return writer_main(args.sensors, args.rate, args.duration, args.out)
    def configs(option: str, values: Optional[list[str]]):
        if not values:
            return None
        try:
            return [(int(c.split('x')[0]), float(c.split('x')[1])) for c in values]
        except (ValueError, IndexError):
            p.error(f'--{option}: expected NxHZ like 16x100, got {values}')

    res = run(args.quick, args.duration, configs('config', args.config), True if args.profile else None,
              configs('lab', args.lab), configs('busy', args.busy))
    print(table(res))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + '\n')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
