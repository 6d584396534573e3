"""Benchmark: the EKF (IMU + rig poses) against the rig alone, and the consistency of both.

Per scenario: position and attitude RMSE of rig and fused poses, fused velocity RMSE, NEES of the
rotation and position parts (3 dof each; 3 is consistent), and the mean rig error (bias), for each
rig covariance inflation factor given. JSON out.

    python -m benchmarks.fusion [--scenarios cruise,hover] [--inflation 1,10] [--duration S]
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

import uavtrack.pipeline as pipeline
from benchmarks.rig_tracking import ensure_log
from uavtrack.adapters.recording import load_truth
from uavtrack.core.metrics import pose_errors, summary
from uavtrack.frames import so3_log
from uavtrack.fusion import EkfConfig, PoseEkf


def nees(ests, truth) -> tuple[float, float]:
    rot, pos = [], []
    for e in ests:
        T = truth.T_world_body[truth.index_at(e.t_ns)]
        dth = so3_log(T[:3, :3] @ e.T_world_body[:3, :3].T)
        dp = T[:3, 3] - e.T_world_body[:3, 3]
        rot.append(dth @ np.linalg.solve(e.cov[:3, :3], dth))
        pos.append(dp @ np.linalg.solve(e.cov[3:, 3:], dp))
    return float(np.mean(rot)), float(np.mean(pos))


def evaluate(log, inflation: float) -> dict:
    truth = load_truth(log)
    original = pipeline.PoseEkf
    pipeline.PoseEkf = lambda: PoseEkf(EkfConfig(rig_cov_inflation=inflation))  # type: ignore[assignment]
    try:
        res = pipeline.run_log(log, fusion=True)
    finally:
        pipeline.PoseEkf = original
    out = {"rig_cov_inflation": inflation, "counts": res.counts.get("fusion", {})}
    for name, ests in (("rig", res.rig_estimates), ("fused", res.fused_estimates)):
        v = [e for e in ests if e.valid][30:]  # after the first second (filter start-up)
        Tt = np.array([truth.T_world_body[truth.index_at(e.t_ns)] for e in v])
        E = pose_errors(np.array([e.T_world_body for e in v]), Tt)
        r, p = nees(v, truth)
        out[name] = {**summary(E), "nees_rot": r, "nees_pos": p, "mean_rpy_deg": E["rpy"].mean(0).tolist(),
                     "mean_pos_m": E["pos"].mean(0).tolist()}
        if name == "fused":
            vel = np.array([e.diag["velocity"] for e in v])
            vt = np.array([truth.velocity[truth.index_at(e.t_ns)] for e in v])
            out[name]["vel_rmse_m_s"] = float(np.sqrt(np.mean(np.sum((vel - vt) ** 2, axis=1))))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", default="cruise,hover")
    ap.add_argument("--inflation", default="1,10")
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    results = []
    for name in args.scenarios.split(","):
        log = ensure_log(name, args.duration, args.seed)
        results.append({"scenario": name, "runs": [evaluate(log, float(k)) for k in args.inflation.split(",")]})
    print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
