"""Each sensor's header-stamp clock against the recording's receive clock (no rclpy).

ROS drivers mostly stamp a sample with the host's clock when it arrives; some stamp it
with the IMU's own clock (time since power-on, or a real-time clock nobody set), and two
such sensors' stamps are then seconds apart for samples taken at the same instant. Every
stage that pairs sensors (a joint constraint, the joint merge) pairs them by stamp, so
such a recording pairs B's samples with A's of seconds earlier: on a 60 s hinge
recording with B's clock 3 s ahead the constraint's relative orientation was 47 deg RMSE
instead of 1.1, with no word said.

A bag holds a second clock for every message, its receive (log) time, the same for all
topics; live, the orientation node has each message's ``received_timestamp`` (what ``wimu
record`` writes as the log time), fed one sample at a time through ``ClockFeed``. ``ClockAligner`` compares each sensor's header stamps of its first samples with
their receive times: the smallest difference (receive - stamp, the offset plus the
shortest delivery latency) is the sensor clock's offset. A sensor within
``TOLERANCE_S`` of the receive clock is left as it is (a host-stamped driver; the
latency is not a clock error, and its stamps are the better ones). One further off has
its stamps moved onto the receive clock by that offset for the pairing (its dt still
comes from its own stamps: a constant shift does not change them), unless its offset
agrees within ``SAME_S`` with a sensor already moved: sensors that share a clock (one
system's synchronised units, a host clock set wrong) keep their relative timing
exactly. Receive times that do not advance with the stamps (a bag converted from a file,
every log time the moment of writing) are no clock: nothing is moved then.

A moved sensor's clock may drift (a crystal's 50 ppm is 0.09 s after 30 min): every later
batch of at least FOLLOW_SAMPLES samples moves its shift to that batch's smallest receive -
stamp, so the pairing follows it; the shift is applied to the stamps the pairs go downstream
with (imu/data and rpy, the constraint, the joint merge: everything after the orientation is on
the receive clock), never to the pairing of a sensor's own topics or its dt.
``drift_notes`` reports a clock that drifted more than DRIFT_NOTE_S at the end.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

TOLERANCE_S = 0.25
"""s: a sensor's stamps within this of the receive clock are the host's clock (left alone)."""

SAME_S = 0.02
"""s: sensors whose offsets agree this well share a clock and are moved by the same shift."""

LEARN = 200
"""Samples of a sensor's first batch its offset is measured on (at most)..."""

LEARN_S = 1.0
"""s: ... and only those stamped less than this after its first (a slow sensor's first 200
samples would keep a live node waiting long), but at least MIN_SAMPLES of them."""

PAUSE_S = 3.0
"""s (wall time, live): a sensor that sends nothing for this long before its first window is
complete is decided on what it sent (``ClockFeed.settle``), as wimu process decides at the end
of a recording. Long against a stalled executor: samples queued behind a stall look like a
pause to the timer."""

FOLLOW_LIVE = 500
"""Samples of each later batch live (``ClockFeed``): wimu process's batches are its chunks."""

FOLLOW_SAMPLES = 50
"""A later batch of at least this many samples moves a moved sensor's shift to its smallest
receive - stamp (a drifting clock is followed; sensors sharing a clock follow the first)."""

MIN_SAMPLES = 10
"""Fewer first samples than this decide nothing (no shift)."""

RATE_TOLERANCE = 0.1
"""Receive times that do not advance with the stamps over the first samples are no receive
clock: the smallest receive - stamp of their second half differs from the first half's by more
than this times the stamps' span (a bag converted from a file: every log time the moment of
writing, -0.5 of the span), or their spread (receive - stamp) exceeds ``MAX_SPREAD_S``. The
smallest of each half, not the first and last receive time: a live node stalled for a moment
receives some samples late, never all of a half (a span ratio failed on such a stall beside a
CPU hog, load 14)."""

MAX_SPREAD_S = 1.0

DRIFT_NOTE_S = 0.02
"""s: a sensor's offset at the end this far from its first one is reported (``drift_note``)."""


