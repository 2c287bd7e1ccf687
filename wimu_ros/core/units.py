"""What a sensor's numbers say about their unit (no rclpy).

REP 145 / sensor_msgs: linear_acceleration in m/s^2, angular_velocity in rad/s,
magnetic_field in tesla. Drivers of other IMUs get this wrong often enough (gauss or
microtesla in MagneticField, g in Imu, deg/s in angular_velocity) that a recording
from elsewhere is checked once per sensor and field (``SampleCheck``, live and offline
alike): a number whose size fits another unit gets one line naming the topic and the
field. Numbers that are no numbers (NaN, inf) drop their sample. Nothing is rescaled:
the orientation filter takes the magnetometer's and the accelerometer's direction, so
a field in gauss orients as one in tesla, but a gyroscope in deg/s turns 57 times too
far, and the line says which.
"""
from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np

MIN_SAMPLES = 20
"""linear_acceleration and magnetic_field are judged on their first this many finite samples
(a sensor that sends fewer is not judged)."""

MAG_TESLA = (5e-6, 5e-4)
"""T: the median field norm of a magnetometer in tesla (the Earth's 25-65 uT, steel nearby)."""

MAG_OTHER = (('gauss (x 1e-4 is tesla)', 0.05, 5.0), ('microtesla (x 1e-6 is tesla)', 5.0, 500.0),
             ('nanotesla (x 1e-9 is tesla)', 5e3, 5e5), ('milligauss (x 1e-7 is tesla)', 50.0, 5000.0))
"""(unit, low, high) of the median norm of the Earth's field in other units (the first match is named)."""

ACC_G = (0.7, 1.5)
"""the median norm of an accelerometer in g (gravity plus motion)."""

ACC_MS2 = (5.0, 20.0)

GYRO_MAX = 40.0
"""rad/s: no IMU gyroscope measures more (2000 deg/s is 34.9 rad/s); larger values are deg/s."""


def _norms(rows: np.ndarray) -> np.ndarray:
    rows = np.asarray(rows, dtype=float).reshape(-1, 3)
    n = np.linalg.norm(rows, axis=1)
    return n[np.isfinite(n)]


def mag_note(topic: str, field: np.ndarray) -> Optional[str]:
    """A line when the field's median norm is no field in tesla (None: it is, or too few samples)."""
    n = _norms(field)
    if len(n) < MIN_SAMPLES:
        return None
    med = float(np.median(n))
    if MAG_TESLA[0] <= med <= MAG_TESLA[1] or med == 0.0:
        return None
    unit = next((u for u, lo, hi in MAG_OTHER if lo <= med <= hi), None)
    return (f'{topic}: magnetic_field norm {med:.4g} (median of the first {len(n)} samples) is not a field in '
            f'tesla (the Earth\'s is 2.5e-05-6.5e-05 T)' + (f': it looks like {unit}' if unit else '')
            + '; used as it is (the orientation takes its direction only)')


def accel_note(topic: str, accel: np.ndarray) -> Optional[str]:
    """A line when the accelerometer's median norm is no specific force in m/s^2."""
    n = _norms(accel)
    if len(n) < MIN_SAMPLES:
        return None
    med = float(np.median(n))
    if ACC_MS2[0] <= med <= ACC_MS2[1]:
        return None
    unit = 'g (x 9.80665 is m/s^2)' if ACC_G[0] <= med <= ACC_G[1] else (
        'milli-g (x 0.00980665 is m/s^2)' if 700.0 <= med <= 1500.0 else None)
    return (f'{topic}: linear_acceleration norm {med:.4g} (median of the first {len(n)} samples) is not '
            'gravity in m/s^2 (9.81)' + (f': it looks like {unit}' if unit else '')
            + '; used as it is (rest detection and joint-axis lever arms assume m/s^2)')


def gyro_note(topic: str, norm: float, stamp_ns: int) -> str:
    """The line for a gyroscope sample beyond any gyroscope's range in rad/s (deg/s, then)."""
    return (f'{topic}: angular_velocity norm {norm:.4g} (the sample stamped {stamp_ns * 1e-9:.3f} s), more than any '
            'gyroscope measures in rad/s: it looks like deg/s (x 0.01745 is rad/s); the orientation turns by it '
            'as if it were rad/s')


