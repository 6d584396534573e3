"""The rig's time-correlated errors in the EKF ("markov" rig error model): the online white/correlated
split against data of a known split, and the filter's consistency on rig poses whose errors are a
Gauss-Markov process plus white noise (synthetic, truth known, no rendering)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from sim.imu import ImuModel
from sim.scenarios import load_scenario
from uavtrack.adapters.gtsam_backend import PoseGraph
from uavtrack.errors import UavtrackError
from uavtrack.frames import make_T, so3_exp
from uavtrack.fusion import FusionPolicy
from uavtrack.fusion.contract import RigErrorSplit, RigView
from uavtrack.fusion.ekf import B_, PoseEkf, _propagate


@settings(max_examples=15, deadline=None)
@given(st.floats(0.1, 0.9), st.floats(0.1, 0.9), st.integers(0, 10_000))
def test_split_recovers_the_white_share(w_rot: float, w_pos: float, seed: int) -> None:
    """Samples d ~ N(0, w A + Q_m) with A the sum of two rig covariances: the running estimate
    converges to w per block (Q_m taken off)."""
    rng = np.random.default_rng(seed)
    est = RigErrorSplit()
    for _ in range(3000):
        L = rng.normal(size=(6, 6)) * 1e-3
        A = L @ L.T + np.eye(6) * 1e-7
        Q_m = np.eye(6) * 2e-8
        W = np.diag(np.sqrt(np.r_[[w_rot] * 3, [w_pos] * 3]))
        C = W @ A @ W + Q_m
        est.add(rng.multivariate_normal(np.zeros(6), C), A, Q_m)
    assert np.allclose(est.shares(), [w_rot, w_pos], atol=0.08)
    white, corr = est.split(np.eye(6))
    assert np.allclose(np.diag(white) + np.diag(corr), 1.0, atol=1e-12)
    assert np.all(corr[:3, 3:] == 0.0)


def _gauss_markov_rig(seconds: float, rng: np.random.Generator, tau_s: float, sigma_b: float, sigma_v: float,
                      sigma_r: float = 2e-3):
    """IMU at 200 Hz and rig poses at 30 Hz along the cruise trajectory, positions off by a
    first-order Gauss-Markov error (time constant tau_s, sigma_b per axis) plus white noise
    (sigma_v); the rig's stated covariance is the total, as a tracker's would be."""
    sc = load_scenario("cruise", duration=seconds)
    t_imu = np.arange(0, seconds, 0.005)
    gyro, accel = ImuModel(sc.noise, rng).measure(sc.trajectory.sample(t_imu), 0.005)
    dt = 1 / 30
    t_cam = np.arange(0, seconds, dt)
    c = sc.trajectory.sample(t_cam)
    phi = np.exp(-dt / tau_s)
    b = rng.normal(0, sigma_b, 3)
    meas = []
    for i, t in enumerate(t_cam):
        b = phi * b + rng.normal(0, sigma_b * np.sqrt(1 - phi * phi), 3)
        R = so3_exp(rng.normal(0, sigma_r, 3)) @ c.R_world_body[i]
        p = c.p_world_body[i] + b + rng.normal(0, sigma_v, 3)
        meas.append((int(round(t * 1e9)), make_T(R, p), make_T(c.R_world_body[i], c.p_world_body[i])))
    cov = np.diag([sigma_r**2] * 3 + [sigma_b**2 + sigma_v**2] * 3)
    return [(int(round(t * 1e9)), gyro[i], accel[i]) for i, t in enumerate(t_imu)], meas, cov


def _run(fu: PoseEkf, imu, meas, cov, corr_frames: float):
    out, j = [], 0
    for t, T, Tt in meas:
        while j < len(imu) and imu[j][0] <= t + 40_000_000:
            fu.add_imu(*imu[j])
            j += 1
        fu.update_pose(t, T, cov, corr_frames)
        out.append((fu.predict(t), T, Tt))
    return out[60:]  # after the first 2 s


def _scores(res) -> dict:
    dp = np.array([Tt[:3, 3] - e.T_world_body[:3, 3] for e, _, Tt in res])
    nees = np.mean([d @ np.linalg.solve(e.cov[3:, 3:], d) for d, (e, _, _) in zip(dp, res)])
    rig = np.array([T[:3, 3] - Tt[:3, 3] for _, T, Tt in res])
    return {"nees_pos": float(nees), "rmse": float(np.sqrt(np.mean(np.sum(dp**2, 1)))),
            "rig_rmse": float(np.sqrt(np.mean(np.sum(rig**2, 1))))}


@pytest.mark.parametrize("seed", [1, 2])
def test_markov_model_is_consistent_where_white_fusion_is_not(seed: int) -> None:
    """Rig position errors 80 % correlated over 1 s: fused as white the filter averages them away and
    claims too much (position NEES far above 3; less so with the default policy's fixed 5x);
    with the correlated part in the state, its time constant from the stated correlation time and
    the split estimated from the data, the NEES is within the report's band and the fused RMSE is
    not above the rig's."""
    imu, meas, cov = _gauss_markov_rig(30.0, np.random.default_rng(seed), tau_s=1.0, sigma_b=2e-3, sigma_v=1e-3)
    white = _scores(_run(PoseEkf(FusionPolicy(rig_cov_inflation=1.0)), imu, meas, cov, 30.0))
    inflated = _scores(_run(PoseEkf(), imu, meas, cov, 30.0))
    ekf = PoseEkf(FusionPolicy(rig_error_model="markov", rig_bias_tau_s=None))  # tau from corr_frames
    markov = _scores(_run(ekf, imu, meas, cov, 30.0))
    assert white["nees_pos"] > 10.0  # measured 17-26 (seeds 1-3)
    assert 1.5 <= markov["nees_pos"] <= 4.5, markov  # 2.7-4.0
    assert markov["nees_pos"] < inflated["nees_pos"]  # 5.0-7.2 with the fixed factor
    assert markov["rmse"] <= 1.02 * markov["rig_rmse"], markov
    # the white share of the position errors (1 mm of sqrt(2^2 + 1^2) mm: 0.2) estimated from the
    # poses; the rotation's errors are all white here
    sh = ekf.split.shares()
    assert abs(sh[1] - 0.2) < 0.05 and sh[0] > 0.8, sh


def test_graph_markov_model_agrees_with_the_ekf() -> None:
    """The graph's version of the model (a chain of Point3 variables joined by Gauss-Markov factors,
    each rig pose a factor on its pose and its chain variable) on the same 80 %-correlated rig
    errors: consistent as the EKF's (position NEES within the band; 2.66 / 3.98 / 3.31 against the
    EKF's 2.67 / 4.04 / 3.40 on seeds 1-3 over 30 s), its fused RMSE below the rig's, the same
    white share estimated, and the two back ends' poses within 0.5 mm of each other (0.35-0.37 mm
    RMS, a tenth of their errors; the graph relinearises, the EKF does not)."""
    imu, meas, cov = _gauss_markov_rig(20.0, np.random.default_rng(1), tau_s=1.0, sigma_b=2e-3, sigma_v=1e-3)
    pol = FusionPolicy(rig_error_model="markov", rig_bias_tau_s=None)
    graph = PoseGraph(policy=pol)
    g_res = _run(graph, imu, meas, cov, 30.0)
    e_res = _run(PoseEkf(pol), imu, meas, cov, 30.0)
    g, white = _scores(g_res), _scores(_run(PoseGraph(), imu, meas, cov, 30.0))
    assert 1.5 <= g["nees_pos"] <= 4.5 and g["nees_pos"] < white["nees_pos"], (g, white)
    assert g["rmse"] <= 1.02 * g["rig_rmse"], g
    assert abs(graph.split.shares()[1] - 0.2) < 0.05
    a = np.array([e.T_world_body[:3, 3] for e, _, _ in g_res])
    b = np.array([e.T_world_body[:3, 3] for e, _, _ in e_res])
    assert np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))) < 5e-4
    with pytest.raises(UavtrackError, match="position"):
        PoseGraph(policy=FusionPolicy(rig_error_model="markov", rig_markov_rotation=True))
    with pytest.raises(UavtrackError, match="rig_error_model"):
        PoseEkf(FusionPolicy(rig_error_model="pink"))


