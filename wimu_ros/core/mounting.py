"""Sensor mounting alignment from a held reference posture (an N-pose); no rclpy.

A sensor strapped to a segment is never exactly along it: its axes are off the
segment's by a constant rotation ``M`` (the mounting). With the segment's
orientation ``R_segment`` and the sensor's ``R_sensor`` (both sensor/segment
-> ENU), ``R_segment = R_sensor @ M``. Holding a posture whose joint angles
are known gives ``R_segment`` of every segment of the chain (``core.chain``:
upper arm, forearm, a hand, a trunk), so ``M`` of each sensor follows from the
sensors' orientations while the posture is held:

    M = mean_i(R_sensor_i)^T @ R_segment(posture, heading)

(``mean``: the chordal mean of the held samples, scipy ``Rotation.mean``;
``R_segment``: ``core.chain.Chain.pose``, the inverse of the chain's ``exact``
joint angles). Joint angles are then computed from ``R_sensor @ M``.

The posture is given as the chain's joint angles of the ``exact`` definition
(the numbers ``/arm/joint_states`` shows with ``definition: exact``, in its
order: the arm's five, then a wrist's two; all zeros, in any chain: arm
hanging at the side, elbow and wrist straight) and the subject's heading (rad
CCW from magnetic north). A trunk segment, when its sensor is heard during the
capture, is taken as upright facing that heading (the shoulder angles are
relative to it); without it the trunk is not aligned. When the heading is not
known (``Posture.heading`` None) the capture picks the one that makes the mountings smallest
(closed form: the rotation about vertical maximising trace(R_segment^T R_sensor)
summed over the sensors); this assumes the sensors are strapped on roughly as
intended.

A capture is refused when the sensors moved: the RMS angle of the samples
from their mean must be at most ``max_motion_deg`` for each sensor.

Mounting files (YAML, ``save``/``load``, atomic write, strict read: every
error names the file and field); one entry per sensor of the chain, so a
two-sensor file of an earlier version reads as before (with a hand chain its
hand is then not aligned):

    format: wimu_mounting
    version: 1
    captured: '2026-12-13T17:00:00+00:00'
    posture_deg: [0.0, 0.0, 0.0, 0.0, 0.0]   # the chain's joint angles (7 with a wrist)
    heading_deg: 0.0
    samples: 20
    sensors:
      upper_arm: {quaternion_xyzw: [x, y, z, w], offset_deg: 1.0, motion_deg: 0.1}
      forearm: {...}
      hand: {...}                            # a chain with a hand; trunk: when heard

Estimated joint axes (``core.joint_axes``, from motion: no held posture) are
kept in the same file, per joint, beside or instead of the held-posture
``sensors`` block (``JointAxes``, ``save_joint_axes``)::

    joint_axes:
      elbow:
        joint: elbow                  # or hinge
        sensors: [upper_arm, forearm] # sensor A, sensor B
        axis_a: [x, y, z]             # unit, in sensor A (hinge / flexion axis)
        axis_b: [x, y, z]             # unit, in sensor B (hinge / pronation axis)
        long_axis_a: [x, y, z]        # optional: segment A's long axis in sensor A
        long_axis_b: [x, y, z]        # optional (hinge): segment B's long axis in sensor B
        rms_residual: 0.004
        excitation: 0.45
        time_span_s: [3.2, 23.2]
        estimated: '2026-12-13T17:00:00+00:00'

A file without ``sensors`` but with an elbow entry for the two sensors asked
for loads as the mounting ``core.joint_axes.elbow_mounting`` builds from the
axes (flexion and forearm rotation then equal the truth up to a constant
offset each); with ``sensors`` the held-posture mounting is used and the axes
are kept in ``Mounting.joint_axes``. Files without ``joint_axes`` (all
earlier ones) load as before.

A posture capture with elbow axes in the file (``estimate(..., joint_axes)``) takes
only the zeros from the posture: the flexion and pronation axes stay the estimated
ones (averaged over 10-30 s of motion, not the few seconds of the hold), the
upper arm's long axis and the forearm's y are the posture's, made perpendicular to
them. The flexion zero then no longer depends on the long axis the accelerometers
gave the axis estimate, and the zero of forearm rotation (which no motion shows)
is the posture's. Under a magnetometer-free constraint, hold the chain's start
samples until the heading is established (``core.constraint.Settings.startup_hold``):
a posture held before that would be captured with the forearm's 6D heading.

``PostureWindow`` collects a capture over stamps [t0, t1) s after the first
sample it is given (the rest at the start of a recording); ``Alignment`` applies
a mounting (from a file) and switches to the window's from the first sample
stamped at or after t1 (samples before it keep the previous mounting, or none).
Both work on {segment: rotations} of a chain (``feed_segments``, ``align``; the
two-sensor forms ``feed`` and ``apply`` are the upper arm and forearm alone).
The joint_angles node, ``wimu process`` and ``core.pipeline`` use these alike
(``make_alignment``), so live and offline give the same numbers. ``RecentPairs``
keeps the last seconds of samples for a capture on request (the node's service).
"""
from __future__ import annotations

import datetime as _dt
import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from . import chain as chain_mod
from . import yamlfile
from .chain import Chain
from .limits import MAX_MOTION_DEG  # noqa: F401 (the default RMS motion limit of a capture, deg)


