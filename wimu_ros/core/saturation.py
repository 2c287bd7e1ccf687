"""Accelerometer saturation: samples clipped at the sensor's range (no rclpy).

What real accelerometers do beyond their range: each axis on its own stops at its full-scale
code and stays there while the acceleration is beyond it (NXP's MMA8652 at +-2/4/8 g reads 0x7FF
or 0x800; the Shimmer2r's analog accelerometer read by a 12-bit ADC reads 0 or 4095). The code
it stops at is the same every time, but it need not be the nominal range (an ST LIS2DS12 set to
+-8 g stops at 0x7FE0 / 0x8020), nor the same on the two signs or on every axis once a
calibration's offsets and scales are applied. Some IMUs with a shock protection read values
drifting towards zero far beyond the range (MicroStrain: over twice the range): not a flat top,
and not found here. Full-scale ranges of MEMS accelerometers are +-2 g and up (2, 4, 8, 16 g;
the Shimmer2r at 1.5 g stops near 2 g after its calibration).

So a clip is found as what it is, not as a large norm (real fast motion has large accelerations
that are right and that the filter must keep): per axis and sign, the running extreme of the
readings beyond ``MIN_G``; a reading equal to it (within ``REL_TOL``, a few counts of a 16-bit
converter) counts as another hit of that level, a larger one starts a new level. A level hit
``REPEATS`` times, and more often than the readings just under it (within ``NEAR``, 1 %: since
it was set and the few before), is the sensor's range: that hit and every later reading at it
is clipped (a flat top of three samples, or one sample at the same value in three shocks). A
rail collects every reading beyond it, the values a little under it are passed quickly; a
smooth top read in coarse steps (a 12-bit +-2 g accelerometer's 1 mg, readings in integer mg,
0.01 m/s^2) reads its highest value again at later peaks, but the values just under it far
more often: no range (a noise-free periodic signal sampled alike at every peak still can be
taken for one). A sensor whose range is known (``limits``) has every reading at its limit
clipped at once, and no other. The test is causal
(a sample is judged on what came before it), so the live node and ``wimu process`` agree.

A clipped sample's acceleration is not the specific force: the fused filter is not given it for
its tilt (VQF skips a zero accelerometer sample; the gyroscope still turns it), nor the rest of
that shock: the samples after it while the norm stays beyond ``MIN_G``. Where nothing is clipped
nothing changes.
"""
from __future__ import annotations

from collections import deque
from typing import Optional

import numpy as np

G = 9.80665
MIN_G = 1.5
"""g: readings of an axis beyond this can be a clip (every MEMS range is +-2 g or more)."""
REL_TOL = 1e-4
"""A reading within this fraction of a level is at it (a few counts of 16 bits at 2 g)."""
REPEATS = 3
"""Hits of one level before it is taken for the range (a flat top of three samples, or three
shocks at the same value): one or two equal readings can be a smooth peak's top."""
NEAR = 0.01
"""A reading under a level by less than this fraction of it (and more than REL_TOL) is near it: a
level is a range only while it has more hits than such near readings (``SaturationDetector``)."""
RECENT = 4
"""Readings of an axis and sign beyond ``min`` before a new level that are looked at for ``NEAR``."""
MAX_SPANS = 8
"""Shocks named in the warning (the rest counted)."""
KNOWN_RANGE_MARGIN = 0.02
"""A reading within this fraction of a range given in g is at it: a converter may stop a little short
of its nominal full scale (0x7FE0 of 0x7FFF), a driver's offset correction moves the stop."""


def range_limits(range_g: float) -> tuple[np.ndarray, np.ndarray]:
    """``SaturationDetector`` limits (lo, hi) m/s^2 per axis of a range of +-range_g g."""
    top = float(range_g) * G * (1.0 - KNOWN_RANGE_MARGIN)
    return np.full(3, -top), np.full(3, top)


