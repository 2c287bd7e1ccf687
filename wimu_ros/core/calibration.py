"""Per-sensor calibration: raw ADC counts -> SI (m/s^2 specific force, tesla, rad/s).

Three models share one interface (``Calibration``):

- ``DefaultCalibration``: the Shimmer2r datasheet values (core/shimmer.py).
- ``MinMaxCalibration``: the paper's 12-pose procedure. For each sensor axis and
  field, ``along`` is the mean reading of the chip channel carrying that axis
  with the axis pointing along the field (accel: along gravity, i.e. down; mag:
  along the field vector) and ``against`` the opposite. Normalised
  ``n = (raw - (along + against)/2) / ((along - against)/2)``; accel SI is
  ``-G0 * n`` (specific force), mag SI is ``field_strength_T * n``.
- ``EllipsoidCalibration``: ``SI = A (x - b)`` with a full 3x3 ``A`` (scale and
  cross-axis terms) per field, fitted to free rotation by ``fit_ellipsoid``.
  ``x`` is raw counts (domain ``counts``) or the default SI values (domain
  ``si``, for fits on recorded SI topics).

A Shimmer3 unit sends its own calibration (``core.shimmer3``); a file for it
says ``domain: device``: its input is the unit's calibrated SI values, so
the 12-pose or ellipsoid result applies on top of the unit's calibration
(``device_accel`` / ``device_mag``; ``require_device_domain`` refuses any
other file for a Shimmer3 unit).

Files are YAML, one per sensor (``sensor_<node_id>.yaml``), format described in
config/calibration/README.md. ``load`` validates strictly and raises
``CalibrationError`` naming the file and field; ``save`` is atomic.
"""
from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np

from wimu_ros.core import shimmer, yamlfile
from wimu_ros.core.frames import G0
from wimu_ros.core.limits import DEFAULT_FIELD_STRENGTH_T  # noqa: F401 (cal.DEFAULT_FIELD_STRENGTH_T)

FORMAT = 'wimu_ros/calibration'
VERSION = 1
AXES = ('x', 'y', 'z')
FIELDS = ('accel', 'mag')
METHODS = ('shimmer_default', 'minmax', 'ellipsoid')
ELLIPSOID_DOMAINS = ('counts', 'si', 'device')
MINMAX_DOMAINS = ('counts', 'device')
STILL_STD_SI = 0.1
"""Per-axis accel standard deviation (m/s^2) below which the sensor counts as still."""


class CalibrationError(ValueError):
    """A calibration file or fit is unusable; the message names file and field."""


def _now_iso() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


def _rows(counts) -> tuple[np.ndarray, bool]:
    """(n, 3) float rows and whether the input was a single (3,) vector."""
    a = np.asarray(counts, dtype=float)
    if a.shape == (3,):
        return a[None, :], True
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f'expected shape (3,) or (n, 3), got {a.shape}')
    return a, False


def _out(rows: np.ndarray, single: bool) -> np.ndarray:
    return rows[0] if single else rows


def channel_of_axis(alignment: np.ndarray) -> np.ndarray:
    """Index of the chip channel that carries each sensor axis (R: chip from sensor)."""
    return np.argmax(np.abs(np.asarray(alignment)), axis=0)


def accel_model(accel_range: str) -> shimmer.ChannelModel:
    """The Shimmer2r default accelerometer model for '1.5g' or '6g'."""
    try:
        return shimmer.ACCEL_RANGES[accel_range]
    except KeyError:
        raise ValueError(
            f'accel_range {accel_range!r}: expected one of {sorted(shimmer.ACCEL_RANGES)}') from None


@dataclass
class Calibration:
    """Common part: node id, gyro bias (rad/s, sensor axes) and provenance."""

    node_id: Optional[int] = None
    gyro_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    date: str = field(default_factory=_now_iso)
    sensor: Optional[str] = None
    note: Optional[str] = None

    method = 'abstract'

    def accel_si(self, counts) -> np.ndarray:
        """Accelerometer counts (n, 3) or (3,) -> specific force, m/s^2, sensor axes."""
        raise NotImplementedError

    def mag_si(self, counts) -> np.ndarray:
        """Magnetometer counts -> tesla, sensor axes."""
        raise NotImplementedError

    def gyro_si(self, counts) -> np.ndarray:
        """Gyro counts -> rad/s, sensor axes: Shimmer default minus the rest bias."""
        rows, single = _rows(counts)
        return _out(shimmer.GYRO.to_si(rows) - self.gyro_bias, single)

    def to_dict(self) -> dict[str, Any]:
        """Plain YAML-ready mapping (see config/calibration/README.md)."""
        d: dict[str, Any] = {
            'format': FORMAT, 'version': VERSION, 'method': self.method,
            'node_id': self.node_id, 'date': self.date,
        }
        if self.sensor is not None:
            d['sensor'] = self.sensor
        if self.note is not None:
            d['note'] = self.note
        d.update(self._fields_dict())
        d['gyro'] = {'bias_rad_s': [float(v) for v in self.gyro_bias]}
        return d

    def _fields_dict(self) -> dict[str, Any]:
        raise NotImplementedError


