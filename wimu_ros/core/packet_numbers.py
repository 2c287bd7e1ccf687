"""The one rule for a step between two packet numbers of a sensor (no rclpy).

Packet numbers are 16 bit and wrap at ``PACKET_MOD``. The step from the last
number to the next one is its forward distance ``diff = (number - last) mod
PACKET_MOD``:

* ``diff == 1``: ``NEXT``, nothing lost;
* ``1 < diff < PACKET_MOD / 2``: ``LOST``, ``diff - 1`` packets lost in between;
* ``diff == 0``: ``DUPLICATE``, the same packet again;
* ``diff >= PACKET_MOD / 2``: ``RESTART``, a backwards jump (the sensor rebooted
  and counts from 0 again, or packets arrived out of order);
* no last number: ``FIRST``.

``core.health`` (lost, duplicates, restarts), ``DriverCore`` (the packet clock
re-anchors on anything but ``NEXT``; an unknown node id must send steps of 1 ..
``UNKNOWN_MAX_STEP``) and ``core.soak_check`` (what the driver should count)
all judge packet numbers by ``packet_step``.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .types import PACKET_MOD

FIRST, NEXT, LOST, DUPLICATE, RESTART = 'first', 'next', 'lost', 'duplicate', 'restart'
KINDS = (FIRST, NEXT, LOST, DUPLICATE, RESTART)
HALF = PACKET_MOD // 2
"""Forward distances from here on are backwards jumps (restart or reorder)."""


class PacketStep(NamedTuple):
    """How packet number ``number`` follows the one before."""

    kind: str
    diff: int
    """Forward distance (number - last) mod PACKET_MOD; 1 for the first packet."""

    @property
    def lost(self) -> int:
        """Packets lost just before this one (``diff - 1`` for NEXT and LOST, else 0)."""
        return self.diff - 1 if self.kind in (NEXT, LOST) else 0

    @property
    def newer(self) -> bool:
        """The number is after the last one (NEXT or LOST) or the first one."""
        return self.kind in (FIRST, NEXT, LOST)


def forward_distance(last, number):
    """(number - last) mod PACKET_MOD, of ints or of integer arrays alike (int64: no wrap of
    the subtraction itself)."""
    return (number - last) % PACKET_MOD


NEXT_DISTANCE = 1
"""The forward distance of ``NEXT``: nothing lost, nothing repeated."""


def packet_step(last: int | None, number: int) -> PacketStep:
    """The step from packet number ``last`` (None: none yet) to ``number`` (module docstring)."""
    if last is None:
        return PacketStep(FIRST, 1)
    diff = forward_distance(int(last), int(number))
    if diff == NEXT_DISTANCE:
        return PacketStep(NEXT, 1)
    if diff == 0:
        return PacketStep(DUPLICATE, 0)
    if diff < HALF:
        return PacketStep(LOST, diff)
    return PacketStep(RESTART, diff)



def next_steps(last: int | None, numbers: np.ndarray) -> np.ndarray:
    """``packet_step(before, number).kind == NEXT`` of each of ``numbers`` after the one
    before it (the first after ``last``; None: the first is FIRST, not NEXT), in bulk:
    ``SensorHealth.packet_batch`` takes the runs of them at once, every other step by
    ``packet_step``."""
    nums = np.asarray(numbers, dtype=np.int64)
    out = np.empty(len(nums), dtype=bool)
    if len(nums):
        out[1:] = forward_distance(nums[:-1], nums[1:]) == NEXT_DISTANCE
        out[0] = last is not None and forward_distance(int(last), int(nums[0])) == NEXT_DISTANCE
    return out
