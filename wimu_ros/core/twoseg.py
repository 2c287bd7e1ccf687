"""Synthetic two-segment IMU recordings with known joint axes (no rclpy).

A parent segment A turns about a fixed proximal point (the shoulder) and a
child segment B hangs from A's distal end (the elbow, or a hinge). Segment
frames follow ``core.frames``: x along the segment, distally; the hinge or
the elbow's flexion axis is the segment y axis, and the elbow is

    R_B = R_A @ Ry(flexion) @ Rx(pronation)       (a hinge: R_A @ Ry(angle))

Each sensor is strapped at an arbitrary constant rotation ``M`` (R_segment =
R_sensor @ M, as ``core.mounting``), sits off the segment axis by a lever
arm, and may wobble on soft tissue (a band-limited rotation of a few degrees
between segment and sensor). The readings are the exact angular velocity and
specific force of the sensor's body point (central differences of the
analytic motion; centripetal and tangential accelerations included) plus
white noise and a constant gyro bias. ``soft_tissue_deg`` is the RMS angle of
the wobble (sines of 0.3-2 Hz on each axis). The true axes in the sensor frames
(``axis_a``, ``axis_b``) and the truth are returned with the data: tests and
``benchmarks/joint_axes.py`` use it for the joint-axis self-calibration.

``make_chain`` is the second motion of the same recordings, for the joint
constraints (``core.constraint``; its tests and ``benchmarks/constraint.py``):
segment A turns freely (smooth random angular velocity, integrated) with the
sensors on the segments (no strap rotation, no lever, no soft tissue); B hangs
on it by a hinge (``R_B = R_A Rot(j_A, theta) M`` with ``M j_B = j_A``) or an
elbow-like 2-DoF joint (``R_B = R_A Rot(j_F, theta1) M Rot(j_P, theta2)``:
flexion axis fixed in A, pronation axis fixed in B, ``carry_deg`` off 90 deg
between them). Gyro in rad/s as the mean rate over the interval ending at each
sample (exact integration), accelerometer as specific force (gravity only, +
noise), magnetometer in tesla (``mag_a``, ``mag_b``). ``disturb`` turns the
field at B by up to that many rad about the vertical (steel near the forearm,
norm and dip unchanged, so a 9D filter takes it for north) while A's field is
clean; ``steel`` adds a turning field of that many times the earth's at B.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from . import frames, shimmer, simulate

JOINTS = ('hinge', 'elbow')


@dataclass(frozen=True)
class TwoSegmentData:
    """One recording: time (n,), sensor readings (n, 3), truth."""

    t: np.ndarray
    gyr_a: np.ndarray
    gyr_b: np.ndarray
    acc_a: np.ndarray
    acc_b: np.ndarray
    R_a: np.ndarray          # (n, 3, 3) true sensor A -> world
    R_b: np.ndarray          # (n, 3, 3) true sensor B -> world
    angles: np.ndarray       # (n, 2) flexion (or hinge angle), pronation (0 for a hinge), rad
    mount_a: np.ndarray      # (3, 3) R_segment_A = R_sensor_A @ mount_a
    mount_b: np.ndarray
    axis_a: np.ndarray       # (3,) hinge / flexion axis in sensor A
    axis_b: np.ndarray       # (3,) hinge axis / pronation axis in sensor B
    rate_hz: float
    joint: str
    mag_a: Optional[np.ndarray] = None  # (n, 3) tesla (``make_chain``), None: no magnetometer
    mag_b: Optional[np.ndarray] = None

    @property
    def kind(self) -> str:
        """The joint kind (``joint``), as ``core.constraint`` names it."""
        return self.joint

    @property
    def quat_a(self) -> np.ndarray:
        """True orientation of sensor A, (n, 4) x, y, z, w."""
        return Rotation.from_matrix(self.R_a).as_quat()

    @property
    def quat_b(self) -> np.ndarray:
        return Rotation.from_matrix(self.R_b).as_quat()


class _Smooth:
    """Sum of random sinusoids: a smooth random signal of ``dim`` components."""

    def __init__(self, rng: np.random.Generator, dim: int, f_lo: float, f_hi: float, k: int = 5):
        self.f = rng.uniform(f_lo, f_hi, (k, dim))
        self.phase = rng.uniform(0.0, 2 * np.pi, (k, dim))
        w = rng.uniform(0.5, 1.0, (k, dim))
        self.w = w / np.sqrt(np.sum(w ** 2, axis=0) / 2)  # unit RMS per component

    def __call__(self, t: np.ndarray) -> np.ndarray:
        return np.sum(self.w * np.sin(2 * np.pi * self.f * t[:, None, None] + self.phase), axis=1)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation matrix (3, 3)."""
    return Rotation.random(random_state=rng.integers(2 ** 31)).as_matrix()