def scipy_rotation():
    """scipy's Rotation, imported where a mounting is used (``wimu process`` without one never
    imports scipy.spatial); the joint_angles node imports it at start, so that no capture
    stalls its callbacks for the import."""
    from scipy.spatial.transform import Rotation
    return Rotation


FORMAT = 'wimu_mounting'
VERSION = 1


STAMP_TOLERANCE = 1e-6
"""s: a window bound is reached by a stamp up to this much before it."""


class MountingError(ValueError):
    """A capture that cannot give a mounting, or a bad mounting file (names file and field)."""


ARM_PAIR = chain_mod.arm_chain(trunk_sensor=None)
"""The chain of the two-sensor forms (``estimate``, ``PostureWindow.feed``, ``Alignment.apply``)."""


def pair_chain(names: Sequence[str]) -> Chain:
    """The upper arm and forearm worn with the sensors ``names`` (the two-sensor forms)."""
    return ARM_PAIR if tuple(names) == ('upper_arm', 'forearm') else chain_mod.arm_chain(names[0], names[1], None)


def posture_rotations(chain: Chain, angles: Sequence[float], heading: float = 0.0) -> dict[str, np.ndarray]:
    """{segment: R (3, 3)} of a held posture (``core.chain.Chain.pose``); MountingError
    naming the posture or heading that cannot be used."""
    try:
        return chain.pose(angles, heading)
    except ValueError as exc:
        raise MountingError(f'posture: {exc}') from None


