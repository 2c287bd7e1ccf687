"""Simulated WIMU network: a kinematic arm, Shimmer2r sensors, TinyOS frames (no rclpy).

The arm performs the paper's movement protocols (one joint angle swept with a
smooth cosine, the others held), or a free combined motion. Truth is the five
joint angles in the conventions of ``core.frames``::

    R_upper = rotation_from_angles(alpha1, alpha2 + heading, alpha3)
    R_forearm = forearm_rotation(R_upper, sigma1, sigma2)

Each sensor sees the specific force, angular velocity and magnetic field of
its body point, converted to 12-bit ADC counts by the Shimmer2r channel models
with a small per-sensor axis misalignment, white noise and quantisation. The
samples become the default WIMU packet (INTERFACE.md) inside TinyOS serial
frames, with optional link faults whose exact counts are reported.
"""
from __future__ import annotations

import heapq
from dataclasses import dataclass, field
from typing import Callable, Iterator, Optional, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from . import frames, framing, shimmer
from .arm import JOINT_SUFFIXES, JOINT_TYPES, joint_names  # noqa: F401 (joint_names: the simulator node)
from .limits import MAGNETIC_INCLINATION_DEG
from .simlab import (CHAINS, FIELDS, HINGE_AMPLITUDE_DEG, HINGE_CENTRE_DEG, HINGE_CYCLES, HINGE_SEGMENTS,  # noqa: F401
                     HINGE_SLOW_PERIOD, NEUTRAL_TRUNK, TRUNK_KINDS, HingeChain, LabField,
                     SoftTissue, TrunkMotion, Wobble, disturbed_field, lab_field, strap_rotation, trunk_pose)
from .settings import SIM_PROTOCOLS as PROTOCOLS, SIM_SPEEDS as SPEEDS, SIM_SWEEPS as SWEEP_PROTOCOLS  # noqa: F401
from .types import PACKET_MOD, AmPacket

SEGMENTS = ('upper_arm', 'forearm')
TRUNK = 'trunk'
HAND = 'hand'
ALL_SEGMENTS = SEGMENTS + (TRUNK, HAND) + HINGE_SEGMENTS
"""Segments a sensor can be worn on: the arm's, the sternum (``trunk``) and a hinge chain's."""
AM_ACCEL_MAG = 0x80
AM_ACCEL_MAG_GYRO = 0x81
BASE_STATION_ADDR = 0x0000
MAG_COUNT_MIN, MAG_COUNT_MAX = -2048, 2047  # HMC5843 12-bit two's complement output
MU0_OVER_4PI = 1e-7

_DEG = np.pi / 180.0
SLOW_PERIOD = 20.0
"""Seconds per full slow sweep (about 10 s each way)."""
FAST_PEAK_RATE = 360.0 * _DEG
"""Peak joint rate of the fast protocols, rad/s."""
SWEEPS_PER_SESSION = 3
"""A protocol's default duration is this many full sweeps."""

# Held posture of every sweep (deg): arm forward and horizontal, upper arm turned so
# the elbow bends in the horizontal plane (forearm across the body). Both sensors then
# stay far from the pitch 0 / 180 singularity of the paper's formulas.
BASE_POSTURE_DEG = (90.0, 0.0, -90.0, 90.0, 0.0)
# protocol -> (joint index, low, high) in deg, and held values that differ from the base
SWEEPS = {
    'elevation': (0, 20.0, 160.0, {}),
    'direction': (1, -60.0, 60.0, {}),
    'rotation': (2, -60.0, 60.0, {3: 30.0}),
    'flexion': (3, 10.0, 140.0, {}),
    'pronation': (4, -70.0, 70.0, {}),
}
# free motion: centre, amplitude (deg) and whole cycles per period of each joint
FREE_CENTRE_DEG = (90.0, 0.0, -60.0, 80.0, 0.0)
FREE_AMPLITUDE_DEG = (45.0, 45.0, 30.0, 45.0, 60.0)
FREE_CYCLES = (2, 3, 5, 4, 7)
FREE_SLOW_PERIOD = 120.0
WRIST_CENTRE_DEG = (20.0, 0.0)
WRIST_AMPLITUDE_DEG = (40.0, 15.0)
WRIST_CYCLES = (3, 4)
"""Wrist motion of a session with a hand (flexion, deviation), as the free motion's:
centre - amplitude cos(2 pi cycles tau / period) over the arm's motion time tau."""
WRIST_SUFFIXES = JOINT_TYPES['wrist'].suffixes
START_REST = {'slow': 0.0, 'fast': 3.0}
"""Seconds a sweep or free protocol holds its start posture before moving, by
speed. A fast recording, like a lab's, starts with the sensors at rest (the
filters settle and estimate gyro bias); the slow protocols start at rest anyway
(zero rate, tiny acceleration)."""
START_BLEND = 1.0
"""Seconds over which the motion after a start rest speeds up from still to full
(time warp with a cosine ramp: rate and acceleration start from zero)."""
CYCLE_TRANSITION = {'slow': 8.0, 'fast': 0.8}
"""Seconds of the smooth move between two sweeps of the ``cycle`` protocol."""


@dataclass(frozen=True)
class Trajectory:
    """Sampled truth: times (n,), joint angles (n, 5) rad, sensor rotations (n, 3, 3)."""

    t: np.ndarray
    angles: np.ndarray
    R_upper: np.ndarray
    R_forearm: np.ndarray