@dataclass
class DefaultCalibration(Calibration):
    """Shimmer2r datasheet calibration (offset 2048, 101 or 25 counts per m/s^2, ...)."""

    accel_range: str = '1.5g'

    method = 'shimmer_default'

    def __post_init__(self) -> None:
        self._accel = accel_model(self.accel_range)

    def accel_si(self, counts) -> np.ndarray:
        rows, single = _rows(counts)
        return _out(self._accel.to_si(rows), single)

    def mag_si(self, counts) -> np.ndarray:
        rows, single = _rows(counts)
        return _out(shimmer.MAG.to_si(rows), single)

    def _fields_dict(self) -> dict[str, Any]:
        return {'accel_range': self.accel_range}


def shimmer_default(accel_range: str = '1.5g', node_id: Optional[int] = None) -> DefaultCalibration:
    """The Shimmer2r default calibration for one sensor."""
    return DefaultCalibration(node_id=node_id, accel_range=accel_range)


@dataclass
class PoseRecord:
    """One averaged pose of the 12-pose procedure (counts, chip channels)."""

    field: str          # 'accel' | 'mag'
    axis: str           # 'x' | 'y' | 'z' (sensor axis)
    direction: str      # 'along' | 'against'
    samples: int
    mean: np.ndarray    # (3,) mean counts of all three channels
    spread: np.ndarray  # (3,) standard deviation of the counts

    def to_dict(self) -> dict[str, Any]:
        return {'field': self.field, 'axis': self.axis, 'direction': self.direction,
                'samples': int(self.samples), 'mean': [float(v) for v in self.mean],
                'spread': [float(v) for v in self.spread]}


@dataclass
class MinMaxCalibration(Calibration):
    """The paper's normalisation from along/against readings per axis and field.

    ``accel_along[i]`` etc. are counts of the chip channel carrying sensor axis i.
    """

    accel_along: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel_against: np.ndarray = field(default_factory=lambda: np.zeros(3))
    mag_along: np.ndarray = field(default_factory=lambda: np.zeros(3))
    mag_against: np.ndarray = field(default_factory=lambda: np.zeros(3))
    field_strength_T: float = DEFAULT_FIELD_STRENGTH_T
    samples_per_pose: int = 100
    poses: list[PoseRecord] = field(default_factory=list)
    domain: str = 'counts'
    """counts: Shimmer2r chip channels; device: a Shimmer3 unit's calibrated SI axes."""

    method = 'minmax'

    def __post_init__(self) -> None:
        for name in ('accel_along', 'accel_against', 'mag_along', 'mag_against'):
            setattr(self, name, np.asarray(getattr(self, name), dtype=float).reshape(3))
        self.gyro_bias = np.asarray(self.gyro_bias, dtype=float).reshape(3)
        if self.domain not in MINMAX_DOMAINS:
            raise ValueError(f"domain {self.domain!r}: expected one of {', '.join(MINMAX_DOMAINS)}")
        if self.domain == 'device':   # the unit's SI axes are already the sensor axes
            self._acc_ch = self._mag_ch = np.arange(3)
        else:
            self._acc_ch = channel_of_axis(shimmer.ACCEL_1_5G.alignment)
            self._mag_ch = channel_of_axis(shimmer.MAG.alignment)

    def device_accel(self, si) -> np.ndarray:
        """domain device: a Shimmer3 unit's calibrated accel -> the 12-pose normalisation."""
        return self.accel_si(si)

    def device_mag(self, si) -> np.ndarray:
        return self.mag_si(si)

    def normalised(self, fld: str, counts) -> np.ndarray:
        """The paper's normalised values (unit field = 1) for 'accel' or 'mag'."""
        rows, single = _rows(counts)
        ch = self._acc_ch if fld == 'accel' else self._mag_ch
        along = getattr(self, f'{fld}_along')
        against = getattr(self, f'{fld}_against')
        n = (rows[:, ch] - (along + against) / 2.0) / ((along - against) / 2.0)
        return _out(n, single)

    def accel_si(self, counts) -> np.ndarray:
        return -G0 * self.normalised('accel', counts)

    def mag_si(self, counts) -> np.ndarray:
        return self.field_strength_T * self.normalised('mag', counts)

    def _fields_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {'field_strength_T': float(self.field_strength_T),
                             'samples_per_pose': int(self.samples_per_pose)}
        if self.domain != 'counts':
            d['domain'] = self.domain
        for fld in FIELDS:
            along = getattr(self, f'{fld}_along')
            against = getattr(self, f'{fld}_against')
            d[fld] = {ax: {'along': float(along[i]), 'against': float(against[i]),
                           'max': float(max(along[i], against[i])),
                           'min': float(min(along[i], against[i]))}
                      for i, ax in enumerate(AXES)}
        d['poses'] = [p.to_dict() for p in self.poses]
        return d


