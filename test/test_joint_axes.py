"""core.joint_axes: hinge and elbow axes from arbitrary motion, signs, mountings, file."""
from __future__ import annotations

import math

import numpy as np
import pytest
import yaml
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from wimu_ros.core import arm, frames, twoseg
from wimu_ros.core import joint_axes as jx
from wimu_ros.core import mounting as mt

RATE = 100.0


def deg(a, b) -> float:
    """Angle (deg) between two unit vectors, signs included."""
    return math.degrees(math.acos(float(np.clip(np.dot(a, b), -1.0, 1.0))))


def estimate(d: twoseg.TwoSegmentData, quats: bool = False) -> jx.AxisEstimate:
    f = jx.estimate_hinge_axes if d.joint == 'hinge' else jx.estimate_elbow_axes
    q = (d.quat_a, d.quat_b) if quats else (None, None)
    return f(d.gyr_a, d.gyr_b, d.acc_a, d.acc_b, d.rate_hz, *q)


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_hinge_axes_within_2_deg_with_noise_bias_and_any_strap(seed):
    d = twoseg.make('hinge', 20.0, RATE, seed=seed, gyro_noise=0.01, gyro_bias=0.02, soft_tissue_deg=2.0)
    e = estimate(d)
    assert e.ok, e.message
    # convention: axis_b points as axis_a does, and the hinge angle is mostly positive (flexion)
    assert deg(e.axis_a, d.axis_a) < 2.0
    assert deg(e.axis_b, d.axis_b) < 2.0
    # long axes: towards / away from the hinge; the sensors sit 3-4 cm off the segment axis
    assert deg(e.long_axis_a, d.mount_a[:, 0]) < 35.0 and deg(e.long_axis_b, d.mount_b[:, 0]) < 35.0
    assert e.excitation > jx.MIN_EXCITATION and 0 < e.rms_residual < 0.4  # soft tissue: ~0.25 rad/s
    assert e.signs_observed
    assert np.linalg.norm(e.axis_a) == pytest.approx(1.0) and np.linalg.norm(e.axis_b) == pytest.approx(1.0)
    assert (e.t_start, e.t_end) == (0.0, pytest.approx(19.99))


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_elbow_axes_within_2_deg_and_signs_follow_the_anatomy(seed):
    d = twoseg.make('elbow', 20.0, RATE, seed=seed, gyro_noise=0.01, gyro_bias=0.02, soft_tissue_deg=1.0)
    e = estimate(d)  # orientations from VQF 6D inside, each with its own heading
    assert e.ok, e.message
    # flexion axis = the upper arm's y (flexion > 0), pronation axis = the forearm's x (distal)
    assert deg(e.axis_a, d.axis_a) < 2.0
    assert deg(e.axis_b, d.axis_b) < 2.0
    # the upper arm's long axis: towards the elbow, off by the sensor's 4 cm radial offset (18 deg)
    assert deg(e.long_axis_a, d.mount_a[:, 0]) < 25.0
    assert abs(np.dot(e.long_axis_a, e.axis_a)) < 1e-9
    assert e.excitation > jx.MIN_EXCITATION and e.signs_observed


def test_elbow_with_given_quaternions_and_a_heading_offset_between_them():
    d = twoseg.make('elbow', 20.0, RATE, seed=4, gyro_noise=0.0, gyro_bias=0.0, acc_noise=0.0)
    turn = Rotation.from_rotvec([0.0, 0.0, 0.7])
    qb = (turn * Rotation.from_quat(d.quat_b)).as_quat()
    e = jx.estimate_elbow_axes(d.gyr_a, d.gyr_b, d.acc_a, d.acc_b, RATE, d.quat_a, qb)
    assert e.ok and deg(e.axis_a, d.axis_a) < 0.05 and deg(e.axis_b, d.axis_b) < 0.05
    assert e.rms_residual < 1e-4
    assert e.heading_offset == pytest.approx(-0.7, abs=1e-3)


def test_too_little_motion_is_reported_with_the_time_span_and_finite_axes():
    still = twoseg.make('elbow', 20.0, RATE, seed=1, motion_scale=0.0)
    for f in (jx.estimate_hinge_axes, jx.estimate_elbow_axes):
        e = f(still.gyr_a, still.gyr_b, still.acc_a, still.acc_b, RATE, t0=3.2)
        assert not e.ok
        assert 'too little motion between 3.2 and 23.2 s' in e.message
        assert np.all(np.isfinite(e.axis_a)) and np.all(np.isfinite(e.axis_b))
        assert math.isfinite(e.rms_residual) and 0.0 <= e.excitation < jx.MIN_EXCITATION


