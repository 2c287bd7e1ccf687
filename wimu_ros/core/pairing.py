"""Pair a sensor's IMU and magnetometer samples, and the dt rule (no rclpy).

The driver publishes ``imu/data_raw`` and ``imu/mag`` of one sample with the
same stamp, but DDS does not order two topics against each other. ``Pairer``
matches them by exact stamp so the live node and the offline processor see
the same pairs in the same order. IMUs from elsewhere may send magnetometer
samples at other instants or not at all; then each IMU sample takes the
newest magnetometer sample not after it (or None when there is none). A
stream whose first ``max_wait`` IMU samples came with no magnetometer sample
at all is taken to have none, and its samples pass straight through from
then on (until a magnetometer sample shows up).
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Optional


@dataclass
class Pair:
    stamp: float
    imu: Any
    mag: Optional[Any]


class Pairer:
    """Match IMU and mag samples by stamp; emits pairs in IMU stamp order.

    ``max_wait`` IMU samples may wait for their magnetometer sample; after
    that (or once a newer mag sample shows theirs was lost) they go out with
    the newest earlier mag sample.
    """

    def __init__(self, max_wait: int = 4, mag_memory: int = 16):
        self.max_wait = max_wait
        self.mag_memory = mag_memory
        self._imu: OrderedDict[float, Any] = OrderedDict()
        self._mag: OrderedDict[float, Any] = OrderedDict()
        self._seen_mag = False
        self._no_mag = False  # gave up waiting: an IMU without magnetometer
        self.unmatched = 0  # IMU samples sent without their own mag sample

    def add_imu(self, stamp: float, imu: Any) -> list[Pair]:
        if self._no_mag:
            return [Pair(stamp, imu, None)]
        if stamp in self._mag:
            return self._flush_before(stamp) + [Pair(stamp, imu, self._mag[stamp])]
        self._imu[stamp] = imu
        out = []
        if self._newest_mag() is not None and self._newest_mag() > stamp:
            out = self._flush_before(float('inf'))
        while len(self._imu) > self.max_wait:
            if not self._seen_mag:
                self._no_mag = True
                return out + self._flush_before(float('inf'))
            out.append(self._emit_oldest())
        return out

    def add_mag(self, stamp: float, mag: Any) -> list[Pair]:
        self._seen_mag = True
        self._no_mag = False
        self._mag[stamp] = mag
        while len(self._mag) > self.mag_memory:
            self._mag.popitem(last=False)
        out = self._flush_before(stamp)
        if stamp in self._imu:
            out.append(Pair(stamp, self._imu.pop(stamp), mag))
        return out

    def _newest_mag(self) -> Optional[float]:
        return next(reversed(self._mag)) if self._mag else None

    def _flush_before(self, stamp: float) -> list[Pair]:
        out = []
        while self._imu and next(iter(self._imu)) < stamp:
            out.append(self._emit_oldest())
        return out

    def _emit_oldest(self) -> Pair:
        stamp, imu = self._imu.popitem(last=False)
        mag = self._mag.get(stamp)
        if mag is None:
            self.unmatched += 1
            earlier = [s for s in self._mag if s <= stamp]
            mag = self._mag[earlier[-1]] if earlier else None
        return Pair(stamp, imu, mag)


class DtRule:
    """dt between a sensor's consecutive samples: the stamp difference.

    The first sample uses 1/rate_hz. A sample whose stamp does not advance
    gets 0: samples held up by a stall can arrive together with one stamp (the
    driver itself spaces its receive stamps 1 us apart, other sources may not),
    and the first of them already counted the time since the sample before
    (giving each 1/rate_hz instead over-counted the time, and the gyro
    integration turned the orientation too far: 11 deg of elbow flexion RMSE
    after one 68 ms stall at 100 Hz in fast motion). A stamp more than
    ``restart`` s back (the clock set back, a bag replayed again) starts the
    clock again with 1/rate_hz. The offline processor applies the same rule.
    """

    def __init__(self, rate_hz: float):
        self.nominal = 1.0 / float(rate_hz)
        self.restart = max(0.5, 10.0 * self.nominal)
        """s: a stamp further back than this starts the clock again (dt nominal)."""
        self._last: Optional[float] = None

    def __call__(self, stamp: float) -> float:
        last, self._last = self._last, stamp
        if last is None or stamp < last - self.restart:
            return self.nominal  # first sample, or the stamps started again (clock set back, a replay)
        if stamp <= last:
            self._last = last  # a stamp a little back does not move the clock back
            return 0.0
        return stamp - last
