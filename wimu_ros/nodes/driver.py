"""driver node: a sensor link -> raw IMU and magnetic field per sensor.

Reads TinyOS serial frames (``source: serial``), a SerialForwarder over TCP
(``source: sf``), the built-in simulated arm (``source: sim``) or Shimmer3
units over Bluetooth serial, one port each (``source: shimmer3``, parameter
``shimmer3_ports``), and publishes
for each sensor ``wimu/<name>/imu/data_raw`` (sensor_msgs/Imu, m/s^2 and
rad/s, no orientation: ``orientation_covariance[0] = -1``) and
``wimu/<name>/imu/mag`` (sensor_msgs/MagneticField, tesla), ``frame_id`` =
the sensor's name, plus one DiagnosticStatus per sensor on /diagnostics at
1 Hz. Sources are looked up by name in wimu_ros.links.registry (a link plus
its default packet protocol), protocols in wimu_ros.core.protocols (parameter
``protocol``); the bytes-to-samples work is wimu_ros.core.driver_core (packet
protocols: TinyOS WIMU, SimpleAccelGyro, ...) or wimu_ros.core.shimmer3_unit (Shimmer3).
Sensor topics are relative to the node's
namespace (``/wimu/...`` in the default one, ``/left_arm/wimu/...`` with
``-r __ns:=/left_arm``); /diagnostics stays absolute, as ROS diagnostics are
gathered in one place. The link reconnects by itself; the node never exits because a link failed.
"""
from __future__ import annotations

import queue
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from sensor_msgs.msg import Imu, MagneticField

from wimu_ros.bag import cdr_fast
from wimu_ros.core import calibration as core_calibration
from wimu_ros.core.driver_core import DriverCore
from wimu_ros.core.health import expected_sensors_warning
from wimu_ros.core.layout import LayoutError
from wimu_ros.core.protocols import PACKETS, UNITS
from wimu_ros.core.types import stamp_sec_nsec
from wimu_ros.links.registry import SOURCES, protocol_for
from wimu_ros.core.settings import DriverSettings
from wimu_ros.nodes.params import ParameterValueError, declare_all, parse_sensors, publish_wanted
from wimu_ros.nodes.qos import DIAGNOSTICS_QOS, QOS

PARAMS = DriverSettings.params()


def load_calibrations(cfg: dict, sensors: dict[int, str], log) -> dict:
    """Calibration per node id: sensor_<id>.yaml from calibration_dir, else defaults.

    A corrupt or wrong-sensor file stops the node with the loader's message
    (it names the file and field): wrong angles are worse than none.
    """
    cal_dir = cfg['calibration_dir']
    out, defaults = {}, []
    for node_id in sensors:
        cal = None
        if cal_dir:
            try:
                cal = core_calibration.load_for_node(cal_dir, node_id)
            except core_calibration.CalibrationError as exc:
                raise ParameterValueError(f"parameter 'calibration_dir': {exc}") from None
        if cal is None:
            defaults.append(node_id)
            cal = core_calibration.shimmer_default(cfg['accel_range'], node_id=node_id)
        out[node_id] = cal
    if defaults:
        where = f'in {cal_dir}' if cal_dir else "(parameter 'calibration_dir' is empty)"
        log.warning(f'no calibration file {where} for node id(s) '
                    f'{", ".join(map(str, defaults))}: using the Shimmer2r defaults')
    return out


class RawBagThread:
    """Writes the raw packets to a bag from a thread of its own.

    The bag (sqlite3) must be used from the thread that opened it, and a slow
    disk must never hold up the link; readings queue up here.
    """

    def __init__(self, path: str, log):
        from wimu_ros.bag.writer import RawPacketBag

        self.queue: queue.Queue = queue.Queue()
        self.error = None
        self.written = 0
        opened = threading.Event()

        def run():
            try:
                bag = RawPacketBag(path)
            except Exception as exc:  # noqa: BLE001 - reported below, the node goes on
                self.error = exc
                opened.set()
                return
            opened.set()
            while True:
                try:
                    item = self.queue.get(timeout=0.1)
                except queue.Empty:
                    bag.maybe_flush()  # durable within the flush period even when idle
                    continue
                if item is None:
                    break
                bag.write(item)
                self.written += 1
            bag.close()

        self.thread = threading.Thread(target=run, name='wimu-raw-bag', daemon=True)
        self.thread.start()
        opened.wait(10.0)
        if self.error is not None:
            raise ParameterValueError(f"parameter 'raw_bag' = {path!r}: {self.error}")
        log.info(f'writing raw packets to {path}')

    def put(self, reading) -> None:
        self.queue.put(reading)

    def close(self) -> None:
        self.queue.put(None)
        self.thread.join(timeout=30.0)


