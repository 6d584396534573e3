"""Homography decomposition (ours vs OpenCV), solution selection and plane-fixed refinement."""

import cv2
import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from uavtrack.core.homography import (decompose, homography_from_motion, normalize, refine_planar_pose,
                                      relative_pose_information, select)
from uavtrack.frames import rotation_angle, so3_exp

small = st.floats(-0.2, 0.2)


def _case(wx, wy, wz, tx, ty, tz, nx, ny, rng_seed=0):
    R = so3_exp([wx, wy, wz])
    n = np.array([nx, ny, 1.0])
    n /= np.linalg.norm(n)
    t = np.array([tx, ty, tz])
    x1 = np.random.default_rng(rng_seed).uniform(-0.6, 0.6, (60, 2))
    return R, t, n, x1


@settings(max_examples=150, deadline=None)
@given(small, small, small, small, small, st.floats(-0.1, 0.1), st.floats(-0.3, 0.3), st.floats(-0.3, 0.3),
       st.floats(0.2, 5.0))
def test_decomposition_matches_opencv_and_contains_the_truth(wx, wy, wz, tx, ty, tz, nx, ny, scale):
    R, t, n, x1 = _case(wx, wy, wz, tx, ty, tz, nx, ny)
    assume(np.linalg.norm(t) > 1e-3)
    H = normalize(homography_from_motion(R, t, n) * scale, x1)
    # near-degenerate configurations (t almost parallel to n: two singular values of H coincide)
    # are ill-conditioned for every SVD-based decomposition; they are excluded here
    sv = np.linalg.svd(H, compute_uv=False)
    assume(min(sv[0] - sv[1], sv[1] - sv[2]) > 1e-2)
    ours = decompose(H)
    # the normal and t/d are determined to ~ eps / |t| (small translations are ill-conditioned)
    tol = max(1e-6, 1e-7 / np.linalg.norm(t))
    k, Rs, ts, ns = cv2.decomposeHomographyMat(H, np.eye(3))
    assert len(ours) == 4
    # OpenCV's decomposition (Malis & Vargas) returns NaN in some non-degenerate cases, e.g.
    # t = (0, 0.195, 0) with n tilted 14 deg about y: compare only where it gives an answer
    finite = k == 4 and all(np.all(np.isfinite(a)) for a in (*Rs, *ts, *ns))
    for s in ours if finite else []:  # every one of our solutions is one of OpenCV's
        assert min(np.abs(s.R - Rc).max() + np.abs(s.t_over_d - tc.ravel()).max() + np.abs(s.n - nc.ravel()).max()
                   for Rc, tc, nc in zip(Rs, ts, ns)) < tol
    best = select(ours, x1, n_prior=n)
    assert best is not None
    assert rotation_angle(best.R.T @ R) < tol and np.allclose(best.t_over_d, t, atol=tol)
    assert np.allclose(best.n, n, atol=tol)


def test_visibility_rejects_solutions_behind_the_camera():
    R, t, n, x1 = _case(0.01, 0.02, 0.1, 0.1, 0.05, 0.02, 0.0, 0.0)
    sols = decompose(normalize(homography_from_motion(R, t, n), x1))
    X1 = np.column_stack([x1, np.ones(len(x1))])
    front = [s for s in sols if np.all(X1 @ s.n > 0)]
    assert 1 <= len(front) <= 2  # the sign-flipped twins of each pair are behind the camera
    assert any(np.allclose(s.n, n, atol=1e-9) for s in front)


