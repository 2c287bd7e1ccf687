"""The offline pipeline over a bag: calibration, orientation, joint angles; no ROS graph.

Same core and same rules as the live nodes, so a session gives the same numbers:

* pairing: ``core.pairing.Pairer`` per sensor, fed in bag order (imu/data_raw
  with imu/mag by exact stamp); samples still waiting at the end of the bag
  are left out, as in a live node that stops;
* rate and dt: ``core.rate.RateGate`` per sensor, as the node: the rate measured
  from the pairs' header stamps (``rate_hz`` only checked against it), then
  ``core.pairing.DtRule`` at that rate (first sample: 1 / rate; non-advancing
  stamps: 0);
* orientation: ``core.orientation.make_method(...).batch`` on chunks of pairs,
  the vectorised twin of the node's per-message ``update``;
* joint angles: the node's definitions (``auto``: paper for the paper method,
  else exact) on the chain (``core.chain``, ``chain``; default the arm of the
  shoulder, elbow and trunk sensors); exact/isb take only valid orientations.
  The node's joint merge (``core.joint_merge``) on the samples in stamp order,
  one JointState per stamp: the live node's last message of that stamp. A
  trunk is used while its newest sample is at most ``trunk_timeout`` s old.

Streaming and in bulk: messages are read in time order in chunks
(``BagReader.raw_chunks``), so memory stays flat however long the bag. The
sensor messages are decoded as numpy arrays (``bag.cdr_fast``), paired
(``Pairer.add_batch``) and timed (``DtRule.batch``) in bulk, and the results
serialised in bulk (byte for byte what rosbags would write) and inserted per
topic and chunk (``BagWriter.write_block``). Messages passed through are
copied as bytes: between two SQLite bags by SQLite (``copy_sqlite``: the input's
database file itself where that reads back the same, else its rows inside SQLite),
otherwise with ``write_many``. Raw packets (WimuPacket) are decoded through
``DriverCore`` when asked (``from_raw``) or when the bag has no sensor topics: each as
the AM packet it holds (``feed_record``), and their samples go to the tracks as arrays
(``SensorTrack.add_samples``) while the sensor messages are written.
"""
from __future__ import annotations

import os
import shutil
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from wimu_ros.bag import cdr_fast
from wimu_ros.bag import reader as rd
from wimu_ros.bag import writer as wr
from wimu_ros.bag.typestore import WIMU_PACKET
from wimu_ros.core import arm
from wimu_ros.core import calibration as cal_mod
from wimu_ros.core import chain as core_chain
from wimu_ros.core.clocks import ClockAligner
from wimu_ros.core import constraint as core_constraint
from wimu_ros.core import frames
from wimu_ros.core import mounting as core_mounting
from wimu_ros.core import orientation as core_orientation
from wimu_ros.core import saturation as core_saturation
from wimu_ros.core import units
from wimu_ros.core.driver_core import DriverCore
from wimu_ros.core.joint_merge import JointMerge
from wimu_ros.core.settings import (ConstraintSettings, DriverSettings, JointSettings, OrientationSettings,
                                    ProcessSettings, SettingError, Settings, shared)
from wimu_ros.core.layout import PacketDecoder
from wimu_ros.core.pairing import Pairer
from wimu_ros.core.rate import FALLBACK_HZ, RateGate
from wimu_ros.core.types import COV_NOT_PROVIDED, COV_ORIENTATION, COV_ZERO, ns_to_stamp

JOINT_TOPIC = '/arm/joint_states'
DIAGNOSTICS_TOPIC = '/diagnostics'


class AlignmentError(ValueError):
    """The mounting alignment asked for did not happen; the output bag is complete without it."""




