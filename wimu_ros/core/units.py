"""What a sensor's numbers say about their unit (no rclpy).

REP 145 / sensor_msgs: linear_acceleration in m/s^2, angular_velocity in rad/s,
magnetic_field in tesla. Drivers of other IMUs get this wrong often enough (gauss or
microtesla in MagneticField, g in Imu, deg/s in angular_velocity) that a recording
from elsewhere is checked once per sensor on its first samples: a number whose size
fits another unit gets one line naming the topic and the field. Nothing is rescaled:
the orientation filter takes the magnetometer's and the accelerometer's direction, so
a field in gauss orients as one in tesla, but a gyroscope in deg/s turns 57 times too
far, and the line says which.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

MIN_SAMPLES = 20
"""Fewer finite samples than this are not judged."""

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


def gyro_note(topic: str, gyro: np.ndarray) -> Optional[str]:
    """A line when the gyroscope reads more than any gyroscope measures in rad/s (deg/s, then)."""
    n = _norms(gyro)
    if len(n) < MIN_SAMPLES or float(n.max()) <= GYRO_MAX:
        return None
    return (f'{topic}: angular_velocity up to {float(n.max()):.4g}, more than any gyroscope measures in rad/s: '
            'it looks like deg/s (x 0.01745 is rad/s); the orientation turns by it as if it were rad/s')
