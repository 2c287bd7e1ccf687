"""orientation node: raw IMU + magnetometer -> orientation per sensor.

Subscribes ``<prefix>/imu/data_raw`` (sensor_msgs/Imu) and ``<prefix>/imu/mag``
(sensor_msgs/MagneticField) for every sensor; publishes ``<prefix>/imu/data``
(Imu with the sensor->ENU orientation) and ``<prefix>/rpy``
(Vector3Stamped: x = pitch, y = yaw, z = roll, the paper's angles; by default
only for method paper, whose joint angles use them: ``publish_rpy``).
Messages are taken and sent as CDR bytes (raw subscriptions, bag.cdr_fast):
one path per sample, no message objects and no timer.
Prefixes are ``wimu/<name>`` for each entry of ``sensors``, or the REP 145
namespaces given in ``prefixes`` (any IMU, e.g. ``/imu`` of another device).
Names without a leading '/' are relative to the node's namespace: ``/wimu/...``
in the default one, ``/left_arm/wimu/...`` with ``-r __ns:=/left_arm``.
Each sensor's sample rate is measured from its stamps (wimu_ros.core.rate); a
``rate_hz`` > 0 is checked against it (WARN when more than 5 % off). With the
``fused`` method each sensor's first samples wait for that measurement (the
filter needs its sample time), then go out together.
Input checks, as ``wimu process`` (README "Other IMUs live"): units and NaN/inf
samples (core.units.SampleCheck: one WARN per topic and field, such samples dropped);
a ``prefixes`` sensor stamping on a clock of its own is moved onto the receive clock
(core.clocks.ClockFeed on each message's received_timestamp, or with use_sim_time the
ROS clock, a replay's /clock; its first second waits for the decision; imu/data and rpy
carry the moved stamps). With ``prefixes`` or a
constraint, /diagnostics has a ``wimu input <prefix>`` status per sensor.
The maths is wimu_ros.core.orientation; this node only pairs and publishes.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Vector3Stamped
from rclpy.node import Node
from sensor_msgs.msg import Imu, MagneticField

from wimu_ros.bag import cdr_fast
from wimu_ros.core import calibration as core_calibration
from wimu_ros.core import constraint as core_constraint
from wimu_ros.core import orientation as core_orientation
from wimu_ros.core import saturation as core_saturation
from wimu_ros.core import units
from wimu_ros.core.clocks import PAUSE_S, ClockAligner, ClockFeed
from wimu_ros.core.pairing import Pairer
from wimu_ros.core.rate import FALLBACK_HZ, RateGate
from wimu_ros.core.settings import ConstraintSettings, DriverSettings, JointSettings, OrientationSettings
from wimu_ros.core.types import COV_NOT_PROVIDED, COV_ORIENTATION, normalize_prefix
from wimu_ros.nodes.params import (ParameterValueError, declare_all, publish_wanted, read_raw, sensor_names,
                                   with_receive_time)
from wimu_ros.nodes.qos import DIAGNOSTICS_QOS, QOS, RELEASE_RATE, Pacer

PACE_TICK = 0.01
"""s between the paced release's timer ticks (while a backlog is going out)."""
PACE_BURST = 250
"""samples: a release this large or smaller goes out at once (a sensor ahead of the others by
``max_queue`` samples, the fused filter's first window); a larger one (the start hold) is paced."""
PACE_CLOSE_WAIT = 5.0
"""s: at shutdown the backlog goes out paced for at most its time at the pace and this long."""

REPLAY_HINT = ('; if this is a replay, play it with --clock (wimu play or ros2 bag play) and run the nodes '
               'with use_sim_time:=true to keep the recording\'s times')
"""Said after a clock decision without use_sim_time: receive times on the system clock."""

COV_ORIENTATION_T = tuple(COV_ORIENTATION.tolist())
COV_NOT_PROVIDED_T = tuple(COV_NOT_PROVIDED.tolist())