def make(joint: str = 'elbow', duration: float = 20.0, rate_hz: float = 100.0, seed: int = 0,
         gyro_noise: float = 0.01, gyro_bias: float = 0.01, acc_noise: float = 0.05,
         soft_tissue_deg: float = 0.0, mount_a: Optional[np.ndarray] = None,
         mount_b: Optional[np.ndarray] = None, motion_scale: float = 1.0,
         lever_a: tuple = (-0.12, 0.0, -0.04), lever_b: tuple = (0.15, 0.0, -0.03),
         upper_length: float = 0.30, hold: Optional[str] = None) -> TwoSegmentData:
    """A seeded random recording of ``duration`` s at ``rate_hz``.

    ``gyro_noise`` rad/s and ``acc_noise`` m/s^2 white noise per axis; ``gyro_bias``
    rad/s: size of each sensor's constant random bias. ``mount_a``/``mount_b``:
    the strap rotations (None: random ones, any rotation). ``lever_a``: sensor A's
    place in segment A's frame from the elbow (x < 0: proximal of it);
    ``lever_b``: sensor B's in segment B's frame from the elbow. ``motion_scale``
    scales every motion amplitude (0: still). ``hold``: 'parent' keeps segment A
    still, 'joint' keeps the joint angles constant.
    """
    if joint not in JOINTS:
        raise ValueError(f'joint must be one of {", ".join(JOINTS)}, got {joint!r}')
    rng = np.random.default_rng(seed)
    Ma = random_rotation(rng) if mount_a is None else np.asarray(mount_a, float)
    Mb = random_rotation(rng) if mount_b is None else np.asarray(mount_b, float)
    parent = _Smooth(rng, 3, 0.1, 0.6)
    joints = _Smooth(rng, 2, 0.1, 0.8)
    soft_a = _Smooth(rng, 3, 0.3, 2.0)
    soft_b = _Smooth(rng, 3, 0.3, 2.0)
    base = Rotation.from_rotvec(rng.normal(0.0, 0.5, 3))
    bias_a = gyro_bias * _unit(rng.normal(size=3))
    bias_b = gyro_bias * _unit(rng.normal(size=3))
    s_par = 0.0 if hold == 'parent' else motion_scale
    s_joint = 0.0 if hold == 'joint' else motion_scale
    soft = np.radians(soft_tissue_deg) / np.sqrt(3.0)  # RMS angle of the whole wobble

    def pose(t):
        R_A = (Rotation.from_rotvec(0.6 * s_par * parent(t)) * base).as_matrix()
        q = joints(t)
        flex = np.radians(75.0) + np.radians(50.0) * s_joint * np.tanh(q[:, 0])
        pron = np.radians(55.0) * s_joint * np.tanh(q[:, 1]) if joint == 'elbow' else 0 * flex
        R_B = R_A @ frames.rot_y(flex) @ frames.rot_x(pron)
        elbow = upper_length * R_A[:, :, 0]
        p_a = elbow + R_A @ np.asarray(lever_a, float)
        p_b = elbow + R_B @ np.asarray(lever_b, float)
        Sa = Rotation.from_rotvec(soft * soft_a(t)).as_matrix()
        Sb = Rotation.from_rotvec(soft * soft_b(t)).as_matrix()
        return R_A @ Sa @ Ma.T, R_B @ Sb @ Mb.T, p_a, p_b, np.stack([flex, pron], axis=-1)

    n = int(round(duration * rate_hz))
    t = np.arange(n) / rate_hz
    h = 1e-3
    before, now, after = pose(t - h), pose(t), pose(t + h)
    out = []
    for k, bias in ((0, bias_a), (1, bias_b)):
        R = now[k]
        dR = np.swapaxes(before[k], -1, -2) @ after[k]
        omega = Rotation.from_matrix(dR).as_rotvec() / (2 * h)
        acc = (after[k + 2] - 2 * now[k + 2] + before[k + 2]) / h ** 2
        acc[:, 2] += frames.G0
        f = np.einsum('nji,nj->ni', R, acc)
        out.append((R, omega + bias + rng.normal(0.0, gyro_noise, omega.shape),
                    f + rng.normal(0.0, acc_noise, f.shape)))
    (R_a, g_a, f_a), (R_b, g_b, f_b) = out
    axis_b = Mb[:, 0] if joint == 'elbow' else Mb[:, 1]
    return TwoSegmentData(t, g_a, g_b, f_a, f_b, R_a, R_b, now[4], Ma, Mb, Ma[:, 1].copy(),
                          axis_b.copy(), float(rate_hz), joint)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


