"""The packet-number step rule (core.packet_numbers) and its three users."""
from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wimu_ros.core import packet_numbers as pn
from wimu_ros.core.driver_core import UNKNOWN_CONFIRM, DriverCore, _PacketClock
from wimu_ros.core.settings import DriverSettings
from wimu_ros.core.framing import frame_am
from wimu_ros.core.health import SensorHealth
from wimu_ros.core.layout import PacketDecoder
from wimu_ros.core.soak_check import WrittenFrames
from wimu_ros.core.types import PACKET_MOD

numbers = st.integers(0, PACKET_MOD - 1)


def test_examples_at_the_wrap():
    assert pn.packet_step(None, 7) == (pn.FIRST, 1)
    assert pn.packet_step(65535, 0) == (pn.NEXT, 1)
    assert pn.packet_step(65534, 2) == (pn.LOST, 4) and pn.packet_step(65534, 2).lost == 3
    assert pn.packet_step(5, 5) == (pn.DUPLICATE, 0) and pn.packet_step(5, 5).lost == 0
    assert pn.packet_step(10, 3).kind == pn.RESTART and pn.packet_step(10, 3).lost == 0
    assert pn.packet_step(0, 32767).kind == pn.LOST          # the last forward distance
    assert pn.packet_step(0, 32768).kind == pn.RESTART       # half way round: backwards
    assert pn.packet_step(3, 0).kind == pn.RESTART           # reboot: counts from 0 again


@given(numbers, st.integers(0, PACKET_MOD - 1))
def test_step_is_the_forward_distance(last, k):
    """Any last number and forward distance k (across the wrap): one kind, lost = k - 1 ahead."""
    step = pn.packet_step(last, (last + k) % PACKET_MOD)
    assert step.diff == k
    assert (last + step.diff) % PACKET_MOD == (last + k) % PACKET_MOD
    expected = (pn.DUPLICATE if k == 0 else pn.NEXT if k == 1 else
                pn.LOST if k < PACKET_MOD // 2 else pn.RESTART)
    assert step.kind == expected
    assert step.lost == (k - 1 if expected in (pn.NEXT, pn.LOST) else 0)
    assert step.newer == (expected in (pn.NEXT, pn.LOST))
    # the same step seen from unwrapped numbers (any multiple of PACKET_MOD added)
    assert pn.packet_step(last + 3 * PACKET_MOD, last + k) == step


steps = st.lists(st.one_of(st.integers(0, 40), st.integers(PACKET_MOD // 2, PACKET_MOD - 1)),
                 min_size=1, max_size=60)


@settings(max_examples=200, deadline=None)
@given(numbers, steps)
def test_health_counts_follow_the_rule(start, ks):
    """SensorHealth's lost / duplicates / restarts are the sums of the rule's judgements."""
    seq = [start]
    for k in ks:
        seq.append((seq[-1] + k) % PACKET_MOD)
    h = SensorHealth('s', 1, 20.0)
    lost = 0
    for t, (last, number) in enumerate(zip([None] + seq[:-1], seq)):
        step = pn.packet_step(last, number)
        assert h.packet(number, -60, float(t)) == step.lost
        lost += step.lost
    kinds = [pn.packet_step(a, b).kind for a, b in zip(seq, seq[1:])]
    assert (h.lost, h.duplicates, h.restarts) == (lost, kinds.count(pn.DUPLICATE), kinds.count(pn.RESTART))


@settings(max_examples=200, deadline=None)
@given(numbers, st.lists(st.integers(1, 40), max_size=60))
def test_soak_bookkeeping_counts_what_health_counts(start, ks):
    """What the soak check expects the driver to count is what SensorHealth counts."""
    seq = [start]
    for k in ks:
        seq.append((seq[-1] + k) % PACKET_MOD)
    written, h = WrittenFrames(), SensorHealth('s', 4, 20.0)
    for t, number in enumerate(seq):
        written.add_good(4, number)
        h.packet(number, None, float(t))
    assert written.lost[4] == h.lost == sum(k - 1 for k in ks)
    assert written.good[4] == h.packets


@pytest.mark.parametrize('k', [0, PACKET_MOD // 2, PACKET_MOD - 1])
def test_soak_bookkeeping_refuses_what_is_not_newer(k):
    written = WrittenFrames()
    written.add_good(1, 65530)
    with pytest.raises(ValueError, match='is not newer'):
        written.add_good(1, (65530 + k) % PACKET_MOD)


@settings(max_examples=200, deadline=None)
@given(numbers, steps)
def test_packet_clock_reanchors_on_every_step_but_next(start, ks):
    """The driver's packet clock keeps its anchor exactly on NEXT steps (no drift here)."""
    clock = _PacketClock(10.0, max_skew=1e9)
    number, rx = start, 100.0
    clock.first_stamp(number, 1, rx)
    for k in ks:
        before = clock.anchors
        step = pn.packet_step(number, (number + k) % PACKET_MOD)
        number = (number + k) % PACKET_MOD
        rx += 0.1
        clock.first_stamp(number, 1, rx)
        assert clock.anchors == before + (step.kind != pn.NEXT)


WIMU = PacketDecoder.from_config()


def _unknown_confirmed(numbers_sent):
    core = DriverCore(DriverSettings.for_sensors({1: 'upper_arm'}, rate_hz=20.0), WIMU)
    data = b''.join(frame_am(WIMU.encode(9, 0x80, n, -60, [2048] * 3, [0] * 3)) for n in numbers_sent)
    return {r.sensor for r in core.feed(data, 5.0)}


def test_unknown_node_needs_small_forward_steps():
    """An unknown node id is published once it has sent UNKNOWN_CONFIRM packets, each a step of
    1 .. UNKNOWN_MAX_STEP after the one before (wrapping); a duplicate or a jump starts over."""
    ok = [(65533 + i * 2) % PACKET_MOD for i in range(UNKNOWN_CONFIRM)]  # across the wrap
    assert _unknown_confirmed(ok) == {'sensor_9'}
    edge = [i * 8 for i in range(UNKNOWN_CONFIRM)]
    assert _unknown_confirmed(edge) == {'sensor_9'}
    too_far = [i * 9 for i in range(UNKNOWN_CONFIRM)]
    assert _unknown_confirmed(too_far) == set()
    with_duplicate = [1, 2, 2, 3, 4]
    assert _unknown_confirmed(with_duplicate) == set()


@given(st.one_of(st.none(), numbers), st.lists(numbers, max_size=12), st.lists(st.integers(0, 3), max_size=12))
def test_next_steps_is_packet_step_next_in_bulk(last, jumps, small):
    """The bulk NEXT test (SensorHealth.packet_batch's; its counts against ``packet``'s:
    test_driver_core_bulk) by the same rule: runs of next numbers, small gaps, duplicates and
    wild jumps across the wrap."""
    seq, x = [], 0 if last is None else last
    for k, j in enumerate(jumps):
        x = (x + (small[k] if k < len(small) else 1)) % PACKET_MOD if j % 3 else j
        seq.append(x)
    want = [pn.packet_step(last if k == 0 else seq[k - 1], v).kind == pn.NEXT for k, v in enumerate(seq)]
    assert pn.next_steps(last, seq).tolist() == want
