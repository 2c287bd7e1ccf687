"""Frame and angle conventions shared by every part of wimu_ros.

No rclpy here. Everything else (simulator, orientation methods, joint angles,
evaluation) uses these functions, so there is one definition of each angle.

World frame: ENU (REP 103) with "north" = magnetic north. x east, y north, z up.

Sensor frame (the way each sensor is worn): x lies along the body segment and
points distally (upper arm: from shoulder to elbow; forearm: from elbow to
wrist). With the arm hanging and the subject facing north, y points east and z
points south (right-handed).

The paper's gravity vector ``g`` is the unit *gravity direction* in the sensor
frame (what the paper's min/max normalisation gives when "max" is the reading
with the axis along gravity): ``g = -a / G0`` where ``a`` is the accelerometer's
specific force (REP 145: +9.81 m/s^2 on an axis pointing up at rest).
``m`` is the magnetic field in the sensor frame, normalised to unit strength.

The paper's angles of one sensor (``pitch, yaw, roll``):
- pitch: angle between the segment axis x and straight down, in [0, pi].
  0 = hanging, pi/2 = horizontal, pi = pointing up. ``pitch = acos(g_x)``.
- yaw: azimuth of the segment's horizontal direction, counter-clockwise from
  magnetic north (positive towards west, the REP 103 sense), in (-pi, pi].
- roll: rotation about the segment axis from the reference attitude in which
  the sensor z axis lies in the vertical plane through x, pointing downwards
  (y horizontal). ``roll = atan2(g_y, g_z)``; the paper's asin form covers
  [-pi/2, pi/2] of it.

At pitch 0 or pi (segment vertical) yaw and roll rotate about the same axis
and only their sum is observable. There the exact inverse returns roll = 0 and
puts the whole rotation into yaw (see ``angles_from_rotation``).
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

G0 = 9.80665
"""Standard gravity, m/s^2."""

SINGULAR_SIN_PITCH = 1e-6
"""Below this |sin(pitch)| the segment is treated as vertical."""


def rotation_from_angles(pitch, yaw, roll) -> np.ndarray:
    """Sensor-to-world (ENU) rotation matrices for the paper's angles.

    Accepts scalars or arrays of one shape S; returns S + (3, 3). The columns
    are the sensor's x, y, z axes expressed in the world frame.
    """
    p = np.asarray(pitch, dtype=float)
    y = np.asarray(yaw, dtype=float)
    r = np.asarray(roll, dtype=float)
    p, y, r = np.broadcast_arrays(p, y, r)
    sp, cp = np.sin(p), np.cos(p)
    sy, cy = np.sin(y), np.cos(y)
    sr, cr = np.sin(r), np.cos(r)
    # segment axis: bearing clockwise from north is -yaw
    x = np.stack([-sp * sy, sp * cy, -cp], axis=-1)
    # reference z: in the vertical plane through x, pointing downwards
    z0 = np.stack([cp * sy, -cp * cy, -sp], axis=-1)
    y0 = np.cross(z0, x)
    ys = cr[..., None] * y0 + sr[..., None] * z0
    zs = cr[..., None] * z0 - sr[..., None] * y0
    return np.stack([x, ys, zs], axis=-1)


def angles_from_rotation(R) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact inverse of ``rotation_from_angles``, valid in every orientation.

    Returns (pitch, yaw, roll) arrays of shape R.shape[:-2]. Where the segment
    is vertical (|sin pitch| < SINGULAR_SIN_PITCH) roll is 0 and yaw is taken
    from the sensor y axis, which then carries the whole rotation.
    """
    R = np.asarray(R, dtype=float)
    x = R[..., :, 0]
    yax = R[..., :, 1]
    # gravity direction in the sensor frame = R^T (0, 0, -1) = -(third row)
    gx, gy, gz = -R[..., 2, 0], -R[..., 2, 1], -R[..., 2, 2]
    pitch = np.arccos(np.clip(gx, -1.0, 1.0))
    sinp = np.hypot(gy, gz)
    yaw = np.arctan2(-x[..., 0], x[..., 1])
    roll = np.arctan2(gy, gz)
    vertical = sinp < SINGULAR_SIN_PITCH
    if np.any(vertical):
        # at the pole y0 = (cos yaw, sin yaw, 0); with roll 0 the y axis is y0
        yaw_v = np.arctan2(yax[..., 1], yax[..., 0])
        yaw = np.where(vertical, yaw_v, yaw)
        roll = np.where(vertical, 0.0, roll)
    return pitch, yaw, roll