@dataclass(frozen=True)
class SimulatedPair:
    """The package simulator's two sensors after the fast start rest (``simulated_pair``)."""

    session: 'simulate.Session'
    first: int               # index in the session of the first sample here
    names: tuple[str, str]   # sensor A, sensor B
    gyr_a: np.ndarray
    gyr_b: np.ndarray
    acc_a: np.ndarray
    acc_b: np.ndarray
    axis_a: np.ndarray       # true axes in the sensors' data frames (``Session.joint_axes``)
    axis_b: np.ndarray

    def weak_directions(self) -> tuple[np.ndarray, np.ndarray]:
        """Elbow: the unit directions (perpendicular to each true axis) in which an axis
        error is least observed by motion over this recording: the flexion axis tilted
        towards the forearm's mean direction seen from sensor A (the mean of the
        pronation axis there), the pronation axis tilted towards the flexion axis' mean
        direction seen from sensor B. Together with the cosine of the axes' angle these
        change the elbow fit's residuals almost alike (true sensor orientations)."""
        tr = self.session.truth()
        Ra, Rb = tr[self.names[0]].R[self.first:], tr[self.names[1]].R[self.first:]
        out = []
        for axis, seen in ((self.axis_a, np.einsum('nji,nj->ni', Ra, np.einsum('nij,j->ni', Rb, self.axis_b))),
                           (self.axis_b, np.einsum('nji,nj->ni', Rb, np.einsum('nij,j->ni', Ra, self.axis_a)))):
            m = seen.mean(axis=0)
            out.append(_unit(m - (m @ axis) * axis))
        return out[0], out[1]


def simulated_pair(chain: str = 'arm', seed: int = 0, soft_tissue: float = 0.0, duration: float = 20.0,
                   rate_hz: float = 100.0, strap='random') -> SimulatedPair:
    """``duration`` s of ``core.simulate``'s fast free motion (``chain`` arm: the elbow, or
    hinge) after its start rest, sensors strapped at ``strap``, with gyros: the Shimmer2r
    counts back in SI (noise and quantisation included)."""
    rest = simulate.START_REST['fast'] + simulate.START_BLEND / 2
    s = simulate.simulate_session('free', duration=duration + rest, rate_hz=rate_hz, gyro=True, seed=seed,
                                  speed='fast', strap=strap, soft_tissue=soft_tissue, chain=chain)
    k = int(round(rest * rate_hz))
    (ga, fa), (gb, fb) = ((shimmer.GYRO.to_si(s.raw[x.node_id].gyro)[k:], x.accel_model.to_si(s.raw[x.node_id].accel)[k:])
                          for x in s.sensors[:2])
    names = (s.sensors[0].name, s.sensors[1].name)
    truth = s.joint_axes()['hinge' if chain == 'hinge' else 'elbow']
    return SimulatedPair(s, k, names, ga, gb, fa, fb, truth[names[0]], truth[names[1]])


