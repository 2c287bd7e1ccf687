"""The driver's pure core for Shimmer3 units: per-unit bytes -> calibrated, stamped readings (no rclpy).

One ``Shimmer3UnitCore`` per unit (one Bluetooth serial port each). The link
(``links.shimmer3_link``) runs the unit's state machine (open, inquiry, set
rate and sensors, read calibration, start streaming) and hands this core the
inquiry, the calibration blocks and then the streamed bytes; the core
decodes packets (``core.shimmer3``), applies the unit's own calibration (or
a calibration file on top of it), stamps every sample and keeps the unit's
health for /diagnostics: state, rate, samples lost (from gaps in the
timestamps), resyncs and every rejected byte run.

Stamps (``stamp_source``):

* ``receive``: host receive time, by the rule of the driver's other links
  (``core.pairing.receive_stamps``): the n packets of one read are spaced one
  sample period apart, ending at the receive time, with room for the samples
  the unit's timestamps say were lost inside the read (``TickClock``), so the
  sample after such a gap gets the gap's time as its dt; strictly increasing.
* ``packet``: the unit's 32768 Hz clock, unwrapped across its 24-bit wrap
  (512 s): anchor + ticks / 32768, the anchor being the receive time of the
  first sample; re-anchored (never backwards) when the stamp drifts more
  than ``max_skew`` from the receive time, e.g. after a reconnection.
"""
from __future__ import annotations

from typing import Any, Callable, Optional

import numpy as np

from . import shimmer3 as s3
from .driver_core import Reading
from .health import ERROR, STALE, HealthStatus, SensorHealth
from .pairing import receive_stamps
from .types import PACKET_MOD, RawSample

LogFn = Callable[[str, str], None]
STREAMING = 'streaming'


