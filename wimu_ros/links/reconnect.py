"""A byte source that reconnects by itself: open, read until it fails, back off, reopen.

Subclasses implement ``_open``, ``_read`` (returns bytes, b'' when idle, raises
OSError when the link is gone), ``_close`` and ``describe``. The reader thread
calls ``on_bytes(data, rx_time)`` with ``time.time()`` taken right after each
read. Failures are logged once per outage (later attempts at debug level);
the thread only ends when ``stop()`` is called.
"""
from __future__ import annotations

import threading
import time
from typing import Callable, Optional

OnBytes = Callable[[bytes, float], None]
LogFn = Callable[[str, str], None]


class ReconnectingReader:
    """Background reader with exponential backoff between connection attempts.

    Counters for tests and diagnostics: ``connects`` (successful opens),
    ``reconnects`` (opens after a lost or failed link), ``failures`` (failed
    opens and lost links), ``bytes_read``.
    """

    #: True when on_bytes receives whole deframed packets (SerialForwarder), not raw bytes
    delivers_packets = False

    def __init__(self, on_bytes: OnBytes, log: Optional[LogFn] = None,
                 backoff_initial: float = 0.1, backoff_max: float = 5.0):
        if not 0 < backoff_initial <= backoff_max:
            raise ValueError('need 0 < backoff_initial <= backoff_max')
        self.on_bytes = on_bytes
        self.log = log or (lambda level, msg: None)
        self.backoff_initial = backoff_initial
        self.backoff_max = backoff_max
        self.connects = 0
        self.reconnects = 0
        self.failures = 0
        self.bytes_read = 0
        self.consumer_errors = 0
        self._connected = threading.Event()
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._lock = threading.Lock()

    # ---------------------------------------------------------------- subclass API
    def describe(self) -> str:
        raise NotImplementedError

    def _open(self) -> None:
        raise NotImplementedError

    def _read(self) -> bytes:
        raise NotImplementedError

    def _close(self) -> None:
        raise NotImplementedError

    # ---------------------------------------------------------------- public
    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def wait_connected(self, timeout: float) -> bool:
        """Block until the link is up (True) or ``timeout`` passes (False)."""
        return self._connected.wait(timeout)

    def start(self) -> 'ReconnectingReader':
        if self._thread is not None:
            raise RuntimeError(f'{self.describe()}: already started')
        self._thread = threading.Thread(target=self._run, name=f'link {self.describe()}',
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Ask the thread to end, close the link, wait for the thread."""
        self._stop.set()
        with self._lock:
            self._safe_close()
        if self._thread is not None:
            self._thread.join(timeout)

    # ---------------------------------------------------------------- thread
    def _safe_close(self) -> None:
        try:
            self._close()
        except OSError:
            pass
        self._connected.clear()

    def _run(self) -> None:
        delay = self.backoff_initial
        down_since_logged = False
        ever_up = False
        while not self._stop.is_set():
            try:
                with self._lock:
                    if self._stop.is_set():
                        break
                    self._open()
            except OSError as exc:
                self.failures += 1
                if not down_since_logged:
                    self.log('error', f'{self.describe()}: cannot open ({_why(exc)}); '
                             'retrying with backoff')
                    down_since_logged = True
                else:
                    self.log('debug', f'{self.describe()}: still unavailable ({_why(exc)})')
                self._stop.wait(delay)
                delay = min(delay * 2, self.backoff_max)
                continue
            self.connects += 1
            if ever_up or down_since_logged:
                self.reconnects += 1
                self.log('info', f'{self.describe()}: link up again')
            else:
                self.log('info', f'{self.describe()}: connected')
            ever_up = True
            down_since_logged = False
            delay = self.backoff_initial
            self._connected.set()
            try:
                while not self._stop.is_set():
                    data = self._read()
                    if data:
                        self.bytes_read += len(data)
                        self._deliver(data, time.time())
            except (OSError, EOFError) as exc:
                if self._stop.is_set():
                    break
                self.failures += 1
                self.log('error', f'{self.describe()}: link lost ({_why(exc)}); '
                         'retrying with backoff')
                down_since_logged = True
            finally:
                with self._lock:
                    self._safe_close()
            self._stop.wait(delay)
            delay = min(delay * 2, self.backoff_max)


    def _deliver(self, data: bytes, rx_time: float) -> None:
        """Hand bytes to the consumer; its failure is logged, never ends the link."""
        try:
            self.on_bytes(data, rx_time)
        except Exception as exc:  # noqa: BLE001 - the link must outlive a consumer bug
            self.consumer_errors += 1
            level = 'error' if self.consumer_errors == 1 else 'debug'
            self.log(level, f'{self.describe()}: consumer failed on {len(data)} bytes: '
                     f'{type(exc).__name__}: {exc} (link kept; further ones at debug level)')


def _why(exc: BaseException) -> str:
    return getattr(exc, 'strerror', None) or str(exc) or type(exc).__name__