def packets_core(node, cfg: dict, protocol) -> tuple[DriverCore, list[str]]:
    """A packet protocol (TinyOS frames or SerialForwarder packets, ...) -> DriverCore."""
    sensors = parse_sensors(cfg['sensors'])
    try:
        packet_protocol = protocol.make(cfg['layout'] or None)
    except (LayoutError, OSError) as exc:
        raise ParameterValueError(f"parameter 'layout': {exc}") from None
    calibrations = load_calibrations(cfg, sensors, node.get_logger())
    default_cal = lambda nid: core_calibration.shimmer_default(cfg['accel_range'], node_id=nid)  # noqa: E731
    core = DriverCore(DriverSettings.from_values(cfg), packet_protocol,
                      calibrations=lambda nid: calibrations.get(nid) or default_cal(nid),
                      log=node._log, start_time=time.time())
    return core, list(sensors.values())


def shimmer3_core(node, cfg: dict, protocol):
    """The Shimmer3 protocol: one Shimmer3UnitCore per entry of shimmer3_ports."""
    from wimu_ros.core.shimmer3 import divider_for
    from wimu_ros.core.shimmer3_unit import Shimmer3Network, Shimmer3UnitCore, parse_ports
    try:
        ports = parse_ports(cfg['shimmer3_ports'])
        divider_for(cfg['rate_hz'])
    except ValueError as exc:
        name = 'shimmer3_ports' if 'rate' not in str(exc) else 'rate_hz'
        raise ParameterValueError(f"parameter '{name}': {exc}") from None
    if cfg['raw_bag']:
        raise ParameterValueError("parameter 'raw_bag': raw packets are TinyOS AM packets; "
                                  'source shimmer3 cannot write them (leave raw_bag empty)')
    units = []
    for index, (port, name) in enumerate(ports, start=1):
        cal = None
        if cfg['calibration_dir']:
            try:
                cal = core_calibration.load_for_node(cfg['calibration_dir'], index)
                if cal is not None:
                    core_calibration.require_device_domain(
                        cal, str(core_calibration.path_for_node(cfg['calibration_dir'], index)))
            except core_calibration.CalibrationError as exc:
                raise ParameterValueError(f"parameter 'calibration_dir': {exc}") from None
        units.append(Shimmer3UnitCore(index, name, port, cfg['rate_hz'], stamp_source=cfg['stamp_source'],
                                      log=node._log, stale_timeout=float(cfg['stale_timeout']),
                                      start_time=time.time(), calibration=cal))
    return Shimmer3Network(units), [u.name for u in units]


PROTOCOL_CORES = {PACKETS: packets_core, UNITS: shimmer3_core}
"""The cores protocols are driven by (``core.protocols.Protocol.core``):
node, cfg, protocol -> (core, sensor names)."""


