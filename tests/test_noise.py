"""Noise and consistency estimated from the data: variance factors, residual correlation, the
common-mode terms of a fit, and the NEES consistency test (uavtrack/core/noise.py, metrics)."""

from __future__ import annotations

import numpy as np
import pytest

from uavtrack.core.metrics import autocorrelation_time, nees_test
from uavtrack.core.noise import ResidualCorrelation, VarianceFactors
from uavtrack.core.rigidfit import Observation, common_mode_terms, redundancy_numbers, refine_pose
from uavtrack.fusion.contract import FusionPolicy, PolicyState
from uavtrack.frames import make_T, so3_exp, so3_log, transform_points
from uavtrack.rig import load_rig


def test_variance_factors_find_the_true_scale() -> None:
    """Residual chi2 drawn for noise 2.5 sigma (variance factor 6.25) with 3 cameras: the factor
    converges there from its prior 1."""
    rng = np.random.default_rng(0)
    vf = VarianceFactors(3)  # (its floor 1 is below the truth here)
    n = np.array([4, 4, 3])
    red = 2 * n.sum() - 6
    for _ in range(2000):
        dof = 2 * n * red / (2 * n.sum())
        vf.update(np.arange(3), 6.25 * rng.chisquare(dof), n)
    assert vf.factor == pytest.approx(6.25, rel=0.1)


def test_variance_components_separate_a_factor_from_a_floor() -> None:
    """Errors drawn with covariance 1.5 C_d + 0.04 px^2 I, C_d's sigma from 0.05 to 0.8 px as a
    detector's model gives them: the factor and the floor converge there (each observation
    whitened by the current estimate, redundancy 2: the errors seen in full)."""
    rng = np.random.default_rng(2)
    vf = VarianceFactors(2, window=3000.0)
    for _ in range(3000):
        sd = rng.uniform(0.05, 0.8, size=8)
        cam = np.repeat([0, 1], 4)
        Cd = sd[:, None, None] ** 2 * np.eye(2)
        F = np.broadcast_to(np.eye(2), (8, 2, 2))
        true_sd = np.sqrt(1.5 * sd**2 + 0.04)
        e = rng.normal(size=(8, 2)) * true_sd[:, None]
        a, b = vf.factor[cam], vf.floor_px2[cam]
        C = a[:, None, None] * Cd + b[:, None, None] * F
        chi2 = np.einsum("na,nab,nb->n", e, np.linalg.inv(C), e)
        Ci = np.linalg.inv(C)
        vf.update_observations(cam, chi2, np.full(8, 2.0), 0.5 * np.einsum("nab,nba->n", Ci, Cd),
                               0.5 * np.einsum("nab,nba->n", Ci, F))
    assert vf.factor == pytest.approx(1.5, rel=0.1)
    assert vf.floor_px2 == pytest.approx(0.04, rel=0.15)


def test_redundancy_numbers_are_each_observations_expected_chi2() -> None:
    """Three cameras, one four times more precise: the redundancy numbers sum to 2K - 6, the precise
    camera's are the smallest (the fit leans on it), and each is the mean chi2 of its residual
    over noise draws refitted (Monte Carlo, 400 fits)."""
    rig = load_rig()
    X = rig.vehicle.marker_positions_body
    T = make_T(so3_exp(np.array([0.05, -0.03, 0.4])), np.array([0.3, -0.2, 1.2]))
    rng = np.random.default_rng(4)
    sig = [0.4 / 460, 0.4 / 460, 0.1 / 460]
    clean = []
    for cam, s in zip(rig.cameras, sig):
        pc = transform_points(cam.T_cam_parent @ T, X)
        clean.append(Observation(cam.T_cam_parent, np.arange(len(X)), pc[:, :2] / pc[:, 2:3],
                                 np.tile(np.eye(2) * s**2, (len(X), 1, 1))))
    _, cov, _ = refine_pose(T, X, clean)
    red = redundancy_numbers(T, X, clean, cov)
    K = 3 * len(X)
    assert red.sum() == pytest.approx(2 * K - 6, rel=1e-9)
    n = len(X)
    assert red[2 * n:].max() < red[:2 * n].min()
    chi2 = np.zeros(K)
    for _ in range(400):
        noisy = [Observation(o.T_cam_world, o.marker_idx, o.xy + rng.normal(size=o.xy.shape) * s, o.cov)
                 for o, s in zip(clean, sig)]
        Tf, _, _ = refine_pose(T, X, noisy)
        pw = transform_points(Tf, X)
        k = 0
        for o, s in zip(noisy, sig):
            pc = transform_points(o.T_cam_world, pw)
            chi2[k:k + n] += np.sum((pc[:, :2] / pc[:, 2:3] - o.xy) ** 2, axis=1) / s**2
            k += n
    assert chi2 / 400 == pytest.approx(red, abs=0.25)


