"""Angle conventions (core/frames.py): exact inverses and the paper's relations."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation, Slerp

from wimu_ros.core import frames


def test_hanging_arm_facing_north_axes():
    R = frames.rotation_from_angles(0.0, 0.0, 0.0)
    np.testing.assert_allclose(R[:, 0], [0, 0, -1], atol=1e-12)  # x down the arm
    np.testing.assert_allclose(R[:, 1], [1, 0, 0], atol=1e-12)   # y east
    np.testing.assert_allclose(R[:, 2], [0, -1, 0], atol=1e-12)  # z south


def test_horizontal_arm_pointing_west_has_yaw_plus_90():
    R = frames.rotation_from_angles(np.pi / 2, np.pi / 2, 0.0)
    np.testing.assert_allclose(R[:, 0], [-1, 0, 0], atol=1e-12)  # west
    np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-12)  # z down at roll 0


def test_inverse_is_exact_everywhere_off_the_poles():
    rng = np.random.default_rng(1)
    p = rng.uniform(1e-3, np.pi - 1e-3, 2000)
    y = rng.uniform(-np.pi, np.pi, 2000)
    r = rng.uniform(-np.pi, np.pi, 2000)
    R = frames.rotation_from_angles(p, y, r)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    pp, yy, rr = frames.angles_from_rotation(R)
    np.testing.assert_allclose(pp, p, atol=1e-9)
    np.testing.assert_allclose(frames.wrap_pi(yy - y), 0, atol=1e-9)
    np.testing.assert_allclose(frames.wrap_pi(rr - r), 0, atol=1e-9)


def test_paper_gravity_relations_hold():
    # pitch = acos(g_x); roll = asin(g_y / sin(pitch)) for |roll| <= 90 deg
    p, y, r = np.radians(70.0), np.radians(-30.0), np.radians(25.0)
    g = frames.gravity_direction(frames.rotation_from_angles(p, y, r))
    assert np.isclose(np.arccos(g[0]), p)
    assert np.isclose(np.arcsin(g[1] / np.sin(p)), r)


def test_pole_is_defined_and_same_rotation():
    R = frames.rotation_from_angles(0.0, 0.5, 0.3)
    p, y, r = frames.angles_from_rotation(R)
    assert p == 0.0 and r == 0.0
    np.testing.assert_allclose(frames.rotation_from_angles(p, y, r), R, atol=1e-12)


def test_elbow_inverse_exact():
    rng = np.random.default_rng(2)
    R1 = frames.rotation_from_angles(rng.uniform(0, np.pi, 500), rng.uniform(-3, 3, 500), rng.uniform(-3, 3, 500))
    f = rng.uniform(0, np.pi - 1e-3, 500)
    s = rng.uniform(-np.pi + 1e-3, np.pi - 1e-3, 500)
    ff, ss = frames.elbow_from_rotations(R1, frames.forearm_rotation(R1, f, s))
    np.testing.assert_allclose(ff, f, atol=1e-9)
    np.testing.assert_allclose(ss, s, atol=1e-9)
    # flexion is the angle between the segment axes
    R2 = frames.forearm_rotation(R1, f, s)
    cosang = np.einsum('ni,ni->n', R1[:, :, 0], R2[:, :, 0])
    np.testing.assert_allclose(np.arccos(np.clip(cosang, -1, 1)), f, atol=1e-7)


finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(finite, finite, finite, finite), min_size=1, max_size=40),
       st.integers(0, 2 ** 32 - 1))
def test_quaternion_and_matrix_conversions_are_scipys_bit_for_bit(quats, seed):
    """frames.quat_to_matrix / matrix_to_quat (``wimu process`` without scipy.spatial) give what
    scipy's Rotation gives, bit for bit: any non-zero quaternion; rotation matrices built from
    angles and from quaternions; near-rotations scipy orthogonalises (then scipy is asked)."""
    q = np.array(quats, dtype=float)
    q = q[np.linalg.norm(q, axis=1) > 1e-6]
    if len(q):
        assert frames.quat_to_matrix(q).tobytes() == Rotation.from_quat(q).as_matrix().tobytes()
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 200))
    for R in (frames.rotation_from_angles(rng.uniform(0, np.pi, n), rng.uniform(-np.pi, np.pi, n),
                                          rng.uniform(-np.pi, np.pi, n)),
              Rotation.from_quat(rng.normal(size=(n, 4))).as_matrix()):
        for M in (R, R + rng.normal(size=R.shape) * 10.0 ** float(rng.uniform(-16, -8))):
            assert frames.matrix_to_quat(M).tobytes() == Rotation.from_matrix(M).as_quat().tobytes()


def test_conversions_of_the_edge_cases_are_scipys():
    """Rotations by 180 deg about each axis (each branch of the matrix conversion), the
    identity, and a zero quaternion or a reflection refused with scipy's error."""
    R = np.array([np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])])
    assert frames.matrix_to_quat(R).tobytes() == Rotation.from_matrix(R).as_quat().tobytes()
    with pytest.raises(ValueError, match='zero norm'):
        frames.quat_to_matrix(np.zeros((1, 4)))
    with pytest.raises(ValueError, match='determinant'):
        frames.matrix_to_quat(np.diag([1.0, 1.0, -1.0])[None])


