"""The QoS profiles of the wimu_ros topics, defined once for every node."""
from __future__ import annotations

from rclpy.qos import QoSProfile, ReliabilityPolicy

QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
"""Samples, orientations and joint states (driver, orientation and joint_angles nodes): a deep
reliable queue, so a busy machine may stall a node for a moment and nothing is lost."""

REFERENCE_QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
"""The simulator node's reference joint states: as deep as QOS, so a subscriber seconds behind
(a test or an evaluator on a loaded machine: 40-80 a wall second) loses none of the truth."""

DIAGNOSTICS_QOS = 10
"""/diagnostics (driver and orientation nodes): a status a second, only the newest matter."""

SHUTDOWN_ACK_WAIT = 10.0
"""s, in all: at shutdown a node (``params.run_nodes``) and ``wimu play`` wait up to this long
for their reliable subscribers to acknowledge every message published, so that a subscriber a
couple of seconds behind (a loaded machine) still gets the tail; a writer that goes at once
loses what that subscriber has not acknowledged yet. 10 s, not 5: a subscriber stalled
(SIGSTOP) during a burst of 4 x 200 samples and resumed at the driver's stop still missed
whole topics after 5 s in 3 of about 8 runs (Fast DDS asks again at its heartbeats, every
3 s), in none of 8 at 10 s (test_shutdown_acks, idle and beside a CPU hog). Only a subscriber that is stuck or killed
makes a node wait that long; one that closes is unmatched at once."""


def wait_for_acks(publishers, timeout: float = SHUTDOWN_ACK_WAIT) -> list[str]:
    """Wait until the reliable subscribers of ``publishers`` have acknowledged every message
    (rclpy ``Publisher.wait_for_all_acked``), at most ``timeout`` s in all; returns the topics
    still not acknowledged by then (best-effort ones never wait)."""
    import time

    from rclpy.duration import Duration

    deadline = time.monotonic() + timeout
    late = []
    for pub in publishers:
        left = max(0.0, deadline - time.monotonic())
        if not pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))):
            late.append(pub.topic_name)
    return late


def not_acked_line(late: list[str], timeout: float = SHUTDOWN_ACK_WAIT) -> str:
    """The shutdown warning for ``wait_for_acks``' late topics."""
    return (f'shutdown: {len(late)} topic(s) not acknowledged by every reliable subscriber in '
            f'{timeout:g} s, a subscriber behind may lose their last messages: ' + ', '.join(late))


RELEASE_RATE = 400.0
"""samples/s per topic: a backlog of samples (the orientation node's constraint start hold,
``constraint_hold``: 2 x 2200 samples at once for a 22 s hold at 100 Hz) goes out at most this
fast (``Pacer``), new samples queued behind it, so a subscriber's QoS depth (1000, ``QOS``) holds
2.5 s of it: one that stalls for a moment loses nothing. Published at once, beside a CPU hog,
about 1000 of the 3000 held samples of a topic were overwritten before its subscriber took them."""

RELEASE_BURST = 0.05
"""s of ``RELEASE_RATE`` a ``Pacer`` gives at once after a pause (its bucket's size)."""


class Pacer:
    """A token bucket: ``take(now, want)`` gives how many of ``want`` samples may go out at
    time ``now`` (s, monotonic) at ``rate`` samples/s, at most ``rate * RELEASE_BURST`` at once."""

    def __init__(self, rate: float) -> None:
        self.rate = float(rate)
        self.size = max(1.0, self.rate * RELEASE_BURST)
        self.tokens = self.size
        self.last: float | None = None

    def take(self, now: float, want: int) -> int:
        if self.last is not None:
            self.tokens = min(self.size, self.tokens + max(0.0, now - self.last) * self.rate)
        self.last = now
        n = min(int(want), int(self.tokens))
        self.tokens -= n
        return n
