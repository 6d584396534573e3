"""Rigid transforms with the frames in the names (see docs/frames.md).

Convention (pytransform3d style): ``T_a_b`` is a 4x4 homogeneous transform that maps
points expressed in frame ``b`` into frame ``a`` (``p_a = T_a_b @ p_b``); it is also the
pose of frame ``b`` in frame ``a``. ``R_a_b`` is its 3x3 rotation, ``t_a_b`` (``p_a_b``)
its translation: the origin of ``b`` expressed in ``a``. Composition chains the inner
names: ``T_a_c = T_a_b @ T_b_c``.

Quaternions are stored ``(x, y, z, w)`` as Foxglove and ROS do, Hamilton convention.
Euler angles are roll/pitch/yaw, intrinsic Z-Y'-X'' (``R = Rz(yaw) Ry(pitch) Rx(roll)``).

All functions are pure numpy.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def make_T(R_a_b: ArrayLike, t_a_b: ArrayLike) -> Array:
    """Build ``T_a_b`` (4, 4) from a rotation (3, 3) and a translation (3,)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R_a_b, dtype=float)
    T[:3, 3] = np.asarray(t_a_b, dtype=float)
    return T


def invert_T(T_a_b: ArrayLike) -> Array:
    """Return ``T_b_a`` given ``T_a_b`` (4, 4), using the rigid structure (no general inverse)."""
    T_a_b = np.asarray(T_a_b, dtype=float)
    R = T_a_b[:3, :3]
    t = T_a_b[:3, 3]
    return make_T(R.T, -R.T @ t)


def transform_points(T_a_b: ArrayLike, p_b: ArrayLike) -> Array:
    """Map points (N, 3) from frame b to frame a."""
    T_a_b = np.asarray(T_a_b, dtype=float)
    p_b = np.asarray(p_b, dtype=float)
    return p_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def skew(v: ArrayLike) -> Array:
    """Cross-product matrix [v]x (3, 3) such that ``skew(a) @ b == cross(a, b)``."""
    x, y, z = np.asarray(v, dtype=float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def skew_stack(v: Array) -> Array:
    """Cross-product matrices (N, 3, 3) of vectors (N, 3)."""
    S = np.zeros((len(v), 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return S


def rot_x(a: float) -> Array:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> Array:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> Array:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def R_from_rpy(roll: float, pitch: float, yaw: float) -> Array:
    """Rotation (3, 3) from roll, pitch, yaw [rad]: ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def rpy_from_R(R: ArrayLike) -> Array:
    """Roll, pitch, yaw [rad] (3,) of a rotation (3, 3); inverse of :func:`R_from_rpy`."""
    R = np.asarray(R, dtype=float)
    pitch = np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))
    roll = np.arctan2(R[2, 1], R[2, 2])
    yaw = np.arctan2(R[1, 0], R[0, 0])
    return np.array([roll, pitch, yaw])


def quat_xyzw_from_R(R: ArrayLike) -> Array:
    """Unit quaternion (x, y, z, w) with w >= 0 from a rotation matrix (3, 3) (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s])
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array([(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array([(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s])
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def R_from_quat_xyzw(q: ArrayLike) -> Array:
    """Rotation matrix (3, 3) from a quaternion (x, y, z, w) (normalised first)."""
    return R_from_quat_xyzw_batch(np.asarray(q, dtype=float)[None])[0]


def R_from_quat_xyzw_batch(q: ArrayLike) -> Array:
    """Rotation matrices (N, 3, 3) from quaternions (N, 4) (x, y, z, w; normalised first)."""
    q = np.asarray(q, float)
    x, y, z, w = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    R = np.empty((len(q), 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - z * w)
    R[:, 0, 2] = 2 * (x * z + y * w)
    R[:, 1, 0] = 2 * (x * y + z * w)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - x * w)
    R[:, 2, 0] = 2 * (x * z - y * w)
    R[:, 2, 1] = 2 * (y * z + x * w)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def T_from_pq_batch(p: ArrayLike, q: ArrayLike) -> Array:
    """Transforms (N, 4, 4) from positions (N, 3) and quaternions (N, 4) (x, y, z, w; normalised
    here): :func:`R_from_quat_xyzw_batch` + :func:`make_T`, vectorised."""
    R = R_from_quat_xyzw_batch(q)
    T = np.zeros((len(R), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = np.asarray(p, float)
    T[:, 3, 3] = 1.0
    return T


def so3_exp(w: ArrayLike) -> Array:
    """Rotation (3, 3) = exp([w]x) for a rotation vector w (3,) [rad] (Rodrigues)."""
    w = np.asarray(w, dtype=float)
    th = np.linalg.norm(w)
    K = skew(w)
    if th < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K


def so3_log(R: ArrayLike) -> Array:
    """Rotation vector (3,) [rad] of a rotation (3, 3); inverse of :func:`so3_exp` for angles < pi."""
    R = np.asarray(R, dtype=float)
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(c)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-6:
        return 0.5 * v
    if np.pi - th < 1e-4:
        # near pi: take the axis from the symmetric part
        A = (R + np.eye(3)) / 2.0
        axis = A[:, int(np.argmax(np.diag(A)))]
        axis = axis / np.linalg.norm(axis)
        return th * axis
    return th / (2.0 * np.sin(th)) * v


def rotation_angle(R: ArrayLike) -> float:
    """Angle [rad] of a rotation (3, 3)."""
    return float(np.linalg.norm(so3_log(R)))


def is_rotation(R: ArrayLike, tol: float = 1e-6) -> bool:
    """True if R (3, 3) is orthonormal with determinant +1 within ``tol``."""
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        return False
    return bool(np.allclose(R.T @ R, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1.0) < tol)


def look_at(position: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> Array:
    """``R_world_cam`` (3, 3) for an OpenCV camera (x right, y down, z forward) at ``position``
    looking at ``target`` with ``up`` roughly up in the image."""
    z = np.asarray(target, float) - np.asarray(position, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])