def finite_note(topic: str, field: str, count: int, first_stamp_ns: int) -> str:
    """The line for samples dropped for a non-finite number in ``field`` (``SampleCheck``)."""
    what = 'sample' if count == 1 else 'samples'
    return (f'{topic}: {field} not finite (NaN or inf) in {count} {what}, the first stamped '
            f'{first_stamp_ns * 1e-9:.3f} s: dropped ({_DROPPED[field == "magnetic_field"]})')


_DROPPED = ('no orientation for them; the filter goes on from the next finite one, as after a lost sample',
            'their IMU samples pair as with a lost field message: with the last field before')


class SampleCheck:
    """One sensor's input checks, the same rule live (one sample at a time: the orientation
    node) and offline (rows in bulk: ``wimu process``); the notes come out in the same words.

    - Non-finite numbers (REP 145 has no NaN: a field not measured is covariance[0] = -1):
      an Imu sample whose linear_acceleration, or whose angular_velocity while provided, holds
      a NaN or an inf is dropped, and a MagneticField message with one (imu_tools' rule: a
      driver's way to say "no reading") is dropped too (its IMU sample pairs as with a lost
      field message). Counted per field; ``finite_note`` says how many.
    - Units: linear_acceleration (provided) and magnetic_field are judged once, on their first
      ``MIN_SAMPLES`` finite samples (``accel_note``, ``mag_note``); angular_velocity on every
      finite sample until one is beyond ``GYRO_MAX`` (``gyro_note`` of that sample).
    ``notes`` collects the unit lines in the order they were found; ``fresh()`` gives the
    ones not given out before (the node logs each once).
    """

    FIELDS = ('angular_velocity', 'linear_acceleration', 'magnetic_field')

    def __init__(self, imu_topic: str, mag_topic: str) -> None:
        self.imu_topic, self.mag_topic = imu_topic, mag_topic
        self.notes: list[str] = []
        self._given = 0
        self.dropped = dict.fromkeys(self.FIELDS, 0)
        self.first_dropped: dict[str, int] = {}
        self._accel: Optional[list] = []
        self._mag: Optional[list] = []
        self.gyro_open = True

    @property
    def wants_accel(self) -> bool:
        """Still collecting linear_acceleration for its unit (the caller reads its covariance then)."""
        return self._accel is not None

    @property
    def unsaid(self) -> bool:
        """Notes found that ``fresh`` has not given out yet."""
        return len(self.notes) != self._given

    # one sample (live) ------------------------------------------------------------------
    def imu(self, stamp_ns: int, accel, gyro, accel_provided: bool = True) -> bool:
        """False: the sample is to be dropped (a non-finite number). ``gyro`` None: not provided."""
        if not math.isfinite(accel[0] + accel[1] + accel[2]):
            return self._drop('linear_acceleration', stamp_ns)
        if gyro is not None:
            if not math.isfinite(gyro[0] + gyro[1] + gyro[2]):
                return self._drop('angular_velocity', stamp_ns)
            if self.gyro_open and gyro[0] * gyro[0] + gyro[1] * gyro[1] + gyro[2] * gyro[2] > GYRO_MAX * GYRO_MAX:
                self._gyro(stamp_ns, math.sqrt(gyro[0] * gyro[0] + gyro[1] * gyro[1] + gyro[2] * gyro[2]))
        if self._accel is not None and accel_provided:
            self._accel.append(accel)
            if len(self._accel) == MIN_SAMPLES:
                self._judge_accel()
        return True

    def mag(self, stamp_ns: int, field) -> bool:
        """False: the message is to be dropped (a non-finite number)."""
        if not math.isfinite(field[0] + field[1] + field[2]):
            return self._drop('magnetic_field', stamp_ns)
        if self._mag is not None:
            self._mag.append(field)
            if len(self._mag) == MIN_SAMPLES:
                self._judge_mag()
        return True

    # rows (offline) ---------------------------------------------------------------------
    def imu_rows(self, stamps: np.ndarray, accel: np.ndarray, gyro: np.ndarray, gyro_provided: np.ndarray,
                 accel_provided: np.ndarray) -> np.ndarray:
        """The rows to keep (bool); the same counts and notes as ``imu`` row by row."""
        bad_a = ~np.isfinite(accel.sum(axis=1))
        bad_g = ~bad_a & gyro_provided & ~np.isfinite(gyro.sum(axis=1))
        self._drop_rows('linear_acceleration', stamps, bad_a)
        self._drop_rows('angular_velocity', stamps, bad_g)
        keep = ~(bad_a | bad_g)
        if self.gyro_open:
            g = keep & gyro_provided
            with np.errstate(invalid='ignore', over='ignore'):
                n2 = np.where(g, np.square(gyro).sum(axis=1), 0.0)
            over = np.flatnonzero(g & (n2 > GYRO_MAX * GYRO_MAX))
            if len(over):
                k = int(over[0])
                self._gyro(int(stamps[k]), float(np.sqrt(gyro[k] @ gyro[k])))
        if self._accel is not None:
            rows = accel[keep & accel_provided][:MIN_SAMPLES - len(self._accel)]
            self._accel += [tuple(r) for r in rows.tolist()]
            if len(self._accel) == MIN_SAMPLES:
                self._judge_accel()
        return keep

    def mag_rows(self, stamps: np.ndarray, field: np.ndarray) -> np.ndarray:
        bad = ~np.isfinite(field.sum(axis=1))
        self._drop_rows('magnetic_field', stamps, bad)
        if self._mag is not None:
            self._mag += [tuple(r) for r in field[~bad][:MIN_SAMPLES - len(self._mag)].tolist()]
            if len(self._mag) == MIN_SAMPLES:
                self._judge_mag()
        return ~bad

    # ------------------------------------------------------------------------------------
    def fresh(self) -> list[str]:
        """Unit notes found since the last call."""
        out = self.notes[self._given:]
        self._given = len(self.notes)
        return out

    def dropped_notes(self) -> list[str]:
        """One line per field with samples dropped (``finite_note``)."""
        return [finite_note(self.mag_topic if f == 'magnetic_field' else self.imu_topic, f, n, self.first_dropped[f])
                for f, n in self.dropped.items() if n]

    def _drop(self, field: str, stamp_ns: int) -> bool:
        if not self.dropped[field]:
            self.first_dropped[field] = stamp_ns
        self.dropped[field] += 1
        return False

    def _drop_rows(self, field: str, stamps: np.ndarray, bad: np.ndarray) -> None:
        n = int(np.count_nonzero(bad))
        if n:
            if not self.dropped[field]:
                self.first_dropped[field] = int(stamps[np.argmax(bad)])
            self.dropped[field] += n

    def _gyro(self, stamp_ns: int, norm: float) -> None:
        self.gyro_open = False
        self.notes.append(gyro_note(self.imu_topic, norm, stamp_ns))

    def _judge_accel(self) -> None:
        note = accel_note(self.imu_topic, np.array(self._accel))
        self._accel = None
        if note:
            self.notes.append(note)

    def _judge_mag(self) -> None:
        note = mag_note(self.mag_topic, np.array(self._mag))
        self._mag = None
        if note:
            self.notes.append(note)