def segment_rotations(angles: Sequence[float], heading: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(R_upper, R_forearm) (3, 3) of five ``exact`` joint angles (rad), facing ``heading``:
    the exact inverse of ``core.arm.joint_angles`` (``heading`` 0), ``posture_rotations``
    of the arm."""
    R = posture_rotations(ARM_PAIR, angles, heading)
    return R['upper_arm'], R['forearm']


@dataclass(frozen=True)
class Posture:
    """A held posture: the chain's ``exact`` joint angles (rad, in its joint order: the arm's
    five, then e.g. the wrist's two) and the subject's heading (rad CCW from magnetic north;
    None: estimate it from the sensors). All zeros (the default) is every joint at zero in
    any chain: arm hanging at the side, elbow and wrist straight."""

    angles: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    heading: Optional[float] = 0.0

    @classmethod
    def from_degrees(cls, angles_deg: Sequence[float], heading_deg: Optional[float] = 0.0) -> 'Posture':
        return cls(tuple(math.radians(float(a)) for a in angles_deg),
                   None if heading_deg is None else math.radians(float(heading_deg)))

    @classmethod
    def of_settings(cls, joints: Any) -> 'Posture':
        """The posture of the joint stage's settings (``core.settings.JointSettings``:
        ``reference_posture_deg`` and its ``capture_heading_deg``)."""
        return cls.from_degrees(joints.reference_posture_deg, joints.capture_heading_deg)

    def for_chain(self, chain: Chain) -> 'Posture':
        """This posture for ``chain``: all zeros of any length is the chain's zero posture;
        other angles must be one per joint angle of the chain (MountingError otherwise)."""
        n = len(chain.suffixes)
        if len(self.angles) != n and not any(self.angles):
            return Posture((0.0,) * n, self.heading)
        posture_rotations(chain, self.angles, 0.0 if self.heading is None else self.heading)
        return self


def check_posture_setting(chain: Chain, angles_deg: Sequence[float],
                          who: str = "setting 'reference_posture_deg'") -> None:
    """SettingError (exit 2 in every entry point) ``<who> = [...] is not allowed: ...`` when
    the ``reference_posture_deg`` setting does not fit ``chain``: one angle per joint angle
    of the chain (all zeros of any length: the chain's zero posture)."""
    from .settings import SettingError
    n = len(chain.suffixes)
    if len(angles_deg) != n and any(angles_deg):
        raise SettingError(f"{who} = {list(angles_deg)!r} is not allowed: expected {n} numbers, one per joint "
                           f"angle of the chain ({', '.join(chain.suffixes)}), or all zeros")


@dataclass(frozen=True)
class JointAxes:
    """Estimated axes of one joint (see the module docstring for the file form)."""

    name: str
    joint: str
    sensors: tuple[str, str]
    axis_a: np.ndarray
    axis_b: np.ndarray
    long_axis_a: Optional[np.ndarray] = None
    long_axis_b: Optional[np.ndarray] = None
    rms_residual: float = 0.0
    excitation: float = 0.0
    time_span: tuple[float, float] = (0.0, 0.0)
    estimated: str = ''

    @classmethod
    def from_estimate(cls, estimate: Any, sensors: tuple[str, str], name: Optional[str] = None) -> 'JointAxes':
        """From a ``core.joint_axes.AxisEstimate`` of sensors (A, B); ``name``: the joint's
        (default: the estimate's joint kind). MountingError for an estimate that is not ok."""
        if not estimate.ok:
            raise MountingError(f'joint axes of {sensors[0]!r}-{sensors[1]!r} not saved: {estimate.message}')
        if not getattr(estimate, 'signs_observed', True):
            raise MountingError(f'joint axes of {sensors[0]!r}-{sensors[1]!r} not saved: their signs were not '
                                f'observed ({estimate.message}); move faster (more acceleration) and estimate again')
        return cls(name or estimate.joint, estimate.joint, (str(sensors[0]), str(sensors[1])),
                   np.array(estimate.axis_a, float), np.array(estimate.axis_b, float),
                   None if estimate.long_axis_a is None else np.array(estimate.long_axis_a, float),
                   None if estimate.long_axis_b is None else np.array(estimate.long_axis_b, float),
                   float(estimate.rms_residual), float(estimate.excitation),
                   (float(estimate.t_start), float(estimate.t_end)), _now_iso())

    def to_dict(self) -> dict[str, Any]:
        def vec(v: np.ndarray) -> list[float]:
            return [round(float(x), 12) for x in v]

        out: dict[str, Any] = {'joint': self.joint, 'sensors': list(self.sensors),
                               'axis_a': vec(self.axis_a), 'axis_b': vec(self.axis_b)}
        for key in ('long_axis_a', 'long_axis_b'):
            if getattr(self, key) is not None:
                out[key] = vec(getattr(self, key))
        out.update({'rms_residual': float(self.rms_residual), 'excitation': round(float(self.excitation), 6),
                    'time_span_s': [round(float(t), 6) for t in self.time_span], 'estimated': self.estimated})
        return out

    def mounting(self) -> tuple[np.ndarray, np.ndarray]:
        """(M_a, M_b) of ``core.joint_axes.elbow_mounting`` / ``hinge_mounting``."""
        from . import joint_axes  # numpy/scipy only; imported here to keep the file module light
        if self.joint == 'elbow':
            return joint_axes.elbow_mounting(self.axis_a, self.axis_b, self.long_axis_a)
        return joint_axes.hinge_mounting(self.axis_a, self.axis_b, self.long_axis_a, self.long_axis_b)


JOINT_KINDS = ('hinge', 'elbow')


@dataclass(frozen=True)
class Mounting:
    """Mounting rotations of the shoulder and elbow sensors: R_segment = R_sensor @ M."""

    upper: np.ndarray
    forearm: np.ndarray
    names: tuple[str, str] = ('upper_arm', 'forearm')
    posture: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    heading: float = 0.0
    samples: int = 0
    motion: tuple[float, float] = (0.0, 0.0)
    """RMS angle (rad) of each sensor's samples from their mean during the capture."""
    captured: str = ''
    joint_axes: tuple[JointAxes, ...] = ()
    """Estimated joint axes kept in the same file (``source`` 'joint_axes': the
    mountings above were built from them)."""
    source: str = 'posture'
    """'posture' (a held posture), 'joint_axes' (the estimated axes alone) or 'posture+axes'
    (the estimated elbow axes, their zeros from a held posture: ``estimate``)."""
    others: tuple[tuple[str, np.ndarray, float], ...] = ()
    """The chain's other sensors (hand, trunk): (sensor name, mounting, RMS motion rad)."""

    @property
    def rotations(self) -> dict[str, np.ndarray]:
        """{sensor name: mounting} of every sensor, the elbow's two first."""
        return {self.names[0]: self.upper, self.names[1]: self.forearm, **{n: M for n, M, _ in self.others}}

    @property
    def motions(self) -> dict[str, float]:
        """{sensor name: RMS motion (rad) during the capture}."""
        return {self.names[0]: self.motion[0], self.names[1]: self.motion[1], **{n: m for n, _, m in self.others}}

    def apply(self, R_upper: np.ndarray, R_forearm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Segment rotations (..., 3, 3) from sensor rotations (..., 3, 3)."""
        return np.asarray(R_upper) @ self.upper, np.asarray(R_forearm) @ self.forearm

    def apply_to(self, sensor: str, R: np.ndarray) -> np.ndarray:
        """The segment rotations (..., 3, 3) of ``sensor``'s rotations (unchanged: not in this mounting)."""
        M = self.rotations.get(sensor)
        return np.asarray(R) if M is None else np.asarray(R) @ M

    def offsets(self) -> tuple[float, ...]:
        """Rotation angle (rad) of each mounting (``rotations`` order): how far each sensor is off its segment."""
        return tuple(float(scipy_rotation().from_matrix(M).magnitude()) for M in self.rotations.values())

    def describe(self) -> str:
        """One line for logs and service replies."""
        if self.source == 'joint_axes':
            (ou, of) = self.offsets()
            ja = next((j for j in self.joint_axes if j.sensors == tuple(self.names)), None)
            extra = '' if ja is None else (f' (RMS residual {ja.rms_residual:.3g}, excitation {ja.excitation:.2f}, '
                                           f'{ja.time_span[0]:g}-{ja.time_span[1]:g} s)')
            return (f'mounting from estimated joint axes: {self.names[0]} {math.degrees(ou):.2f} deg, '
                    f'{self.names[1]} {math.degrees(of):.2f} deg off{extra}')
        how = ' (axes: the estimated joint axes; zeros: the posture)' if self.source == 'posture+axes' else ''
        off = ', '.join(f'{n} {math.degrees(o):.2f} deg' for n, o in zip(self.rotations, self.offsets()))
        motion = ' / '.join(f'{math.degrees(m):.2f}' for m in self.motions.values())
        return (f'mounting{how} {off} off (from {self.samples} samples, motion {motion} deg, heading '
                f'{math.degrees(self.heading):.1f} deg)')

    def to_dict(self) -> dict[str, Any]:
        def one(M: np.ndarray, offset: float, motion: float) -> dict[str, Any]:
            q = scipy_rotation().from_matrix(M).as_quat()
            return {'quaternion_xyzw': [round(float(v), 12) for v in q],
                    'offset_deg': round(math.degrees(offset), 6), 'motion_deg': round(math.degrees(motion), 6)}

        out: dict[str, Any] = {'format': FORMAT, 'version': VERSION}
        if self.source != 'joint_axes':
            motions = self.motions
            out.update({'captured': self.captured,
                        'posture_deg': [round(math.degrees(a), 9) for a in self.posture],
                        'heading_deg': round(math.degrees(self.heading), 9), 'samples': int(self.samples),
                        'sensors': {n: one(M, o, motions[n]) for (n, M), o in zip(self.rotations.items(),
                                                                                  self.offsets())}})
        if self.joint_axes:
            out['joint_axes'] = {j.name: j.to_dict() for j in self.joint_axes}
        return out


def _now_iso() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


def _rz(h: float) -> np.ndarray:
    c, s = math.cos(h), math.sin(h)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _finite(R: np.ndarray) -> np.ndarray:
    """(n,) True where a rotation (n, 3, 3) has only finite entries."""
    return np.all(np.isfinite(R.reshape(len(R), 9)), axis=1)


def check_settings(posture: Posture, max_motion_deg: float, chain: Chain = ARM_PAIR) -> None:
    """MountingError naming the setting when the posture (for ``chain``) or the motion limit cannot be used."""
    posture.for_chain(chain)
    if isinstance(max_motion_deg, bool) or not (math.isfinite(max_motion_deg) and max_motion_deg > 0):
        raise MountingError(f'max motion: expected a positive number of degrees, got {max_motion_deg!r}')


def _mean_and_motion(R: np.ndarray, name: str) -> tuple[np.ndarray, float]:
    R = np.asarray(R, dtype=float).reshape(-1, 3, 3)
    R = R[_finite(R)]
    if len(R) == 0:
        raise MountingError(f'sensor {name!r}: no orientation samples to capture the posture from')
    rot = scipy_rotation().from_matrix(R)
    mean = rot.mean()
    motion = float(np.sqrt(np.mean((mean.inv() * rot).magnitude() ** 2)))
    return mean.as_matrix(), motion


def elbow_axes_for(axes: Sequence[JointAxes], names: tuple[str, str]) -> Optional[JointAxes]:
    """The elbow entry of ``axes`` for the sensors ``names`` (None: none)."""
    return next((j for j in axes if j.joint == 'elbow' and j.sensors == tuple(names)), None)


def _heading_fit(pairs: Sequence[tuple[np.ndarray, np.ndarray]]) -> float:
    """The rotation h about vertical maximising sum a . Rz(h) b over (a, b) pairs of vectors."""
    c = sum(float(a[0] * b[0] + a[1] * b[1]) for a, b in pairs)
    s = sum(float(a[1] * b[0] - a[0] * b[1]) for a, b in pairs)
    return math.atan2(s, c)


def estimate(R_upper: np.ndarray, R_forearm: np.ndarray, posture: Posture = Posture(),
             max_motion_deg: float = MAX_MOTION_DEG, names: tuple[str, str] = ('upper_arm', 'forearm'),
             joint_axes: Sequence[JointAxes] = ()) -> Mounting:
    """``estimate_chain`` of the upper arm and forearm alone, worn with the sensors ``names``."""
    return estimate_chain({'upper_arm': R_upper, 'forearm': R_forearm}, posture, pair_chain(names),
                          max_motion_deg, joint_axes)


def estimate_chain(samples: Mapping[str, np.ndarray], posture: Posture, chain: Chain,
                   max_motion_deg: float = MAX_MOTION_DEG, joint_axes: Sequence[JointAxes] = ()) -> Mounting:
    """The mountings of the chain's sensors from their rotations ({segment: (n, 3, 3)})
    recorded while ``posture`` (the chain's joint angles) was held: each segment's rotation
    in the posture (``core.chain.Chain.pose``) from its sensor's mean rotation. The
    reference (trunk) segment is aligned when it has samples (upright, facing the heading);
    without it is left out.

    ``joint_axes``: estimated joint axes (``core.joint_axes``, from the mounting file; kept in
    the result). With an elbow entry for the elbow's two sensors their axes come from it and
    only the zeros from the posture: the upper arm's long axis (the zero of flexion) and the
    forearm's y (the zero of forearm rotation) as the posture puts them, made perpendicular to
    the flexion and the pronation axis (``core.joint_axes.elbow_mounting``); the subject's
    heading is then the one that lines the posture's axes up with the estimated ones
    (``posture.heading`` is not used) and the other segments are aligned in it.

    Raises MountingError naming the sensor when a required segment has no (finite) samples
    or a sensor moved more than ``max_motion_deg`` (RMS) during the capture.
    """
    posture = posture.for_chain(chain)
    check_settings(posture, max_motion_deg, chain)
    sensors = chain.sensors
    means, motions = {}, {}
    for seg in sensors:
        R = np.asarray(samples[seg] if samples.get(seg) is not None else np.zeros((0, 3, 3)), float).reshape(-1, 3, 3)
        if seg == chain.reference and not np.any(_finite(R)):
            continue  # the trunk not heard during the capture: not aligned
        means[seg], motions[seg] = _mean_and_motion(R, sensors[seg])
    for seg, motion in motions.items():
        if math.degrees(motion) > max_motion_deg:
            raise MountingError(f'sensor {sensors[seg]!r} moved {math.degrees(motion):.1f} deg (RMS) during the '
                                f'posture capture (limit {max_motion_deg:g} deg): hold still and capture again')
    n = min(len(np.reshape(samples[s], (-1, 9))) for s in chain.required)
    up, fo = chain.arm_pair
    pair = (sensors[up], sensors[fo])
    axes = elbow_axes_for(joint_axes, pair)
    M: dict[str, np.ndarray] = {}
    if axes is not None:
        from . import joint_axes as jx  # numpy/scipy only
        S = posture_rotations(chain, posture.angles, 0.0)
        heading = _heading_fit([(means[up] @ axes.axis_a, S[up][:, 1]), (means[fo] @ axes.axis_b, S[fo][:, 0])])
        S = posture_rotations(chain, posture.angles, heading)
        try:
            M[up], M[fo] = jx.elbow_mounting(axes.axis_a, axes.axis_b, means[up].T @ S[up][:, 0],
                                             means[fo].T @ S[fo][:, 1])
        except ValueError as exc:  # a posture axis along the estimated one: no zero from it
            raise MountingError(f'the posture cannot set the zeros of the estimated joint axes: {exc}') from None
    elif posture.heading is None:
        S = posture_rotations(chain, posture.angles, 0.0)
        A = sum(S[s] @ means[s].T for s in means)  # trace(Rz(h) A) = cos h (A00 + A11) + sin h (A01 - A10) + A22
        heading = math.atan2(A[0, 1] - A[1, 0], A[0, 0] + A[1, 1])
        S = posture_rotations(chain, posture.angles, heading)
    else:
        heading = float(posture.heading)
        S = posture_rotations(chain, posture.angles, heading)
    for seg in means:
        M.setdefault(seg, means[seg].T @ S[seg])
    others = tuple((sensors[s], M[s], motions[s]) for s in means if s not in (up, fo))
    return Mounting(M[up], M[fo], pair, tuple(float(a) for a in posture.angles), heading, n,
                    (motions[up], motions[fo]), _now_iso(), tuple(joint_axes),
                    'posture+axes' if axes is not None else 'posture', others)


@dataclass
class PostureWindow:
    """A capture over stamps [t0, t1) s after the first sample given to ``feed``, of the
    segments of ``chain`` (None: the upper arm and forearm worn with the sensors ``names``;
    with a chain ``names`` becomes its elbow's two sensors)."""

    posture: Posture
    t0: float
    t1: float
    max_motion_deg: float = MAX_MOTION_DEG
    names: tuple[str, str] = ('upper_arm', 'forearm')
    joint_axes: tuple = ()
    """estimated joint axes (``estimate_chain``: an elbow entry sets the axes, the posture the zeros)."""
    chain: Optional[Chain] = None
    start: Optional[float] = None
    done: bool = False
    _samples: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.t0) and math.isfinite(self.t1) and 0.0 <= self.t0 < self.t1):
            raise MountingError(f'reference window: expected 0 <= t0 < t1 (s), got [{self.t0}, {self.t1}]')
        if self.chain is None:
            self.chain = pair_chain(self.names)
        up, fo = self.chain.arm_pair
        self.names = (self.chain.sensors[up], self.chain.sensors[fo])
        check_settings(self.posture, self.max_motion_deg, self.chain)

    @property
    def label(self) -> str:
        """How messages name this window."""
        return f'reference window [{self.t0:g}, {self.t1:g}) s'

    def feed(self, t: np.ndarray, R_upper: np.ndarray, R_forearm: np.ndarray
             ) -> tuple[Optional[int], Optional[Mounting]]:
        """``feed_segments`` of the elbow's two segments."""
        up, fo = self.chain.arm_pair
        return self.feed_segments(t, {up: R_upper, fo: R_forearm})

    def feed_segments(self, t: np.ndarray, values: Mapping[str, np.ndarray]
                      ) -> tuple[Optional[int], Optional[Mounting]]:
        """Samples (m,) s with each segment's rotations ({segment: (m, 3, 3)}; the reference's
        may be left out or have NaN rows: not heard), in stamp order, in any chunks.

        Returns (k, mounting) once: k is the index in this chunk of the first
        sample stamped at or after t1, from which on the mounting applies;
        (None, None) otherwise. Raises MountingError (once, at k) when the
        window's samples cannot give a mounting.
        """
        t = np.asarray(t, dtype=float).reshape(-1)
        if self.done or t.size == 0:
            return None, None
        if self.start is None:
            self.start = float(t[0])
        # stamps exactly on a bound count as reached whatever the float rounding of
        # seconds since the epoch (about 2e-7 s): bounds are compared 1 us early
        rel = t - self.start + STAMP_TOLERANCE
        after = np.flatnonzero(rel >= self.t1)
        pick = (rel >= self.t0) & (rel < self.t1)
        if after.size:
            pick[after[0]:] = False  # the window ends at the first sample past it, in arrival order
        R = {s: np.asarray(v, dtype=float).reshape(-1, 3, 3) for s, v in values.items()
             if v is not None and s in self.chain.sensors}
        for seg in self.chain.required:
            pick &= _finite(R[seg])
        for seg, rows in R.items():
            self._samples.setdefault(seg, []).extend(rows[pick & _finite(rows)])
        if after.size == 0:
            return None, None
        self.done = True
        got = {s: np.array(self._samples.get(s, [])).reshape(-1, 3, 3) for s in self.chain.sensors}
        self._samples = {}
        try:
            return int(after[0]), estimate_chain(got, self.posture, self.chain, self.max_motion_deg,
                                                 self.joint_axes)
        except ValueError as exc:  # MountingError, or numpy's LinAlgError on degenerate input
            raise MountingError(f'{self.label}: {exc}') from None


