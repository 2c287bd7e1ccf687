"""Orientation of one sensor from accelerometer, magnetometer and gyroscope.

Three methods, each a streaming object (``update`` one sample at a time) with a
vectorised ``batch`` twin that gives the same numbers and leaves the same state:

- ``paper``: the WIMU paper's equations, exactly as written, on the mean of the
  last ``history_size`` samples. Correct only in part of the range.
- ``ecompass``: an exact accelerometer + magnetometer (TRIAD) solution on the
  same means, valid in every orientation and independent of the inclination.
- ``fused``: the VQF filter (gyro + accel + mag, rest detection, magnetic
  disturbance rejection) with thresholds for arm motion (ARM_VQF_PARAMS) and
  named presets (FUSED_PRESETS); falls back to ``ecompass`` without a gyroscope.

Inputs are SI (REP 145): ``accel`` specific force in m/s^2 (+G0 on an axis
pointing up at rest), ``mag`` in tesla (any unit works: only its direction is
used), ``gyro`` in rad/s, all in the sensor frame of ``core.frames``. Outputs
are sensor -> ENU quaternions in ROS order (x, y, z, w) and the paper's
(pitch, yaw, roll) in radians (see ``core.frames``).

Missing data: a sample whose ``accel`` (or ``mag``) is None, not finite or
beyond MAX_ABS is left out of that sensor's history; the result then comes from the samples that
are there. No NaN and no exception from bad numbers ever reaches an output.
"""
from __future__ import annotations

import math
import re
from collections import deque
from dataclasses import dataclass
from itertools import islice
from typing import Callable, Optional, Union

import numpy as np
import vqf

from . import frames
from .limits import MAGNETIC_INCLINATION_DEG
from .pairing import GAP_PERIODS, MAX_GAP
from .registry import Registry
from .saturation import SaturationDetector, range_limits

ArrayLike = Union[np.ndarray, list, tuple]

_PARALLEL_TOL = 1e-6
"""Below this |m x up| / |m| the field is taken as vertical (no heading)."""

MAX_ABS = 1e100
"""A sample with a component beyond this counts as missing (no sensor reads it;
its square would overflow)."""

MAX_GYRO = 1e3
"""rad/s; a gyro sample beyond this counts as missing (MEMS gyros stop near 100)."""


@dataclass
class OrientationResult:
    """One orientation estimate.

    ``quat``: sensor -> ENU, (x, y, z, w). ``pitch, yaw, roll``: the paper's
    angles (for ``paper`` the paper's own values, otherwise the exact angles of
    ``quat`` from ``frames.angles_from_rotation``). ``valid``: the estimate
    rests on real accelerometer and magnetometer data (False for the defined
    fallbacks described by each method). ``fallback``: ``fused`` had no usable
    gyroscope sample and returned the ``ecompass`` estimate instead.
    """

    quat: np.ndarray
    pitch: float
    yaw: float
    roll: float
    valid: bool
    fallback: bool = False
    quat6d: Optional[np.ndarray] = None
    """``fused`` only: VQF's 6D (magnetometer-free) quaternion, (x, y, z, w)."""
    mag_delta: float = 0.0
    """``fused`` only: VQF's heading offset of the 9D frame from the 6D one (rad)."""
    accel_skipped: bool = False
    """``fused`` only: the accelerometer was clipped (core.saturation) and not used for the tilt."""


Vec3 = tuple[float, float, float]
Mat9 = tuple[float, float, float, float, float, float, float, float, float]
"""A 3 x 3 matrix as nine floats, row by row (the one-sample paths)."""


def _vec3(x: Optional[ArrayLike], name: str) -> Optional[Vec3]:
    """One (3,) sample as three floats (None stays None); checks the shape."""
    if x is None:
        return None
    a = np.asarray(x, dtype=float)
    if a.shape != (3,):
        raise ValueError(f'{name} must have shape (3,), got {a.shape}')
    return tuple(a.tolist())


def _usable(v: Optional[Vec3], limit: float = MAX_ABS) -> bool:
    """The one-sample twin of ``_finite_rows``."""
    return v is not None and abs(v[0]) <= limit and abs(v[1]) <= limit and abs(v[2]) <= limit