@dataclass
class FieldFit:
    """``SI = matrix @ (x - offset)`` for one field, with fit quality."""

    offset: np.ndarray
    matrix: np.ndarray
    residual: float = 0.0   # RMS of (|SI| / target - 1)
    coverage: float = 1.0   # fraction of direction bins hit
    samples: int = 0

    def apply(self, x: np.ndarray) -> np.ndarray:
        return (x - self.offset) @ self.matrix.T

    def to_dict(self) -> dict[str, Any]:
        return {'offset': [float(v) for v in self.offset],
                'matrix': [[float(v) for v in row] for row in self.matrix],
                'residual': float(self.residual), 'coverage': float(self.coverage),
                'samples': int(self.samples)}


@dataclass
class EllipsoidCalibration(Calibration):
    """``SI = A (x - b)`` per field; x = raw counts or default SI (``domain``)."""

    accel: FieldFit = field(default_factory=lambda: FieldFit(np.zeros(3), np.eye(3)))
    mag: FieldFit = field(default_factory=lambda: FieldFit(np.zeros(3), np.eye(3)))
    domain: str = 'counts'
    accel_range: str = '1.5g'
    field_strength_T: float = DEFAULT_FIELD_STRENGTH_T

    method = 'ellipsoid'

    def __post_init__(self) -> None:
        if self.domain not in ELLIPSOID_DOMAINS:
            raise ValueError(f"domain {self.domain!r}: expected one of {', '.join(ELLIPSOID_DOMAINS)}")
        self.gyro_bias = np.asarray(self.gyro_bias, dtype=float).reshape(3)
        self._default = shimmer_default(self.accel_range)

    def accel_si(self, counts) -> np.ndarray:
        rows, single = _rows(counts)
        x = self._default.accel_si(rows) if self.domain == 'si' else rows
        return _out(self.accel.apply(x), single)

    def mag_si(self, counts) -> np.ndarray:
        rows, single = _rows(counts)
        x = self._default.mag_si(rows) if self.domain == 'si' else rows
        return _out(self.mag.apply(x), single)

    def device_accel(self, si) -> np.ndarray:
        """domain device: a Shimmer3 unit's calibrated accel (n, 3) -> A (x - b)."""
        return self.accel.apply(np.asarray(si, dtype=float))

    def device_mag(self, si) -> np.ndarray:
        return self.mag.apply(np.asarray(si, dtype=float))

    def _fields_dict(self) -> dict[str, Any]:
        return {'domain': self.domain, 'accel_range': self.accel_range,
                'field_strength_T': float(self.field_strength_T),
                'accel': self.accel.to_dict(), 'mag': self.mag.to_dict()}


def recalibrate_si(calib: Calibration, accel=None, mag=None, gyro=None,
                   accel_range: str = '1.5g') -> tuple[Optional[np.ndarray], ...]:
    """Apply ``calib`` to SI data that a driver produced with the Shimmer2r defaults.

    For offline tools on recorded ``imu/data_raw`` and ``imu/mag``: each given
    (n, 3) or (3,) array goes back to counts with the default model and
    through ``calib``; an ellipsoid fit made on SI data applies directly.
    Arguments left None come back as None.
    """
    nominal = {'accel': accel_model(accel_range), 'mag': shimmer.MAG, 'gyro': shimmer.GYRO}
    conv = {'accel': calib.accel_si, 'mag': calib.mag_si, 'gyro': calib.gyro_si}
    out: list[Optional[np.ndarray]] = []
    for name, si in (('accel', accel), ('mag', mag), ('gyro', gyro)):
        if si is None:
            out.append(None)
            continue
        rows, single = _rows(si)
        if isinstance(calib, EllipsoidCalibration) and calib.domain == 'si' and name != 'gyro':
            res = getattr(calib, name).apply(rows)
        else:
            res = conv[name](nominal[name].to_raw(rows))
        out.append(_out(res, single))
    return tuple(out)


# ------------------------------------------------- calibration on SI topics (REP 145)

FIT_ON_SI = ('fit one on the SI topics: wimu calibrate --method ellipsoid --from-bag BAG '
             '--prefix P --out FILE')


