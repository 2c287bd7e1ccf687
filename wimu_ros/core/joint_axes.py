"""Joint-axis self-calibration ("plug and play") from arbitrary motion (no rclpy).

A sensor strapped on a segment at any angle sees the joint's axes at unknown
directions in its own frame. These functions estimate them from 10-30 s of
arbitrary motion of the two segments (gyroscope and accelerometer readings in
each sensor's frame, rad/s and m/s^2, (n, 3) each):

- ``estimate_hinge_axes``: a 1-DoF hinge, axis ``j_a`` fixed in sensor A and
  ``j_b`` in sensor B (the same line). For a hinge the angular velocity of B
  differs from A's only along the axis, so the part of each gyro reading
  perpendicular to the axis has the same length in both sensors (Seel et al.
  2012, Olsson et al., Sensors 2020):  e_k = |g_a,k x j_a| - |g_b,k x j_b|,
  minimised over the two unit vectors (scipy ``least_squares``; each axis in
  spherical coordinates about its start direction, so no pole is ever near).
  Start: the cost on a grid of 400 x 400 direction pairs, evaluated at once
  as one matrix product, and the best few distinct minima refined.
- ``estimate_elbow_axes``: a 2-DoF joint (the elbow): flexion axis ``j1``
  fixed in the upper-arm sensor A, pronation axis ``j2`` fixed in the forearm
  sensor B. Whatever the two angles do, the angle between j1 and j2 stays
  constant (Müller et al., JBHI 2017; Laidig, Weygers, Seel, Sensors 2022):
  e_k = (R_a,k j1) . Rz(delta_k) (R_b,k j2) - c, with the sensors' 6D
  orientations R (given, or from VQF 6D here), their unknown relative heading
  delta_k = delta0 + delta1 * tau_k (a 6D filter's heading drifts slowly) and
  the constant c = cos(angle between the axes). Start: for a grid of delta0
  the bilinear cost with c = 0 is minimised by alternating smallest
  eigenvectors; the best starts are refined by ``least_squares`` (then once
  more with a soft-L1 loss against outliers of soft tissue).

Both are then refined or completed with the accelerometers: the joint's
position seen from each sensor (Seel et al. 2012: a point on the joint has the
same acceleration seen from both segments, f_a + G_a o_a = R_ab (f_b + G_b o_b),
G = [w']x + [w]x^2: linear least squares on smoothed signals) gives each
segment's long axis and, with it, the signs. The hinge is also refined with
the orientations (given, or VQF 6D here): R_a j_a = Rz(delta) R_b j_b, which
soft-tissue wobble disturbs far less than the gyro cost.

Sign conventions (documented in docs/DESIGN.md):

- both: the joint angle about axis_a is positive flexion as ``core.frames``
  defines it for the elbow (x_a x x_b = sin(angle) axis_a, x the segments'
  long axes pointing distally), over most of the recording: an elbow or a
  knee flexes from straight (0) to about 150 deg and not the other way.
- hinge: ``axis_b`` is the same physical direction as ``axis_a``. Without
  orientations (``refine=False``) or when the joint's position was not seen,
  ``axis_a`` has its largest component positive instead (said in ``message``);
  ``axis_b`` still agrees, decided by the gyro readings' rotation about the
  axis or by gravity's part along it.
- elbow: ``axis_b`` (pronation, the forearm's long axis) points distally,
  away from the elbow. ``long_axis_a`` (the upper arm's long axis, the zero of
  flexion) is the shoulder-to-elbow direction when a still shoulder fits the
  upper-arm sensor's accelerations, else the sensor-to-elbow direction, else
  the sensor's x (said in ``message``).

The elbow's estimate carries ``axis_sd_deg``, the standard error of each axis from the fit
(its Jacobian and residuals, the residuals' autocorrelation over ``SE_WINDOW`` counted):
soft-tissue wobble pushes both axes along a direction the motion hardly observes (the flexion
axis towards the forearm's mean direction, the pronation axis towards the flexion axis; with
c they change the residuals almost alike), and the standard error says how far.

Every estimate is finite. Too little motion, too few samples or a bad fit
give ``ok=False`` and a message naming the time span (the axes are then the
best found, or the nominal ones of ``core.frames`` when nothing could be
fitted). ``excitation`` (0..1) is the smallest sensitivity of the cost to a
turn of either axis (the smallest singular value of the residuals' Jacobian
per sample, other unknowns projected out) relative to that of a well-excited
motion; ``ok`` needs at least MIN_EXCITATION.

Clipped accelerometer samples (``acc_skipped_a``/``_b``: the rows core.saturation's causal rule
marks, FusedMethod's ``accel_skipped``, as the constraint collects them): such a reading is not
the specific force, so it is left out wherever the accelerometers count: the 6D orientations
made here (a zero sample, as the fused filter is given), the hinge's gravity sign test and the
joint position (the rows whose smoothing window holds one), a still parent's gravity parts.
The gyro fits keep those rows (the gyroscope is not clipped with the accelerometer). No row
marked: the same numbers as without.

``elbow_mounting``/``hinge_mounting`` turn axes into the mounting rotations
of ``core.mounting`` (R_segment = R_sensor @ M), so that the joint angles of
``core.arm`` from arbitrarily strapped sensors equal the truth up to a
constant offset per angle.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import savgol_filter
from scipy.spatial.transform import Rotation

MIN_SAMPLES = 50
"""Fewer finite samples than this give ok=False."""
MAX_FIT_SAMPLES = 3000
"""The cost uses at most this many samples (evenly strided)."""
MAX_NFEV = 60
"""Cost evaluations per least-squares refinement (a poorly excited cost is flat: stop early)."""
MIN_JOINT_MOTION = math.radians(3.0)
"""RMS turn of the relative orientation below which the elbow fit is not tried."""
MIN_EXCITATION = 0.25
"""ok needs at least this excitation."""
HINGE_FULL_SENSITIVITY = 0.5
"""rad/s per rad: the hinge cost's smallest sensitivity that counts as excitation 1."""
ELBOW_FULL_SENSITIVITY = 0.25
"""per rad: the elbow cost's smallest sensitivity that counts as excitation 1."""
MAX_MISFIT = {'hinge': 0.25, 'elbow': 0.2}
"""Above this the joint is not the kind asked for: the hinge's RMS residual relative to
the RMS gyro rate (without orientations, ``refine=False``: a 2-DoF elbow gives 0.34-0.58, a
hinge with 3 deg of soft tissue 0.1-0.3), the elbow's RMS residual (cosine)."""
MAX_HINGE_AXIS_MISFIT_DEG = 15.0
"""deg: a refined hinge (orientations given or VQF 6D) is not a hinge when the two world axes
R_a j_a and Rz(delta) R_b j_b are further apart than this (RMS angle after the orientation
fit). The gyro cost's misfit does not tell soft tissue from a second degree of freedom: soft
tissue at a few Hz adds its rates to the gyros (``benchmarks/constraint.py`` held-out-like
chains, 3 deg RMS: 0.26-0.29 > 0.25, good axes refused), while the orientations keep its
angle: hinges 0.4 deg rigid, 2.8 with 3 deg of play, 3.4 / 6.7 with 3 / 6 deg of soft tissue;
2-DoF elbows (``core.twoseg``) 30-35 deg."""
CARRY_PRIOR = 0.3
"""Standard deviation of the elbow's constant c = cos(angle between flexion and pronation axis)
in its prior c ~ N(0, CARRY_PRIOR^2): the axes are near perpendicular (within about 17 deg).
Over a limited range of flexion, c and a tilt of the flexion axis towards the forearm's mean
direction change the residuals almost alike, and soft-tissue wobble then decides both; the
prior settles c where the motion does not (simulator, 3 deg RMS wobble, 20 s, 20 seeds: worse
axis median 2.1 -> 1.3 deg, worst 5.6 -> 3.7 deg), and costs little where it does (the
synthetic chains of ``core.twoseg.make_chain`` with the axes 10 or 20 deg off perpendicular:
at most +0.1 deg; ``benchmarks/joint_axes.py``)."""
ROBUST_PASSES = 2
"""Reweighted passes of the elbow fit with the soft-L1 weights 1 / sqrt(1 + (r / 2 rms)^2)."""
SE_WINDOW = 1.0
"""s: lags of the residuals' autocorrelation counted in ``axis_sd_deg`` (Newey-West weights)."""
MIN_LEVER = 0.02
"""m: the elbow seen closer than this from a sensor does not decide a sign."""
MIN_SHOULDER_FIT = 0.3
"""The still-shoulder fit must explain this share of the upper-arm sensor's specific force."""
MIN_HUMERUS = 0.10
"""m: shortest shoulder-to-elbow distance that gives the upper arm's long axis."""
NOMINAL = {'hinge': (np.array([0.0, 1.0, 0.0]), np.array([0.0, 1.0, 0.0])),
           'elbow': (np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]))}
