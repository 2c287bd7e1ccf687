"""Serial port link (pyserial) for a TinyOS base station: raw bytes to ``on_bytes``."""
from __future__ import annotations

import os
from typing import Optional

import serial

from .pty_guard import PtyGuard
from .reconnect import LogFn, OnBytes, ReconnectingReader

DEFAULT_BAUD = 115200


class SerialLink(ReconnectingReader):
    """Reads ``port`` at ``baud``; reopens it after an unplug, with backoff.

    A port that does not exist at start is reported once by name, then retried. A pty
    whose number now belongs to another pty is not reopened (``pty_guard``).
    """

    def __init__(self, port: str, on_bytes: OnBytes, log: Optional[LogFn] = None,
                 baud: int = DEFAULT_BAUD, read_timeout: float = 0.1, **backoff: float):
        super().__init__(on_bytes, log, **backoff)
        self.port = port
        self.baud = int(baud)
        self.read_timeout = read_timeout
        self._serial: Optional[serial.Serial] = None
        self._guard = PtyGuard(port)
        self._refused: Optional[str] = None

    def describe(self) -> str:
        return f'serial port {self.port}'

    def _open(self) -> None:
        if not os.path.exists(self.port):
            raise FileNotFoundError(2, 'does not exist')
        refusal = self._guard.refusal()
        if refusal is not None:
            if refusal != self._refused:
                self._refused = refusal
                self.log('warn', f'serial port {refusal}')
            raise OSError('another pty has its number')
        try:
            self._serial = serial.Serial(self.port, self.baud, timeout=self.read_timeout)
        except serial.SerialException as exc:
            raise OSError(str(exc)) from exc
        self._guard.opened()
        self._refused = None

    def _read(self) -> bytes:
        s = self._serial
        if s is None:
            raise OSError('port closed')
        try:
            return s.read(max(1, s.in_waiting))
        except (serial.SerialException, TypeError, AttributeError) as exc:
            # TypeError/AttributeError: pyserial racing a close() from stop()
            raise OSError(str(exc)) from exc

    def write(self, data: bytes) -> None:
        """Send bytes to the base station; OSError when the port is not open."""
        s = self._serial
        if s is None:
            raise OSError(f'{self.describe()} is not open')
        try:
            s.write(data)
        except serial.SerialException as exc:
            raise OSError(str(exc)) from exc

    def _close(self) -> None:
        s, self._serial = self._serial, None
        if s is not None:
            s.close()