def for_si_topics(calib: Calibration, source: str) -> 'EllipsoidCalibration':
    """``calib`` if it can apply to SI topics (``P/imu/data_raw``, ``P/imu/mag`` of any
    REP 145 IMU): an ellipsoid fit made on such topics (``domain: si``). Anything else
    (a counts- or device-domain fit, the 12-pose procedure, the defaults) is the driver's and is
    refused with CalibrationError (one line naming ``source``): it must never be ignored."""
    if isinstance(calib, EllipsoidCalibration) and calib.domain == 'si':
        return calib
    what = f'method {calib.method}' + (f', domain {calib.domain}' if isinstance(calib, EllipsoidCalibration) else '')
    raise CalibrationError(f'{source}: {what}: a calibration for the driver (raw packets, or a unit\'s own '
                           f'readings), it cannot apply to SI topics; {FIT_ON_SI}')


def si_calibrations(specs, names) -> dict[str, 'EllipsoidCalibration']:
    """Sensor name -> SI calibration, from calibration files or folders (``specs``).

    ``names``: the sensors being processed (each prefix's last part). A file applies to
    the sensor its ``sensor`` field names, or, when it names none, to the only sensor
    there is. A folder contributes its ``*.yaml`` files that are SI fits of one of the
    sensors (others are for other sensors or for raw packets). Refused with one line
    (CalibrationError naming the file): a file that is not an SI fit, that names a sensor
    not being processed, that names none while several are, two files for one sensor, a
    folder with nothing for any of the sensors.
    """
    names = list(names)
    out: dict[str, EllipsoidCalibration] = {}
    origin: dict[str, str] = {}

    def take(path: Path, cal: 'EllipsoidCalibration') -> None:
        if cal.sensor is None:
            if len(names) != 1:
                raise CalibrationError(f'{path}: sensor: not set, and {len(names)} sensors are processed '
                                       f'({", ".join(names)}): fit it with --prefix P/<sensor>, or set sensor:')
            target = names[0]
        elif cal.sensor in names:
            target = cal.sensor
        else:
            raise CalibrationError(f'{path}: sensor: {cal.sensor!r} is not one of the sensors processed '
                                   f'({", ".join(names) or "none"})')
        if target in out:
            raise CalibrationError(f'{path}: a second calibration for sensor {target!r} (the first: '
                                   f'{origin[target]})')
        out[target], origin[target] = cal, str(path)

    for spec in specs:
        if not spec:
            continue
        path = Path(spec)
        if path.is_dir():
            found = 0
            for f in sorted(path.glob('*.yaml')):
                cal = load(f)
                if isinstance(cal, EllipsoidCalibration) and cal.domain == 'si' and (
                        cal.sensor in names or (cal.sensor is None and len(names) == 1)):
                    take(f, cal)
                    found += 1
            if not found:
                raise CalibrationError(f'{path}: no SI calibration (domain: si) for any of the sensors '
                                       f'processed ({", ".join(names)}); {FIT_ON_SI}')
            continue
        take(path, for_si_topics(load(path), str(path)))
    return out


def apply_si(calib: 'EllipsoidCalibration', accel=None, mag=None, gyro=None
             ) -> tuple[Optional[np.ndarray], Optional[np.ndarray], Optional[np.ndarray]]:
    """An SI calibration on SI samples ((n, 3) or (3,); None stays None, NaN rows stay NaN):
    accel and mag ``A (x - b)`` of their fits, gyro minus the rest bias."""
    out: list[Optional[np.ndarray]] = []
    for x, fn in ((accel, calib.accel.apply), (mag, calib.mag.apply), (gyro, lambda r: r - calib.gyro_bias)):
        if x is None:
            out.append(None)
            continue
        rows, single = _rows(x)
        out.append(_out(fn(rows), single))
    return out[0], out[1], out[2]


def for_nodes(calib: Calibration, node_ids, source: str) -> Calibration:
    """``calib`` (one file) for the raw packets of one of ``node_ids``: refused with one line
    when the file names no node (``node_id: null``, as an SI fit from a bag) or another one."""
    ids = sorted(int(n) for n in node_ids)
    if calib.node_id is None:
        raise CalibrationError(f'{source}: node_id: null: the file names no sensor node, so it cannot '
                               'apply to raw packets; give one with node_id (wimu calibrate --node-id N), '
                               'or read the SI topics with --prefix P')
    if calib.node_id not in ids:
        raise CalibrationError(f'{source}: node_id: {calib.node_id} is not a sensor processed here '
                               f'(node ids {", ".join(map(str, ids))})')
    return calib


# ---------------------------------------------------------------- ellipsoid fit