def test_white_model_unchanged_by_the_extra_state() -> None:
    """With the default (white) model the correlated-error block stays zero and plays no part:
    the same poses as a filter whose block was never touched (its covariance rows are zero)."""
    imu, meas, cov = _gauss_markov_rig(5.0, np.random.default_rng(3), tau_s=1.0, sigma_b=1e-3, sigma_v=1e-3)
    ekf = PoseEkf()
    res = _run(ekf, imu, meas, cov, 1.0)
    assert np.all(ekf.kf.P[15:21, :] == 0.0) and np.all(ekf.b_rig == 0.0)
    assert all(np.all(np.isfinite(e.T_world_body)) for e, _, _ in res)


def test_replay_with_the_markov_model_on_both_back_ends(cruise_log, tmp_path, capsys) -> None:
    """``uavtrack replay --rig-errors markov`` runs the model in the EKF and in the graph (their fused
    poses as good as the rig's on 4 s of cruise) and records it in the output's metadata."""
    from uavtrack.adapters.mcaplog import read_metadata
    from uavtrack.cli import main
    from uavtrack.report import compute, load_run

    for backend in ("ekf", "graph"):
        out = tmp_path / f"m_{backend}.mcap"
        assert main(["replay", str(cruise_log), "--out", str(out), "--rig-errors", "markov", "--fusion", backend,
                     "--one-process"]) == 0
        assert "rig errors markov" in capsys.readouterr().out
        assert read_metadata(out)["uavtrack"]["rig_errors"] == "markov"
        m = compute(load_run(out))
        rig, fused = m["sources"]["rig"]["phases"]["all"], m["sources"]["fused"]["phases"]["all"]
        assert fused["pos_rmse_m"] <= 1.02 * rig["pos_rmse_m"] and fused["pos_rmse_m"] < 0.002, (backend, fused, rig)


