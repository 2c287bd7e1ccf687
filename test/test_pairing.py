"""IMU/magnetometer pairing and the dt rule (core/pairing.py)."""
import pytest

from wimu_ros.core.pairing import DtRule, Pairer


def stamps(pairs):
    return [(p.stamp, p.imu, p.mag) for p in pairs]


def test_pairs_by_exact_stamp_in_either_order():
    pr = Pairer()
    out = []
    out += pr.add_mag(1, 'm1')
    out += pr.add_imu(1, 'i1')
    out += pr.add_imu(2, 'i2')      # mag for 2 comes later
    out += pr.add_mag(2, 'm2')
    out += pr.add_mag(3, 'm3')      # mag first again
    out += pr.add_imu(3, 'i3')
    assert stamps(out) == [(1, 'i1', 'm1'), (2, 'i2', 'm2'), (3, 'i3', 'm3')]
    assert pr.unmatched == 0


def test_lost_mag_sample_uses_the_newest_earlier_one():
    pr = Pairer()
    out = pr.add_mag(1, 'm1') + pr.add_imu(1, 'i1')
    out += pr.add_imu(2, 'i2')      # its mag is lost
    out += pr.add_imu(3, 'i3')
    out += pr.add_mag(3, 'm3')      # newer mag shows 2's was lost
    assert stamps(out) == [(1, 'i1', 'm1'), (2, 'i2', 'm1'), (3, 'i3', 'm3')]
    assert pr.unmatched == 1


def test_first_imu_sample_waits_for_its_mag():
    # DDS may deliver the first data_raw before the first mag of the same stamp
    pr = Pairer()
    out = pr.add_imu(1, 'i1') + pr.add_mag(1, 'm1') + pr.add_imu(2, 'i2') + pr.add_mag(2, 'm2')
    assert stamps(out) == [(1, 'i1', 'm1'), (2, 'i2', 'm2')]


def test_imu_without_magnetometer_passes_through_after_max_wait():
    pr = Pairer(max_wait=2)
    out = pr.add_imu(1, 'a') + pr.add_imu(2, 'b')
    assert out == []                      # still waiting for a first mag sample
    out = pr.add_imu(3, 'c')              # third: no magnetometer on this IMU
    assert stamps(out) == [(1, 'a', None), (2, 'b', None), (3, 'c', None)]
    assert stamps(pr.add_imu(4, 'd')) == [(4, 'd', None)]


def test_waiting_is_bounded():
    pr = Pairer(max_wait=2)
    out = pr.add_mag(0, 'm0')
    for s in range(1, 6):
        out += pr.add_imu(s, f'i{s}')
    # at most two wait; the others went out with the last mag seen
    assert [p.stamp for p in out] == [1, 2, 3]
    assert all(p.mag == 'm0' for p in out)


def test_dt_rule():
    dt = DtRule(20.0)
    assert dt(10.0) == 0.05          # first sample: nominal
    assert abs(dt(10.04) - 0.04) < 1e-12
    assert dt(10.04) == 0.0          # no advance: the sample before counted the time
    assert dt(10.03) == 0.0          # back: nothing, and the clock stays at 10.04
    assert abs(dt(10.2) - 0.16) < 1e-12
    assert dt(1.0) == 0.05           # far back (a replay, the clock set back): starts again
    assert abs(dt(1.05) - 0.05) < 1e-12


# --- bulk twins: add_batch and DtRule.batch give what the per-event calls give ----------

import numpy as np  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

IMU_ROW = np.dtype([('id', '<i8')])
MAG_ROW = np.dtype([('id', '<i8')])


def _one_by_one(pr, events):
    out = []
    for k, (is_mag, s) in enumerate(events):
        row = np.array([(k,)], MAG_ROW if is_mag else IMU_ROW)[0]
        out += pr.add_mag(s, row) if is_mag else pr.add_imu(s, row)
    return [(p.stamp, int(p.imu['id']), None if p.mag is None else int(p.mag['id'])) for p in out]


def _in_bulk(pr, events, cuts):
    out = []
    bounds = sorted({0, len(events), *[c % (len(events) + 1) for c in cuts]})
    for a, b in zip(bounds[:-1], bounds[1:]):
        part = events[a:b]
        is_mag = np.array([m for m, _ in part], dtype=bool)
        stamps = np.array([s for _, s in part], dtype=np.int64)
        ids = np.arange(a, b)
        imus = np.array([(i,) for i in ids[~is_mag]], IMU_ROW).reshape(-1)
        mags = np.array([(i,) for i in ids[is_mag]], MAG_ROW).reshape(-1)
        s, i, m, has = pr.add_batch(is_mag, stamps, imus, mags)
        out += [(int(a_), int(b_['id']), int(c_['id']) if h else None)
                for a_, b_, c_, h in zip(s, i, m, has)]
    return out