def direction_bins(n: int = 26) -> np.ndarray:
    """Unit vectors of n near-uniform direction bins (Fibonacci sphere)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def coverage(directions: np.ndarray, n_bins: int = 26, min_hits: int = 3) -> float:
    """Fraction of direction bins holding at least ``min_hits`` of the unit vectors."""
    d = np.asarray(directions, dtype=float)
    if len(d) == 0:
        return 0.0
    bins = direction_bins(n_bins)
    nearest = np.argmax(d @ bins.T, axis=1)
    hits = np.bincount(nearest, minlength=n_bins)
    return float(np.mean(hits >= min_hits))


def fit_ellipsoid(x, target: float, *, min_coverage: float = 0.6, n_bins: int = 26,
                  name: str = 'field', reference=None) -> FieldFit:
    """Fit ``|A (x - b)| = target`` to samples x (n, 3) of a constant-magnitude field.

    Least squares on the general quadric ``x^T M x + 2 v^T x = 1``; A is the
    symmetric positive square root of the normalised M (it holds the scales and
    the cross-axis terms; a pure rotation is not observable). Coverage is
    measured on ``reference`` (field vectors by a nominal calibration, so a
    degenerate fit cannot make a cluster look spread) or, without it, on the
    fitted directions. Raises ``CalibrationError`` when the samples do not span
    the sphere well enough.
    """
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3 or len(x) < 20:
        raise CalibrationError(f'{name}: need at least 20 samples of shape (n, 3), got {x.shape}')
    centre0 = x.mean(axis=0)
    scale0 = float(np.sqrt(np.mean(np.sum((x - centre0) ** 2, axis=1)))) or 1.0
    u = (x - centre0) / scale0   # conditioning
    X, Y, Z = u.T
    D = np.stack([X * X, Y * Y, Z * Z, 2 * Y * Z, 2 * X * Z, 2 * X * Y,
                  2 * X, 2 * Y, 2 * Z], axis=1)
    p, *_ = np.linalg.lstsq(D, np.ones(len(u)), rcond=None)
    M = np.array([[p[0], p[5], p[4]], [p[5], p[1], p[3]], [p[4], p[3], p[2]]])
    v = p[6:9]
    w, V = np.linalg.eigh(M)
    if np.any(w <= 0):
        raise CalibrationError(
            f'{name}: the samples do not lie on an ellipsoid (turn the sensor through '
            f'all orientations, slowly, and repeat)')
    c = -np.linalg.solve(M, v)
    k = 1.0 + c @ M @ c      # (u - c)^T M (u - c) = k
    S = V @ np.diag(np.sqrt(w / k)) @ V.T   # |S (u - c)| = 1
    A = S * (target / scale0)
    b = centre0 + scale0 * c
    fit = FieldFit(offset=b, matrix=A, samples=len(x))
    si = fit.apply(x)
    norm = np.linalg.norm(si, axis=1)
    fit.residual = float(np.sqrt(np.mean((norm / target - 1.0) ** 2)))
    ref = si if reference is None else np.asarray(reference, dtype=float)
    fit.coverage = coverage(ref / np.linalg.norm(ref, axis=1, keepdims=True).clip(1e-300), n_bins)
    if fit.coverage < min_coverage:
        hit = round(fit.coverage * n_bins)
        raise CalibrationError(
            f'{name}: orientation coverage {fit.coverage:.0%} ({hit} of {n_bins} direction '
            f'bins) is below {min_coverage:.0%}: turn the sensor slowly through all '
            f'orientations, including upside down and on each side, and record again')
    return fit


def still_mask(accel, window: int = 20, threshold: float = 0.05) -> np.ndarray:
    """Samples inside a sliding window whose per-axis accel std is below threshold.

    ``threshold`` is in the units of ``accel``; the mask marks every sample of
    each still window.
    """
    a = np.asarray(accel, dtype=float)
    mask = np.zeros(len(a), dtype=bool)
    if len(a) < window:
        return mask
    win = np.lib.stride_tricks.sliding_window_view(a, window, axis=0)  # (n-w+1, 3, w)
    still = np.all(win.std(axis=2) < threshold, axis=1)
    for start in np.flatnonzero(still):
        mask[start:start + window] = True
    return mask


def ellipsoid_from_samples(accel, mag, *, domain: str = 'counts', accel_range: str = '1.5g',
                           field_strength_T: float = DEFAULT_FIELD_STRENGTH_T,
                           gyro=None, min_coverage: float = 0.6, node_id: Optional[int] = None,
                           sensor: Optional[str] = None) -> EllipsoidCalibration:
    """Ellipsoid calibration of both fields from free-rotation samples.

    In the ``counts`` domain the fitted matrices are composed with the default
    chip->sensor alignment, so results are in sensor axes; in the ``si`` domain
    the inputs already are. ``gyro`` (same domain) gives a rest bias from the
    still parts of the recording, if any.
    """
    accel = np.asarray(accel, dtype=float)
    mag = np.asarray(mag, dtype=float)
    nominal = shimmer_default(accel_range)
    acc_ref = nominal.accel_si(accel) if domain == 'counts' else accel
    mag_ref = nominal.mag_si(mag) if domain == 'counts' else mag
    acc_fit = fit_ellipsoid(accel, G0, min_coverage=min_coverage, name='accel', reference=acc_ref)
    mag_fit = fit_ellipsoid(mag, field_strength_T, min_coverage=min_coverage, name='mag',
                            reference=mag_ref)
    if domain == 'counts':
        # SI = R^T S (raw - b): chip axes -> sensor axes as in ChannelModel.to_si
        acc_fit.matrix = accel_model(accel_range).alignment.T @ acc_fit.matrix
        mag_fit.matrix = shimmer.MAG.alignment.T @ mag_fit.matrix
    bias = np.zeros(3)
    if gyro is not None:
        g = np.asarray(gyro, dtype=float)
        threshold = STILL_STD_SI if domain != 'counts' else STILL_STD_SI * accel_model(accel_range).sensitivity[0]
        still = still_mask(accel, threshold=threshold)
        if np.any(still):
            g_si = shimmer.GYRO.to_si(g[still]) if domain == 'counts' else g[still]
            bias = g_si.mean(axis=0)
    note = None
    if domain == 'si':
        note = ('fitted on SI topics: A and b apply on top of the Shimmer2r default '
                'counts->SI conversion')
    elif domain == 'device':
        note = ("fitted on a Shimmer3 unit's SI topics: A and b apply on top of the unit's "
                'own calibration')
    return EllipsoidCalibration(node_id=node_id, sensor=sensor, gyro_bias=bias, accel=acc_fit,
                                mag=mag_fit, domain=domain, accel_range=accel_range,
                                field_strength_T=field_strength_T, note=note)


# ------------------------------------------------------------------ file I/O

class _Doc:
    """Strict reader of a parsed YAML mapping; every error names file and field."""

    def __init__(self, path: str, data: Any, prefix: str = '') -> None:
        self.path = path
        self.data = data
        self.prefix = prefix

    def fail(self, fld: str, msg: str) -> CalibrationError:
        return CalibrationError(f'{self.path}: {self.prefix}{fld}: {msg}')

    def get(self, fld: str, required: bool = True) -> Any:
        node = self.data
        walked = []
        for part in fld.split('.'):
            if not isinstance(node, dict):
                where = self.prefix + '.'.join(walked) if walked else self.prefix.rstrip('.')
                raise CalibrationError(f'{self.path}: {where or "<top>"}: '
                                       f'expected a mapping, got {type(node).__name__}')
            walked.append(part)
            if part not in node or node[part] is None:
                if required:
                    raise self.fail(fld, 'missing')
                return None
            node = node[part]
        return node

    def number(self, fld: str, required: bool = True, positive: bool = False) -> Optional[float]:
        v = self.get(fld, required)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.fail(fld, f'expected a finite number, got {v!r}')
        if positive and v <= 0:
            raise self.fail(fld, f'must be positive, got {v!r}')
        return float(v)

    def integer(self, fld: str, required: bool = True) -> Optional[int]:
        v = self.get(fld, required)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(fld, f'expected an integer, got {v!r}')
        return v

    def string(self, fld: str, required: bool = True) -> Optional[str]:
        v = self.get(fld, required)
        if v is None:
            return None
        if isinstance(v, (_dt.date, _dt.datetime)):
            return v.isoformat()
        if not isinstance(v, str):
            raise self.fail(fld, f'expected a string, got {v!r}')
        return v

    def array(self, fld: str, shape: tuple[int, ...]) -> np.ndarray:
        v = self.get(fld)
        try:
            a = np.array(v, dtype=float)
        except (TypeError, ValueError):
            raise self.fail(fld, f'expected numbers of shape {shape}, got {v!r}') from None
        if a.shape != shape:
            raise self.fail(fld, f'expected shape {shape}, got {a.shape}')
        if not np.all(np.isfinite(a)):
            raise self.fail(fld, 'contains a non-finite value')
        return a


def _common(doc: _Doc) -> dict[str, Any]:
    present = doc.get('gyro.bias_rad_s', required=False) is not None
    bias = doc.array('gyro.bias_rad_s', (3,)) if present else np.zeros(3)
    return {'node_id': doc.integer('node_id', required=False), 'gyro_bias': bias,
            'date': doc.string('date'), 'sensor': doc.string('sensor', False),
            'note': doc.string('note', False)}


def _load_minmax(doc: _Doc) -> MinMaxCalibration:
    vals: dict[str, np.ndarray] = {}
    for fld in FIELDS:
        along, against = np.zeros(3), np.zeros(3)
        for i, ax in enumerate(AXES):
            base = f'{fld}.{ax}'
            along[i] = doc.number(f'{base}.along')
            against[i] = doc.number(f'{base}.against')
            if along[i] == against[i]:
                raise doc.fail(base, f'along and against are equal ({along[i]}): the axis was '
                                     'not turned between the two poses')
            for key, want in (('max', max(along[i], against[i])), ('min', min(along[i], against[i]))):
                got = doc.number(f'{base}.{key}', required=False)
                if got is not None and not math.isclose(got, want, rel_tol=1e-9, abs_tol=1e-9):
                    raise doc.fail(f'{base}.{key}', f'is {got} but along/against give {want}')
        vals[f'{fld}_along'], vals[f'{fld}_against'] = along, against
    poses = []
    raw_poses = doc.get('poses', required=False) or []
    if not isinstance(raw_poses, list):
        raise doc.fail('poses', 'expected a list')
    for k, item in enumerate(raw_poses):
        sub = _Doc(doc.path, item, prefix=f'poses.{k}.')
        poses.append(PoseRecord(
            field=sub.string('field'), axis=sub.string('axis'), direction=sub.string('direction'),
            samples=sub.integer('samples'), mean=sub.array('mean', (3,)),
            spread=sub.array('spread', (3,))))
    samples = doc.integer('samples_per_pose', required=False)
    domain = doc.string('domain', required=False) or 'counts'
    if domain not in MINMAX_DOMAINS:
        raise doc.fail('domain', f"{domain!r}: expected one of {', '.join(MINMAX_DOMAINS)}")
    return MinMaxCalibration(
        **_common(doc), **vals, poses=poses, domain=domain,
        field_strength_T=doc.number('field_strength_T', positive=True),
        samples_per_pose=samples if samples is not None else 0)


def _load_fit(doc: _Doc, fld: str) -> FieldFit:
    A = doc.array(f'{fld}.matrix', (3, 3))
    if abs(np.linalg.det(A)) < 1e-300 or np.linalg.cond(A) > 1e8:
        raise doc.fail(f'{fld}.matrix', 'is singular')
    samples = doc.integer(f'{fld}.samples', required=False)
    return FieldFit(offset=doc.array(f'{fld}.offset', (3,)), matrix=A,
                    residual=doc.number(f'{fld}.residual', required=False) or 0.0,
                    coverage=doc.number(f'{fld}.coverage', required=False) or 0.0,
                    samples=samples or 0)


def _accel_range(doc: _Doc) -> str:
    r = doc.string('accel_range', required=False) or '1.5g'
    if r not in shimmer.ACCEL_RANGES:
        raise doc.fail('accel_range', f'{r!r}: expected one of {sorted(shimmer.ACCEL_RANGES)}')
    return r


def _load_ellipsoid(doc: _Doc) -> EllipsoidCalibration:
    domain = doc.string('domain')
    if domain not in ELLIPSOID_DOMAINS:
        raise doc.fail('domain', f"{domain!r}: expected one of {', '.join(ELLIPSOID_DOMAINS)}")
    return EllipsoidCalibration(
        **_common(doc), accel=_load_fit(doc, 'accel'), mag=_load_fit(doc, 'mag'),
        domain=domain, accel_range=_accel_range(doc),
        field_strength_T=doc.number('field_strength_T', positive=True))


PLAUSIBLE = {'accel': (300.0, 'm/s^2'), 'mag': (5e-3, 'T'), 'gyro': (60.0, 'rad/s')}
"""Largest magnitude a calibration may give anywhere in the 12-bit count range: 30 g,
5 mT and 60 rad/s are several times the Shimmer2r's full scales (6 g, 0.4 mT, 8.7 rad/s)."""
DEVICE_FULL_SCALE = {'accel': 16 * G0, 'mag': 8.1e-4}
"""domain device: the largest SI input per field (Shimmer3 wide-range accel 16 g, LSM303 8.1 Ga)."""
FIELD_STRENGTH_RANGE_T = (1e-6, 1e-3)
"""field_strength_T: the earth's field is 25..65 uT; outside 1 uT..1 mT it is a typo."""


