"""Benchmark: the fusion back ends (EKF, graph) against the rig alone, odometry alone and rig-with-hold.

Per scenario and back end: fused position / attitude / velocity RMSE, NEES (rotation and position,
3 dof each), availability, the largest fused error during outages (frames whose rig pose is lost
or imprecise: position sigma > 5 mm, i.e. one-camera PnP; and the scenario's blind windows), and
the time per fusion update (one camera frame: rig update + estimate). Plus the graph's time per
frame at the start and end of a 10-minute synthetic run (IMU + rig poses, no rendering) to show
it is flat. JSON out.

    python -m benchmarks.fusion [--scenarios hover,cruise,landing,occlusion,fov_exit] [--backends ekf,graph]
                                [--long-s 600] [--rig rigs/lab.toml --rig rigs/lab_realistic.toml] [--duration S]

Each scenario runs on each rig (default: both, side by side). Per run, the NEES consistency test
of docs/metrics.md (mean NEES against chi-square bounds for the effective number of samples) for
the rig and the fused estimate, and the fused RMSE over the frames the rig has, as a ratio to the
rig's (``fused_over_rig``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import numpy as np

from benchmarks.rig_tracking import add_rig_argument, ensure_log, rigs_of
from sim.scenarios import load_scenario
from uavtrack.logformat import load_truth
from uavtrack.core.metrics import nees, nees_test, pose_errors, summary
from uavtrack.fusion import FusionPolicy
from uavtrack.pipeline import run_log

PRECISE_SIGMA = 0.005


def _rmse_pos(T, Tt) -> float:
    return float(np.sqrt(np.mean(np.sum((T[:, :3, 3] - Tt[:, :3, 3]) ** 2, axis=1)))) if len(T) else float("nan")


def error_structure(e_pos, cov, lags=(1, 10, 30, 300)) -> dict:
    """How white the rig's position errors are, per world axis: the errors (n, 3) over their stated
    sigmas (covariances (n, 6, 6)), the share of their variance that changes from one frame to the
    next (``white_share`` = E[(w_k - w_k-1)^2] / 2 E[w^2], 1 for white errors, 0 for a constant)
    and their autocorrelation at ``lags`` frames: what the markov rig error model's split and
    time constants have to describe."""
    w = np.asarray(e_pos) / np.sqrt(np.asarray(cov)[:, [3, 4, 5], [3, 4, 5]])
    var = np.mean(w**2, axis=0)
    out = {"white_share": (np.mean(np.diff(w, axis=0) ** 2, axis=0) / 2 / var).round(3).tolist()}
    for lag in lags:
        if lag < len(w):
            out[f"autocorrelation_{lag}"] = (np.mean(w[:-lag] * w[lag:], axis=0) / var).round(3).tolist()
    return out


def evaluate(name: str, log, backend: str, odometry_vertical: str = "rig", rig_name: str = "lab",
             inflation: str = "fixed", bias_tau_s: float | str | None = None, markov_rotation: bool = False,
             bias_length_m: float | None = None, white_share: float | None = None,
             rot_inflation: float | None = None) -> dict:
    truth = load_truth(log)
    sc = load_scenario(name)
    policy = {"measured": FusionPolicy(rig_cov_inflation=None, rig_cov_inflation_rot=None),
              "markov": FusionPolicy(rig_error_model="markov", rig_markov_rotation=markov_rotation,
                                     rig_bias_length_m=bias_length_m, rig_white_share=white_share,
                                     **({} if bias_tau_s is None else
                                        {"rig_bias_tau_s": None if bias_tau_s == "measured" else float(bias_tau_s)})),
              "white": FusionPolicy(rig_error_model="white")}.get(inflation)
    if rot_inflation is not None:  # the fixed factors with another rotation factor
        policy = FusionPolicy(rig_cov_inflation_rot=rot_inflation) if policy is None else \
            dataclasses.replace(policy, rig_cov_inflation_rot=rot_inflation)
    res = run_log(log, fusion=backend, odometry_vertical=odometry_vertical, policy=policy)
    skip = 30  # the first second (filter start-up)
    rig = res.rig_estimates[skip:]
    fused = res.fused_estimates[skip:]
    Tt = np.array([truth.T_world_body[truth.index_at(e.t_ns)] for e in fused])
    Tf = np.array([e.T_world_body for e in fused])
    E = pose_errors(Tf, Tt)
    out: dict = {"rig": rig_name, "scenario": name, "backend": backend, "rig_inflation": inflation, "frames": len(fused),
                 "rig_bias_tau_s": bias_tau_s, "markov_rotation": markov_rotation, "rig_bias_length_m": bias_length_m,
                 "rig_white_share": white_share, "rig_rot_inflation": rot_inflation,
                 "counts": res.counts.get("fusion", {})}
    out["availability_pct"] = 100.0 * np.mean([e.valid for e in fused])
    out["fused"] = summary(E)
    cov = np.array([e.cov for e in fused])
    nr, npos = nees(Tf, Tt, cov)
    out["fused"]["nees_rot"], out["fused"]["nees_pos"] = float(np.nanmean(nr)), float(np.nanmean(npos))
    out["fused"]["nees_rot_test"], out["fused"]["nees_pos_test"] = nees_test(nr), nees_test(npos)
    vel = np.array([e.velocity for e in fused])
    vt = np.array([truth.velocity[truth.index_at(e.t_ns)] for e in fused])
    out["fused"]["vel_rmse_m_s"] = float(np.sqrt(np.mean(np.sum((vel - vt) ** 2, axis=1))))
    # rig alone (valid frames) and rig with hold (last valid pose held through losses)
    rv = [e for e in rig if e.valid]
    Trv = np.array([e.T_world_body for e in rv])
    Ttv = np.array([truth.T_world_body[truth.index_at(e.t_ns)] for e in rv])
    out["rig_only_rmse_m"] = _rmse_pos(Trv, Ttv)
    if rv:
        Er = pose_errors(Trv, Ttv)
        out["rig_only"] = {k: v for k, v in summary(Er).items() if k.endswith("_deg")}
        r_nr, r_np = nees(Trv, Ttv, np.array([e.cov for e in rv]))
        out["rig_only"]["nees_rot_test"], out["rig_only"]["nees_pos_test"] = nees_test(r_nr), nees_test(r_np)
        out["rig_only"]["error_structure"] = error_structure(Er["pos"], np.array([e.cov for e in rv]))
        # the fused yaw against the rig's over each 10 s: where the fusion's attitude is its own
        t_r, t_f = np.array([e.t_ns for e in rv]) * 1e-9, np.array([e.t_ns for e in fused]) * 1e-9
        win = []
        for a in np.arange(np.floor(t_f.min() / 10) * 10, t_f.max(), 10.0):
            mr, mf = (t_r >= a) & (t_r < a + 10), (t_f >= a) & (t_f < a + 10)
            if mr.any() and mf.any():
                win.append({"t0_s": float(a), "rig_yaw_mean_deg": float(np.mean(Er["rpy"][mr, 2])),
                            "fused_yaw_mean_deg": float(np.mean(E["rpy"][mf, 2]))})
        out["yaw_error_by_10s"] = win
        # the fused estimate over the rig's frames (same stamps), against the rig
        by_t = {e.t_ns: e for e in fused}
        pairs = [(by_t[e.t_ns].T_world_body, truth.T_world_body[truth.index_at(e.t_ns)]) for e in rv if e.t_ns in by_t]
        if pairs:
            fr = _rmse_pos(np.array([a for a, _ in pairs]), np.array([b for _, b in pairs]))
            out["fused_rmse_on_rig_frames_m"] = fr
            out["fused_over_rig"] = fr / out["rig_only_rmse_m"]
    held, last = [], None
    for e in rig:
        if e.valid:
            last = e.T_world_body
        held.append(last if last is not None else np.full((4, 4), np.nan))
    Th = np.array(held)
    Trt = np.array([truth.T_world_body[truth.index_at(e.t_ns)] for e in rig])
    ok = np.isfinite(Th[:, 0, 3])
    out["rig_hold_rmse_m"] = _rmse_pos(Th[ok], Trt[ok])
    od = [e for e in res.odometry_estimates if e.valid][skip:]
    out["odometry_rmse_m"] = _rmse_pos(np.array([e.T_world_body for e in od]),
                                       np.array([truth.T_world_body[truth.index_at(e.t_ns)] for e in od]))
    # outages
    err = np.linalg.norm(E["pos"], axis=1)
    imprecise = np.array([(not r.valid) or np.sqrt(np.max(np.diag(r.cov)[3:])) > PRECISE_SIGMA for r in rig])
    blind = np.array([any(ev.type == "blind" and ev.t0 <= e.t_ns * 1e-9 <= ev.t1 for ev in sc.events) for e in fused])
    out["outage"] = {
        "rig_imprecise_frames": int(imprecise.sum()),
        "fused_max_err_rig_imprecise_m": float(err[imprecise].max()) if imprecise.any() else None,
        "rig_max_err_rig_imprecise_m": float(np.max(np.linalg.norm(
            np.array([r.T_world_body[:3, 3] for r, m in zip(rig, imprecise) if m and r.valid]) -
            np.array([truth.T_world_body[truth.index_at(r.t_ns)][:3, 3] for r, m in zip(rig, imprecise) if m and r.valid]),
            axis=1))) if any(m and r.valid for r, m in zip(rig, imprecise)) else None,
        "blind_frames": int(blind.sum()),
        "fused_max_err_blind_m": float(err[blind].max()) if blind.any() else None,
    }
    modes = np.array([r.mode if r.valid else "lost" for r in rig])
    out["fused_rmse_by_rig_mode_m"] = {str(m): float(np.sqrt(np.mean(err[modes == m] ** 2))) for m in np.unique(modes)}
    ms = np.array(res.fusion_ms) if res.fusion_ms else np.array([np.nan])
    out["update_ms"] = {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99))}
    return out


def long_run(seconds: float, backend: str) -> dict:
    """Per-update time over a long synthetic run (first and last minute), one core."""
    sys.path.insert(0, "tests")
    from test_graph import synthetic  # the same generator the tests use

    from uavtrack.adapters.gtsam_backend import PoseGraph
    from uavtrack.fusion.ekf import PoseEkf

    imu, meas, cov = synthetic(seconds, np.random.default_rng(1))
    fu = PoseGraph() if backend == "graph" else PoseEkf()
    times, prop, upd, j = [], [], [], 0
    for t, T, _ in meas:
        while j < len(imu) and imu[j][0] <= t:
            fu.add_imu(*imu[j])
            j += 1
        t0 = time.perf_counter()
        if backend == "ekf" and fu.x is not None:
            fu._propagate_to(t)  # the IMU steps since the last frame, timed apart from the update
        t1 = time.perf_counter()
        fu.update_pose(t, T, cov)
        t2 = time.perf_counter()
        fu.predict(t)
        times.append((time.perf_counter() - t0) * 1e3)
        prop.append((t1 - t0) * 1e3)
        upd.append((t2 - t1) * 1e3)
    a, b = np.array(times[30:1830]), np.array(times[-1800:])
    return {"backend": backend, "seconds": seconds, "updates": len(times),
            "measurement_update_ms": {"median": float(np.median(upd)), "p99": float(np.percentile(upd, 99))},
            "imu_propagation_per_frame_ms": {"median": float(np.median(prop))} if backend == "ekf" else None,
            "first_minute_ms": {"median": float(np.median(a)), "p99": float(np.percentile(a, 99))},
            "last_minute_ms": {"median": float(np.median(b)), "p99": float(np.percentile(b, 99))}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", default="hover,cruise,landing,occlusion,fov_exit")
    ap.add_argument("--backends", default="ekf,graph")
    ap.add_argument("--long-s", type=float, default=600.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--odometry-vertical", default="rig", choices=["rig", "fused"],
                    help="the odometry's vertical: the rig's, or the fusion's own attitude (see Pipeline)")
    add_rig_argument(ap)
    ap.add_argument("--duration", type=float, default=None, help="cut every scenario to this length [s]")
    ap.add_argument("--rig-inflation", default="fixed", choices=["fixed", "measured", "markov", "white"],
                    help="the rig's errors as the default policy takes them (fixed), as white with the fixed "
                         "inflation factors (white), inflated by the correlation time the tracker measures in "
                         "its residuals (measured), or with a Gauss-Markov part in the state (markov)")
    ap.add_argument("--rig-bias-tau", default=None,
                    help="markov: the correlated part's time term [s], or 'measured' (the tracker's residual "
                         "correlation time); default the policy's")
    ap.add_argument("--rig-bias-length", type=float, default=None,
                    help="markov: the correlated part decorrelates over this distance flown [m] (default: over the "
                         "policy's change of view angle, from each pose's distance to its cameras)")
    ap.add_argument("--rig-white-share", type=float, default=None,
                    help="markov: the white share of the rig's covariance fixed (default: estimated online)")
    ap.add_argument("--rig-rot-inflation", type=float, default=None,
                    help="the rotation block's fixed factor (default: the policy's, 100)")
    ap.add_argument("--markov-rotation", action="store_true",
                    help="markov: the rotation's correlated part in the state too (default: rotation white, inflated)")
    args = ap.parse_args(argv)
    import cv2

    cv2.setNumThreads(1)
    results: dict = {"scenarios": [], "long": []}
    for rig_path, rig_name in rigs_of(args):
        for name in [s for s in args.scenarios.split(",") if s]:
            log = ensure_log(name, args.duration, args.seed, rig_path)
            for b in args.backends.split(","):
                results["scenarios"].append(evaluate(name, log, b, args.odometry_vertical, rig_name, args.rig_inflation,
                                                     args.rig_bias_tau, args.markov_rotation, args.rig_bias_length,
                                                     args.rig_white_share, args.rig_rot_inflation))
                print(json.dumps(results["scenarios"][-1]), file=sys.stderr)
    if args.long_s > 0:
        for b in args.backends.split(","):
            results["long"].append(long_run(args.long_s, b))
    print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