class SaturationDetector:
    """Causal clip detection on accelerometer rows (m/s^2), streaming (``step``) or in bulk
    (``rows``), the same answer either way and across batches.

    ``limits``: the range when it is known, (lo (3,), hi (3,)) m/s^2 per axis; readings at or
    beyond it (within REL_TOL) are clipped from the first, and only those (a limit under
    ``min_g``, a 1.5 g range's 1.47 g, lowers the norm a sample must reach to be looked at, and
    a shock's tail, to it). Counts: ``clipped`` (samples with an
    axis at its range), ``skipped`` (those and the rest of their shocks)."""

    def __init__(self, limits: Optional[tuple] = None, min_g: float = MIN_G, rel_tol: float = REL_TOL,
                 repeats: int = REPEATS) -> None:
        self.min = float(min_g) * G
        self.tol = float(rel_tol)
        self.repeats = int(repeats)
        self.limits = None if limits is None else (np.asarray(limits[0], float), np.asarray(limits[1], float))
        if self.limits is not None:  # a range under min_g (1.5 g given): its readings are looked at too
            self.min = min(self.min, float(np.min(np.abs(np.concatenate(self.limits)))) * (1.0 - self.tol))
        self.level = [0.0] * 6
        """Per axis and sign (x+, x-, y+, ...): the running extreme |reading| beyond ``min``."""
        self.hits = [0] * 6
        self.near = [0] * 6
        """Per axis and sign: readings just under the level (within ``NEAR``): since it was set, and
        the ``RECENT`` readings beyond ``min`` before it (a smooth top's rising side)."""
        self.recent = [deque(maxlen=RECENT) for _ in range(6)]
        self.in_shock = False
        """The last sample was skipped and its norm beyond ``min``: the next one may be its tail."""
        self.clipped = 0
        self.skipped = 0
        self.ranges: dict[int, float] = {}
        """Per axis and sign: the level taken for the range (m/s^2, its magnitude) while no reading
        went beyond it."""
        self.found: dict[int, float] = {}
        """Every level ever taken for a range (for the warning)."""

    def step(self, a) -> bool:
        """One sample (3 numbers, or None / non-finite: not judged, ends a shock): True when the
        filter must not take its acceleration."""
        if a is None:
            self.in_shock = False
            return False
        x, y, z = float(a[0]), float(a[1]), float(a[2])
        n2 = x * x + y * y + z * z
        if not n2 >= self.min * self.min:  # (NaN: False) no clip, and a shock is over
            self.in_shock = False
            return False
        clip = False
        for j, v in enumerate((x, y, z)):
            if self._axis(j, v):
                clip = True
        if clip:
            self.clipped += 1
        skip = clip or self.in_shock
        self.in_shock = skip
        self.skipped += skip
        return skip

    def _axis(self, j: int, v: float) -> bool:
        m = abs(v)
        if self.limits is not None:  # the range known: only readings at it (no flat tops to guess)
            return m >= (self.limits[1][j] if v > 0 else -self.limits[0][j]) * (1.0 - self.tol)
        if m < self.min:
            return False
        k = 2 * j + (v < 0)
        level = self.level[k]
        recent = self.recent[k]
        recent.append(m)
        if m > level * (1.0 + self.tol):  # beyond every reading so far: a new level (not a range yet)
            lo, hi = m * (1.0 - NEAR), m * (1.0 - self.tol)
            self.level[k], self.hits[k] = m, 1
            self.near[k] = sum(lo <= r < hi for r in recent)
            self.ranges.pop(k, None)
        elif m >= level * (1.0 - self.tol):
            self.hits[k] += 1
            if self.hits[k] >= self.repeats and self.hits[k] > self.near[k]:
                self.ranges.setdefault(k, level)
                self.found.setdefault(k, level)
                return True
            self.ranges.pop(k, None)
        elif m >= level * (1.0 - NEAR):  # just under the level: a smooth top's, not a rail's
            self.near[k] += 1
            if self.near[k] >= self.hits[k]:
                self.ranges.pop(k, None)
        # another axis's range (one full-scale setting for all axes): the same value is a clip here too
        return any(abs(m - r) <= self.tol * r for r in self.ranges.values())

    def rows(self, acc: np.ndarray) -> np.ndarray:
        """``step`` of every row of acc (n, 3) in order -> (n,) bool; rows whose norm is under
        ``min`` (or not finite) are not looked at one by one."""
        acc = np.asarray(acc, float)
        n = len(acc)
        out = np.zeros(n, dtype=bool)
        with np.errstate(invalid='ignore'):
            cand = np.flatnonzero(np.einsum('ij,ij->i', acc, acc) >= self.min * self.min)
        if not cand.size:
            if n:
                self.in_shock = False
            return out
        prev = -1
        for i in cand.tolist():
            if i != prev + 1:
                self.in_shock = False  # a row under the threshold in between ended the shock
            out[i] = self.step(acc[i])
            prev = i
        if n and prev != n - 1:
            self.in_shock = False
        return out

    def range_text(self) -> str:
        """The levels taken for the range, e.g. 'x +39.23, z -39.23 m/s^2 (4.00 g)'."""
        parts = [f"{'xyz'[k // 2]} {'-' if k % 2 else '+'}{v:.2f}" for k, v in sorted(self.found.items())]
        if not parts:
            if self.limits is None:
                return 'no range'
            return f'the range given, +-{self.limits[1].max() / G / (1.0 - KNOWN_RANGE_MARGIN):g} g'
        top = max(self.found.values()) / G
        return ', '.join(parts) + f' m/s^2 (up to {top:.2f} g)'