class Shimmer3UnitCore:
    """Decoder, calibration, clock and health of one Shimmer3 unit."""

    def __init__(self, index: int, name: str, port: str, rate_hz: float, stamp_source: str = 'receive',
                 log: Optional[LogFn] = None, stale_timeout: float = 2.0, max_skew: float = 0.5,
                 start_time: float = 0.0, calibration: Any = None):
        if stamp_source not in ('receive', 'packet'):
            raise ValueError(f"stamp_source must be 'receive' or 'packet', got {stamp_source!r}")
        self.index, self.name, self.port = int(index), str(name), str(port)
        self.rate_hz = float(rate_hz)
        self.stamp_source = stamp_source
        self.log = log or (lambda level, msg: None)
        self.max_skew = float(max_skew)
        self.user_calibration = calibration
        self.health = SensorHealth(name, index, rate_hz, -85.0, stale_timeout, start_time=start_time)
        self.state = 'connecting'
        self.last_error: Optional[str] = None
        self.failed_state: Optional[str] = None
        self.connects = 0
        self.failures = 0
        self.rejected_bytes = 0
        self.rejected_runs = 0
        self.resyncs = 0
        self.stream_acks = 0
        self.stale_bytes = 0
        self.wraps = 0
        self.inquiry: Optional[s3.Inquiry] = None
        self.device: Optional[s3.DeviceCalibration] = None
        self.calibration: Any = None
        self._stream: Optional[s3.PacketStream] = None
        self._clock: Optional[s3.TickClock] = None
        self._last_stamp = -np.inf
        self._anchor: Optional[float] = None
        self._anchor_ticks = 0
        self._warned: set[str] = set()

    # ------------------------------------------------------------- state
    def set_state(self, state: str, error: Optional[str] = None) -> None:
        """Link state; an ``error`` marks a failure (ERROR on /diagnostics until streaming)."""
        self.state = state
        if error is not None:
            self.failures += 1
            self.last_error = error
            self.failed_state = state
        if state == STREAMING:
            self.connects += 1
            self.last_error = None

    def on_reject(self, offset: int, length: int, reason: str) -> None:
        """A rejected byte run (any state): counted, logged once per reason then at debug level."""
        self.rejected_bytes += length
        self.rejected_runs += 1
        self.health.reject(reason)
        msg = f'{self.name} ({self.port}): {length} bytes rejected at byte {offset}: {reason}'
        if reason in self._warned:
            self.log('debug', msg)
        else:
            self._warned.add(reason)
            self.log('warn', msg + ' (further ones counted, logged at debug level)')

    # ------------------------------------------------------------- configuration
    def configure(self, inquiry: s3.Inquiry, blocks: dict[str, bytes]) -> s3.DeviceCalibration:
        """The unit's inquiry and calibration blocks -> its calibration (ValueError if unusable)."""
        missing = [n for ids, n in ((s3.ACCEL_IDS, 'LN accel'), (s3.GYRO_IDS, 'gyro'), (s3.MAG_IDS, 'mag'))
                   if not all(c in inquiry.channels for c in ids)]
        if missing:
            raise ValueError(f'the unit does not stream {", ".join(missing)} '
                             f'(channels {[hex(c) for c in inquiry.channels]})')
        cals = {k: s3.decode_calibration_block(blocks[k], k, s3.default_calibration(k, inquiry))
                for k in ('accel', 'gyro', 'mag')}
        self.inquiry = inquiry
        self.device = s3.DeviceCalibration(cals['accel'], cals['gyro'], cals['mag'])
        self.calibration = (self.device if self.user_calibration is None
                            else OnDevice(self.user_calibration, self.device))
        self.health.expected_rate_hz = inquiry.rate_hz
        return self.device

    def start_stream(self, start_offset: int = 0) -> None:
        """Streaming begins: a fresh decoder and clock (timestamps restart with each stream)."""
        if self.inquiry is None:
            raise RuntimeError('configure() first')
        layout = s3.PacketLayout.from_channels(self.inquiry.channels)
        self._stream = s3.PacketStream(layout, self.on_reject, start_offset, divider=self.inquiry.divider)
        self._clock = s3.TickClock(self.inquiry.divider)
        self._anchor = None

    # ------------------------------------------------------------- data
    def feed(self, data: bytes, rx_time: float) -> list[Reading]:
        """Streamed bytes received at ``rx_time`` -> readings."""
        if self._stream is None:
            return []
        before = (self._stream.resyncs, self._stream.acks)
        packets = self._stream.feed(data)
        self.resyncs += self._stream.resyncs - before[0]
        self.stream_acks += self._stream.acks - before[1]
        if not packets:
            return []
        period = self.inquiry.divider / s3.CLOCK_HZ
        n = len(packets)
        cal = self.calibration
        acc = np.asarray(cal.accel_si(np.vstack([p.accel for p in packets])), dtype=float)
        gyr = np.asarray(cal.gyro_si(np.vstack([p.gyro for p in packets])), dtype=float)
        mag = np.asarray(cal.mag_si(np.vstack([p.mag for p in packets])), dtype=float)
        numbers, ticks, lost = [], [], []
        for p in packets:
            wraps = self._clock.wraps
            t, lost_k = self._clock.update(p.timestamp)
            self.wraps += self._clock.wraps - wraps
            number = self._clock.sample_count % PACKET_MOD
            self.health.packet(number, None, rx_time, 1)
            numbers.append(number)
            ticks.append(t)
            lost.append(lost_k)
        if self.stamp_source == 'receive':
            stamps = receive_stamps([1] * n, lost, rx_time, 1.0 / period, self._last_stamp)
            self._last_stamp = stamps[-1]
        else:
            stamps = [self._packet_stamp(t, rx_time - (n - 1 - k) * period) for k, t in enumerate(ticks)]
        return [Reading(node_id=self.index, sensor=self.name, frame_id=self.name, stamp=stamps[k],
                        packet_number=numbers[k], rssi=None, sample_index=0, samples_per_packet=1,
                        accel=acc[k], mag=mag[k], gyro=gyr[k], packet=None,
                        raw=RawSample(self.index, numbers[k], None, p.accel, p.mag, p.gyro, am_type=0))
                for k, p in enumerate(packets)]

    def _packet_stamp(self, ticks: int, rx: float) -> float:
        if self._anchor is not None:
            stamp = self._anchor + (ticks - self._anchor_ticks) / s3.CLOCK_HZ
            if abs(stamp - rx) <= self.max_skew:
                self._last_stamp = stamp
                return stamp
        # first sample of a stream, or drift beyond max_skew: re-anchor, never backwards
        period = self.inquiry.divider / s3.CLOCK_HZ
        self._anchor = max(rx, self._last_stamp + period)
        self._anchor_ticks = ticks
        self._last_stamp = self._anchor
        return self._anchor

    # ------------------------------------------------------------- reports
    def status(self, now: float) -> HealthStatus:
        up = self.state == STREAMING
        st = self.health.status(now, link_up=True)
        if not up:
            if self.last_error is not None:
                now_in = '' if self.state == self.failed_state else f' (now {self.state})'
                st.level, st.message = ERROR, f'{self.failed_state}: {self.last_error}{now_in}'
            else:
                st.level, st.message = STALE, f'{self.state} (not streaming yet)'
        st.hardware_id = self.port
        st.values = [(k, v) for k, v in st.values if not k.startswith('rssi')] + [
            ('port', self.port), ('state', self.state), ('last error', self.last_error or ''),
            ('streams started', str(self.connects)), ('failures', str(self.failures)),
            ('rejected bytes', str(self.rejected_bytes)), ('rejected runs', str(self.rejected_runs)),
            ('resyncs', str(self.resyncs)), ('acks while streaming', str(self.stream_acks)),
            ('bytes of an earlier stream discarded', str(self.stale_bytes)),
            ('clock wraps', str(self.wraps)),
            ('calibration', self.calibration_source()),
        ]
        return st

    def calibration_source(self) -> str:
        if self.device is None:
            return 'not read yet'
        src = 'unit' if not self.device.defaults_used else \
            f'unit (vendor defaults for {", ".join(self.device.defaults_used)})'
        if self.user_calibration is not None:
            return f'{self.user_calibration.method} file on top of the {src} calibration'
        return src

    def summary(self) -> str:
        return (f'{self.name} ({self.port}): {self.health.packets} samples, {self.health.lost} lost, '
                f'{self.resyncs} resyncs, {self.rejected_bytes} bytes rejected in {self.rejected_runs} runs, '
                f'{self.failures} failures, state {self.state}')


