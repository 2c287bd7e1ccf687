"""SerialForwarder TCP client: handshake, then length-prefixed packets to ``on_bytes``.

``on_bytes(packet, rx_time)`` receives one deframed packet per call (dispatch +
AM header + payload): feed it to ``DriverCore.feed_packet``; given ``on_packets(packets,
rx_time)`` instead receives the packets of one socket read together (``DriverCore.
feed_packets``: stamped as one read, so a burst after a stall goes a period apart).
"""
from __future__ import annotations

import socket
from typing import Callable, Optional

from ..core.framing import SF_DEFAULT_PORT, SF_HANDSHAKE, FrameError, SfDecoder, sf_check_handshake, sf_encode
from .reconnect import LogFn, OnBytes, ReconnectingReader


class SfLink(ReconnectingReader):
    """Client of a SerialForwarder at ``host:port``; reconnects when it closes."""

    delivers_packets = True

    def __init__(self, host: str, on_bytes: OnBytes, log: Optional[LogFn] = None,
                 port: int = SF_DEFAULT_PORT, connect_timeout: float = 2.0,
                 read_timeout: float = 0.2, on_packets: Optional[Callable[[list, float], None]] = None,
                 **backoff: float):
        super().__init__(self._on_chunk, log, **backoff)
        self.on_packet = on_bytes
        self.on_packets = on_packets
        self.host = host
        self.port = int(port)
        self.connect_timeout = connect_timeout
        self.read_timeout = read_timeout
        self.packets = 0
        self.truncated = 0
        """Packets cut short by a closed connection (a length byte that promised more)."""
        self._zero_length = 0
        self._sock: Optional[socket.socket] = None
        self._decoder = SfDecoder()

    def describe(self) -> str:
        return f'SerialForwarder {self.host}:{self.port}'

    def _open(self) -> None:
        sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout)
        try:
            sock.sendall(SF_HANDSHAKE)
            reply = b''
            while len(reply) < 2:
                chunk = sock.recv(2 - len(reply))
                if not chunk:
                    raise ConnectionError('closed during the SerialForwarder handshake')
                reply += chunk
            sf_check_handshake(reply)
        except (OSError, FrameError) as exc:
            sock.close()
            raise OSError(str(exc)) from exc
        sock.settimeout(self.read_timeout)
        self._zero_length += self._decoder.stats['zero_length']
        self._decoder = SfDecoder()
        self._sock = sock

    def _read(self) -> bytes:
        sock = self._sock
        if sock is None:
            raise OSError('socket closed')
        try:
            data = sock.recv(4096)
        except socket.timeout:
            return b''
        if not data:
            raise ConnectionError('closed by the SerialForwarder')
        return data

    def _on_lost(self) -> None:
        if self._decoder.pending():
            self.truncated += 1
            level = 'warn' if self.truncated == 1 else 'debug'
            self.log(level, f'{self.describe()}: connection closed inside a packet '
                     f'({self._decoder.pending()} of its bytes came); counted as truncated_frame')

    def counts(self) -> dict[str, int]:
        zero = self._zero_length + self._decoder.stats['zero_length']
        return {k: v for k, v in (('truncated_frame', self.truncated), ('zero_length', zero)) if v}

    def _on_chunk(self, data: bytes, rx_time: float) -> None:
        packets = self._decoder.feed(data)
        self.packets += len(packets)
        if self.on_packets is not None:
            if packets:
                self.on_packets(packets, rx_time)
            return
        for packet in packets:
            self.on_packet(packet, rx_time)

    def send(self, packet: bytes) -> None:
        """Send one packet (dispatch + AM header + payload) to the motes."""
        sock = self._sock
        if sock is None:
            raise OSError(f'{self.describe()} is not connected')
        sock.sendall(sf_encode(packet))

    def _close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            sock.close()