"""Axes of sensors worn as ``core.frames`` says (flexion/hinge about y, forearm along x)."""


@dataclass(frozen=True)
class AxisEstimate:
    """Joint axes estimated from motion (see the module docstring for the signs)."""

    axis_a: np.ndarray   # (3,) unit, in sensor A's frame (hinge axis, or elbow flexion axis)
    axis_b: np.ndarray   # (3,) unit, in sensor B's frame (hinge axis, or elbow pronation axis)
    rms_residual: float  # rad/s (hinge) or cosine (elbow), lower is better
    excitation: float    # 0..1: how well the motion observed the axes
    ok: bool
    message: str         # why not ok (e.g. 'too little motion between 3.2 and 23.2 s')
    t_start: float = 0.0
    """s: first sample used (t0 + index / rate)."""
    t_end: float = 0.0
    """s: last sample used."""
    joint: str = 'hinge'
    long_axis_a: Optional[np.ndarray] = None
    """Segment A's long axis in sensor A (towards the joint, perpendicular to axis_a): the zero of
    flexion; None when not seen."""
    long_axis_b: Optional[np.ndarray] = None
    """Hinge: segment B's long axis in sensor B (away from the joint, perpendicular to axis_b)."""
    heading_offset: float = 0.0
    """Heading (rad) of B's orientation frame in A's at mid-recording (0 when the quats share one)."""
    signs_observed: bool = False
    """The signs follow from the data (the joint located from the accelerometers); False: by the
    fallback convention (``message`` says which), so a sensor strapped upside down may get a
    flipped axis. The axes as lines are right either way (``ok``)."""
    axis_sd_deg: Optional[tuple[float, float]] = None
    """Elbow: standard error (deg) of axis_a and of axis_b from the fit, in each axis' worse
    direction (``SE_WINDOW`` of residual autocorrelation counted: soft-tissue wobble is not white
    noise); None for the hinge and where nothing was fitted. The error of one estimate is about
    this per direction: with 3 deg RMS soft tissue and 20 s of fast motion about 1 deg."""
    reason: str = ''
    """Why not ok, as a code of ``REFUSALS`` ('' when ok): what a summary of many refused
    spans counts them by (``core.constraint.AxesRefusals``; its words: ``refusal_words``)."""


REFUSALS = {
    'few_samples': 'too few samples',
    'no_rotation': 'too little motion',
    'little_motion': 'too little motion: {advice}',
    'no_finite': 'no finite estimate',
    'misfit': 'the motion does not fit a {joint} joint',
    'parent_turns': 'the parent turns: not a still parent',
    'child_axes': 'the child does not turn about one axis',
    'axis_moves': 'the axis seen from A moves',
}
"""Reason code of a refused estimate (``AxisEstimate.reason``) -> its words without the span and
the numbers (the message says those): a summary of many spans counts them by the code."""
ADVICE = {'hinge': 'move both segments about different axes',
          'elbow': 'flex and pronate the elbow while moving the upper arm'}
"""What to do about too little motion, per joint (in the message and the summary)."""


def refusal_words(reason: str, joint: str) -> str:
    """The words of a reason code (``REFUSALS``) for this joint."""
    return REFUSALS[reason].format(joint=joint, advice=ADVICE[joint])


# ------------------------------------------------------------------ helpers

def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _basis(v: np.ndarray) -> np.ndarray:
    """A rotation matrix whose first column is the unit vector v."""
    v = _unit(np.asarray(v, float))
    helper = np.eye(3)[int(np.argmin(np.abs(v)))]
    y = _unit(np.cross(v, helper))
    return np.column_stack([v, y, np.cross(v, y)])


def _sph(B: np.ndarray, theta: float, phi: float) -> np.ndarray:
    """Unit vector of spherical angles (latitude theta, longitude phi) about B's x."""
    return B @ np.array([math.cos(theta) * math.cos(phi), math.cos(theta) * math.sin(phi), math.sin(theta)])


def _fibonacci_hemisphere(m: int) -> np.ndarray:
    """m roughly evenly spread unit vectors with z >= 0 (one of each +-pair)."""
    k = np.arange(m) + 0.5
    z = k / m
    r = np.sqrt(1.0 - z ** 2)
    ang = np.pi * (1.0 + 5 ** 0.5) * k
    return np.column_stack([r * np.cos(ang), r * np.sin(ang), z])


def _rows(x, name: str, n: Optional[int]) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f'{name}: expected an (n, 3) array, got shape {a.shape}')
    if n is not None and len(a) != n:
        raise ValueError(f'{name}: expected {n} rows like gyr_a, got {len(a)}')
    return a


def _skipped(x, name: str, n: int) -> Optional[np.ndarray]:
    """An ``acc_skipped_*`` argument: (n,) bool, or None (also where no row is marked)."""
    if x is None:
        return None
    a = np.asarray(x, dtype=bool)
    if a.shape != (n,):
        raise ValueError(f'{name}: expected ({n},) booleans like gyr_a\'s rows, got shape {a.shape}')
    return a if a.any() else None


def _clear_of(skip: Optional[np.ndarray], half: int) -> Optional[np.ndarray]:
    """Rows more than ``half`` rows from every marked row of ``skip`` (None: none marked)."""
    if skip is None:
        return None
    return ~(np.convolve(skip.astype(float), np.ones(2 * half + 1), mode='same') > 0.5)


def _quats(q, name: str, n: int) -> np.ndarray:
    a = np.asarray(q, dtype=float)
    if a.shape != (n, 4):
        raise ValueError(f'{name}: expected an ({n}, 4) array of x, y, z, w quaternions, got shape {a.shape}')
    return a


def _rate(rate_hz) -> float:
    if isinstance(rate_hz, bool) or not isinstance(rate_hz, numbers.Real) or not (
            math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f'rate_hz: expected a positive number of samples per second, got {rate_hz!r}')
    return float(rate_hz)


def _span(t0: float, rate: float, idx: np.ndarray, n: int) -> tuple[float, float]:
    if idx.size:
        return t0 + idx[0] / rate, t0 + idx[-1] / rate
    return t0, t0 + max(n - 1, 0) / rate


def _fail(joint: str, reason: str, msg: str, span: tuple[float, float], axes=None, rms: float = 0.0,
          excitation: float = 0.0, **extra) -> AxisEstimate:
    """A refused estimate: ``reason`` a code of ``REFUSALS``, ``msg`` the line naming the span."""
    a, b = NOMINAL[joint] if axes is None else axes
    return AxisEstimate(np.array(a, float), np.array(b, float), float(rms), float(excitation), False, msg,
                        float(span[0]), float(span[1]), joint, reason=reason, **extra)


def _where(span: tuple[float, float]) -> str:
    return f'between {span[0]:.1f} and {span[1]:.1f} s'


def _stride(idx: np.ndarray) -> np.ndarray:
    step = max(1, int(math.ceil(len(idx) / MAX_FIT_SAMPLES)))
    return idx[::step]


def _excitation(J: np.ndarray, n_axis: int, full: float) -> tuple[float, float]:
    """(excitation 0..1, smallest sensitivity per sample) of a Jacobian whose first
    ``n_axis`` columns are the axes' angles; the other columns are projected out."""
    Ja, Jo = J[:, :n_axis], J[:, n_axis:]
    if Jo.shape[1]:
        Q, _ = np.linalg.qr(Jo)
        Ja = Ja - Q @ (Q.T @ Ja)
    s = float(np.linalg.svd(Ja, compute_uv=False)[-1]) / math.sqrt(len(J))
    if not math.isfinite(s):
        return 0.0, 0.0
    return float(min(1.0, s / full)), s