class DriverNode(Node):
    def __init__(self, downstream=None, **kwargs):
        """``downstream`` (the ``lab`` node): called with (topic prefix, imu/data_raw bytes,
        imu/mag bytes or None) for every sample, from the link's thread, before the link
        starts; the two sensor topics are then published only while a subscriber outside
        listens (``params.publish_wanted``)."""
        super().__init__('wimu_driver', **kwargs)
        self.downstream = downstream
        cfg = declare_all(self, PARAMS)
        self.cfg = cfg
        source = SOURCES[cfg['source']]
        try:
            protocol = protocol_for(source, cfg['protocol'])
        except ValueError as exc:
            raise ParameterValueError(f"parameter 'protocol' = {exc}") from None
        self.core, names = PROTOCOL_CORES[protocol.core](self, cfg, protocol)
        self.lock = threading.Lock()
        self.publish_lock = threading.Lock()
        self.pubs: dict[str, tuple] = {}
        for name in names:
            self._sensor_pubs(name)
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', DIAGNOSTICS_QOS)
        self.expected_warned = False  # expected_sensors: one WARN at most
        self.create_timer(1.0, self.publish_diagnostics)
        self.raw_writer = RawBagThread(cfg['raw_bag'], self.get_logger()) if cfg['raw_bag'] else None
        self.published = 0
        # per frame_id (a sensor's name), built now: the first samples do not wait for the
        # type store (cdr_fast.prepare); an unknown sensor's when it comes
        self._out: dict[str, cdr_fast.SampleOut] = {name: cdr_fast.SampleOut(name) for name in names}
        self.link = source.make_link(self)
        self.core.extra_counts = getattr(self.link, 'counts', dict)  # truncated SerialForwarder packets, ...
        self.link.start()
        # expected_sensors counts from here: building the node (imports, the type store) takes
        # seconds on a busy machine, and no sensor can be heard before its link has started
        self.started = time.time()

    # -------------------------------------------------------------- wiring
    def _log(self, level: str, msg: str) -> None:
        # rclpy wants one severity per call site: one line per level
        logger = self.get_logger()
        if level == 'debug':
            logger.debug(msg)
        elif level in ('warn', 'warning'):
            logger.warning(msg)
        elif level == 'error':
            logger.error(msg)
        else:
            logger.info(msg)

    def _sensor_pubs(self, name: str) -> tuple:
        pubs = self.pubs.get(name)
        if pubs is None:
            pub_imu = self.create_publisher(Imu, f'wimu/{name}/imu/data_raw', QOS)
            pubs = (pub_imu, self.create_publisher(MagneticField, f'wimu/{name}/imu/mag', QOS),
                    pub_imu.topic_name[:-len('/imu/data_raw')])  # resolved: what the lab's stages match
            self.pubs[name] = pubs
        return pubs

    # -------------------------------------------------------------- data path
    def on_bytes(self, data: bytes, rx_time: float) -> None:
        with self.lock:
            readings = self.core.feed(data, rx_time)
        self.publish(readings)

    def on_packet(self, packet: bytes, rx_time: float) -> None:
        self.on_packets([packet], rx_time)

    def on_packets(self, packets: list, rx_time: float) -> None:
        """The packets of one SerialForwarder read, stamped as one read."""
        with self.lock:
            readings = self.core.feed_packets(packets, rx_time)
        self.publish(readings)

    def on_readings(self, readings) -> None:
        """Readings decoded by a link's own core (Shimmer3: one thread per unit)."""
        with self.publish_lock:
            self.publish(readings)

    def publish(self, readings) -> None:
        """Readings -> messages, from one link thread at a time (several Shimmer3 threads go
        through ``on_readings``). All messages of a read are serialised first (bag.cdr_fast:
        bytes, no message objects), then published back to back in the same order (mag,
        then imu, per reading): the subscribers get the read as one burst, and the DDS
        write path runs hot instead of between decode steps."""
        direct = self.downstream is not None
        outs = self._out
        sensor_pubs = self._sensor_pubs
        send = []   # (publisher, bytes) in publishing order
        for r in readings:
            pub_imu, pub_mag, prefix = sensor_pubs(r.sensor)
            out = outs.get(r.frame_id)
            if out is None:
                out = outs[r.frame_id] = cdr_fast.SampleOut(r.frame_id)
            sec, nsec = stamp_sec_nsec(r.stamp)
            mag = None if r.mag is None else out.mag(sec, nsec, r.mag.tolist())
            imu = out.imu(sec, nsec, None if r.gyro is None else r.gyro.tolist(),
                          None if r.accel is None else r.accel.tolist())
            if mag is not None and publish_wanted(pub_mag, direct):
                send.append((pub_mag, mag))
            if publish_wanted(pub_imu, direct):
                send.append((pub_imu, imu))
            if direct:  # the lab node: the orientation stage takes the bytes here, not over DDS
                self.downstream(prefix, imu, mag)
            if self.raw_writer is not None and r.sample_index == 0:
                self.raw_writer.put(r)
        for pub, data in send:
            pub.publish(data)
        self.published += len(readings)

    # -------------------------------------------------------------- health
    def publish_diagnostics(self) -> None:
        now = time.time()
        with self.lock:
            statuses = self.core.diagnostics(now, link_up=self.link.connected)
        link_values = getattr(self.link, 'diagnostic_values', list)()
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        # one /diagnostics for every arm: a namespaced driver's statuses say which it is
        ns = '' if self.get_namespace() == '/' else self.get_namespace() + '/'
        for st in statuses:
            arr.status.append(DiagnosticStatus(
                level=bytes([st.level]), name=ns + st.name, message=st.message,
                hardware_id=st.hardware_id,
                values=[KeyValue(key=k, value=v) for k, v in st.values + link_values]))
        self.pub_diag.publish(arr)
        if not self.expected_warned:
            warning = expected_sensors_warning(statuses, int(self.cfg['expected_sensors']), now - self.started,
                                               float(self.cfg['stale_timeout']))
            if warning:
                self.expected_warned = True
                self.get_logger().warning(warning)

    def close(self) -> None:
        self.link.stop()
        if self.raw_writer is not None:
            self.raw_writer.close()
        with self.lock:
            summary = self.core.summary()
        self.get_logger().info(f'shutdown: {summary}')


def main(args=None) -> int:
    from wimu_ros.nodes.params import run_node
    return run_node(DriverNode, args, events=False)  # see params.make_executor


if __name__ == '__main__':
    raise SystemExit(main())