def test_residual_correlation_time_of_an_ar1_process() -> None:
    """Residuals following r_t = 0.8 r_(t-1) + w: rho 0.8, tau (1 + rho) / (1 - rho) = 9."""
    rng = np.random.default_rng(1)
    rc = ResidualCorrelation(window=1e6)
    r = rng.normal(size=(6, 2))
    keys = [(c, m) for c in range(2) for m in range(3)]
    for _ in range(3000):
        r = 0.8 * r + np.sqrt(1 - 0.64) * rng.normal(size=(6, 2))
        rc.update(keys, r)
    assert rc.rho == pytest.approx(0.8, abs=0.03)
    assert rc.tau == pytest.approx(9.0, rel=0.15)
    # the autocorrelation time of the metrics agrees on the same kind of series
    x = np.zeros(20000)
    for k in range(1, len(x)):
        x[k] = 0.8 * x[k - 1] + rng.normal()
    assert autocorrelation_time(x) == pytest.approx(9.0, rel=0.15)


def test_common_mode_terms_predict_the_pose_change_of_a_shared_shift() -> None:
    """Shifting every observation of one camera by delta moves the refitted pose by B delta (to
    first order) and leaves a mean residual Q delta in that camera."""
    rig = load_rig()
    X = rig.vehicle.marker_positions_body
    T = make_T(so3_exp(np.array([0.05, -0.03, 0.4])), np.array([0.3, -0.2, 1.2]))
    obs = []
    for cam in rig.cameras:
        pc = transform_points(cam.T_cam_parent @ T, X)
        obs.append(Observation(cam.T_cam_parent, np.arange(len(X)), pc[:, :2] / pc[:, 2:3],
                               np.tile(np.eye(2) * (0.2 / 460) ** 2, (len(X), 1, 1))))
    T0, cov, _ = refine_pose(T, X, obs)
    B, Q, W = common_mode_terms(T0, X, obs, cov)
    delta = np.array([0.4, -0.3]) / 460
    shifted = [obs[0].__class__(obs[0].T_cam_world, obs[0].marker_idx, obs[0].xy + delta, obs[0].cov)] + obs[1:]
    T1, _, _ = refine_pose(T, X, shifted)
    d = np.r_[so3_log(T1[:3, :3] @ T0[:3, :3].T), T1[:3, 3] - T0[:3, 3]]
    assert d == pytest.approx(B[0] @ delta, rel=0.02, abs=1e-7)
    pc = transform_points(shifted[0].T_cam_world @ T1, X)
    rbar = np.mean(pc[:, :2] / pc[:, 2:3] - shifted[0].xy, axis=0)
    assert rbar == pytest.approx(Q[0] @ delta, rel=0.02, abs=1e-9)
    assert np.all(np.linalg.eigvalsh(W[0]) > 0)


def test_nees_test_passes_white_chi2_and_flags_an_overconfident_run() -> None:
    rng = np.random.default_rng(2)
    ok = nees_test(rng.chisquare(3, 3000))
    assert ok["consistent"] and ok["within_bounds"] and ok["tau"] == pytest.approx(1.0, abs=0.2)
    bad = nees_test(4.0 * rng.chisquare(3, 3000))
    assert not bad["consistent"] and not bad["within_bounds"]
    # correlated errors: the same mean, far fewer effective samples, wider bounds
    e = np.zeros((3000, 3))
    for k in range(1, len(e)):
        e[k] = 0.95 * e[k - 1] + np.sqrt(1 - 0.95**2) * rng.normal(size=3)
    corr = nees_test(np.sum(e**2, 1))
    assert corr["n_eff"] < 300 and corr["bounds"][1] - corr["bounds"][0] > 3 * (ok["bounds"][1] - ok["bounds"][0])


def test_rig_poses_can_be_fused_with_their_measured_correlation_time() -> None:
    pol = PolicyState(FusionPolicy(rig_cov_inflation=None, rig_cov_inflation_rot=None))
    cov = np.diag([1e-6] * 3 + [1e-6] * 3)
    assert pol.rig_cov(cov, 12.0) == pytest.approx(12.0 * cov)
    assert pol.rig_cov(cov, float("nan")) == pytest.approx(cov)
    fixed = PolicyState(FusionPolicy(rig_cov_inflation=5.0, rig_cov_inflation_rot=100.0))
    assert np.diag(fixed.rig_cov(cov, 12.0)) == pytest.approx([1e-4] * 3 + [5e-6] * 3)


def test_a_noise_that_is_a_multiple_of_the_model_is_found_whatever_its_size() -> None:
    """Errors 4x the detector's variance: the factor converges to 4 with no floor, the prior
    weighing as ``prior_dof`` observations at any factor (it weighed ~a^2 times more and pulled a
    factor of 4 to 3.76, the floor taking the rest)."""
    rng = np.random.default_rng(0)
    vf = VarianceFactors(1)
    for _ in range(3000):
        K = 12
        sd2 = rng.uniform(0.01, 0.3, K)  # the detector's variances [px^2], isotropic
        cur = vf.factor[0] * sd2 + vf.floor_px2[0]
        alpha, beta = sd2 / cur, 1.0 / cur
        r = np.full(K, (2 * K - 6) / K)
        chi2 = r * 4.0 * alpha * rng.chisquare(2, K) / 2  # E = r (4 alpha): the residuals' share
        vf.update_observations(np.zeros(K, int), chi2, r, alpha, beta)
    assert vf.factor[0] == pytest.approx(4.0, rel=0.02)
    assert np.sqrt(vf.floor_px2[0]) < 0.03