@dataclass(frozen=True)
class ProcessOptions(Settings):
    """The offline pipeline's settings: each field is a stage's declaration (core.settings,
    ``shared``: the same default, range, choices and help as the live nodes' parameter and
    the ``wimu process`` flag), checked when built; ``chunk`` is the only field of its own.

    Empty values mean what the declarations say: ``rate_hz`` 0 measures only (decoded
    packets: 20 Hz packet-number stamps); ``prefixes`` empty reads every P/imu/data_raw
    in the bag (``auto`` fused preset: shimmer for /wimu/<name>, default for the others);
    ``from_raw`` False decodes /wimu/raw only when the bag has no sensor topics or a
    ``calibration`` and no ``prefixes``; ``reference_window`` [0, 0] captures nothing;
    ``constraint_hold`` 0 holds ``OFFLINE_HOLD`` s with a reference window, else
    ``ESTIMATED_AXES_HOLD`` s where a hinge's or elbow's axes are estimated (counted from the
    joint's first motion, ``core.constraint.REST_HOLD``), else nothing."""

    method: str = shared(OrientationSettings, 'method')
    fused_preset: str = shared(OrientationSettings, 'fused_preset')
    accel_range_g: float = shared(OrientationSettings, 'accel_range_g')
    history_size: int = shared(OrientationSettings, 'history_size')
    magnetic_inclination_deg: float = shared(OrientationSettings, 'magnetic_inclination_deg')
    rate_hz: float = shared(OrientationSettings, 'rate_hz')
    prefixes: list = shared(OrientationSettings, 'prefixes')
    max_skew: float = shared(JointSettings, 'max_skew')
    definition: str = shared(JointSettings, 'definition')
    side: str = shared(JointSettings, 'side')
    shoulder_sensor: str = shared(JointSettings, 'shoulder_sensor')
    elbow_sensor: str = shared(JointSettings, 'elbow_sensor')
    trunk_sensor: str = shared(JointSettings, 'trunk_sensor')
    trunk_timeout: float = shared(JointSettings, 'trunk_timeout')
    chain: str = shared(JointSettings, 'chain')
    mounting_file: str = shared(JointSettings, 'mounting_file')
    reference_window: list = shared(JointSettings, 'reference_window')
    reference_posture_deg: list = shared(JointSettings, 'reference_posture_deg')
    reference_heading_deg: float = shared(JointSettings, 'reference_heading_deg')
    reference_estimate_heading: bool = shared(JointSettings, 'reference_estimate_heading')
    reference_max_motion_deg: float = shared(JointSettings, 'reference_max_motion_deg')
    constraints: list = shared(ConstraintSettings, 'constraints')
    constraint_mode: str = shared(ConstraintSettings, 'constraint_mode')
    constraint_hold: float = shared(ConstraintSettings, 'constraint_hold')
    calibration: str = shared(ProcessSettings, 'calibration')
    from_raw: bool = shared(ProcessSettings, 'from_raw')
    storage: str = shared(ProcessSettings, 'storage')
    smooth: bool = shared(ProcessSettings, 'smooth')
    save_mounting: str = shared(ProcessSettings, 'save_mounting')
    sensors: list = shared(DriverSettings, 'sensors')
    chunk: int = 2000
    """Sensor messages per bulk step (memory, not results)."""

    def stage(self, stage: type) -> Settings:
        """The settings object of ``stage`` (core.settings) holding these options' values of
        its declarations (the same declaration objects; the rest its defaults)."""
        own = stage.declarations()
        return stage(**{n: getattr(self, n) for n, d in self.declarations().items() if own.get(n) is d})

    def orientation(self) -> OrientationSettings:
        """The orientation stage's settings object of these options."""
        return self.stage(OrientationSettings)

    @property
    def named_prefixes(self) -> list[str] | None:
        """The prefixes asked for (``''``: ROS's empty list), None when none are."""
        named = [p for p in self.prefixes if p]
        return named or None

    @property
    def constraint_specs(self) -> list[str]:
        return [c for c in self.constraints if c]

    @property
    def capture_window(self) -> tuple[float, float] | None:
        """``reference_window`` as (t0, t1) s; None for [0, 0] (``JointSettings.capture_window``)."""
        return self.stage(JointSettings).capture_window

    def sensor_map(self) -> dict[int, str]:
        """{node id: name} of ``sensors`` (the decoded packets' sensors)."""
        return self.stage(DriverSettings).sensor_map()

    def resolved_definition(self) -> str:
        return arm.resolve_definition(self.definition, self.method)

    def chain_model(self) -> core_chain.Chain:
        """The chain of these options (core.chain.from_settings)."""
        return core_chain.from_settings(self.chain, self.shoulder_sensor, self.elbow_sensor, self.trunk_sensor)

    def alignment(self, chain: core_chain.Chain | None = None) -> core_mounting.Alignment | None:
        """The joint angles' mounting alignment from these options (None: none asked), on
        the segments of ``chain`` (default: ``chain_model()``); SettingError for a reference
        posture that does not fit it."""
        window = self.capture_window
        if self.save_mounting and window is None:
            raise ValueError('save_mounting needs a reference window to capture the mounting from')
        if not self.mounting_file and window is None:
            return None
        chain = chain or self.chain_model()
        core_mounting.check_posture_setting(chain, self.reference_posture_deg)
        return core_mounting.make_alignment(
            self.resolved_definition(), chain, core_mounting.Posture.of_settings(self.stage(JointSettings)),
            self.reference_max_motion_deg, window, self.mounting_file or None)


@dataclass
class ProcessReport:
    """What ``process`` read and wrote."""

    read: int = 0
    copied: int = 0
    counts: dict[str, int] = field(default_factory=dict)
    pairs: dict[str, int] = field(default_factory=dict)
    replaced: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    """Damage in the input: undecodable messages and damaged regions skipped (bag/reader.py),
    and configured rates the stamps contradict (core.rate)."""
    fallbacks: dict[str, int] = field(default_factory=dict)
    """fused only: orientations per sensor computed as ecompass for want of a gyro sample."""
    rates: dict[str, float | None] = field(default_factory=dict)
    """Sample rate per sensor measured from the stamps (Hz)."""


IMU_ROW = np.dtype([('sec', '<i4'), ('nanosec', '<u4'), ('stamp', '<i8'), ('log_time', '<i8'),
                    ('frame', '<i4'), ('shift', '<i8'), ('angular_velocity', '<f8', (3,)),
                    ('angular_velocity_covariance', '<f8', (9,)), ('linear_acceleration', '<f8', (3,)),
                    ('linear_acceleration_covariance', '<f8', (9,))])
"""One input IMU message: what the orientation needs and what imu/data copies from it."""
MAG_ROW = np.dtype([('stamp', '<i8'), ('magnetic_field', '<f8', (3,))])