def test_quaternion_rows_are_the_scalar_helpers_row_by_row():
    """frames.rotate_rows / turn_z_rows give rotate / turn_z's numbers row by row, bit for bit
    (the constraint's bulk form must equal its push loop), and scipy's rotations to 1e-12."""
    q = Rotation.random(500, random_state=8).as_quat()
    for v in ((0.0, 1.0, 0.0), (0.6, -0.8, 0.0), (0.2, 0.3, -0.93)):
        want = [frames.rotate(tuple(r), v) for r in q.tolist()]
        assert frames.rotate_rows(q, v).tolist() == [list(w) for w in want]
        assert np.allclose(frames.rotate_rows(q, v), Rotation.from_quat(q).apply(v), atol=1e-12)
    vs = np.random.default_rng(3).normal(size=(500, 3))
    assert frames.rotate_rows(q, vs).tolist() == [list(frames.rotate(a, b)) for a, b in zip(q.tolist(), vs.tolist())]
    angles = np.random.default_rng(4).uniform(-7.0, 7.0, 500)
    got = frames.turn_z_rows(q, angles)
    assert got.tolist() == [list(frames.turn_z(a, b)) for a, b in zip(q.tolist(), angles.tolist())]
    ref = (Rotation.from_rotvec(np.c_[np.zeros(500), np.zeros(500), angles]) * Rotation.from_quat(q)).as_quat()
    assert np.allclose(got, ref, atol=1e-12)
    one = frames.turn_z_rows(q, 0.3)  # one angle for every row
    assert one.tolist() == [list(frames.turn_z(a, 0.3)) for a in q.tolist()]
    assert frames.turn_z((0.0, 0.0, 0.0, 1.0), np.pi / 2) == pytest.approx((0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)))


def test_slerp_rows_is_slerp_row_by_row_and_scipys():
    """frames.slerp_rows gives slerp's numbers row by row, bit for bit (the constraint's bulk form
    pairs a child with its parent slerped to its stamp as its push loop does), scipy's Slerp to
    1e-12 rad whatever the sign of q1, q0 and q1 themselves at 0 and 1, unit norm."""
    rng = np.random.default_rng(5)
    q0 = Rotation.random(500, random_state=9).as_quat()
    step = np.concatenate([rng.normal(size=(490, 3)) * 0.3, rng.normal(size=(10, 3)) * 1e-13])  # (and tiny arcs)
    q1 = (Rotation.from_quat(q0) * Rotation.from_rotvec(step)).as_quat() * rng.choice([-1.0, 1.0], (500, 1))
    f = rng.uniform(0.0, 1.0, 500)
    got = frames.slerp_rows(q0, q1, f)
    assert got.tolist() == [list(frames.slerp(a, b, c)) for a, b, c in zip(q0.tolist(), q1.tolist(), f.tolist())]
    want = np.array([Slerp([0.0, 1.0], Rotation.from_quat([a, b]))(c).as_quat() for a, b, c in zip(q0, q1, f)])
    assert (Rotation.from_quat(got).inv() * Rotation.from_quat(want)).magnitude().max() < 1e-12
    assert np.allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-12)
    for end, ref in ((0.0, q0), (1.0, q1)):
        e = frames.slerp_rows(q0, q1, np.full(500, end))
        assert (Rotation.from_quat(e).inv() * Rotation.from_quat(ref)).magnitude().max() < 1e-12


def test_one_wrap_to_minus_pi_exclusive_pi_inclusive():
    """frames.wrap_pi / wrap_angle, and the constraint's wrap and _wrap (the same functions):
    (-pi, pi] as ROS's angles::normalize_angle, the same numbers for one float and arrays (the
    constraint's wrap gave [-pi, pi) by another formula: -pi for pi)."""
    from wimu_ros.core import constraint

    a = np.array([math.pi, -math.pi, 3 * math.pi, -3 * math.pi, 0.0, 1e-17, -1e-17, 7.5, -7.5, 2 * math.pi])
    w = frames.wrap_pi(a)
    assert w[0] == math.pi and w[1] == math.pi and w[2] == math.pi and w[3] == math.pi
    assert np.all((w > -math.pi) & (w <= math.pi))
    rng = np.random.default_rng(3)
    b = np.concatenate([a, rng.uniform(-50, 50, 500)])
    one = [frames.wrap_angle(x) for x in b.tolist()]
    assert one == frames.wrap_pi(b).tolist() == [constraint.wrap(x) for x in b.tolist()]
    assert constraint._wrap(b).tolist() == one


def test_turn_z_wxyz_rows_is_turn_z_in_vqf_order():
    rng = np.random.default_rng(4)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1)[:, None]
    wxyz = q[:, [3, 0, 1, 2]]
    got = frames.turn_z_wxyz_rows(wxyz, 0.7)
    want = np.array([frames.turn_z(r, 0.7) for r in q.tolist()])
    assert got[:, [1, 2, 3, 0]].tolist() == want.tolist()