def _rows3(x: Optional[ArrayLike], name: str, n: Optional[int]) -> Optional[np.ndarray]:
    """An (n, 3) float array (None stays None); checks the shape."""
    if x is None:
        return None
    a = np.asarray(x, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3 or (n is not None and a.shape[0] != n):
        want = '(n, 3)' if n is None else f'({n}, 3)'
        raise ValueError(f'{name} must have shape {want}, got {a.shape}')
    return a


def _dt_rows(dt: Union[float, ArrayLike], n: int) -> np.ndarray:
    """dt as an (n,) array (a scalar is repeated)."""
    d = np.asarray(dt, dtype=float)
    if d.ndim == 0:
        return np.full(n, float(d))
    if d.shape != (n,):
        raise ValueError(f'dt must be a float or have shape ({n},), got {d.shape}')
    return d


def _finite_rows(a: Optional[np.ndarray], n: int, limit: float = MAX_ABS) -> np.ndarray:
    """Boolean (n,): which rows are present, finite and within +-limit."""
    if a is None:
        return np.zeros(n, dtype=bool)
    return np.all(np.abs(a) <= limit, axis=1)


def _window_sum(w: np.ndarray) -> np.ndarray:
    """Sum over the last axis in a fixed left-to-right order (bit-identical
    for one window or many)."""
    s = w[..., 0].copy()
    for j in range(1, w.shape[-1]):
        s = s + w[..., j]
    return s


class _History:
    """The last N finite (3,) samples of one channel, with the window means the
    streaming and batch paths share."""

    def __init__(self, size: int) -> None:
        if int(size) < 1:
            raise ValueError(f'history_size must be >= 1, got {size}')
        self.size = int(size)
        self.rows: deque = deque(maxlen=self.size)

    def clear(self) -> None:
        self.rows.clear()

    def means(self, a: Optional[np.ndarray], ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Window means after each of the rows of ``a`` (finite where ``ok``),
        continuing from and then updating the stored history.

        Returns (mean (n, 3), count (n,)); mean is 0 where count is 0.
        """
        N = self.size
        old = np.array(self.rows, dtype=float).reshape(-1, 3)
        new = a[ok] if a is not None else np.zeros((0, 3))
        # N leading zeros: window k holds the last min(k, N) samples, zero-padded
        seq = np.concatenate([np.zeros((N, 3)), old, new])
        k = len(old) + np.cumsum(ok)  # finite samples so far, after each row
        win = np.lib.stride_tricks.sliding_window_view(seq, N, axis=0)  # (m + 1, 3, N)
        sums = _window_sum(win[k])
        count = np.minimum(k, N)
        mean = sums / np.maximum(count, 1)[:, None]
        self.rows.extend(map(tuple, new[-N:].tolist()))
        return mean, count

    def push(self, v: Optional[Vec3]) -> tuple[Vec3, int]:
        """One sample (None = missing) in: (window mean, count), the numbers
        ``means`` gives for a one-row call, summed in the same order."""
        rows = self.rows
        if v is not None:
            rows.append(v)
        n = len(rows)
        if n == 0:
            return (0.0, 0.0, 0.0), 0
        if n < self.size:  # ``means`` starts from its zero padding (this keeps the sign of -0.0)
            sx = sy = sz = 0.0
            rest = iter(rows)
        else:
            sx, sy, sz = rows[0]
            rest = islice(rows, 1, None)
        for x, y, z in rest:
            sx += x
            sy += y
            sz += z
        return (sx / n, sy / n, sz / n), n


def _quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations -> (n, 4) quaternions (x, y, z, w)."""
    return frames.matrix_to_quat(R)


def _unit1(v: Vec3) -> tuple[Vec3, float]:
    """One-sample ``_safe_unit``."""
    norm = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if norm > 0:
        return (v[0] / norm, v[1] / norm, v[2] / norm), norm
    return (0.0, 0.0, 0.0), norm


def _cross1(a: Vec3, b: Vec3) -> Vec3:
    """np.cross of two 3-vectors, the same products in the same order."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _clip1(x: float) -> float:
    return -1.0 if x < -1.0 else 1.0 if x > 1.0 else x


def _rotation_from_angles1(pitch: float, yaw: float, roll: float) -> Mat9:
    """One-sample ``frames.rotation_from_angles`` (same expressions)."""
    sp, cp = math.sin(pitch), math.cos(pitch)
    sy, cy = math.sin(yaw), math.cos(yaw)
    sr, cr = math.sin(roll), math.cos(roll)
    x = (-sp * sy, sp * cy, -cp)
    z0 = (cp * sy, -cp * cy, -sp)
    y0 = _cross1(z0, x)
    ys = tuple(cr * y0[i] + sr * z0[i] for i in range(3))
    zs = tuple(cr * z0[i] - sr * y0[i] for i in range(3))
    return (x[0], ys[0], zs[0], x[1], ys[1], zs[1], x[2], ys[2], zs[2])


def _angles1(R: Mat9) -> Vec3:
    """One-sample ``frames.angles_from_rotation``: (pitch, yaw, roll)."""
    gx, gy, gz = -R[6], -R[7], -R[8]
    pitch = math.acos(_clip1(gx))
    if math.hypot(gy, gz) < frames.SINGULAR_SIN_PITCH:
        return pitch, math.atan2(R[4], R[1]), 0.0
    return pitch, math.atan2(-R[0], R[3]), math.atan2(gy, gz)


def _quat_from_matrix1(R: Mat9) -> np.ndarray:
    """One-sample ``_quat_from_matrix`` (scipy's branch on the largest of the
    diagonal and the trace, then normalised), (x, y, z, w)."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = R
    trace = r00 + r11 + r22
    best = max(r00, r11, r22, trace)
    if r00 == best:
        q = (1 - trace + 2 * r00, r10 + r01, r20 + r02, r21 - r12)
    elif r11 == best:
        q = (r10 + r01, 1 - trace + 2 * r11, r21 + r12, r02 - r20)
    elif r22 == best:
        q = (r20 + r02, r21 + r12, 1 - trace + 2 * r22, r10 - r01)
    else:
        q = (r21 - r12, r02 - r20, r10 - r01, 1 + trace)
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return np.array([q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm])


def quat_to_matrix9(x: float, y: float, z: float, w: float) -> Mat9:
    """Rotation matrix (nine floats, row by row) of one quaternion (x, y, z, w),
    normalised first: scipy's ``Rotation.from_quat(q).as_matrix()`` without its
    per-call cost. The quaternion must not be zero."""
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    return (x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw),
            2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw),
            2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2)