PARAMS = [
    DriverSettings.declaration('sensors'),
    *OrientationSettings.params('prefixes', 'method', 'calibration', 'history_size', 'magnetic_inclination_deg',
                                'rate_hz', 'fused_preset', 'accel_range_g'),
    *ConstraintSettings.params(),
    OrientationSettings.declaration('publish_rpy'),
    *JointSettings.params('shoulder_sensor', 'elbow_sensor', 'trunk_sensor'),
]


def constraint_specs(cfg: dict, prefixes: list[str], where=lambda p: '/' + p.lstrip('/')
                     ) -> list[core_constraint.ConstraintSpec]:
    """The node's joint constraints from its parameters (ParameterValueError naming the parameter).
    ``prefixes``: the sensors' resolved (absolute) prefixes; ``where``: a prefix resolved
    in the node's namespace, as a relative prefix of ``constraints`` is (the rule of
    ``prefixes``; ``wimu process`` resolves it in the root namespace)."""
    texts = [t for t in cfg['constraints'] if t]
    if cfg['constraint'] == 'elbow':
        (fx, fy, fz), (px, py, pz) = core_constraint.NOMINAL_ELBOW_AXES
        upper = where('wimu/' + cfg['shoulder_sensor'])
        texts.append(f"{upper}:{where('wimu/' + cfg['elbow_sensor'])}:elbow:{fx},{fy},{fz}:{px},{py},{pz}")
        trunk = where('wimu/' + cfg['trunk_sensor']) if cfg['trunk_sensor'] else ''
        if trunk and trunk in prefixes and trunk != upper:  # then the trunk's: the shoulder, a ball joint
            texts.insert(0, f'{trunk}:{upper}:ball')
    if not texts:
        return []
    option = "parameter 'constraints'" if cfg['constraints'] != [''] else "parameter 'constraint'"
    if cfg['method'] != 'fused':
        raise ParameterValueError(f"{option} needs 'method' fused (the gyroscope and VQF), not {cfg['method']!r}")
    def resolve(p: str) -> str:
        p = p.strip()
        return normalize_prefix(p) if p.startswith('/') else where(p.rstrip('/'))

    try:
        return core_constraint.check_specs([core_constraint.parse_spec(t, option, resolve) for t in texts],
                                           prefixes, option)
    except core_constraint.ConstraintError as exc:
        raise ParameterValueError(str(exc)) from None


def resolved_prefix(node: Node, prefix: str) -> str:
    """A sensor's topic prefix resolved in the node's namespace ('/' for the root)."""
    return node.resolve_topic_name(f'{prefix}/imu/data_raw')[:-len('/imu/data_raw')] or '/'


def rpy_wanted(cfg: dict) -> bool:
    """Whether the node publishes the rpy topics (parameter publish_rpy)."""
    return cfg['publish_rpy'] == 'always' or (cfg['publish_rpy'] == 'auto' and cfg['method'] == 'paper')




