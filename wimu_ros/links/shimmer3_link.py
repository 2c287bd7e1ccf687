"""Shimmer3 units over Bluetooth serial: one port and one thread per unit, one driver for all.

Each ``Shimmer3PortLink`` runs its unit's state machine on a serial port
(pyserial; /dev/rfcommN from `rfcomm bind`, or any tty):

    opening -> stopping (a unit left streaming is stopped and its bytes discarded)
    -> inquiry -> set rate -> set sensors (and a new inquiry) -> calibration
    (LN accel, gyro, mag blocks) -> starting -> streaming

and hands the streamed bytes to its ``core.shimmer3_unit.Shimmer3UnitCore``.
A failure in any state (port missing or lost, no or garbled answer, an ack
not in time, silence while streaming) closes the port, sets the unit's
diagnostics to ERROR and retries from the start after a backoff that
doubles up to ``backoff_max``; the answer timeout doubles with it (up to 8
s), so a unit that acks late is still taken. One log line per state change:
a failure is logged once (the same failure again at debug level), and the
unit's first stream and every stream after a failure at info level. The
other units' threads are not affected.
"""
from __future__ import annotations

import os
import threading
import time
from typing import Callable, Optional

import serial

from ..core import shimmer3 as s3
from ..core.shimmer3_unit import STREAMING, Shimmer3UnitCore
from .pty_guard import PtyGuard

LogFn = Callable[[str, str], None]
OnReadings = Callable[[list], None]
STATE_TIMEOUT_MAX = 8.0


class UnitFailure(Exception):
    """The unit failed in the current state; the message says how (``detail``: e.g. the time
    waited, which changes from one retry to the next and so is not part of "the same failure")."""

    def __init__(self, message: str, detail: str = ''):
        super().__init__(message)
        self.detail = detail