def test_plane_fixed_refinement_recovers_the_motion_and_its_information():
    rng = np.random.default_rng(3)
    R, t, n, x1 = _case(0.02, -0.01, 0.05, 0.08, -0.03, 0.01, 0.05, -0.02)
    d = 1.7
    X1 = np.column_stack([x1, np.ones(len(x1))]) * (d / (np.column_stack([x1, np.ones(len(x1))]) @ n))[:, None]
    X2 = X1 @ R.T + t * d
    x2 = X2[:, :2] / X2[:, 2:3]
    R0, t0 = so3_exp([0.01, 0.01, -0.01]) @ R, t * d + 0.01
    R_, t_, rms = refine_planar_pose(x1, x2, R0, t0, n, d)
    assert rotation_angle(R_.T @ R) < 1e-9 and np.allclose(t_, t * d, atol=1e-9) and rms < 1e-12
    # Monte Carlo: error covariance matches the inverse information
    sig = 2e-4
    errs = []
    for _ in range(200):
        x2n = x2 + rng.normal(0, sig, x2.shape)
        R_, t_, _ = refine_planar_pose(x1, x2n, R, t * d, n, d)
        errs.append(-R_.T @ t_ - (-R.T @ t * d))
    C = np.linalg.inv(relative_pose_information(x1, x2, R, t * d, n, d, sig))
    ratio = np.mean(np.sum(np.array(errs) ** 2, axis=1)) / np.trace(C[3:, 3:])
    assert 0.75 < ratio < 1.3


def test_robust_homography_on_normalised_points_keeps_the_inliers():
    """MAGSAC++ on raw normalised coordinates (1 px = 1/420) returned wrong models with few inliers;
    the adapter scales the points so the threshold is one unit. Reference: the true homography."""
    from uavtrack.adapters.opencv import find_homography

    rng = np.random.default_rng(7)
    fx = 420.0
    worst = 1.0
    for trial in range(20):
        R = so3_exp(rng.normal(0, 0.03, 3))
        H = R + np.outer(rng.normal(0, 0.05, 3), [0.0, 0.0, 1.0])
        x1 = rng.uniform(-0.7, 0.7, (140, 2))
        p = np.column_stack([x1, np.ones(140)]) @ H.T
        x2 = p[:, :2] / p[:, 2:] + rng.normal(0, 0.25 / fx, (140, 2))
        out = rng.random(140) < 0.1
        x2[out] += rng.uniform(-20, 20, (out.sum(), 2)) / fx
        Hf, inl = find_homography(x1, x2, 1.0 / fx)
        assert Hf is not None
        pf = np.column_stack([x1, np.ones(140)]) @ Hf.T
        err = np.linalg.norm(pf[:, :2] / pf[:, 2:] - p[:, :2] / p[:, 2:], axis=1) * fx
        assert np.median(err[~out]) < 0.2  # px, against the noise-free transfer
        worst = min(worst, float(np.mean(inl[~out])))
    assert worst > 0.9


def test_tilt_prior_pins_the_tilt_and_leaves_the_heading_to_the_points():
    """With the plane normal in camera 2 given (and tight), the refined motion's tilt follows it
    even from biased points, while its heading (rotation about the normal) stays the points'."""
    rng = np.random.default_rng(5)
    R, t, n, x1 = _case(0.01, -0.02, 0.3, 0.05, 0.02, -0.1, 0.0, 0.0)
    d = 1.2
    X1h = np.column_stack([x1, np.ones(len(x1))])
    X2 = (X1h * (d / (X1h @ n))[:, None]) @ R.T + t * d
    x2 = X2[:, :2] / X2[:, 2:3] + rng.normal(0, 3e-4, (len(x1), 2))
    n2 = R @ n
    # a prior tilted by 0.2 deg about the camera x axis: the result tilts with it
    n2_biased = so3_exp([np.radians(0.2), 0.0, 0.0]) @ n2
    R_f, _, _ = refine_planar_pose(x1, x2, R, t * d, n, d)
    R_p, _, _ = refine_planar_pose(x1, x2, R, t * d, n, d, n2_prior=n2_biased, sigma_px=3e-4,
                                   sigma_tilt=np.radians(0.001))
    tilt = lambda Rm: np.degrees(np.arccos(np.clip((Rm @ n) @ n2_biased, -1, 1)))
    assert tilt(R_p) < 0.005 < tilt(R_f)
    yaw = lambda Rm: np.degrees(np.arctan2(Rm[1, 0], Rm[0, 0]))
    assert abs(yaw(R_p) - yaw(R)) < 0.05 and abs(yaw(R_f) - yaw(R)) < 0.05
