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

import numpy as np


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

    def add_batch(self, is_mag: np.ndarray, stamps: np.ndarray, imus: np.ndarray,
                  mags: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Events in arrival order, in bulk: the same pairs as ``add_imu``/``add_mag`` one by one.

        ``is_mag`` (n,) bool and integer ``stamps`` (n,) describe the events;
        ``imus`` holds one row per IMU event and ``mags`` one per mag event (in
        their order; rows of any array, e.g. structured). Returns the pairs'
        (stamps, imu rows, mag rows, has_mag): a mag row without its own sample
        is the zero row with has_mag False.

        Vectorised when the events are the regular stream (each sample's IMU
        and mag message next to each other, stamps rising); anything else goes
        through ``add_imu``/``add_mag`` event by event, so the result and the
        state left behind are always those of the per-event calls.
        """
        is_mag = np.asarray(is_mag, dtype=bool)
        stamps = np.asarray(stamps, dtype=np.int64)
        fast = self._batch_fast(is_mag, stamps, imus, mags)
        if fast is not None:
            return fast
        out_s, out_i, out_m, has = [], [], [], []
        imu_pos = np.cumsum(~is_mag) - 1
        mag_pos = np.cumsum(is_mag) - 1
        for k, (m, s) in enumerate(zip(is_mag.tolist(), stamps.tolist())):
            pairs = self.add_mag(s, mags[mag_pos[k]]) if m else self.add_imu(s, imus[imu_pos[k]])
            for p in pairs:
                out_s.append(p.stamp)
                out_i.append(p.imu)
                out_m.append(p.mag if p.mag is not None else _zero_row(mags))
                has.append(p.mag is not None)
        return (np.asarray(out_s, dtype=np.int64), _rows(out_i, imus), _rows(out_m, mags),
                np.asarray(has, dtype=bool))

    def _batch_fast(self, is_mag: np.ndarray, stamps: np.ndarray, imus: np.ndarray,
                    mags: np.ndarray) -> Optional[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """``add_batch`` for the regular stream; None when the events are not one."""
        n = len(stamps)
        if self._no_mag or len(self._imu) > 1 or self.max_wait < 1 or n == 0:
            return None
        head_s: list[int] = []
        head_i: list[Any] = []
        head_m: list[Any] = []
        start = 0
        newest = self._newest_mag()
        if self._imu:  # (a) one IMU sample waiting: the first event must be its mag
            (p_stamp, p_imu), = self._imu.items()
            if not (is_mag[0] and stamps[0] == p_stamp and (newest is None or p_stamp > max(self._mag))):
                return None
            head_s, head_i, head_m, start = [int(p_stamp)], [p_imu], [mags[0]], 1
        elif not is_mag[0] and newest is not None and stamps[0] == newest:  # (b) its mag came
            head_s, head_i, head_m, start = [int(newest)], [imus[0]], [self._mag[newest]], 1
        floor = max(self._mag) if self._mag else None
        if head_s:
            floor = head_s[0] if floor is None else max(floor, head_s[0])
        rest_m, rest_s = is_mag[start:], stamps[start:]
        m = len(rest_s) // 2
        a_m, b_m = rest_m[0:2 * m:2], rest_m[1:2 * m:2]
        a_s, b_s = rest_s[0:2 * m:2], rest_s[1:2 * m:2]
        if not (np.all(a_m != b_m) and np.all(a_s == b_s) and np.all(np.diff(a_s) > 0)):
            return None
        lone = len(rest_s) % 2 == 1
        last = a_s[-1] if m else None
        if lone and last is not None and not rest_s[-1] > last:
            return None
        lowest = a_s[0] if m else (rest_s[-1] if lone else None)
        if floor is not None and lowest is not None and not lowest > floor:
            return None
        # the regular stream: pair k is rows imu k and mag k of this batch (after the head)
        i0 = 1 if head_s and not self._imu else 0  # the head took IMU row 0 (case b)
        m0 = 1 if head_s and self._imu else 0      # the head took mag row 0 (case a)
        imu_rows = imus[i0:i0 + m]
        mag_rows = mags[m0:m0 + m]
        n_mag_batch = int(is_mag.sum())
        new_mags = list(zip(stamps[is_mag].tolist(), range(n_mag_batch)))
        for s_, k in new_mags[-self.mag_memory:]:
            self._mag[s_] = mags[k]
        while len(self._mag) > self.mag_memory:
            self._mag.popitem(last=False)
        if n_mag_batch:
            self._seen_mag = True
        self._imu.clear()
        if lone and not rest_m[-1]:
            self._imu[int(rest_s[-1])] = imus[len(imus) - 1]
        if head_s:
            return (np.concatenate([np.asarray(head_s, np.int64), a_s]),
                    _rows(head_i, imus, imu_rows), _rows(head_m, mags, mag_rows), np.ones(m + 1, bool))
        return a_s.copy(), imu_rows, mag_rows, np.ones(m, bool)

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


def _zero_row(like: np.ndarray) -> Any:
    return np.zeros(1, like.dtype)[0] if like.dtype.names else np.zeros(like.shape[1:], like.dtype)


def _rows(items: list[Any], like: np.ndarray, tail: Optional[np.ndarray] = None) -> np.ndarray:
    """Rows (as taken out of ``like``) stacked into an array of ``like``'s dtype, then ``tail``."""
    head = np.array(items, dtype=like.dtype).reshape((len(items), *like.shape[1:]))
    return head if tail is None else np.concatenate([head, tail])


CLOCK_SET_BACK = 0.5
"""s: a stamp (or receive time) this far before a sensor's last one means its clock was set back
(or a bag replayed again): the driver's receive stamps and ``DtRule`` start again. One constant,
independent of the rate, so both decide alike (at 10 Hz a 0.7 s set-back restarts both)."""

MAX_GAP = 1.5
"""s: a step between a sensor's stamps longer than this (and, for the fused filter, than
GAP_PERIODS sample periods) is a dropout, not one sample's interval: the fused filter starts
its orientation again after it (``orientation.FusedMethod``: the last gyro rate turned over
the whole gap is a random turn) and a joint constraint its heading offset
(``constraint.ChainCorrector``; no pair takes a parent gone that long). Shorter gaps are
bridged by the last rate as before: on the synthetic hinge chains (benchmarks/constraint.py's
held-out conditions) a 1 s gap of one sensor bridged gave 0.6-1.3 deg, started again 41 deg
for the second after it (the hinge axis near vertical then: the heading not yet observed);
gaps of 2-5 s started again 0.3-1.3 deg against 0.4-6.6 bridged (a 3 s gap of the parent up
to 173 deg for 16 s in tests/test_real_lab.py's chain)."""

GAP_PERIODS = 2.5
"""Sample periods: a step of up to this many is never a dropout for the fused filter, which
knows its sample time (``FusedMethod``: a dt over max(MAX_GAP, GAP_PERIODS * sample time));
without it, each step of a stream slower than 1 / MAX_GAP would start VQF again. So the two
limits are one rule at 1.67 Hz (GAP_PERIODS / MAX_GAP) and above, and only there:
``constraint.ChainCorrector`` takes MAX_GAP alone, since it sees stamps and not the sensors'
rates (its rows carry no sample time); below 1.67 Hz its joints start again at each step
over MAX_GAP while VQF goes on (at 1 Hz after one lost sample, at 0.5 Hz at every step).
Other gap limits are other rules: ``shimmer3.PacketStream.MAX_GAP`` (periods a packet may
skip and still be taken for one), ``evaluate``'s ``max_gap`` (the reference not
interpolated across)."""

RECEIVE_STEP = 1e-6
"""s between the receive stamps of one sensor's samples that arrive in one read."""


def set_back(stamp: float, last: float) -> bool:
    """True when ``stamp`` is more than CLOCK_SET_BACK s before ``last``: the clock starts again."""
    return stamp < last - CLOCK_SET_BACK


def receive_stamp(stamp: float, last: float) -> float:
    """A receive stamp kept strictly after ``last`` (RECEIVE_STEP apart), unless the clock was set
    back (``set_back``): then ``stamp`` itself, and the sensor's stamps start again."""
    return stamp if set_back(stamp, last) else max(stamp, last + RECEIVE_STEP)


def receive_stamps(counts: list[int], lost: list[int], rx_time: float, rate_hz: float,
                   last: float) -> list[float]:
    """Receive stamps of one sensor's packets read together (one packet, or a burst after a
    stall): packet i holds ``counts[i]`` samples and ``lost[i]`` packets were lost just before
    it. The samples are placed a period apart ending at ``rx_time``, as the samples of one
    packet, and a gap inside the read leaves room for the lost packets' samples (each as many
    as the packet after it), so the sample after the gap gets the gap's time as its dt; when
    that room does not fit after ``last`` (the sensor's last stamp), the samples go a period
    apart without it. Each stamp is then kept after the one before (``receive_stamp``; the
    first after ``last``). Stamped 1 us apart instead of a period, the first sample after a
    stall carried the stall's whole time as its dt and the gyro turned by its rate over it.
    One sample alone is stamped ``receive_stamp(rx_time, last)``, which the driver's hot paths
    call for it directly (``DriverCore._receive_stamps``, ``feed_reads``; test_pairing)."""
    starts, end = _sample_starts(counts, lost)
    if end != sum(counts) - 1 and _too_soon(rx_time - end / rate_hz, last):  # no room for the gap
        starts, end = _sample_starts(counts, None)
    stamps = []
    for start, n in zip(starts, counts):
        t0 = rx_time - (end - start) / rate_hz
        stamps += [t0 + k / rate_hz for k in range(n)] if n > 1 else [t0]
    if _too_soon(stamps[0], last):  # read too soon after the last stamp
        for j, stamp in enumerate(stamps):
            last = stamps[j] = receive_stamp(stamp, last)
    return stamps


def _sample_starts(counts: list[int], lost: Optional[list[int]]) -> tuple[list[int], int]:
    """Each packet's first sample's place (in periods from the read's first sample), room left
    for ``lost[i]`` packets of ``counts[i]`` samples before packet i > 0 (none for None), and
    the last sample's place."""
    starts, at = [0], counts[0]
    for i in range(1, len(counts)):
        n = counts[i]
        if lost is not None:
            at += lost[i] * n
        starts.append(at)
        at += n
    return starts, at - 1


def _too_soon(stamp: float, last: float) -> bool:
    """``stamp`` is not RECEIVE_STEP after ``last`` and the clock was not set back."""
    return not set_back(stamp, last) and stamp < last + RECEIVE_STEP


class DtRule:
    """dt between a sensor's consecutive samples: the stamp difference.

    The first sample uses 1/rate_hz. A sample whose stamp does not advance
    gets 0: samples held up by a stall can arrive together with one stamp (the
    driver spaces a burst's receive stamps a period apart, 1 us at least; other
    sources may not), and the first of them already counted the time since the sample before
    (giving each 1/rate_hz instead over-counted the time, and the gyro
    integration turned the orientation too far: 11 deg of elbow flexion RMSE
    after one 68 ms stall at 100 Hz in fast motion). A stamp set back
    (``set_back``: more than CLOCK_SET_BACK s back, the rule the driver's
    receive stamps use) starts the clock again with 1/rate_hz.
    """

    def __init__(self, rate_hz: float):
        self.nominal = 1.0 / float(rate_hz)
        self._last: Optional[float] = None

    def batch(self, stamps: np.ndarray) -> np.ndarray:
        """dt of consecutive samples in bulk: the same values as calling the rule on each.

        Vectorised while the stamps rise (the rule is then the differences);
        otherwise sample by sample.
        """
        stamps = np.asarray(stamps, dtype=np.float64)
        if len(stamps) == 0:
            return np.zeros(0)
        steps = np.diff(stamps)
        if self._last is not None and not stamps[0] > self._last or np.any(steps <= 0):
            return np.array([self(float(s)) for s in stamps])
        out = np.empty(len(stamps))
        out[0] = self.nominal if self._last is None else stamps[0] - self._last
        out[1:] = steps
        self._last = float(stamps[-1])
        return out

    def __call__(self, stamp: float) -> float:
        last, self._last = self._last, stamp
        if last is None or set_back(stamp, last):
            return self.nominal  # first sample, or the stamps started again (clock set back, a replay)
        if stamp <= last:
            self._last = last  # a stamp a little back does not move the clock back
            return 0.0
        return stamp - last