class SensorTrack:
    """One sensor: pairing, dt rule, orientation method; messages in, results out, in bulk."""

    def __init__(self, prefix: str, opts: ProcessOptions, wimu_sensor: bool, source: str | None = None,
                 clocks: ClockAligner | None = None) -> None:
        self.prefix = rd.normalize_prefix(prefix)
        self.name = rd.sensor_name(prefix)
        self.source = source or rd.prefix_topic(self.prefix, rd.DATA_RAW)
        """The topic its IMU samples are read from (``reader.imu_input``)."""
        self.clocks = clocks
        """Header stamps on a clock of the sensor's own are moved onto the bag's receive clock
        for the pairing (core.clocks), and imu/data and rpy are written with the moved stamps."""
        self.pairer = Pairer()
        self.gate = RateGate(self.prefix or '/', opts.rate_hz or None, hold=opts.method == 'fused')
        self.preset = core_orientation.resolve_fused_preset(opts.fused_preset, wimu_sensor)
        self.method = core_orientation.make_method(opts.orientation(), wimu_sensor=wimu_sensor)
        self.frames: list[str] = []
        self._frame_ix: dict[str, int] = {}
        self.pending: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self.count = 0
        self.calibration: cal_mod.EllipsoidCalibration | None = None
        """An SI calibration (``domain: si``) applied to the samples before the orientation."""
        self.use_mag = True
        """False: VQF runs without the magnetometer (6D; magnetometer-free constraint mode)."""
        self.fallbacks = 0
        self.check = units.SampleCheck(self.source, rd.prefix_topic(self.prefix, rd.MAG))
        """Units and non-finite numbers (core.units), the orientation node's rule."""
        self.clips = core_saturation.SaturationLog(self.source)
        """The accelerometer's clipped shocks by time (fused: the samples not used for the tilt)."""

    def frame(self, frame_id: str) -> int:
        ix = self._frame_ix.get(frame_id)
        if ix is None:
            ix = self._frame_ix[frame_id] = len(self.frames)
            self.frames.append(frame_id)
        return ix

    def add(self, is_mag: np.ndarray, imu_times: np.ndarray, imu_raws: list[Any],
            mag_raws: list[Any], undecodable: Callable[[int, int, Exception], None] | None = None) -> None:
        """This sensor's messages: ``is_mag`` their kinds in bag order (data_raw False, mag
        True), then the data_raw messages' log times and CDR bytes, and the mag ones'.

        A message that does not deserialise is left out (as the per-message path
        skips it): ``undecodable(0 data_raw | 1 mag, its position, exception)``.
        """
        kinds = np.asarray(is_mag, dtype=bool)
        bad: list[list[int]] = [[], []]

        def failed(kind: int) -> Callable[[int, Exception], None]:
            def note(k: int, exc: Exception) -> None:
                bad[kind].append(k)
                if undecodable is not None:
                    undecodable(kind, k, exc)
            return note
        imu_groups = cdr_fast.decode(wr.IMU, imu_raws, failed(0))
        mag_groups = cdr_fast.decode(wr.MAG, mag_raws, failed(1))
        if bad[0] or bad[1]:
            keep_imu = np.ones(len(imu_raws), bool)
            keep_imu[bad[0]] = False
            keep_mag = np.ones(len(mag_raws), bool)
            keep_mag[bad[1]] = False
            keep = np.empty(len(kinds), bool)
            keep[~kinds], keep[kinds] = keep_imu, keep_mag
            kinds = kinds[keep]
            imu_times = np.asarray(imu_times)[keep_imu]
            imu_groups = _renumber(imu_groups, keep_imu)
            mag_groups = _renumber(mag_groups, keep_mag)
            imu_raws = [r for r, k in zip(imu_raws, keep_imu) if k]
            mag_raws = [r for r, k in zip(mag_raws, keep_mag) if k]
        imus = np.zeros(len(imu_raws), IMU_ROW)
        for g in imu_groups:
            r = g.rec
            row = imus[g.index]
            row['sec'], row['nanosec'] = r['header.stamp.sec'], r['header.stamp.nanosec']
            row['frame'] = self.frame(g.layout.strings[0])
            for f in ('angular_velocity', 'linear_acceleration'):
                row[f] = cdr_fast.vec3_of(r, f)
                row[f + '_covariance'] = r[f + '_covariance']
            imus[g.index] = row
        imus['stamp'] = imus['sec'].astype(np.int64) * 1_000_000_000 + imus['nanosec']
        imus['log_time'] = imu_times
        mags = np.zeros(len(mag_raws), MAG_ROW)
        for g in mag_groups:
            mags['stamp'][g.index] = cdr_fast.stamps_of(g.rec)
            mags['magnetic_field'][g.index] = cdr_fast.vec3_of(g.rec, 'magnetic_field')
        kinds, imus, mags = self._checked(kinds, imus, mags)
        if self.clocks is not None:  # the pairs' stamps downstream; pairing and dt on the sensor's own
            imus['shift'] = self.clocks.shift(self.source, imus['stamp'], imus['log_time'])
        self._pair(kinds, imus, mags)

    def add_samples(self, s: wr.SampleArrays, log_times: np.ndarray) -> bool:
        """Decoded samples (``wr.sample_arrays`` of DriverCore readings, ``log_times`` theirs):
        this sensor's go in as the driver node's messages would (mag before data_raw), from
        the arrays, not from the messages' bytes. False when none is this sensor's."""
        sel = np.flatnonzero(s.sensors == self.name)
        if not len(sel):
            return False
        has_mag = s.has_mag[sel]
        first = np.arange(len(sel)) + np.cumsum(has_mag) - has_mag   # each sample's first message
        kinds = np.zeros(len(sel) + int(has_mag.sum()), bool)
        kinds[first[has_mag]] = True
        imus = np.zeros(len(sel), IMU_ROW)
        imus['stamp'] = s.stamps[sel]
        imus['sec'], imus['nanosec'] = np.divmod(imus['stamp'], 1_000_000_000)
        imus['log_time'] = np.asarray(log_times)[sel]
        imus['frame'] = [self.frame(s.frames[k]) for k in sel.tolist()]
        imus['angular_velocity'] = s.gyro[sel]
        imus['angular_velocity_covariance'] = np.where(s.has_gyro[sel][:, None], COV_ZERO, COV_NOT_PROVIDED)
        imus['linear_acceleration'] = s.accel[sel]
        imus['linear_acceleration_covariance'] = np.where(s.has_accel[sel][:, None], COV_ZERO, COV_NOT_PROVIDED)
        mags = np.zeros(int(has_mag.sum()), MAG_ROW)
        mags['stamp'] = s.stamps[sel][has_mag]
        mags['magnetic_field'] = s.mag[sel][has_mag]
        self._pair(*self._checked(kinds, imus, mags))
        return True

    def _checked(self, kinds: np.ndarray, imus: np.ndarray, mags: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Non-finite samples dropped, units judged (core.units.SampleCheck, the node's rule)."""
        keep_imu = self.check.imu_rows(imus['stamp'], imus['linear_acceleration'], imus['angular_velocity'],
                                       imus['angular_velocity_covariance'][:, 0] != -1.0,
                                       imus['linear_acceleration_covariance'][:, 0] != -1.0)
        keep_mag = self.check.mag_rows(mags['stamp'], mags['magnetic_field'])
        if keep_imu.all() and keep_mag.all():
            return kinds, imus, mags
        keep = np.empty(len(kinds), bool)
        keep[~kinds], keep[kinds] = keep_imu, keep_mag
        return kinds[keep], imus[keep_imu], mags[keep_mag]

    def _pair(self, kinds: np.ndarray, imus: np.ndarray, mags: np.ndarray) -> None:
        """Messages (``kinds``: mag True, in order) into the pairer; the pairs' stamps to the rate."""
        stamps = np.empty(len(kinds), np.int64)
        stamps[~kinds] = imus['stamp']
        stamps[kinds] = mags['stamp']
        part = self.pairer.add_batch(kinds, stamps, imus, mags)
        self.gate.observe(part[0])  # the pairs' stamps, towards the rate
        self.pending.append(part)

    def run(self, final: bool = False) -> dict[str, Any] | None:
        """Orientation of the pending pairs (vectorised); None when there are none. With
        ``fused`` the first pairs wait for the rate (core.rate.RateGate, as the node);
        ``final``: the end of the bag, they go in any case."""
        parts = [p for p in self.pending if len(p[0])]
        if final:
            self.gate.finish()
        if not parts or not self.gate.ready:
            self.pending = parts
            return None
        self.pending = []
        stamp, imu, mag, has_mag = (np.concatenate(c) for c in zip(*parts))
        accel = imu['linear_acceleration'].copy()
        gyro = np.where((imu['angular_velocity_covariance'][:, 0] != -1.0)[:, None],
                        imu['angular_velocity'], np.nan)
        mag_v = np.where(has_mag[:, None], mag['magnetic_field'], np.nan)
        if self.calibration is not None:
            accel, mag_v, gyro = cal_mod.apply_si(self.calibration, accel, mag_v, gyro)
        dts = self.gate.dts(stamp)
        out = self.method.batch(accel, mag_v if self.use_mag else None, gyro, dts)
        out.update(accel=accel, mag=mag_v, gyro=gyro, dt=dts)
        if 'fallback' in out:
            self.fallbacks += int(np.count_nonzero(out['fallback']))
        out['stamp'] = stamp + imu['shift']  # on the receive clock where the sensor's own is off (core.clocks)
        if 'accel_skipped' in out:
            self.clips.add(out['stamp'] * 1e-9, out['accel_skipped'])
        out['log_time'] = imu['log_time']
        out['imu'] = imu
        self.count += len(stamp)
        return out


def _renumber(groups: list[cdr_fast.Group], keep: np.ndarray) -> list[cdr_fast.Group]:
    """Groups' positions among the kept messages only."""
    new_pos = np.cumsum(keep) - 1
    return [cdr_fast.Group(g.layout, new_pos[g.index], g.rec) for g in groups]


class _Queue:
    """One role's orientations waiting to be joined: stamps, log times, values."""

    def __init__(self) -> None:
        self.stamp = np.zeros(0, np.int64)
        self.log = np.zeros(0, np.int64)
        self.value: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.stamp)

    def push(self, stamp: np.ndarray, log: np.ndarray, value: np.ndarray) -> None:
        self.stamp = np.concatenate([self.stamp, stamp])
        self.log = np.concatenate([self.log, log])
        self.value = value if self.value is None else np.concatenate([self.value, value])

    def take(self, limit: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The entries with stamp <= limit (in queue order); the others stay."""
        sel = self.stamp <= limit
        out = (self.stamp[sel], self.log[sel],
               self.value[sel] if self.value is not None else np.zeros((0, 3)))
        keep = ~sel
        self.stamp, self.log = self.stamp[keep], self.log[keep]
        if self.value is not None:
            self.value = self.value[keep]
        return out


class JointMerger:
    """The sensors' orientation streams -> joint angles, in stamp order and in bulk.

    Each chunk's samples, up to the stamp no sensor can still send an earlier one
    of, go through ``core.joint_merge.JointMerge.batch`` in (stamp, segment) order,
    the live node's rule; of each stamp the output of its last sample is kept (the
    node's last message of that stamp). The angles: ``chain.angles``.
    """

    def __init__(self, definition: str, chain: core_chain.Chain, side: str, max_queue: int,
                 max_skew: float = 0.0, alignment: core_mounting.Alignment | None = None,
                 trunk_timeout: float = 1.0) -> None:
        self.definition = definition
        self.chain = chain
        self.alignment = alignment
        self.captured: list[core_mounting.Mounting] = []
        self.errors: list[core_mounting.MountingError] = []
        self.side = side
        self.names = chain.names(side)
        self.max_queue = max_queue
        self.roles = chain.required + ((chain.reference,) if chain.reference else ())
        self.merge = JointMerge.of_seconds(chain.required, self.roles[len(chain.required):], max_skew,
                                           trunk_timeout)
        self.queues = {r: _Queue() for r in self.roles}

    def push(self, role: str, res: dict[str, Any]) -> None:
        if self.definition == 'paper':
            values = np.stack([res['pitch'], res['yaw'], res['roll']], axis=-1)
            keep = np.ones(len(values), dtype=bool)
        else:
            values = frames.quat_to_matrix(res['quat'])
            keep = np.asarray(res['valid'], dtype=bool)
        self.queues[role].push(np.asarray(res['stamp'], np.int64)[keep],
                               np.asarray(res['log_time'], np.int64)[keep], values[keep])

    def pop(self, final: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(stamps, log_times, angles (m, 5)) of every stamp that can no longer change."""
        queues = [self.queues[r] for r in self.roles]
        none = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, len(self.names))))
        if final or any(len(q) > self.max_queue for q in queues):
            if not any(len(q) for q in queues):
                return none
            limit = max(int(q.stamp[-1]) for q in queues if len(q))
        elif all(len(q) for q in queues):
            limit = min(int(q.stamp[-1]) for q in queues)
        else:
            return none
        taken = [q.take(limit) for q in queues]
        if not any(len(t[0]) for t in taken):
            return none
        stamp = np.concatenate([t[0] for t in taken])
        role = np.concatenate([np.full(len(t[0]), k, np.int8) for k, t in enumerate(taken)])
        log = np.concatenate([t[1] for t in taken])
        values = np.concatenate([t[2] for t in taken if len(t[0])])
        order = np.lexsort((role, stamp))  # stable: queue order among equal (stamp, role)
        stamp, role, log = stamp[order], role[order], log[order]
        end = np.r_[stamp[1:] != stamp[:-1], True]
        res = self.merge.batch(role, stamp, values[order], select=end)  # each stamp's last sample's output
        if not len(res.event):
            return none
        group = np.cumsum(np.r_[True, end[:-1]]) - 1
        group_log = np.maximum.reduceat(log, np.flatnonzero(np.r_[True, end[:-1]]))
        stamps, logs, values = res.stamp, group_log[group[res.event]], dict(res.values)
        if self.alignment is not None:
            values, event = self.alignment.align(ns_to_stamp(stamps), values)
            if isinstance(event, core_mounting.MountingError):
                self.errors.append(event)  # as the node: logged, the angles go on
            elif event is not None:
                self.captured.append(event)
        angles = self.chain.angles(self.definition, values, self.side)
        return stamps, logs, np.asarray(angles).reshape(-1, len(self.names))