def check_plausible(cal: Calibration, source: str) -> Calibration:
    """Refuse a calibration that gives physically impossible values (a typo like
    ``offset: [1e300, 0, 0]`` or ``field_strength_T: 1e30``): at every corner of the count
    range each field must come out finite and below ``PLAUSIBLE``."""
    strength = getattr(cal, 'field_strength_T', None)
    lo, hi = FIELD_STRENGTH_RANGE_T
    if strength is not None and not lo <= float(strength) <= hi:
        raise CalibrationError(f'{source}: field_strength_T: {strength!r} T is not plausible '
                               f'(expected {lo:g} .. {hi:g} T; the earth\'s field is about 45e-6)')
    corners = np.array([[x, y, z] for x in (0, 4095) for y in (0, 4095) for z in (0, 4095)] +
                       [[2048, 2048, 2048]], dtype=float)
    device = getattr(cal, 'domain', None) == 'device'
    for name, (limit, unit) in PLAUSIBLE.items():
        try:
            with np.errstate(all='ignore'):
                if device and name in DEVICE_FULL_SCALE:
                    # input: a Shimmer3 unit's SI values, at the corners of its full scale
                    x = (corners / 2047.5 - 1.0) * DEVICE_FULL_SCALE[name]
                    values = np.asarray(getattr(cal, f'device_{name}')(x), dtype=float)
                else:
                    values = np.asarray(getattr(cal, f'{name}_si')(corners), dtype=float)
        except (ValueError, TypeError, FloatingPointError, OverflowError) as exc:
            raise CalibrationError(f'{source}: {name}: unusable calibration ({exc})') from None
        mags = np.linalg.norm(values, axis=-1) if values.ndim == 2 else np.abs(values)
        if not np.all(np.isfinite(mags)) or np.max(mags) > limit:
            worst = float(np.nanmax(np.where(np.isfinite(mags), mags, np.inf)))
            raise CalibrationError(f'{source}: {name}: gives {worst:.3g} {unit} within the sensor\'s '
                                   f'count range; not plausible (at most {limit:g} {unit}): '
                                   'check its offsets and scales')
    return cal


