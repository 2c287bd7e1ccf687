"""A sensor's sample rate from its header stamps (no rclpy).

Every entry point (the orientation node, ``wimu process``, ``core.pipeline``)
measures each sensor's rate here and gives it to the orientation filter; a rate
that was configured becomes a check: a warning when the stamps say otherwise by
more than ``TOLERANCE``, and the measured rate is used.

``estimate_rate`` is the estimator: the median of the positive stamp
differences gives a first period (robust to lost samples, jitter and a few
stamps of samples read in a burst). Each sample then gets its period index
(each difference counts the whole number of periods it makes up: a gap of three
periods counts three, the short steps inside a burst count none), and the
period is the median slope of stamp over index across all pairs of samples
(Theil-Sen: a late first stamp or a few jittered ones do not move it).
When bursts make up most of the window (the median of all differences, zeros
included, is under half the mean one: a link that delivers samples in batches, or
a catch-up after a stall at start-up) the rate is the samples of the bursts after
the first one, up to the last complete one, over the time from the first burst's
arrival to the last complete one's (a burst holds the samples taken since the
burst before it). The
result is rounded to six significant digits (so a 100 Hz stream stamped in
whole nanoseconds measures exactly 100.0).

``RateGate`` applies it to a stream: it measures over windows of ``window``
samples and decides on the first window it can trust: one that agrees with the
window before it (within half of ``TOLERANCE``), or, at once, one that agrees with
the configured rate and whose sample count over its span gives the same rate, with
no sample in a burst (no loss, burst or start-up catch-up in it). One window alone
cannot tell otherwise: a window read wholly or half in one catch-up burst after a
start-up stall has as many samples as its span says, at a rate above the true one.
A rate above ``limits.RATE_HZ`` (``MAX_HZ``: the inside of a burst) is never
trusted; after ``MAX_HOLD`` samples it takes the estimate over the stamps since the
last burst once they fill two windows, holds a burst that goes on through up to
``LONGEST_HOLD`` samples, and ends the hold at ``MAX_HOLD`` for stamps that do not
advance (the configured or fallback rate then, with a warning). It holds the samples back while it measures when ``hold`` is set (the fused
filter needs its sample time before its first sample; the mean methods do not
use dt and are never held), then gives each sample its dt by
``pairing.DtRule`` at the measured rate.
"""
from __future__ import annotations

from typing import Any, Optional, Sequence

import numpy as np
import numpy.ma  # noqa: F401  (np.median imports it at its first call: here, not at a live node's first rate estimate)

from .limits import RATE_HZ
from .pairing import DtRule

WINDOW = 20
"""Samples measured before the rate is decided."""

MAX_HOLD = 4 * WINDOW
"""Held samples after which a stream with no usable stamp differences goes on at the fallback rate,
and one whose windows never agreed on the stamps since its last burst."""

LONGEST_HOLD = 5 * MAX_HOLD
"""Held samples after which a stream still in a burst (its samples read together) goes on at the
configured (or fallback) rate."""

MAX_HZ = RATE_HZ.hi
"""The highest rate a sensor can be given (``rate_hz``'s limit): a window measuring more is
the inside of a burst (samples read together, stamped 1 us apart), not a sample rate."""


def _plausible(rate: Optional[float]) -> Optional[float]:
    """``rate``, or None when it is above MAX_HZ."""
    return None if rate is None or rate > MAX_HZ else rate


BURST_FRACTION = 0.25
"""A step shorter than this fraction of a window's mean spacing is a sample read in a burst."""


def _burst_steps(stamps_ns: Sequence[int], shortest_ns: Optional[float] = None) -> np.ndarray:
    """Which steps between the stamps (integer ns) are inside a burst (samples read together,
    stamped on arrival: a catch-up after a stall packs them microseconds apart): the steps
    shorter than the shortest interval the stream can have, ``shortest_ns``; None:
    BURST_FRACTION of the stamps' own mean step.

    The one burst rule of the module, with the shortest interval its caller knows: a quarter
    of a window's mean spacing (``_no_burst``), or, over all the held stamps once no two
    windows agreed (``_since_burst``), that of any sensor, 1 / MAX_HZ: their mean is no
    spacing then (the stalls and bursts that kept the windows apart are in it). Measured on
    4000 random streams (5-500 Hz, jitter, stalls, bursts 1 us - 5 ms apart, batches, loss):
    a quarter of the mean of all held stamps there changed 181 decided rates (many to the
    fallback), 1 / MAX_HZ in the window check 3-15 (better and worse; sub-ms jitter at 500 Hz taken as
    bursts)."""
    d = np.diff(np.asarray(stamps_ns, dtype=np.int64))
    if shortest_ns is None:
        shortest_ns = BURST_FRACTION * float(d.mean()) if d.size else 0.0
    return d < shortest_ns


def _since_burst(stamps_ns: list[int]) -> list[int]:
    """The stamps after the last burst in them (a step under 1 / MAX_HZ: no sample interval)."""
    burst = np.flatnonzero(_burst_steps(stamps_ns, 1e9 / MAX_HZ))
    return stamps_ns[int(burst[-1]) + 1:] if burst.size else stamps_ns