def test_the_correlated_error_decorrelates_with_time_and_distance_flown() -> None:
    """One IMU step at 2 m/s over 0.1 s with tau 1 s and length 0.5 m: decay exp(-0.1 - 0.4), and the
    block's covariance stays stationary at Sigma_b."""
    from uavtrack.core import eskf

    x = eskf.Nominal(np.zeros(3), np.array([2.0, 0.0, 0.0]), np.eye(3), np.zeros(3), np.zeros(3))
    Sigma_b = np.diag([1e-6] * 3 + [4e-6] * 3)
    P = np.zeros((27, 27))
    P[B_, B_] = Sigma_b
    steps = [(np.zeros(3), np.array([0.0, 0.0, 9.80665]), 0.1)]
    _, P1, decay = _propagate(x, P, steps, FusionPolicy().imu_noise, np.full(6, 1.0), Sigma_b, 0.5)
    assert np.allclose(decay, np.exp(-0.5))
    assert np.allclose(P1[B_, B_], Sigma_b)


def _views_changing(fu, check) -> None:  # noqa: ANN001
    """4 s of rig poses from cameras (a, b, c), from (a, b) after 2 s, with five one-camera PnP poses
    at 3 s; ``check(k, before)`` after each pose, ``before`` the split's sample count and the chain
    variables made (the graph's n_q) before it."""
    imu, meas, cov = _gauss_markov_rig(4.0, np.random.default_rng(5), tau_s=1.0, sigma_b=2e-3, sigma_v=1e-3)
    j = 0
    for k, (t, T, _) in enumerate(meas):
        while j < len(imu) and imu[j][0] <= t + 40_000_000:
            fu.add_imu(*imu[j])
            j += 1
        cams = ("a", "b", "c") if k < 60 else ("a", "b")
        mode = "pnp" if 90 <= k < 95 else "6dof"
        before = (fu.split.n, getattr(fu, "n_q", 0))
        fu.update_pose(t, T, cov, 30.0, RigView(cams if mode == "6dof" else ("a",), mode, 3.0))
        check(k, before)