class Alignment:
    """What the joint angles use: a mounting (from a file, or none yet), replaced
    by the one a ``PostureWindow`` captures from the sample it completes on, on the
    segments of ``chain`` (None: the window's, or the upper arm and forearm of the
    mounting's sensors). A segment whose sensor the mounting does not have is left as it is."""

    def __init__(self, mounting: Optional[Mounting] = None, window: Optional[PostureWindow] = None,
                 chain: Optional[Chain] = None) -> None:
        self.mounting = mounting
        self.window = window
        self.chain = chain or (window.chain if window is not None else
                               pair_chain(mounting.names if mounting is not None else ('upper_arm', 'forearm')))

    @property
    def active(self) -> bool:
        return self.mounting is not None or self.waiting

    @property
    def waiting(self) -> bool:
        """A window is still collecting its samples."""
        return self.window is not None and not self.window.done

    def use(self, mounting: Optional[Mounting]) -> None:
        """Make ``mounting`` (None: none) the one in use; a window still collecting is dropped."""
        self.mounting = mounting
        if self.window is not None:
            self.window.done = True

    def unfinished(self) -> Optional[str]:
        """At the end of the samples: why the window captured nothing (None: it did, or none)."""
        if not self.waiting:
            return None
        return f'{self.window.label}: the joint outputs end before it does, no mounting captured'

    def apply(self, t: np.ndarray, R_upper: np.ndarray, R_forearm: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, Optional[Mounting | MountingError]]:
        """``align`` of the elbow's two segments: (R_upper, R_forearm, event)."""
        up, fo = self.chain.arm_pair
        out, event = self.align(t, {up: R_upper, fo: R_forearm})
        return out[up], out[fo], event

    def align(self, t: np.ndarray, values: Mapping[str, Any]
              ) -> tuple[dict[str, Any], Optional[Mounting | MountingError]]:
        """Segment rotations for samples (m,) s with each segment's sensor rotations
        ({segment: (m, 3, 3), or (3, 3) for one sample}; None: a reference not heard, kept),
        and what happened in this call: the mounting the window captured, the MountingError
        of a failed capture (the samples go on with the previous mounting), or None."""
        sensors = self.chain.sensors
        rows = {s: np.asarray(v, dtype=float).reshape(-1, 3, 3) for s, v in values.items()
                if v is not None and s in sensors}
        k, event = None, None
        if self.waiting:
            try:
                k, event = self.window.feed_segments(t, rows)
            except MountingError as exc:  # reported, never raised into a node
                event = exc
        out = dict(values)
        for seg, R in rows.items():
            A = R if self.mounting is None else self.mounting.apply_to(sensors[seg], R)
            if isinstance(event, Mounting):
                A = np.array(A)
                A[k:] = event.apply_to(sensors[seg], R[k:])
            out[seg] = A.reshape(np.shape(values[seg]))
        if isinstance(event, Mounting):
            self.mounting = event
        return out, event


