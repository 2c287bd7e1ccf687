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
