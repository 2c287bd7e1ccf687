"""`wimu soak`: a long run of the live pipeline with injected link faults, then a check.

A simulated network (``--sensors`` x ``--rate`` Hz, free arm motion) is written
to a pseudo-terminal with faults: garbage bursts, bad-CRC frames, dropped
frames, two link silences (the writer pauses, the port stays open) and, half
way, the port is hung up and a new pty appears under the same path (a base
station unplugged and plugged in again; the path is a symlink, as udev's
/dev/serial/by-id names are). driver (serial, on that path), orientation,
joint_angles and ``wimu record`` run as separate processes over DDS on this
machine only. The link starts once the recorder has matched every one of the
driver's sensor publishers (a DDS reader gets nothing sent before it matched),
so the bag is compared with everything the driver accepted. Every few seconds
each process's VmRSS is sampled.

At the end record is stopped with SIGINT and the checks are:
- every good frame written was accepted by the driver (its shutdown summary),
  the driver's lost and rejected counts equal the injected faults, and every
  accepted sample is a /wimu/<sensor>/imu/data_raw message in the bag;
- no process died before it was stopped, and each exited with status 0;
- memory: from 10 minutes on (``make soak``: 30), each process's RSS trend over
  the second half is below ``--max-rss-slope``; a shorter run is too short for a
  trend (``SHORT_RUN_GROWTH_MB`` says why) and checks that no process grew more
  than ``SHORT_RUN_GROWTH_MB`` over its second half. The samples are written to
  ``rss.tsv`` in the work folder.
A report is printed; the exit status is 1 when a check fails.
"""
from __future__ import annotations


import argparse
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Optional

from wimu_ros.core import framing, simulate
from wimu_ros.links.prefetch import prefetched
from wimu_ros.core.soak_check import (DriverSummary, RssTrend, WrittenFrames, compare_counts,
                                      parse_driver_summary, read_vmrss_kb, rss_trend)

NODE_MODULES = {
    'driver': 'wimu_ros.nodes.driver',
    'orientation': 'wimu_ros.nodes.orientation',
    'joint_angles': 'wimu_ros.nodes.joint_angles',
}
RECORD_TOPICS = ('/wimu/*/imu/data_raw', '/arm/joint_states', '/diagnostics')
"""What the checks need; recording /wimu/*/imu/data too doubles the recorder's load."""
START_TIMEOUT = 90.0
STOP_TIMEOUT = 15.0
CONSUMERS = ('joint_angles', 'orientation')
"""Stopped one after the other, downstream first, so each still gets messages."""
CONSUMER_STOP_BEFORE_END = 3.0
"""Seconds of data still flowing when orientation and joint_angles get SIGINT."""
DRAIN_S = 2.0
TREND_MINUTES = 10.0
"""From this run length on the RSS trend is checked (--max-rss-slope, default 20 MB/h)."""
SHORT_RUN_GROWTH_MB = 8.0
"""Largest RSS growth of a process over the second half of a run shorter than TREND_MINUTES.

Such a run cannot measure a trend: 20 MB/h is 0.33 MB over a 2-minute run's second
minute, while high-water marks, which are not leaks, still move by megabytes there
under load. Each DDS history (KEEP_LAST 1000) keeps the memory of the deepest backlog
seen so far, about 220 B a sample (measured on a writer: +1.75 MB for 8 x 1000 Imu
samples), so 16-24 topics a process give up to 3.5-5 MB; the recorder's writer queue
(1938 messages waiting at once beside a CPU hog) and Python's and malloc's arenas keep
theirs too. Runs of the same seeded workload (2026-12-15, load 8-15) gave one process
(orientation) second-half "trends" from 0.0 to 152 MB/h, and the samples (rss.tsv) are
steps, flat for tens of seconds and then up by 0.2-1.5 MB when a backlog went deeper,
not a ramp: what varies is the load, not the number of messages. What the bound catches: a process
that keeps something of every message it handles (each handles 800 or more a second)
grows by more than 8 MB a minute once that is 170 B or more a message, one kept CDR
message (~360 B) or more. Smaller leaks are for the 30-minute trend (20 MB/h is about
7 B a message)."""
PAYLOAD_OFFSET = 2 + framing.AM_HEADER_LEN  # proto, dispatch, AM header