def make_alignment(definition: str, names: tuple[str, str] | Chain, posture: Posture = Posture(),
                   max_motion_deg: float = MAX_MOTION_DEG, window: Optional[tuple[float, float]] = None,
                   mounting_file: Optional[str] = None, missing_file_ok: bool = False) -> Alignment:
    """The alignment of the joint_angles node and ``wimu process`` from their settings, on
    the segments of a chain (``names``: a ``Chain``, or the two sensors of the upper arm and
    forearm): the mounting in ``mounting_file`` (not there and ``missing_file_ok``: none yet)
    and a capture over ``window`` (t0, t1) s after the first output (None: no capture).

    MountingError for a bad file, window or posture, or for alignment asked of the ``paper``
    definition (its angles come from each sensor's own pitch, yaw and roll).
    """
    chain = names if isinstance(names, Chain) else pair_chain(names)
    up, fo = chain.arm_pair
    pair = (chain.sensors[up], chain.sensors[fo])
    mounting = None
    if mounting_file and not (missing_file_ok and not Path(mounting_file).exists()):
        mounting = load(mounting_file, pair)
    win = None if window is None else PostureWindow(posture, float(window[0]), float(window[1]),
                                                    max_motion_deg, pair,
                                                    () if mounting is None else tuple(mounting.joint_axes), chain)
    if definition == 'paper' and (mounting is not None or win is not None):
        raise MountingError('mounting alignment needs the exact or isb definition, not paper')
    return Alignment(mounting, win, chain)