def test_only_flexion_leaves_the_pronation_axis_unobserved():
    d = twoseg.make('hinge', 20.0, RATE, seed=3)  # an elbow that never pronates
    e = jx.estimate_elbow_axes(d.gyr_a, d.gyr_b, d.acc_a, d.acc_b, RATE)
    assert not e.ok and 'too little motion' in e.message


def test_hinge_with_the_parent_still_cannot_see_the_parent_axis():
    d = twoseg.make('hinge', 20.0, RATE, seed=5, hold='parent', gyro_bias=0.0)
    e = estimate(d)
    assert not e.ok and 'too little motion between 0.0 and 20.0 s' in e.message


def _swinging(tilt_rad: float = 0.03, second_axis: float = 0.0, n: int = 2000):
    """A still (or tilting) frame A and B swinging about A's y: (gyr_b, q_a, q_b, true axis in A, in B)."""
    t = np.arange(n) / RATE
    R_a = Rotation.from_rotvec(np.stack([tilt_rad * np.sin(0.7 * t), tilt_rad * np.cos(0.5 * t),
                                         0.05 * np.sin(0.3 * t)], 1)) * Rotation.from_euler('z', 0.6)
    M = Rotation.from_euler('xz', [0.4, 1.1])
    theta = 0.9 * np.sin(2 * np.pi * 0.6 * t)
    R_b = R_a * Rotation.from_rotvec(theta[:, None] * [0.0, 1.0, 0.0]) \
        * Rotation.from_rotvec(second_axis * np.sin(2 * np.pi * 0.9 * t)[:, None] * [1.0, 0.0, 0.0]) * M
    w = (R_b[:-1].inv() * R_b[1:]).as_rotvec() * RATE
    gyr_b = np.vstack([w[:1], w]) + np.random.default_rng(3).normal(0, 0.005, (n, 3))
    return gyr_b, R_a.as_quat(), R_b.as_quat(), np.array([0.0, 1.0, 0.0]), M.inv().apply([0.0, 1.0, 0.0])


def _readings(q) -> tuple[np.ndarray, np.ndarray]:
    """Accelerometer (gravity) and field (the Earth's) readings of a sensor whose orientation is q."""
    R = Rotation.from_quat(q).inv()
    return R.apply([0.0, 0.0, 9.80665]), R.apply(twoseg.EARTH_FIELD)


def test_a_still_parent_takes_its_hinge_axis_from_the_childs_and_the_relative_heading():
    """A pendulum's frame hardly turns: B's axis comes from B's rates, A's from it and the relative
    heading given (the frames' own here: exact; 0.2 rad more: A's axis turned by that about A's
    vertical, so the constraint keeps that heading offset), or with gravity and the field seen by
    both from their parts along the axis; a tilting parent or a child turning about two axes is
    refused, saying why."""
    gyr_b, qa, qb, ja, jb = _swinging()
    e = jx.hinge_axes_still_parent(gyr_b, qa, qb, 0.0, -jb, t0=5.0, rate_hz=RATE)
    assert e.ok and 'the parent hardly turns between 5.0 and 25.0 s' in e.message, e.message
    assert deg(e.axis_b, -jb) < 0.5 and deg(e.axis_a, -ja) < 0.5  # the hint's sign, both alike
    turned = jx.hinge_axes_still_parent(gyr_b, qa, qb, np.full(len(qa), 0.2), jb, rate_hz=RATE)
    up = Rotation.from_quat(qa[0]).inv().apply([0.0, 0.0, 1.0])  # A's vertical (A tilts 0-2 deg)
    assert turned.ok and abs(deg(turned.axis_a, ja) - math.degrees(0.2)) < 1.0
    assert abs(float(np.dot(np.cross(ja, turned.axis_a), up)) - math.sin(0.2)) < 0.02  # about the vertical
    # with both sensors' gravity and field: the axis's parts of them, no heading needed (0.1 rad off here)
    (fa, ma), (fb, mb) = _readings(qa), _readings(qb)
    inv = jx.hinge_axes_still_parent(gyr_b, qa, qb, 0.1, jb, rate_hz=RATE, acc_a=fa, acc_b=fb, mag_a=ma, mag_b=mb)
    assert inv.ok and "the field's and gravity's parts along the axis" in inv.message, inv.message
    assert deg(inv.axis_a, ja) < 0.2
    # (a heading further off than INVARIANT_AGREE_DEG keeps the heading's choice)
    far = jx.hinge_axes_still_parent(gyr_b, qa, qb, 0.3, jb, rate_hz=RATE, acc_a=fa, acc_b=fb, mag_a=ma, mag_b=mb)
    assert 'the relative heading taken as right there' in far.message and deg(far.axis_a, ja) > 15.0
    for kw, words in (({'tilt_rad': 0.4}, 'not a still parent'),
                      ({'second_axis': 0.8}, 'does not turn about one axis')):
        bad = jx.hinge_axes_still_parent(*_swinging(**kw)[:3], rate_hz=RATE)
        assert not bad.ok and words in bad.message, bad.message
        assert np.all(np.isfinite(bad.axis_a)) and np.all(np.isfinite(bad.axis_b))


