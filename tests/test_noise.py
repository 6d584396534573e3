"""Noise and consistency estimated from the data: variance factors, residual correlation, the
common-mode terms of a fit, and the NEES consistency test (uavtrack/core/noise.py, metrics)."""

from __future__ import annotations

import numpy as np
import pytest

from uavtrack.core.metrics import autocorrelation_time, nees_test
from uavtrack.core.noise import ResidualCorrelation, VarianceFactors
from uavtrack.core.rigidfit import Observation, common_mode_terms, refine_pose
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