def gravity_direction(R) -> np.ndarray:
    """The paper's unit gravity vector g in the sensor frame: R^T (0, 0, -1)."""
    R = np.asarray(R, dtype=float)
    return -R[..., 2, :]


def earth_field(inclination_rad: float, strength: float = 1.0) -> np.ndarray:
    """Earth magnetic field in ENU: north, dipping down by the inclination."""
    return strength * np.array([0.0, np.cos(inclination_rad), -np.sin(inclination_rad)])


def segment_direction(pitch, yaw) -> np.ndarray:
    """Unit vector of the segment axis (sensor x) in ENU from pitch and yaw."""
    p = np.asarray(pitch, dtype=float)
    y = np.asarray(yaw, dtype=float)
    return np.stack([-np.sin(p) * np.sin(y), np.sin(p) * np.cos(y), -np.cos(p)], axis=-1)


def rot_x(a) -> np.ndarray:
    """Rotation about x by angle a (array-broadcasting)."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def rot_y(a) -> np.ndarray:
    """Rotation about y by angle a (array-broadcasting)."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def forearm_rotation(R_upper, flexion, forearm_rot) -> np.ndarray:
    """Forearm sensor rotation from the upper arm's and the elbow's two angles.

    The elbow flexes about the upper-arm sensor's y axis (flexion > 0 moves the
    forearm towards the upper arm's -z, i.e. forwards with the arm hanging),
    then the forearm turns about its own x axis by ``forearm_rot``:
    ``R_forearm = R_upper @ Ry(flexion) @ Rx(forearm_rot)``.
    """
    return np.asarray(R_upper) @ rot_y(flexion) @ rot_x(forearm_rot)


def elbow_from_rotations(R_upper, R_forearm) -> tuple[np.ndarray, np.ndarray]:
    """Exact inverse of ``forearm_rotation``: (flexion, forearm rotation).

    Flexion is the angle between the two segment axes, in [0, pi]; forearm
    rotation is the residual turn about the forearm axis, in (-pi, pi]. At zero
    flexion the split is still exact because the flexion axis is fixed in the
    upper arm.
    """
    Rr = np.swapaxes(np.asarray(R_upper), -1, -2) @ np.asarray(R_forearm)
    # Rr = Ry(f) Rx(r): first column (cos f, 0, -sin f); second row (0, cos r, -sin r)
    flexion = np.arctan2(-Rr[..., 2, 0], Rr[..., 0, 0])
    forearm = np.arctan2(-Rr[..., 1, 2], Rr[..., 1, 1])
    return flexion, forearm


