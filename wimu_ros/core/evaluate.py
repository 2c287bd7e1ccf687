"""Accuracy metrics: the paper's Table II and the BROAD orientation errors (no rclpy).

Joint angles (Table II)
    The reference (optical system or simulator truth) is interpolated onto the
    *estimate's* stamps: every estimate sample inside the reference's time span
    (and not inside a reference gap longer than ``max_gap``) is scored once.
    Angles are unwrapped before interpolation so a reference crossing +-pi is
    interpolated the short way. The error ``estimate - reference`` is wrapped to
    (-pi, pi]. Per DoF: mean, standard deviation (population, ddof=0, so that
    ``rmse**2 == mean**2 + std**2``) and RMSE of the error; the "average" row is
    the plain mean of each column over the DoFs.

Orientations (BROAD, Laidig et al. 2021)
    Quaternions in ROS order (x, y, z, w), sensor -> earth (ENU). Error
    quaternion in the earth frame ``q_err = q_est * conj(q_ref)``; total error
    ``2 acos(|w|)``, heading error ``2 atan(|z / w|)``, inclination error
    ``2 acos(sqrt(w^2 + z^2))``; RMS over the ``movement`` samples, ignoring
    samples where either quaternion is NaN.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Optional, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from wimu_ros.core.frames import wrap_pi

Series = tuple[np.ndarray, np.ndarray]
"""(stamps in s, values in rad), both shape (n,)."""


# ---------------------------------------------------------------- alignment

def interpolate_angles(t_ref, ref, t, max_gap: Optional[float] = None) -> np.ndarray:
    """Reference angles ``ref`` at stamps ``t_ref`` linearly interpolated at ``t``.

    NaN reference samples are dropped first; duplicate stamps keep the first
    sample. Result is wrapped to (-pi, pi] and NaN where ``t`` lies outside the
    reference's span or inside a gap between reference samples longer than
    ``max_gap`` seconds (None: no limit).
    """
    t_ref = np.asarray(t_ref, dtype=float)
    ref = np.asarray(ref, dtype=float)
    t = np.asarray(t, dtype=float)
    if t_ref.shape != ref.shape or t_ref.ndim != 1:
        raise ValueError(f'reference stamps {t_ref.shape} and values {ref.shape} must be equal 1-D shapes')
    keep = np.isfinite(t_ref) & np.isfinite(ref)
    t_ref, ref = t_ref[keep], ref[keep]
    order = np.argsort(t_ref, kind='stable')
    t_ref, first = np.unique(t_ref[order], return_index=True)
    ref = ref[order][first]
    out = np.full(t.shape, np.nan)
    if t_ref.size == 0:
        return out
    if t_ref.size == 1:
        out[t == t_ref[0]] = wrap_pi(ref[0])
        return out
    inside = (t >= t_ref[0]) & (t <= t_ref[-1])
    if max_gap is not None:
        right = np.clip(np.searchsorted(t_ref, t, side='left'), 1, t_ref.size - 1)
        gap = t_ref[right] - t_ref[right - 1]
        exact = (t_ref[right] == t) | (t_ref[right - 1] == t)
        inside &= (gap <= max_gap) | exact
    out[inside] = wrap_pi(np.interp(t[inside], t_ref, np.unwrap(ref)))
    return out


def angle_error(estimate, reference) -> np.ndarray:
    """Wrapped angle error ``estimate - reference`` in (-pi, pi]."""
    return wrap_pi(np.asarray(estimate, dtype=float) - np.asarray(reference, dtype=float))


# ---------------------------------------------------------------- statistics

@dataclass(frozen=True)
class ErrorStats:
    """Mean, population standard deviation and RMSE of an error (rad), over ``count`` samples."""

    name: str
    mean: float
    std: float
    rmse: float
    count: int

    def to_dict(self) -> dict:
        """JSON-ready: radians and degrees; None where there were no samples."""
        d: dict = {'name': self.name, 'count': self.count}
        for key in ('mean', 'std', 'rmse'):
            value = getattr(self, key)
            finite = bool(np.isfinite(value))
            d[key] = value if finite else None
            d[key + '_deg'] = float(np.degrees(value)) if finite else None
        return d


def error_stats(name: str, error) -> ErrorStats:
    """Statistics of the finite samples of ``error`` (NaN when there are none)."""
    e = np.asarray(error, dtype=float)
    e = e[np.isfinite(e)]
    if e.size == 0:
        return ErrorStats(name, float('nan'), float('nan'), float('nan'), 0)
    return ErrorStats(name, float(e.mean()), float(e.std()), float(np.sqrt(np.mean(e * e))), int(e.size))


@dataclass(frozen=True)
class DofResult:
    """One DoF: the estimate's stamps and values, the aligned reference, the error."""

    name: str
    stamps: np.ndarray
    estimate: np.ndarray
    reference: np.ndarray
    error: np.ndarray
    stats: ErrorStats


@dataclass(frozen=True)
class Evaluation:
    """Table II: one ``DofResult`` per DoF, in the estimate's joint order."""

    dofs: list[DofResult]

    @property
    def average(self) -> ErrorStats:
        """Plain mean of mean, std and RMSE over the DoFs that have samples."""
        rows = [d.stats for d in self.dofs if d.stats.count]
        if not rows:
            return ErrorStats('average', float('nan'), float('nan'), float('nan'), 0)
        return ErrorStats('average',
                          float(np.mean([r.mean for r in rows])),
                          float(np.mean([r.std for r in rows])),
                          float(np.mean([r.rmse for r in rows])),
                          int(sum(r.count for r in rows)))

    def to_dict(self) -> dict:
        """JSON-ready Table II."""
        return {'dofs': [d.stats.to_dict() for d in self.dofs], 'average': self.average.to_dict()}