def _safe_unit(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of v normalised, 0 where the norm is 0; also returns the norms."""
    norm = np.linalg.norm(v, axis=-1)
    unit = np.where((norm > 0)[..., None], v / np.where(norm > 0, norm, 1.0)[..., None], 0.0)
    return unit, norm


class _MeanMethod:
    """Shared part of the two methods on N-sample means."""

    def __init__(self, history_size: int) -> None:
        self._acc = _History(history_size)
        self._mag = _History(history_size)

    def reset(self) -> None:
        """Forget the sample history."""
        self._acc.clear()
        self._mag.clear()

    def update(self, accel: ArrayLike, mag: Optional[ArrayLike] = None,
               gyro: Optional[ArrayLike] = None, dt: float = 0.0) -> OrientationResult:
        """One sample -> the estimate on the last N samples (gyro, dt unused).

        Scalar code with the same numbers as a one-row ``batch`` (to rounding)."""
        a, m = _vec3(accel, 'accel'), _vec3(mag, 'mag')
        a_mean, a_cnt = self._acc.push(a if _usable(a) else None)
        m_mean, m_cnt = self._mag.push(m if _usable(m) else None)
        return self._solve1(a_mean, a_cnt > 0, m_mean, m_cnt > 0)

    def batch(self, accel: ArrayLike, mag: Optional[ArrayLike],
              gyro: Optional[ArrayLike] = None, dt: Union[float, ArrayLike] = 0.0) -> dict:
        """n samples at once: the same numbers as n calls of ``update``
        (non-finite rows count as missing; gyro and dt are unused).

        Returns a dict of arrays: quat (n, 4), pitch, yaw, roll (n,), valid (n,).
        """
        acc = _rows3(accel, 'accel', None)
        n = acc.shape[0]
        mg = _rows3(mag, 'mag', n)
        acc_ok = _finite_rows(acc, n)
        mag_ok = _finite_rows(mg, n)
        a_mean, a_cnt = self._acc.means(acc, acc_ok)
        m_mean, m_cnt = self._mag.means(mg, mag_ok)
        return self._solve(a_mean, a_cnt > 0, m_mean, m_cnt > 0)

    def _solve(self, a_mean: np.ndarray, has_a: np.ndarray, m_mean: np.ndarray,
               has_m: np.ndarray) -> dict:
        raise NotImplementedError

    def _solve1(self, a_mean: Vec3, has_a: bool, m_mean: Vec3, has_m: bool) -> OrientationResult:
        """``_solve`` for one sample."""
        raise NotImplementedError


class PaperMethod(_MeanMethod):
    """The WIMU paper's equations, exactly as written.

    On g = -mean(accel) / G0 (not renormalised) and m = mean(mag) / |mean(mag)|:
    ``pitch = acos(g_x)``, ``roll = asin(g_y / sin(pitch))``,
    ``yaw = atan((m_y cos(roll) - m_z sin(roll)) / (m_x + cos(Theta) cos(pitch)))``
    with Theta the magnetic inclination. Exact only for a horizontal segment
    (pitch = 90 deg) with |yaw| < 90 deg and |roll| <= 90 deg at Theta = 41 deg
    geometry; elsewhere the paper's simplifications give errors by design.

    Defined outputs where the formulas break:
    - g_x outside [-1, 1] is clipped, so |g| > 1 gives pitch 0 or pi.
    - |sin(pitch)| < frames.SINGULAR_SIN_PITCH (segment vertical): roll = 0.
    - g_y / sin(pitch) outside [-1, 1] is clipped: roll = +-pi/2.
    - yaw denominator exactly 0: yaw = sign(numerator) * pi/2 (0 if both are 0).
    - no accelerometer data or zero mean: g = 0, so pitch = pi/2, roll = 0.
    - no magnetometer data or zero mean: m = 0, so yaw = 0.
    ``valid`` is False in the last two cases. The quaternion is
    ``frames.rotation_from_angles(pitch, yaw, roll)``.
    """

    def __init__(self, history_size: int = 5,
                 magnetic_inclination_deg: float = MAGNETIC_INCLINATION_DEG) -> None:
        super().__init__(history_size)
        self.cos_theta = float(np.cos(np.radians(magnetic_inclination_deg)))

    def _solve(self, a_mean: np.ndarray, has_a: np.ndarray, m_mean: np.ndarray,
               has_m: np.ndarray) -> dict:
        g = -a_mean / frames.G0
        m, m_norm = _safe_unit(m_mean)
        pitch = np.arccos(np.clip(g[:, 0], -1.0, 1.0))
        sp = np.sin(pitch)
        ratio = np.clip(g[:, 1] / np.where(np.abs(sp) < frames.SINGULAR_SIN_PITCH, 1.0, sp),
                        -1.0, 1.0)
        roll = np.where(np.abs(sp) < frames.SINGULAR_SIN_PITCH, 0.0, np.arcsin(ratio))
        num = m[:, 1] * np.cos(roll) - m[:, 2] * np.sin(roll)
        den = m[:, 0] + self.cos_theta * np.cos(pitch)
        with np.errstate(over='ignore'):
            q = num / np.where(den == 0.0, 1.0, den)
        yaw = np.where(den == 0.0, np.sign(num) * (np.pi / 2), np.arctan(q))
        a_norm = np.linalg.norm(a_mean, axis=1)
        valid = has_a & (a_norm > 0) & has_m & (m_norm > 0)
        quat = _quat_from_matrix(frames.rotation_from_angles(pitch, yaw, roll))
        return {'quat': quat, 'pitch': pitch, 'yaw': yaw, 'roll': roll, 'valid': valid}

    def _solve1(self, a_mean: Vec3, has_a: bool, m_mean: Vec3, has_m: bool) -> OrientationResult:
        gx, gy = -a_mean[0] / frames.G0, -a_mean[1] / frames.G0
        m, m_norm = _unit1(m_mean)
        pitch = math.acos(_clip1(gx))
        sp = math.sin(pitch)
        vertical = abs(sp) < frames.SINGULAR_SIN_PITCH
        roll = 0.0 if vertical else math.asin(_clip1(gy / sp))
        num = m[1] * math.cos(roll) - m[2] * math.sin(roll)
        den = m[0] + self.cos_theta * math.cos(pitch)
        if den == 0.0:
            yaw = num if num == 0.0 else math.copysign(math.pi / 2, num)  # np.sign keeps -0.0
        else:
            yaw = math.atan(num / den)  # an overflow to inf gives +-pi/2, as in ``_solve``
        a_norm = _unit1(a_mean)[1]
        valid = has_a and a_norm > 0 and has_m and m_norm > 0
        quat = _quat_from_matrix1(_rotation_from_angles1(pitch, yaw, roll))
        return OrientationResult(quat, pitch, yaw, roll, valid)


def _tilt_only1(up: Vec3) -> Mat9:
    """One-sample ``_tilt_only``."""
    g = (-up[0], -up[1], -up[2])
    pitch = math.acos(_clip1(g[0]))
    roll = 0.0 if math.hypot(g[1], g[2]) < frames.SINGULAR_SIN_PITCH else math.atan2(g[1], g[2])
    return _rotation_from_angles1(pitch, 0.0, roll)


def _tilt_only(up: np.ndarray) -> np.ndarray:
    """Rotations with the attitude of ``up`` (unit, sensor frame) and yaw 0."""
    g = -up
    pitch = np.arccos(np.clip(g[:, 0], -1.0, 1.0))
    vertical = np.hypot(g[:, 1], g[:, 2]) < frames.SINGULAR_SIN_PITCH
    roll = np.where(vertical, 0.0, np.arctan2(g[:, 1], g[:, 2]))
    return frames.rotation_from_angles(pitch, np.zeros_like(pitch), roll)


class EcompassMethod(_MeanMethod):
    """Exact accelerometer + magnetometer orientation (TRIAD) on N-sample means.

    Up = mean(accel) / |mean(accel)|, east = m x up, north = up x east; these
    are the rows of R (sensor -> ENU). Exact in every orientation for a static
    sensor and independent of the magnetic inclination.

    Defined outputs where it cannot work (``valid`` False):
    - no accelerometer data or zero mean: R = frames.rotation_from_angles(0, 0, 0).
    - no magnetometer data, zero mean or a field parallel to gravity: the
      accelerometer attitude with yaw 0 (roll 0 if the segment is vertical).
    """

    def _solve(self, a_mean: np.ndarray, has_a: np.ndarray, m_mean: np.ndarray,
               has_m: np.ndarray) -> dict:
        up, a_norm = _safe_unit(a_mean)
        east_raw = np.cross(m_mean, up)
        e_norm = np.linalg.norm(east_raw, axis=1)
        m_norm = np.linalg.norm(m_mean, axis=1)
        has_up = has_a & (a_norm > 0)
        has_head = has_up & has_m & (e_norm > _PARALLEL_TOL * m_norm) & (m_norm > 0)
        east = east_raw / np.where(has_head, e_norm, 1.0)[:, None]
        north = np.cross(up, east)
        R = np.stack([east, north, up], axis=1)
        R = np.where(has_head[:, None, None], R, _tilt_only(np.where(has_up[:, None], up, [-1.0, 0, 0])))
        pitch, yaw, roll = frames.angles_from_rotation(R)
        return {'quat': _quat_from_matrix(R), 'pitch': pitch, 'yaw': yaw, 'roll': roll,
                'valid': has_head}

    def _solve1(self, a_mean: Vec3, has_a: bool, m_mean: Vec3, has_m: bool) -> OrientationResult:
        up, a_norm = _unit1(a_mean)
        east_raw = _cross1(m_mean, up)
        e_norm = math.sqrt(east_raw[0] * east_raw[0] + east_raw[1] * east_raw[1] + east_raw[2] * east_raw[2])
        m_norm = math.sqrt(m_mean[0] * m_mean[0] + m_mean[1] * m_mean[1] + m_mean[2] * m_mean[2])
        has_up = has_a and a_norm > 0
        has_head = has_up and has_m and e_norm > _PARALLEL_TOL * m_norm and m_norm > 0
        if has_head:
            east = (east_raw[0] / e_norm, east_raw[1] / e_norm, east_raw[2] / e_norm)
            north = _cross1(up, east)
            R = east + north + up
        else:
            R = _tilt_only1(up if has_up else (-1.0, 0.0, 0.0))
        pitch, yaw, roll = _angles1(R)
        return OrientationResult(_quat_from_matrix1(R), pitch, yaw, roll, has_head)


def _snake(name: str) -> str:
    """camelCase -> snake_case (``restThGyr`` -> ``rest_th_gyr``)."""
    return re.sub(r'(?<!^)([A-Z])', r'_\1', name).lower()


VQF_DEFAULTS: dict = dict(vqf.VQF(1.0).params)
"""The ``vqf`` package's own parameter defaults (``VQFParams`` names)."""

VQF_PARAM_NAMES: dict[str, str] = {**{_snake(k): k for k in VQF_DEFAULTS}, **{k: k for k in VQF_DEFAULTS}}
"""Accepted keyword -> ``VQFParams`` name: the snake_case form and the name itself."""

GYRO_SAMPLING = ('interval', 'instant')

ARM_VQF_PARAMS: dict = {'rest_th_gyr': 1.0, 'mag_new_min_gyr': 5.0}
"""Where ``fused`` departs from the vqf package's defaults (2.0 and 20.0 deg/s),
for arm motion. Rest means under 1 deg/s: slow arm sweeps turn at a few deg/s
and must not count as rest, or VQF learns them as gyro bias (1.5 deg/s on the
slow free motion, 6 deg of shoulder direction). A magnetic reference is
accepted while turning at 5 deg/s or more: slow arm motion never reaches 20, so
VQF kept the field it first saw as "disturbed" and ran on gyro heading alone,
and a magnet near the forearm then went unnoticed. On BROAD both change the
result by under 0.06 deg (benchmarks/broad.py)."""

LARGE_BIAS_CLIP = 6.0
"""deg/s: VQF's biasClip of the ``large_bias`` preset (the vqf package's 2.0 clips the bias estimate
and stops rest detection where the gyro reads more at rest: consumer MEMS gyros, 2-5 deg/s)."""

FUSED_PRESETS: dict[str, dict] = {
    'default': dict(ARM_VQF_PARAMS),
    'vqf': {},
    'shimmer': {**ARM_VQF_PARAMS, 'gyro_sampling': 'instant'},
    'large_bias': {**ARM_VQF_PARAMS, 'biasClip': LARGE_BIAS_CLIP},
}
"""Named ``fused`` settings. ``default``: ARM_VQF_PARAMS, gyro samples taken as
the mean rate over the interval before each (VQF's assumption; right for
BROAD's IMU). ``vqf``: exactly the vqf package's defaults. ``shimmer``:
``default`` for a gyro sampled at the instant (the Shimmer2r's analog gyro read
by the ADC, and the simulator's): the trapezoid rule of ``FusedMethod``. ``large_bias``:
``default`` with the bias estimate clipped at LARGE_BIAS_CLIP instead of 2 deg/s, for gyros
whose bias is larger (learned at rest: hold still a few seconds at the start); a steady turn
slower than that may then be taken for bias. Hinge, 5 deg/s bias per axis, 10 s held still at
the start (benchmarks/robust.py, two seeds): 1.42 / 11.06 -> 0.44 / 2.03 deg RMSE after 10 s."""

NODE_FUSED_PRESET = 'shimmer'
"""The preset the orientation node and ``wimu process`` use for the WIMU's own sensors
(``/wimu/<name>`` from the driver or decoded packets) unless told: they are Shimmer2r,
whose analog gyro is sampled at the instant. ``make_method`` itself defaults to
REP145_FUSED_PRESET (as for any IMU); callers choose by ``resolve_fused_preset``."""

REP145_FUSED_PRESET = 'default'
"""The preset for any other IMU (REP 145 topics read through ``prefixes`` / ``--prefix``):
most digital IMUs report the gyro averaged over each sample interval."""

AUTO_PRESET = 'auto'
"""``fused_preset`` / ``--fused-preset`` value that picks one of the two above per sensor."""


def resolve_fused_preset(preset: str, wimu_sensor: bool) -> str:
    """The one choice of the fused preset (orientation node, ``wimu process``, core.pipeline):
    ``auto`` -> NODE_FUSED_PRESET for a WIMU (Shimmer2r) sensor, else REP145_FUSED_PRESET;
    any FUSED_PRESETS name stays as it is."""
    if preset == AUTO_PRESET:
        return NODE_FUSED_PRESET if wimu_sensor else REP145_FUSED_PRESET
    if preset not in FUSED_PRESETS:
        raise ValueError(f'unknown fused preset {preset!r}; allowed: {AUTO_PRESET}, {", ".join(FUSED_PRESETS)}')
    return preset


def describe_fused_preset(preset: str) -> str:
    """One line naming a preset and what it is for (for logs and ``wimu process`` output)."""
    what = {'shimmer': 'gyro sampled at the instant, the Shimmer2r\'s',
            'default': 'gyro averaged over each interval, most digital IMUs',
            'vqf': "the vqf package's own defaults",
            'large_bias': f'default with the gyro bias estimate up to {LARGE_BIAS_CLIP:g} deg/s'}.get(preset, 'custom')
    return f'fused preset {preset} ({what})'


def _checked(params: dict) -> dict:
    """Keywords -> ``gyro_sampling`` and ``VQFParams`` names, values checked
    (bool for ``*Enabled``, finite float else)."""
    out: dict = {}
    for key, value in params.items():
        if key == 'gyro_sampling':
            if value not in GYRO_SAMPLING:
                raise ValueError(f'fused: gyro_sampling must be one of {", ".join(GYRO_SAMPLING)}, got {value!r}')
            out[key] = value
            continue
        if key not in VQF_PARAM_NAMES:
            raise ValueError(f'fused: unknown parameter {key!r}; allowed: sample_time, gyro_sampling, '
                             f'preset, {", ".join(sorted(k for k in VQF_PARAM_NAMES if "_" in k))} '
                             f'(or their VQFParams names)')
        name = VQF_PARAM_NAMES[key]
        if name in out:
            raise ValueError(f'fused: parameter {name} given twice ({key!r})')
        if isinstance(VQF_DEFAULTS[name], bool):
            if not isinstance(value, (bool, np.bool_)):
                raise ValueError(f'fused: {key} must be true or false, got {value!r}')
            out[name] = bool(value)
            continue
        try:
            v = float(value)
        except (TypeError, ValueError):
            v = float('nan')
        if isinstance(value, (bool, np.bool_)) or not np.isfinite(v):
            raise ValueError(f'fused: {key} must be a finite number, got {value!r}')
        out[name] = v
    return out


def fused_params(preset: str = REP145_FUSED_PRESET, **overrides) -> dict:
    """The settings of a FUSED_PRESETS entry with overrides, checked:
    ``{'gyro_sampling': ..., <VQFParams name>: value, ...}``."""
    if preset not in FUSED_PRESETS:
        raise ValueError(f'unknown fused preset {preset!r}; allowed: {", ".join(FUSED_PRESETS)}')
    return {'gyro_sampling': 'interval', **_checked(FUSED_PRESETS[preset]), **_checked(overrides)}


class FusedMethod:
    """Gyro + accel + mag fusion with VQF (Laidig and Seel 2023).

    VQF's 9D quaternion is already sensor -> ENU (x east, z up, heading from
    the horizontal field), so only the component order changes (w, x, y, z) ->
    (x, y, z, w). VQF runs at a fixed sample time: ``sample_time`` if given,
    otherwise the first ``dt`` seen; a sample with a different ``dt`` has its
    gyro scaled by dt / sample_time so the integrated rotation stays right.
    Non-finite or missing accel/mag samples are passed as (0, 0, 0), which
    VQF skips. ``history_size`` is used only by the ``ecompass`` fallback; the
    inclination is not used.

    ``gyro_sampling``: VQF turns each gyro sample by rate * dt over the
    interval that ends at it, which is right for a sample that is the mean rate
    over that interval (``interval``, the default). For a sample of the rate at
    its instant (``instant``) that runs half a sample ahead; VQF is then given
    the mean of each sample and the previous usable one (trapezoid rule; the
    first sample after ``reset`` is used as it is).

    ``preset`` (FUSED_PRESETS; ``default``: the vqf package's defaults with
    ARM_VQF_PARAMS) and any VQF parameter, by its ``VQFParams`` name or in
    snake_case (``rest_th_gyr=0.5``, ``tau_acc=3.0``) set the filter (rest
    detection, gyro bias estimation and magnetic disturbance rejection on
    unless turned off); explicit keywords win over the preset.

    ``dt`` 0 (a sample stamped as the one before it: a burst of samples read
    together after a stall, whose time the first of them already counted)
    turns the filter by nothing; its accel and mag still correct it (VQF sees a
    zero rate for it, which its rest detection and bias estimate take in too).
    Without a usable gyro sample (None, not finite, beyond MAX_GYRO, dt not
    finite or negative, or dt 0 before VQF has started) the result is the
    ``ecompass`` estimate with ``fallback`` True, and VQF is not updated.
    ``valid``: this sample's accel and mag were present and finite (VQF output)
    or the ecompass ``valid`` (fallback).

    Accelerometer saturation (core.saturation.SaturationDetector, causal, its state kept across
    batches): a sample with an axis at the sensor's range (``accel_limits`` (lo, hi) m/s^2 per
    axis when known, else found as a flat top) and the rest of its shock are given to VQF as
    (0, 0, 0), so the tilt is not pulled towards the clipped vector; the gyroscope still turns
    it. ``accel_skipped`` says which; ``saturation`` holds the counts. Nothing clipped: nothing
    changes. ``detect_clipping`` False: every sample goes to VQF (a reference, benchmarks).
    """

    def __init__(self, history_size: int = 5, sample_time: Optional[float] = None,
                 preset: str = REP145_FUSED_PRESET, accel_limits: Optional[tuple] = None,
                 detect_clipping: bool = True, **params) -> None:
        if sample_time is not None and not sample_time > 0:
            raise ValueError(f'sample_time must be > 0, got {sample_time}')
        settings = fused_params(preset, **params)
        self.gyro_sampling: str = settings.pop('gyro_sampling')
        self.sample_time = sample_time
        self.vqf_params = settings
        vqf.VQF(1.0, **self.vqf_params)  # the values VQF itself refuses fail here, not at the first sample
        self._ecompass = EcompassMethod(history_size)
        self._vqf: Optional[vqf.VQF] = None
        self._ts: Optional[float] = None
        self._last_gyro: Optional[Vec3] = None
        self._max_gap = MAX_GAP
        """s: a dt longer than this is a dropout (``pairing.MAX_GAP``, or GAP_PERIODS sample
        times; set with the filter)."""
        self._yaw6 = 0.0
        """rad: the 6D output is VQF's turned by this about the vertical (set after a dropout)."""
        self._heading_from: Optional[np.ndarray] = None
        """(w, x, y, z): the 6D output before a dropout, whose heading the next one continues."""
        self.saturation = SaturationDetector(accel_limits) if detect_clipping else SaturationDetector(min_g=math.inf)
        """The accelerometer's clips (core.saturation): the ranges it found and its counts."""

    def reset(self) -> None:
        """Restart the filter and the fallback history (the accelerometer ranges found are kept)."""
        self.saturation.in_shock = False
        self._ecompass.reset()
        self._vqf = None
        self._ts = None
        self._last_gyro = None
        self._yaw6 = 0.0
        self._heading_from = None

    def _filter(self, dt: float) -> vqf.VQF:
        if self._vqf is None:
            self._ts = float(self.sample_time if self.sample_time is not None else dt)
            self._max_gap = max(MAX_GAP, GAP_PERIODS * self._ts)
            self._vqf = vqf.VQF(self._ts, **self.vqf_params)
        return self._vqf

    def bias_at_limit(self) -> Optional[tuple[float, float]]:
        """(largest axis of VQF's gyro bias estimate, its clip), deg/s, when the estimate has reached
        the clip (VQF's biasClip: the gyroscope's bias is likely larger, so the 6D heading drifts);
        None otherwise or before the first sample."""
        if self._vqf is None:
            return None
        clip = float(self._vqf.params['biasClip'])
        top = float(np.max(np.abs(self._vqf.getBiasEstimate()[0]))) * 180.0 / math.pi
        return (top, clip) if top >= 0.99 * clip else None

    def _restart(self) -> None:
        """After a dropout: VQF starts again (its inclination from the next accelerometer
        samples at once), keeping its gyro bias estimate; the gyro is not integrated over the
        gap (the sample's rate is that of its own interval, not the gap's mean)."""
        self._heading_from = frames.turn_z_wxyz_rows(self._vqf.getQuat6D()[None, :], self._yaw6)[0]
        bias, sigma = self._vqf.getBiasEstimate()
        self._vqf.resetState()
        self._vqf.setBiasEstimate(bias, sigma)
        self._last_gyro = None

    def _continue_heading(self, q6: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """VQF's 6D rows (w, x, y, z) and heading offsets (9D - 6D) as given out: turned by
        ``_yaw6``, which the first row after a restart sets so that its heading continues the
        one before the dropout (the 6D heading is the sensor's own: only a constraint, or the
        9D, fixes it; a turn about the vertical during the gap is not seen)."""
        if self._heading_from is not None:
            p, n = self._heading_from, q6[0]
            r_w = p[0] * n[0] + p[1] * n[1] + p[2] * n[2] + p[3] * n[3]
            r_z = -p[0] * n[3] - p[1] * n[2] + p[2] * n[1] + p[3] * n[0]
            self._yaw6 = 2.0 * math.atan2(r_z, r_w)
            self._heading_from = None
        if self._yaw6 == 0.0:
            return q6, delta
        return frames.turn_z_wxyz_rows(q6, self._yaw6), frames.wrap_pi(delta - self._yaw6)

    def _update_batch(self, f: vqf.VQF, gyro: np.ndarray, dts: np.ndarray, a_in: np.ndarray,
                      m_in: np.ndarray, gaps: np.ndarray) -> dict:
        """``f.updateBatch`` on the rows (gyro scaled by dt / sample time), the filter started
        again at each row of ``gaps`` (``_restart``)."""
        parts = []
        for a, b in zip(np.r_[0, gaps], np.r_[gaps, len(gyro)]):
            if b == a:
                continue
            if a in gaps:
                self._restart()
            g_in = np.ascontiguousarray(self._interval_rates(gyro[a:b]) * (dts[a:b] / self._ts)[:, None])
            part = f.updateBatch(g_in, a_in[a:b], m_in[a:b])
            part['quat6D'], part['delta'] = self._continue_heading(part['quat6D'], part['delta'])
            parts.append(part)
        return parts[0] if len(parts) == 1 else {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}

    def _interval_rates(self, gyro: np.ndarray) -> np.ndarray:
        """The rate VQF applies over each interval (see ``gyro_sampling``); keeps the last sample."""
        if self.gyro_sampling == 'interval':
            return gyro
        prev = np.concatenate([gyro[:1] if self._last_gyro is None else np.array([self._last_gyro]),
                               gyro[:-1]])
        self._last_gyro = tuple(gyro[-1].tolist())
        return 0.5 * (prev + gyro)

    def update(self, accel: ArrayLike, mag: Optional[ArrayLike] = None,
               gyro: Optional[ArrayLike] = None, dt: float = 0.0) -> OrientationResult:
        """One sample -> the current VQF estimate (or the ecompass fallback).

        Scalar code with the same numbers as a one-row ``batch`` (to rounding)."""
        a, m, g = _vec3(accel, 'accel'), _vec3(mag, 'mag'), _vec3(gyro, 'gyro')
        dt = float(dt)
        a_ok, m_ok = _usable(a), _usable(m)
        skip = self.saturation.step(a if a_ok else None)
        ec = self._ecompass
        a_mean, a_cnt = ec._acc.push(a if a_ok else None)
        m_mean, m_cnt = ec._mag.push(m if m_ok else None)
        if not (_usable(g, MAX_GYRO) and math.isfinite(dt) and (dt > 0 or (dt == 0 and self._vqf is not None))):
            res = ec._solve1(a_mean, a_cnt > 0, m_mean, m_cnt > 0)
            res.fallback = True
            res.accel_skipped = skip
            return res
        started = self._vqf is not None
        f = self._filter(dt)
        if started and dt > self._max_gap:
            self._restart()
            dt = self._ts
        if self.gyro_sampling == 'instant':
            prev = g if self._last_gyro is None else self._last_gyro
            self._last_gyro = g
            g = (0.5 * (prev[0] + g[0]), 0.5 * (prev[1] + g[1]), 0.5 * (prev[2] + g[2]))
        scale = dt / self._ts
        f.update(np.array([g[0] * scale, g[1] * scale, g[2] * scale]),
                 np.array(a if a_ok and not skip else (0.0, 0.0, 0.0)), np.array(m if m_ok else (0.0, 0.0, 0.0)))
        w, x, y, z = f.getQuat9D().tolist()
        q6, delta = f.getQuat6D(), f.getDelta()
        if self._yaw6 or self._heading_from is not None:
            q6, d = self._continue_heading(q6[None, :], np.array([delta]))
            q6, delta = q6[0], d[0]
        w6, x6, y6, z6 = q6.tolist()
        pitch, yaw, roll = _angles1(quat_to_matrix9(x, y, z, w))
        return OrientationResult(np.array([x, y, z, w]), pitch, yaw, roll, a_ok and m_ok,
                                 quat6d=np.array([x6, y6, z6, w6]), mag_delta=float(delta), accel_skipped=skip)

    def batch(self, accel: ArrayLike, mag: Optional[ArrayLike], gyro: Optional[ArrayLike],
              dt: Union[float, ArrayLike]) -> dict:
        """n samples at once (VQF.updateBatch on the gyro rows): the same numbers
        as n calls of ``update``. Adds ``fallback`` (n,), ``quat6d`` (n, 4) and ``mag_delta`` (n,)
        (VQF's 6D quaternion and 9D heading offset; the ecompass quaternion and 0 where it
        fell back) and ``accel_skipped`` (n,) (the accelerometer clipped, not used) to the
        usual arrays."""
        acc = _rows3(accel, 'accel', None)
        n = acc.shape[0]
        mg = _rows3(mag, 'mag', n)
        gy = _rows3(gyro, 'gyro', n)
        dts = _dt_rows(dt, n)
        acc_ok = _finite_rows(acc, n)
        mag_ok = _finite_rows(mg, n)
        skip = self.saturation.rows(np.where(acc_ok[:, None], acc, np.nan))
        use = _finite_rows(gy, n, MAX_GYRO) & np.isfinite(dts) & (dts >= 0)
        if self._vqf is None:  # dt 0 cannot start VQF: rows before the first dt > 0 fall back
            started = np.flatnonzero(use & (dts > 0))
            use[:started[0] if started.size else n] = False
        fallback = ~use
        # the ecompass (``EcompassMethod.batch``): its history takes every row, its solution
        # is needed at the fallback rows only (row by row, so the same numbers there)
        ec = self._ecompass
        a_mean, a_cnt = ec._acc.means(acc, acc_ok)
        m_mean, m_cnt = ec._mag.means(mg, mag_ok)
        if fallback.all():
            out = ec._solve(a_mean, a_cnt > 0, m_mean, m_cnt > 0)
        else:  # the rows VQF takes get all of these below
            out = {'quat': np.zeros((n, 4)), 'pitch': np.zeros(n), 'yaw': np.zeros(n), 'roll': np.zeros(n),
                   'valid': np.zeros(n, dtype=bool)}
            if fallback.any():
                part = ec._solve(a_mean[fallback], a_cnt[fallback] > 0, m_mean[fallback], m_cnt[fallback] > 0)
                for key, val in part.items():
                    out[key][fallback] = val
        out['quat6d'] = out['quat'].copy()
        out['mag_delta'] = np.zeros(n)
        if np.any(use):
            started = self._vqf is not None
            f = self._filter(float(dts[use][0]))
            d_use = dts[use].copy()
            gaps = np.flatnonzero(d_use > self._max_gap)
            if not started:
                gaps = gaps[gaps > 0]
            d_use[gaps] = self._ts
            a_in = np.ascontiguousarray(np.where((acc_ok & ~skip)[:, None], acc, 0.0)[use])
            m_in = (np.ascontiguousarray(np.where(mag_ok[:, None], mg, 0.0)[use]) if mg is not None
                    else np.zeros((int(use.sum()), 3)))
            res = self._update_batch(f, gy[use], d_use, a_in, m_in, gaps)
            q = res['quat9D'][:, [1, 2, 3, 0]]
            out['quat'][use] = q
            out['quat6d'][use] = res['quat6D'][:, [1, 2, 3, 0]]
            out['mag_delta'][use] = res['delta']
            pitch, yaw, roll = frames.angles_from_rotation(frames.quat_to_matrix(q))
            out['pitch'][use] = pitch
            out['yaw'][use] = yaw
            out['roll'][use] = roll
            out['valid'][use] = (acc_ok & mag_ok)[use]
        out['fallback'] = fallback
        out['accel_skipped'] = skip
        return out


def _no_params(name: str, kw: dict) -> None:
    if kw:
        raise ValueError(f'{name}: unknown parameters {sorted(kw)}')


def _make_paper(history_size: int, magnetic_inclination_deg: float, **kw) -> PaperMethod:
    _no_params('paper', kw)
    return PaperMethod(history_size, magnetic_inclination_deg)


def _make_ecompass(history_size: int, magnetic_inclination_deg: float, **kw) -> EcompassMethod:
    _no_params('ecompass', kw)
    return EcompassMethod(history_size)


def _make_fused(history_size: int, magnetic_inclination_deg: float, **kw) -> FusedMethod:
    return FusedMethod(history_size, **kw)


@dataclass(frozen=True)
class Method:
    """One orientation method of the registry."""

    name: str
    help: str
    make: Callable[..., object]
    """(history_size, magnetic_inclination_deg, **params) -> an object with streaming
    ``update(accel, mag, gyro, dt)`` and ``batch(accel, mag, gyro, dt)``."""
    definition: str = 'exact'
    """The joint angle definition ``auto`` stands for with this method (core.arm)."""


ORIENTATION_METHODS = Registry('orientation method', (
    Method('paper', "the paper's gravity + magnetic vectors (pitch, yaw, roll), with the "
           'magnetic inclination', _make_paper, definition='paper'),
    Method('ecompass', 'accelerometer + magnetometer, exact rotation (TRIAD), no gyro', _make_ecompass),
    Method('fused', 'VQF: gyro + accelerometer + magnetometer (presets)', _make_fused),
))
"""The orientation methods; ``ORIENTATION_METHODS.register(Method(...))`` adds one."""
METHODS = ORIENTATION_METHODS.names()
"""Their names (read when used): the nodes' ``method`` choices and ``--method``."""


def make_method(settings, history_size: Optional[int] = None, magnetic_inclination_deg: Optional[float] = None,
                *, wimu_sensor: bool = True, **kw):
    """The orientation method of ``settings`` as a streaming object.

    ``settings``: the orientation stage's settings object (core.settings.OrientationSettings:
    method, history_size, magnetic_inclination_deg; ``fused``: the preset its
    ``fused_preset`` resolves to for a WIMU sensor or not, ``resolve_fused_preset``, and the
    accelerometer's range ``accel_range_g`` when given, core.saturation), or
    a method name (one of METHODS; history_size and the inclination given or their
    declared defaults; ``fused`` takes its own default preset unless ``preset`` is given).
    Extra keywords: ``fused`` takes ``sample_time``, ``gyro_sampling``, ``preset`` and VQF
    parameters (see ``FusedMethod``). ``ecompass`` and ``fused`` do not use the inclination.
    """
    if isinstance(settings, str):
        name = settings
        decls = _settings().OrientationSettings.declarations()
        history_size = decls['history_size'].default if history_size is None else history_size
        if magnetic_inclination_deg is None:
            magnetic_inclination_deg = decls['magnetic_inclination_deg'].default
    else:
        name, history_size = settings.method, settings.history_size
        magnetic_inclination_deg = settings.magnetic_inclination_deg
        if name == 'fused':
            kw['preset'] = resolve_fused_preset(kw.get('preset', settings.fused_preset), wimu_sensor)
            if settings.accel_range_g > 0 and 'accel_limits' not in kw:
                kw['accel_limits'] = range_limits(settings.accel_range_g)
    return ORIENTATION_METHODS.entry(name).make(history_size, magnetic_inclination_deg, **kw)


def _settings():
    from . import settings  # (core.settings reads this module's registry when it checks a method)
    return settings