@dataclass
class SensorClock:
    """One sensor's decision: ``shift_ns`` added to its header stamps for the pairing."""

    name: str
    shift_ns: int = 0
    offset_s: Optional[float] = None
    """receive - stamp (its minimum over the first samples), None: not measured."""
    last_offset_s: Optional[float] = None
    """the same over the latest batch (``observe``)."""
    leader: Optional[str] = None
    """the sensor whose shift this one shares (the same clock), None: its own."""
    first_t: float = 0.0
    last_t: float = 0.0
    """s: the stamps of the first and the latest batch's last sample."""


@dataclass
class ClockAligner:
    """The sensors' clock decisions, each made on its first batch (``shift``)."""

    clocks: dict[str, SensorClock] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    """One line per sensor moved (or whose receive times are no clock), for the report."""

    def shift(self, name: str, stamps_ns: np.ndarray, receive_ns: np.ndarray) -> int:
        """ns to add to ``name``'s header stamps; decided on the first call (later calls only
        track the offset for ``drift_note``). ``stamps_ns`` and ``receive_ns``: the batch's
        samples in bag order."""
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        recv = np.asarray(receive_ns, dtype=np.int64)
        c = self.clocks.get(name)
        if c is not None:
            if len(stamps):
                self.follow(c, int(np.min(recv - stamps)), len(stamps), int(stamps[-1]))
            return self.clocks[c.leader].shift_ns if c.leader else c.shift_ns
        if len(stamps) < MIN_SAMPLES:
            return 0  # too few to decide: decided on a later, longer batch
        c = self.clocks[name] = SensorClock(name)
        s, r = stamps[:LEARN], recv[:LEARN]
        early = s < s[0] + int(LEARN_S * 1e9)
        early[:MIN_SAMPLES] = True
        s, r = s[early], r[early]
        lag = r - s
        span_s = float(s.max() - s.min())
        half = len(lag) // 2
        step = float(lag[half:].min() - lag[:half].min())
        spread = float(np.percentile(lag, 90) - lag.min()) * 1e-9
        if span_s <= 0 or abs(step) > RATE_TOLERANCE * span_s or spread > MAX_SPREAD_S:
            offset = float(lag.min()) * 1e-9
            if abs(offset) > TOLERANCE_S:
                self.notes.append(f'{name}: header stamps {offset:+.3f} s off the receive times, which do not '
                                  'advance with them (no receive clock): stamps used as they are')
            return 0
        c.offset_s = c.last_offset_s = float(lag.min()) * 1e-9
        c.first_t = c.last_t = float(s[-1]) * 1e-9
        if abs(c.offset_s) <= TOLERANCE_S:
            return 0
        shared = [o for o in self.clocks.values() if o is not c and o.shift_ns and o.offset_s is not None
                  and abs(o.offset_s - c.offset_s) <= SAME_S]
        c.shift_ns = shared[0].shift_ns if shared else int(lag.min())
        c.leader = (shared[0].leader or shared[0].name) if shared else None
        side = 'ahead of' if c.offset_s < 0 else 'behind'
        self.notes.append(f'{name}: header.stamp {abs(c.offset_s):.3f} s {side} the receive times (a clock of its '
                          f'own): paired with the other sensors on the receive clock (its stamps moved by '
                          f'{c.shift_ns * 1e-9:+.3f} s from imu/data on; imu/data_raw keeps its own)'
                          + (f', as {shared[0].name} (the same clock)' if shared else ''))
        return c.shift_ns

    @staticmethod
    def follow(c: SensorClock, lag_ns: int, count: int, last_stamp_ns: int) -> None:
        """A later batch of ``count`` samples whose smallest receive - stamp is ``lag_ns``."""
        c.last_offset_s = lag_ns * 1e-9
        c.last_t = last_stamp_ns * 1e-9
        if (c.shift_ns and c.leader is None and count >= FOLLOW_SAMPLES
                and abs(lag_ns - c.shift_ns) <= TOLERANCE_S * 1e9):
            c.shift_ns = lag_ns  # a drifting clock followed batch by batch

    def drift_notes(self) -> list[str]:
        """Lines for sensors whose offset moved by more than DRIFT_NOTE_S over the recording."""
        out = []
        for c in self.clocks.values():
            if c.offset_s is None or c.last_offset_s is None:
                continue
            moved = c.last_offset_s - c.offset_s
            if abs(moved) > DRIFT_NOTE_S:
                out.append(f'{c.name}: header stamps drift {moved * 1e3:+.0f} ms against the receive times '
                           f'over the recording (its clock {-moved / max(c.last_t - c.first_t, 1e-9) * 1e6:+.0f} ppm '
                           'against them?)' + ('; the pairing followed it' if c.shift_ns and not c.leader else
                                               '; the pairing used the stamps as they are' if not c.shift_ns else
                                               f'; the pairing followed {c.leader}\'s'))
        return out