class SensorTrack:
    """Per-sensor state: pairing, dt rule, method instance, publishers."""

    def __init__(self, node: Node, prefix: str, cfg: dict, wimu_sensor: bool, corrector=None,
                 direct: bool = False):
        self.prefix = prefix
        self.where = resolved_prefix(node, prefix)  # absolute: the constraints' and the log's name
        self.name = self.where.rsplit('/', 1)[-1] or 'imu'  # as wimu process names a prefix's sensor
        self.calibration = None  # an SI calibration (core.calibration.si_calibrations)
        self.log = node.get_logger()
        self.corrector = corrector if corrector is not None and self.where in corrector.rank else None
        self.use_mag = (self.corrector is None or cfg['constraint_mode'] == 'combined'
                        or self.where in self.corrector.mag_prefixes)
        self.field_check = (core_constraint.NoFieldCheck(self.corrector.s.mag_learn_time)
                            if self.corrector is not None and cfg['constraint_mode'] == 'combined' else None)
        """combined mode: no magnetometer sample in the first seconds: said once (WARN, /diagnostics)."""
        self.no_field: list[str] = []
        self.pairer = Pairer()
        # the rate from the stamps; the fused filter waits for it (the mean methods do not use dt)
        self.gate = RateGate(self.where, float(cfg['rate_hz']) or None, hold=cfg['method'] == 'fused')
        self.preset = core_orientation.resolve_fused_preset(cfg['fused_preset'], wimu_sensor)
        self.method = core_orientation.make_method(OrientationSettings.from_values(cfg), wimu_sensor=wimu_sensor)
        # raw subscriptions and serialised publishing: the messages are read and written in
        # place (bag.cdr_fast), no message objects per sample
        self.pub_imu = node.create_publisher(Imu, f'{prefix}/imu/data', QOS)
        self.pub_rpy = node.create_publisher(Vector3Stamped, f'{prefix}/rpy', QOS) if rpy_wanted(cfg) else None
        self.direct = direct
        """lab: samples come from the driver stage (on_imu/on_mag called), results go to
        ``node.downstream``; publishing only for subscribers outside."""
        self.downstream = node.downstream
        self.downstream_rpy = node.downstream_rpy
        self.emit = node.emit
        """A constraint's released samples out, paced after its start hold (``OrientationNode.emit``)."""
        self.check = units.SampleCheck(f'{self.where}/imu/data_raw', f'{self.where}/imu/mag')
        """Units and non-finite numbers (core.units), the rule of wimu process."""
        self.clock: ClockFeed | None = None
        """Another IMU's (``prefixes``): its header stamps against the receive times (core.clocks)."""
        self.held: list = []
        """Pairs waiting for the clock's decision (its first LEARN samples or LEARN_S s)."""
        self.heard = 0.0
        """time.monotonic() of its latest data_raw while the clock is undecided."""
        if not direct:
            imu_cb = self.on_imu
            if not wimu_sensor:  # the WIMU driver stamps its sensors on the host's clock itself
                self.clock = ClockFeed(node.clocks, f'{self.where}/imu/data_raw')
                imu_cb = with_receive_time(self.on_imu, node.get_clock() if node.sim_time else None)
            node.create_subscription(Imu, f'{prefix}/imu/data_raw', imu_cb, QOS, raw=True)
            node.create_subscription(MagneticField, f'{prefix}/imu/mag', self.on_mag, QOS, raw=True)
        # the readers' offsets for the frame_id the driver gives this sensor (its name), made
        # now so that the first sample does not wait for the type store (cdr_fast.prepare)
        cdr_fast.prepare_imu(self.name, rpy=self.pub_rpy is not None or bool(self.downstream_rpy))
        cdr_fast.prepare(cdr_fast.MAG, self.name)
        self.count = 0
        self.logger = node.get_logger()
        self.fused = cfg['method'] == 'fused'
        self.fallbacks = 0
        self._without_gyro = False
        self.clips = core_saturation.SaturationLog(f'{self.where}/imu/data_raw')
        """fused: the accelerometer's clipped shocks (core.saturation), one WARN, then /diagnostics."""
        self.said_dropped: set[str] = set()
        self.node_clocks_fresh = node.clock_notes

    def on_imu(self, raw: bytes, received_ns: int = 0) -> None:
        imu = read_raw(raw, Imu, cdr_fast.ImuIn.of)
        if imu is None:
            return
        check = self.check
        if not check.imu(imu.stamp_ns, imu.accel, imu.gyro, check.wants_accel and imu.accel_provided()):
            self._dropped(imu.stamp_ns)
            return
        if check.unsaid:
            self._said()
        feed = self.clock
        if feed is not None:
            if feed.shift_ns is None:
                self.heard = time.monotonic()
            if feed.push(imu.stamp_ns, received_ns):
                self._clock_moved()
            if feed.shift_ns is None:  # undecided: the pairs wait (core.clocks.ClockFeed)
                self.held += self.pairer.add_imu(imu.stamp_ns, imu)
                return
        for pair in self.pairer.add_imu(imu.stamp_ns, imu):
            self.gated(pair)

    def on_mag(self, raw: bytes) -> None:
        mag = read_raw(raw, MagneticField, cdr_fast.mag_in)
        if mag is None:
            return
        check = self.check
        if not check.mag(mag.stamp_ns, mag.vector):
            self._dropped(mag.stamp_ns)
            return
        if check.unsaid:
            self._said()
        pairs = self.pairer.add_mag(mag.stamp_ns, mag)
        if self.clock is not None and self.clock.shift_ns is None:
            self.held += pairs
            return
        for pair in pairs:
            self.gated(pair)

    def _said(self) -> None:
        for note in self.check.fresh():  # once per topic and field (core.units)
            self.log.warning(note)

    def _dropped(self, stamp_ns: int) -> None:
        """A sample with a non-finite number dropped: said at each field's first."""
        for f, n in self.check.dropped.items():
            if n and f not in self.said_dropped:
                self.said_dropped.add(f)
                topic = self.check.mag_topic if f == 'magnetic_field' else self.check.imu_topic
                self.log.warning(units.dropped_first_note(topic, f, self.check.first_dropped[f]))

    def _clock_moved(self) -> None:
        """The clock decided (its notes said, the held pairs released with its shift) or followed."""
        feed = self.clock
        for note in self.node_clocks_fresh():
            self.log.warning(note)
        held, self.held = self.held, []
        for pair in held:
            self.gated(pair)
        if not feed.drift_logged:
            note = feed.drift_note()
            if note:
                feed.drift_logged = True
                self.log.warning(note)

    def settle_clock(self, now: float) -> None:
        """Undecided after a pause of PAUSE_S: decided on what came (core.clocks.ClockFeed.settle)."""
        feed = self.clock
        if feed is not None and feed.shift_ns is None and self.held and now - self.heard >= PAUSE_S:
            feed.settle()
            self._clock_moved()

    def clock_state(self) -> tuple[str, list[str], float | None]:
        """(state, notes, offset s) of this sensor's clock for /diagnostics."""
        feed = self.clock
        if feed is None:
            return 'not checked', [], None
        if feed.shift_ns is None:
            return 'deciding', [], None
        c = feed.clock
        notes = [n for n in feed.aligner.notes + feed.aligner.drift_notes() if n.startswith(feed.name + ':')]
        if c is None or c.offset_s is None:
            return 'no receive clock', notes, None
        return ('own clock' if feed.shift_ns else 'receive clock'), notes, c.last_offset_s

    def gated(self, pair) -> None:
        decided = self.gate.rate is not None
        out = self.gate.push(pair.stamp, pair)
        if not decided and self.gate.rate is not None:
            # rclpy refuses one call site logging at two severities: one line each
            if self.gate.warning:
                self.log.warning(self.gate.note)
            else:
                self.log.info(self.gate.note)
        for dt, p in out:
            self.process(p, dt)

    def process(self, pair, dt: float) -> None:
        imu: cdr_fast.ImuIn = pair.imu
        stamp = pair.stamp
        if self.clock is not None and self.clock.shift_ns:  # on the receive clock from here on
            stamp += self.clock.shift_ns
            imu = imu.with_stamp(stamp)
        accel = imu.accel
        gyro = imu.gyro
        mag = None if pair.mag is None else pair.mag.vector
        if self.calibration is not None:  # calibrated samples in, and out on imu/data
            a, m, g = core_calibration.apply_si(self.calibration, accel, mag, gyro)
            accel, mag, gyro = tuple(a.tolist()), None if m is None else tuple(m.tolist()), \
                None if g is None else tuple(g.tolist())
            imu = imu.with_vectors(accel, gyro)
        res = self.method.update(accel, mag if self.use_mag else None, gyro, dt)
        if self.fused:
            self._note_fallback(bool(res.fallback), gyro is None)
            self._note_clip(stamp, res.accel_skipped)
        if self.corrector is None:
            self.publish(imu, res, res.quat.tolist())
            return
        # a joint constraint: out in stamp order with the other sensors of the chain (core.constraint)
        if self.field_check is not None and self.field_check.push(stamp * 1e-9, mag is not None):
            self.no_field = [core_constraint.no_field_note(self.where)]  # the words of wimu process
            self.log.warning(self.no_field[0])
        q6 = res.quat if res.quat6d is None else res.quat6d  # (None: the ecompass fallback, passed on as it is)
        released = self.corrector.push(self.where, stamp * 1e-9, q6.tolist(), res.quat.tolist(),
                                       res.mag_delta, mag, not res.fallback, (self, imu, res),
                                       core_constraint.raw_row(gyro, accel, res.accel_skipped if self.fused else None))
        if released:
            self.emit(released)
        if self.corrector.hold_note and not self.corrector.hold_logged:
            self.corrector.hold_logged = True
            self.log.info(self.corrector.hold_note)
        if self.corrector.axes_news:  # axes refused for a span, or estimated: said, summarised
            for warn, line in core_constraint.axes_lines(self.corrector):
                if warn:  # (one line per severity)
                    self.log.warning(line)
                else:
                    self.log.info(line)
        if self.corrector.stop_news:  # a parent stopped: its children paired with its newest sample (once)
            for line in core_constraint.stop_lines(self.corrector):
                self.log.warning(line)

    def _note_fallback(self, fallback: bool, no_gyro: bool) -> None:
        """fused that cannot run (no gyroscope in the samples) says so once, and again when it can."""
        self.fallbacks += fallback
        if fallback and not self._without_gyro and (no_gyro or self.fallbacks >= 2):
            self._without_gyro = True
            self.logger.warning(f'{self.prefix}: method fused asked, but its samples have no usable '
                                'gyroscope (angular_velocity_covariance[0] = -1 or out of range): '
                                'the orientation published is the ecompass estimate (method used: '
                                'ecompass) until a gyro sample comes')
        elif not fallback and self._without_gyro:
            self._without_gyro = False
            self.logger.info(f'{self.prefix}: gyroscope samples again: method used: fused')

    def _note_clip(self, stamp_ns: int, skipped: bool) -> None:
        """The accelerometer's clips by time; the first said once (the counts then on /diagnostics)."""
        first = skipped and not self.clips.spans
        self.clips.add_one(stamp_ns * 1e-9, skipped)
        if first:
            self.logger.warning(self.clips.first_line(self.method.saturation))

    @staticmethod
    def publish_released(rel) -> None:
        """One sample out of the constraint (core.constraint.Released) on its sensor's topics."""
        track, m, r = rel.payload
        r.valid = rel.valid
        if rel.corrected:
            x, y, z, w = rel.quat
            r.pitch, r.yaw, r.roll = core_orientation._angles1(core_orientation.quat_to_matrix9(x, y, z, w))
        track.publish(m, r, list(rel.quat))

    def publish(self, imu: cdr_fast.ImuIn, res, quat: list) -> None:
        # the input message goes out again with its orientation filled in: header, rates,
        # accelerations and their covariances are the input's, the orientation is all new
        data = imu.with_orientation(quat, COV_ORIENTATION_T if res.valid else COV_NOT_PROVIDED_T)
        if publish_wanted(self.pub_imu, self.direct):
            self.pub_imu.publish(data)
        rpy = None
        if self.pub_rpy is not None or self.downstream_rpy:
            rpy = imu.vector3_stamped((res.pitch, res.yaw, res.roll))
            if self.pub_rpy is not None and publish_wanted(self.pub_rpy, self.direct):
                self.pub_rpy.publish(rpy)
        if self.downstream is not None:  # the lab node: the joint stage takes the bytes here
            self.downstream(self.where, data, rpy)
        self.count += 1