def test_a_still_parents_axis_from_its_sway_is_not_bent_by_accelerometer_offsets():
    """Accelerometer offsets (0.2-0.3 m/s^2 per axis) and 2 % scale errors bend gravity's part
    along the axis that A's mean reading gives (the field's dip turns 1.8 deg of it into up to
    4 deg of the axis's heading), not its change as A sways 0-2 deg: magnetometer-free, A's axis
    comes from that change (here with the heading's choice 29 deg off: 2.4 deg), with the field
    0.8-1.0 deg (the mean parts alone: 1.3-1.4 deg; exact accelerometers: 0.01-0.06, but those
    are not what real sensors have: their offsets are weighed as ``ACC_OFFSET``); a parent that does not tilt at all leaves the heading unobserved without the field
    (the heading's choice kept), and the field's part then fixes it."""
    rng = np.random.default_rng(11)
    for tilt in (0.03, 0.0):
        gyr_b, qa, qb, ja, jb = _swinging(tilt_rad=tilt)
        (fa, ma), (fb, mb) = _readings(qa), _readings(qb)
        fa = fa * [1.02, 0.985, 1.01] + [0.3, -0.25, 0.2] + rng.normal(0, 0.05, fa.shape)
        fb = fb * [0.98, 1.02, 1.015] + [-0.3, 0.3, 0.25] + rng.normal(0, 0.05, fb.shape)
        ma, mb = ma + rng.normal(0, 0.3e-6, ma.shape), mb + rng.normal(0, 0.3e-6, mb.shape)
        nan = np.full_like(ma, np.nan)
        free = jx.hinge_axes_still_parent(gyr_b, qa, qb, 0.5, jb, rate_hz=RATE, acc_a=fa, acc_b=fb,
                                          mag_a=nan, mag_b=nan)
        both = jx.hinge_axes_still_parent(gyr_b, qa, qb, 0.1, jb, rate_hz=RATE, acc_a=fa, acc_b=fb,
                                          mag_a=ma, mag_b=mb)
        assert free.ok and both.ok
        assert "the field's and gravity's parts along the axis and their change with the parent's sway" \
            in both.message, both.message
        assert deg(both.axis_a, ja) < 1.2, (tilt, deg(both.axis_a, ja))  # (the mean parts alone: 1.3-1.4)
        if tilt:
            assert "gravity's part along the axis and its change with the parent's sway" in free.message, free.message
            assert deg(free.axis_a, ja) < 3.0, deg(free.axis_a, ja)  # (the heading's choice: 29 deg)
        else:
            assert 'the relative heading taken as right there' in free.message, free.message
            assert abs(deg(free.axis_a, ja) - math.degrees(0.5)) < 2.0


def test_bad_rows_are_left_out_and_bad_arguments_raise():
    d = twoseg.make('hinge', 20.0, RATE, seed=0, soft_tissue_deg=0.0)
    ga = d.gyr_a.copy()
    ga[100:150] = np.nan
    e = jx.estimate_hinge_axes(ga, d.gyr_b, d.acc_a, d.acc_b, RATE)
    assert e.ok and deg(e.axis_a, d.axis_a) < 1.0 and deg(e.axis_b, d.axis_b) < 1.0
    few = jx.estimate_elbow_axes(d.gyr_a[:20], d.gyr_b[:20], d.acc_a[:20], d.acc_b[:20], RATE)
    assert not few.ok and 'too few samples' in few.message
    with pytest.raises(ValueError, match='gyr_b: expected 2000 rows'):
        jx.estimate_hinge_axes(d.gyr_a, d.gyr_b[:-1], d.acc_a, d.acc_b, RATE)
    with pytest.raises(ValueError, match='rate_hz'):
        jx.estimate_hinge_axes(d.gyr_a, d.gyr_b, d.acc_a, d.acc_b, 0.0)
    with pytest.raises(ValueError, match='t0'):
        jx.estimate_hinge_axes(d.gyr_a, d.gyr_b, d.acc_a, d.acc_b, RATE, t0=float('nan'))
    # numpy scalars are numbers too
    same = jx.estimate_hinge_axes(d.gyr_a, d.gyr_b, d.acc_a, d.acc_b, np.float32(RATE), t0=np.int64(0))
    assert same.ok
    with pytest.raises(ValueError, match='quat_a'):
        jx.estimate_elbow_axes(d.gyr_a, d.gyr_b, d.acc_a, d.acc_b, RATE, d.quat_a[:, :3], d.quat_b)