class ClockFeed:
    """One sensor's clock decision fed one sample at a time (the orientation node, whose
    receive clock is each message's ``received_timestamp``, what ``wimu record`` writes as
    its log time): the rule of ``ClockAligner`` on the same samples.

    ``push`` collects the first samples until the window ``ClockAligner.shift`` decides on is
    complete (LEARN samples, or a sample stamped LEARN_S after the first, with at least
    MIN_SAMPLES), then decides on them at once (``shift_ns`` None until then: the node holds
    the sensor's samples meanwhile, as wimu process's first batch gets the shift decided on
    it; ``settle`` when it pauses first). After that every FOLLOW_LIVE samples are a later
    batch (``ClockAligner.follow``): causal, the new shift applies from the next sample on.
    """

    def __init__(self, aligner: ClockAligner, name: str) -> None:
        self.aligner, self.name = aligner, name
        self.shift_ns: Optional[int] = None
        self._stamps: list[int] = []
        self._recv: list[int] = []
        self._min = 0
        self._count = 0
        self.drift_logged = False

    def push(self, stamp_ns: int, recv_ns: int) -> bool:
        """One sample's header stamp and receive time; True when this sample decided the clock
        or moved its shift (``shift_ns``) ."""
        if self.shift_ns is None:
            st = self._stamps
            st.append(stamp_ns)
            self._recv.append(recv_ns)
            n = len(st)
            if n < MIN_SAMPLES or (n < LEARN and stamp_ns < st[0] + int(LEARN_S * 1e9)):
                return False
            self.shift_ns = self.aligner.shift(self.name, np.array(st, np.int64), np.array(self._recv, np.int64))
            self._stamps = self._recv = []
            return True
        lag = recv_ns - stamp_ns
        if self._count == 0 or lag < self._min:
            self._min = lag
        self._count += 1
        if self._count < FOLLOW_LIVE:
            return False
        c = self.aligner.clocks.get(self.name)
        self._count = 0
        if c is None:  # never measured (its receive times are no clock): nothing to follow
            return False
        self.aligner.follow(c, self._min, FOLLOW_LIVE, stamp_ns)
        shift = self.aligner.clocks[c.leader].shift_ns if c.leader else c.shift_ns
        moved, self.shift_ns = shift != self.shift_ns, shift
        return moved

    def settle(self) -> None:
        """The sensor paused before its window was complete: decided on the samples it sent
        (at least MIN_SAMPLES); fewer decide nothing (``shift_ns`` stays None: the caller
        releases them unmoved, and the next samples start a window again, as wimu process's
        next batch)."""
        if self.shift_ns is not None or not self._stamps:
            return
        if len(self._stamps) >= MIN_SAMPLES:
            self.shift_ns = self.aligner.shift(self.name, np.array(self._stamps, np.int64),
                                               np.array(self._recv, np.int64))
        self._stamps, self._recv = [], []

    @property
    def clock(self) -> Optional[SensorClock]:
        return self.aligner.clocks.get(self.name)

    def drift_note(self) -> Optional[str]:
        """This sensor's drift line (``ClockAligner.drift_notes``), None while within DRIFT_NOTE_S."""
        return next((n for n in self.aligner.drift_notes() if n.startswith(self.name + ':')), None)