def _regular(n, imu_first, lost, glitches):
    """A regular stream (IMU and mag of each sample together) with lost and reordered messages."""
    ev = []
    for k in range(n):
        pair = [(False, 10 * k), (True, 10 * k)]
        if k in imu_first:
            pair.reverse()
        ev += [e for j, e in enumerate(pair) if (k, j) not in lost]
    for g in glitches:
        if len(ev) > 1:
            g %= len(ev) - 1
            ev[g], ev[g + 1] = ev[g + 1], ev[g]
    return ev


@settings(max_examples=300, deadline=None)
@given(n=st.integers(0, 40), imu_first=st.sets(st.integers(0, 40)),
       lost=st.sets(st.tuples(st.integers(0, 40), st.integers(0, 1)), max_size=4),
       glitches=st.lists(st.integers(0, 200), max_size=2),
       cuts=st.lists(st.integers(0, 200), max_size=5), max_wait=st.integers(0, 4))
def test_add_batch_equals_one_by_one(n, imu_first, lost, glitches, cuts, max_wait):
    ev = _regular(n, imu_first, lost, glitches)
    a, b = Pairer(max_wait=max_wait, mag_memory=3), Pairer(max_wait=max_wait, mag_memory=3)
    assert _in_bulk(a, ev, cuts) == _one_by_one(b, ev)
    # and the state left behind is the same: the next events pair alike
    tail = [(True, 10_000), (False, 10_000), (False, 10_010), (True, 10_020), (False, 10_020)]
    assert _in_bulk(a, tail, []) == _one_by_one(b, tail)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0.0, 5.0), max_size=30), st.lists(st.integers(0, 30), max_size=4))
def test_dt_batch_equals_one_by_one(values, cuts):
    stamps = np.cumsum(np.round(np.asarray(values, dtype=float), 2)) if values else np.zeros(0)
    if len(stamps) > 3:
        stamps[len(stamps) // 2] -= 0.3   # a step back
    a, b = DtRule(20.0), DtRule(20.0)
    got = []
    bounds = sorted({0, len(stamps), *[c % (len(stamps) + 1) for c in cuts]})
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        got += list(a.batch(stamps[lo:hi]))
    assert got == [b(float(s)) for s in stamps]


def test_add_batch_regular_stream_is_vectorised(monkeypatch):
    pr = Pairer()
    ev = _regular(50, imu_first={3, 7, 8}, lost=set(), glitches=[])
    monkeypatch.setattr(pr, 'add_imu', None)   # the event-by-event path would fail
    monkeypatch.setattr(pr, 'add_mag', None)
    got = _in_bulk(pr, ev, [17, 40, 41, 77])
    assert [s for s, _, _ in got] == [10 * k for k in range(50)]
    assert all(m is not None for _, _, m in got)


def test_receive_stamps_one_rule_for_packets_and_samples():
    """receive_stamps: packets of one sample each are stamped as one packet of as many
    samples (the rule has no branch of its own for one packet), room left for packets lost
    inside the read when it fits after the last stamp, none when it does not."""
    from wimu_ros.core.pairing import receive_stamps
    for last in (float('-inf'), 4.55, 4.95, 5.2, 3.0):
        for n in (1, 2, 5):
            assert receive_stamps([n], [3], 5.0, 10.0, last) == pytest.approx(
                receive_stamps([1] * n, [0] * n, 5.0, 10.0, last), abs=1e-12)
    # 2 samples, 2 packets of 1 lost, 1 sample: the gap's room, ending at the read
    assert receive_stamps([2, 1], [7, 2], 5.0, 10.0, float('-inf')) == pytest.approx([4.6, 4.7, 5.0])
    # the room would start before the last stamp (4.65): a period apart without it
    assert receive_stamps([2, 1], [0, 2], 5.0, 10.0, 4.65) == pytest.approx([4.8, 4.9, 5.0])
    # read too soon: each 1 us after the one before, the last at the read
    assert receive_stamps([1, 1, 1], [0, 0, 0], 5.0, 10.0, 4.95) == pytest.approx(
        [4.950001, 4.950002, 5.0], abs=1e-9)


@settings(max_examples=500, deadline=None)
@given(rx=st.floats(-10.0, 10.0), back=st.floats(-2.0, 2.0), lost=st.integers(0, 5),
       rate=st.sampled_from([10.0, 20.0, 100.0, 1000.0]))
def test_one_sample_is_stamped_by_receive_stamp(rx, back, lost, rate):
    """receive_stamps of one sample is receive_stamp's stamp, the shortcut the driver core
    takes for it (DriverCore._receive_stamps, feed_reads)."""
    from wimu_ros.core.pairing import receive_stamp, receive_stamps
    for last in (rx - back, float('-inf')):
        assert receive_stamps([1], [lost], rx, rate, last) == [receive_stamp(rx, last)]