def test_hinge_agrees_with_qmt_olsson_on_the_same_data():
    qmt = pytest.importorskip('qmt')
    d = twoseg.make('hinge', 20.0, RATE, seed=2, gyro_noise=0.01, gyro_bias=0.0, soft_tissue_deg=0.0)
    e = jx.estimate_hinge_axes(d.gyr_a, d.gyr_b, d.acc_a, d.acc_b, RATE, refine=False)
    best = None
    for start in ([0.0, 0.0, 0.0, 0.0], [0.5, 1.0, -0.5, 2.0], [1.0, -2.0, 0.3, 0.5]):
        j1, j2 = qmt.jointAxisEstHingeOlsson(d.acc_a, d.acc_b, d.gyr_a, d.gyr_b,
                                             estSettings={'x0': np.array(start)})
        j1, j2 = np.ravel(j1), np.ravel(j2)
        err = min(deg(j1, e.axis_a), deg(-j1, e.axis_a)) + min(deg(j2, e.axis_b), deg(-j2, e.axis_b))
        best = err if best is None else min(best, err)
    assert best < 2.0  # both minimise the same gyro cost (qmt adds a small accelerometer term)
    # and ours is the truth within 0.5 deg; without orientations the sign is the convention's
    s = np.sign(np.dot(e.axis_a, d.axis_a))
    assert deg(e.axis_a, s * d.axis_a) < 0.5 and deg(e.axis_b, s * d.axis_b) < 0.5
    assert e.axis_a[np.argmax(np.abs(e.axis_a))] > 0 and 'sign by convention' in e.message


def _rmse_after_offset(est, truth) -> float:
    err = frames.wrap_pi(np.asarray(est) - np.asarray(truth))
    err = frames.wrap_pi(err - np.arctan2(np.mean(np.sin(err)), np.mean(np.cos(err))))
    return math.degrees(float(np.sqrt(np.mean(err ** 2))))


@pytest.mark.parametrize('seed', [10, 11, 12])
def test_elbow_angles_from_randomly_strapped_sensors_equal_the_truth_up_to_an_offset(seed):
    d = twoseg.make('elbow', 20.0, RATE, seed=seed, gyro_noise=0.01, gyro_bias=0.01, soft_tissue_deg=1.0)
    e = estimate(d)
    assert e.ok, e.message
    Mu, Mf = jx.elbow_mounting(e.axis_a, e.axis_b, e.long_axis_a)
    flex, rot = frames.elbow_from_rotations(d.R_a @ Mu, d.R_b @ Mf)
    assert _rmse_after_offset(flex, d.angles[:, 0]) < 2.0
    assert _rmse_after_offset(rot, d.angles[:, 1]) < 2.0
    # without the mountings the strapped sensors give other angles altogether
    raw_flex, _ = frames.elbow_from_rotations(d.R_a, d.R_b)
    assert _rmse_after_offset(raw_flex, d.angles[:, 0]) > 5.0


def test_elbow_mounting_of_the_true_axes_is_exact_and_hinge_mounting_gives_the_hinge_angle():
    d = twoseg.make('elbow', 10.0, RATE, seed=7, soft_tissue_deg=0.0)
    Mu, Mf = jx.elbow_mounting(d.axis_a, d.axis_b, d.mount_a[:, 0], d.mount_b[:, 1])
    np.testing.assert_allclose(Mu, d.mount_a, atol=1e-12)
    np.testing.assert_allclose(Mf, d.mount_b, atol=1e-12)
    a = arm.joint_angles(d.R_a @ Mu, d.R_b @ Mf)
    np.testing.assert_allclose(a[:, 3:], d.angles, atol=1e-9)
    h = twoseg.make('hinge', 10.0, RATE, seed=7, soft_tissue_deg=0.0)
    Ma, Mb = jx.hinge_mounting(h.axis_a, h.axis_b)
    angle, _ = frames.elbow_from_rotations(h.R_a @ Ma, h.R_b @ Mb)
    assert _rmse_after_offset(angle, h.angles[:, 0]) < 1e-6
    with pytest.raises(ValueError, match='axis_flexion_a'):
        jx.elbow_mounting([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])


