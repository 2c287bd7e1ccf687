"""Links over real pty pairs and loopback sockets: faults end to end, unplug/replug, SF client."""
from __future__ import annotations

import os
import socket
import threading
import time
import tty

import numpy as np
import pytest

from conftest import pty_with_number, wait_for
from wimu_ros.core.driver_core import DriverCore
from wimu_ros.core.settings import DriverSettings
from wimu_ros.core.framing import SF_HANDSHAKE, encode_am, frame_am, sf_encode
from wimu_ros.core.layout import PacketDecoder
from wimu_ros.core.types import AmPacket
from wimu_ros.links.serial_link import SerialLink
from wimu_ros.links.sf import SfLink

WIMU = PacketDecoder.from_config()
FAST = {'backoff_initial': 0.02, 'backoff_max': 0.1}




def frame(node: int, n: int) -> bytes:
    return frame_am(WIMU.encode(node, 0x80, n, -55, [2048, 2048, 2149], [100, 0, 0]))


class Collector:
    def __init__(self, core: DriverCore):
        self.core = core
        core.log = self.log
        self.readings = []
        self.reads: list[tuple[int, float]] = []
        self.logs: list[tuple[str, str]] = []
        self.lock = threading.RLock()

    def on_bytes(self, data: bytes, rx_time: float) -> None:
        with self.lock:
            self.readings += self.core.feed(data, rx_time)

    def on_packet(self, packet: bytes, rx_time: float) -> None:
        with self.lock:
            self.readings += self.core.feed_packet(packet, rx_time)

    def on_packets(self, packets: list, rx_time: float) -> None:
        with self.lock:
            self.reads.append((len(packets), rx_time))
            self.readings += self.core.feed_packets(packets, rx_time)

    def log(self, level: str, msg: str) -> None:
        with self.lock:
            self.logs.append((level, msg))

    def numbers(self, node: int = 1) -> list[int]:
        with self.lock:
            return [r.packet_number for r in self.readings if r.node_id == node]