def dropped_first_note(topic: str, field: str, stamp_ns: int) -> str:
    """The line live says at a field's first sample dropped (its count goes on /diagnostics)."""
    return (f'{topic}: {field} not finite (NaN or inf) in the sample stamped {stamp_ns * 1e-9:.3f} s: such '
            f'samples are dropped ({_DROPPED[field == "magnetic_field"]}); counted on /diagnostics')


def input_status(where: str, check: SampleCheck, clock_state: str, clock_notes: list[str],
                 offset_s: Optional[float] = None, shift_ns: int = 0, other_notes: Sequence[str] = ()):
    """The /diagnostics status of one sensor's input (the orientation node): WARN while a unit
    note, a dropped sample, a clock of its own or an ``other_notes`` line (the combined mode
    without a field, ``core.constraint.no_field_note``) is there, else OK; never NaN.
    ``clock_state``: 'not checked', 'deciding', 'receive clock', 'own clock', 'no receive clock'."""
    from .health import OK, WARN, HealthStatus

    problems = check.notes + check.dropped_notes() + clock_notes + list(other_notes)
    level = WARN if problems else OK
    message = '; '.join(problems) if problems else f'REP 145 units, finite numbers; clock: {clock_state}'
    values = [('clock', clock_state),
              ('clock_offset_s', '' if offset_s is None else f'{offset_s:.6f}'),
              ('stamp_shift_s', f'{shift_ns * 1e-9:.6f}'),
              ('unit_notes', str(len(check.notes)))]
    values += [(f'dropped_{f}', str(n)) for f, n in check.dropped.items()]
    return HealthStatus(level, f'wimu input {where}', message, 'wimu_orientation', values)