class Shimmer3PortLink:
    """The state machine of one unit on one serial port, in a thread of its own."""

    def __init__(self, core: Shimmer3UnitCore, on_readings: OnReadings, log: Optional[LogFn] = None,
                 baud: int = 115200, timeout: float = 1.0, stream_timeout: float = 2.0,
                 backoff_initial: float = 0.2, backoff_max: float = 5.0, rate_hz: Optional[float] = None):
        self.core = core
        self.on_readings = on_readings
        self.log = log or (lambda level, msg: None)
        self.baud = int(baud)
        self.timeout = float(timeout)
        self.stream_timeout = float(stream_timeout)
        self.backoff_initial = float(backoff_initial)
        self.backoff_max = float(backoff_max)
        self.rate_hz = float(rate_hz if rate_hz is not None else core.rate_hz)
        self.attempts = 0
        self.consumer_errors = 0
        self._serial: Optional[serial.Serial] = None
        self._guard = PtyGuard(core.port)
        self._stop = threading.Event()
        self._streaming = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f'shimmer3 {core.port}', daemon=True)
        self._last_failure: Optional[tuple[str, str]] = None
        self._streak = 0   # failures since the last stream started
        self._rate_warned = False
        self._offset = 0

    @property
    def connected(self) -> bool:
        return self._streaming.is_set()

    def wait_streaming(self, timeout: float) -> bool:
        return self._streaming.wait(timeout)

    def start(self) -> 'Shimmer3PortLink':
        self._thread.start()
        return self

    def stop(self, timeout: float = 3.0) -> None:
        self._stop.set()
        ser = self._serial
        if ser is not None and self._streaming.is_set():
            try:   # leave the unit idle, as the vendor's tools do
                ser.write(s3.cmd_stop_streaming())
            except (serial.SerialException, OSError, TypeError, AttributeError):
                pass
        self._thread.join(timeout)
        self._close()

    # ------------------------------------------------------------ thread
    def _who(self) -> str:
        return f'{self.core.name} ({self.core.port})'

    def _state(self, state: str) -> None:
        self.core.set_state(state)
        self.log('debug', f'{self._who()}: {state}')

    def _run(self) -> None:
        delay = self.backoff_initial
        while not self._stop.is_set():
            self.attempts += 1
            if self._streak == 0:
                delay = self.backoff_initial
            state_before = self.core.state
            try:
                self._session()
            except UnitFailure as exc:
                self._streaming.clear()
                state, reason = self.core.state, str(exc)
                detail = f' ({exc.detail})' if exc.detail else ''
                if self._stop.is_set():
                    break
                self._streak += 1
                was_streaming = state == STREAMING
                # a stream that ends is a state change of its own: 'stream lost', then reopening
                self.core.set_state('stream lost' if was_streaming else state, error=reason + detail)
                if was_streaming:
                    delay = self.backoff_initial
                key = (state, reason)
                if key != self._last_failure:
                    self.log('error', f'{self._who()}: {state} failed: {reason}{detail}; retrying with '
                             f'backoff (first retry in {delay:.1f} s)')
                    self._last_failure = key
                else:
                    self.log('debug', f'{self._who()}: {state} failed again: {reason}{detail}')
            except Exception as exc:  # noqa: BLE001 - a bug must not end the unit's thread
                self._streaming.clear()
                self._streak += 1
                self.core.set_state(state_before, error=f'{type(exc).__name__}: {exc}')
                self.log('error', f'{self._who()}: unexpected {type(exc).__name__}: {exc}; retrying')
            finally:
                self._close()
            if self._stop.wait(delay):
                break
            delay = min(delay * 2, self.backoff_max)

    def _answer_timeout(self) -> float:
        """Answer timeout: doubles with each consecutive failure (a unit that acks late)."""
        return min(self.timeout * (2 ** min(self._streak, 4)), STATE_TIMEOUT_MAX)

    def _close(self) -> None:
        ser, self._serial = self._serial, None
        if ser is not None:
            try:
                ser.close()
            except (serial.SerialException, OSError):
                pass

    def _open(self) -> None:
        self._state('opening')
        if not os.path.exists(self.core.port):
            raise UnitFailure('port does not exist (unit off, or `rfcomm bind` not done?)')
        refusal = self._guard.refusal()
        if refusal is not None:
            raise UnitFailure(f'port {refusal}')
        try:
            self._serial = serial.Serial(self.core.port, self.baud, timeout=0.05)
        except (serial.SerialException, OSError) as exc:
            raise UnitFailure(f'cannot open the port: {exc}') from None
        self._guard.opened()
        self._offset = 0

    def _read(self) -> bytes:
        ser = self._serial
        if ser is None:
            raise UnitFailure('port closed')
        try:
            data = ser.read(max(1, ser.in_waiting))
        except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
            raise UnitFailure(f'port lost: {exc}') from None
        self._offset += len(data)
        return data

    def _write(self, data: bytes) -> None:
        try:
            self._serial.write(data)
        except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
            raise UnitFailure(f'port lost: {exc}') from None

    def _expect(self, parser: s3.ResponseParser, want: str, what: str,
                kind: Optional[str] = None) -> s3.Response:
        """Read until a response of kind ``want`` (an ack, or a response after its ack)."""
        deadline = time.monotonic() + self._answer_timeout()
        while not self._stop.is_set():
            for r in parser.feed(self._read()):
                if r.kind == want and (kind is None or r.value[0] == kind):
                    return r
            if time.monotonic() > deadline:
                parser.flush_run()
                raise UnitFailure(f'no {what}', f'waited {self._answer_timeout():.1f} s')
        raise UnitFailure('stopped')

    def _command(self, parser: s3.ResponseParser, data: bytes, want: str, what: str,
                 kind: Optional[str] = None) -> s3.Response:
        self._write(data)
        return self._expect(parser, want, what, kind)

    def _calibration_blocks(self, parser: s3.ResponseParser) -> dict[str, bytes]:
        """The LN accel, gyro and mag blocks: one GET each (0x13, 0x16, 0x19); a unit that
        does not answer those gets C#'s get-all (0x2C, answered by 0x2D with all four)."""
        blocks: dict[str, bytes] = {}

        def take(r: s3.Response) -> None:
            if r.kind == 'calibration':
                blocks[r.value[0]] = r.value[1]
            elif r.kind == 'all_calibration':
                blocks.update(r.value)

        try:
            for kind in ('accel', 'gyro', 'mag'):
                if kind not in blocks:
                    take(self._command(parser, s3.cmd_get_calibration(kind), 'calibration',
                                       f'{kind} calibration response', kind))
        except UnitFailure:
            self._write(s3.cmd_get_all_calibration())
            take(self._expect(parser, 'all_calibration', 'calibration response (neither to '
                              'GET 0x13/0x16/0x19 nor to get-all 0x2C)'))
        return blocks

    def _session(self) -> None:
        core = self.core
        self._open()
        parser = s3.ResponseParser(on_reject=core.on_reject)
        # a unit left streaming by an earlier host: stop it and drop what it sent
        self._state('stopping')
        self._write(s3.cmd_stop_streaming())
        end = time.monotonic() + 0.3
        while time.monotonic() < end and not self._stop.is_set():
            core.stale_bytes += len(self._read())
        start = self._offset
        parser.pos = start

        self._state('inquiry')
        inq = self._command(parser, s3.cmd_inquiry(), 'inquiry', 'inquiry response').value
        want_div = s3.divider_for(self.rate_hz)
        if inq.divider != want_div:
            self._state('set rate')
            self._command(parser, s3.cmd_set_sampling_rate(self.rate_hz), 'ack', 'ack of set sampling rate')
        have = set(inq.channels)
        if not all(c in have for c in s3.ACCEL_IDS + s3.GYRO_IDS + s3.MAG_IDS) or inq.divider != want_div:
            self._state('set sensors')
            self._command(parser, s3.cmd_set_sensors(s3.IMU_SENSORS), 'ack', 'ack of set sensors')
            inq = self._command(parser, s3.cmd_inquiry(), 'inquiry', 'inquiry response').value
            if inq.divider != want_div and not self._rate_warned:
                # the unit keeps its own rate: stream at it (diagnostics expect that rate)
                self._rate_warned = True
                self.log('warn', f'{self._who()}: the unit stays at {inq.rate_hz:.3f} Hz after set '
                         f'sampling rate {self.rate_hz} Hz (divider {inq.divider}, asked {want_div}); '
                         'streaming at its rate')
        self._state('calibration')
        blocks = self._calibration_blocks(parser)
        try:
            core.configure(inq, blocks)
        except ValueError as exc:
            raise UnitFailure(str(exc)) from None

        self._state('starting')
        self._write(s3.cmd_start_streaming())
        # the ack and the first packets may come in one read: hand what follows the ack on;
        # a unit that streams without acking is taken once two packets line up
        deadline = time.monotonic() + self._answer_timeout()
        rest = b''
        seen = bytearray()
        probe = s3.PacketStream(s3.PacketLayout.from_channels(inq.channels), divider=inq.divider)
        while not self._stop.is_set():
            data = self._read()
            if data:
                if data[0] == s3.ACK and not seen:
                    rest = data[1:]
                    break
                # anything else (an ack after other bytes, or no ack): data once packets line up
                seen += data
                probe.feed(data)
                if probe.packets >= 2:
                    self.log('debug', f'{self._who()}: streaming (the ack of start streaming was '
                             'not the first byte)')
                    rest = bytes(seen)
                    break
            if time.monotonic() > deadline:
                parser.feed(bytes(seen))
                parser.flush_run()
                raise UnitFailure('no ack of start streaming', f'waited {self._answer_timeout():.1f} s')
        parser.flush_run()
        core.start_stream(start_offset=self._offset - len(rest))
        fresh = self._last_failure is not None or core.connects == 0
        core.set_state(STREAMING)
        self._streaming.set()
        if fresh:
            self.log('info', f'{self._who()}: streaming at {inq.rate_hz:g} Hz '
                     f'(channels {" ".join(f"{c:02x}" for c in inq.channels)}; calibration: '
                     f'{core.calibration_source()})')
        self._last_failure = None
        self._streak = 0
        last_data = time.monotonic()
        if rest:
            self._deliver(rest, time.time())
        while not self._stop.is_set():
            data = self._read()
            now = time.monotonic()
            if data:
                last_data = now
                self._deliver(data, time.time())
            elif now - last_data > self.stream_timeout:
                raise UnitFailure(f'no data for {self.stream_timeout:.1f} s (unit stopped streaming)')

    def _deliver(self, data: bytes, rx_time: float) -> None:
        readings = self.core.feed(data, rx_time)
        if not readings:
            return
        try:
            self.on_readings(readings)
        except Exception as exc:  # noqa: BLE001 - the link must outlive a consumer bug
            self.consumer_errors += 1
            level = 'error' if self.consumer_errors == 1 else 'debug'
            self.log(level, f'{self._who()}: consumer failed: {type(exc).__name__}: {exc}')


class Shimmer3Links:
    """All units' port links, started and stopped together (what the driver node holds)."""

    def __init__(self, links: list[Shimmer3PortLink]):
        self.links = links

    @property
    def connected(self) -> bool:
        return any(link.connected for link in self.links)

    def start(self) -> 'Shimmer3Links':
        for link in self.links:
            link.start()
        return self

    def stop(self) -> None:
        for link in self.links:
            link.stop()