def register(subparsers: argparse._SubParsersAction, name: str, help_text: str
             ) -> argparse.ArgumentParser:
    p = subparsers.add_parser(name, help=help_text, description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    from wimu_ros.core.settings import OrientationSettings, SoakSettings, add_flag
    k = SoakSettings.declaration
    for key in ('minutes', 'sensors', 'rate', 'fault_seed', 'garbage_prob', 'bad_crc_prob', 'drop_prob', 'outage'):
        add_flag(p, k(key))
    add_flag(p, OrientationSettings.declaration('method'), more='fused sends gyro packets')
    for key in ('rss_interval', 'max_rss_slope', 'workdir'):
        add_flag(p, k(key))
    p.set_defaults(func=run)
    return p


# ---------------------------------------------------------------- simulated wire
Tick = tuple  # (t, bytes, [(kind, node_id, packet_number or None), ...])


def packet_number(frame: bytes) -> int:
    """Packet number of a simulated default WIMU frame (flags included)."""
    body = framing.unescape(frame[1:-1])
    if body is None or len(body) < PAYLOAD_OFFSET + 2:
        raise ValueError(f'not a WIMU frame: {frame.hex()}')
    return int.from_bytes(body[PAYLOAD_OFFSET:PAYLOAD_OFFSET + 2], 'big')


def wire_ticks(sessions: Iterator[simulate.Session]) -> Iterator[Tick]:
    """One item per sample instant: all its wire bytes and what each piece is."""
    for session in sessions:
        items = session.wire
        i = 0
        while i < len(items):
            t = items[i].t
            data = bytearray()
            parts = []
            while i < len(items) and items[i].t == t:
                w = items[i]
                data += w.data
                parts.append((w.kind, w.node_id, packet_number(w.data) if w.kind == 'frame' else None))
                i += 1
            yield t, bytes(data), parts


class TickFeed:
    """Splits one endless tick stream into consecutive segments for successive ptys."""

    def __init__(self, ticks: Iterator[Tick]):
        self._ticks = ticks
        self._held: Optional[Tick] = None

    def prime(self) -> None:
        """Take the first tick now, so a prefetching thread under the stream computes the
        next sessions before the link starts (while the pipeline comes up), not beside the
        writer's first seconds."""
        if self._held is None:
            self._held = next(self._ticks)

    def close(self) -> None:
        """End the stream (and a prefetching thread under it), once no segment reads it."""
        close = getattr(self._ticks, 'close', None)
        if close is not None:
            try:
                close()
            except ValueError:  # still running in a writer thread that did not stop
                pass

    def until(self, t_end: float, stop: threading.Event) -> Iterator[Tick]:
        """Ticks with t < t_end (the first later one is kept for the next segment)."""
        while not stop.is_set():
            tick = self._held if self._held is not None else next(self._ticks)
            self._held = None
            if tick[0] >= t_end:
                self._held = tick
                return
            yield tick


# ---------------------------------------------------------------- processes
@dataclass
class Proc:
    name: str
    popen: subprocess.Popen
    log: Path
    rss: list[tuple[float, int]] = field(default_factory=list)
    died: Optional[int] = None

    def text(self) -> str:
        return self.log.read_text(errors='replace') if self.log.exists() else ''


def soak_env() -> dict:
    """DDS on this machine only, a domain of its own unless one is set."""
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = env.get('ROS_AUTOMATIC_DISCOVERY_RANGE') or 'LOCALHOST'
    env.setdefault('ROS_DOMAIN_ID', str(random.randint(10, 99)))
    env['PYTHONUNBUFFERED'] = '1'
    here = str(Path(__file__).resolve().parents[2])
    env['PYTHONPATH'] = here + (os.pathsep + env['PYTHONPATH'] if env.get('PYTHONPATH') else '')
    return env


class Soak:
    """One soak run: the processes, the simulated link, the RSS samples."""

    def __init__(self, args: argparse.Namespace, workdir: Path, say: Callable[[str], None]):
        self.args, self.workdir, self.say = args, workdir, say
        self.env = soak_env()
        self.duration = args.minutes * 60.0
        self.sims = simulate.default_sensors(args.sensors, fast=False, seed=args.fault_seed)
        self.names = {s.node_id: s.name for s in self.sims}
        self.port = workdir / 'ttyWIMU'
        self.bag = workdir / 'soak_bag'
        self.procs: dict[str, Proc] = {}
        self.written = WrittenFrames()
        self.overflow_bytes = 0
        self.overflows: list[tuple[float, int, int, float]] = []  # PtySimulator.overflows
        self.max_behind = 0.0
        self.t0 = time.monotonic()
        self.stop = threading.Event()
        T, o = self.duration, args.outage
        self.pauses = ((0.25 * T, 0.25 * T + o), (0.75 * T, 0.75 * T + o))
        self.hangup_at = 0.5 * T
        faults = simulate.Faults(garbage_prob=args.garbage_prob, bad_crc_prob=args.bad_crc_prob,
                                 drop_prob=args.drop_prob, outages=self.pauses)
        sessions = simulate.stream_sessions('free', duration=10.0, rate_hz=args.rate, seed=args.fault_seed,
                                            sensors=self.sims, gyro=args.method == 'fused', faults=faults)
        # Each 10 s session costs 50-70 ms of CPU to simulate (quiet machine). Done in the
        # writer's thread, it held the link up at session boundaries (the driver's stamps jumped
        # by 0.3-4.3 s at 152 and 47 of 176 in two 30-minute runs at load 3-24) and the backlog then
        # went into the pty at once, a burst no base station sends. Computed ahead in a thread
        # of its own, the writer only paces and writes.
        self.feed = TickFeed(wire_ticks(prefetched(sessions, name='soak-sessions')))
        self.self_rss: list[tuple[float, int]] = []
        self.codes: dict[str, int] = {}
        self._consumers_due = threading.Event()
        self.matched_after = float('nan')

    # ------------------------------------------------------------ processes
    def start_proc(self, name: str, cmd: list[str]) -> Proc:
        log = self.workdir / f'{name}.log'
        with open(log, 'w') as fh:
            popen = subprocess.Popen(cmd, env=self.env, stdout=fh, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, start_new_session=True)
        proc = self.procs[name] = Proc(name, popen, log)
        return proc

    def start_node(self, name: str, params: dict) -> Proc:
        from wimu_ros.commands.demo import node_cmd
        return self.start_proc(name, node_cmd(NODE_MODULES[name], params))

    def wait_log(self, proc: Proc, texts: list[str], timeout: float = START_TIMEOUT, count: int = 1) -> None:
        """Until each text appears ``count`` times in the process's log."""
        end = time.monotonic() + timeout
        while True:
            log = proc.text()
            missing = [t for t in texts if log.count(t) < count]
            if not missing:
                return
            self.check_alive()
            if time.monotonic() > end:
                raise RuntimeError(f'{proc.name}: no {missing[0]!r} in its log after {timeout:.0f} s:\n'
                                   + log[-3000:])
            time.sleep(0.1)

    def check_alive(self) -> None:
        for p in self.procs.values():
            if p.died is None and p.name not in self.codes and p.popen.poll() is not None:
                p.died = p.popen.returncode
                raise RuntimeError(f'{p.name} died (exit status {p.died}):\n{p.text()[-3000:]}')

    def sample_rss(self) -> None:
        now = time.monotonic() - self.t0
        for p in self.procs.values():
            try:
                p.rss.append((now, read_vmrss_kb(Path(f'/proc/{p.popen.pid}/status').read_text())))
            except (OSError, ValueError):
                pass  # gone: check_alive reports it
        self.self_rss.append((now, read_vmrss_kb(Path('/proc/self/status').read_text())))

    def start_pipeline(self) -> None:
        a = self.args
        sensors = [f'{nid}:{name}' for nid, name in self.names.items()]
        rec = self.start_proc('record', [sys.executable, '-m', 'wimu_ros.cli', 'record', str(self.bag),
                                         '--topics', *RECORD_TOPICS])
        self.wait_log(rec, ['recording to'])
        self.start_node('orientation', dict(sensors=sensors, method=a.method, rate_hz=float(a.rate)))
        self.start_node('joint_angles', dict(method=a.method))
        driver_at = time.monotonic()
        self.start_node('driver', dict(source='serial', port=str(self.port), rate_hz=float(a.rate),
                                       sensors=sensors, expected_sensors=len(sensors)))
        want = [f'recording /wimu/{n}/imu/data_raw' for n in self.names.values()]
        want.append('recording /arm/joint_states')
        self.wait_log(rec, want)
        # The driver makes its sensor publishers at start; the link (the first sample) waits
        # until the recorder has matched each of them: what a DDS writer sends before its
        # reader is matched never reaches it, and is not the recorder's to lose.
        self.wait_log(rec, [f'matched /wimu/{n}/imu/data_raw: ' for n in self.names.values()])
        self.matched_after = time.monotonic() - driver_at

    # ------------------------------------------------------------ link
    def connects(self) -> int:
        """How often the driver has opened the port so far (from its log)."""
        log = self.procs['driver'].text()
        return log.count(': connected') + log.count(': link up again')

    def run_segment(self, t_end: float, connects: int) -> None:
        """A fresh pty under the port path; write ticks up to t_end once the driver is on it."""
        from wimu_ros.links.pty_sim import PtySimulator

        sim = PtySimulator(self.feed.until(t_end, self.stop), realtime=True, on_write=self.on_write)
        try:
            tmp = self.port.with_name(self.port.name + '.new')
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(sim.port)
            os.replace(tmp, self.port)
            end = time.monotonic() + START_TIMEOUT
            while self.connects() < connects:
                self.check_alive()
                if time.monotonic() > end:
                    raise RuntimeError(f'driver did not open {self.port} within {START_TIMEOUT:.0f} s:\n'
                                       + self.procs['driver'].text()[-3000:])
                time.sleep(0.1)
            sim.start()
            self.say(f'  writing {sim.port} until t = {t_end:.0f} s')
            next_rss = 0.0
            while not sim.wait(0.2):
                if self._consumers_due.is_set() and not self.codes:
                    for n in CONSUMERS:
                        self.stop_procs((n,))
                if time.monotonic() >= next_rss:
                    self.sample_rss()
                    next_rss = time.monotonic() + self.args.rss_interval
                self.check_alive()
            if sim.error is not None:
                raise RuntimeError(f'pty simulator failed: {sim.error!r}')
            time.sleep(DRAIN_S)  # let the driver read what is in the pty before it is hung up
        finally:
            self.overflow_bytes += sim.overflow_bytes
            self.overflows += sim.overflows
            self.max_behind = max(self.max_behind, sim.max_behind)
            self.port.unlink(missing_ok=True)
            sim.stop()

    def on_write(self, tick: Tick) -> None:
        if tick[0] >= self.duration - CONSUMER_STOP_BEFORE_END:
            self._consumers_due.set()
        for kind, node_id, number in tick[2]:
            if kind == 'frame':
                self.written.add_good(node_id, number)
            else:
                self.written.add_bad()

    def run(self) -> None:
        self.say(f'soak: {self.args.sensors} sensors x {self.args.rate:g} Hz for {self.duration:.0f} s, '
                 f'ROS_DOMAIN_ID={self.env["ROS_DOMAIN_ID"]}, work folder {self.workdir}')
        self.feed.prime()
        self.start_pipeline()
        self.say(f'  pipeline up after {time.monotonic() - self.t0:.1f} s (the recorder matched the driver\'s '
                 f'{len(self.names)} sensor topics {self.matched_after:.1f} s after the driver was started); '
                 'link silences at '
                 + ', '.join(f'{a:.0f}-{b:.0f} s' for a, b in self.pauses)
                 + f', hang-up at {self.hangup_at:.0f} s')
        self.run_segment(self.hangup_at, 1)
        self.wait_log(self.procs['driver'], ['link lost'])
        self.say(f'  port hung up; back in {self.args.outage:g} s')
        time.sleep(self.args.outage)
        self.run_segment(self.duration, 2)

    def stop_procs(self, names: tuple[str, ...]) -> None:
        """SIGINT to each (not yet stopped) process, then wait; exit codes into ``codes``."""
        names = tuple(n for n in names if n in self.procs and n not in self.codes)
        for n in names:
            p = self.procs[n]
            if p.popen.poll() is None:
                os.killpg(p.popen.pid, signal.SIGINT)
        for n in names:
            p = self.procs[n]
            try:
                self.codes[n] = p.popen.wait(timeout=STOP_TIMEOUT)
            except subprocess.TimeoutExpired:
                os.killpg(p.popen.pid, signal.SIGKILL)
                self.codes[n] = p.popen.wait()
                self.say(f'  {n} ignored SIGINT for {STOP_TIMEOUT:.0f} s: killed')

    def shutdown(self) -> dict[str, int]:
        """SIGINT the consumers (if not yet), then the driver (summary), then record; exit codes.

        orientation and joint_angles are normally stopped while data still flows
        (``CONSUMER_STOP_BEFORE_END``): their executors have no timer, so an idle
        one only sees the signal with its next message.
        """
        for name in (*CONSUMERS, 'driver', 'record'):
            self.stop_procs((name,))
        return dict(self.codes)


# ---------------------------------------------------------------- report
def bag_topic_counts(path: Path) -> dict[str, int]:
    from wimu_ros.bag.reader import BagReader

    with BagReader(path) as reader:
        return {name: info.count for name, info in reader.topics.items()}


def rss_series(soak: Soak) -> dict[str, list[tuple[float, int]]]:
    series = {p.name: p.rss for p in soak.procs.values()}
    series['soak (simulator)'] = soak.self_rss
    return series


def write_rss_table(path: Path, series: dict[str, list[tuple[float, int]]]) -> None:
    """The RSS samples as a table: seconds since start, process, VmRSS kB."""
    with open(path, 'w') as fh:
        fh.write('t_s\tprocess\tvmrss_kb\n')
        for name, samples in series.items():
            for t, kb in samples:
                fh.write(f'{t:.2f}\t{name}\t{kb}\n')


def trend_lines(soak: Soak, limit: float | None) -> tuple[list[str], list[str]]:
    """Report lines and problems: the trend against ``limit`` (MB/h), or with ``limit``
    None the second half's growth against ``SHORT_RUN_GROWTH_MB``."""
    lines, problems = [], []
    for name, samples in rss_series(soak).items():
        harness = name.startswith('soak')
        try:
            tr: RssTrend = rss_trend([s[0] for s in samples], [s[1] for s in samples])
        except ValueError as exc:
            problems.append(f'RSS of {name}: {exc}')
            continue
        if limit is not None:
            ok = harness or tr.slope_mb_per_h <= limit
            verdict = f'  > {limit:g} MB/h'
        else:
            ok = harness or tr.growth_mb <= SHORT_RUN_GROWTH_MB
            verdict = f'  grew {tr.growth_mb:.1f} MB > {SHORT_RUN_GROWTH_MB:g} MB'
        lines.append(f'  {name:<18} {tr.start_mb:7.1f} -> {tr.end_mb:7.1f} MB (peak {tr.peak_mb:.1f}), '
                     f'second half {tr.growth_mb:+5.1f} MB, trend {tr.slope_mb_per_h:+8.1f} MB/h over '
                     f'{tr.samples} samples'
                     + ('  (harness, not checked)' if harness else '' if ok else verdict))
        if not ok and limit is not None:
            problems.append(f'RSS of {name} grows {tr.slope_mb_per_h:.1f} MB/h (limit {limit:g})')
        elif not ok:
            problems.append(f'RSS of {name} grew {tr.growth_mb:.1f} MB over the second half '
                            f'(limit {SHORT_RUN_GROWTH_MB:g} MB for runs under {TREND_MINUTES:g} minutes)')
    return lines, problems


def overflow_text(overflows: list[tuple[float, int, int, float]], most: int = 5) -> str:
    """Where the pty stayed full: per write, its stream time, what was dropped, and how far
    the writer was behind when it began it (far behind: it was writing a backlog at once)."""
    parts = [f'{dropped} of {taken + dropped} bytes of the write at t = {t:.2f} s (the writer '
             f'{behind:.2f} s behind its clock then)' for t, taken, dropped, behind in overflows[:most]]
    if len(overflows) > most:
        parts.append(f'and {len(overflows) - most} more writes')
    return '; '.join(parts)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def run(args: argparse.Namespace) -> int:
    for what, v in (('--minutes', args.minutes), ('--rate', args.rate), ('--rss-interval', args.rss_interval),
                    ('--outage', args.outage)):
        if not v > 0:
            print(f'wimu soak: {what} must be positive, got {v}', file=sys.stderr)
            return 2
    if not 2 <= args.sensors <= 64:
        print(f'wimu soak: --sensors must be 2..64, got {args.sensors}', file=sys.stderr)
        return 2
    if args.outage * 4 >= args.minutes * 60:
        print(f'wimu soak: --outage {args.outage:g} s is too long for {args.minutes:g} minutes', file=sys.stderr)
        return 2

    def say(text: str) -> None:
        print(text, flush=True)

    with tempfile.TemporaryDirectory(prefix='wimu-soak-') as tmp:
        workdir = Path(args.workdir) if args.workdir else Path(tmp)
        workdir.mkdir(parents=True, exist_ok=True)
        soak = Soak(args, workdir, say)
        problems: list[str] = []
        previous = signal.signal(signal.SIGTERM, _interrupt)
        try:
            soak.run()
        except RuntimeError as exc:
            problems.append(str(exc))
        except KeyboardInterrupt:
            problems.append('interrupted')
        finally:
            soak.stop.set()
            codes = soak.shutdown()
            soak.feed.close()
            signal.signal(signal.SIGTERM, previous)
        return report(soak, codes, problems, say)


def report(soak: Soak, codes: dict[str, int], problems: list[str], say: Callable[[str], None]) -> int:
    a = soak.args
    say(f'soak report ({time.monotonic() - soak.t0:.0f} s wall clock)')
    w = soak.written
    say(f'  simulator: {sum(w.good.values())} good frames written, {w.bad} bad items '
        f'(garbage or bad CRC), {sum(w.lost.values())} frames never sent (dropped or silenced), '
        f'{soak.overflow_bytes} bytes not taken by the reader; the writer at most '
        f'{soak.max_behind:.2f} s behind its clock when it began a write')
    if soak.overflow_bytes:
        problems.append(f'{soak.overflow_bytes} bytes did not fit into the pty (driver not reading): '
                        + overflow_text(soak.overflows))
    for name, code in codes.items():
        if code != 0:
            problems.append(f'{name} exited with status {code}:\n' + soak.procs[name].text()[-2000:])
    summary: Optional[DriverSummary] = None
    if 'driver' in soak.procs:
        try:
            summary = parse_driver_summary(soak.procs['driver'].text())
            say(f'  driver: {summary.good_frames} good frames, link rejects {summary.link or "none"}')
        except ValueError as exc:
            problems.append(f'driver: {exc}')
    counts: dict[str, int] = {}
    if soak.bag.exists():
        try:
            counts = bag_topic_counts(soak.bag)
        except ValueError as exc:
            problems.append(str(exc))
    else:
        problems.append(f'no bag at {soak.bag}')
    if summary is not None and counts:
        for nid, name in soak.names.items():
            drv = summary.sensors.get(name)
            say(f'  {name:<14} written {w.good.get(nid, 0):7d}  driver {drv.samples if drv else "-":>7}  '
                f'bag {counts.get(f"/wimu/{name}/imu/data_raw", 0):7d}  lost {drv.lost if drv else "-"}')
        say(f'  /arm/joint_states in the bag: {counts.get("/arm/joint_states", 0)}')
        problems += compare_counts(w, summary, counts, soak.names)
        if counts.get('/arm/joint_states', 0) == 0:
            problems.append('no /arm/joint_states in the bag')
    limit = a.max_rss_slope if a.max_rss_slope is not None else 20.0 if a.minutes >= TREND_MINUTES else None
    say('  RSS (VmRSS): ' + (f'trend over the second half checked (limit {limit:g} MB/h)' if limit is not None
                             else f'a {a.minutes:g}-minute run is too short for a trend; growth over the '
                                  f'second half checked (limit {SHORT_RUN_GROWTH_MB:g} MB)'))
    try:
        write_rss_table(soak.workdir / 'rss.tsv', rss_series(soak))
    except OSError as exc:
        say(f'  (RSS samples not written: {exc})')
    lines, rss_problems = trend_lines(soak, limit)
    for line in lines:
        say(line)
    problems += rss_problems
    if problems:
        say('FAIL:')
        for p in problems:
            say('  - ' + p)
        return 1
    say('PASS: every good frame is in the bag, memory flat, no process died')
    return 0