# ------------------------------------------------------------------ constraint chains

EARTH_FIELD = frames.earth_field(np.radians(64.0), 49e-6)


def _sines(rng: np.random.Generator, t: np.ndarray, amp: float, freqs=(0.05, 0.8), k: int = 4) -> np.ndarray:
    """``make_chain``'s smooth random signal: k sines of random frequency and phase, amplitude amp / k."""
    out = np.zeros_like(t)
    for _ in range(k):
        f = rng.uniform(*freqs)
        out += amp / k * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    return out


def _rot_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A rotation taking unit a to unit b."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0, 0]) if abs(a[0]) < 0.9 else np.cross(a, [0, 1.0, 0])
        return Rotation.from_rotvec(np.pi * perp / np.linalg.norm(perp)).as_matrix()
    return Rotation.from_rotvec(v / np.linalg.norm(v) * np.arctan2(np.linalg.norm(v), c)).as_matrix()


def _imu(R: np.ndarray, rate_hz: float, rng, bias: np.ndarray, field_world: np.ndarray,
         gyro_noise: float, acc_noise: float, mag_noise: float):
    n = len(R)
    rel = Rotation.from_matrix(np.swapaxes(R[:-1], 1, 2) @ R[1:]).as_rotvec() * rate_hz
    gyr = np.vstack([rel[:1], rel]) + bias + rng.normal(0, gyro_noise, (n, 3))
    acc = np.einsum('nji,j->ni', R, [0.0, 0.0, frames.G0]) + rng.normal(0, acc_noise, (n, 3))
    mag = np.einsum('nji,nj->ni', R, field_world) + rng.normal(0, mag_noise, (n, 3))
    return gyr, acc, mag