class SaturationLog:
    """One sensor's skipped samples by time (its shocks), for the one warning (``note``)."""

    def __init__(self, where: str) -> None:
        self.where = where
        self.first: Optional[float] = None
        """s: the sensor's first sample (the spans are said from it)."""
        self.spans: list[list[float]] = []
        """[start s, end s] of each shock (skipped samples in a row)."""
        self._prev = False

    def add(self, stamps_s, skipped) -> None:
        """A batch's stamps (s) and its ``accel_skipped`` mask (``FusedMethod``), in order."""
        stamps_s = np.asarray(stamps_s, float)
        skipped = np.asarray(skipped, bool)
        if not len(stamps_s):
            return
        if self.first is None:
            self.first = float(stamps_s[0])
        for i in np.flatnonzero(skipped).tolist():
            t = float(stamps_s[i])
            if (skipped[i - 1] if i else self._prev) and self.spans:
                self.spans[-1][1] = t
            else:
                self.spans.append([t, t])
        self._prev = bool(skipped[-1])

    def add_one(self, stamp_s: float, skipped: bool) -> None:
        """``add`` of one sample (the live node)."""
        if self.first is None:
            self.first = stamp_s
        if skipped:
            if self._prev and self.spans:
                self.spans[-1][1] = stamp_s
            else:
                self.spans.append([stamp_s, stamp_s])
        self._prev = skipped

    def note(self, detector: SaturationDetector) -> Optional[str]:
        """The warning line (None when nothing was skipped)."""
        if not detector.skipped:
            return None
        t0 = self.first or 0.0
        shown = ', '.join(f'{a - t0:.2f}-{b - t0:.2f} s' if b > a else f'{a - t0:.2f} s'
                          for a, b in self.spans[:MAX_SPANS])
        more = len(self.spans) - MAX_SPANS
        tail = detector.skipped - detector.clipped
        return (f'{self.where}: the accelerometer saturated: {_count(detector.clipped, "sample")} with an axis at '
                f'its range ({detector.range_text()}) in {_count(len(self.spans), "shock")} ({shown}'
                + (f' and {more} more' if more > 0 else '') + ' after the first sample); '
                + (f'those and {tail} more in the same shocks were' if tail else
                   'those were' if detector.clipped > 1 else 'it was')
                + ' not used for the tilt (the gyroscope alone turned the orientation there)')

    def first_line(self, detector: SaturationDetector) -> str:
        """The live node's warning at a sensor's first clipped sample (the counts follow on
        /diagnostics: ``status``)."""
        return (f'{self.where}: the accelerometer saturated (an axis at its range, {detector.range_text()}): '
                'such samples and the rest of their shocks are not used for the tilt (the gyroscope alone '
                f'turns the orientation there); counts on /diagnostics (wimu accelerometer {self.where})')

    def status(self, detector: SaturationDetector):
        """The /diagnostics status of the sensor's accelerometer (core.health.HealthStatus): WARN
        with ``note`` once a sample was skipped."""
        from .health import OK, WARN, HealthStatus
        note = self.note(detector)
        values = [('accel_clipped', str(detector.clipped)), ('accel_skipped', str(detector.skipped)),
                  ('shocks', str(len(self.spans)))]
        return HealthStatus(WARN if note else OK, f'wimu accelerometer {self.where}',
                            note or 'not saturated', 'wimu_orientation', values)


def _count(n: int, word: str) -> str:
    return f'{n} {word}' + ('' if n == 1 else 's')