class ArmTrajectory:
    """Continuous joint-angle trajectory of one protocol; evaluate at any time.

    ``heading`` (rad) is the subject's facing direction CCW from north, added
    to alpha2 in the upper-arm rotation; the truth alpha2 stays relative to it.
    ``side='left'`` mirrors the motion (alpha2, alpha3, sigma2 negated).
    ``cycle`` runs the five sweeps in turn, one full sweep each, each preceded
    by a smooth move from the previous sweep's start posture (so it loops).
    ``start_rest`` (s, default START_REST[speed]; sweeps and free only): hold
    the start posture this long, then speed up over START_BLEND s; the default
    duration grows by ``start_rest + START_BLEND / 2`` so it still ends after
    whole sweeps.
    ``trunk`` (a ``TrunkMotion``): the thorax turns or walks; both segments
    turn with it (the joint angles stay relative to the thorax) and the
    ``trunk`` segment (the sternum) is there for a sensor.
    ``hand``: the wrist moves too (``wrist_angles``; held at 0 otherwise) and the
    truth adds its two angles: R_hand = R_forearm Ry(flexion) Rz(deviation)
    (``frames.hand_rotation``); a left hand's deviation is mirrored as sigma2.
    """

    segments = SEGMENTS + (TRUNK, HAND)
    chain = 'arm'

    def __init__(self, name: str, speed: str = 'slow', side: str = 'right', heading: float = 0.0,
                 start_rest: Optional[float] = None, trunk: Optional[TrunkMotion] = None, hand: bool = False):
        if name not in PROTOCOLS:
            raise ValueError(f'unknown protocol {name!r}; choose one of {", ".join(PROTOCOLS)}')
        if speed not in SPEEDS:
            raise ValueError(f'unknown speed {speed!r}; choose slow or fast')
        if side not in ('right', 'left'):
            raise ValueError(f'unknown side {side!r}; choose right or left')
        self.name, self.speed, self.side, self.heading = name, speed, side, float(heading)
        self.trunk = None  # the arm's own motion first (the fast free period is measured on it)
        rest = START_REST[speed] if start_rest is None else float(start_rest)
        if not 0.0 <= rest < float('inf'):
            raise ValueError(f'start_rest must be a finite number >= 0, got {start_rest!r}')
        self.start_rest = 0.0  # the motion itself first (the fast free period is measured on it)
        self._mirror = np.array([1.0, -1.0, -1.0, 1.0, -1.0]) if side == 'left' else np.ones(5)
        self._pieces: list[tuple[float, ArmTrajectory]] = []
        if name == 'cycle':
            start = 0.0
            for p in SWEEP_PROTOCOLS:
                piece = ArmTrajectory(p, speed, side, start_rest=0.0)
                self._pieces.append((start + CYCLE_TRANSITION[speed], piece))
                start += CYCLE_TRANSITION[speed] + piece.period
            self.period = start
        elif name in SWEEPS:
            idx, lo, hi, held = SWEEPS[name]
            amplitude = 0.5 * (hi - lo) * _DEG
            self.period = SLOW_PERIOD if speed == 'slow' else 2 * np.pi * amplitude / FAST_PEAK_RATE
            self._centre = np.radians(BASE_POSTURE_DEG)
            for j, v in held.items():
                self._centre[j] = v * _DEG
            self._centre[idx] = 0.5 * (lo + hi) * _DEG
            self._amplitude = np.zeros(5)
            self._amplitude[idx] = amplitude
            self._cycles = np.ones(5)
        elif name == 'free':
            self._centre = np.radians(FREE_CENTRE_DEG)
            self._amplitude = np.radians(FREE_AMPLITUDE_DEG)
            self._cycles = np.array(FREE_CYCLES, dtype=float)
            self.period = FREE_SLOW_PERIOD
            if speed == 'fast':  # rates scale with 1/period: the faster sensor peaks at FAST_PEAK_RATE
                self.period *= self._peak_sensor_rate() / FAST_PEAK_RATE
        else:  # static
            self._centre = np.radians(BASE_POSTURE_DEG)
            self._amplitude = np.zeros(5)
            self._cycles = np.ones(5)
            self.period = SLOW_PERIOD
        if name in SWEEPS or name == 'free':
            self.start_rest = rest
        once = name in ('free', 'cycle')
        lead = self.start_rest + 0.5 * START_BLEND if self.start_rest > 0 else 0.0
        self.default_duration = lead + (self.period if once else SWEEPS_PER_SESSION * self.period)
        self.trunk = trunk
        self.hand = bool(hand)

    def wrist_angles(self, t) -> np.ndarray:
        """(flexion, deviation) (..., 2) at times t (zeros without ``hand``)."""
        tau = self.motion_time(t)[..., None]
        if not self.hand:
            return np.zeros(tau.shape[:-1] + (2,))
        period = self.period
        phase = 2 * np.pi * np.array(WRIST_CYCLES, dtype=float) * tau / period
        mirror = np.array([1.0, -1.0]) if self.side == 'left' else np.ones(2)
        return mirror * (np.radians(WRIST_CENTRE_DEG) - np.radians(WRIST_AMPLITUDE_DEG) * np.cos(phase))

    def _peak_sensor_rate(self, n: int = 4000) -> float:
        """Largest angular speed (rad/s) of either segment over one period (before any start rest)."""
        t = np.linspace(0.0, self.period, n)
        h = 1e-4 * self.period
        peak = 0.0
        for before, after in zip(self.rotations(t - h), self.rotations(t + h)):
            rel = Rotation.from_matrix(np.swapaxes(before, -1, -2) @ after)
            peak = max(peak, float(np.max(rel.magnitude())) / (2 * h))
        return peak

    def motion_time(self, t) -> np.ndarray:
        """Time along the motion at clock time t: 0 during the start rest, then a
        cosine ramp of its rate over START_BLEND s, then t - start_rest - START_BLEND / 2."""
        t = np.asarray(t, dtype=float)
        return _motion_time(t, self.start_rest)

    def angles(self, t) -> np.ndarray:
        """Joint angles (..., 5) at times t: each starts at rest at centre - amplitude."""
        if self._pieces:
            return self._cycle_angles(np.asarray(t, dtype=float))
        t = self.motion_time(t)[..., None]
        phase = 2 * np.pi * self._cycles * t / self.period
        return self._mirror * (self._centre - self._amplitude * np.cos(phase))

    def _cycle_angles(self, t: np.ndarray) -> np.ndarray:
        """Piecewise: cosine blend from the previous sweep's start, then one sweep."""
        local = np.mod(t, self.period)
        out = np.empty(t.shape + (5,))
        prev = self._pieces[-1][1].angles(0.0)
        for k, (begin, piece) in enumerate(self._pieces):
            first = piece.angles(0.0)
            blend_from = begin - CYCLE_TRANSITION[self.speed]
            end = self._pieces[k + 1][0] - CYCLE_TRANSITION[self.speed] if k + 1 < len(self._pieces) else self.period
            move = (local >= blend_from) & (local < begin)
            w = 0.5 * (1 - np.cos(np.pi * (local[move] - blend_from) / CYCLE_TRANSITION[self.speed]))
            out[move] = prev + w[:, None] * (first - prev)
            sweep = (local >= begin) & (local < end)
            out[sweep] = piece.angles(local[sweep] - begin)
            prev = first
        return out

    def rotations(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Sensor-to-ENU rotations (R_upper, R_forearm) at times t."""
        if self.trunk is None:
            return rotations_from_angles(self.angles(t), self.heading)
        Q = self.trunk.rotation(self.trunk_time(t), self.heading)
        R_u, R_f = rotations_from_angles(self.angles(t), 0.0)
        return Q @ R_u, Q @ R_f

    def trunk_time(self, t) -> np.ndarray:
        """Time along the trunk's motion: the arm's motion time (the trunk rests in the
        start rest too)."""
        return self.motion_time(t)

    def segment_pose(self, segment: str, t, arm: 'Arm') -> tuple[np.ndarray, np.ndarray]:
        """(R segment -> ENU (..., 3, 3), place of its sensor (..., 3) m) at times t."""
        if segment == TRUNK:
            Q, _, sternum = trunk_pose(self.trunk or TrunkMotion('still'), self.trunk_time(t), self.heading,
                                       self.side)
            return Q @ NEUTRAL_TRUNK, sternum
        Ru, Rf = self.rotations(t)
        if segment == HAND:
            w = self.wrist_angles(t)
            R = frames.hand_rotation(Rf, w[..., 0], w[..., 1])
            p = arm.sensor_position(segment, Ru, Rf, R)
        else:
            R = (Ru, Rf)[SEGMENTS.index(segment)]
            p = arm.sensor_position(segment, Ru, Rf)
        if self.trunk is not None:
            p = p + trunk_pose(self.trunk, self.trunk_time(t), self.heading, self.side)[1]
        return R, p

    @property
    def joint_suffixes(self) -> tuple[str, ...]:
        """The truth's joint name suffixes: the arm's five, then the wrist's two with a hand."""
        return JOINT_SUFFIXES + (WRIST_SUFFIXES if self.hand else ())

    def joint_truth(self, t) -> np.ndarray:
        """The truth joint angles of a session: the five arm angles (relative to the thorax),
        then with a hand the wrist's (flexion, deviation)."""
        if not self.hand:
            return self.angles(t)
        return np.concatenate([self.angles(t), self.wrist_angles(t)], axis=-1)

    def sample(self, duration: Optional[float] = None, rate_hz: float = 20.0, t0: float = 0.0) -> Trajectory:
        """Sample ``duration`` seconds (default: the protocol's) at ``rate_hz`` from t0."""
        t = sample_times(self.default_duration if duration is None else duration, rate_hz, t0)
        angles = self.angles(t)
        R_u, R_f = rotations_from_angles(angles, self.heading)
        return Trajectory(t, angles, R_u, R_f)


def _motion_time(t: np.ndarray, start_rest: float) -> np.ndarray:
    """``ArmTrajectory.motion_time`` of a start rest (s)."""
    if start_rest <= 0:
        return t
    tau = np.clip(t - start_rest, 0.0, None)
    ramp = 0.5 * tau - START_BLEND / (2 * np.pi) * np.sin(np.pi * np.minimum(tau, START_BLEND) / START_BLEND)
    return np.where(tau < START_BLEND, ramp, tau - 0.5 * START_BLEND)


class HingeTrajectory:
    """A two-segment 1-DoF hinge chain (``simlab.HingeChain``) in motion, e.g. a pendulum
    or a knee: the proximal segment turns about all three axes (paper angles pitch,
    yaw + heading, roll, each a cosine of its own rate) while the hinge flexes, so a
    constraint and an axis estimate see the hinge from every side.

    Protocols ``free`` (the motion) and ``static`` (its start posture). ``speed``
    fast scales the period so the faster segment peaks at FAST_PEAK_RATE;
    ``start_rest`` as ``ArmTrajectory``. Truth: the hinge angle (rad), joint name
    ``hinge``; segments ``proximal`` and ``distal``.
    """

    segments = HINGE_SEGMENTS
    chain = 'hinge'
    joint_names = ['hinge']

    def __init__(self, name: str = 'free', speed: str = 'slow', heading: float = 0.0,
                 start_rest: Optional[float] = None, chain: HingeChain = HingeChain()):
        if name not in ('free', 'static'):
            raise ValueError(f'the hinge chain moves by protocol free or static, not {name!r}')
        if speed not in SPEEDS:
            raise ValueError(f'unknown speed {speed!r}; choose slow or fast')
        rest = START_REST[speed] if start_rest is None else float(start_rest)
        if not 0.0 <= rest < float('inf'):
            raise ValueError(f'start_rest must be a finite number >= 0, got {start_rest!r}')
        self.name, self.speed, self.heading, self.geometry = name, speed, float(heading), chain
        self.side = 'right'
        self.trunk = None
        self._centre = np.radians(HINGE_CENTRE_DEG)
        self._amplitude = np.radians(HINGE_AMPLITUDE_DEG) if name == 'free' else np.zeros(4)
        self._cycles = np.array(HINGE_CYCLES, dtype=float)
        self.period = HINGE_SLOW_PERIOD
        self.start_rest = 0.0
        if speed == 'fast' and name == 'free':
            t = np.linspace(0.0, self.period, 4000)
            h = 1e-4 * self.period
            peak = 0.0
            for seg in self.segments:
                a, b = self._rotation(seg, t - h), self._rotation(seg, t + h)
                peak = max(peak, float(np.max(Rotation.from_matrix(np.swapaxes(a, -1, -2) @ b).magnitude())) / (2 * h))
            self.period *= peak / FAST_PEAK_RATE
        self.start_rest = rest if name == 'free' else 0.0
        lead = self.start_rest + 0.5 * START_BLEND if self.start_rest > 0 else 0.0
        self.default_duration = lead + self.period

    def motion_time(self, t) -> np.ndarray:
        return _motion_time(np.asarray(t, dtype=float), self.start_rest)

    def angles(self, t) -> np.ndarray:
        """(..., 4): the proximal segment's (pitch, yaw, roll) and the hinge angle, rad."""
        t = self.motion_time(t)[..., None]
        return self._centre - self._amplitude * np.cos(2 * np.pi * self._cycles * t / self.period)

    def _rotation(self, segment: str, t) -> np.ndarray:
        a = self.angles(t)
        R_p = frames.rotation_from_angles(a[..., 0], a[..., 1] + self.heading, a[..., 2])
        return R_p if segment == 'proximal' else R_p @ frames.rot_y(a[..., 3])

    def segment_pose(self, segment: str, t, arm: 'Arm' = None) -> tuple[np.ndarray, np.ndarray]:
        """(R segment -> ENU, place of its sensor) at times t (``arm`` is not used)."""
        a = self.angles(t)
        R_p = frames.rotation_from_angles(a[..., 0], a[..., 1] + self.heading, a[..., 2])
        g = self.geometry
        if segment == 'proximal':
            return R_p, g.proximal_sensor * R_p[..., :, 0]
        if segment != 'distal':
            raise ValueError(f'the hinge chain has segments proximal and distal, not {segment!r}')
        R_d = R_p @ frames.rot_y(a[..., 3])
        return R_d, g.proximal_length * R_p[..., :, 0] + g.distal_sensor * R_d[..., :, 0]

    def joint_truth(self, t) -> np.ndarray:
        """(..., 1): the hinge angle (rad)."""
        return self.angles(t)[..., 3:]


def make_trajectory(protocol: str = 'free', speed: str = 'slow', side: str = 'right', heading: float = 0.0,
                    start_rest: Optional[float] = None, chain: str = 'arm',
                    trunk: Optional[TrunkMotion] = None, hand: bool = False) -> 'ArmTrajectory | HingeTrajectory':
    """The trajectory of a session: the arm (with its trunk and hand) or the hinge chain."""
    if chain == 'arm':
        return ArmTrajectory(protocol, speed, side, heading, start_rest, trunk, hand)
    if chain == 'hinge':
        if trunk is not None or hand:
            raise ValueError('a trunk or hand motion goes with the arm chain, not the hinge chain')
        return HingeTrajectory(protocol, speed, heading, start_rest)
    raise ValueError(f'unknown chain {chain!r}; choose one of {", ".join(CHAINS)}')


def rotations_from_angles(angles, heading: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(R_upper, R_forearm) of joint angles (..., 5) for a subject facing ``heading``."""
    a = np.asarray(angles, dtype=float)
    R_u = frames.rotation_from_angles(a[..., 0], a[..., 1] + heading, a[..., 2])
    return R_u, frames.forearm_rotation(R_u, a[..., 3], a[..., 4])


def sample_times(duration: float, rate_hz: float, t0: float = 0.0) -> np.ndarray:
    """Sample instants t0, t0 + 1/rate, ... strictly before t0 + duration."""
    if rate_hz <= 0:
        raise ValueError(f'rate_hz must be positive, got {rate_hz}')
    if duration < 0:
        raise ValueError(f'duration must be >= 0, got {duration}')
    n = int(np.ceil(duration * rate_hz - 1e-9))
    return t0 + np.arange(n) / rate_hz


def protocol(name: str, speed: str = 'slow', duration: Optional[float] = None, rate_hz: float = 20.0,
             side: str = 'right', heading: float = 0.0) -> Trajectory:
    """Sampled truth of one protocol (see ``ArmTrajectory``)."""
    return ArmTrajectory(name, speed, side, heading).sample(duration, rate_hz)


@dataclass(frozen=True)
class Arm:
    """Segment lengths and sensor places (m): shoulder fixed at the world origin."""

    upper_length: float = 0.30
    forearm_length: float = 0.27
    upper_sensor: float = 0.25
    """Distance of the upper-arm sensor from the shoulder, along the segment."""
    forearm_sensor: float = 0.22
    """Distance of the forearm sensor from the elbow, along the segment."""
    hand_sensor: float = 0.06
    """Distance of the hand sensor (back of the hand) from the wrist, along the hand."""

    def sensor_position(self, segment: str, R_upper: np.ndarray, R_forearm: np.ndarray,
                        R_hand: Optional[np.ndarray] = None) -> np.ndarray:
        """World position (..., 3) of the sensor on ``segment``."""
        x_u = R_upper[..., :, 0]
        if segment == 'upper_arm':
            return self.upper_sensor * x_u
        if segment == HAND:
            return self.upper_length * x_u + self.forearm_length * R_forearm[..., :, 0] \
                + self.hand_sensor * R_hand[..., :, 0]
        return self.upper_length * x_u + self.forearm_sensor * R_forearm[..., :, 0]


@dataclass(frozen=True)
class Disturbance:
    """Extra magnetic field near some sensors during [t0, t1).

    ``field`` is a uniform ENU field (tesla); a dipole adds
    mu0/4pi (3 r (m.r) / |r|^5 - m / |r|^3) of moment ``dipole_moment`` (A m^2)
    at world point ``dipole_position`` (m). ``node_ids`` empty = every sensor.
    """

    t0: float
    t1: float
    field: tuple[float, float, float] = (0.0, 0.0, 0.0)
    dipole_position: Optional[tuple[float, float, float]] = None
    dipole_moment: tuple[float, float, float] = (0.0, 0.0, 0.0)
    node_ids: tuple[int, ...] = ()

    def added_field(self, t: np.ndarray, position: np.ndarray) -> np.ndarray:
        """ENU field (n, 3) this disturbance adds at times t (n,) and positions (n, 3)."""
        out = np.zeros_like(position)
        active = (t >= self.t0) & (t < self.t1)
        out[active] += np.asarray(self.field, dtype=float)
        if self.dipole_position is not None:
            r = position[active] - np.asarray(self.dipole_position, dtype=float)
            d = np.linalg.norm(r, axis=-1, keepdims=True)
            m = np.asarray(self.dipole_moment, dtype=float)
            out[active] += MU0_OVER_4PI * (3 * r * (r @ m)[:, None] / d ** 5 - m / d ** 3)
        return out


@dataclass(frozen=True)
class SensorReadings:
    """What a sensor's body point experiences, in its own frame (SI, REP 145)."""

    R: np.ndarray        # (n, 3, 3) sensor -> ENU
    accel: np.ndarray    # (n, 3) specific force, m/s^2
    gyro: np.ndarray     # (n, 3) angular velocity, rad/s
    mag: np.ndarray      # (n, 3) magnetic field, tesla


@dataclass(frozen=True)
class RawCounts:
    """A sensor's ADC counts per sample (int arrays) and its packet fields."""

    accel: np.ndarray                 # (n, 3) 0..4095
    mag: np.ndarray                   # (n, 3) -2048..2047
    gyro: Optional[np.ndarray]        # (n, 3) 0..4095, or None without gyro
    packet_number: np.ndarray         # (n,) uint16
    rssi: np.ndarray                  # (n,) int8 dBm


def segment_motion(traj: ArmTrajectory | HingeTrajectory, arm: Arm, segment: str, t: np.ndarray,
                   h: float = 1e-3, mount: Optional[Callable] = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(R, position, body angular velocity, specific force) of a segment's sensor.

    Derivatives are central differences of the analytic trajectory with step h:
    omega = rotvec(R(t-h)^T R(t+h)) / 2h, a = (p(t+h) - 2 p(t) + p(t-h)) / h^2,
    specific force f = R^T (a + (0, 0, G0)). ``mount(R_segment, place, t)`` ->
    (R_sensor, position) puts the sensor on the segment (strap, soft tissue);
    None: the sensor is the segment's frame at its place.
    """
    if segment not in traj.segments:
        raise ValueError(f'unknown segment {segment!r}; choose one of {", ".join(traj.segments)}')
    rots = {}
    pos = {}
    for off in (-h, 0.0, h):
        rots[off], pos[off] = traj.segment_pose(segment, t + off, arm)
        if mount is not None:
            rots[off], pos[off] = mount(rots[off], pos[off], t + off)
    R = rots[0.0]
    dR = np.swapaxes(rots[-h], -1, -2) @ rots[h]
    omega = Rotation.from_matrix(dR.reshape(-1, 3, 3)).as_rotvec().reshape(t.shape + (3,)) / (2 * h)
    acc = (pos[h] - 2 * pos[0.0] + pos[-h]) / h ** 2
    acc[..., 2] += frames.G0
    f = np.einsum('...ji,...j->...i', R, acc)
    return R, pos[0.0], omega, f


@dataclass
class SensorSim:
    """One simulated Shimmer2r worn on a segment.

    ``misalignment_deg``: size of a fixed random rotation (seeded) between the
    sensor frame and the chips' nominal axes. Noise is white, in counts.
    ``strap`` (3x3): the sensor strapped at an angle, R_sensor = R_segment @ strap
    (``simlab.strap_rotation``; None: along the segment as ``core.frames``
    says). ``soft_tissue``: the sensor wobbles on its segment (drawn per sensor,
    seeded). The chips then measure in the frame R_sensor @ misalignment^T
    (``data_frame``), which is what a perfect orientation filter returns.
    """

    node_id: int
    segment: str
    name: str
    accel_model: shimmer.ChannelModel = shimmer.ACCEL_1_5G
    seed: int = 0
    misalignment_deg: float = 1.0
    accel_noise: float = 2.0
    mag_noise: float = 2.0
    gyro_noise: float = 1.0
    strap: Optional[np.ndarray] = None
    soft_tissue: Optional[SoftTissue] = None
    misalignment: np.ndarray = field(init=False)
    wobble: Optional[Wobble] = field(init=False, default=None)

    def __post_init__(self) -> None:
        if self.segment not in ALL_SEGMENTS:
            raise ValueError(f'sensor {self.node_id}: unknown segment {self.segment!r}')
        rng = np.random.default_rng([self.seed, self.node_id, 0])
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        self.misalignment = Rotation.from_rotvec(axis * self.misalignment_deg * _DEG).as_matrix()
        if self.strap is not None:
            S = np.asarray(self.strap, dtype=float)
            if S.shape != (3, 3) or not np.allclose(S @ S.T, np.eye(3), atol=1e-9) or np.linalg.det(S) < 0:
                raise ValueError(f'sensor {self.node_id}: strap must be a 3x3 rotation matrix')
            self.strap = S
        if self.soft_tissue is not None:
            self.wobble = self.soft_tissue.wobble(np.random.default_rng([self.seed, self.node_id, 2]))

    @property
    def mounting(self) -> np.ndarray:
        """The true mounting (``core.mounting`` sense): R_segment = R_data @ mounting,
        with the data frame's R_data = R_sensor @ misalignment^T and no soft tissue."""
        S = np.eye(3) if self.strap is None else self.strap
        return self.misalignment @ S.T

    def _mount(self, R: np.ndarray, p: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Segment pose -> sensor pose: soft-tissue wobble, then the strap."""
        if self.wobble is not None:
            D, d = self.wobble.at(t)
            p = p + np.einsum('...ij,...j->...i', R, d)
            R = R @ D
        if self.strap is not None:
            R = R @ self.strap
        return R, p

    def readings(self, traj: ArmTrajectory | HingeTrajectory, arm: Arm, t: np.ndarray, b_world: np.ndarray,
                 disturbances: Sequence[Disturbance] = (), lab: Optional[LabField] = None) -> SensorReadings:
        """SI truth at times t in the sensor frame (field ``b_world`` ENU, tesla; with
        ``lab`` the field of that ``LabField`` around it)."""
        plain = self.strap is None and self.wobble is None
        R, p, omega, f = segment_motion(traj, arm, self.segment, t, mount=None if plain else self._mount)
        if lab is None:
            B = np.broadcast_to(b_world, p.shape).copy()
        else:
            B = lab.at(t, p, b_world)
        for d in disturbances:
            if not d.node_ids or self.node_id in d.node_ids:
                B += d.added_field(t, p)
        mag = np.einsum('...ji,...j->...i', R, B)
        return SensorReadings(R, f, omega, mag)

    def counts(self, si: SensorReadings, rng: np.random.Generator, gyro: bool) -> tuple:
        """(accel, mag, gyro or None) integer counts: misaligned, noisy, rounded, clipped."""
        M = self.misalignment

        def adc(model: shimmer.ChannelModel, v: np.ndarray, noise: float, lo: int, hi: int) -> np.ndarray:
            raw = model.to_raw(v @ M.T) + rng.normal(0.0, noise, v.shape)
            return np.clip(np.rint(raw), lo, hi).astype(np.int64)

        accel = adc(self.accel_model, si.accel, self.accel_noise, 0, shimmer.ADC_MAX)
        mag = adc(shimmer.MAG, si.mag, self.mag_noise, MAG_COUNT_MIN, MAG_COUNT_MAX)
        gyr = adc(shimmer.GYRO, si.gyro, self.gyro_noise, 0, shimmer.ADC_MAX) if gyro else None
        return accel, mag, gyr


def _payload_dtype(gyro: bool) -> np.dtype:
    """The default WIMU payload (INTERFACE.md; big-endian): number, RSSI, accel, mag[, gyro]."""
    return np.dtype([('packet_number', '>u2'), ('rssi', 'i1'), ('accel', '>u2', (3,)), ('mag', '>i2', (3,))]
                    + ([('gyro', '>u2', (3,))] if gyro else []))


def encode_payloads(packet_numbers, rssi, accel, mag, gyro=None) -> bytes:
    """The default WIMU payloads of n samples, joined (``encode_payload`` of each): numbers
    (n,) (taken mod PACKET_MOD), RSSI (n,) dBm, counts (n, 3) (gyro None: AM type 0x80's)."""
    numbers = np.asarray(packet_numbers, dtype=np.int64) % PACKET_MOD
    rec = np.zeros(len(numbers), dtype=_payload_dtype(gyro is not None))
    for name, value, lo, hi in (('rssi', rssi, -128, 127), ('accel', accel, 0, 0xFFFF), ('mag', mag, -0x8000, 0x7FFF),
                                ('gyro', gyro, 0, 0xFFFF)):
        if value is None:
            continue
        v = np.asarray(value).astype(np.int64)   # as int(): towards zero
        if v.size and (v.min() < lo or v.max() > hi):
            raise ValueError(f'payload {name}: {v.min()}..{v.max()} does not fit {lo}..{hi}')
        rec[name] = v
    rec['packet_number'] = numbers
    return rec.tobytes()


def encode_payload(packet_number: int, rssi: int, accel: Sequence[int], mag: Sequence[int],
                   gyro: Optional[Sequence[int]] = None) -> bytes:
    """The default WIMU payload (big-endian): number, RSSI, accel, mag[, gyro]."""
    return encode_payloads([packet_number], [rssi], [accel], [mag], None if gyro is None else [gyro])


@dataclass(frozen=True)
class Faults:
    """Link faults to inject. Probabilities are per frame; windows are [t0, t1).

    ``outages``: (t0, t1) silences the whole link, (t0, t1, node_id) one sensor.
    ``weak_signal``: (t0, t1, dbm) sets every RSSI near dbm in the window.
    Garbage bursts never contain 7E/7D and never pass the CRC, so a deframer
    sees each as exactly one rejected frame.
    """

    garbage_prob: float = 0.0
    garbage_len: tuple[int, int] = (4, 24)
    bad_crc_prob: float = 0.0
    drop_prob: float = 0.0
    outages: tuple[tuple, ...] = ()
    weak_signal: tuple[tuple[float, float, float], ...] = ()

    def __post_init__(self) -> None:
        for name in ('garbage_prob', 'bad_crc_prob', 'drop_prob'):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f'Faults.{name} must be a probability in 0..1, got {getattr(self, name)}')
        lo, hi = self.garbage_len
        if not 1 <= lo <= hi:
            raise ValueError(f'Faults.garbage_len must be (lo, hi) with 1 <= lo <= hi, got {self.garbage_len}')
        for k, o in enumerate(self.outages):
            if len(o) not in (2, 3) or o[0] > o[1]:
                raise ValueError(f'Faults.outages[{k}] = {o!r}: expected (t0, t1) or (t0, t1, node_id), t0 <= t1')
        for k, w in enumerate(self.weak_signal):
            if len(w) != 3 or w[0] > w[1]:
                raise ValueError(f'Faults.weak_signal[{k}] = {w!r}: expected (t0, t1, dbm), t0 <= t1')


@dataclass
class FaultCounts:
    """Exactly what was injected."""

    garbage_bursts: int = 0
    garbage_bytes: int = 0
    bad_crc: int = 0
    dropped: int = 0
    outage: int = 0


@dataclass(frozen=True)
class WireItem:
    """Bytes on the serial link at time t: kind 'frame', 'bad_crc' or 'garbage'."""

    t: float
    kind: str
    node_id: Optional[int]
    data: bytes


@dataclass(frozen=True)
class SensorTruth:
    """What evaluation needs to know of one simulated sensor."""

    name: str
    node_id: int
    segment: str
    R: np.ndarray            # (n, 3, 3) data frame -> ENU: what a perfect orientation filter gives
    R_segment: np.ndarray    # (n, 3, 3) the segment's frame -> ENU
    strap: np.ndarray        # (3, 3) R_sensor = R_segment @ strap (without soft tissue)
    misalignment: np.ndarray  # (3, 3) chips' axes: data = misalignment @ sensor-frame vector
    mounting: np.ndarray     # (3, 3) R_segment = R @ mounting (without soft tissue)


@dataclass
class Session:
    """A simulated recording: truth, per-sensor SI and counts, packets and wire bytes."""

    protocol: str
    speed: str
    rate_hz: float
    side: str
    t: np.ndarray
    angles: np.ndarray
    sensors: list[SensorSim]
    truth_si: dict[int, SensorReadings]
    raw: dict[int, RawCounts]
    packets: list[tuple[float, int, AmPacket]]
    wire: list[WireItem]
    faults: FaultCounts
    am_type: int
    trajectory: Optional[object] = None
    """The ``ArmTrajectory`` or ``HingeTrajectory`` the session samples."""
    arm: Optional[Arm] = None

    @property
    def chain(self) -> str:
        """``arm`` or ``hinge``."""
        return getattr(self.trajectory, 'chain', 'arm')

    @property
    def joint_names(self) -> list[str]:
        """Names of the truth angles (``angles`` columns): the arm's five, or ``hinge``."""
        if self.chain == 'hinge':
            return list(HingeTrajectory.joint_names)
        return [f'{self.side}_{x}' for x in getattr(self.trajectory, 'joint_suffixes', JOINT_SUFFIXES)]

    def truth(self) -> dict[str, 'SensorTruth']:
        """Per sensor name: its true orientations and how it sits on its segment."""
        out = {}
        for s in self.sensors:
            R_seg = self.trajectory.segment_pose(s.segment, self.t, self.arm or Arm())[0]
            R_data = self.truth_si[s.node_id].R @ s.misalignment.T
            strap = np.eye(3) if s.strap is None else s.strap
            out[s.name] = SensorTruth(s.name, s.node_id, s.segment, R_data, R_seg, strap, s.misalignment,
                                      s.mounting)
        return out

    def joint_axes(self) -> dict[str, dict[str, np.ndarray]]:
        """True joint axes in the sensors' data frames (unit vectors), by joint and sensor
        name, the shapes of ``wimu process --constraint`` specs:
        ``{'elbow': {upper-arm sensor: flexion axis, forearm sensor: pronation axis}}``
        (flexion about the upper arm's y, pronation about the forearm's x) or
        ``{'hinge': {proximal sensor: axis, distal sensor: axis}}`` (the segments' y).
        Positive (right-arm) truth angles turn right-handed about them. The first
        sensor on each segment counts; soft tissue is left out (it averages to none)."""
        first = {}
        for s in self.sensors:
            first.setdefault(s.segment, s)
        y, x = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])
        if self.chain == 'hinge':
            wanted = {'hinge': (('proximal', y), ('distal', y))}
        else:
            wanted = {'elbow': (('upper_arm', y), ('forearm', x))}
        out = {}
        for joint, parts in wanted.items():
            if all(seg in first for seg, _ in parts):
                out[joint] = {first[seg].name: first[seg].mounting @ axis for seg, axis in parts}
        return out

    def relative_orientation(self, a: str, b: str) -> np.ndarray:
        """(n, 3, 3): sensor b's data frame in sensor a's, R_a^T R_b, at every sample."""
        truth = self.truth()
        return np.swapaxes(truth[a].R, -1, -2) @ truth[b].R

    def frames_bytes(self) -> Iterator[tuple[float, bytes]]:
        """(t, bytes) of every wire item in order (frames, bad frames, garbage)."""
        for item in self.wire:
            yield item.t, item.data

    def ticks(self) -> Iterator[tuple[float, bytes, np.ndarray]]:
        """Per sample: (t, all wire bytes of that instant, truth angles (5,))."""
        k = 0
        n = len(self.wire)
        for i, t in enumerate(self.t):
            chunk = bytearray()
            while k < n and self.wire[k].t <= t:
                chunk += self.wire[k].data
                k += 1
            yield float(t), bytes(chunk), self.angles[i]


def _garbage(rng: np.random.Generator, lo: int, hi: int) -> bytes:
    """Random bytes without 7E/7D whose last two bytes are not their CRC."""
    allowed = np.array([b for b in range(256) if b not in (framing.FLAG, framing.ESCAPE)], dtype=np.uint8)
    while True:
        data = bytes(rng.choice(allowed, size=int(rng.integers(lo, hi + 1))))
        if len(data) < 3 or framing.crc16(data[:-2]) != data[-2] | (data[-1] << 8):
            return data


def _bad_crc_frame(pkt: AmPacket) -> bytes:
    body = bytes([framing.PROTO_PACKET_NOACK]) + framing.encode_am(pkt)
    crc = framing.crc16(body) ^ 0x5A5A
    return bytes([framing.FLAG]) + framing.escape(body + bytes([crc & 0xFF, crc >> 8])) + bytes([framing.FLAG])


STRAPS = ('none', 'random')


def _strap_angle(strap) -> Optional[float]:
    """``strap`` setting -> None (along the segment), nan (uniformly random) or an angle (deg)."""
    if strap is None or strap == 'none':
        return None
    if strap == 'random':
        return float('nan')
    try:
        angle = float(strap)
    except (TypeError, ValueError):
        raise ValueError(f"strap must be 'none', 'random' or an angle in degrees, got {strap!r}") from None
    if not 0.0 <= angle <= 180.0:
        raise ValueError(f'strap angle must be 0..180 deg, got {strap!r}')
    return angle


def default_sensors(n: int = 2, node_ids: Optional[Sequence[int]] = None, fast: bool = False,
                    seed: int = 0, strap=None, soft_tissue: Optional[SoftTissue] = None,
                    chain: str = 'arm', trunk: bool = False, hand: bool = False) -> list[SensorSim]:
    """Sensor 1 on the upper arm, 2 on the forearm; extra ones alternate segments.

    ``node_ids`` gives the ids in order (default 1..n); names are ``upper_arm``
    and ``forearm`` for the first two, ``<segment>_<id>`` for the copies.
    ``chain='hinge'``: segments ``proximal`` and ``distal`` instead. ``trunk``:
    one more sensor, ``trunk`` on the sternum, with the next id (3 by default).
    ``hand``: one more, ``hand`` on the back of the hand, with the next id after those.
    ``strap``: ``none``, ``random`` (every sensor at its own uniformly random
    angle, ``simlab.strap_rotation``, seeded) or an angle (deg, random axes).
    ``soft_tissue``: every sensor wobbles on its segment (drawn per sensor).
    """
    if not 1 <= n <= 64:
        raise ValueError(f'sensors must be 1..64, got {n}')
    ids = list(range(1, n + 1)) if node_ids is None else [int(i) for i in node_ids]
    if len(ids) != n or len(set(ids)) != n or not all(0 < i < 0xFFFF for i in ids):
        raise ValueError(f'node_ids must be {n} distinct ids in 1..65534, got {ids}')
    if chain not in CHAINS:
        raise ValueError(f'unknown chain {chain!r}; choose one of {", ".join(CHAINS)}')
    if (trunk or hand) and chain != 'arm':
        raise ValueError('a trunk or hand sensor goes with the arm chain, not the hinge chain')
    angle = _strap_angle(strap)
    model = shimmer.ACCEL_6G if fast else shimmer.ACCEL_1_5G
    segments = SEGMENTS if chain == 'arm' else HINGE_SEGMENTS
    places = [(nid, segments[k % 2], segments[k % 2] if k < 2 else f'{segments[k % 2]}_{nid}')
              for k, nid in enumerate(ids)]
    if trunk:
        nid = max(ids) + 1
        if nid >= 0xFFFF:
            raise ValueError(f'no node id left for the trunk sensor after {max(ids)}')
        places.append((nid, TRUNK, TRUNK))
    if hand:
        nid = max(p[0] for p in places) + 1
        if nid >= 0xFFFF:
            raise ValueError(f'no node id left for the hand sensor after {nid - 1}')
        places.append((nid, HAND, HAND))
    out = []
    for nid, segment, name in places:
        S = None if angle is None else strap_rotation(seed, nid, None if np.isnan(angle) else angle)
        out.append(SensorSim(nid, segment, name, accel_model=model, seed=seed, strap=S,
                             soft_tissue=soft_tissue))
    return out


def _soft_tissue(value) -> Optional[SoftTissue]:
    """None / 0 -> None; a number -> SoftTissue of that RMS angle (deg); a SoftTissue as is."""
    if value is None or isinstance(value, SoftTissue):
        return value
    deg = float(value)
    return SoftTissue(deg) if deg > 0 else None


def _trunk(value) -> Optional[TrunkMotion]:
    """None / 'none' -> None; a kind name -> TrunkMotion(kind); a TrunkMotion as is."""
    if value is None or value == 'none' or isinstance(value, TrunkMotion):
        return value
    return TrunkMotion(str(value))


def default_duration(protocol: str = 'free', speed: str = 'slow', side: str = 'right', heading: float = 0.0,
                     start_rest: Optional[float] = None, chain: str = 'arm', **_ignored) -> float:
    """The protocol's own duration (s) for these ``simulate_session`` settings."""
    return make_trajectory(protocol, speed, side, heading, start_rest, chain).default_duration


def simulate_session(protocol: str = 'free', duration: Optional[float] = None, rate_hz: float = 20.0,
                     sensors: int | Sequence[SensorSim] = 2, gyro: bool = False, seed: int = 0,
                     side: str = 'right', disturbance: Disturbance | Sequence[Disturbance] | None = None,
                     faults: Optional[Faults] = None, speed: str = 'slow', heading: float = 0.0,
                     inclination_deg: float = MAGNETIC_INCLINATION_DEG, field_strength: float = 45e-6,
                     rssi_dbm: float = -60.0, arm: Arm = Arm(), t0: float = 0.0,
                     packet_start: int | dict[int, int] = 0, chunk: int = 0,
                     start_rest: Optional[float] = None, field_model: str | LabField | None = None,
                     soft_tissue: float | SoftTissue | None = None, strap=None, chain: str = 'arm',
                     trunk: str | TrunkMotion | None = None, hand: bool = False) -> Session:
    """Simulate the network for one protocol. Same arguments (and seed), same bytes.

    Sensors sample together at t0 + k / rate_hz; each sample is one packet per
    sensor, framed in sensor order. The trajectory and the disturbance and
    fault windows use the same clock, so a session from ``t0`` continues one
    that ended there; ``packet_start`` sets the first packet number
    (one for all or per node id) and ``chunk`` picks a fresh noise stream, so
    consecutive chunks continue one another (``stream_sessions``).
    ``start_rest``: see ``ArmTrajectory`` (default: START_REST[speed]).

    What real labs have (all off by default; ``simlab``):
    ``field_model``: ``clean`` (default, the uniform Earth field),
    ``disturbed`` (``simlab.disturbed_field``: steel near the forearm, a
    gradient, a slowly turning heading) or a ``LabField``; ``soft_tissue``: RMS
    wobble angle (deg, 2 mm translation) or a ``SoftTissue``; ``strap``:
    ``none``, ``random`` or an angle (deg), see ``default_sensors``;
    ``chain``: ``arm`` or ``hinge`` (``HingeTrajectory``, protocols free and
    static); ``trunk``: ``still``, ``turning``, ``walking`` or a
    ``TrunkMotion``: the thorax moves and, with ``sensors`` a number, a
    ``trunk`` sensor rides on the sternum. ``strap`` and ``soft_tissue`` apply
    to the default sensors (give ``SensorSim`` objects for anything else).
    ``hand``: the wrist moves and, with ``sensors`` a number, a ``hand`` sensor is worn on
    the back of the hand; the truth adds the wrist's flexion and deviation.
    Truth: ``Session.truth()``, ``joint_axes()``, ``relative_orientation()``.
    """
    trunk_motion = _trunk(trunk)
    traj = make_trajectory(protocol, speed, side, heading, start_rest, chain, trunk_motion, hand)
    t = sample_times(traj.default_duration if duration is None else duration, rate_hz, t0)
    if isinstance(sensors, int):
        sims = default_sensors(sensors, fast=speed == 'fast', seed=seed, strap=strap,
                               soft_tissue=_soft_tissue(soft_tissue), chain=chain, trunk=trunk_motion is not None,
                               hand=hand)
    else:
        sims = list(sensors)
    lab = lab_field(field_model, chain, side) if isinstance(field_model, str) else field_model
    dist = () if disturbance is None else (disturbance,) if isinstance(disturbance, Disturbance) else tuple(disturbance)
    b_world = frames.earth_field(inclination_deg * _DEG, field_strength)
    am_type = AM_ACCEL_MAG_GYRO if gyro else AM_ACCEL_MAG
    faults = faults or Faults()
    counts_by_fault = FaultCounts()
    truth_si: dict[int, SensorReadings] = {}
    raw: dict[int, RawCounts] = {}
    n = len(t)
    for s in sims:
        si = s.readings(traj, arm, t, b_world, dist, lab)
        rng = np.random.default_rng([seed, s.node_id, 1, chunk])
        accel, mag, gyr = s.counts(si, rng, gyro)
        start = packet_start.get(s.node_id, 0) if isinstance(packet_start, dict) else packet_start
        numbers = (start + np.arange(n)) % PACKET_MOD
        level = np.full(n, float(rssi_dbm))
        for w0, w1, dbm in faults.weak_signal:
            level[(t >= w0) & (t < w1)] = dbm
        rssi = np.clip(np.rint(level + rng.normal(0.0, 1.5, n)), -127, 127).astype(np.int64)
        truth_si[s.node_id] = si
        raw[s.node_id] = RawCounts(accel, mag, gyr, numbers, rssi)

    packets: list[tuple[float, int, AmPacket]] = []
    wire: list[WireItem] = []
    frng = np.random.default_rng([seed, 0xFA, chunk])
    length = 21 if gyro else 15
    streams = []   # per sensor: node id, AM header (dispatch + 7 bytes), payloads, in an outage
    for s in sims:
        r = raw[s.node_id]
        block = encode_payloads(r.packet_number, r.rssi, r.accel, r.mag, r.gyro)
        head = framing.encode_am(AmPacket(BASE_STATION_ADDR, s.node_id, length, framing.DEFAULT_GROUP, am_type, b''))
        silent = np.zeros(n, dtype=bool)
        for o in faults.outages:
            if len(o) < 3 or o[2] == s.node_id:
                silent |= (t >= o[0]) & (t < o[1])
        streams.append((s.node_id, head, [block[k:k + length] for k in range(0, n * length, length)],
                        silent.tolist()))
    for i, ti in enumerate(t.tolist()):
        for nid, head, payloads, silent in streams:
            pkt = AmPacket(BASE_STATION_ADDR, nid, length, framing.DEFAULT_GROUP, am_type, payloads[i])
            packets.append((ti, nid, pkt))
            if silent[i]:
                counts_by_fault.outage += 1
                continue
            if faults.drop_prob and frng.random() < faults.drop_prob:
                counts_by_fault.dropped += 1
                continue
            if faults.garbage_prob and frng.random() < faults.garbage_prob:
                junk = _garbage(frng, *faults.garbage_len)
                counts_by_fault.garbage_bursts += 1
                counts_by_fault.garbage_bytes += len(junk)
                wire.append(WireItem(ti, 'garbage', None, junk))
            if faults.bad_crc_prob and frng.random() < faults.bad_crc_prob:
                counts_by_fault.bad_crc += 1
                wire.append(WireItem(ti, 'bad_crc', nid, _bad_crc_frame(pkt)))
            else:   # framing.frame_am(pkt), the header encoded once
                wire.append(WireItem(ti, 'frame', nid, framing.encode_frame(head + payloads[i])))
    return Session(protocol, speed, rate_hz, side, t, traj.joint_truth(t), sims, truth_si, raw,
                   packets, wire, counts_by_fault, am_type, traj, arm)


def merge_wire(*sessions: Session) -> Iterator[tuple[float, bytes]]:
    """(t, bytes) of several sessions on one link in time order (e.g. both arms
    with their own node ids); at equal times the earlier session goes first."""
    for item in heapq.merge(*(s.wire for s in sessions), key=lambda w: w.t):
        yield item.t, item.data


def stream_sessions(protocol: str = 'free', duration: Optional[float] = None, rate_hz: float = 20.0,
                    seed: int = 0, total: Optional[float] = None, **kwargs) -> Iterator[Session]:
    """Consecutive sessions of one protocol: time and packet numbers continue.

    Each chunk lasts ``duration`` (default: the protocol's); the motion is one
    continuous trajectory, the sensors' misalignments stay fixed and each chunk
    draws fresh noise (the first is ``simulate_session`` of the same arguments).
    ``total`` (s): end after the samples of a session that long, the last chunk
    shorter; None: endless. ``kwargs`` go to ``simulate_session`` (``t0`` and
    ``packet_start`` set where the first chunk starts).
    """
    chunk_len = default_duration(protocol, **kwargs) if duration is None else duration
    if chunk_len * rate_hz < 1:
        raise ValueError(f'a chunk of {chunk_len} s at {rate_hz} Hz holds no sample')
    per = len(sample_times(chunk_len, rate_hz))
    left = None if total is None else len(sample_times(total, rate_hz))
    t0 = float(kwargs.pop('t0', 0.0))
    numbers: int | dict[int, int] = kwargs.pop('packet_start', 0)
    k = 0
    while left is None or left > 0:
        n = per if left is None else min(per, left)
        s = simulate_session(protocol, n / rate_hz, rate_hz, seed=seed, t0=t0, packet_start=numbers,
                             chunk=k, **kwargs)
        numbers = {nid: int(r.packet_number[-1]) + 1 for nid, r in s.raw.items()}
        t0 += n / rate_hz
        k += 1
        left = None if left is None else left - n
        yield s
        del s  # freed before the next chunk is simulated
