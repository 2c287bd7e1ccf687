"""Publishing a bag with its original timing.

Messages go out as the CDR bytes stored in the bag (``publish(bytes)``), at
bag time scaled by ``rate``. With ``clock`` the bag time is also published on
/clock (rosgraph_msgs/Clock) before every message and at ``clock_hz`` while
waiting, for nodes running with use_sim_time.
"""
from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import QosDurability
from rosgraph_msgs.msg import Clock

from wimu_ros.bag.reader import BagReader
from wimu_ros.bag.recorder import QUEUE_DEPTH, message_class
from wimu_ros.nodes.qos import SHUTDOWN_ACK_WAIT, not_acked_line, wait_for_acks

CLOCK_TOPIC = '/clock'


def publisher_qos(offered: Sequence[Any]) -> QoSProfile:
    """Reliable, deep queue; transient local when the recording says it was latched."""
    latched = any(getattr(q, 'durability', None) == QosDurability.TRANSIENT_LOCAL
                  for q in offered)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=QUEUE_DEPTH,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched
                      else DurabilityPolicy.VOLATILE)


class Player:
    """Publishes the selected topics of an open bag on ``node``."""

    def __init__(self, node: Node, reader: BagReader, patterns: Sequence[str] | None = None,
                 rate: float = 1.0, start_offset: float = 0.0, clock: bool = False,
                 clock_hz: float = 100.0, log: Callable[[str], None] | None = None) -> None:
        if rate <= 0:
            raise ValueError(f'rate {rate}: must be > 0')
        if start_offset < 0:
            raise ValueError(f'start offset {start_offset}: must be >= 0')
        self.reader = reader
        self.rate = rate
        self.start = reader.start_time + int(round(start_offset * 1e9))
        if reader.message_count and self.start > reader.end_time:
            raise ValueError(f'{reader.path}: start offset {start_offset} s is beyond the end of the '
                             f'bag ({(reader.end_time - reader.start_time) / 1e9:.3f} s long)')
        self.clock_period = 1.0 / clock_hz
        self.counts: dict[str, int] = {}
        self._log = log or (lambda text: None)
        self._pubs: dict[str, Any] = {}
        for topic in reader.select(patterns):
            info = reader.topics[topic]
            cls = message_class(info.msgtype)
            if cls is None:
                self._log(f'not playing {topic}: message type {info.msgtype} is not installed')
                continue
            self._pubs[topic] = node.create_publisher(cls, topic, publisher_qos(info.offered_qos))
            self.counts[topic] = 0
        self._clock = node.create_publisher(Clock, CLOCK_TOPIC, 10) if clock else None

    @property
    def topics(self) -> list[str]:
        return sorted(self._pubs)

    def short_of_subscribers(self, least: int = 1) -> dict[str, int]:
        """Topics with fewer than ``least`` matched subscriptions (yet): topic -> how many."""
        counts = {t: p.get_subscription_count() for t, p in sorted(self._pubs.items())}
        return {t: n for t, n in counts.items() if n < least}

    def wait_for_subscribers(self, timeout: float, stop: threading.Event, least: int = 1) -> bool:
        """Wait until every publisher has at least ``least`` matched subscriptions (or
        timeout); True if all have."""
        end = time.monotonic() + timeout
        while not stop.is_set():
            if not self.short_of_subscribers(least):
                return True
            if time.monotonic() >= end:
                return False
            stop.wait(0.05)
        return False

    def _publish_clock(self, bag_ns: int) -> None:
        if self._clock is not None:
            msg = Clock()
            msg.clock.sec, msg.clock.nanosec = divmod(int(bag_ns), 1_000_000_000)
            self._clock.publish(msg)

    def _wait_until(self, wall0: float, bag_ns: int, stop: threading.Event) -> None:
        target = wall0 + (bag_ns - self.start) / 1e9 / self.rate
        while not stop.is_set():
            now = time.monotonic()
            if now >= target:
                return
            if self._clock is None:
                stop.wait(target - now)
            else:
                stop.wait(min(target - now, self.clock_period))
                elapsed = time.monotonic() - wall0
                self._publish_clock(self.start + int(min(elapsed, target - wall0)
                                                     * self.rate * 1e9))

    def play_once(self, stop: threading.Event) -> int:
        """One pass over the bag in real time (scaled by rate); returns messages sent."""
        sent = 0
        wall0 = None
        for topic, msgtype, t, data in self.reader.raw_messages(self._pubs, start=self.start):
            if self.reader.decode(topic, msgtype, t, data) is None:
                continue  # undecodable: a subscriber could not take it either (warned, counted)
            if wall0 is None:  # the clock starts at the first message that goes out
                wall0 = time.monotonic() - (t - self.start) / 1e9 / self.rate
            self._wait_until(wall0, t, stop)
            if stop.is_set():
                break
            self._publish_clock(t)
            self._pubs[topic].publish(bytes(data))
            self.counts[topic] += 1
            sent += 1
        return sent

    def flush(self, timeout: float = SHUTDOWN_ACK_WAIT) -> list[str]:
        """Wait until reliable subscribers acknowledged everything sent, ``timeout`` s at
        most in all (``nodes.qos.wait_for_acks``); returns the topics not acknowledged."""
        return wait_for_acks(self._pubs.values(), timeout)


def play(path: str | Path, patterns: Sequence[str] | None = None, rate: float = 1.0,
         loop: bool = False, start_offset: float = 0.0, clock: bool = False,
         wait_for_subscribers: float = 0.0, delay: float = 0.0,
         stop: threading.Event | None = None,
         log: Callable[[str], None] | None = None, min_subscribers: int = 1,
         warn: Callable[[str], None] | None = None) -> dict[str, int]:
    """Play a bag (repeatedly with ``loop``) until it ends or ``stop`` is set.

    ``wait_for_subscribers``: wait up to that many seconds for every topic to have
    ``min_subscribers`` matched subscriptions before starting (at the timeout ``warn``
    names the topics short of them, with their counts, and the play starts anyway);
    ``delay``: then wait that many seconds more. Returns messages published per topic.
    """
    stop = stop or threading.Event()
    warn = warn or log or (lambda text: None)
    context = rclpy.Context()
    rclpy.init(context=context, signal_handler_options=rclpy.SignalHandlerOptions.NO)
    try:
        node = Node('wimu_play', context=context)
        with BagReader(path, warn=log) as reader:
            player = Player(node, reader, patterns, rate, start_offset, clock, log=log)
            if not player.topics:
                raise ValueError(f'{path}: no playable topic matches {list(patterns or [])}')
            if wait_for_subscribers > 0 and not player.wait_for_subscribers(
                    wait_for_subscribers, stop, min_subscribers):
                short = player.short_of_subscribers(min_subscribers)
                if short:
                    warn(
                        f'wimu play: {len(short)} topic(s) short of {min_subscribers} subscriber(s) after '
                        f'{wait_for_subscribers:g} s, starting anyway: '
                        + ', '.join(f'{t} ({n} of {min_subscribers})' for t, n in short.items()))
            if delay > 0:
                stop.wait(delay)
            while not stop.is_set():
                sent = player.play_once(stop)
                if not loop or sent == 0:
                    break
            late = player.flush()
            if late:
                warn('wimu play: ' + not_acked_line(late))
            counts = dict(player.counts)
            skipped = reader.skipped_summary()
            if skipped and log:
                log(skipped)
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
    return counts