def test_other_views_start_a_new_correlated_error_and_pnp_is_fused_white() -> None:
    """Rig poses from cameras (a, b, c) and then (a, b): the correlated error restarts (its estimate
    zero, its covariance stationary, uncorrelated with the pose); one-camera PnP poses are fused as
    white with the fixed factors and give the white/correlated split no sample."""
    ekf = PoseEkf(FusionPolicy(rig_error_model="markov"))

    def check(k: int, before: tuple) -> None:
        if k == 60:
            assert ekf.counts["rig_views_changed"] == 1
        if 90 <= k < 96:  # PnP poses, and the first multi-view pose after them, feed no split sample
            assert ekf.split.n == before[0]

    _views_changing(ekf, check)
    assert ekf.counts["rig_views_changed"] == 2  # (a,b,c) -> (a,b); after the PnP poses, (a,b) again
    assert ekf.rig_errors.view_distance == 3.0
    # the restart itself: estimate zero, stationary covariance, no correlation with the rest
    assert np.any(ekf.kf.P[B_, :15] != 0.0)
    ekf._new_bias(ekf.Sigma_b)
    assert np.all(ekf.b_rig == 0.0) and np.all(ekf.kf.P[B_, :15] == 0.0) and np.all(ekf.kf.P[B_, 21:] == 0.0)
    assert np.allclose(ekf.kf.P[B_, B_], ekf.Sigma_b)


def test_graph_starts_a_new_chain_on_other_views_and_fuses_pnp_white() -> None:
    """The graph's chain of the correlated error restarts where the poses rest on another camera set
    (a new variable with the stationary prior, no Gauss-Markov factor to the last), and one-camera
    PnP poses are fused as plain pose priors with the fixed factors: no chain variable, no split
    sample."""
    g = PoseGraph(policy=FusionPolicy(rig_error_model="markov"))

    def check(k: int, before: tuple) -> None:
        if 90 <= k < 95:
            assert g.n_q == before[1] and g.split.n == before[0]

    _views_changing(g, check)
    # the first chain at the first pose (correlated with it), (a,b,c) -> (a,b), and (a,b) again
    # after the PnP poses; a chain variable for every multi-view pose
    assert g.counts["rig_views_changed"] == 3, g.counts
    assert g.n_q == 120 - 5 and np.all(np.isfinite(g.b_est))


def test_split_of_a_rig_covariance_follows_the_policy() -> None:
    """The rotation stays white with its fixed factor (the position's when it has none); a white
    share fixed by the policy is used as given, 0 included (clipped to the split's floor)."""
    C = np.eye(6) * 1e-6
    for k_rot, expect in ((100.0, 100.0), (None, 5.0)):
        ekf = PoseEkf(FusionPolicy(rig_error_model="markov", rig_cov_inflation_rot=k_rot, rig_white_share=0.3))
        white, corr = ekf.rig_errors.split_cov(C)
        assert np.allclose(np.diag(white), np.r_[[expect] * 3, [0.3] * 3] * 1e-6)
        assert np.allclose(np.diag(corr), np.r_[[0.0] * 3, [0.7] * 3] * 1e-6)
    ekf = PoseEkf(FusionPolicy(rig_error_model="markov", rig_white_share=0.0))
    assert np.allclose(ekf.split.shares(), ekf.split.lo)
