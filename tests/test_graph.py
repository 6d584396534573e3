"""The two fusion back ends: gtsam fixed-lag smoother vs the filterpy EKF, on synthetic data with a
known truth (fast, no rendering) and on a rendered log."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, strategies as st

from sim.imu import ImuModel
from sim.scenarios import load_scenario
from uavtrack.adapters.gtsam_backend import PoseGraph, cov_gtsam_from_world, cov_world_from_gtsam
from uavtrack.frames import R_from_rpy, make_T, so3_exp, so3_log
from uavtrack.fusion import FusionPolicy
from uavtrack.fusion.ekf import PoseEkf
from uavtrack.pipeline import run_log


@given(st.floats(-3, 3), st.floats(-1.2, 1.2), st.floats(-3, 3))
def test_covariance_conversion_round_trip(a: float, b: float, c: float) -> None:
    R = R_from_rpy(a, b, c)
    A = np.random.default_rng(0).normal(size=(6, 6))
    C = A @ A.T
    G = cov_gtsam_from_world(C, R)
    assert np.allclose(cov_world_from_gtsam(G, R), C)
    # a world rotation error dtheta is the body-frame error R^T dtheta
    w = np.array([0.01, -0.02, 0.03])
    assert np.isclose(w @ np.linalg.inv(C[:3, :3]) @ w, (R.T @ w) @ np.linalg.inv(G[:3, :3]) @ (R.T @ w))


def synthetic(seconds: float, rng: np.random.Generator, sigma_p: float = 1e-3, sigma_r: float = 2e-3):
    """IMU at 200 Hz and noisy rig poses at 30 Hz along the cruise trajectory (white noise with the
    stated covariance, so a consistent back end has NEES ~ 3 per part)."""
    sc = load_scenario("cruise", duration=seconds)
    t_imu = np.arange(0, seconds, 0.005)
    s = sc.trajectory.sample(t_imu)
    gyro, accel = ImuModel(sc.noise, rng).measure(s, 0.005)
    t_cam = np.arange(0, seconds, 1 / 30)
    c = sc.trajectory.sample(t_cam)
    cov = np.diag([sigma_r**2] * 3 + [sigma_p**2] * 3)
    meas = []
    for i, t in enumerate(t_cam):
        R = so3_exp(rng.normal(0, sigma_r, 3)) @ c.R_world_body[i]
        p = c.p_world_body[i] + rng.normal(0, sigma_p, 3)
        meas.append((int(round(t * 1e9)), make_T(R, p), make_T(c.R_world_body[i], c.p_world_body[i])))
    return [(int(round(t * 1e9)), gyro[i], accel[i]) for i, t in enumerate(t_imu)], meas, cov


def run_backend(fu, imu, meas, cov):
    out, j = [], 0
    for t, T, Tt in meas:
        while j < len(imu) and imu[j][0] <= t + 40_000_000:  # IMU buffered ahead, as in a log
            fu.add_imu(*imu[j])
            j += 1
        fu.update_pose(t, T, cov)
        out.append((fu.predict(t), Tt))
    return out


def nees(res):
    r, p = [], []
    for e, Tt in res:
        dth = so3_log(Tt[:3, :3] @ e.T_world_body[:3, :3].T)
        dp = Tt[:3, 3] - e.T_world_body[:3, 3]
        r.append(dth @ np.linalg.solve(e.cov[:3, :3], dth))
        p.append(dp @ np.linalg.solve(e.cov[3:, 3:], dp))
    return float(np.mean(r)), float(np.mean(p))


@pytest.fixture(scope="module")
def both():
    rng = np.random.default_rng(21)
    imu, meas, cov = synthetic(20.0, rng)
    # white synthetic noise: no inflation (the defaults model the rendered rig's correlated errors)
    return (run_backend(PoseEkf(FusionPolicy(rig_cov_inflation=1.0, rig_cov_inflation_rot=1.0)), imu, meas, cov)[60:],
            run_backend(PoseGraph(policy=FusionPolicy(rig_cov_inflation=1.0, rig_cov_inflation_rot=1.0)), imu, meas, cov)[60:],
            meas)


def test_backends_agree_within_their_covariances(both) -> None:
    ekf, graph, _ = both
    d2 = []
    for (a, _), (b, _) in zip(ekf, graph):
        d = np.r_[so3_log(b.T_world_body[:3, :3] @ a.T_world_body[:3, :3].T), b.T_world_body[:3, 3] - a.T_world_body[:3, 3]]
        d2.append(d @ np.linalg.solve(a.cov + b.cov, d))
    assert np.mean(d2) < 6.0 and np.percentile(d2, 99) < 22.5  # chi-square 6 dof: mean 6, 99.9 % 22.5


def test_both_beat_the_rig_and_are_consistent(both) -> None:
    ekf, graph, meas = both
    rig = np.array([np.linalg.norm(T[:3, 3] - Tt[:3, 3]) for _, T, Tt in meas[60:]])
    for res in (ekf, graph):
        e = np.array([np.linalg.norm(x.T_world_body[:3, 3] - Tt[:3, 3]) for x, Tt in res])
        assert np.sqrt(np.mean(e**2)) < 0.8 * np.sqrt(np.mean(rig**2))
        r, p = nees(res)
        assert 1.0 < r < 6.0 and 1.0 < p < 6.0, (r, p)  # white rig noise: consistent (3 expected)


def test_graph_memory_is_bounded_by_the_lag() -> None:
    rng = np.random.default_rng(5)
    imu, meas, cov = synthetic(12.0, rng)
    g = PoseGraph()
    sizes = []
    j = 0
    for i, (t, T, _) in enumerate(meas):
        while j < len(imu) and imu[j][0] <= t:
            g.add_imu(*imu[j])
            j += 1
        g.update_pose(t, T, cov)
        if i % 30 == 0:
            sizes.append(g.smoother.getFactors().nrFactors())
    assert max(sizes[4:]) <= 1.3 * min(sizes[4:])  # flat after the window fills
    assert len(g.node_t) <= 40


def test_bad_measurements_are_rejected_with_a_diagnostic() -> None:
    rng = np.random.default_rng(9)
    imu, meas, cov = synthetic(3.0, rng)
    for fu in (PoseEkf(), PoseGraph()):
        run_backend(fu, imu, meas[:60], cov)
        t, T, _ = meas[60]
        bad = T.copy()
        bad[0, 3] = np.nan
        assert fu.update_pose(t, bad, cov) == "invalid"
        assert fu.update_pose(t, T, np.zeros((6, 6))) == "invalid"  # singular covariance
        far = T.copy()
        far[:3, 3] += 0.5
        assert fu.update_pose(t, far, cov) == "gated"
        assert fu.update_pose(meas[10][0], T, cov) == "late"  # out of order
        assert fu.counts["invalid"] == 2 and fu.counts["gated"] >= 1 and fu.counts["late"] == 1


class Failing:
    """A smoother whose updates fail as an indeterminate system does (its other calls pass through)."""

    def __init__(self, inner):
        self.inner = inner

    def update(self, *a, **k):
        raise RuntimeError("Indeterminant linear system detected")

    def __getattr__(self, name):
        return getattr(self.inner, name)


def test_graph_resets_after_a_solver_failure() -> None:
    rng = np.random.default_rng(3)
    imu, meas, cov = synthetic(4.0, rng)
    g = PoseGraph()
    run_backend(g, imu, meas[:60], cov)
    g.smoother = Failing(g.smoother)
    res = run_backend(g, imu, meas[60:62], cov)
    assert g.counts["graph_reset"] == 1
    out = run_backend(g, imu, meas[62:], cov)
    e = np.array([np.linalg.norm(x.T_world_body[:3, 3] - Tt[:3, 3]) for x, Tt in out[10:]])
    assert res and e.max() < 0.005  # carried on from the last good state


def test_the_graph_restarts_once_on_imprecise_poses_not_at_every_node() -> None:
    """After a failure the smoother restarts from the last state; the next nodes carry 33 ms IMU
    factors (information ~1e11) beside that state's priors and one-camera PnP poses (0.4 rad,
    5 cm). With iSAM2's Cholesky every one of them was declared indeterminate and reset again
    (120 resets here; on the unsynchronised rig's fov_exit 219 and the fused pose 0.5 m off); QR
    factorises them."""
    rng = np.random.default_rng(3)
    imu, meas, cov = synthetic(6.0, rng)
    g = PoseGraph()
    run_backend(g, imu, meas[:60], cov)

    g.smoother = Failing(g.smoother)
    g.P_pose = np.diag([3e-5, 3.5e-5, 1e-4, 1.5e-4, 1.9e-4, 1e-2])  # the state after a coast, as measured
    pnp = np.diag([0.4**2] * 3 + [0.05**2] * 3)
    run_backend(g, imu, meas[60:61], pnp)
    out = run_backend(g, imu, meas[61:], pnp)
    assert g.counts["graph_reset"] == 1, g.counts
    e = np.array([np.linalg.norm(x.T_world_body[:3, 3] - Tt[:3, 3]) for x, Tt in out])
    assert len(out) > 100 and all(x.valid for x, _ in out) and e.max() < 0.05, e.max()


def test_a_collapsed_marginal_does_not_reach_the_estimate() -> None:
    """iSAM2 once returned a pose marginal of 4e-20 (lab_realistic's fov_exit, the rig back after
    3 s out of view): the estimate stands and the previous marginal stands in, so the fused
    covariance stays sane (NEES ~1e12 at that pose before) and the attitude is not restarted from
    the IMU's prediction (which left it 3 deg off at 0.1 deg sigma)."""
    rng = np.random.default_rng(3)
    imu, meas, cov = synthetic(4.0, rng)
    g = PoseGraph()
    run_backend(g, imu, meas[:60], cov)

    class Collapsing:  # the smoother, except that its next marginal has collapsed
        def __init__(self, inner):
            self.inner, self.left = inner, 1

        def marginalCovariance(self, key):
            m = self.inner.marginalCovariance(key)
            if self.left and m.shape == (6, 6):
                self.left -= 1
                return m * 1e-16
            return m

        def __getattr__(self, name):
            return getattr(self.inner, name)

    before = g.P_pose.copy()
    g.smoother = Collapsing(g.smoother)
    res = run_backend(g, imu, meas[60:61], cov)
    assert g.counts["graph_marginal_collapsed"] == 1 and g.counts["graph_reset"] == 0
    np.testing.assert_allclose(g.P_pose, before)
    e, Tt = res[0]
    assert np.linalg.eigvalsh(e.cov).min() > 1e-10
    assert np.linalg.norm(e.T_world_body[:3, 3] - Tt[:3, 3]) < 0.005
    out = run_backend(g, imu, meas[61:], cov)
    r, p = nees(out)
    assert r < 10 and p < 10


def test_graph_on_a_rendered_log_matches_the_ekf(cruise_log: Path) -> None:
    a = run_log(cruise_log, fusion="ekf").fused_estimates
    b = run_log(cruise_log, fusion="graph").fused_estimates
    assert len(a) == len(b) > 100
    diff = [np.linalg.norm(x.T_world_body[:3, 3] - y.T_world_body[:3, 3]) for x, y in zip(a[30:], b[30:])]
    assert np.max(diff) < 0.002


def test_a_poor_first_pose_does_not_outweigh_the_next_ones() -> None:
    """Both back ends start from the first rig pose with the weight every later rig pose gets: a
    first pose 0.5 deg off in heading (covariance 0.1 deg, as the rig states; heading, so that
    gravity does not reveal the error) is corrected within five true poses with the same
    covariance, and the error stays within 3 sigma of the stated covariance throughout. Started
    from the raw covariance while later poses enter inflated, the first pose weighed as much as
    ~100 later ones: 0.46 deg left after five poses, at 3.5 sigma."""
    cov = np.diag([np.radians(0.1) ** 2] * 3 + [1e-6] * 3)
    corr = 25.0  # (ignored with the default fixed inflation)
    T_true = make_T(np.eye(3), [0.0, 0.0, 1.0])
    T_first = make_T(R_from_rpy(0.0, 0.0, np.radians(0.5)), [0.0, 0.0, 1.0])
    for fu in (PoseEkf(), PoseGraph()):
        for k in range(0, 220):  # 1.1 s of IMU at rest, level: specific force +g up
            fu.add_imu(k * 5_000_000, np.zeros(3), np.array([0.0, 0.0, 9.80665]))
        assert fu.update_pose(0, T_first, cov, corr) == "init"
        for k in range(1, 6):
            assert fu.update_pose(k * 33_333_333, T_true, cov, corr) == "ok"
            e = fu.predict(k * 33_333_333)
            err = np.linalg.norm(so3_log(e.T_world_body[:3, :3] @ T_true[:3, :3].T))
            assert err < 3 * np.sqrt(e.cov[2, 2]), (type(fu).__name__, k)
        assert np.degrees(err) < 0.15, (type(fu).__name__, np.degrees(err))