class RecentPairs:
    """The last ``duration`` seconds of joint samples (stamp, {segment: R}) of ``chain``'s
    segments (None: the upper arm and forearm), for a capture on request."""

    def __init__(self, duration: float = 1.0, chain: Optional[Chain] = None) -> None:
        if not (math.isfinite(duration) and duration > 0):
            raise MountingError(f'reference duration: expected a positive number of seconds, got {duration!r}')
        self.duration = float(duration)
        self.chain = chain or ARM_PAIR
        self._items: deque = deque()

    def add(self, stamp: float, R_upper: np.ndarray, R_forearm: np.ndarray) -> None:
        """``add_segments`` of the elbow's two segments."""
        up, fo = self.chain.arm_pair
        self.add_segments(stamp, {up: R_upper, fo: R_forearm})

    def add_segments(self, stamp: float, values: Mapping[str, Any]) -> None:
        """One joint sample, {segment: R (3, 3)} (a reference None or not finite: not heard;
        a required one not finite: the sample is left out)."""
        R = {s: np.asarray(v, dtype=float) for s, v in values.items() if v is not None and s in self.chain.sensors}
        if not math.isfinite(stamp) or not all(s in R and np.all(np.isfinite(R[s])) for s in self.chain.required):
            return
        self._items.append((stamp, {s: v for s, v in R.items() if np.all(np.isfinite(v))}))
        while self._items and self._items[0][0] < stamp - self.duration - STAMP_TOLERANCE:
            self._items.popleft()

    def __len__(self) -> int:
        return len(self._items)

    def capture(self, posture: Posture, max_motion_deg: float = MAX_MOTION_DEG,
                joint_axes: Sequence[JointAxes] = ()) -> Mounting:
        """The mounting from the samples kept (MountingError when there are none or they moved);
        ``joint_axes`` as ``estimate_chain``."""
        if not self._items:
            raise MountingError(f'no joint samples in the last {self.duration:g} s to capture the posture from '
                                '(are all the sensors publishing orientations?)')
        got = {s: np.array([v[s] for _, v in self._items if s in v]).reshape(-1, 3, 3) for s in self.chain.sensors}
        return estimate_chain(got, posture, self.chain, max_motion_deg, joint_axes)