def rot_z(a) -> np.ndarray:
    """Rotation about z by angle a (array-broadcasting)."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def hand_rotation(R_forearm, flexion, deviation) -> np.ndarray:
    """Hand sensor rotation from the forearm's and the wrist's two angles.

    The wrist flexes about the forearm sensor's y axis (as the elbow: flexion > 0
    towards the forearm's -z), then deviates about the hand's own z axis
    (deviation > 0 turns the hand's x towards its y):
    ``R_hand = R_forearm @ Ry(flexion) @ Rz(deviation)``.
    """
    return np.asarray(R_forearm) @ rot_y(flexion) @ rot_z(deviation)


def wrist_from_rotations(R_forearm, R_hand) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of ``hand_rotation``: (flexion, deviation), from the hand's long axis
    (sensor x) seen in the forearm: flexion in (-pi, pi], deviation in [-pi/2, pi/2];
    a turn of the hand about its own long axis is not a wrist angle (ignored)."""
    Rr = np.swapaxes(np.asarray(R_forearm), -1, -2) @ np.asarray(R_hand)
    # Rr = Ry(f) Rz(d): first column (cos f cos d, sin d, -sin f cos d)
    flexion = np.arctan2(-Rr[..., 2, 0], Rr[..., 0, 0])
    deviation = np.arctan2(Rr[..., 1, 0], np.hypot(Rr[..., 0, 0], Rr[..., 2, 0]))
    return flexion, deviation


def quat_to_matrix(q) -> np.ndarray:
    """scipy's ``Rotation.from_quat(q).as_matrix()`` of quaternions (n, 4) (x, y, z, w): (n, 3, 3),
    the same numbers from the same operations (normalised first), without importing
    scipy.spatial (a quarter of a second of every ``wimu process``); a zero or non-finite
    norm goes to scipy (its error)."""
    q = np.asarray(q, dtype=float)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    norm = np.sqrt(x * x + y * y + z * z + w * w)
    if not np.all(norm > 0):  # zero (or NaN): scipy's own error
        from scipy.spatial.transform import Rotation
        return Rotation.from_quat(q).as_matrix()
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    out = np.empty((len(q), 3, 3))
    out[:, 0, 0] = x2 - y2 - z2 + w2
    out[:, 1, 0] = 2 * (xy + zw)
    out[:, 2, 0] = 2 * (xz - yw)
    out[:, 0, 1] = 2 * (xy - zw)
    out[:, 1, 1] = -x2 + y2 - z2 + w2
    out[:, 2, 1] = 2 * (yz + xw)
    out[:, 0, 2] = 2 * (xz + yw)
    out[:, 1, 2] = 2 * (yz - xw)
    out[:, 2, 2] = -x2 - y2 + z2 + w2
    return out


ORTHOGONAL_TOL = 1e-13
"""``matrix_to_quat`` converts itself only matrices with R R^T within this of the identity
(scipy orthogonalises what is not within 1e-12, so these it converts as they are)."""


def matrix_to_quat(R) -> np.ndarray:
    """scipy's ``Rotation.from_matrix(R).as_quat()`` of rotation matrices (n, 3, 3): (n, 4). When
    every matrix is a rotation to ``ORTHOGONAL_TOL`` (R R^T; determinant positive) scipy's
    conversion of those (Markley's: on the largest of the diagonal and the trace, then
    normalised) with the same operations; else scipy itself (it orthogonalises first)."""
    R = np.asarray(R, dtype=float)
    r00, r01, r02 = R[:, 0, 0], R[:, 0, 1], R[:, 0, 2]
    r10, r11, r12 = R[:, 1, 0], R[:, 1, 1], R[:, 1, 2]
    r20, r21, r22 = R[:, 2, 0], R[:, 2, 1], R[:, 2, 2]
    rows = ((r00, r01, r02), (r10, r11, r12), (r20, r21, r22))
    worst = np.zeros(len(R))
    for i in range(3):
        for j in range(i, 3):
            g = rows[i][0] * rows[j][0] + rows[i][1] * rows[j][1] + rows[i][2] * rows[j][2]
            worst = np.maximum(worst, np.abs(g - 1.0) if i == j else np.abs(g))
    det = r00 * (r11 * r22 - r12 * r21) - r01 * (r10 * r22 - r12 * r20) + r02 * (r10 * r21 - r11 * r20)
    if not (np.all(worst <= ORTHOGONAL_TOL) and np.all(det > 0.5)):
        from scipy.spatial.transform import Rotation
        return Rotation.from_matrix(R).as_quat()
    trace = r00 + r11 + r22
    choice = np.argmax(np.stack([r00, r11, r22, trace], axis=1), axis=1)
    cand = np.array([(1 - trace + 2 * r00, r10 + r01, r20 + r02, r21 - r12),
                     (r10 + r01, 1 - trace + 2 * r11, r21 + r12, r02 - r20),
                     (r20 + r02, r21 + r12, 1 - trace + 2 * r22, r10 - r01),
                     (r21 - r12, r02 - r20, r10 - r01, 1 + trace)])  # (case, component, n)
    q = cand[choice, :, np.arange(len(R))]
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    norm = np.sqrt(x * x + y * y + z * z + w * w)
    return q / norm[:, None]


def wrap_pi(a) -> np.ndarray:
    """Wrap angles to (-pi, pi] (ROS's ``angles::normalize_angle``: pi stays pi, -pi is pi).
    The one wrap of the package: ``wrap_angle`` is the same for one number."""
    a = np.asarray(a, dtype=float)
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


def wrap_angle(a: float) -> float:
    """``wrap_pi`` of one float (math, not numpy: per sample live), to (-pi, pi]: the same
    numbers (Python's float % and numpy's mod round alike)."""
    return math.pi - (math.pi - a) % (2.0 * math.pi)


# -- unit quaternions (x, y, z, w), scalar and in rows with the same numbers --------------------
# Written out, not by scipy's Rotation: one quaternion is turned per sample live, where
# Rotation takes 44 us against 0.7 us (2026-12-15, load 7); 72,000 rows 166 ms against 17-45 ms.

def rotate(q: Sequence[float], v: Sequence[float]) -> tuple[float, float, float]:
    """Rotate v by the unit quaternion q (x, y, z, w)."""
    x, y, z, w = q
    vx, vy, vz = v
    # t = 2 q_vec x v; v' = v + w t + q_vec x t
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx))


