"""Shimmer2r sensor constants and its raw-count model (no rclpy).

Calibrated value = R^-1 K^-1 (raw - b) (Shimmer's convention); the inverse,
raw = b + K R si, is what a simulated sensor sends. Values from
shared/protocol/TINYOS_SERIAL.md.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ADC_MAX = 4095
GAUSS = 1e-4  # tesla per gauss


@dataclass(frozen=True)
class ChannelModel:
    """Linear model of one 3-axis channel: SI = R^-1 K^-1 (raw - b)."""

    offset: np.ndarray        # b, counts (3,)
    sensitivity: np.ndarray   # K, counts per SI unit (3,) (diagonal)
    alignment: np.ndarray     # R (3, 3), chip axes from sensor axes

    def to_si(self, raw) -> np.ndarray:
        raw = np.asarray(raw, dtype=float)
        scaled = (raw - self.offset) / self.sensitivity
        # R is orthogonal: R^-1 = R^T; rows of `scaled` are samples
        return scaled @ self.alignment

    def to_raw(self, si) -> np.ndarray:
        si = np.asarray(si, dtype=float)
        return self.offset + (si @ self.alignment.T) * self.sensitivity


_ACC_R = np.array([[-1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]])
_GYR_R = np.array([[0, -1.0, 0], [-1.0, 0, 0], [0, 0, -1.0]])
_MAG_R = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0]])

ACCEL_1_5G = ChannelModel(np.full(3, 2048.0), np.full(3, 101.0), _ACC_R)
ACCEL_6G = ChannelModel(np.full(3, 2048.0), np.full(3, 25.0), _ACC_R)
# gyro: 2.73 counts per deg/s -> counts per rad/s
GYRO = ChannelModel(np.full(3, 1843.0), np.full(3, 2.73 * 180.0 / np.pi), _GYR_R)
# mag: 580 counts per gauss -> counts per tesla
MAG = ChannelModel(np.zeros(3), np.full(3, 580.0 / GAUSS), _MAG_R)

ACCEL_RANGES = {'1.5g': ACCEL_1_5G, '6g': ACCEL_6G}
