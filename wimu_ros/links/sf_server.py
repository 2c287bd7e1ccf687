"""A SerialForwarder server: one upstream link (serial or SerialForwarder), many TCP clients.

Packets with a good CRC from the upstream go to every client as
``[len][packet]``; frames with a bad CRC never reach them. Each client has its
own bounded queue and writer thread: a slow client loses its own packets
(counted in ``ClientStats.dropped``) and never stalls the others. Packets a
client sends are written upstream (serial: as proto 0x44 frames with a
sequence number).
"""
from __future__ import annotations

import queue
import socket
import threading
from dataclasses import dataclass
from typing import Callable, Optional

from ..core.framing import (PROTO_PACKET_ACK, PROTO_PACKET_NOACK, SF_HANDSHAKE, Deframer,
                            FrameError, SfDecoder, encode_frame, sf_check_handshake, sf_encode)
from .reconnect import LogFn
from .serial_link import SerialLink
from .sf import SfLink

DEFAULT_QUEUE = 512
DEFAULT_SNDBUF = 65536  # per-client kernel send buffer: bounds how stale a slow client gets


@dataclass
class ClientStats:
    """Packets offered to one client, sent to it, lost to its full queue; received from it."""

    address: str
    offered: int = 0
    sent: int = 0
    dropped: int = 0
    received: int = 0


class _Client:
    def __init__(self, sock: socket.socket, address: str, queue_size: int,
                 on_packet: Callable[[bytes], None], on_gone: Callable[['_Client'], None],
                 log: LogFn, handshake_timeout: float):
        self.sock = sock
        self.stats = ClientStats(address)
        self.queue: queue.Queue[Optional[bytes]] = queue.Queue(queue_size)
        self._on_packet = on_packet
        self._on_gone = on_gone
        self._log = log
        self._handshake_timeout = handshake_timeout
        self._closed = threading.Event()
        self._warned_full = False

    def start(self) -> None:
        threading.Thread(target=self._reader, name=f'sf client {self.stats.address} in',
                         daemon=True).start()

    def offer(self, message: bytes) -> None:
        self.stats.offered += 1
        try:
            self.queue.put_nowait(message)
        except queue.Full:
            self.stats.dropped += 1
            if not self._warned_full:
                self._warned_full = True
                self._log('warn', f'SerialForwarder client {self.stats.address} is too slow: '
                          'dropping its packets')

    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        try:
            self.queue.put_nowait(None)
        except queue.Full:
            pass
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()
        self._on_gone(self)

    def _reader(self) -> None:
        try:
            self.sock.settimeout(self._handshake_timeout)
            self.sock.sendall(SF_HANDSHAKE)
            reply = b''
            while len(reply) < 2:
                chunk = self.sock.recv(2 - len(reply))
                if not chunk:
                    raise ConnectionError('closed during handshake')
                reply += chunk
            sf_check_handshake(reply)
            self.sock.settimeout(None)
        except (OSError, FrameError) as exc:
            self._log('warn', f'SerialForwarder client {self.stats.address}: handshake failed ({exc})')
            self.close()
            return
        threading.Thread(target=self._writer, name=f'sf client {self.stats.address} out',
                         daemon=True).start()
        decoder = SfDecoder()
        try:
            while not self._closed.is_set():
                data = self.sock.recv(4096)
                if not data:
                    break
                for packet in decoder.feed(data):
                    self.stats.received += 1
                    self._on_packet(packet)
        except OSError:
            pass
        self.close()

    def _writer(self) -> None:
        try:
            while True:
                message = self.queue.get()
                if message is None or self._closed.is_set():
                    return
                self.sock.sendall(message)
                self.stats.sent += 1
        except OSError:
            self.close()


class SfServer:
    """Serve ``upstream`` packets to TCP clients on ``host:port`` (port 0: any free one).

    ``upstream`` is ``('serial', port, baud)`` or ``('sf', host, port)``.
    Each client gets ``queue_size`` packets of queue and a ``sndbuf``-byte socket
    send buffer; beyond that its packets are dropped.
    """

    def __init__(self, upstream: tuple, host: str = '127.0.0.1', port: int = 9002,
                 log: Optional[LogFn] = None, queue_size: int = DEFAULT_QUEUE,
                 handshake_timeout: float = 5.0, sndbuf: int = DEFAULT_SNDBUF, **backoff: float):
        self.log = log or (lambda level, msg: None)
        self.queue_size = queue_size
        self.sndbuf = sndbuf
        self.handshake_timeout = handshake_timeout
        self.packets_in = 0
        self.deframer = Deframer()
        self._seq = 0
        self._clients: list[_Client] = []
        self.finished_clients: list[ClientStats] = []
        self._lock = threading.Lock()
        kind = upstream[0]
        if kind == 'serial':
            self.link = SerialLink(upstream[1], self._on_serial_bytes, self.log,
                                   baud=upstream[2], **backoff)
        elif kind == 'sf':
            self.link = SfLink(upstream[1], self._on_packet, self.log, port=upstream[2], **backoff)
        else:
            raise ValueError(f"upstream must be ('serial', port, baud) or ('sf', host, port), got {upstream!r}")
        self._listener = socket.create_server((host, port), reuse_port=False)
        self._listener.settimeout(0.2)
        self.address: tuple[str, int] = self._listener.getsockname()[:2]
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None

    @property
    def clients(self) -> list[ClientStats]:
        with self._lock:
            return [c.stats for c in self._clients]

    def start(self) -> 'SfServer':
        self.link.start()
        self._thread = threading.Thread(target=self._accept, name='sf server accept', daemon=True)
        self._thread.start()
        self.log('info', f'SerialForwarder serving {self.link.describe()} on '
                 f'{self.address[0]}:{self.address[1]}')
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self._listener.close()
        self.link.stop()
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            c.close()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                sock, addr = self._listener.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.sndbuf)
            client = _Client(sock, f'{addr[0]}:{addr[1]}', self.queue_size, self._upstream_write,
                             self._gone, self.log, self.handshake_timeout)
            with self._lock:
                self._clients.append(client)
            self.log('info', f'SerialForwarder client {client.stats.address} connected')
            client.start()

    def _gone(self, client: _Client) -> None:
        with self._lock:
            if client in self._clients:
                self._clients.remove(client)
                self.finished_clients.append(client.stats)
        self.log('info', f'SerialForwarder client {client.stats.address} left '
                 f'(sent {client.stats.sent}, dropped {client.stats.dropped})')

    def _on_serial_bytes(self, data: bytes, rx_time: float) -> None:
        for frame in self.deframer.feed(data):
            if frame.proto in (PROTO_PACKET_NOACK, PROTO_PACKET_ACK) and frame.packet:
                self._on_packet(frame.packet, rx_time)

    def _on_packet(self, packet: bytes, rx_time: float) -> None:
        self.packets_in += 1
        try:
            message = sf_encode(packet)
        except FrameError:
            return
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            c.offer(message)

    def _upstream_write(self, packet: bytes) -> None:
        try:
            if isinstance(self.link, SerialLink):
                self._seq = (self._seq + 1) & 0xFF
                self.link.write(encode_frame(packet, PROTO_PACKET_ACK, self._seq))
            else:
                self.link.send(packet)
        except (OSError, FrameError) as exc:
            self.log('warn', f'cannot forward a client packet upstream: {exc}')