# ------------------------------------------------------------------ file I/O

def save(mounting: Mounting, path) -> Path:
    """Write atomically (``yamlfile.write_atomic``). Joint axes already in the file are kept
    (a new posture capture does not drop them) unless ``mounting`` carries its own."""
    data = mounting.to_dict()
    if 'joint_axes' not in data and Path(path).exists():
        try:
            old = yamlfile.read(path, MountingError)
            kept = _joint_axes(old.get('joint_axes'), str(path)) if isinstance(old, dict) else ()
        except MountingError:  # an unreadable old file is replaced, as before
            kept = ()
        if kept:
            data['joint_axes'] = {j.name: j.to_dict() for j in kept}
    return yamlfile.write_atomic(path, '# wimu_ros sensor mounting alignment (R_segment = R_sensor * quaternion)\n'
                                 + yamlfile.dump(data))


def _fail(path: str, fld: str, msg: str) -> MountingError:
    return MountingError(f'{path}: {fld}: {msg}')


def _numbers(path: str, data: dict, fld: str, n: int, where: str = '') -> list[float]:
    v = data.get(fld)
    name = where + fld
    if not isinstance(v, list) or len(v) != n:
        raise _fail(path, name, f'expected a list of {n} numbers, got {v!r}')
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise _fail(path, name, f'expected finite numbers, got {x!r}')
    return [float(x) for x in v]


def _unit_vector(path: str, data: dict, fld: str, where: str) -> np.ndarray:
    v = np.array(_numbers(path, data, fld, 3, where))
    norm = float(np.linalg.norm(v))
    if abs(norm - 1.0) > 1e-3:  # rounded by hand to a few digits is fine; it is normalised
        raise _fail(path, where + fld, f'is not a unit vector (norm {norm:.6f})')
    return v / norm


