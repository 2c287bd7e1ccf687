"""source: sim: the simulated arm's frames fed to the driver without a pty.

The bytes are the same TinyOS frames the pty simulator writes; only the
transport is skipped. Paced in real time on a monotonic clock.
"""
from __future__ import annotations

import threading
import time
from typing import Callable, Sequence

from wimu_ros.core import simulate
from wimu_ros.links.prefetch import prefetched


class SimLink:
    """A link whose bytes come from ``simulate.stream_sessions`` (endless)."""

    def __init__(self, on_bytes: Callable[[bytes, float], None], log: Callable[[str, str], None],
                 protocol: str = 'free', speed: str = 'slow', rate_hz: float = 20.0,
                 gyro: bool = False, node_ids: Sequence[int] = (1, 2), seed: int = 0):
        self.on_bytes, self.log = on_bytes, log
        sims = simulate.default_sensors(len(node_ids), node_ids=node_ids, fast=speed == 'fast', seed=seed)
        self.sessions = simulate.stream_sessions(protocol, rate_hz=rate_hz, seed=seed, speed=speed,
                                                 gyro=gyro, sensors=sims)
        self.connected = True
        self.reconnects = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name='wimu-sim-link', daemon=True)

    def counts(self) -> dict[str, int]:
        return {}

    def diagnostic_values(self) -> list[tuple[str, str]]:
        return []

    def start(self) -> None:
        self.log('info', 'source sim: simulated arm, frames fed directly to the driver')
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        start = None   # paced from the first tick: the first session is still being computed now
        for session in prefetched(self.sessions, name='wimu-sim-chunks'):
            for t, data, _truth in session.ticks():
                if start is None:
                    start = time.monotonic() - t
                delay = start + t - time.monotonic()
                if delay > 0 and self._stop.wait(delay):
                    return
                if self._stop.is_set():
                    return
                if data:
                    self.on_bytes(data, time.time())
