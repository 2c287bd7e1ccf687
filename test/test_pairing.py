"""IMU/magnetometer pairing and the dt rule (core/pairing.py)."""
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
