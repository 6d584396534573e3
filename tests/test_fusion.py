"""Error-state EKF over IMU + rig poses: accuracy against the truth, gates, bad input."""

import numpy as np

from uavtrack.logformat import load_truth
from uavtrack.core import eskf
from uavtrack.core.metrics import pose_errors, summary
from uavtrack.frames import R_from_rpy, make_T
from uavtrack.fusion.ekf import PoseEkf
from uavtrack.pipeline import run_log


def test_fused_beats_or_matches_the_rig_and_gives_velocity(cruise_log):
    truth = load_truth(cruise_log)
    res = run_log(cruise_log, fusion=True)
    rig = [e for e in res.rig_estimates if e.valid]
    fused = [e for e in res.fused_estimates if e.valid]
    assert len(fused) == len(res.rig_estimates)

    def rmse(ests):
        Tt = np.array([truth.T_world_body[truth.index_at(e.t_ns)] for e in ests])
        return summary(pose_errors(np.array([e.T_world_body for e in ests]), Tt))

    s_rig, s_fused = rmse(rig[30:]), rmse(fused[30:])  # after the first second (start-up), as the benchmark
    assert s_fused["pos_rmse_m"] <= 1.05 * s_rig["pos_rmse_m"]
    assert max(s_fused["roll_rmse_deg"], s_fused["pitch_rmse_deg"], s_fused["yaw_rmse_deg"]) < 0.3
    vel = np.array([e.velocity for e in fused[30:]])
    v_true = np.array([truth.velocity[truth.index_at(e.t_ns)] for e in fused[30:]])
    assert np.sqrt(np.mean(np.sum((vel - v_true) ** 2, axis=1))) < 0.02


def test_imu_propagation_matches_closed_form():
    """Constant body rate and specific force: integrate 1 s and compare with the exact motion."""
    x = eskf.Nominal(np.zeros(3), np.array([1.0, 0, 0]), np.eye(3), np.zeros(3), np.zeros(3))
    w = np.array([0.0, 0.0, 0.5])
    f = np.array([0.0, 0.0, 9.80665])  # hover thrust: no world acceleration
    for _ in range(1000):
        x = eskf.propagate(x, w, f, 1e-3)
    assert np.allclose(x.p, [1.0, 0, 0], atol=1e-9) and np.allclose(x.v, [1.0, 0, 0], atol=1e-9)
    assert np.allclose(x.R, R_from_rpy(0, 0, 0.5), atol=1e-9)


def test_gates_reject_wild_nan_and_late_measurements():
    ekf = PoseEkf()
    cov = np.diag([1e-6] * 3 + [1e-6] * 3)
    T = make_T(np.eye(3), [0.0, 0.0, 1.0])
    for k in range(400):  # 2 s of IMU at rest
        ekf.add_imu(k * 5_000_000, np.zeros(3), np.array([0, 0, 9.80665]))
    assert ekf.update_pose(0, T, cov) == "init"
    assert ekf.update_pose(33_000_000, T, cov) == "ok"
    wild = make_T(np.eye(3), [0.5, 0.0, 1.0])
    assert ekf.update_pose(66_000_000, wild, cov) == "gated"
    bad = T.copy()
    bad[0, 3] = np.nan
    assert ekf.update_pose(99_000_000, bad, cov) == "invalid"
    assert ekf.update_pose(100_000_000, T, np.zeros((6, 6)) - np.eye(6)) == "invalid"  # not PD
    assert ekf.update_pose(10_000_000, T, cov) == "late"
    ekf.add_imu(1, np.zeros(3), np.zeros(3))  # out of order
    ekf.add_imu(3_000_000_000, np.array([np.nan, 0, 0]), np.zeros(3))
    assert ekf.counts["gated"] == 1 and ekf.counts["invalid"] == 2 and ekf.counts["late"] == 1
    assert ekf.counts["imu_out_of_order"] == 1 and ekf.counts["imu_nan"] == 1
    e = ekf.predict(200_000_000)
    assert e.valid and np.allclose(e.T_world_body[:3, 3], [0, 0, 1.0], atol=1e-3)
