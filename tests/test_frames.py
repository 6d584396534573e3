"""Rigid-transform helpers: round trips and reference values."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from uavtrack import frames as F

angle = st.floats(-np.pi + 1e-3, np.pi - 1e-3)


@settings(max_examples=200, deadline=None)
@given(angle, st.floats(-1.5, 1.5), angle)
def test_rpy_round_trip(roll, pitch, yaw):
    R = F.R_from_rpy(roll, pitch, yaw)
    assert F.is_rotation(R)
    assert np.allclose(F.R_from_rpy(*F.rpy_from_R(R)), R, atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(angle, st.floats(-1.5, 1.5), angle)
def test_quaternion_round_trip(roll, pitch, yaw):
    R = F.R_from_rpy(roll, pitch, yaw)
    q = F.quat_xyzw_from_R(R)
    assert abs(np.linalg.norm(q) - 1) < 1e-12 and q[3] >= 0
    assert np.allclose(F.R_from_quat_xyzw(q), R, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(-3, 3))
def test_so3_exp_log(x, y, z):
    w = np.array([x, y, z])
    if np.linalg.norm(w) >= np.pi - 1e-3:
        w = w / np.linalg.norm(w) * (np.pi - 1e-3)
    assert np.allclose(F.so3_log(F.so3_exp(w)), w, atol=1e-8)


def test_reference_values():
    # 90 deg yaw: body x axis points along world y
    R = F.R_from_rpy(0, 0, np.pi / 2)
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(F.quat_xyzw_from_R(R), [0, 0, np.sqrt(0.5), np.sqrt(0.5)])
    T_a_b = F.make_T(R, [1.0, 2.0, 3.0])
    assert np.allclose(F.transform_points(T_a_b, [[1.0, 0, 0]]), [[1.0, 3.0, 3.0]])
    assert np.allclose(F.invert_T(T_a_b) @ T_a_b, np.eye(4))


def test_look_at_points_the_optical_axis():
    R = F.look_at([0, 0, 3], [0, 0, 0], up=[0, 1, 0])
    assert F.is_rotation(R)
    assert np.allclose(R[:, 2], [0, 0, -1])


def test_batch_pose_conversion_matches_the_scalar_one() -> None:
    import numpy as np

    from uavtrack.frames import R_from_quat_xyzw, T_from_pq_batch, make_T

    rng = np.random.default_rng(12)
    q = rng.normal(size=(50, 4))
    p = rng.normal(size=(50, 3))
    T = T_from_pq_batch(p, q)
    assert np.allclose(T, np.array([make_T(R_from_quat_xyzw(qi), pi) for qi, pi in zip(q, p)]), atol=1e-12)