# ------------------------------------------------------------------ mounting file

def test_joint_axes_saved_beside_a_posture_mounting_and_alone(tmp_path):
    d = twoseg.make('elbow', 20.0, RATE, seed=1, soft_tissue_deg=1.0)
    e = estimate(d)
    entry = mt.JointAxes.from_estimate(e, ('upper_arm', 'forearm'))
    # alone: the file loads as the mounting built from the axes
    p = mt.save_joint_axes(tmp_path / 'm.yaml', [entry])
    m = mt.load(p)
    assert m.source == 'joint_axes' and 'estimated joint axes' in m.describe()
    Mu, Mf = jx.elbow_mounting(e.axis_a, e.axis_b, e.long_axis_a)
    np.testing.assert_allclose(m.upper, Mu, atol=1e-9)
    np.testing.assert_allclose(m.forearm, Mf, atol=1e-9)
    (back,) = m.joint_axes
    np.testing.assert_allclose(back.axis_a, e.axis_a, atol=1e-9)
    assert back.time_span == (0.0, pytest.approx(19.99)) and back.excitation == pytest.approx(e.excitation)
    # a held-posture file keeps its mounting and gains the axes; saving it again keeps both
    held = mt.Mounting(np.eye(3), np.eye(3), samples=5)
    q = mt.save(held, tmp_path / 'held.yaml')
    mt.save_joint_axes(q, [entry])
    both = mt.load(q)
    assert both.source == 'posture' and both.samples == 5 and both.joint_axes[0].name == 'elbow'
    again = mt.load(mt.save(both, tmp_path / 'again.yaml'))
    assert again.samples == 5 and len(again.joint_axes) == 1
    # a later posture capture saved to the axes-only file keeps the axes beside it
    fresh = mt.save(mt.Mounting(np.eye(3), np.eye(3), samples=7), p)
    kept = mt.load(fresh)
    assert kept.source == 'posture' and kept.samples == 7 and kept.joint_axes[0].name == 'elbow'
    np.testing.assert_allclose(kept.joint_axes[0].axis_b, e.axis_b, atol=1e-9)
    # a hinge of two other sensors joins the same file and comes back with its long axes
    h = twoseg.make('hinge', 20.0, RATE, seed=2)
    eh = estimate(h)
    mt.save_joint_axes(p, [mt.JointAxes.from_estimate(eh, ('thigh', 'shank'), 'knee')])
    m2 = mt.load(p)
    assert m2.source == 'posture'
    knee = {j.name: j for j in m2.joint_axes}['knee']
    assert knee.joint == 'hinge' and knee.sensors == ('thigh', 'shank') and len(m2.joint_axes) == 2
    np.testing.assert_allclose(knee.long_axis_b, eh.long_axis_b, atol=1e-9)
    for got, want in zip(knee.mounting(), jx.hinge_mounting(eh.axis_a, eh.axis_b, eh.long_axis_a, eh.long_axis_b)):
        np.testing.assert_allclose(got, want, atol=1e-9)
    # an estimate that is not ok is not saved
    still = twoseg.make('elbow', 20.0, RATE, seed=1, motion_scale=0.0)
    with pytest.raises(mt.MountingError, match='too little motion'):
        mt.JointAxes.from_estimate(estimate(still), ('upper_arm', 'forearm'))