def from_dict(data: Any, source: str = '<memory>') -> Calibration:
    """Build a calibration from a parsed mapping; ``source`` names it in errors.

    Physically impossible values are refused (``check_plausible``)."""
    return check_plausible(_from_dict(data, source), source)


def _from_dict(data: Any, source: str) -> Calibration:
    doc = _Doc(source, data)
    if not isinstance(data, dict):
        raise doc.fail('<top>', f'expected a mapping, got {type(data).__name__}')
    fmt = doc.string('format')
    if fmt != FORMAT:
        raise doc.fail('format', f'{fmt!r}: not a wimu_ros calibration file (expected {FORMAT!r})')
    version = doc.integer('version')
    if version != VERSION:
        raise doc.fail('version', f'{version}: this wimu_ros reads version {VERSION}')
    method = doc.string('method')
    if method == 'minmax':
        return _load_minmax(doc)
    if method == 'ellipsoid':
        return _load_ellipsoid(doc)
    if method == 'shimmer_default':
        return DefaultCalibration(**_common(doc), accel_range=_accel_range(doc))
    raise doc.fail('method', f'{method!r}: expected one of {list(METHODS)}')


def load(path) -> Calibration:
    """Read and validate one calibration file (YAML)."""
    return from_dict(yamlfile.read(path, CalibrationError), str(path))