class Pty:
    """A pty pair whose slave is reachable through a stable symlink (a 'device')."""

    def __init__(self, link_path: str):
        self.path = link_path
        self.plug()

    def plug(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        tmp = self.path + '.tmp'
        os.symlink(os.ttyname(self.slave), tmp)
        os.replace(tmp, self.path)

    def unplug(self) -> None:
        os.unlink(self.path)
        os.close(self.master)
        os.close(self.slave)

    def write(self, data: bytes) -> None:
        os.write(self.master, data)


@pytest.fixture
def device(tmp_path):
    pty = Pty(str(tmp_path / 'ttyWIMU'))
    yield pty
    try:
        pty.unplug()
    except OSError:
        pass


def test_serial_faults_end_to_end_over_pty(device):
    col = Collector(DriverCore(DriverSettings.for_sensors({1: 'upper_arm', 2: 'forearm'}, rate_hz=20.0), WIMU))
    link = SerialLink(device.path, col.on_bytes, col.log, baud=115200, **FAST)
    link.start()
    try:
        assert link.wait_connected(10)
        bad_crc = bytearray(frame(1, 100))
        bad_crc[4] ^= 0x40
        pkt = WIMU.encode(1, 0x80, 101, -55, [0, 0, 0], [0, 0, 0])
        lying = frame_am(AmPacket(pkt.dest, pkt.src, 3, pkt.group, pkt.am_type, pkt.payload))
        truncated = frame(1, 102)[:9]
        stream = (b'\xaa\xbb' + frame(1, 0) + bytes(bad_crc) + frame(1, 1) + lying + frame(2, 0) +
                  truncated + frame(1, 2) + frame(7, 0) + frame(1, 3))
        for i in range(0, len(stream), 7):      # dribble it in small writes
            device.write(stream[i:i + 7])
        assert wait_for(lambda: len(col.numbers(1)) == 4)
        assert col.numbers(1) == [0, 1, 2, 3] and col.numbers(2) == [0] and col.numbers(7) == []
        # one frame of an unknown node id is not yet a sensor (5 consistent ones make one)
        assert col.core.link_counts() == {'garbage_bytes': 2, 'bad_crc': 2, 'bad_length': 1,
                                          'unconfirmed_node': 1}
        assert [m for lv, m in col.logs if 'unknown node id' in m] == []
        assert link.reconnects == 0 and link.connects == 1
    finally:
        link.stop()


def test_unplug_and_replug_resumes(device):
    col = Collector(DriverCore(DriverSettings.for_sensors({1: 'upper_arm'}, rate_hz=20.0), WIMU))
    link = SerialLink(device.path, col.on_bytes, col.log, **FAST)
    link.start()
    try:
        assert link.wait_connected(10)
        device.write(b''.join(frame(1, n) for n in range(5)))
        assert wait_for(lambda: len(col.numbers()) == 5)
        device.unplug()
        assert wait_for(lambda: not link.connected and link.failures >= 2)
        device.plug()
        assert wait_for(lambda: link.connected)
        device.write(b''.join(frame(1, n) for n in range(5, 10)))
        assert wait_for(lambda: len(col.numbers()) == 10)
        assert col.numbers() == list(range(10))
        assert link.reconnects == 1 and link.connects == 2
        errors = [m for lv, m in col.logs if lv == 'error']
        # the outage is logged once; failed reopens only at debug level
        assert len(errors) == 1 and 'link lost' in errors[0]
        assert any('still unavailable' in m for lv, m in col.logs if lv == 'debug')
        assert [m for lv, m in col.logs if lv == 'info'][-1].endswith('link up again')
    finally:
        link.stop()
    assert not link.connected


def test_missing_port_named_once_then_retried(tmp_path):
    path = str(tmp_path / 'ttyNOPE')
    col = Collector(DriverCore(DriverSettings.for_sensors({1: 'upper_arm'}, rate_hz=20.0), WIMU))
    link = SerialLink(path, col.on_bytes, col.log, **FAST)
    link.start()
    pty = None
    try:
        assert wait_for(lambda: link.failures >= 3)
        errors = [m for lv, m in col.logs if lv == 'error']
        assert errors == [f'serial port {path}: cannot open (does not exist); '
                          'retrying with backoff']
        pty = Pty(path)
        assert wait_for(lambda: link.connected)
        pty.write(frame(1, 42))
        assert wait_for(lambda: col.numbers() == [42])
        assert link.reconnects == 1
    finally:
        link.stop()
        if pty:
            pty.unplug()


def _direct_pty():
    master, slave = os.openpty()
    tty.setraw(slave)
    return master, slave, os.ttyname(slave)


def _pending(master: int) -> bytes:
    """What a pty's slave side has written, without waiting."""
    os.set_blocking(master, False)
    try:
        return os.read(master, 4096)
    except BlockingIOError:
        return b''


def test_a_closed_pty_number_given_to_another_pty_is_not_reopened():
    """/dev/pts numbers are shared by every program (and network namespace) of the machine:
    once a simulator's pty is closed, the next pty opened anywhere gets its number. The link
    must not open that pty (it would read and flush another program's stream)."""
    col = Collector(DriverCore(DriverSettings.for_sensors({1: 'upper_arm'}, rate_hz=20.0), WIMU))
    master, slave, path = _direct_pty()
    link = SerialLink(path, col.on_bytes, col.log, **FAST)
    link.start()
    other = None
    try:
        assert link.wait_connected(10)
        os.write(master, b''.join(frame(1, n) for n in range(3)))
        assert wait_for(lambda: col.numbers() == [0, 1, 2])
        os.close(master)          # the simulator ends
        os.close(slave)
        assert wait_for(lambda: not link.connected)
        other = pty_with_number(path)    # another program's new pty, the same number
        before = link.failures
        os.write(other[0], frame(1, 50))
        assert wait_for(lambda: link.failures >= before + 3)     # tried again, and again
        assert link.connects == 1 and col.numbers() == [0, 1, 2]
        # its stream is left alone: not read, not flushed
        os.set_blocking(other[1], False)
        assert os.read(other[1], 4096) == frame(1, 50)
        warns = [m for lv, m in col.logs if lv == 'warn']
        assert len(warns) == 1 and warns[0].startswith(f'serial port {path} now leads to another '
                                                       'pseudo-terminal'), col.logs
    finally:
        link.stop()
        if other:
            for fd in other:
                os.close(fd)


def test_a_pty_link_is_followed_when_re_made_not_when_stale(tmp_path):
    """Through a symlink: a link its program re-makes for its new pty (socat's link=, the
    Shimmer3 units' ports) is followed even to the same number; a link left pointing at a
    closed pty's number is not."""
    col = Collector(DriverCore(DriverSettings.for_sensors({1: 'upper_arm'}, rate_hz=20.0), WIMU))
    link_path = tmp_path / 'ttyLINK'
    master, slave, path = _direct_pty()
    link_path.symlink_to(path)
    link = SerialLink(str(link_path), col.on_bytes, col.log, **FAST)
    link.start()
    fds = []
    try:
        assert link.wait_connected(10)
        os.close(master)
        os.close(slave)
        assert wait_for(lambda: not link.connected)
        fds = list(pty_with_number(path))     # the stale link leads to another pty now
        before = link.failures
        assert wait_for(lambda: link.failures >= before + 3)
        assert link.connects == 1 and _pending(fds[0]) == b''
        tmp = tmp_path / 'ttyLINK.tmp'          # its program re-makes the link: followed
        tmp.symlink_to(path)
        os.replace(tmp, link_path)
        assert wait_for(lambda: link.connects == 2)
        os.write(fds[0], frame(1, 7))
        assert wait_for(lambda: col.numbers() == [7])
    finally:
        link.stop()
        for fd in fds:
            os.close(fd)


class TinySfServer:
    """An independent SerialForwarder for the client test: one scripted session per accept."""

    def __init__(self, sessions: list[bytes], greeting: bytes = SF_HANDSHAKE):
        self.sock = socket.create_server(('127.0.0.1', 0))
        self.port = self.sock.getsockname()[1]
        self.sessions = list(sessions)
        self.greeting = greeting
        self.received: list[bytes] = []
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        for data in self.sessions:
            conn, _ = self.sock.accept()
            with conn:
                conn.sendall(self.greeting)
                self.received.append(conn.recv(2))
                conn.sendall(data)
                conn.shutdown(socket.SHUT_WR)
                conn.recv(16)    # until the client closes its side
        self.sock.close()


def test_sf_client_handshake_golden_and_reconnect():
    golden = bytes.fromhex('0c00ffff0007047d0a7e7d0045')
    pkt = WIMU.encode(1, 0x80, 9, -50, [2048, 2048, 2149], [0, 0, 0])
    second = sf_encode(encode_am(pkt))
    server = TinySfServer([golden, second[:5], second + second])
    got = []
    logs = []
    link = SfLink('127.0.0.1', lambda p, t: got.append(p), lambda lv, m: logs.append((lv, m)),
                  port=server.port, **FAST)
    link.start()
    try:
        assert wait_for(lambda: len(got) == 3)
        assert got[0] == golden[1:]
        # a packet cut by a closed connection is dropped, not glued to the next session
        assert got[1:] == [encode_am(pkt), encode_am(pkt)]
        assert server.received == [b'U ', b'U ', b'U ']
        assert link.reconnects == 2 and link.delivers_packets
        # three connections that closed at once: one line when it went down, one when it was
        # seen to flap; the rest at debug level; the cut packet counted
        assert wait_for(lambda: link.short_lived == 3)
        closed = [lv for lv, m in list(logs) if 'closed by the SerialForwarder' in m]
        assert closed == ['error', 'warn', 'debug'], logs
        assert link.truncated == 1 and link.counts() == {'truncated_frame': 1}
    finally:
        link.stop()


def test_sf_client_rejects_bad_handshake_and_keeps_trying():
    server = TinySfServer([b'', b''], greeting=b'HT')
    logs = []
    link = SfLink('127.0.0.1', lambda p, t: None, lambda lv, m: logs.append((lv, m)),
                  port=server.port, **FAST)
    link.start()
    try:
        assert wait_for(lambda: link.failures >= 2)
        assert link.connects == 0
        assert "expected 55 xx, got '48 54'" in [m for lv, m in logs if lv == 'error'][0]
    finally:
        link.stop()


def test_driver_core_through_sf_link():
    packets = b''.join(sf_encode(encode_am(WIMU.encode(2, 0x80, n, -50, [2048] * 3, [0] * 3)))
                       for n in range(65534, 65536)) + sf_encode(
        encode_am(WIMU.encode(2, 0x80, 1, -50, [2048] * 3, [0] * 3)))
    server = TinySfServer([packets])
    col = Collector(DriverCore(DriverSettings.for_sensors({2: 'forearm'}, rate_hz=20.0), WIMU))
    link = SfLink('127.0.0.1', col.on_packet, col.log, port=server.port, **FAST)
    link.start()
    try:
        assert wait_for(lambda: len(col.numbers(2)) == 3)
        assert col.numbers(2) == [65534, 65535, 1]
        assert col.core.health[2].lost == 1
    finally:
        link.stop()


def test_sf_link_gives_one_read_together_stamped_as_one():
    """The driver's SerialForwarder source (links.registry) hands the packets of one socket
    read over together (on_packets -> DriverCore.feed_packets): a burst held up by a stall is
    stamped a period apart ending at the read, as from a serial port, not 1 us apart."""
    from wimu_ros.links.registry import SOURCES

    packets = b''.join(sf_encode(encode_am(WIMU.encode(2, 0x80, n, -50, [2048] * 3, [0] * 3)))
                       for n in range(1, 9))
    server = TinySfServer([packets])
    col = Collector(DriverCore(DriverSettings.for_sensors({2: 'forearm'}, rate_hz=20.0), WIMU))
    col.cfg = {'sf_host': '127.0.0.1', 'sf_port': server.port}
    col._log = col.log
    link = SOURCES['sf'].make_link(col)
    link.start()
    try:
        assert wait_for(lambda: len(col.numbers(2)) == 8)
        assert col.numbers(2) == list(range(1, 9)) and sum(n for n, _ in col.reads) == 8
        k = 0
        for n, rx in col.reads:   # (one read in practice: 8 packets in one send on loopback)
            stamps = [r.stamp for r in col.readings[k:k + n]]
            k += n
            assert stamps[-1] == rx and np.allclose(np.diff(stamps), 0.05, atol=1e-9), stamps
        assert max(n for n, _ in col.reads) > 1, col.reads
    finally:
        link.stop()


def test_sim_source_paces_from_its_first_sample_not_from_before_it_was_computed():
    """source: sim: the first simulated session takes a while to compute (0.3-2 s on a busy
    machine); pacing from before it, its first samples came as one burst stamped 0.1 ms apart
    (a 100 Hz recording measured 112-151 Hz from its first second)."""
    from wimu_ros.links.sim_link import SimLink

    got = []
    link = SimLink(lambda data, rx: got.append(rx), lambda level, msg: None, rate_hz=20.0)
    sessions = link.sessions

    def slow_first():
        time.sleep(1.0)            # the first session's computation, made long
        yield from sessions
    link.sessions = slow_first()
    link.start()
    try:
        assert wait_for(lambda: len(got) >= 20, 30)
    finally:
        link.stop()
    first = np.array(got[:10])      # both sensors' frames: 5 ticks, 0.2 s at 20 Hz
    assert first[-1] - first[0] > 0.15, np.diff(first)