@dataclass
class _Inputs:
    """Checked inputs: rows finite in every array (``good``, indices ``idx``)."""

    ga: np.ndarray
    gb: np.ndarray
    fa: np.ndarray
    fb: np.ndarray
    qa: Optional[np.ndarray]
    qb: Optional[np.ndarray]
    rate: float
    good: np.ndarray
    idx: np.ndarray
    span: tuple[float, float]
    skip_a: Optional[np.ndarray] = None
    skip_b: Optional[np.ndarray] = None
    """(n,) rows whose accelerometer reading is not the specific force (``acc_skipped_a`` / ``_b``:
    clipped, core.saturation), None where no row is."""

    @classmethod
    def check(cls, gyr_a, gyr_b, acc_a, acc_b, rate_hz, quat_a, quat_b, t0,
              skip_a=None, skip_b=None) -> '_Inputs':
        rate = _rate(rate_hz)
        if isinstance(t0, bool) or not isinstance(t0, numbers.Real) or not math.isfinite(t0):
            raise ValueError(f't0: expected a finite number of seconds, got {t0!r}')
        ga = _rows(gyr_a, 'gyr_a', None)
        n = len(ga)
        gb, fa, fb = (_rows(x, nm, n) for x, nm in ((gyr_b, 'gyr_b'), (acc_a, 'acc_a'), (acc_b, 'acc_b')))
        if (quat_a is None) != (quat_b is None):
            raise ValueError('quat_a, quat_b: give both orientations or neither')
        good = np.all(np.isfinite(np.hstack([ga, gb, fa, fb])), axis=1)
        qa = qb = None
        if quat_a is not None:
            qa, qb = _quats(quat_a, 'quat_a', n), _quats(quat_b, 'quat_b', n)
            good &= np.all(np.isfinite(np.hstack([qa, qb])), axis=1)
            good &= (np.linalg.norm(np.nan_to_num(qa), axis=1) > 0.5) & (np.linalg.norm(np.nan_to_num(qb), axis=1) > 0.5)
        idx = np.flatnonzero(good)
        return cls(ga, gb, fa, fb, qa, qb, rate, good, idx, _span(float(t0), rate, idx, n),
                   _skipped(skip_a, 'acc_skipped_a', n), _skipped(skip_b, 'acc_skipped_b', n))

    @property
    def skip(self) -> Optional[np.ndarray]:
        """(n,) rows where either accelerometer is skipped (None: none)."""
        if self.skip_a is None:
            return self.skip_b
        return self.skip_a if self.skip_b is None else self.skip_a | self.skip_b

    def tau(self, rows: np.ndarray) -> np.ndarray:
        """Time of rows scaled to -1..1 over the finite samples (for a heading drift)."""
        half = max((self.idx[-1] - self.idx[0]) / self.rate / 2.0, 1e-9)
        return ((rows - self.idx[0]) / self.rate - half) / half

    def rotations(self) -> tuple[np.ndarray, np.ndarray]:
        """Sensor -> world rotations (n, 3, 3) of both sensors: the quats given, or VQF 6D
        (bad rows: gyro 0 and the last finite accelerometer reading; identity in the output)."""
        if self.qa is None:
            self.qa, self.qb = (_six_d(*self._filled(g, f, skip), self.rate) for g, f, skip in
                                ((self.ga, self.fa, self.skip_a), (self.gb, self.fb, self.skip_b)))
        ident = np.array([0.0, 0.0, 0.0, 1.0])
        return (Rotation.from_quat(np.where(self.good[:, None], self.qa, ident)).as_matrix(),
                Rotation.from_quat(np.where(self.good[:, None], self.qb, ident)).as_matrix())

    def _filled(self, g: np.ndarray, f: np.ndarray, skip: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray]:
        g, f = g.copy(), f.copy()
        bad = ~self.good
        g[bad] = 0.0
        last = np.maximum.accumulate(np.where(self.good, np.arange(len(g)), self.idx[0]))
        f[bad] = f[last[bad]]
        if skip is not None:  # a zero accelerometer sample: VQF leaves it out of the tilt (the gyro turns on)
            f[skip] = 0.0
        return g, f


ORIENT_FULL_SENSITIVITY = 0.35
"""per rad: the hinge orientation cost's smallest sensitivity that counts as excitation 1
(it does not scale with speed: slow motion through the same orientations observes the
axes as well as fast motion)."""


def _hinge_orientation_excitation(Ra, Rb, tau, ja, jb, d0, d1) -> float:
    """Excitation of the orientation cost R_a j_a = Rz(delta) R_b j_b at the solution."""
    Ba, Bb = _basis(ja), _basis(jb)

    def res(p):
        a, b = _sph(Ba, p[0], p[1]), _sph(Bb, p[2], p[3])
        return (np.einsum('nij,j->ni', Ra, a)
                - _rz_apply(np.einsum('nij,j->ni', Rb, b), d0 + p[4] + (d1 + p[5]) * tau)).ravel()

    J = _numeric_jacobian(res, 6)
    return _excitation(J, 4, ORIENT_FULL_SENSITIVITY / math.sqrt(3.0))[0]  # 3 residuals a sample


def _hinge_orientation_fit(Ra, Rb, tau, ja, jb):
    """Refine hinge axes with the orientations: R_a j_a = Rz(delta0 + delta1 tau) R_b j_b."""
    u, v = np.einsum('nij,j->ni', Ra, ja), np.einsum('nij,j->ni', Rb, jb)
    d0 = math.atan2(np.sum(u[:, 1] * v[:, 0] - u[:, 0] * v[:, 1]), np.sum(u[:, 0] * v[:, 0] + u[:, 1] * v[:, 1]))
    Ba, Bb = _basis(ja), _basis(jb)

    def res(p):
        a, b = _sph(Ba, p[0], p[1]), _sph(Bb, p[2], p[3])
        return (np.einsum('nij,j->ni', Ra, a) - _rz_apply(np.einsum('nij,j->ni', Rb, b), p[4] + p[5] * tau)).ravel()

    sol = least_squares(res, np.array([0, 0, 0, 0, d0, 0.0]), method='trf', max_nfev=MAX_NFEV)
    rms = float(np.sqrt(np.mean(sol.fun ** 2)))
    sol = least_squares(res, sol.x, loss='soft_l1', f_scale=max(2.0 * rms, 1e-5), method='trf', max_nfev=MAX_NFEV)
    p = sol.x
    return _sph(Ba, p[0], p[1]), _sph(Bb, p[2], p[3]), p[4], p[5]


# ------------------------------------------------------------------ hinge

def _hinge_residual(gyr_a: np.ndarray, gyr_b: np.ndarray, ja: np.ndarray, jb: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.cross(gyr_a, ja), axis=1) - np.linalg.norm(np.cross(gyr_b, jb), axis=1)


def _hinge_fit(ga: np.ndarray, gb: np.ndarray, ja0: np.ndarray, jb0: np.ndarray, loss: str = 'linear',
               f_scale: float = 1.0):
    Ba, Bb = _basis(ja0), _basis(jb0)

    def res(p):
        return _hinge_residual(ga, gb, _sph(Ba, p[0], p[1]), _sph(Bb, p[2], p[3]))

    sol = least_squares(res, np.zeros(4), loss=loss, f_scale=f_scale, method='trf', max_nfev=MAX_NFEV)
    p = sol.x
    return _sph(Ba, p[0], p[1]), _sph(Bb, p[2], p[3]), sol


def _hinge_starts(ga: np.ndarray, gb: np.ndarray, m: int = 400, k: int = 4) -> list:
    """The best k distinct direction pairs of the hinge cost on a grid (one matrix product)."""
    D = _fibonacci_hemisphere(m)
    na, nb = np.sum(ga ** 2, axis=1, keepdims=True), np.sum(gb ** 2, axis=1, keepdims=True)
    A = np.sqrt(np.clip(na - (ga @ D.T) ** 2, 0.0, None))
    B = np.sqrt(np.clip(nb - (gb @ D.T) ** 2, 0.0, None))
    C = np.sum(A ** 2, axis=0)[:, None] + np.sum(B ** 2, axis=0)[None, :] - 2.0 * (A.T @ B)
    order = np.argsort(C, axis=None)
    picked: list = []
    cos_sep = math.cos(math.radians(20.0))
    for flat in order[:20000]:
        i, j = divmod(int(flat), m)
        if all(abs(D[i] @ D[pi]) < cos_sep or abs(D[j] @ D[pj]) < cos_sep for pi, pj in picked):
            picked.append((i, j))
            if len(picked) == k:
                break
    return [(D[i], D[j]) for i, j in picked]


