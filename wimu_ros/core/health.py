"""Per-sensor link statistics for /diagnostics (no rclpy).

``SensorHealth`` counts what arrives from one node id; ``status(now)`` turns
the counts into a ``HealthStatus`` (level, message, key-values) that the
driver node copies into a diagnostic_msgs/DiagnosticStatus. Levels are
diagnostic_msgs' byte values.
"""
from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .packet_numbers import DUPLICATE, RESTART, next_steps, packet_step

OK, WARN, ERROR, STALE = 0, 1, 2, 3
LEVEL_NAMES = {OK: 'OK', WARN: 'WARN', ERROR: 'ERROR', STALE: 'STALE'}
RATE_WARN_FRACTION = 0.8   # WARN below this share of the expected sample rate
LOSS_WARN_FRACTION = 0.05  # WARN when more than this share of recent packets was lost


@dataclass
class HealthStatus:
    """One sensor's status: what a DiagnosticStatus holds."""

    level: int
    name: str
    message: str
    hardware_id: str
    values: list[tuple[str, str]] = field(default_factory=list)


class SensorHealth:
    """Link statistics of one sensor (one node id).

    Rates are in samples per second over the last ``window`` seconds; packet
    loss, duplicates and restarts (a backwards jump: reboot or reorder) are the
    steps of the 16-bit packet number as ``core.packet_numbers.packet_step`` judges them.
    """

    def __init__(self, name: str, node_id: int, expected_rate_hz: float,
                 rssi_warn_dbm: float = -85.0, stale_timeout: float = 1.0,
                 window: float = 5.0, start_time: float = 0.0):
        self.name = name
        self.node_id = node_id
        self.expected_rate_hz = float(expected_rate_hz)
        self.rssi_warn_dbm = float(rssi_warn_dbm)
        self.stale_timeout = float(stale_timeout)
        self.window = float(window)
        self.start_time = start_time
        self.packets = 0
        self.samples = 0
        self.lost = 0
        self.duplicates = 0
        self.restarts = 0
        self.rejected: dict[str, int] = {}
        self.rssi_last: int | None = None
        self.rssi_min: int | None = None
        self._rssi_sum = 0
        self._rssi_n = 0
        self.first_rx: float | None = None
        self.last_rx: float | None = None
        self._last_number: int | None = None
        # (rx_time, samples, lost_before, rssi) of recent packets
        self._recent: deque[tuple[float, int, int, int | None]] = deque()

    def packet(self, packet_number: int, rssi: int | None, rx_time: float,
               samples: int = 1) -> int:
        """Count one received packet; returns the packets lost just before it."""
        step = packet_step(self._last_number, packet_number)
        gap = step.lost
        if step.kind == DUPLICATE:
            self.duplicates += 1
        elif step.kind == RESTART:
            self.restarts += 1
        self._last_number = packet_number
        self.lost += gap
        self.packets += 1
        self.samples += samples
        if rssi is not None:
            self.rssi_last = rssi
            self.rssi_min = rssi if self.rssi_min is None else min(self.rssi_min, rssi)
            self._rssi_sum += rssi
            self._rssi_n += 1
        if self.first_rx is None:
            self.first_rx = rx_time
        self.last_rx = rx_time
        self._recent.append((rx_time, samples, gap, rssi))
        self._trim(rx_time)
        return gap

    def packet_batch(self, numbers: Sequence[int], rssi: Sequence[int | None], rx_times: Sequence[float],
                samples: int = 1) -> None:
        """``packet`` of each in turn (numbers, RSSI, receive times), in bulk: the same counts
        and recent window after. A step other than the next number goes by ``packet_step``;
        receive times going back are taken packet by packet."""
        n = len(numbers)
        if n == 0:
            return
        t = np.asarray(rx_times, dtype=float)
        if (self.last_rx is not None and t[0] < self.last_rx) or np.any(t[1:] < t[:-1]):
            for number, level, rx in zip(numbers, rssi, rx_times):
                self.packet(number, level, rx, samples)
            return
        nums = np.asarray(numbers, dtype=np.int64)
        gaps = np.zeros(n, dtype=np.int64)
        for k in np.flatnonzero(~next_steps(self._last_number, nums)).tolist():   # not NEXT: by the rule
            step = packet_step(self._last_number if k == 0 else int(nums[k - 1]), int(nums[k]))
            gaps[k] = step.lost
            self.duplicates += step.kind == DUPLICATE
            self.restarts += step.kind == RESTART
        self._last_number = int(nums[-1])
        self.lost += int(gaps.sum())
        self.packets += n
        self.samples += samples * n
        known = [level for level in rssi if level is not None]
        if known:
            self.rssi_last = known[-1]
            self.rssi_min = min(known) if self.rssi_min is None else min(self.rssi_min, min(known))
            self._rssi_sum += sum(known)
            self._rssi_n += len(known)
        if self.first_rx is None:
            self.first_rx = rx_times[0]
        self.last_rx = rx_times[-1]
        self._recent.extend(zip(rx_times, [samples] * n, gaps.tolist(), rssi))
        self._trim(rx_times[-1])

    def reject(self, reason: str) -> None:
        """Count a packet from this node that could not be decoded."""
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def _trim(self, now: float) -> None:
        while self._recent and self._recent[0][0] <= now - self.window:
            self._recent.popleft()

    @property
    def rssi_mean(self) -> float | None:
        return self._rssi_sum / self._rssi_n if self._rssi_n else None

    def rate(self, now: float) -> float:
        """Samples per second over the last window (or since the first packet)."""
        self._trim(now)
        if self.first_rx is None:
            return 0.0
        span = min(self.window, now - self.first_rx)
        if span <= 0:
            return 0.0
        return sum(r[1] for r in self._recent) / span

    def status(self, now: float, link_up: bool = True,
               link_stats: dict[str, int] | None = None) -> HealthStatus:
        """Level and message at time ``now``: ERROR link down, STALE silent, WARN degraded."""
        rate = self.rate(now)
        recent = list(self._recent)
        recent_rssi = [r[3] for r in recent if r[3] is not None]
        recent_rssi_mean = sum(recent_rssi) / len(recent_rssi) if recent_rssi else None
        recent_lost = sum(r[2] for r in recent)
        recent_total = recent_lost + len(recent)
        problems: list[str] = []
        if not link_up:
            level, problems = ERROR, ['link down']
        elif self.last_rx is None:
            level, problems = STALE, ['no packets yet']
        elif now - self.last_rx > self.stale_timeout:
            level, problems = STALE, [f'no packets for {now - self.last_rx:.1f} s']
        else:
            level = OK
            up_long_enough = now - self.first_rx >= self.window
            if up_long_enough and rate < RATE_WARN_FRACTION * self.expected_rate_hz:
                problems.append(f'rate {rate:.1f} Hz below expected {self.expected_rate_hz:.1f} Hz')
            if recent_total and recent_lost / recent_total > LOSS_WARN_FRACTION:
                problems.append(f'{recent_lost} of {recent_total} recent packets lost')
            if recent_rssi_mean is not None and recent_rssi_mean < self.rssi_warn_dbm:
                problems.append(f'RSSI {recent_rssi_mean:.0f} dBm below {self.rssi_warn_dbm:.0f} dBm')
            if problems:
                level = WARN
        message = '; '.join(problems) if problems else 'receiving'

        def fmt(v: float | int | None, spec: str = '.1f') -> str:
            return 'n/a' if v is None else format(v, spec)

        values = [
            ('node id', str(self.node_id)),
            ('rate (Hz)', f'{rate:.2f}'),
            ('expected rate (Hz)', f'{self.expected_rate_hz:.2f}'),
            ('packets received', str(self.packets)),
            ('samples received', str(self.samples)),
            ('packets lost', str(self.lost)),
            ('duplicates', str(self.duplicates)),
            ('restarts', str(self.restarts)),
            ('rssi last (dBm)', fmt(self.rssi_last, 'd')),
            ('rssi min (dBm)', fmt(self.rssi_min, 'd')),
            ('rssi mean (dBm)', fmt(self.rssi_mean)),
            ('seconds since last packet', fmt(None if self.last_rx is None else now - self.last_rx, '.2f')),
        ]
        values += [(f'rejected: {k}', str(v)) for k, v in sorted(self.rejected.items())]
        values += [(f'link: {k}', str(v)) for k, v in sorted((link_stats or {}).items())]
        return HealthStatus(level, f'wimu_driver: {self.name}', message,
                            f'node {self.node_id}', values)

    def summary(self) -> str:
        """One line of counts for the shutdown log."""
        rej = sum(self.rejected.values())
        mean = self.rssi_mean
        rssi = ('rssi n/a' if mean is None else
                f'rssi last/min/mean {self.rssi_last}/{self.rssi_min}/{mean:.1f} dBm')
        return (f'{self.name} (node {self.node_id}): {self.packets} packets, {self.samples} samples, '
                f'{self.lost} lost, {self.duplicates} duplicates, {self.restarts} restarts, '
                f'{rej} rejected, {rssi}')


def expected_sensors_warning(statuses: list[HealthStatus], expected: int, elapsed: float,
                             stale_timeout: float) -> str | None:
    """The driver's one warning when fewer than ``expected`` sensors (``expected_sensors``, the
    paper's M) have sent a packet ``stale_timeout`` s after it started; None otherwise."""
    if expected <= 0 or elapsed < stale_timeout:
        return None
    heard = [st.name for st in statuses if int(dict(st.values).get('packets received', '0')) > 0]
    if len(heard) >= expected:
        return None
    silent = [st.name.split(": ")[-1] for st in statuses if st.name not in heard]
    return (f'expected_sensors {expected}: {len(heard)} heard after {stale_timeout:g} s'
            + (f' (not heard: {", ".join(silent)})' if silent else ''))