def rotate_rows(q: np.ndarray, v) -> np.ndarray:
    """``rotate`` on rows: q (n, 4) and v (3,) or (n, 3) -> (n, 3), the same numbers as
    ``rotate`` row by row (its operations column-wise)."""
    q = np.asarray(q, dtype=float)
    v = np.asarray(v, dtype=float)
    return np.stack(rotate(q.T, v.T), axis=1)


def turn_z(q: Sequence[float], angle: float) -> tuple[float, float, float, float]:
    """Rz(angle) (x) q: the quaternion (x, y, z, w) turned by ``angle`` (rad) about the
    world's vertical (a heading added)."""
    return _turned_z(q, math.sin(0.5 * angle), math.cos(0.5 * angle))


def turn_z_rows(q: np.ndarray, angle) -> np.ndarray:
    """``turn_z`` on rows: q (n, 4), one angle or one per row; the same numbers as ``turn_z``
    row by row (math's sin and cos of each angle)."""
    q = np.asarray(q, dtype=float)
    half = (0.5 * np.broadcast_to(np.asarray(angle, dtype=float), (len(q),))).tolist()
    s = np.fromiter(map(math.sin, half), float, len(half))
    c = np.fromiter(map(math.cos, half), float, len(half))
    return np.stack(_turned_z(q.T, s, c), axis=1)


def turn_z_wxyz_rows(q: np.ndarray, angle: float) -> np.ndarray:
    """``turn_z_rows`` of rows in (w, x, y, z) order (VQF's) by one angle: the same numbers."""
    q = np.asarray(q, dtype=float)
    x, y, z, w = _turned_z((q[:, 1], q[:, 2], q[:, 3], q[:, 0]), math.sin(0.5 * angle), math.cos(0.5 * angle))
    return np.stack([w, x, y, z], axis=1)


def slerp(q0: Sequence[float], q1: Sequence[float], f: float) -> tuple[float, float, float, float]:
    """The unit quaternion (x, y, z, w) a fraction f (0..1) of the way from q0 to q1 along the
    shorter arc (spherical linear interpolation; the sign of q1 does not matter)."""
    return _slerped(q0, q1, f, _slerp_weights)


def slerp_rows(q0: np.ndarray, q1: np.ndarray, f) -> np.ndarray:
    """``slerp`` on rows: q0, q1 (n, 4), f (n,); the same numbers as ``slerp`` row by row
    (its operations column-wise, math's atan2 and sin of each row)."""
    q0, q1 = np.asarray(q0, dtype=float), np.asarray(q1, dtype=float)

    def weights(f, s, c):
        w = list(map(_slerp_weights, np.broadcast_to(np.asarray(f, dtype=float), (len(q0),)).tolist(),
                     s.tolist(), c.tolist()))
        return (np.fromiter((x[0] for x in w), float, len(w)), np.fromiter((x[1] for x in w), float, len(w)))
    return np.stack(_slerped(q0.T, q1.T, f, weights), axis=1)


def _slerp_weights(f: float, s: float, c: float) -> tuple[float, float]:
    """slerp's weights of q0 and q1 for an arc whose angle has sine s and cosine c (c >= 0)."""
    if s < 1e-12:  # (the same rotation to the last digits: the straight line)
        return 1.0 - f, f
    th = math.atan2(s, c)
    return math.sin((1.0 - f) * th) / s, math.sin(f * th) / s


def _slerped(q0, q1, f, weights) -> tuple:
    """slerp written once, for numbers or columns: q1 turned to q0's side, the angle between
    them from its cosine (the dot product) and sine (the part of q1 across q0)."""
    x0, y0, z0, w0 = q0
    x1, y1, z1, w1 = q1
    d = x0 * x1 + y0 * y1 + z0 * z1 + w0 * w1
    sg = np.copysign(1.0, d) if isinstance(d, np.ndarray) else math.copysign(1.0, d)
    x1, y1, z1, w1, c = sg * x1, sg * y1, sg * z1, sg * w1, sg * d
    ex, ey, ez, ew = x1 - c * x0, y1 - c * y0, z1 - c * z0, w1 - c * w0
    s = ex * ex + ey * ey + ez * ez + ew * ew
    s = np.sqrt(s) if isinstance(s, np.ndarray) else math.sqrt(s)
    a, b = weights(f, s, c)
    return (a * x0 + b * x1, a * y0 + b * y1, a * z0 + b * z1, a * w0 + b * w1)


def _turned_z(q, s, c) -> tuple:
    """Rz (x) q for Rz = (0, 0, s, c): the product written once, for numbers or columns."""
    x, y, z, w = q
    return (c * x - s * y, c * y + s * x, c * z + s * w, c * w - s * z)