def test_joint_axes_file_errors_name_the_file_and_field(tmp_path):
    good = {'joint': 'elbow', 'sensors': ['upper_arm', 'forearm'], 'axis_a': [0, 1, 0], 'axis_b': [1, 0, 0]}
    cases = [({'axis_a': [0, 2, 0]}, 'joint_axes.elbow.axis_a: is not a unit vector'),
             ({'axis_b': [1, float('nan'), 0]}, 'joint_axes.elbow.axis_b: expected finite numbers'),
             ({'axis_b': [1, 0]}, 'joint_axes.elbow.axis_b: expected a list of 3 numbers'),
             ({'joint': 'ball'}, 'joint_axes.elbow.joint'),
             ({'sensors': ['upper_arm']}, 'joint_axes.elbow.sensors'),
             ({'excitation': 3.0}, 'joint_axes.elbow.excitation: expected 0..1'),
             ({'sensors': ['a', 'b']}, "joint_axes: no elbow axes for sensors 'upper_arm', 'forearm'")]
    for change, msg in cases:
        p = tmp_path / 'bad.yaml'
        p.write_text(yaml.safe_dump({'format': 'wimu_mounting', 'version': 1, 'joint_axes': {'elbow': {**good, **change}}}))
        with pytest.raises(mt.MountingError) as info:
            mt.load(p)
        assert str(info.value).startswith(f'{p}: ') and msg in str(info.value), str(info.value)
    other = tmp_path / 'other.yaml'
    other.write_text('format: something_else\n')
    entry = mt.JointAxes('elbow', 'elbow', ('upper_arm', 'forearm'), np.array([0, 1.0, 0]), np.array([1.0, 0, 0]))
    with pytest.raises(mt.MountingError, match='not overwritten'):
        mt.save_joint_axes(other, [entry])
    assert other.read_text() == 'format: something_else\n'


def test_an_elbow_is_not_taken_for_a_hinge():
    d = twoseg.make('elbow', 20.0, RATE, seed=1)
    e = jx.estimate_hinge_axes(d.gyr_a, d.gyr_b, d.acc_a, d.acc_b, RATE)
    assert not e.ok and 'does not fit a hinge joint' in e.message and 'world axes' in e.message
    g = jx.estimate_hinge_axes(d.gyr_a, d.gyr_b, d.acc_a, d.acc_b, RATE, refine=False)
    assert not g.ok and 'does not fit a hinge joint (RMS residual / RMS rate' in g.message


def test_a_hinge_on_soft_tissue_is_still_a_hinge():
    """8 deg RMS of soft tissue adds its rates to the gyros (the gyro cost's RMS residual is
    0.27-0.40 of the RMS rate, above the 0.25 a 2-DoF joint is told by): the world axes after
    the orientation fit still agree within a few deg, so the axes are taken (they were refused)."""
    for seed in range(4):
        d = twoseg.make('hinge', 20.0, RATE, seed=seed, gyro_noise=0.01, gyro_bias=0.02, soft_tissue_deg=8.0)
        e = jx.estimate_hinge_axes(d.gyr_a, d.gyr_b, d.acc_a, d.acc_b, RATE)
        assert e.ok, (seed, e.message)
        sign = 1.0 if float(np.dot(e.axis_a, d.axis_a)) > 0 else -1.0  # the same for both: one line
        assert deg(sign * e.axis_a, d.axis_a) < 2.0 and deg(sign * e.axis_b, d.axis_b) < 2.0, seed


# ------------------------------------------------------------------ the package's simulator

@pytest.mark.parametrize('soft,limit', [(0.0, 0.5), (1.5, 2.0)])
def test_elbow_axes_on_the_simulator_with_random_straps(soft, limit):
    for seed in (0, 1):
        p = twoseg.simulated_pair('arm', seed, soft)
        s, k, names = p.session, p.first, p.names
        e = jx.estimate_elbow_axes(p.gyr_a, p.gyr_b, p.acc_a, p.acc_b, RATE, t0=k / RATE)
        assert e.ok, e.message
        assert deg(e.axis_a, p.axis_a) < limit and deg(e.axis_b, p.axis_b) < limit
        # the standard errors: a few hundredths of a degree rigid, most of one on soft tissue
        assert (max(e.axis_sd_deg) < 0.15) if soft == 0 else (0.3 < min(e.axis_sd_deg) < 1.5), e.axis_sd_deg
        # the arm's own joint angles from the axes: flexion and forearm rotation up to an offset
        tr = s.truth()
        Mu, Mf = jx.elbow_mounting(e.axis_a, e.axis_b, e.long_axis_a)
        a = arm.joint_angles(tr[names[0]].R[k:] @ Mu, tr[names[1]].R[k:] @ Mf)
        assert _rmse_after_offset(a[:, 3], s.angles[k:, 3]) < 2.0
        assert _rmse_after_offset(a[:, 4], s.angles[k:, 4]) < 2.0