class OnDevice:
    """A calibration file applied on top of a unit's own calibration.

    Its input is the unit's calibrated values (SI, sensor axes): an ellipsoid
    file with ``domain: device`` maps them by A (x - b); a 12-pose file with
    ``domain: device`` normalises each axis between its along / against
    values; the gyro loses the file's rest bias.
    """

    def __init__(self, file_cal: Any, device: s3.DeviceCalibration):
        self.file = file_cal
        self.device = device
        self.method = file_cal.method

    def accel_si(self, counts) -> np.ndarray:
        return self.file.device_accel(self.device.accel_si(counts))

    def mag_si(self, counts) -> np.ndarray:
        return self.file.device_mag(self.device.mag_si(counts))

    def gyro_si(self, counts) -> np.ndarray:
        return self.device.gyro_si(counts) - np.asarray(self.file.gyro_bias, dtype=float)


class Shimmer3Network:
    """All units of one driver: what the node asks for diagnostics and the shutdown line."""

    def __init__(self, units: list[Shimmer3UnitCore]):
        self.units = units

    def diagnostics(self, now: float, link_up: bool = True) -> list[HealthStatus]:
        return [u.status(now) for u in self.units]

    def summary(self) -> str:
        return '; '.join(u.summary() for u in self.units)


def parse_ports(entries) -> list[tuple[str, str]]:
    """``['/dev/rfcomm0:upper_arm', ...]`` -> [(port, name)]; ValueError naming the bad entry."""
    out, names, ports = [], set(), set()
    for entry in entries:
        port, sep, name = str(entry).rpartition(':')
        if not sep or not port or not name or not name.replace('_', '').isalnum():
            raise ValueError(f"entry {entry!r} is not 'PORT:NAME' with a name of letters, digits "
                             "and '_' (e.g. '/dev/rfcomm0:upper_arm')")
        if name in names:
            raise ValueError(f'sensor name {name!r} is given twice')
        if port in ports:
            raise ValueError(f'port {port!r} is given twice (one unit per port)')
        names.add(name)
        ports.add(port)
        out.append((port, name))
    if not out:
        raise ValueError("no units: give at least one 'PORT:NAME'")
    return out