def _number(path: str, data: dict, fld: str, where: str, default: Optional[float] = None) -> float:
    v = data.get(fld, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise _fail(path, where + fld, f'expected a finite number, got {v!r}')
    return float(v)


def _joint_axes(data: Any, source: str) -> tuple[JointAxes, ...]:
    if data is None:
        return ()
    if not isinstance(data, dict):
        raise _fail(source, 'joint_axes', f'expected a mapping of joint name to axes, got {data!r}')
    out = []
    for name, entry in data.items():
        where = f'joint_axes.{name}.'
        if not isinstance(entry, dict):
            raise _fail(source, f'joint_axes.{name}', f'expected a mapping, got {entry!r}')
        kind = entry.get('joint')
        if kind not in JOINT_KINDS:
            raise _fail(source, where + 'joint', f'{kind!r}: expected one of {", ".join(JOINT_KINDS)}')
        sensors = entry.get('sensors')
        if (not isinstance(sensors, list) or len(sensors) != 2
                or not all(isinstance(x, str) and x for x in sensors)):
            raise _fail(source, where + 'sensors', f'expected two sensor names [A, B], got {sensors!r}')
        long_a, long_b = (_unit_vector(source, entry, key, where) if key in entry else None
                          for key in ('long_axis_a', 'long_axis_b'))
        span = _numbers(source, entry, 'time_span_s', 2, where) if 'time_span_s' in entry else [0.0, 0.0]
        excitation = _number(source, entry, 'excitation', where, 0.0)
        if not 0.0 <= excitation <= 1.0:
            raise _fail(source, where + 'excitation', f'expected 0..1, got {excitation!r}')
        out.append(JointAxes(str(name), kind, (sensors[0], sensors[1]),
                             _unit_vector(source, entry, 'axis_a', where),
                             _unit_vector(source, entry, 'axis_b', where), long_a, long_b,
                             _number(source, entry, 'rms_residual', where, 0.0), excitation,
                             (span[0], span[1]), str(entry.get('estimated', ''))))
    return tuple(out)


def from_dict(data: Any, names: tuple[str, str], source: str = '<memory>') -> Mounting:
    """A Mounting from a parsed file for the shoulder and elbow sensors ``names``: the
    held-posture ``sensors`` block (those two and any others, each checked), or (without
    one) the elbow axes of ``joint_axes``."""
    if not isinstance(data, dict):
        raise _fail(source, '<top>', f'expected a mapping, got {type(data).__name__}')
    if data.get('format') != FORMAT:
        raise _fail(source, 'format', f'{data.get("format")!r}: not a wimu_ros mounting file (expected {FORMAT!r})')
    if data.get('version') != VERSION:
        raise _fail(source, 'version', f'{data.get("version")!r}: this wimu_ros reads version {VERSION}')
    axes = _joint_axes(data.get('joint_axes'), source)
    if 'sensors' not in data and axes:
        for ja in axes:
            if ja.sensors == tuple(names) and ja.joint == 'elbow':
                try:
                    Mu, Mf = ja.mounting()
                except ValueError as exc:
                    raise _fail(source, f'joint_axes.{ja.name}', str(exc)) from None
                return Mounting(Mu, Mf, tuple(names), joint_axes=axes, source='joint_axes')
        raise _fail(source, 'joint_axes', f'no elbow axes for sensors {names[0]!r}, {names[1]!r} and no '
                    f'held-posture sensors block (the file has: '
                    f'{", ".join(f"{j.name} {list(j.sensors)}" for j in axes)})')
    posture = data.get('posture_deg')
    if not isinstance(posture, list) or not posture or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in posture):
        raise _fail(source, 'posture_deg', f'expected a list of finite joint angles (deg), got {posture!r}')
    heading = _number(source, data, 'heading_deg', '', 0.0)
    sensors = data.get('sensors')
    if not isinstance(sensors, dict):
        raise _fail(source, 'sensors', f'expected a mapping of sensor name to mounting, got {sensors!r}')
    for name in names:
        if not isinstance(sensors.get(name), dict):
            raise _fail(source, f'sensors.{name}', f'missing (the file has: {", ".join(map(str, sensors)) or "none"})')
    mats, motions = {}, {}
    for name, entry in sensors.items():
        where = f'sensors.{name}'
        if not isinstance(entry, dict):
            raise _fail(source, where, f'expected a mapping with quaternion_xyzw, got {entry!r}')
        q = np.array(_numbers(source, entry, 'quaternion_xyzw', 4, where + '.'))
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > 1e-3:  # rounded by hand to a few digits is fine; it is normalised
            raise _fail(source, f'{where}.quaternion_xyzw', f'is not a unit quaternion (norm {norm:.6f})')
        mats[str(name)] = scipy_rotation().from_quat(q / norm).as_matrix()
        motions[str(name)] = math.radians(_number(source, entry, 'motion_deg', where + '.', 0.0))
    samples = data.get('samples', 0)
    captured = data.get('captured', '')
    a, b = names
    return Mounting(mats[a], mats[b], tuple(names), tuple(math.radians(float(x)) for x in posture),
                    math.radians(heading), int(samples) if isinstance(samples, int) else 0,
                    (motions[a], motions[b]), str(captured), axes,
                    others=tuple((n, M, motions[n]) for n, M in mats.items() if n not in names))


def load(path, names: tuple[str, str] = ('upper_arm', 'forearm')) -> Mounting:
    """Read and validate a mounting file for the shoulder and elbow sensors ``names`` (which
    it must have); its other sensors (a hand, a trunk) are read too (``Mounting.others``)."""
    return from_dict(yamlfile.read(path, MountingError), tuple(names), str(path))


def save_joint_axes(path, entries: Sequence[JointAxes]) -> Path:
    """Add (or replace, by joint name) joint axes in the mounting file ``path`` and write
    it atomically; a held-posture ``sensors`` block already there is kept. A file that
    is there but not a mounting file is a MountingError (it is not overwritten)."""
    data: dict[str, Any] = {'format': FORMAT, 'version': VERSION}
    if Path(path).exists():
        old = yamlfile.read(path, MountingError)
        if not isinstance(old, dict) or old.get('format') != FORMAT or old.get('version') != VERSION:
            raise _fail(str(path), 'format', f'not a wimu_ros mounting file of version {VERSION}; not overwritten')
        _joint_axes(old.get('joint_axes'), str(path))  # what is there must be valid too
        data = dict(old)
    axes = dict(data.get('joint_axes') or {})
    for e in entries:
        axes[e.name] = e.to_dict()
    data['joint_axes'] = axes
    return yamlfile.write_atomic(path, '# wimu_ros sensor mounting alignment (R_segment = R_sensor * quaternion)\n'
                                 + yamlfile.dump(data))