TOLERANCE = 0.05
"""A configured rate further than this (relative) from the measured one is reported."""

FALLBACK_HZ = 20.0
"""The rate used when the stamps cannot tell and none is configured (the WIMU's Table I)."""


def estimate_rate(stamps: Sequence[float], unit: float = 1.0) -> Optional[float]:
    """Sample rate (Hz) of stamps in arrival order; None when no two stamps differ.

    ``unit``: seconds per stamp unit (1e-9 for integer nanoseconds, whose
    differences are then exact: float seconds since 1970 resolve only 0.2 us).
    See the module docstring for the method.
    """
    t = np.asarray(stamps)
    if t.ndim != 1 or t.size < 2:
        return None
    if t.dtype.kind in 'iu':
        d = np.diff(t.astype(np.int64)).astype(float) * unit
    else:
        t = t.astype(float)
        if not np.all(np.isfinite(t)):
            return None
        d = np.diff(t) * unit
    pos = d[d > 0]
    if pos.size == 0:
        return None
    period = float(np.median(pos))
    mean = float(pos.sum()) / (t.size - 1)
    if float(np.median(np.maximum(d, 0.0))) < 0.5 * mean:
        # mostly bursts (samples read together, stamped on arrival): the median is the
        # spacing inside a burst. A burst holds the samples taken since the one before it
        # arrived, so the bursts after the first one, up to the last complete one, were
        # taken between the first burst's arrival and the last complete one's
        starts = np.flatnonzero(d > 0.5 * mean) + 1
        if starts.size >= 3:
            rate = (starts[-1] - starts[1]) / (float(t[starts[-2]] - t[starts[0]]) * unit)
        elif starts.size == 2:  # one whole burst: its samples over its span
            rate = (starts[1] - starts[0]) / (float(t[starts[1]] - t[starts[0]]) * unit)
        else:
            rate = 1.0 / mean
    else:
        periods = np.rint(np.where(d > 0, d, 0.0) / period)  # whole periods in each difference
        k = np.concatenate([[0.0], np.cumsum(periods)])      # each sample's period index
        rel = np.concatenate([[0.0], np.cumsum(d)])          # its stamp, from the first
        if k[-1] == 0:
            return float(f'{1.0 / period:.6g}')
        if t.size <= 400:  # every pair of samples (Theil-Sen)
            i, j = np.triu_indices(t.size, 1)
        else:              # long series: each sample with the one half the series later
            i = np.arange(t.size - t.size // 2)
            j = i + t.size // 2
        dk = k[j] - k[i]
        use = dk > 0
        rate = 1.0 / float(np.median((rel[j] - rel[i])[use] / dk[use]))
    return float(f'{rate:.6g}')


def _count_rate(stamps_ns: Sequence[int]) -> Optional[float]:
    """Samples per second from the first stamp to the last (right only with no loss or burst)."""
    span = (stamps_ns[-1] - stamps_ns[0]) * 1e-9
    return (len(stamps_ns) - 1) / span if span > 0 else None


def _no_burst(stamps_ns: Sequence[int]) -> bool:
    """No step of the window is inside a burst (``_burst_steps`` at its own mean spacing)."""
    return len(stamps_ns) > 1 and not _burst_steps(stamps_ns).any()


def _agree(a: float, b: Optional[float]) -> bool:
    return b is not None and abs(a / b - 1.0) <= 0.5 * TOLERANCE


def differs(measured: float, configured: Optional[float], tolerance: float = TOLERANCE) -> bool:
    """The configured rate is off the measured one by more than ``tolerance``."""
    return configured is not None and abs(measured / configured - 1.0) > tolerance


class RateGate:
    """One sensor's stream: rate measured from the stamps, then each sample's dt.

    One sample at a time (the node): ``push(stamp_ns, item)`` returns the (dt, item)
    pairs that can go on now (in order; dt in s, by ``DtRule`` on ``stamp_ns * 1e-9``);
    ``flush()`` the held ones at the end of a stream (rate from what was seen).

    In bulk (``wimu process``, core.pipeline), with the same numbers: ``observe(stamps)``
    the next samples' stamps; while ``ready`` is False they must be held (the caller keeps
    them); ``finish()`` decides at the end of a stream; ``dts(stamps)`` then gives the dt of
    every sample not yet timed, held ones first, in order.

    ``rate`` is None until decided; ``note`` is then the line to report and ``warning``
    whether it is a warning (configured rate off by more than TOLERANCE, or no rate in
    the stamps).
    """

    def __init__(self, name: str = '', configured: Optional[float] = None, hold: bool = True,
                 window: int = WINDOW) -> None:
        if configured is not None and not configured > 0:
            raise ValueError(f'configured rate must be > 0, got {configured!r}')
        if int(window) < 2:
            raise ValueError(f'window must be >= 2 samples, got {window!r}')
        self.name = name
        self.configured = configured
        self.hold = hold
        self.window = int(window)
        self.rate: Optional[float] = None
        self.measured: Optional[float] = None
        self.note: Optional[str] = None
        self.warning = False
        self._stamps: list[int] = []
        self._previous: Optional[float] = None  # the last window's rate, when it was not trusted
        self._held: list[tuple[int, Any]] = []
        # until the rate is known, samples that are not held get dt at the configured rate
        self._dt = None if hold else DtRule(configured or FALLBACK_HZ)

    @property
    def ready(self) -> bool:
        """Samples can be timed now (not holding, or the rate is decided)."""
        return self._dt is not None

    def observe(self, stamps_ns) -> None:
        """The next samples' header stamps (integer ns, in order), towards the measurement."""
        if self.rate is not None:
            return
        for s in np.asarray(stamps_ns, dtype=np.int64).tolist():
            self._stamps.append(int(s))
            n = len(self._stamps)
            if n % self.window and n < MAX_HOLD:
                continue
            last = self._stamps[-self.window:]
            measured = estimate_rate(last, 1e-9)
            if n % self.window == 0:  # windows apart (past MAX_HOLD every sample comes here)
                # a window is trusted at once when the configured rate and its samples' count over
                # its span say the same and no sample in it came in a burst (no loss, burst or
                # start-up catch-up in it); else when the window before it says the same, and that
                # one's figure is taken (the one a configured rate confirms at once: the same
                # rate, so the same dt, either way). Never at a rate no sensor has. One window
                # alone cannot tell: a catch-up after a start-up stall packs samples microseconds
                # apart, and a window read wholly or half in one burst has as many samples as its
                # span says, at a rate above the true one (a CI run measured 25.3 Hz for 20 Hz so)
                if measured is not None and measured <= MAX_HZ:
                    if (_agree(measured, self.configured) and _no_burst(last)
                            and _agree(measured, _count_rate(last))):
                        self._decide(measured)
                        return
                    if _agree(measured, self._previous):
                        self._decide(self._previous)
                        return
                self._previous = _plausible(measured)
            if n >= MAX_HOLD:
                # no two windows agreed: the stamps since the last burst once they fill two
                # windows (all that was held, when no burst: more samples than one window where
                # receive stamps jitter). A burst still going on is held through, up to
                # LONGEST_HOLD: inside it the estimate is no rate (1.05 MHz for 1 us steps,
                # live) and across its end one far off (60-200 Hz for 100 Hz)
                tail = _since_burst(self._stamps)
                if len(tail) >= 2 * self.window:
                    self._decide(_plausible(estimate_rate(tail, 1e-9)))
                    return
                if measured is None or n >= LONGEST_HOLD:  # stamps that do not advance
                    self._decide(_plausible(measured))
                    return

    def finish(self) -> None:
        """End of the stream: decide on the stamps seen so far."""
        if self.rate is None and self._stamps:
            self._decide(_plausible(estimate_rate(self._stamps, 1e-9)))

    def dts(self, stamps_ns) -> np.ndarray:
        """dt (s) of the given samples, continuing the stream (``ready`` must be True)."""
        if self._dt is None:
            raise RuntimeError('RateGate.dts: the rate is not decided yet')
        return self._dt.batch(np.asarray(stamps_ns, dtype=np.int64) * 1e-9)

    def push(self, stamp_ns: int, item: Any) -> list[tuple[float, Any]]:
        self.observe([stamp_ns])
        if self._held or self._dt is None:  # held until the rate is known
            self._held.append((stamp_ns, item))
            return [] if self._dt is None else self._release()
        return [(self._dt(stamp_ns * 1e-9), item)]

    def flush(self) -> list[tuple[float, Any]]:
        """End of the stream: decide on the stamps seen so far, release what is held."""
        self.finish()
        if self._dt is None:
            return []
        return self._release()

    def _release(self) -> list[tuple[float, Any]]:
        held, self._held = self._held, []
        return [(self._dt(s * 1e-9), item) for s, item in held]

    def _decide(self, measured: Optional[float]) -> None:
        who = f'{self.name}: ' if self.name else ''
        self.measured = measured
        if measured is None:
            self.rate = self.configured or FALLBACK_HZ
            self.warning = True
            self.note = (f'{who}no sample rate in the stamps of the first {len(self._stamps)} samples '
                         f'(none advance, or they came in bursts); using {self.rate:g} Hz '
                         + ('(configured)' if self.configured else '(no rate configured)'))
        else:
            self.rate = measured
            self.note = f'{who}sample rate {measured:g} Hz from the stamps'
            if differs(measured, self.configured):
                self.warning = True
                self.note += (f'; the configured {self.configured:g} Hz is off by '
                              f'{abs(measured / self.configured - 1.0) * 100:.0f} %: using the measured rate')
            elif self.configured is not None:
                self.note += f' (configured {self.configured:g} Hz: agrees)'
        if self.hold:
            self._dt = DtRule(self.rate)
        self._stamps = []