OFFLINE_HOLD = 600.0
"""s: the start hold of ``wimu process`` with a constraint and a reference window (offline
the delay costs nothing)."""
_DEFAULTS = core_constraint.Settings()
ESTIMATED_AXES_HOLD = _DEFAULTS.axis_time + _DEFAULTS.axis_delay + 3.0
"""s: the start hold of ``wimu process`` with a hinge or elbow constraint whose axes are
estimated from the data (no reference window): the start comes out once the axes and the
heading are known, each sample turned by the heading estimated about it, instead of in the
child's own 6D heading; the first span's axes, their delay and 3 s (the pairs collected meanwhile
establish the heading at once, ``JointEstimator._backfill``), so that where the first span gives
no axes the samples held stay few and bounded (memory flat in the bag length)."""


def _constraint_stage(opts: ProcessOptions, tracks: dict[str, SensorTrack]
                      ) -> core_constraint.OfflineConstraints | None:
    """The joint constraints of ``opts`` over these sensors (None: none asked)."""
    specs = opts.constraint_specs
    if not specs:
        return None
    if opts.method != 'fused':
        raise core_constraint.ConstraintError(f'--constraint needs --method fused (the gyroscope and '
                                              f'VQF), not {opts.method}')
    method = next(iter(tracks.values())).method  # the same fused settings for every sensor
    estimated = any(sp.kind in core_constraint.AXIS_KINDS and sp.axis_a is None
                    for sp in map(core_constraint.parse_spec, specs))
    hold = opts.constraint_hold or (OFFLINE_HOLD if opts.capture_window is not None
                                    else ESTIMATED_AXES_HOLD if estimated else 0.0)
    stage = core_constraint.OfflineConstraints(specs, list(tracks), opts.constraint_mode,
                                               opts.rate_hz or FALLBACK_HZ, opts.smooth,
                                               core_constraint.Settings(startup_hold=float(hold)),
                                               vqf=(method.vqf_params, method.gyro_sampling))
    for p in stage.prefixes:
        tracks[p].use_mag = opts.constraint_mode == 'combined' or p in stage.corrector.mag_prefixes
    return stage