def save(cal: Calibration, path) -> Path:
    """Write atomically (``yamlfile.write_atomic``)."""
    return yamlfile.write_atomic(path, yamlfile.dump(cal.to_dict()))


def require_device_domain(cal: Calibration, source: str = 'calibration file') -> None:
    """A Shimmer3 unit takes only a file made on top of its own calibration (``domain: device``)."""
    domain = getattr(cal, 'domain', None)
    if domain != 'device':
        raise CalibrationError(
            f'{source}: domain: is {domain!r} (method {cal.method}), but a Shimmer3 unit needs '
            "'device': a 12-pose or ellipsoid result on top of the unit's own calibration "
            '(`wimu calibrate --from-bag B --prefix P --on-device`)')


def path_for_node(directory, node_id: int) -> Path:
    """The calibration file of one sensor: ``<directory>/sensor_<node_id>.yaml``."""
    return Path(directory) / f'sensor_{int(node_id)}.yaml'


def load_for_node(directory, node_id: int) -> Optional[Calibration]:
    """The sensor's calibration from ``directory``, or None when it has no file.

    A file whose ``node_id`` is not ``node_id`` (a copied or renamed file of
    another sensor) is an error, not silently used.
    """
    path = path_for_node(directory, node_id)
    if not path.exists():
        return None
    cal = load(path)
    if cal.node_id != int(node_id):
        raise CalibrationError(
            f'{path}: node_id: is {cal.node_id}, expected {node_id} (file of another sensor?)')
    return cal


def load_or_default(directory, node_id: int, accel_range: str = '1.5g') -> tuple[Calibration, Optional[str]]:
    """The sensor's calibration, or the Shimmer2r default plus a warning to log once.

    ``directory`` may be empty/None (no calibration configured).
    """
    if directory:
        cal = load_for_node(directory, node_id)
        if cal is not None:
            return cal, None
        where = f'no {path_for_node(directory, node_id)}'
    else:
        where = 'no calibration_dir set'
    return (shimmer_default(accel_range, node_id),
            f'sensor {node_id}: {where}; using the Shimmer2r default calibration '
            f'(angles may be off by degrees: run `ros2 run wimu_ros calibrate`)')
