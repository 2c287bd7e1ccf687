"""A simulated base station on a pseudo-terminal: the driver opens ``port`` like a serial port.

The simulator owns the master side of a pty pair (raw mode) and writes each
item's bytes at its time, paced by the monotonic clock against a fixed start
instant (no drift). Like a UART with nobody reading, bytes that do not fit
into the pty buffer within ``write_timeout`` are dropped and counted.
"""
from __future__ import annotations

import errno
import os
import select
import threading
import time
import tty
from typing import Any, Callable, Iterable, Optional

from ..core.framing import FLAG

Item = tuple  # (t seconds, bytes, ...): anything extra is passed to on_write


class PtySimulator:
    """Write timed byte chunks to a pty from a background thread.

    ``source`` is a session (anything with ``frames_bytes()``) or an iterable
    of tuples whose first two entries are (t, bytes); it may be endless.
    ``realtime=False`` writes as fast as the reader takes the bytes (by
    default it then waits for the reader however long it takes).
    Note that pyserial flushes the input when it opens the port: bytes written
    before the reader opened it are lost, as on a real serial line.
    ``on_write(item)`` runs right after each item's bytes are written; ``late`` is then how
    many seconds after its paced time they were (a busy machine), 0 when not paced.
    ``frames_written`` counts complete frames (two flags each) fully written.
    ``overflows`` lists each write that did not fit: (its item's t, bytes taken, bytes
    dropped, seconds the writer was behind its paced time when it began that write), and
    ``max_behind`` is the most the writer was ever behind when it began a write (its own
    stalls, or earlier writes waiting for the reader); both tell a reader that stopped
    reading from a writer that stalled and then wrote its backlog at once.
    """

    def __init__(self, source: Any, realtime: bool = True, speed: float = 1.0,
                 on_write: Optional[Callable[[Item], None]] = None, write_timeout: Optional[float] = None):
        if speed <= 0:
            raise ValueError(f'speed must be positive, got {speed}')
        self._items: Iterable[Item] = source.frames_bytes() if hasattr(source, 'frames_bytes') else source
        self.realtime = realtime
        self.speed = speed
        self.on_write = on_write
        self.write_timeout = write_timeout if write_timeout is not None else 0.5 if realtime else float('inf')
        self.master_fd, self.slave_fd = os.openpty()
        tty.setraw(self.slave_fd)
        os.set_blocking(self.master_fd, False)
        self.port: str = os.ttyname(self.slave_fd)
        self.items_written = 0
        self.frames_written = 0
        self.bytes_written = 0
        self.overflow_bytes = 0
        self.overflows: list[tuple[float, int, int, float]] = []
        self.late = 0.0
        self.max_behind = 0.0
        self.error: Optional[BaseException] = None
        self._stop = threading.Event()
        self._done = threading.Event()
        self._thread: Optional[threading.Thread] = None

    def start(self) -> 'PtySimulator':
        """Start writing in a background thread; returns self."""
        if self._thread is not None:
            raise RuntimeError('PtySimulator already started')
        self._thread = threading.Thread(target=self._run, name='pty-sim', daemon=True)
        self._thread.start()
        return self

    def wait(self, timeout: Optional[float] = None) -> bool:
        """Block until the source is exhausted (or stopped); True if it finished."""
        return self._done.wait(timeout)

    @property
    def finished(self) -> bool:
        return self._done.is_set()

    def stop(self) -> None:
        """Stop writing and close both ends of the pty."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        for fd in (self.master_fd, self.slave_fd):
            try:
                os.close(fd)
            except OSError:
                pass
        self.master_fd = self.slave_fd = -1

    def __enter__(self) -> 'PtySimulator':
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        try:
            start = None
            t_first = 0.0
            for item in self._items:
                if self._stop.is_set():
                    break
                t, data = item[0], item[1]
                if start is None:
                    start, t_first = time.monotonic(), t
                behind = 0.0
                if self.realtime:
                    due = start + (t - t_first) / self.speed
                    if due - time.monotonic() > 0 and self._stop.wait(due - time.monotonic()):
                        break
                    behind = max(0.0, time.monotonic() - due)
                    self.max_behind = max(self.max_behind, behind)
                if data:
                    sent = self._write(bytes(data))
                    if sent < len(data):
                        self.overflows.append((t, sent, len(data) - sent, behind))
                    self.bytes_written += sent
                    self.items_written += 1
                    if sent == len(data):  # every simulated frame has its own two flags
                        self.frames_written += data.count(FLAG) // 2
                if self.on_write is not None:
                    self.late = max(0.0, time.monotonic() - due) if self.realtime else 0.0
                    self.on_write(item)
        except BaseException as exc:  # reported through .error; the thread must not die silently
            self.error = exc
        finally:
            self._done.set()

    def _write(self, data: bytes) -> int:
        """Write all of data unless the pty stays full for write_timeout; drop the rest."""
        view = memoryview(data)
        deadline = time.monotonic() + self.write_timeout
        sent = 0
        while sent < len(data) and not self._stop.is_set():
            try:
                sent += os.write(self.master_fd, view[sent:])
                continue
            except BlockingIOError:
                pass
            except OSError as exc:
                if exc.errno != errno.EIO:
                    raise
                break  # no reader side left: the bytes are lost
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            select.select([], [self.master_fd], [], min(remaining, 0.05))
        self.overflow_bytes += len(data) - sent
        return sent
