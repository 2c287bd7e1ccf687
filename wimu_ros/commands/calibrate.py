"""`wimu calibrate`: the 12-pose (min/max) or ellipsoid calibration of sensors.

Live: reads the sensor link itself, any source of the driver (``--source``:
``links.registry.SOURCES``, each link opened by its factory as the driver opens
it; ``sim`` is the calibration's pose simulator) and writes
``<calibration-dir>/sensor_<id>.yaml`` per sensor. ``--source shimmer3
--port /dev/rfcommN`` calibrates one Shimmer3 unit on top of its own
calibration (``domain: device``; ``--node-id`` = its place in the driver's
``shimmer3_ports``). Offline ellipsoid fit:
``--method ellipsoid --from-bag BAG --prefix P --out FILE`` on the SI topics
``P/imu/data_raw`` and ``P/imu/mag`` (the fit then applies on top of the
Shimmer2r default counts->SI conversion).
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import queue
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Optional, TextIO

import numpy as np

from wimu_ros.core import calib_procedure as proc
from wimu_ros.core import calibration as cal
from wimu_ros.core.protocols import PACKETS, UNITS
from wimu_ros.core.settings import CalibrationSettings, DriverSettings, SettingError, add_flag
from wimu_ros.core.types import RawSample
from wimu_ros.links.registry import SOURCES, protocol_for


class LinkSource:
    """``SampleSource`` of one node id: the samples the source's link (``links.registry``,
    opened as the driver opens it) delivers from its thread, queued with their receive time."""

    def __init__(self, node_id: int, timeout: float = 5.0, name: str = '') -> None:
        self.node_id, self.timeout, self.name = node_id, timeout, name
        self.queue: queue.Queue = queue.Queue()
        self.link = None
        self.core = None
        self.heard = False   # anything from the link yet
        self._since = -math.inf

    def put(self, samples: list[RawSample], rx_time: float) -> None:
        self.heard = True
        for s in samples:
            if s.node_id == self.node_id:
                self.queue.put((rx_time, s))

    def read(self) -> Optional[RawSample]:
        """The next sample; None after ``timeout`` s without one (the link stopped); OSError
        when the link never delivered anything (it could not be opened: it logged why)."""
        deadline = time.monotonic() + self.timeout
        while True:
            try:
                rx_time, sample = self.queue.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                if not self.heard:
                    raise OSError(f'--source {self.name}: nothing received in {self.timeout:g} s '
                                  '(--timeout; the link says why above)') from None
                return None
            if rx_time >= self._since:
                return sample

    def flush(self) -> None:
        """Drop what arrived before now (while the user read the prompt)."""
        self._since = time.time()
        while True:
            try:
                self.queue.get_nowait()
            except queue.Empty:
                return

    def close(self) -> None:
        if self.link is not None:
            self.link.stop()


class _LinkHost:
    """What a link factory of ``links.registry`` is given, as the driver node is: the link
    settings (``cfg``, the driver's parameters), the protocol's ``core`` and the callbacks
    the link delivers to; decoded samples go to the LinkSource."""

    def __init__(self, cfg: dict, core, to_sample: Callable, sink: LinkSource) -> None:
        self.cfg, self.core, self.to_sample, self.sink = cfg, core, to_sample, sink
        self.lock = threading.Lock()

    def on_bytes(self, data: bytes, rx_time: float) -> None:
        with self.lock:
            readings = self.core.feed(data, rx_time)
        self.sink.put([self.to_sample(r) for r in readings], rx_time)

    def on_packet(self, packet: bytes, rx_time: float) -> None:
        self.on_packets([packet], rx_time)

    def on_packets(self, packets: list, rx_time: float) -> None:
        with self.lock:
            readings = self.core.feed_packets(packets, rx_time)
        self.sink.put([self.to_sample(r) for r in readings], rx_time)

    def on_readings(self, readings) -> None:
        self.sink.put([self.to_sample(r) for r in readings], time.time())

    def _log(self, level: str, msg: str) -> None:
        if level in ('error', 'warn', 'warning'):
            print(msg, file=sys.stderr, flush=True)


def _packets_core(cfg: dict, protocol, node_id: int):
    """A packets protocol: DriverCore publishing every node id; the counts are calibrated."""
    from wimu_ros.core.driver_core import DriverCore
    return DriverCore(DriverSettings.from_values(cfg), protocol.make(cfg['layout'] or None)), lambda r: r.raw


def _units_core(cfg: dict, protocol, node_id: int):
    """The Shimmer3 protocol: one unit on ``port``; its calibrated SI values stand in for
    counts (domain device)."""
    from wimu_ros.core.shimmer3_unit import Shimmer3Network, Shimmer3UnitCore
    unit = Shimmer3UnitCore(node_id, f'unit_{node_id}', cfg['port'], cfg['rate_hz'])
    return Shimmer3Network([unit]), lambda r: RawSample(r.node_id, r.packet_number, None, r.accel, r.mag, r.gyro)


CORES = {PACKETS: _packets_core, UNITS: _units_core}
"""The calibration's core per protocol core (``core.protocols``): what turns the link's
bytes into samples of one sensor."""
DOMAINS = {PACKETS: 'counts', UNITS: 'device'}
"""The calibration domain of each protocol core."""


def link_settings(args) -> DriverSettings:
    """The driver's settings of the link: the calibration's shared declarations (source,
    port, baud, ...), its rate (a Shimmer3 unit's), every node id published."""
    driver = DriverSettings.declarations()
    shared = {n: getattr(args, n) for n, d in CalibrationSettings.declarations().items() if driver.get(n) is d}
    return DriverSettings.for_sensors({}, unknown_sensors='publish', rate_hz=args.rate, **shared)


def source_protocol(name: str):
    """The source's entry and its protocol: the source's own (``--layout`` picks a TinyOS
    payload; calibration has no ``--protocol``)."""
    entry = SOURCES.entry(name)
    return entry, protocol_for(entry)


def open_link(args, node_id: int) -> LinkSource:
    """The samples of ``node_id`` over the link of ``--source``, opened by its factory in
    ``links.registry`` as the driver node opens it (it reconnects by itself). A source whose
    factory gives no link is refused by name."""
    entry, protocol = source_protocol(args.source)
    cfg = dataclasses.asdict(link_settings(args))
    sink = LinkSource(node_id, args.timeout, args.source)
    sink.core, to_sample = CORES[protocol.core](cfg, protocol, node_id)
    try:
        link = entry.make_link(_LinkHost(cfg, sink.core, to_sample, sink))
    except (AttributeError, KeyError, TypeError) as exc:
        raise cal.CalibrationError(f'--source {args.source}: wimu calibrate cannot open this source '
                                   f'({type(exc).__name__}: {exc})') from None
    if not all(hasattr(link, a) for a in ('start', 'stop')):
        raise cal.CalibrationError(f'--source {args.source}: wimu calibrate cannot open this source '
                                   f'(its link factory gave {type(link).__name__}, not a link)')
    link.start()
    sink.link = link
    return sink


def read_bag_si(bag: str, prefix: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(accel, mag, gyro) SI rows from ``P/imu/data_raw`` and ``P/imu/mag`` of a bag."""
    from wimu_ros.bag.reader import BagReader, imu_prefixes, normalize_prefix
    p = normalize_prefix(prefix)  # the rule of every --prefix ('lab/a' is '/lab/a')
    want = {f'{p}/imu/data_raw': 'imu', f'{p}/imu/mag': 'mag'}
    acc, gyr, mag = [], [], []
    try:
        reader = BagReader(bag)   # a rosbag2 folder, even one named *.bag, or a ROS 1 file
    except (OSError, ValueError) as exc:
        raise cal.CalibrationError(str(exc)) from None
    try:
        if f'{p}/imu/data_raw' not in reader.topics:   # a prefix the bag has not: a bad setting
            raise SettingError(f"--prefix {prefix}: {bag} has no {p}/imu/data_raw (IMU prefixes in it: "
                               f"{', '.join(imu_prefixes(reader.topics)) or 'none'})")
        for topic in want:
            if topic not in reader.topics:
                raise cal.CalibrationError(f'{bag}: topic {topic} not found (bag has {sorted(reader.topics)})')
        for topic, _, _, msg in reader.messages(want):
            if want[topic] == 'imu':
                a, w = msg.linear_acceleration, msg.angular_velocity
                acc.append((a.x, a.y, a.z))
                gyr.append((w.x, w.y, w.z))
            else:
                m = msg.magnetic_field
                mag.append((m.x, m.y, m.z))
    finally:
        reader.close()
    return np.array(acc, dtype=float), np.array(mag, dtype=float), np.array(gyr, dtype=float)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The flags shared by `wimu calibrate` and the `calibrate` node (core.settings.CalibrationSettings)."""
    for decl in CalibrationSettings.params():
        add_flag(p, decl)


def register(subparsers, name: str, help_text: str) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(name, help=help_text, description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    parser.set_defaults(func=run)
    return parser


def _output_path(args, node_id: Optional[int]) -> Path:
    if args.out:
        return Path(args.out)
    if node_id is None:
        raise cal.CalibrationError('--out FILE or --node-id is needed to name the output file')
    return cal.path_for_node(args.calibration_dir, node_id)


def _from_bag(args, out: TextIO) -> int:
    if args.method != 'ellipsoid':
        raise cal.CalibrationError('--from-bag works with --method ellipsoid only')
    if len(args.node_id) > 1:
        raise cal.CalibrationError('--from-bag calibrates one sensor: give at most one --node-id')
    node_id = args.node_id[0] if args.node_id else None
    acc, mag, gyr = read_bag_si(args.from_bag, args.prefix)
    sensor = args.prefix.strip('/').rsplit('/', 1)[-1] or None
    result = cal.ellipsoid_from_samples(
        acc, mag, domain='device' if args.on_device else 'si', accel_range=args.accel_range,
        field_strength_T=args.field_strength,
        gyro=gyr, min_coverage=args.min_coverage, node_id=node_id, sensor=sensor)
    path = cal.save(result, _output_path(args, node_id))
    out.write(f'{args.from_bag} {args.prefix or "/"}: {len(acc)} IMU and {len(mag)} mag samples\n')
    out.write(proc.describe_ellipsoid(result) + f'\nwrote {path}\n')
    return 0


def _source(args, node_id: int, pose_of) -> LinkSource | proc.SimulatedPoseSource:
    """The samples of ``node_id``: ``--source sim`` is the calibration's own pose simulator
    (it holds the pose asked for; the driver's simulated arm moves); every other source is
    its link in ``links.registry``, opened as the driver opens it (``open_link``)."""
    if args.source == 'sim':
        return proc.SimulatedPoseSource(pose_of, accel_range=args.accel_range, node_id=node_id,
                                        field_strength_T=args.field_strength,
                                        inclination_deg=args.inclination)
    return open_link(args, node_id)


def calibrate_live(args, inp: TextIO, out: TextIO) -> int:
    """Run the chosen procedure for each --node-id; each result saved on its own."""
    ids = args.node_id or [1]
    if args.out and len(ids) > 1:
        raise cal.CalibrationError('--out names one file: calibrate one --node-id at a time')
    domain = 'counts' if args.source == 'sim' else DOMAINS[source_protocol(args.source)[1].core]
    for node_id in ids:
        path = _output_path(args, node_id)
        holder: list = []
        source = _source(args, node_id, lambda: holder[0].pose if holder else None)
        if args.method == 'minmax':
            still = args.still_std
            if domain == 'device' and still == 4.0:
                still = 0.05
            p = proc.TwelvePoseProcedure(
                source, inp, out, node_id=node_id, samples_per_pose=args.samples_per_pose,
                window=args.window, still_std=still, field_strength_T=args.field_strength,
                inclination_deg=args.inclination, accel_range=args.accel_range, domain=domain)
            holder.append(p)
        else:
            p = proc.FreeRotationProcedure(
                source, inp, out, n_samples=args.samples, node_id=node_id,
                accel_range=args.accel_range, field_strength_T=args.field_strength,
                min_coverage=args.min_coverage, domain=domain)
        try:
            result = p.run()
        finally:
            close = getattr(source, 'close', None)
            if close:
                close()
        out.write(f'wrote {cal.save(result, path)}\n')
        out.flush()
    return 0


PORT_EXPECTED = ('expected the path of an existing serial device (e.g. /dev/ttyUSB0, '
                 '/dev/rfcomm0, a pty); pyserial URLs are not taken')
"""What a refused ``--port`` (parameter ``port``) is told."""


def port_missing(args) -> bool:
    """True when the live calibration's source reads a serial device by path (``Source.
    device_path``) and ``--port`` names none that exists: refused at start in one line (the
    link would only retry it)."""
    import os
    return (not args.from_bag and SOURCES.entry(args.source).device_path
            and not os.path.exists(args.port))


def run(args, inp: Optional[TextIO] = None, out: Optional[TextIO] = None) -> int:
    """Entry point (default stdin/stdout): 0 written, 1 aborted or refused (message on
    stderr), 2 a ``--port`` that does not exist or a ``--prefix`` the bag has not."""
    inp = sys.stdin if inp is None else inp
    out = sys.stdout if out is None else out
    if port_missing(args):
        print(f'wimu calibrate: error: argument --port: {args.port!r} is not allowed: {PORT_EXPECTED}',
              file=sys.stderr)
        return 2
    try:
        if args.from_bag:
            return _from_bag(args, out)
        return calibrate_live(args, inp, out)
    except SettingError as exc:
        print(f'wimu calibrate: error: {exc}', file=sys.stderr)
        return 2
    except proc.Aborted as exc:
        print(f'calibration aborted, nothing written for this sensor: {exc}', file=sys.stderr)
    except cal.CalibrationError as exc:
        print(f'calibration refused: {exc}', file=sys.stderr)
    except (OSError, ValueError) as exc:
        print(f'calibration failed: {exc}', file=sys.stderr)
    return 1