def test_hinge_axes_on_the_simulator_hinge_chain_with_soft_tissue():
    for seed, soft, limit in ((0, 0.0, 0.5), (1, 3.0, 1.5)):
        p = twoseg.simulated_pair('hinge', seed, soft)
        s, k, names = p.session, p.first, p.names
        e = jx.estimate_hinge_axes(p.gyr_a, p.gyr_b, p.acc_a, p.acc_b, RATE)
        assert e.ok, e.message
        assert deg(e.axis_a, p.axis_a) < limit and deg(e.axis_b, p.axis_b) < limit
        assert e.axis_sd_deg is None  # elbow only
        tr = s.truth()
        Ma, Mb = jx.hinge_mounting(e.axis_a, e.axis_b, e.long_axis_a, e.long_axis_b)
        angle, _ = frames.elbow_from_rotations(tr[names[0]].R[k:] @ Ma, tr[names[1]].R[k:] @ Mb)
        # (the sensors' own wobble on the tissue shows in the angle too: 3 deg RMS of it)
        assert _rmse_after_offset(angle, s.angles[k:, 0]) < 0.5 + soft


def test_slow_motion_observes_a_hinge_but_not_the_signs_of_an_elbow():
    from wimu_ros.core import shimmer, simulate
    for chain in ('hinge', 'arm'):
        s = simulate.simulate_session('free', duration=60.0, rate_hz=50.0, gyro=True, seed=1, speed='slow',
                                      strap='random', chain=chain)
        (ga, fa), (gb, fb) = ((shimmer.GYRO.to_si(s.raw[x.node_id].gyro), x.accel_model.to_si(s.raw[x.node_id].accel))
                              for x in s.sensors[:2])
        truth = s.joint_axes()['hinge' if chain == 'hinge' else 'elbow']
        names = [x.name for x in s.sensors[:2]]
        f = jx.estimate_hinge_axes if chain == 'hinge' else jx.estimate_elbow_axes
        e = f(ga, gb, fa, fb, 50.0)
        # slow motion through the same orientations: the hinge's orientation cost sees the axes
        assert e.ok, e.message
        lines = [math.degrees(math.acos(min(1.0, abs(float(np.dot(e.axis_a if k == 0 else e.axis_b, truth[n]))))))
                 for k, n in enumerate(names)]
        assert max(lines) < 2.0
        if chain == 'arm':
            # too little acceleration to locate the elbow: the signs are the fallback's, and said so
            assert not e.signs_observed and 'too little acceleration' in e.message
            with pytest.raises(mt.MountingError, match='signs were not observed'):
                mt.JointAxes.from_estimate(e, tuple(names))


def _line_deg(a, b) -> float:
    return min(deg(a, b), deg(-np.asarray(a), b))


def test_elbow_axes_with_3_deg_soft_tissue_on_seeds_whose_flexion_range_left_the_carry_angle_open():
    """3 deg RMS soft tissue, 20 s: on seeds 4 and 11 the fit without the prior on the axes'
    angle (CARRY_PRIOR) put 3.6 / 5.6 deg into the flexion axis (c and the axis' tilt towards the
    forearm traded off); with it both axes are within 2.5 deg, checked against the truth."""
    for seed, limit in ((4, 1.5), (11, 2.5)):
        p = twoseg.simulated_pair('arm', seed, 3.0, 20.0, RATE)
        e = jx.estimate_elbow_axes(p.gyr_a, p.gyr_b, p.acc_a, p.acc_b, RATE)
        assert e.ok, e.message
        assert deg(e.axis_a, p.axis_a) < limit and deg(e.axis_b, p.axis_b) < limit, (seed, e)


@pytest.mark.parametrize('carry', [10.0, 20.0])
def test_the_carry_prior_does_not_pull_axes_that_are_not_perpendicular(carry):
    """Elbows whose flexion and pronation axes are 10 or 20 deg off perpendicular (sensors on
    the segments, fast motion): the axes within 0.5 deg and their angle as the truth's."""
    for seed in (0, 2):
        d = twoseg.make_chain('elbow', 20.0, RATE, seed=seed, carry_deg=carry)
        e = jx.estimate_elbow_axes(d.gyr_a, d.gyr_b, d.acc_a, d.acc_b, RATE)
        assert e.ok, e.message
        assert _line_deg(e.axis_a, d.axis_a) < 0.5 and _line_deg(e.axis_b, d.axis_b) < 0.5
        Ra, Rb = (Rotation.from_quat(q).as_matrix() for q in (d.quat_a, d.quat_b))

        def cosine(ja, jb):  # cos of the angle between the two axes in the world (constant)
            return np.einsum('nij,j,nik,k->n', Ra, ja, Rb, jb)

        c_true = cosine(d.axis_a, d.axis_b)
        assert np.ptp(c_true) < 1e-6 and abs(abs(c_true[0]) - math.sin(math.radians(carry))) < 1e-6
        assert abs(abs(float(np.mean(cosine(e.axis_a, e.axis_b)))) - abs(c_true[0])) < 0.01