def _hinge_sign(gyr_a: np.ndarray, gyr_b: np.ndarray, acc_a: np.ndarray, acc_b: np.ndarray,
                ja: np.ndarray, jb: np.ndarray, rate: float, skip: Optional[np.ndarray] = None) -> tuple[float, str]:
    """+1 or -1 for jb so that it points as ja does, and a note when undecided.

    Gyro test: with consistent signs the gyro parts perpendicular to the axis,
    as complex numbers z in right-handed bases of each sensor's plane, satisfy
    z_b = exp(i(phi + c)) z_a where phi' = (g_b.j_b - g_a.j_a) (the joint rate);
    with jb flipped they do not (unless A turns only about one axis
    perpendicular to the hinge). Compared per 2 s window (the offset c free, so
    gyro bias drift does not matter). Gravity test: (R_a j_a)_z = (R_b j_b)_z
    exactly, seen in the low-passed accelerometers (without the rows whose low-pass reaches a
    ``skip`` row: a clipped accelerometer's)."""
    Ba, Bb = _basis(ja), _basis(jb)
    za = gyr_a @ Ba[:, 1] + 1j * (gyr_a @ Ba[:, 2])
    wa = gyr_a @ ja
    zb = gyr_b @ Bb[:, 1] + 1j * (gyr_b @ Bb[:, 2])
    wb = gyr_b @ jb
    win = max(4, int(2.0 * rate))
    scores = []
    for s in (1.0, -1.0):
        zs = zb if s > 0 else np.conj(zb)
        phi = np.cumsum(s * wb - wa) / rate
        pred = np.exp(1j * phi) * za
        num = den = 0.0
        for k in range(0, len(za) - win // 2, win):
            sl = slice(k, k + win)
            e = np.sum(np.abs(zs[sl]) ** 2) + np.sum(np.abs(pred[sl]) ** 2)
            num += e - 2.0 * abs(np.sum(zs[sl] * np.conj(pred[sl])))
            den += e
        scores.append(num / den if den > 0 else 1.0)
    gyro_vote = scores[1] - scores[0]  # > 0: consistent as estimated
    k = max(1, int(0.5 * rate))
    kern = np.ones(k) / k
    pa = np.convolve(acc_a @ ja, kern, mode='same')
    pb = np.convolve(acc_b @ jb, kern, mode='same')
    clear = _clear_of(skip, k)
    if clear is None:
        grav_vote = float(np.mean(pa * pb)) / 9.81 ** 2  # ~ mean (vertical part of the axis)^2, signed
    else:
        grav_vote = float(np.mean(pa[clear] * pb[clear])) / 9.81 ** 2 if clear.any() else 0.0
    if abs(gyro_vote) >= 0.2 and abs(gyro_vote) >= 5 * abs(grav_vote):
        return (1.0 if gyro_vote > 0 else -1.0), ''
    if abs(grav_vote) >= 0.02:
        return (1.0 if grav_vote > 0 else -1.0), ''
    if abs(gyro_vote) >= 0.05:
        return (1.0 if gyro_vote > 0 else -1.0), ''
    return 1.0, 'the sign of axis_b relative to axis_a was not observable (axis sign may be flipped)'


def _canonical(v: np.ndarray) -> float:
    """+1 or -1: the sign that makes the largest component of v positive."""
    return 1.0 if v[int(np.argmax(np.abs(v)))] >= 0 else -1.0


def estimate_hinge_axes(gyr_a, gyr_b, acc_a, acc_b, rate_hz, quat_a=None, quat_b=None, *,
                        t0: float = 0.0, refine: bool = True, acc_skipped_a=None, acc_skipped_b=None) -> AxisEstimate:
    """Hinge axis in sensor A and in sensor B from the gyros, refined with the orientations.

    ``quat_a``/``quat_b``: (n, 4) x, y, z, w sensor -> world from 6D or 9D
    filters (each may have its own heading); None: VQF 6D from the gyros and
    accelerometers here. ``refine=False``: the gyro cost only (no orientation,
    no long axes; the sign by convention). ``t0``: time (s) of the first
    sample, for the time span in messages. Non-finite rows are left out. ValueError for
    arrays of the wrong shape or a bad rate (settings); every other problem is
    an estimate with ok=False. ``acc_skipped_a``/``_b``: (n,) rows whose accelerometer
    reading was skipped (clipped, core.saturation; FusedMethod's ``accel_skipped``): not in
    the 6D orientations made here, the gravity sign test or the joint position (the module's
    note on clipped samples).
    """
    inp = _Inputs.check(gyr_a, gyr_b, acc_a, acc_b, rate_hz, quat_a, quat_b, t0, acc_skipped_a, acc_skipped_b)
    ga, gb, fa, fb, rate, good, idx, span = inp.ga, inp.gb, inp.fa, inp.fb, inp.rate, inp.good, inp.idx, inp.span
    if idx.size < MIN_SAMPLES:
        return _fail('hinge', 'few_samples', f'too few samples {_where(span)} ({idx.size} finite, need {MIN_SAMPLES})',
                     span)
    use = _stride(idx)
    sa, sb = ga[use], gb[use]
    if not np.any(np.linalg.norm(sa, axis=1) > 1e-6) or not np.any(np.linalg.norm(sb, axis=1) > 1e-6):
        return _fail('hinge', 'no_rotation', f'too little motion {_where(span)} (no rotation seen)', span)
    best = None
    for ja0, jb0 in _hinge_starts(sa, sb):
        ja, jb, sol = _hinge_fit(sa, sb, ja0, jb0)
        if best is None or sol.cost < best[2].cost:
            best = (ja, jb, sol)
    ja, jb, sol = best
    rms = float(np.sqrt(np.mean(sol.fun ** 2)))
    if rms > 0:  # once more with a robust loss around the fit (soft tissue, spikes)
        ja, jb, sol = _hinge_fit(sa, sb, ja, jb, loss='soft_l1', f_scale=max(2.0 * rms, 1e-4))
    Ba, Bb = _basis(ja), _basis(jb)
    J = _numeric_jacobian(lambda p: _hinge_residual(sa, sb, _sph(Ba, p[0], p[1]), _sph(Bb, p[2], p[3])), 4)
    res = _hinge_residual(sa, sb, ja, jb)
    rms = float(np.sqrt(np.mean(res ** 2)))
    excitation, _ = _excitation(J, 4, HINGE_FULL_SENSITIVITY)
    s, note = _hinge_sign(ga[idx], gb[idx], fa[idx], fb[idx], ja, jb, rate, None if inp.skip is None else inp.skip[idx])
    jb = s * jb
    extra: dict = {}
    sign = None
    rate_rms = float(np.sqrt(np.mean(np.sum(np.vstack([sa, sb]) ** 2, axis=1))))
    misfit = (rms / max(rate_rms, 1e-9), MAX_MISFIT['hinge'], 'RMS residual / RMS rate')
    if refine:
        Ra, Rb = inp.rotations()
        ja, jb, d0, d1 = _hinge_orientation_fit(Ra[use], Rb[use], inp.tau(use), ja, jb)
        rms = float(np.sqrt(np.mean(_hinge_residual(sa, sb, ja, jb) ** 2)))
        u = np.einsum('nij,j->ni', Ra[use], ja)
        v = _rz_apply(np.einsum('nij,j->ni', Rb[use], jb), d0 + d1 * inp.tau(use))
        apart = np.degrees(np.arccos(np.clip(np.sum(u * v, axis=1), -1.0, 1.0)))
        misfit = (float(np.sqrt(np.mean(apart ** 2))), MAX_HINGE_AXIS_MISFIT_DEG, 'RMS angle between the world axes, deg')
        # positive flexion as the elbow's: x_a x x_b = sin(angle) j, with the long axes from
        # the hinge's position seen from each sensor (sensor A proximal of it, B distal)
        R_ab = _relative(Ra, Rb, d0 + d1 * inp.tau(np.arange(len(ga))))
        seg = _longest_run(good)
        (Ga, sfa), (Gb, sfb) = _lever_terms(ga[seg], fa[seg], rate), _lever_terms(gb[seg], fb[seg], rate)
        keep = _lever_rows(inp, seg, rate)
        o_a, o_b, cov = _joint_centre(Ga[keep], sfa[keep], Gb[keep], sfb[keep], R_ab[seg][keep])
        x_a, x_b = o_a - (o_a @ ja) * ja, -(o_b - (o_b @ jb) * jb)
        extra['heading_offset'] = float(math.remainder(d0, 2 * math.pi))
        excitation = max(excitation, _hinge_orientation_excitation(Ra[use], Rb[use], inp.tau(use), ja, jb, d0, d1))
        Pa, Pb = np.eye(3) - np.outer(ja, ja), np.eye(3) - np.outer(jb, jb)
        if _seen(o_a, cov[:3, :3], Pa) and _seen(o_b, cov[3:, 3:], Pb):
            x_a, x_b = _unit(x_a), _unit(x_b)
            sign = 1.0 if float(np.mean(np.cross(x_a, np.einsum('nij,j->ni', R_ab[idx], x_b)) @ ja)) >= 0 else -1.0
            extra.update(long_axis_a=x_a, long_axis_b=x_b)
    extra['signs_observed'] = sign is not None and not note
    if sign is None:
        sign = _canonical(ja)
        note = '; '.join(x for x in (note, 'hinge sign by convention (largest component of axis_a positive): '
                                     'the joint position was not seen') if x)
    ja, jb = _unit(sign * ja), _unit(sign * jb)
    return _verdict('hinge', ja, jb, rms, excitation, span, note, misfit=misfit, **extra)


STILL_PARENT_TILT_DEG = 10.0
"""deg: a hinge's parent whose vertical (seen in its own frame) stays within this RMS of its mean
is a still parent (a pendulum's frame): its axis in its own horizontal plane is not observable."""
CHILD_AXIS_SHARE = 0.9
"""The share of the child's squared gyro rates about one axis that makes that axis its hinge axis
(``hinge_axes_still_parent``)."""
CHILD_AXIS_MIN_RATE = 0.2
"""rad/s: the child's RMS rate about that axis needed to take it."""


def hinge_axes_still_parent(gyr_b, quat_a, quat_b, delta=None, axis_b_hint=None, *, t0: float = 0.0,
                            rate_hz: float = 100.0, acc_a=None, acc_b=None, mag_a=None, mag_b=None,
                            acc_skipped_a=None, acc_skipped_b=None) -> AxisEstimate:
    """Hinge axes where the parent A hardly turns (a pendulum's frame): B's axis from B's own
    rotation, A's from it and the relative orientation, ``j_a = mean R_a^T Rz(delta) R_b j_b``.

    With A still, any axis in A's horizontal plane fits the data with another heading offset
    (``estimate_hinge_axes``' excitation stays low, and its best fit moves from span to span).
    What is observable is B's axis (B turns about it) and the axis' tilt; the axis within A's
    horizontal plane is a choice that fixes the relative heading: ``delta`` (rad, per row or
    one number; None: 0, the 6D frames' own relative heading) is the relative heading taken
    as right over these rows (the magnetometers' where the field is clean, a known start
    posture's). Kept constant, the choice gives a constant heading offset (zero when ``delta``
    was right), and the constraint then follows the 6D frames' drift with it.
    ``gyr_b`` (n, 3) rad/s, quaternions (n, 4) x, y, z, w sensor -> world (6D frames);
    ``axis_b_hint``: the sign to give B's axis (the hinge estimate's). ok=False (and the message
    why) when A tilts more than ``STILL_PARENT_TILT_DEG`` RMS, or B does not turn about one axis
    (``CHILD_AXIS_SHARE``, ``CHILD_AXIS_MIN_RATE``), or the rows' axes disagree.

    With both sensors' accelerometers (and fields, (n, 3) each; rows with a NaN field leave the
    field out): a rigid hinge's axis sees the same part of gravity and of the field from both
    sides, and the parent's slight sway changes both sides' parts alike (``_axis_from_parts``);
    no 6D tilt (nor its lag) in it. With the fields, that axis replaces the heading's choice
    where within ``INVARIANT_AGREE_DEG`` of it; without, where its heading's standard error is
    at most ``SWAY_MAX_SD_DEG`` (the sway alone observes it then). Pendulum stand-ins
    (benchmarks/constraint.py, 1-3 deg of sway, 2026-12-15): A's axis 0.1-1.1 deg off with or
    without the fields, accelerometer offsets of 0.3 m/s^2 or none; the means alone (before)
    0.01-0.3 deg clean but 0.6-4.4 with those offsets, the 6D heading differences 1.7-3.5, the
    refused fit's heading 3-51 deg. ``acc_skipped_a``/``_b``: rows whose accelerometer was skipped
    (clipped: the module's note): not in gravity's parts."""
    rate = _rate(rate_hz)
    gb = _rows(gyr_b, 'gyr_b', None)
    n = len(gb)
    qa, qb = _quats(quat_a, 'quat_a', n), _quats(quat_b, 'quat_b', n)
    d = np.zeros(n) if delta is None else np.broadcast_to(np.asarray(delta, float), (n,))
    good = np.all(np.isfinite(np.hstack([gb, qa, qb, d[:, None]])), axis=1)
    good &= (np.linalg.norm(np.nan_to_num(qa), axis=1) > 0.5) & (np.linalg.norm(np.nan_to_num(qb), axis=1) > 0.5)
    idx = np.flatnonzero(good)
    span = _span(float(t0), rate, idx, n)
    if idx.size < MIN_SAMPLES:
        return _fail('hinge', 'few_samples', f'too few samples {_where(span)} ({idx.size} finite, need {MIN_SAMPLES})',
                     span)
    Ra = Rotation.from_quat(qa[idx]).as_matrix()
    Rb = Rotation.from_quat(qb[idx]).as_matrix()
    up = _unit(Ra[:, 2, :])  # the world vertical in A's frame
    tilt = np.degrees(np.arccos(np.clip(up @ _unit(np.mean(up, axis=0)), -1.0, 1.0)))
    tilt_rms = float(np.sqrt(np.mean(tilt ** 2)))
    if tilt_rms > STILL_PARENT_TILT_DEG:
        return _fail('hinge', 'parent_turns', f'the parent turns {_where(span)} (its vertical {tilt_rms:.1f} deg '
                     f'RMS from its mean > {STILL_PARENT_TILT_DEG:g}): not a still parent', span)
    g = gb[idx]
    w, V = np.linalg.eigh(g.T @ g / len(g))
    jb = V[:, -1]
    share = float(w[-1] / max(float(np.sum(w)), 1e-18))
    if share < CHILD_AXIS_SHARE or math.sqrt(max(float(w[-1]), 0.0)) < CHILD_AXIS_MIN_RATE:
        return _fail('hinge', 'child_axes', f'the child does not turn about one axis {_where(span)} '
                     f'(share {share:.2f} '
                     f'< {CHILD_AXIS_SHARE:g} or RMS rate {math.sqrt(max(float(w[-1]), 0.0)):.2f} < '
                     f'{CHILD_AXIS_MIN_RATE:g} rad/s)', span)
    if axis_b_hint is not None and float(np.asarray(axis_b_hint, float) @ jb) < 0:
        jb = -jb
    world_b = _rz_apply(np.einsum('nij,j->ni', Rb, jb), d[idx])
    m = np.mean(np.einsum('nji,nj->ni', Ra, world_b), axis=0)  # R_a^T Rz(delta) R_b j_b, averaged
    agree = float(np.linalg.norm(m))
    if agree < 0.9:
        return _fail('hinge', 'axis_moves', f'the axis seen from A moves {_where(span)} '
                     f'(mean length {agree:.2f} < 0.9)', span)
    ja = m / agree
    how = 'the relative heading taken as right there'
    if acc_a is not None and acc_b is not None:
        mags = [None if x is None else _rows(x, nm, n)[idx] for x, nm in ((mag_a, 'mag_a'), (mag_b, 'mag_b'))]
        fa, fb = _rows(acc_a, 'acc_a', n), _rows(acc_b, 'acc_b', n)
        skip = [_skipped(x, nm, n) for x, nm in ((acc_skipped_a, 'acc_skipped_a'), (acc_skipped_b, 'acc_skipped_b'))]
        if any(x is not None for x in skip):  # (a row is left out where either is: NaN)
            either = np.any([x for x in skip if x is not None], axis=0)
            fa, fb = np.where(either[:, None], np.nan, fa), np.where(either[:, None], np.nan, fb)
        got = _axis_from_parts(jb, ja, fa[idx], fb[idx], *mags, rate, _unit(np.mean(up, axis=0)))
        if got is not None:
            axis, sd, field = got
            near = math.degrees(math.acos(min(1.0, float(axis @ ja)))) <= INVARIANT_AGREE_DEG
            if (field and near) or (not field and sd <= SWAY_MAX_SD_DEG):
                ja = axis
                how = ("the field's and gravity's parts along the axis and their" if field
                       else "gravity's part along the axis and its") \
                    + f" change with the parent's sway (heading standard error {sd:.2g} deg)"
    note = f'the parent hardly turns {_where(span)} (tilt {tilt_rms:.1f} deg RMS): axis_a from axis_b and {how}'
    return AxisEstimate(ja, jb, 0.0, 0.0, True, note, float(span[0]), float(span[1]), 'hinge')


INVARIANT_AGREE_DEG = 10.0
"""deg: the axis from the field's and gravity's parts along it is taken where it is this close to
the one from the relative heading (which picks it where the parts leave two solutions)."""
ACC_OFFSET = 0.3
"""m/s^2: the accelerometers' offsets assumed where gravity's part along a still parent's axis is
weighed (a consumer IMU's, uncalibrated: 0.1-0.3): what the mean readings can tell of it."""
FIELD_ERROR = 0.5e-6
"""tesla: the magnetometers' calibration error assumed for the field's part along the axis."""
SWAY_BLOCK = 0.5
"""s: the readings' means over blocks this long carry the parent's sway (``_axis_from_parts``)."""
SWAY_MAX_SD_DEG = 10.0
"""deg: without a clean field, A's axis from gravity's part and the parent's sway is taken where the
standard error of its heading in A's frame is at most this (a parent that does not sway at all
leaves it unobserved; the refused fit's heading, the alternative, was 3-51 deg off on pendulum
stand-ins whose sway gave 1-4 deg)."""


def _axis_from_parts(jb, ja_hint, fa, fb, ma, mb, rate: float, up) -> Optional[tuple[np.ndarray, float, bool]]:
    """A still parent's hinge axis j from what the two sensors see alike of it: a rigid hinge's
    axis has the same part of gravity and of the field from both sides (j . f_a = j_b . f_b,
    j . m_a = j_b . m_b; B's centripetal and tangential accelerations are perpendicular to it).
    The means of these give two equations (gravity's bent by the accelerometers' offsets,
    ``ACC_OFFSET``: 0.3 m/s^2 is 1.8 deg of tilt, which the field's dip turns into up to 2 x that
    of heading); their changes over time (block means of ``SWAY_BLOCK`` s less their mean: the
    parent's slight sway, which turns A's readings and B's axis alike) are not bent by constant
    offsets and see the axis from the directions A sways about. Weighted least squares on the
    unit sphere, each group's weight from its own residual; ``ma``/``mb`` None or not finite:
    gravity alone. (j, standard error of j's heading about A's vertical ``up`` (deg), whether
    the field was used), or None where the rows are too few, it does not converge or nothing
    observes the heading (a parent whose readings do not sway at all, no field: one equation)."""
    ok = np.all(np.isfinite(np.hstack([fa, fb])), axis=1)
    field = ma is not None and mb is not None
    if field:
        okm = ok & np.all(np.isfinite(np.hstack([ma, mb])), axis=1)
        field = int(okm.sum()) >= MIN_SAMPLES
        ok = okm if field else ok
    if int(ok.sum()) < MIN_SAMPLES:
        return None
    w = max(1, int(round(SWAY_BLOCK * rate)))
    m = int(ok.sum()) // w

    def blocks(x: np.ndarray) -> np.ndarray:
        x = x[ok]
        return x[:m * w].reshape(m, w, -1).mean(axis=1) if m >= 3 else x[:0]

    groups = []  # (rows, right-hand sides, sigma, fixed sigma)
    pairs = [(fa, fb, ACC_OFFSET, 0.02)] + ([(ma, mb, FIELD_ERROR, 0.05e-6)] if field else [])
    for xa, xb, mean_sd, sway_sd in pairs:
        groups.append((np.mean(xa[ok], axis=0)[None], np.array([float(np.mean(xb[ok] @ jb))]), mean_sd, True))
        Xa, cb = blocks(xa), blocks(xb) @ jb
        if len(Xa):
            groups.append((Xa - Xa.mean(axis=0), cb - cb.mean(), sway_sd, False))
    hint = _unit(np.asarray(ja_hint, float))
    A0 = np.vstack([g[0] / g[2] for g in groups])
    y0 = np.concatenate([g[1] / g[2] for g in groups])
    free = np.linalg.lstsq(A0, y0, rcond=None)[0]
    starts = [hint] + ([_unit(free)] if np.all(np.isfinite(free)) and np.linalg.norm(free) > 0.1 else [])
    best = None
    for _ in range(2):  # the sway groups' weights from their own residuals, once
        A = np.vstack([g[0] / g[2] for g in groups])
        y = np.concatenate([g[1] / g[2] for g in groups])
        for j0 in starts:
            B = _basis(j0)
            fit = least_squares(lambda p, B=B: A @ _unit(B[:, 0] + B[:, 1] * p[0] + B[:, 2] * p[1]) - y, [0.0, 0.0])
            if fit.success and (best is None or fit.cost < best[1]):
                best = (_unit(B[:, 0] + B[:, 1] * fit.x[0] + B[:, 2] * fit.x[1]), fit.cost)
        if best is None:
            return None
        j = best[0]
        starts, best = [j], None
        groups = [g if g[3] else (g[0], g[1], max(g[2], float(np.sqrt(np.mean((g[0] @ j - g[1]) ** 2)))), True)
                  for g in groups]
    A = np.vstack([g[0] / g[2] for g in groups])
    T = _basis(j)[:, 1:]
    cov = np.linalg.pinv((A @ T).T @ (A @ T))
    h = np.cross(up, j)
    size = float(np.linalg.norm(h))
    if size < 0.1:  # an axis about vertical: no heading of it to speak of
        return None
    hc = T.T @ (h / size)
    sv, vt = np.linalg.svd(A @ T)[1:]
    if np.any(np.abs(vt[sv <= 1e-9 * max(float(sv[0]), 1e-300)] @ hc) > 1e-6):
        return None  # the heading not observed at all (one equation, no sway): pinv would say 0 deg
    sd = math.degrees(math.sqrt(max(0.0, float(hc @ cov @ hc))) / size)
    return (j, sd, field) if np.all(np.isfinite(j)) and math.isfinite(sd) else None


def _numeric_jacobian(f, m: int, h: float = 1e-6) -> np.ndarray:
    cols = []
    for i in range(m):
        p = np.zeros(m)
        p[i] = h
        cols.append((f(p) - f(-p)) / (2 * h))
    return np.column_stack(cols)


def _verdict(joint: str, ja, jb, rms: float, excitation: float, span, note: str = '',
             misfit: Optional[tuple[float, float, str]] = None, **extra) -> AxisEstimate:
    """The estimate, or ok=False when not finite, too little excited or a misfit
    (``misfit``: (value, limit, what it is); None: the RMS residual against MAX_MISFIT)."""
    if not (np.all(np.isfinite(ja)) and np.all(np.isfinite(jb)) and math.isfinite(rms)):
        return _fail(joint, 'no_finite', f'no finite estimate {_where(span)}', span, **extra)
    if excitation < MIN_EXCITATION:
        msg = f'too little motion {_where(span)} (excitation {excitation:.2f} < {MIN_EXCITATION:g}): {ADVICE[joint]}'
        return _fail(joint, 'little_motion', msg, span, (ja, jb), rms, excitation, **extra)
    value, limit, what = (rms, MAX_MISFIT[joint], 'RMS residual') if misfit is None else misfit
    if value > limit:
        return _fail(joint, 'misfit', f'the motion {_where(span)} does not fit a {joint} joint ({what} '
                     f'{value:.3g} > {limit:g})', span, (ja, jb), rms, excitation, **extra)
    return AxisEstimate(ja, jb, rms, excitation, True, note, float(span[0]), float(span[1]), joint, **extra)


# ------------------------------------------------------------------ elbow (2-DoF)

def _rz_apply(v: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Rows of v (n, 3) turned about world z by delta (n,)."""
    c, s = np.cos(delta), np.sin(delta)
    return np.column_stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1], v[:, 2]])


def _six_d(gyr: np.ndarray, acc: np.ndarray, rate: float) -> np.ndarray:
    """VQF 6D (no magnetometer) orientations, (n, 4) x, y, z, w."""
    import vqf  # runtime dependency of the package (core.orientation)
    out = vqf.offlineVQF(np.ascontiguousarray(gyr, dtype=float), np.ascontiguousarray(acc, dtype=float),
                         None, 1.0 / rate)
    q = out['quat6D']
    return np.column_stack([q[:, 1], q[:, 2], q[:, 3], q[:, 0]])


def _elbow_als(Ra: np.ndarray, Rb: np.ndarray, delta: float, j2: np.ndarray, iters: int = 12):
    """Alternating smallest eigenvectors of sum (j1^T M_k j2)^2, M_k = Ra^T Rz(delta) Rb."""
    c, s = math.cos(delta), math.sin(delta)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    M = np.einsum('nji,jk,nkl->nil', Ra, Rz, Rb)
    j1 = None
    for _ in range(iters):
        v = M @ j2
        j1 = np.linalg.eigh(v.T @ v)[1][:, 0]
        u = np.einsum('nji,j->ni', M, j1)
        j2 = np.linalg.eigh(u.T @ u)[1][:, 0]
    r = np.einsum('i,nij,j->n', j1, M, j2)
    return float(np.mean(r ** 2)), j1, j2


def _elbow_residual(Ra, Rb, tau, j1, j2, d0, d1, c):
    u = np.einsum('nij,j->ni', Ra, j1)
    v = _rz_apply(np.einsum('nij,j->ni', Rb, j2), d0 + d1 * tau)
    return np.sum(u * v, axis=1) - c


def _dsph(B: np.ndarray, theta: float, phi: float) -> np.ndarray:
    """(3, 2) derivatives of ``_sph`` by theta and phi."""
    st, ct, sp, cp = math.sin(theta), math.cos(theta), math.sin(phi), math.cos(phi)
    return B @ np.array([[-st * cp, -ct * sp], [-st * sp, ct * cp], [ct, 0.0]])


def _elbow_jac(Ra, Rb, tau, B1, B2):
    """Jacobian of the elbow residuals by (theta1, phi1, theta2, phi2, delta0, delta1, c)."""
    def jac(p):
        delta = p[4] + p[5] * tau
        u = np.einsum('nij,j->ni', Ra, _sph(B1, p[0], p[1]))
        v = _rz_apply(np.einsum('nij,j->ni', Rb, _sph(B2, p[2], p[3])), delta)
        g1 = np.einsum('nji,nj->ni', Ra, v) @ _dsph(B1, p[0], p[1])
        g2 = np.einsum('nji,nj->ni', Rb, _rz_apply(u, -delta)) @ _dsph(B2, p[2], p[3])
        dd = u[:, 1] * v[:, 0] - u[:, 0] * v[:, 1]
        return np.column_stack([g1, g2, dd, dd * tau, -np.ones(len(tau))])
    return jac


def _elbow_fit(Ra, Rb, tau, j1, j2, d0, d1=0.0, c=0.0, weights=None, prior=0.0):
    """Least squares of the elbow residuals (rows weighted by ``weights``), plus ``prior`` * c
    as one more row (the axes' angle near 90 deg, ``CARRY_PRIOR``; 0: none)."""
    B1, B2 = _basis(j1), _basis(j2)
    sw = np.ones(len(tau)) if weights is None else np.sqrt(weights)
    jac0 = _elbow_jac(Ra, Rb, tau, B1, B2)
    prior_row = np.array([[0, 0, 0, 0, 0, 0, prior]], float)

    def res(p):
        r = sw * _elbow_residual(Ra, Rb, tau, _sph(B1, p[0], p[1]), _sph(B2, p[2], p[3]), p[4], p[5], p[6])
        return np.append(r, prior * p[6]) if prior else r

    def jac(p):
        J = sw[:, None] * jac0(p)
        return np.vstack([J, prior_row]) if prior else J

    sol = least_squares(res, np.array([0, 0, 0, 0, d0, d1, c], float), jac=jac, method='trf', max_nfev=MAX_NFEV)
    p = sol.x
    return _sph(B1, p[0], p[1]), _sph(B2, p[2], p[3]), p[4], p[5], p[6], sol


def _relative(Ra: np.ndarray, Rb: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """(n, 3, 3) B's frame in A's: R_a^T Rz(delta) R_b (delta: B's heading in A's world)."""
    cz, sz = np.cos(delta), np.sin(delta)
    Rz = np.zeros((len(delta), 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = cz, -sz, sz, cz, 1.0
    return np.swapaxes(Ra, 1, 2) @ Rz @ Rb


def _skew(w: np.ndarray) -> np.ndarray:
    """(n, 3, 3) cross-product matrices of rows w (n, 3)."""
    z = np.zeros(len(w))
    return np.stack([np.stack([z, -w[:, 2], w[:, 1]], -1), np.stack([w[:, 2], z, -w[:, 0]], -1),
                     np.stack([-w[:, 1], w[:, 0], z], -1)], -2)


CENTRE_WINDOW = 0.8
"""s: Savitzky-Golay window smoothing gyros (and giving their derivative) and accelerometers
for the joint positions (soft-tissue wobble, up to a few Hz, is mostly faster than the segments' motion;
the positions only decide signs and the flexion zero)."""


def _lever_window(rate: float, n: int) -> int:
    """The Savitzky-Golay window (samples, odd) of ``_lever_terms`` over n rows."""
    win = max(5, int(round(CENTRE_WINDOW * rate)) | 1)
    if win > n:
        win = max(3, (n - 1) | 1 if n % 2 == 0 else n)
    return win


def _lever_terms(gyr: np.ndarray, acc: np.ndarray, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """(G (n, 3, 3), smoothed specific force (n, 3)): the specific force at a point o fixed
    on the sensor's segment is f + G o, G = [w']x + [w]x^2."""
    win = _lever_window(rate, len(gyr))
    g = savgol_filter(gyr, win, 2, axis=0)
    dg = savgol_filter(gyr, win, 2, deriv=1, delta=1.0 / rate, axis=0)
    S = _skew(g)
    return _skew(dg) + S @ S, savgol_filter(acc, win, 2, axis=0)


def _lever_rows(inp: _Inputs, seg: slice, rate: float):
    """The rows of ``_lever_terms`` over ``seg`` the joint position is fitted from: all (a slice)
    where no accelerometer was skipped, else those whose smoothing window holds no skipped row
    of either sensor (a clipped reading is not the specific force, and the window spreads it);
    none where fewer than ``MIN_SAMPLES`` are left (the joint position then not seen)."""
    skip = inp.skip
    if skip is None or not skip[seg].any():
        return slice(None)
    keep = _clear_of(skip[seg], _lever_window(rate, len(skip[seg])) // 2)
    return keep if int(keep.sum()) >= MIN_SAMPLES else np.zeros(len(keep), dtype=bool)  # (too few: not seen)


def _joint_centre(Ga, fa, Gb, fb, R_ab):
    """Elbow position (m) seen from sensor A and from sensor B (in their frames).

    The elbow's acceleration is the same seen from both sensors:
    f_a + G_a o_a = R_ab (f_b + G_b o_b) (Seel et al. 2012, in vector form with the
    relative orientation): linear least squares."""
    if not len(Ga):  # (every row near a clipped reading: ``_lever_rows``)
        return np.zeros(3), np.zeros(3), np.full((6, 6), np.inf)
    A = np.concatenate([Ga, -R_ab @ Gb], axis=2).reshape(-1, 6)
    y = (np.einsum('nij,nj->ni', R_ab, fb) - fa).reshape(-1)
    sol, *_ = np.linalg.lstsq(A, y, rcond=None)
    if not np.all(np.isfinite(sol)):
        return np.zeros(3), np.zeros(3), np.full((6, 6), np.inf)
    r = A @ sol - y
    sigma2 = float(r @ r) / max(len(y) - 6, 1)
    try:
        cov = sigma2 * np.linalg.pinv(A.T @ A)
    except np.linalg.LinAlgError:
        cov = np.full((6, 6), np.inf)
    return sol[:3], sol[3:], cov


def _seen(v: np.ndarray, cov: np.ndarray, P: np.ndarray) -> bool:
    """The part P v of a joint position is long enough (MIN_LEVER) and 3 standard errors clear of 0.
    (Samples are correlated, so the standard error is a lower bound; 3 of them keep it safe.)"""
    w = P @ v
    sd = math.sqrt(max(float(np.trace(P @ cov @ P.T)), 0.0)) if np.all(np.isfinite(cov)) else math.inf
    return float(np.linalg.norm(w)) >= max(MIN_LEVER, 3.0 * sd)


def _fixed_point(G, f, R) -> tuple[np.ndarray, float]:
    """A point fixed in the world (the shoulder of a still trunk) seen from a sensor:
    f + G o = R^T (0, 0, g). Returns (o, share of the specific force's variance the fit explains)."""
    y = (np.einsum('nji,j->ni', R, np.array([0.0, 0.0, 9.80665])) - f)
    if not len(G):
        return np.zeros(3), 0.0
    A = G.reshape(-1, 3)
    sol, *_ = np.linalg.lstsq(A, y.reshape(-1), rcond=None)
    if not np.all(np.isfinite(sol)):
        return np.zeros(3), 0.0
    r = A @ sol - y.reshape(-1)
    var = float(np.sum((y - y.mean(axis=0)) ** 2))
    return sol, (1.0 - float(np.sum(r ** 2)) / var) if var > 0 else 0.0


def estimate_elbow_axes(gyr_a, gyr_b, acc_a, acc_b, rate_hz, quat_a=None, quat_b=None, *,
                        t0: float = 0.0, acc_skipped_a=None, acc_skipped_b=None) -> AxisEstimate:
    """Elbow flexion axis in the upper-arm sensor A and pronation axis in the forearm sensor B.

    ``quat_a``/``quat_b``: (n, 4) x, y, z, w sensor -> world from 6D or 9D
    filters (each may have its own heading); None: VQF 6D from the gyros and
    accelerometers here. ``t0``: time (s) of the first sample, for messages.
    Non-finite rows are left out. ValueError for arrays of the wrong shape or a
    bad rate; every other problem is an estimate with ok=False. ``acc_skipped_a``/``_b``: as
    ``estimate_hinge_axes``' (the module's note on clipped samples).
    """
    inp = _Inputs.check(gyr_a, gyr_b, acc_a, acc_b, rate_hz, quat_a, quat_b, t0, acc_skipped_a, acc_skipped_b)
    ga, gb, fa, fb, rate, good, idx, span = inp.ga, inp.gb, inp.fa, inp.fb, inp.rate, inp.good, inp.idx, inp.span
    n = len(ga)
    if idx.size < MIN_SAMPLES:
        return _fail('elbow', 'few_samples', f'too few samples {_where(span)} ({idx.size} finite, need {MIN_SAMPLES})',
                     span)
    Ra_all, Rb_all = inp.rotations()
    use = _stride(idx)
    Ra, Rb = Ra_all[use], Rb_all[use]
    tau = inp.tau(use)
    rel = Rotation.from_matrix(np.swapaxes(Ra, 1, 2) @ Rb)
    spread = float(np.sqrt(np.mean((rel.mean().inv() * rel).magnitude() ** 2)))
    if spread < MIN_JOINT_MOTION:
        return _fail('elbow', 'little_motion', f'too little motion {_where(span)} (the joint turned '
                     f'{math.degrees(spread):.1f} deg RMS): {ADVICE["elbow"]}', span)
    starts = []
    for d in np.radians(np.arange(0.0, 360.0, 30.0)):
        for e in np.eye(3):
            starts.append((*_elbow_als(Ra, Rb, d, e), d))
    starts.sort(key=lambda s: s[0])
    best = None
    for cost0, j1, j2, d in starts[:4]:
        fit = _elbow_fit(Ra, Rb, tau, j1, j2, d)
        if best is None or fit[5].cost < best[5].cost:
            best = fit
    j1, j2, d0, d1, c, sol = best
    res = _elbow_residual(Ra, Rb, tau, j1, j2, d0, d1, c)
    rms = float(np.sqrt(np.mean(res ** 2)))
    prior = 0.0
    if rms > 0:
        # the carrying-angle prior (its weight: a row worth the whole window's residual scale
        # over CARRY_PRIOR), then soft-L1 by reweighting (the prior row stays quadratic)
        prior = math.sqrt(len(tau)) * rms / CARRY_PRIOR
        weights = None
        for _ in range(1 + ROBUST_PASSES):
            j1, j2, d0, d1, c, sol = _elbow_fit(Ra, Rb, tau, j1, j2, d0, d1, c, weights, prior)
            res = _elbow_residual(Ra, Rb, tau, j1, j2, d0, d1, c)
            weights = 1.0 / np.sqrt(1.0 + (res / max(2.0 * rms, 1e-5)) ** 2)
    rms = float(np.sqrt(np.mean(res ** 2)))
    J = _elbow_jac(Ra, Rb, tau, _basis(j1), _basis(j2))(np.array([0, 0, 0, 0, d0, d1, c], float))
    excitation, _ = _excitation(J, 4, ELBOW_FULL_SENSITIVITY)
    step = int(use[1] - use[0]) if len(use) > 1 else 1
    sd = _axis_sd(J, res, prior, int(round(SE_WINDOW * rate / step)))
    # signs from the elbow's position seen from each sensor (all samples, full rate)
    R_ab = _relative(Ra_all, Rb_all, d0 + d1 * inp.tau(np.arange(n)))
    seg = _longest_run(good)
    Ga, sfa = _lever_terms(ga[seg], fa[seg], rate)
    Gb, sfb = _lever_terms(gb[seg], fb[seg], rate)
    keep = _lever_rows(inp, seg, rate)
    Ga, sfa, Gb, sfb = Ga[keep], sfa[keep], Gb[keep], sfb[keep]
    o_a, o_b, cov = _joint_centre(Ga, sfa, Gb, sfb, R_ab[seg][keep])
    notes = []
    along_b = float(o_b @ j2)
    if _seen(o_b, cov[3:, 3:], np.outer(j2, j2)):
        s2 = -1.0 if along_b > 0 else 1.0  # the elbow lies proximal of the forearm sensor
    else:
        s2 = 1.0 if j2[0] >= 0 else -1.0
        notes.append('pronation axis sign from the sensor x axis (the elbow was not located from the '
                     "forearm sensor's accelerations: too little acceleration?)")
    j2 = s2 * j2
    # the upper arm's long axis: from the shoulder (a still point: the trunk kept still) to the
    # elbow when the shoulder fits, else from the sensor to the elbow, else the sensor's x
    o_s, fit = _fixed_point(Ga, sfa, Ra_all[seg][keep])
    humerus = (o_a - o_s) - ((o_a - o_s) @ j1) * j1
    to_elbow = o_a - (o_a @ j1) * j1
    if fit >= MIN_SHOULDER_FIT and np.linalg.norm(humerus) >= MIN_HUMERUS:
        long_a = _unit(humerus)
    elif _seen(o_a, cov[:3, :3], np.eye(3) - np.outer(j1, j1)):
        long_a = _unit(to_elbow)
    else:
        ex = np.array([1.0, 0.0, 0.0]) if abs(j1[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
        long_a = _unit(ex - (ex @ j1) * j1)
        notes.append('upper-arm long axis and flexion sign from the sensor x axis (the elbow was not '
                     "located from the upper-arm sensor's accelerations: too little acceleration?)")
    x_f = np.einsum('nij,j->ni', R_ab[idx], j2)
    if float(np.mean(np.cross(long_a, x_f) @ j1)) < 0:
        j1 = -j1
    long_a = _unit(long_a - (long_a @ j1) * j1)
    return _verdict('elbow', _unit(j1), _unit(j2), rms, excitation, span, '; '.join(notes),
                    long_axis_a=long_a, heading_offset=float(math.remainder(d0, 2 * math.pi)),
                    signs_observed=not notes, axis_sd_deg=sd)


def _axis_sd(J: np.ndarray, res: np.ndarray, prior: float, lags: int) -> Optional[tuple[float, float]]:
    """Standard errors (deg) of the elbow's two axes, each in its worse direction: the sandwich
    H^-1 G H^-1 of the least squares (H = J^T J with the prior row on c, G the residuals'
    scores with their autocorrelation over ``lags`` samples, Newey-West weights). The axes'
    columns of J are unit tangent directions (``_sph`` at its start), so the blocks are rad^2."""
    H = J.T @ J
    H[6, 6] += prior ** 2
    S = J * res[:, None]
    G = S.T @ S
    for k in range(1, min(lags, len(S) - 1) + 1):
        Gk = S[k:].T @ S[:-k]
        G += (1.0 - k / (lags + 1)) * (Gk + Gk.T)
    try:
        Hi = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return None
    C = Hi @ G @ Hi
    out = tuple(math.degrees(math.sqrt(max(float(np.linalg.eigvalsh(C[i:i + 2, i:i + 2])[-1]), 0.0)))
                for i in (0, 2))
    return out if all(math.isfinite(x) for x in out) else None


def _longest_run(mask: np.ndarray) -> slice:
    """The longest run of True in mask (the joint centre needs contiguous samples)."""
    best, start, best_len = slice(0, 0), None, 0
    for i, v in enumerate(np.append(mask, False)):
        if v and start is None:
            start = i
        elif not v and start is not None:
            if i - start > best_len:
                best, best_len = slice(start, i), i - start
            start = None
    return best


# ------------------------------------------------------------------ mountings

def _frame(x: np.ndarray, y_hint: np.ndarray) -> np.ndarray:
    """Columns x, y, z: x the unit of ``x``, y the part of y_hint perpendicular to it."""
    x = _unit(np.asarray(x, float))
    y = np.asarray(y_hint, float) - (np.asarray(y_hint, float) @ x) * x
    if np.linalg.norm(y) < 1e-6:
        raise ValueError('axes: the hint is parallel to the axis')
    y = _unit(y)
    return np.column_stack([x, y, np.cross(x, y)])


def _hint(axis: np.ndarray, preferred: np.ndarray, other: np.ndarray) -> np.ndarray:
    return preferred if abs(_unit(preferred) @ _unit(axis)) < 0.95 else other


def _axis(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) < 1e-9:
        raise ValueError(f'{name}: expected a finite non-zero 3-vector, got {v!r}')
    return _unit(a)


def elbow_mounting(axis_flexion_a, axis_pronation_b, long_axis_a=None, forearm_y_b=None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Mountings (M_upper, M_forearm) (R_segment = R_sensor @ M) from elbow axes.

    Segment frames of ``core.frames``: the upper arm's y is the flexion axis
    and its x the long axis (``long_axis_a``, made perpendicular to the flexion
    axis; None: the sensor's x); the forearm's x is the pronation axis and its
    y ``forearm_y_b`` made perpendicular (None: the sensor's y). Then
    ``core.arm`` gives flexion and forearm rotation equal to the truth up to a
    constant offset each (the zero of flexion: ``long_axis_a``; of forearm
    rotation: ``forearm_y_b``).
    """
    j1 = _axis(axis_flexion_a, 'axis_flexion_a')
    j2 = _axis(axis_pronation_b, 'axis_pronation_b')
    ex, ey, ez = np.eye(3)
    la = _hint(j1, ex, ez) if long_axis_a is None else _axis(long_axis_a, 'long_axis_a')
    yf = _hint(j2, ey, ez) if forearm_y_b is None else _axis(forearm_y_b, 'forearm_y_b')
    F = _frame(j1, la)  # columns: y_u, x_u, -z_u
    M_upper = np.column_stack([F[:, 1], F[:, 0], -F[:, 2]])
    return M_upper, _frame(j2, yf)


def hinge_mounting(axis_a, axis_b, long_axis_a=None, long_axis_b=None) -> tuple[np.ndarray, np.ndarray]:
    """Mountings (M_a, M_b) of a hinge: each segment's y is the hinge axis, its x the
    long axis hint made perpendicular (None: the sensor's x). The hinge angle
    (the flexion of ``core.frames.elbow_from_rotations``) is then the truth up
    to a constant offset."""
    out = []
    for ax, hint, name in ((axis_a, long_axis_a, 'a'), (axis_b, long_axis_b, 'b')):
        j = _axis(ax, f'axis_{name}')
        ex, _, ez = np.eye(3)
        la = _hint(j, ex, ez) if hint is None else _axis(hint, f'long_axis_{name}')
        F = _frame(j, la)
        out.append(np.column_stack([F[:, 1], F[:, 0], -F[:, 2]]))
    return out[0], out[1]