def make_chain(kind: str = 'hinge', duration: float = 60.0, rate_hz: float = 100.0, seed: int = 0,
               axis_a: Optional[Sequence[float]] = None, axis_b: Optional[Sequence[float]] = None,
               disturb: float = 0.0, gyro_bias_deg: float = 0.5, motion: float = 1.0,
               still: Optional[tuple[float, float]] = None, carry_deg: float = 10.0,
               steel: float = 0.0, steel_from: float = 10.0) -> TwoSegmentData:
    """One constraint chain (module docstring). ``motion`` scales all motion; ``still`` (t0, t1):
    no motion at all in that span (both segments at rest). ``carry_deg``: elbow angle
    between the axes off 90 deg. ``steel``: a field of this many times the earth's
    added at B from t = ``steel_from`` s on (turning slowly; changes norm, dip and heading)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(round(duration * rate_hz))) / rate_hz
    n = len(t)
    if axis_a is None:
        axis_a = (0.0, 1.0, 0.0) if kind == 'elbow' else tuple(rng.normal(size=3))
    if axis_b is None:
        axis_b = (1.0, 0.0, 0.0) if kind == 'elbow' else tuple(rng.normal(size=3))
    ja = np.asarray(axis_a, float) / np.linalg.norm(axis_a)
    jb = np.asarray(axis_b, float) / np.linalg.norm(axis_b)
    gate = np.ones(n)
    if still is not None:
        gate = np.where((t >= still[0]) & (t < still[1]), 0.0, 1.0)
        gate = np.convolve(gate, np.ones(51) / 51, mode='same')  # smooth start and stop
        gate[t < still[0] - 1] = 1.0
    # A: smooth random body rates, integrated
    w = np.stack([_sines(rng, t, 1.2 * motion) for _ in range(3)], axis=1) * gate[:, None]
    R_a = np.empty((n, 3, 3))
    R = Rotation.from_euler('xyz', rng.uniform(-0.5, 0.5, 3)).as_matrix()
    for k in range(n):
        R_a[k] = R
        R = R @ Rotation.from_rotvec(w[k] / rate_hz).as_matrix()
    mot = np.cumsum(gate) / rate_hz  # motion time: stands still while gate is 0
    if kind == 'hinge':
        theta = 1.0 + motion * 0.8 * np.sin(2 * np.pi * 0.3 * mot) + motion * 0.3 * np.sin(2 * np.pi * 0.9 * mot)
        M = _rot_between(jb, ja)
        R_b = R_a @ Rotation.from_rotvec(theta[:, None] * ja).as_matrix() @ M
    elif kind == 'elbow':
        th1 = 1.1 + motion * 0.9 * np.sin(2 * np.pi * 0.25 * mot)
        th2 = motion * 1.0 * np.sin(2 * np.pi * 0.37 * mot + 1.0)
        carry = Rotation.from_rotvec(np.radians(carry_deg) * np.array([0.0, 0.0, 1.0])).as_matrix()
        # M: pronation axis (in B) onto a direction perpendicular-ish to the flexion axis, 10 deg carrying
        base = np.cross(ja, [0.0, 0.0, 1.0]) if abs(ja[2]) < 0.9 else np.cross(ja, [1.0, 0, 0])
        base = carry @ (base / np.linalg.norm(base))
        M = _rot_between(jb, base)
        R_b = (R_a @ Rotation.from_rotvec(th1[:, None] * ja).as_matrix() @ M
               @ Rotation.from_rotvec(th2[:, None] * jb).as_matrix())
    else:
        raise ValueError(f'kind must be hinge or elbow, got {kind!r}')
    field_a = np.tile(EARTH_FIELD, (n, 1))
    turn = disturb * (0.5 - 0.5 * np.cos(2 * np.pi * t / max(duration, 1e-9)))
    field_b = Rotation.from_rotvec(turn[:, None] * np.array([0.0, 0.0, 1.0])).apply(EARTH_FIELD)
    if steel:
        ang = 0.3 * t
        add = steel * np.linalg.norm(EARTH_FIELD) * np.stack([np.cos(ang), np.sin(ang), 0.5 * np.ones(n)], 1)
        field_b = field_b + add * np.clip(t - steel_from, 0.0, 1.0)[:, None]
    ba = np.radians(gyro_bias_deg) * np.array([0.3, -0.5, 0.8])
    bb = np.radians(gyro_bias_deg) * np.array([-0.6, 0.4, -0.7])
    ga, aa, ma = _imu(R_a, rate_hz, rng, ba, field_a, 0.005, 0.05, 0.3e-6)
    gb, ab, mb = _imu(R_b, rate_hz, rng, bb, field_b, 0.005, 0.05, 0.3e-6)
    angles = np.stack([theta, 0.0 * theta] if kind == 'hinge' else [th1, th2], axis=-1)
    return TwoSegmentData(t, ga, gb, aa, ab, R_a, R_b, angles, np.eye(3), np.eye(3), ja, jb, float(rate_hz), kind,
                          ma, mb)


def relative_error_deg(R_a_true, R_b_true, q_a_est, q_b_est) -> np.ndarray:
    """Angle (deg) between the true and estimated relative orientations R_A^T R_B per sample."""
    Ra = Rotation.from_quat(np.asarray(q_a_est)).as_matrix()
    Rb = Rotation.from_quat(np.asarray(q_b_est)).as_matrix()
    rel_est = np.swapaxes(Ra, 1, 2) @ Rb
    rel_true = np.swapaxes(R_a_true, 1, 2) @ R_b_true
    return np.degrees(Rotation.from_matrix(np.swapaxes(rel_true, 1, 2) @ rel_est).magnitude())