def test_elbow_axes_with_3_deg_soft_tissue_err_only_where_the_motion_hardly_observes_them():
    """3 deg RMS soft tissue, 20 s, seeds 3 and 7: the two seeds of the 20-seed sweep whose
    pronation axis is 3.2 / 3.7 deg off. All of that error lies along the directions the
    motion hardly observes (the flexion axis tilted towards the forearm's mean direction, the
    pronation axis towards the flexion axis: with the cosine c of the angle between the axes,
    they change every residual almost alike); across them both axes are within 0.7 deg, and
    the cost at the estimate is below the cost at the true axes (the fit found its minimum:
    what is left is the wobble's, not a local minimum's)."""
    for seed in (3, 7):
        p = twoseg.simulated_pair('arm', seed, 3.0, 20.0, RATE)
        e = jx.estimate_elbow_axes(p.gyr_a, p.gyr_b, p.acc_a, p.acc_b, RATE)
        assert e.ok and e.signs_observed, e.message
        for axis, est, along, sd in zip((p.axis_a, p.axis_b), (e.axis_a, e.axis_b), p.weak_directions(),
                                        e.axis_sd_deg):
            d = np.degrees(est - axis)
            assert abs(float(d @ np.cross(axis, along))) < 0.7, (seed, d)
            assert abs(float(d @ along)) < 4.5, (seed, d)  # today 1.4-3.7 deg
            # the estimate's own standard error says so: about 1 deg (3.7 deg is 3.4 of them)
            assert 0.7 < sd < 1.5 and abs(float(d @ along)) < 4.0 * sd, (seed, sd, d)
        inp = jx._Inputs.check(p.gyr_a, p.gyr_b, p.acc_a, p.acc_b, RATE, None, None, 0.0)
        Ra, Rb = inp.rotations()
        tau = inp.tau(inp.idx)

        def cost(j1, j2):  # the heading (offset, drift) and c refitted for the axes given, no prior
            return min(least_squares(lambda q: jx._elbow_residual(Ra, Rb, tau, j1, j2, q[0], q[1], q[2]),
                                     [e.heading_offset + k, 0.0, 0.0]).cost for k in (-0.3, 0.0, 0.3))
        assert cost(e.axis_a, e.axis_b) < cost(p.axis_a, p.axis_b)


def test_a_parent_that_does_not_sway_leaves_the_axis_heading_unobserved():
    """``_axis_from_parts`` without a field: gravity's part along the axis gives one equation;
    the parent's sway the others. A parent whose accelerometer reads the same every sample (a
    noise-free stand-in, a parent held in a vice) gives none: the heading of A's axis is not
    observed, so no axis (the caller keeps the heading's choice), not one 'with a standard
    error of 0 deg' (before: 3.6e-17 deg, the hint moved onto the gravity equation, 13 deg
    off the truth, taken). With the parent swaying 2 deg the axis is found, its error small."""
    n, rate = 3000, 100.0
    truth = np.array([0.3, 0.9, 0.3]) / np.linalg.norm([0.3, 0.9, 0.3])
    jb, up = np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])
    hint = np.array([0.5, 0.8, 0.2]) / np.linalg.norm([0.5, 0.8, 0.2])
    rng = np.random.default_rng(0)
    t = np.arange(n) / rate
    for sway_deg in (0.0, 2.0):
        # A's gravity tilted by its sway about x and y; B reads gravity's part along the axis
        # as A does (j . f_a = j_b . f_b) plus motion across it
        ax = np.radians(sway_deg) * np.sin(2 * np.pi * 0.3 * t)
        ay = np.radians(sway_deg) * np.sin(2 * np.pi * 0.17 * t + 1.0)
        fa = 9.80665 * Rotation.from_rotvec(np.stack([ax, ay, 0 * t], 1)).apply(up)
        fb = np.zeros((n, 3))
        fb[:, 1] = fa @ truth
        fb[:, [0, 2]] = rng.normal(0.0, 3.0, (n, 2))
        got = jx._axis_from_parts(jb, hint, fa, fb, None, None, rate, up)
        if sway_deg == 0.0:
            assert got is None
        else:
            axis, sd, field = got
            assert not field and sd < 1.0
            assert math.degrees(math.acos(min(1.0, float(axis @ truth)))) < 0.5