class OrientationNode(Node):
    def __init__(self, direct: bool = False, downstream=None, downstream_rpy: bool = False, **kwargs):
        """``direct`` (the ``lab`` node): no subscriptions, the driver stage calls ``on_direct``;
        ``downstream`` is then called with (topic prefix, imu/data bytes, rpy bytes or None) for
        every output (rpy made when ``downstream_rpy``: the joint stage reads rpy for the
        paper definition)."""
        super().__init__('wimu_orientation', **kwargs)
        self.downstream, self.downstream_rpy = downstream, downstream_rpy
        self.lock = threading.Lock()  # lab: samples in the driver's link thread, diagnostics here
        self.clocks = ClockAligner()  # the sensors' clocks (core.clocks), shared: sensors on one clock
        self._clock_notes_said = 0
        self.sim_time = bool(self.get_parameter('use_sim_time').value)
        """use_sim_time: the receive times are the ROS clock (a replay's /clock), else the system's."""
        cfg = declare_all(self, PARAMS)
        prefixes = [p.rstrip('/') for p in cfg['prefixes'] if p]
        wimu_sensors = not prefixes  # the WIMU driver's sensors, else any REP 145 IMU
        if wimu_sensors:
            prefixes = [f'wimu/{name}' for name in sensor_names(cfg['sensors'])]
        specs = constraint_specs(cfg, [resolved_prefix(self, p) for p in prefixes],
                                 lambda p: resolved_prefix(self, p))
        settings = core_constraint.Settings(startup_hold=float(cfg['constraint_hold']))
        # axes to estimate: on a worker thread, so the callbacks go on publishing meanwhile
        self.axes_worker = (ThreadPoolExecutor(max_workers=1, thread_name_prefix='wimu_joint_axes')
                            if any(s.kind != 'ball' and s.axis_a is None for s in specs) else None)
        self.corrector = (core_constraint.ChainCorrector(specs, settings, mode=cfg['constraint_mode'],
                                                         rate_hz=float(cfg['rate_hz']) or FALLBACK_HZ,
                                                         executor=self.axes_worker)
                          if specs else None)
        self.backlog: deque = deque()
        """Released samples of the constraint waiting to go out at the paced rate (``emit``)."""
        self.pacer = self.pace_timer = None
        if self.corrector is not None and settings.startup_hold > 0:
            # the held start comes out as one batch: paced (qos.Pacer) at RELEASE_RATE per sensor
            self.pacer = Pacer(RELEASE_RATE * len(self.corrector.prefixes))
            self.pace_timer = self.create_timer(PACE_TICK, self._drain_tick)
        self.tracks = [SensorTrack(self, p, cfg, wimu_sensors, self.corrector, direct) for p in prefixes]
        self.by_prefix = {t.where: t for t in self.tracks}
        try:
            cals = core_calibration.si_calibrations(cfg['calibration'], [t.name for t in self.tracks])
        except core_calibration.CalibrationError as exc:
            raise ParameterValueError(f"parameter 'calibration': {exc}") from None
        for t in self.tracks:
            t.calibration = cals.get(t.name)
            if t.calibration is not None:
                self.get_logger().info(f'{t.where}: SI calibration ({t.calibration.date}) applied')
        preset = (f', {core_orientation.describe_fused_preset(self.tracks[0].preset)}'
                  if cfg['method'] == 'fused' else '')
        self.get_logger().info(
            f"method {cfg['method']}{preset} (N={cfg['history_size']}, "
            f"inclination {cfg['magnetic_inclination_deg']} deg) on "
            f"{', '.join(t.where + '/imu/data_raw' for t in self.tracks)}"
            + (f"; constraints ({cfg['constraint_mode']}): " + ', '.join(s.describe() for s in specs)
               if specs else ''))
        self.input_statuses = self.corrector is not None or not wimu_sensors
        """Joints' confidence; other IMUs' input checks (a status each, every second)."""
        if self.input_statuses or cfg['method'] == 'fused':  # (fused: an accelerometer's clips, once seen)
            self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', DIAGNOSTICS_QOS)
            self.create_timer(1.0, self.publish_diagnostics)

    def clock_notes(self) -> list[str]:
        """The clocks' decision lines not said yet (each sensor's once)."""
        notes = self.clocks.notes[self._clock_notes_said:]
        self._clock_notes_said = len(self.clocks.notes)
        if not self.sim_time:  # a recording replayed on system time looks like a clock of its own
            notes = [n + REPLAY_HINT if 'a clock of its own' in n else n for n in notes]
        return notes

    def on_direct(self, prefix: str, imu: bytes, mag: bytes | None) -> None:
        """lab: one sample from the driver stage, of the sensor whose topics start with
        ``prefix`` (resolved; mag first, as the driver publishes); a sensor this node does
        not follow is ignored, as its topics would be."""
        track = self.by_prefix.get(prefix)
        if track is None:
            return
        with self.lock:
            if mag is not None:
                track.on_mag(mag)
            track.on_imu(imu)

    def emit(self, released: list) -> None:
        """A constraint's released samples (in stamp order) out on their topics: at once, except
        a batch of more than PACE_BURST (the start hold's) and whatever comes while one is still
        going out, which wait in ``backlog`` and go out at the paced rate (``Pacer``: RELEASE_RATE
        samples/s per sensor), in order, their stamps unchanged; the timer drains it, and every
        new sample meanwhile (lab: in the driver's thread, under ``lock``)."""
        if self.pacer is None or (not self.backlog and len(released) <= PACE_BURST):
            for rel in released:
                SensorTrack.publish_released(rel)
            return
        if not self.backlog and self.pace_timer.is_canceled():
            self.pace_timer.reset()
        self.backlog.extend(released)
        self._drain()

    def _drain(self) -> None:
        """The samples of ``backlog`` the pacer allows now; the timer stops once it is empty after
        the start hold."""
        backlog = self.backlog
        n = self.pacer.take(time.monotonic(), len(backlog))
        for _ in range(n):
            SensorTrack.publish_released(backlog.popleft())
        if not backlog and not self.corrector.holding:
            self.pace_timer.cancel()

    def _drain_tick(self) -> None:
        with self.lock:
            self._drain()

    def close(self) -> None:
        """At shutdown nothing held is lost: the constraint's queued and held samples released
        (``ChainCorrector.flush``, as ``wimu process`` ends) and the backlog sent at the paced rate
        (at most PACE_CLOSE_WAIT s beyond its time at that rate)."""
        if self.corrector is None:
            return
        with self.lock:
            released = self.corrector.flush()
            if self.pacer is None:
                self.emit(released)
                return
            self.backlog.extend(released)
            deadline = time.monotonic() + len(self.backlog) / self.pacer.rate + PACE_CLOSE_WAIT
            while self.backlog and time.monotonic() < deadline:
                self._drain()
                if self.backlog:
                    time.sleep(PACE_TICK)  # (the pace itself: no one else to wait for)
            for rel in list(self.backlog):  # (past the deadline: the rest at once)
                SensorTrack.publish_released(rel)
            self.backlog.clear()

    def publish_diagnostics(self) -> None:
        """One status per joint: confidence of the heading it observes (core.constraint.diagnostics);
        one per sensor's input (core.units.input_status: units, dropped samples, its clock); one per
        sensor whose accelerometer saturated (core.saturation.SaturationLog.status), from its first clip."""
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        now = time.monotonic()
        with self.lock:
            found = list(core_constraint.diagnostics(self.corrector)) if self.corrector is not None else []
            for t in self.tracks:
                t.settle_clock(now)
                if self.input_statuses:
                    state, notes, offset = t.clock_state()
                    found.append(units.input_status(t.where, t.check, state, notes, offset,
                                                    (t.clock.shift_ns or 0) if t.clock is not None else 0,
                                                    t.no_field))
                if t.clips.spans:
                    found.append(t.clips.status(t.method.saturation))
        if not found:
            return
        for d in found:
            arr.status.append(DiagnosticStatus(level=bytes([d.level]), name=d.name, message=d.message,
                                               hardware_id='wimu_orientation',
                                               values=[KeyValue(key=k, value=v) for k, v in d.values]))
        self.pub_diag.publish(arr)


    def destroy_node(self):
        if self.axes_worker is not None:
            self.axes_worker.shutdown(wait=False, cancel_futures=True)
        return super().destroy_node()


def main(args=None) -> int:
    from wimu_ros.nodes.params import run_node
    return run_node(OrientationNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
