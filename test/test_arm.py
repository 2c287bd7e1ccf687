"""Joint angles (core/arm.py): the paper's definitions, the exact ones, ISB."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from wimu_ros.core import arm, frames

D = np.radians


def test_joint_names():
    assert arm.joint_names('left') == ['left_shoulder_elevation', 'left_shoulder_direction',
                                       'left_shoulder_rotation', 'left_elbow_flexion',
                                       'left_forearm_rotation']
    assert arm.joint_names()[0] == 'right_shoulder_elevation'
    with pytest.raises(ValueError):
        arm.joint_names('')


def test_paper_joint_angles_hand_worked():
    # upper horizontal pointing north, forearm horizontal pointing west: 90 deg apart;
    # rolls 10 and 40: sigma2 = 30
    out = arm.paper_joint_angles(D([90, 0, 10]), D([90, 90, 40]))
    np.testing.assert_allclose(out, D([90, 0, 10, 90, 30]), atol=1e-12)
    # pitch 60 both, yaw 0 and 180: d1 = (0, sin60, -cos60), d2 = (0, -sin60, -cos60)
    # cos(sigma1) = -3/4 + 1/4 = -1/2 -> 120 deg; rolls 170, -170: -340 wraps to 20
    out = arm.paper_joint_angles(D([60, 0, 170]), D([60, 180, -170]))
    np.testing.assert_allclose(out, D([60, 0, 170, 120, 20]), atol=1e-12)


def test_paper_joint_angles_vectorised_and_singular():
    u = np.radians([[[0, 0, 0], [180, 10, 0], [90, 0, 0]]] * 2)  # (2, 3, 3)
    f = np.radians([[[0, 50, 0], [0, 0, 0], [90, 0, 0]]] * 2)
    out = arm.paper_joint_angles(u, f)
    assert out.shape == (2, 3, 5)
    # both hanging (yaw irrelevant): 0; up vs down: 180; identical: exactly 0
    np.testing.assert_allclose(out[1, :, 3], D([0, 180, 0]), atol=1e-12)
    assert np.all(np.isfinite(out))
    with pytest.raises(ValueError, match='upper'):
        arm.paper_joint_angles([1.0, 2.0], [1.0, 2.0, 3.0])


def random_arm(n, seed):
    rng = np.random.default_rng(seed)
    R1 = Rotation.random(n, random_state=seed).as_matrix()
    f = rng.uniform(0, np.pi - 1e-3, n)
    s = rng.uniform(-np.pi + 1e-3, np.pi - 1e-3, n)
    return R1, frames.forearm_rotation(R1, f, s), f, s


def test_joint_angles_exact_from_matrices_and_quaternions():
    R1, R2, f, s = random_arm(500, 7)
    out = arm.joint_angles(R1, R2)
    p, y, r = frames.angles_from_rotation(R1)
    np.testing.assert_allclose(out[:, 0], p, atol=1e-12)
    np.testing.assert_allclose(frames.wrap_pi(out[:, 1] - y), 0, atol=1e-12)
    np.testing.assert_allclose(out[:, 3], f, atol=1e-9)
    np.testing.assert_allclose(out[:, 4], s, atol=1e-9)
    q1 = Rotation.from_matrix(R1).as_quat()
    q2 = Rotation.from_matrix(R2).as_quat()
    np.testing.assert_allclose(arm.joint_angles(q1, q2), out, atol=1e-9)
    # hanging upper arm: defined (roll 0), elbow still exact
    Rh = frames.rotation_from_angles(0.0, 0.4, 0.0)
    one = arm.joint_angles(Rh, frames.forearm_rotation(Rh, 1.0, -0.5))
    np.testing.assert_allclose(one, [0.0, 0.4, 0.0, 1.0, -0.5], atol=1e-12)
    with pytest.raises(ValueError, match='quaternions'):
        arm.joint_angles(np.zeros((2, 3)), np.zeros((2, 3)))


def test_paper_and_exact_agree_where_the_paper_is_exact():
    # straight elbow: roll2 = roll1 + forearm rotation, so sigma2 is exact
    R1 = frames.rotation_from_angles(D(70), D(-20), D(15))
    R2 = frames.forearm_rotation(R1, 0.0, D(35))
    rpy1 = np.array(frames.angles_from_rotation(R1))
    rpy2 = np.array(frames.angles_from_rotation(R2))
    np.testing.assert_allclose(arm.paper_joint_angles(rpy1, rpy2), arm.joint_angles(R1, R2), atol=1e-9)
    # flexion 60: sigma1 (angle between axes) stays exact, sigma2 does not in general
    R2 = frames.forearm_rotation(R1, D(60), D(35))
    pj = arm.paper_joint_angles(rpy1, np.array(frames.angles_from_rotation(R2)))
    assert pj[3] == pytest.approx(D(60), abs=1e-9)
    assert abs(np.degrees(pj[4]) - 35) > 1.0


# ---------------------------------------------------------------- ISB

# World-frame rotations of the hanging right arm (facing north): sensor x down, y east, z south
R_HANG = frames.rotation_from_angles(0.0, 0.0, 0.0)


def world_rot(axis, deg):
    return Rotation.from_rotvec(np.asarray(axis, float) * D(deg)).as_matrix()


EAST, NORTH, UP = [1, 0, 0], [0, 1, 0], [0, 0, 1]


@pytest.mark.parametrize('R_upper, flex, expect', [
    # hanging, elbow straight: all 0 (plane of elevation 0 by the gimbal convention)
    (R_HANG, 0, [0, 0, 0, 0, 0]),
    # abduction 90: x turns from down to east about north by -90; plane 0, elevation 90
    (world_rot(NORTH, -90) @ R_HANG, 0, [90, 0, 0, 0, 0]),
    # forward flexion 90: x turns to north about east by +90; plane 90. Y-X-Y property:
    # Rz(90) = Ry(90) Rx(-90) Ry(-90) (X -> Y, Y -> -X by hand), so axial is -90
    (world_rot(EAST, 90) @ R_HANG, 0, [90, 90, -90, 0, 0]),
    # abduction 180 (arm up through the side): gimbal, plane 0, axial 0
    (world_rot(NORTH, -180) @ R_HANG, 0, [180, 0, 0, 0, 0]),
    # flexion 180 (up through the front): same direction, humerus turned 180 about
    # the vertical relative to the abduction path: axial 180 (Codman's paradox)
    (world_rot(EAST, 180) @ R_HANG, 0, [180, 0, 180, 0, 0]),
    # hanging, elbow 90 (forearm forward), humerus turned so the forearm points west
    # (medial for the right arm): internal rotation +90
    (world_rot(UP, 90) @ R_HANG, 90, [0, 0, 90, 90, 0]),
    # same turned east: external rotation -90
    (world_rot(UP, -90) @ R_HANG, 90, [0, 0, -90, 90, 0]),
    # abducted 90 then elbow flexed 90: forearm points forward
    (world_rot(NORTH, -90) @ R_HANG, 90, [90, 0, 0, 90, 0]),
])
def test_isb_known_postures(R_upper, flex, expect):
    R_fore = frames.forearm_rotation(R_upper, D(flex), 0.0)
    out = arm.isb_joint_angles(R_upper, R_fore)
    np.testing.assert_allclose(frames.wrap_pi(out - D(expect)), 0, atol=1e-9)


def isb_synth(plane, elev, axial, flex, carry, pron, heading=0.0):
    """Sensor rotations from ISB angles (right arm), the forward model."""
    P = arm._ISB_FROM_SENSOR
    T = arm.thorax_frame(heading)
    H = T @ frames.rot_y(plane) @ frames.rot_x(-elev) @ frames.rot_y(axial)
    rz = Rotation.from_rotvec(np.stack([0 * flex, 0 * flex, flex], -1)).as_matrix()
    F = H @ rz @ frames.rot_x(carry) @ frames.rot_y(pron)
    return H @ P.T, F @ P.T


def test_isb_recovers_random_angles_and_heading():
    rng = np.random.default_rng(11)
    n = 400
    a = [rng.uniform(-3.1, 3.1, n), rng.uniform(0.01, np.pi - 0.01, n), rng.uniform(-3.1, 3.1, n),
         rng.uniform(0, 2.6, n), rng.uniform(-0.3, 0.3, n), rng.uniform(-3.1, 3.1, n)]
    R1, R2 = isb_synth(*a, heading=D(-120))
    out = arm.isb_joint_angles(R1, R2, heading=D(-120))
    want = np.stack([a[1], a[0], a[2], a[3], a[5]], -1)
    np.testing.assert_allclose(frames.wrap_pi(out - want), 0, atol=1e-9)
    # an explicit thorax frame gives the same numbers; quaternions too
    T = np.broadcast_to(arm.thorax_frame(D(-120)), (n, 3, 3))
    q1, q2 = Rotation.from_matrix(R1).as_quat(), Rotation.from_matrix(R2).as_quat()
    np.testing.assert_allclose(arm.isb_joint_angles(q1, q2, R_thorax=T), out, atol=1e-9)


def test_isb_elbow_matches_the_frames_elbow_model():
    R1, R2, f, s = random_arm(300, 4)
    out = arm.isb_joint_angles(R1, R2)
    np.testing.assert_allclose(out[:, 3], f, atol=1e-9)
    np.testing.assert_allclose(frames.wrap_pi(out[:, 4] + s), 0, atol=1e-9)


def test_isb_left_arm_is_mirrored():
    # left arm abducted 90 to the west: about north by +90
    R1 = world_rot(NORTH, 90) @ R_HANG
    out = arm.isb_joint_angles(R1, frames.forearm_rotation(R1, D(30), 0.0), side='left')
    np.testing.assert_allclose(out, D([90, 0, 0, 30, 0]), atol=1e-9)
    # left forearm pointed medially (east) from hanging with elbow 90: internal +90
    R1 = world_rot(UP, -90) @ R_HANG
    out = arm.isb_joint_angles(R1, frames.forearm_rotation(R1, D(90), 0.0), side='left')
    np.testing.assert_allclose(out, D([0, 0, 90, 90, 0]), atol=1e-9)
    with pytest.raises(ValueError, match='right, left'):
        arm.isb_joint_angles(R1, R1, side='up')


def test_isb_finite_and_elevation_continuous_through_the_poles():
    # sweep through hanging (elevation 0) and up (180) in the flexion plane, with twist
    t = np.linspace(-D(200), D(200), 801)
    R1 = Rotation.from_rotvec(np.outer(t, EAST)).as_matrix() @ R_HANG @ frames.rot_x(D(25))
    R2 = frames.forearm_rotation(R1, D(45), D(10))
    out = arm.isb_joint_angles(R1, R2)
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out[:, 0], np.arccos(np.cos(t)), atol=1e-9)  # elevation = |t| folded
    assert np.max(np.abs(np.diff(out[:, 0]))) < 2 * (t[1] - t[0])
    # carrying angle +-90 (forearm along the flexion axis): defined, pronation 0
    R1, R2 = isb_synth(0.3, 0.5, 0.2, 0.7, np.pi / 2, 0.4)
    out = arm.isb_joint_angles(R1, R2)
    assert np.all(np.isfinite(out)) and out[4] == 0.0
    assert out[3] == pytest.approx(0.7 + 0.4, abs=1e-9)


def test_angles_for_dispatches_each_definition_and_refuses_others():
    R1 = frames.rotation_from_angles(1.2, 0.3, -0.4)
    R2 = frames.forearm_rotation(R1, 0.9, 0.5)
    rpy1 = np.array(frames.angles_from_rotation(R1))
    rpy2 = np.array(frames.angles_from_rotation(R2))
    np.testing.assert_array_equal(arm.angles_for('exact', R1, R2), arm.joint_angles(R1, R2))
    np.testing.assert_array_equal(arm.angles_for('paper', rpy1, rpy2), arm.paper_joint_angles(rpy1, rpy2))
    np.testing.assert_array_equal(arm.angles_for('isb', R1, R2, 'left'),
                                  arm.isb_joint_angles(R1, R2, side='left'))
    with pytest.raises(ValueError, match='allowed: paper, exact, isb'):
        arm.angles_for('auto', R1, R2)
