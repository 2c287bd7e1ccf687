"""Plain data records passed between the core steps (no rclpy)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import math

import numpy as np

# REP 145 covariances (row-major 3 x 3), the same in the nodes, `wimu process` and bags
COV_NOT_PROVIDED = np.array([-1.0] + [0.0] * 8)
"""covariance[0] = -1: the message does not carry this quantity."""
COV_ZERO = np.zeros(9)
"""Provided, uncertainty not known."""
ORIENTATION_VARIANCE = math.radians(2.0) ** 2
"""rad^2 reported on each axis of a valid orientation: the ecompass and fused methods
are within a few degrees on slow motion (README accuracy tables)."""
COV_ORIENTATION = np.diag([ORIENTATION_VARIANCE] * 3).ravel()

PACKET_MOD = 65536
"""Packet numbers are 16 bit: they wrap at this (health, driver, soak check, encoders)."""


def normalize_prefix(prefix: str) -> str:
    """A sensor's topic prefix (REP 145 ``P/imu/data_raw``) as one absolute name, the one rule of
    ``--prefix``, ``--constraint`` and the orientation node's ``constraints``: trailing '/' dropped,
    '/' and '' the root namespace (''), and a name without the leading '/' relative, resolved as
    ROS resolves it in the root namespace (``ros2 topic echo lab/a/imu/data_raw`` is
    ``/lab/a/imu/data_raw``): 'lab/a/' -> '/lab/a'. (A bag has no namespace; a node resolves a
    relative name in its own, ``nodes.orientation.resolved_prefix``.)"""
    p = prefix.strip().rstrip('/')
    if p and not p.startswith('/'):
        p = '/' + p
    return p


class PacketError(ValueError):
    """A packet that cannot be used (``reason``: a short key counted in the diagnostics);
    the framing's and the layouts' errors are PacketErrors (``core.protocols``)."""

    reason: str = 'bad_packet'


def stamp_to_ns(stamp: float) -> int:
    """A float stamp in seconds as the header carries it: whole seconds plus rounded
    nanoseconds, in integer nanoseconds (driver node, bags, core.pipeline)."""
    sec = math.floor(stamp)
    return sec * 1_000_000_000 + int(round((stamp - sec) * 1e9))


def stamp_sec_nsec(stamp: float) -> tuple[int, int]:
    """(sec, nanosec) of a header stamp from a float stamp in seconds (``stamp_to_ns``)."""
    return divmod(stamp_to_ns(stamp), 1_000_000_000)


def ns_to_stamp(stamp_ns):
    """Integer nanoseconds (an int or an int64 array) as float seconds: whole seconds plus
    nanoseconds * 1e-9, the same float in the live nodes and offline (the mounting capture's
    time in the joint_angles node, ``wimu process`` and core.pipeline)."""
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    return sec + nsec * 1e-9


def seconds_to_ns(seconds: float) -> int:
    """A duration in s (``max_skew``, ``trunk_timeout``) as integer nanoseconds (rounded)."""
    return int(round(float(seconds) * 1e9))


@dataclass
class AmPacket:
    """A TinyOS Active Message as it leaves the deframer (or a SerialForwarder).

    ``payload`` is the AM payload only; ``length`` is the header's length byte
    as received (a decoder checks it against ``len(payload)``).
    """

    dest: int
    src: int
    length: int
    group: int
    am_type: int
    payload: bytes
    dispatch: int = 0x00


@dataclass
class RawSample:
    """One sensor sample in ADC counts, decoded from a packet by a layout.

    ``accel``/``mag``/``gyro`` are float arrays of shape (3,) in counts in the
    sensor chip's own axes, or None when the layout has no such field.
    ``sample_index`` counts samples within a multi-sample packet (0 for the
    default WIMU packet); ``samples_per_packet`` says how many the packet held.
    """

    node_id: int
    packet_number: int
    rssi: Optional[int]
    accel: Optional[np.ndarray]
    mag: Optional[np.ndarray]
    gyro: Optional[np.ndarray]
    am_type: int = 0x80
    sample_index: int = 0
    samples_per_packet: int = 1
    extra: dict = field(default_factory=dict)