def evaluate_joints(estimate: Mapping[str, Series], reference: Mapping[str, Series],
                    max_gap: Optional[float] = None) -> Evaluation:
    """Table II for every joint name present in both ``estimate`` and ``reference``.

    The reference is interpolated onto the estimate's stamps (``interpolate_angles``);
    estimate samples with no reference value are left out of the statistics.
    """
    names = [n for n in estimate if n in reference]
    if not names:
        raise ValueError(f'no joint name in common: estimate has {sorted(estimate)}, '
                         f'reference has {sorted(reference)}')
    dofs = []
    for name in names:
        t, est = (np.asarray(a, dtype=float) for a in estimate[name])
        if t.shape != est.shape or t.ndim != 1:
            raise ValueError(f'joint {name!r}: estimate stamps {t.shape} and values {est.shape} differ')
        ref = interpolate_angles(*reference[name], t, max_gap=max_gap)
        err = angle_error(est, ref)
        dofs.append(DofResult(name, t, est, ref, err, error_stats(name, err)))
    return Evaluation(dofs)


@dataclass(frozen=True)
class BinnedError:
    """Error statistics per bin of the reference angle (paper Fig. 5); empty bins left out."""

    centers: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    count: np.ndarray


def binned_error(angle, error, bin_width: float = np.radians(10.0)) -> BinnedError:
    """Mean and std of ``error`` in bins of ``angle`` of width ``bin_width`` (rad).

    Bin edges are multiples of ``bin_width``; samples where either is NaN are skipped.
    """
    if not bin_width > 0:
        raise ValueError(f'bin_width must be positive, got {bin_width}')
    a = np.asarray(angle, dtype=float)
    e = np.asarray(error, dtype=float)
    ok = np.isfinite(a) & np.isfinite(e)
    a, e = a[ok], e[ok]
    if a.size == 0:
        empty = np.zeros(0)
        return BinnedError(empty, empty, empty, np.zeros(0, dtype=int))
    index = np.floor(a / bin_width).astype(np.int64)
    bins, inverse, count = np.unique(index, return_inverse=True, return_counts=True)
    total = np.bincount(inverse, weights=e)
    mean = total / count
    var = np.bincount(inverse, weights=(e - mean[inverse]) ** 2) / count
    return BinnedError((bins + 0.5) * bin_width, mean, np.sqrt(var), count)


# ---------------------------------------------------------------- BROAD metric

def orientation_errors(q_est, q_ref) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Total, heading and inclination error (rad) of (n, 4) x, y, z, w quaternions.

    NaN where either quaternion has a NaN component. Inputs need not be unit.
    """
    q_est = np.atleast_2d(np.asarray(q_est, dtype=float))
    q_ref = np.atleast_2d(np.asarray(q_ref, dtype=float))
    if q_est.shape != q_ref.shape or q_est.shape[-1] != 4:
        raise ValueError(f'quaternion arrays must both be (n, 4), got {q_est.shape} and {q_ref.shape}')
    ok = np.isfinite(q_est).all(axis=1) & np.isfinite(q_ref).all(axis=1)
    total, heading, inclination = (np.full(len(q_est), np.nan) for _ in range(3))
    if ok.any():
        q = (Rotation.from_quat(q_est[ok]) * Rotation.from_quat(q_ref[ok]).inv()).as_quat()
        z, w = np.abs(q[:, 2]), np.abs(q[:, 3])
        total[ok] = 2.0 * np.arccos(np.clip(w, 0.0, 1.0))
        heading[ok] = 2.0 * np.arctan2(z, w)
        inclination[ok] = 2.0 * np.arccos(np.clip(np.sqrt(w * w + z * z), 0.0, 1.0))
    return total, heading, inclination


def rms(values, mask=None) -> float:
    """Root mean square of the finite ``values`` (where ``mask``); NaN when none."""
    v = np.asarray(values, dtype=float)
    if mask is not None:
        v = v[np.asarray(mask, dtype=bool)]
    v = v[np.isfinite(v)]
    return float(np.sqrt(np.mean(v * v))) if v.size else float('nan')


def broad_rmse(q_est, q_ref, movement=None) -> dict[str, float]:
    """BROAD's official figures (rad): RMS of total, heading, inclination error over ``movement``."""
    total, heading, inclination = orientation_errors(q_est, q_ref)
    if movement is not None and np.shape(movement) != total.shape:
        raise ValueError(f'movement mask {np.shape(movement)} does not match {total.shape} quaternions')
    return {'total': rms(total, movement), 'heading': rms(heading, movement),
            'inclination': rms(inclination, movement)}


def wxyz_to_xyzw(q) -> np.ndarray:
    """Scalar-first quaternions (BROAD, vqf) to ROS order."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def group_means(per_trial: Mapping[str, float], groups: Mapping[str, Sequence[str]]) -> dict[str, float]:
    """Plain mean of the trials' figures per group, over the trials present (groups with none left out)."""
    out = {}
    for group, trials in groups.items():
        values = [per_trial[t] for t in trials if t in per_trial]
        if values:
            out[group] = float(np.mean(values))
    return out