def _calibrations(spec: str | None, sensors: dict[int, str]) -> Callable[[int], Any] | None:
    """node id -> Calibration for decoded packets, from a file (its own node; a file naming no
    node or another one is refused) or a directory; None = defaults."""
    if not spec:
        return None
    path = Path(spec)
    if path.is_dir():
        return lambda nid: cal_mod.load_or_default(path, nid)[0]
    one = cal_mod.for_nodes(cal_mod.load(path), sensors, str(path))
    return lambda nid: one if one.node_id == nid else cal_mod.shimmer_default(node_id=nid)


class Progress:
    """A text progress bar on a terminal, and one summary line at the end in any case."""

    def __init__(self, total: int, stream: TextIO | None = None) -> None:
        self.total = max(int(total), 1)
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, 'isatty', lambda: False)())
        self._shown = -1

    def update(self, done: int) -> None:
        if not self.tty:
            return
        pct = min(100, done * 100 // self.total)
        if pct != self._shown:
            self._shown = pct
            bar = '#' * (pct // 4) + '.' * (25 - pct // 4)
            self.stream.write(f'\r[{bar}] {pct:3d}% {done}/{self.total} messages')
            self.stream.flush()

    def finish(self, text: str) -> None:
        if self.tty:
            self.stream.write('\r' + ' ' * 60 + '\r')
        self.stream.write(text + '\n')
        self.stream.flush()


def process(inp: str | Path, out: str | Path, opts: ProcessOptions | None = None,
            progress: Progress | None = None) -> ProcessReport:
    """Run the pipeline over ``inp``; ``out`` gets the input plus imu/data, rpy, joint states.

    Input topics the pipeline writes itself (orientations, joint states, and the
    sensor topics when packets are decoded) are replaced, not copied. A message
    of the input that does not deserialise is skipped (``report.warnings``).
    OUT is written under a temporary name beside it and moved in place only once
    complete: a run that fails leaves nothing at ``out``.
    """
    out = Path(out)
    if out.exists():
        raise FileExistsError(f'{out}: output bag exists already')
    wr.check_parent(out)
    work = Path(tempfile.mkdtemp(prefix=f'.{out.name}.partial-', dir=out.absolute().parent))
    try:
        return _process(inp, out, work / out.name, opts, progress)
    except rd.DB_ERRORS as exc:  # a damaged database (the bulk copy reads it with SQLite itself)
        raise ValueError(f'{inp}: damaged sqlite3 bag, cannot read it: {" ".join(str(exc).split())}') from None
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _process(inp: str | Path, out: Path, tmp: Path, opts: ProcessOptions | None,
             progress: Progress | None) -> ProcessReport:
    opts = opts or ProcessOptions()
    definition = opts.resolved_definition()
    report = ProcessReport()
    with rd.BagReader(inp, warn=report.warnings.append) as bag:
        found = rd.imu_prefixes(bag.topics)
        asked = opts.named_prefixes
        node_sensors = opts.sensor_map()
        # a calibration goes to the raw packets, unless SI topics are named (--prefix)
        from_raw = opts.from_raw or (wr.RAW_TOPIC in bag.topics and (
            (bool(opts.calibration) and asked is None) or not found))
        if from_raw and wr.RAW_TOPIC not in bag.topics:
            raise ValueError(f'{inp}: no raw packets ({wr.RAW_TOPIC}) to decode')
        driver = None
        if from_raw:
            driver = DriverCore(DriverSettings.for_sensors(node_sensors, rate_hz=opts.rate_hz or FALLBACK_HZ),
                                PacketDecoder.from_config(), calibrations=_calibrations(opts.calibration, node_sensors))
            prefixes = [f'/wimu/{n}' for n in node_sensors.values()]
        elif asked is not None:
            prefixes = [rd.normalize_prefix(p) for p in asked]
            missing = [p for p in prefixes if rd.imu_input(bag.topics, p) is None]
            if missing:  # a bad setting (exit 2): the option, and what the bag has
                has = sorted(set(found) | set(rd.data_only_prefixes(bag.topics)))
                raise SettingError('--prefix ' + ', '.join(repr(p or '/') for p in missing)
                                   + f': not in {inp} (no P/{rd.DATA_RAW} nor sensor_msgs/Imu P/{rd.DATA}); '
                                   + 'its prefixes: ' + (', '.join(p or '/' for p in has) or 'none'))
        else:
            prefixes = found or rd.data_only_prefixes(bag.topics)
        if not prefixes:
            raise ValueError(f'{inp}: no sensor topics (P/{rd.DATA_RAW} or P/{rd.DATA}) and no raw packets')
        # the WIMU's own sensors (decoded here or found as /wimu/<name>) are Shimmer2r
        clocks = ClockAligner()
        tracks = {p: SensorTrack(p, opts, from_raw or (asked is None and p.startswith('/wimu/')),
                                 None if from_raw else rd.imu_input(bag.topics, p), clocks)
                  for p in prefixes}
        for t in tracks.values():
            if t.source != rd.prefix_topic(t.prefix, rd.DATA_RAW):
                report.notes.append(f'{t.source}: read as the samples ({t.prefix or "/"} has no {rd.DATA_RAW}); '
                                    'its orientation is replaced by this method\'s')
        if opts.method == 'fused':
            presets = sorted({t.preset for t in tracks.values()})
            report.notes += [core_orientation.describe_fused_preset(pr) + ' for '
                             + ', '.join(t.prefix or '/' for t in tracks.values() if t.preset == pr)
                             for pr in presets]
        if opts.calibration and not from_raw:  # SI topics: domain-si fits only, each on its sensor
            named = {t.name: t for t in tracks.values()}
            for name, c in cal_mod.si_calibrations([opts.calibration], list(named)).items():
                named[name].calibration = c
                report.notes.append(f'{named[name].prefix or "/"}: SI calibration ({c.date}) applied')
        constraints = _constraint_stage(opts, tracks)
        if constraints is not None and opts.constraint_mode == 'combined':
            report.warnings += [core_constraint.no_field_note(p) for p in sorted(constraints.prefixes)
                                if rd.prefix_topic(p, rd.MAG) not in bag.topics]  # (6D IMUs; the node's words)
        by_name = {t.name: t for t in tracks.values()}
        chain = opts.chain_model()
        sensors = chain.sensors
        needed = [sensors[s] for s in chain.required]
        arm_found = all(n in by_name for n in needed)
        if not arm_found:
            report.notes.append('no joint angles: need sensors ' + ', '.join(map(repr, needed))
                                + f', have {sorted(by_name)}')
        ref = chain.reference
        if arm_found and ref is not None and sensors[ref] in by_name:
            if definition == 'paper':
                report.notes.append(f'trunk sensor {sensors[ref]!r} left out: the paper definition has no '
                                    'thorax (use --definition exact or isb)')
            else:
                report.notes.append(f'trunk sensor {sensors[ref]!r}: shoulder angles relative to the thorax')
        if ref is None or sensors[ref] not in by_name:
            chain = chain.without_reference()
        chain = chain.for_definition(definition)
        roles = {by_name[sensors[s]].prefix: s for s in chain.sensors} if arm_found else {}
        merger = JointMerger(definition, chain, opts.side, 4 * opts.chunk, opts.max_skew, opts.alignment(chain),
                             opts.trunk_timeout)
        inputs: dict[str, tuple[SensorTrack, str]] = {}
        written = {JOINT_TOPIC} if arm_found else set()
        for p, track in tracks.items():
            inputs[track.source] = (track, 'imu')
            inputs[rd.prefix_topic(p, rd.MAG)] = (track, 'mag')
            written |= {rd.prefix_topic(p, rd.DATA), rd.prefix_topic(p, rd.RPY)}
            if from_raw:
                written |= {rd.prefix_topic(p, rd.DATA_RAW), rd.prefix_topic(p, rd.MAG)}
        report.replaced = sorted(t for t in written if t in bag.topics)
        progress = progress or Progress(bag.message_count)

        step_size = max(1, 4 * opts.chunk)  # messages read per bulk step

        with wr.BagWriter(tmp, opts.storage, durable=False, scratch=True) as dst:
            def write(outs: dict[str, dict[str, Any]]) -> None:
                for prefix, res in outs.items():
                    _write_orientations(dst, tracks[prefix], res)
                    role = roles.get(prefix)
                    if role is not None:
                        merger.push(role, res)
                if constraints is not None:  # the joints' confidence, as the live node's /diagnostics
                    stamps = [(wr.seconds_to_ns(t), s) for t, s in constraints.take_diagnostics()]
                    dst.write_many([(DIAGNOSTICS_TOPIC, wr.DIAGNOSTIC_ARRAY, ns,
                                     wr.diagnostic_array_cdr(ns, statuses, 'wimu process'))
                                    for ns, statuses in stamps])

            def flush(track: SensorTrack, final: bool = False) -> None:
                res = track.run(final)
                if res is None:
                    return
                if constraints is not None and track.prefix in constraints.prefixes:
                    write(constraints.feed(track.prefix, res))  # B in A's heading frame
                else:
                    write({track.prefix: res})

            def write_joints(final: bool = False) -> None:
                if not arm_found:
                    return
                stamps, logs, angles = merger.pop(final)
                if len(stamps):
                    lay = cdr_fast.joint_state_layout(merger.names)
                    dst.write_block(JOINT_TOPIC, wr.JOINT_STATE, logs, cdr_fast.encode_buffer(
                        lay, len(stamps), {**cdr_fast.stamp_fields(stamps), 'position': angles}), lay.size)

            def step(chunk: rd.RawChunk) -> None:
                """One stretch of the bag: copies, sensor messages to their tracks, results."""
                if not copied_in_sqlite:
                    dst.write_many([it for it in chunk.items() if it[0] not in written])
                if driver is not None:
                    sensor, samples, times = _decode_packets(driver, bag, chunk, inputs)
                    dst.write_many(sensor)
                    for track in tracks.values():
                        if track.add_samples(samples, times):
                            flush(track)
                    write_joints()
                    return
                for track in tracks.values():
                    topics = (track.source, rd.prefix_topic(track.prefix, rd.MAG))
                    imu_at, mag_at = chunk.select(topics[0]), chunk.select(topics[1])
                    if not (len(imu_at) or len(mag_at)):
                        continue
                    order = np.argsort(np.concatenate([imu_at, mag_at]), kind='stable')
                    is_mag = np.r_[np.zeros(len(imu_at), bool), np.ones(len(mag_at), bool)][order]

                    def skip(kind: int, k: int, exc: Exception, at: np.ndarray) -> None:
                        i = int(at[k])
                        bag.undecodable(topics[kind], chunk.topics[chunk.index[i]][1], int(chunk.times[i]),
                                        exc, chunk.first.get(topics[kind], 0) + k)
                    data = chunk.data
                    track.add(is_mag, chunk.times[imu_at], [data[k] for k in imu_at.tolist()],
                              [data[k] for k in mag_at.tolist()],
                              lambda kind, k, exc: skip(kind, k, exc, imu_at if kind == 0 else mag_at))
                    flush(track)
                write_joints()

            # messages passed through: copied inside SQLite when both bags are SQLite ones
            files = bag.sqlite_files()
            pass_through = {t for t in bag.topics if t not in written}
            copied_in_sqlite = files is not None and dst.copy_sqlite(files, pass_through)
            needed = None
            if copied_in_sqlite:
                needed = {wr.RAW_TOPIC} if driver is not None else set(inputs)
                # messages not read here: the copied ones, and replaced ones (as the bag lists them)
                report.read = sum(dst.counts.get(t, 0) for t in pass_through - needed) + sum(
                    bag.topics[t].count for t in written - needed if t in bag.topics)
            for chunk in bag.raw_chunks(needed, step_size):
                report.read += len(chunk)
                step(chunk)
                progress.update(report.read)
            report.copied = sum(n for topic, n in dst.counts.items() if topic not in written)
            for track in tracks.values():
                flush(track, final=True)
            if constraints is not None:
                write(constraints.finish())
                report.notes += constraints.notes()
            write_joints(final=True)
            progress.update(report.read)
            report.counts = dict(dst.counts)
        os.rename(tmp, out)  # complete: in place
        skipped = bag.skipped_summary()
        if skipped:
            report.warnings.append(skipped)
        report.pairs = {t.name: t.count for t in tracks.values()}
        report.fallbacks = {t.name: t.fallbacks for t in tracks.values() if t.fallbacks}
        for name, n in sorted(report.fallbacks.items()):
            report.notes.append(f'method fused: {n} of {by_name[name].count} orientations of {name} '
                                'are ecompass (no usable gyroscope sample)')
        report.warnings += [n for t in tracks.values() for n in t.check.notes + t.check.dropped_notes()]
        report.warnings += clocks.notes + clocks.drift_notes()
        for t in tracks.values():
            clipped = t.clips.note(t.method.saturation) if hasattr(t.method, 'saturation') else None
            if clipped:
                report.warnings.append(clipped)
            limit = getattr(t.method, 'bias_at_limit', lambda: None)()
            if limit is not None:
                report.warnings.append(
                    f'{t.source}: the fused filter\'s gyro bias estimate is at its limit, {limit[1]:g} deg/s (VQF '
                    f'biasClip; fused preset {t.preset}): the gyroscope\'s bias is likely larger and the 6D heading '
                    'drifts; --fused-preset large_bias and a few seconds held still at the start learn it')
        report.rates = {t.name: t.gate.rate for t in tracks.values()}
        report.notes += [t.gate.note for t in tracks.values() if t.gate.note and not t.gate.warning]
        report.warnings += [t.gate.note for t in tracks.values() if t.gate.warning]
        for m in merger.captured:
            report.notes.append(m.describe())
        if opts.save_mounting and merger.captured:
            core_mounting.save(merger.captured[-1], opts.save_mounting)
            report.notes.append(f'mounting saved to {opts.save_mounting}')
    progress.finish(summary(report, out))
    problem = str(merger.errors[0]) if merger.errors else None
    if problem is None and merger.alignment is not None and arm_found:
        problem = merger.alignment.unfinished()
    if problem:
        raise AlignmentError(f'{inp}: {problem}; {out} is complete but its joint angles are not aligned '
                             '(as the live node would publish them)')
    return report


def summary(report: ProcessReport, out: str | Path) -> str:
    """The one-line result of a run."""
    pairs = ', '.join(f'{k} {v}' + (f' ({report.fallbacks[k]} as ecompass: no gyro)'
                                     if report.fallbacks.get(k) else '')
                      for k, v in sorted(report.pairs.items()))
    return (f'read {report.read} messages, copied {report.copied}; orientations: {pairs}; '
            f'{report.counts.get(JOINT_TOPIC, 0)} joint states -> {out}')


def _decode_packets(driver: DriverCore, bag: rd.BagReader, chunk: rd.RawChunk, inputs: dict[str, Any]
                    ) -> tuple[list[tuple[str, str, int, bytes]], wr.SampleArrays, np.ndarray]:
    """The raw packets in ``chunk`` through the driver's core: the driver node's sensor
    messages the pipeline reads (log time: the packet's), and all samples as arrays with
    their log times."""
    readings, times = [], []
    seen: dict[str, int] = {}
    for topic, msgtype, t, raw in chunk.items():
        if topic == wr.RAW_TOPIC and msgtype == WIMU_PACKET:
            pkt_msg = bag.decode(topic, msgtype, t, raw, chunk.first.get(topic, 0) + seen.get(topic, 0))
            seen[topic] = seen.get(topic, 0) + 1
            if pkt_msg is None:
                continue
            rx = wr.stamp_ns(pkt_msg.header) * 1e-9
            for r in driver.feed_record(wr.am_packet_from_msg(pkt_msg), rx):
                readings.append(r)
                times.append(t)
    samples = wr.sample_arrays(readings)
    messages = [it for it in wr.reading_messages(samples, times) if it[0] in inputs]
    return messages, samples, np.array(times, dtype=np.int64)


def _write_orientations(dst: wr.BagWriter, track: SensorTrack, res: dict[str, Any]) -> None:
    """imu/data (the input message with the orientation) and rpy of a track's results, in bulk.
    With an SI calibration imu/data carries the calibrated samples the orientation came from."""
    imu = res['imu']
    valid = np.asarray(res['valid'], dtype=bool)
    data_topic = rd.prefix_topic(track.prefix, rd.DATA)
    rpy_topic = rd.prefix_topic(track.prefix, rd.RPY)
    accel, gyro = imu['linear_acceleration'], imu['angular_velocity']
    if track.calibration is not None:
        accel = res['accel']
        gyro = np.where(np.isfinite(res['gyro']), res['gyro'], gyro)
    for ix in np.unique(imu['frame']):
        sel = imu['frame'] == ix
        rows = imu[sel]
        if rows['shift'].any():  # on the receive clock, as everything downstream (core.clocks)
            sec, nsec = np.divmod(rows['stamp'] + rows['shift'], 1_000_000_000)
            header = {'header.stamp.sec': sec.astype(np.int32), 'header.stamp.nanosec': nsec.astype(np.uint32)}
        else:
            header = {'header.stamp.sec': rows['sec'], 'header.stamp.nanosec': rows['nanosec']}
        frame = (track.frames[ix],)
        cov = np.where(valid[sel][:, None], COV_ORIENTATION, COV_NOT_PROVIDED)
        imu_layout = cdr_fast.layout(wr.IMU, frame)
        data = cdr_fast.encode_buffer(imu_layout, len(rows), {
            **header, **cdr_fast.quat('orientation', res['quat'][sel]), 'orientation_covariance': cov,
            **cdr_fast.vec3('angular_velocity', gyro[sel]),
            'angular_velocity_covariance': rows['angular_velocity_covariance'],
            **cdr_fast.vec3('linear_acceleration', accel[sel]),
            'linear_acceleration_covariance': rows['linear_acceleration_covariance']})
        rpy_layout = cdr_fast.layout(wr.VECTOR3_STAMPED, frame)
        rpy = cdr_fast.encode_buffer(rpy_layout, len(rows), {
            **header, 'vector.x': res['pitch'][sel], 'vector.y': res['yaw'][sel],
            'vector.z': res['roll'][sel]})
        dst.write_blocks(rows['log_time'], [(data_topic, wr.IMU, data, imu_layout.size),
                                            (rpy_topic, wr.VECTOR3_STAMPED, rpy, rpy_layout.size)])
