"""Benchmark: homography odometry alone (initial pose known, scale from the rig estimate, vertical
from an IMU + rig EKF).

Per scenario and flight phase (labels from the scenario): MAPE x, y, z (floor 0.1 m, see
docs/metrics.md) and RMSE roll, pitch, yaw, beside the published trinocular/homography figures;
drift as % of distance travelled (end point, and the worst |error| / distance so far after 1 m);
the same with frame-to-frame odometry (no keyframes) to show what keyframes buy; per-frame
time of the stage on one OpenCV thread, decoding excluded. JSON out.

    python -m benchmarks.odometry [--scenarios takeoff,cruise,landing,aggressive,lighting] [--duration S]
                                  [--normal-prior reference|self] [--vertical fused|rig]
                                  [--rig rigs/lab.toml --rig rigs/lab_realistic.toml] [--no-f2f]

Each scenario runs on each rig (default: both, side by side).

``--vertical fused`` (default): the tilt prior and the levelling take the vertical from an EKF over
the IMU and the rig poses (the fusion without the odometry's motions, so the odometry is still
measured on its own), with the tighter prior of a gyro-propagated reference, as the issue's "current
attitude estimate"; ``--vertical rig``: from the rig's poses. The height is the rig's either way.
"""

from __future__ import annotations

import argparse
import json
import sys

import cv2
import numpy as np

from benchmarks.rig_tracking import add_rig_argument, ensure_log, rigs_of
from uavtrack.logformat import load_truth
from uavtrack.core.metrics import mape, pose_errors
from uavtrack.pipeline import run_log

PUBLISHED = {"takeoff": {"mape_xyz_pct": [13.74, 3.32, 7.26], "rmse_rpy_deg": [2.8, 1.5, 1.7]},
             "landing": {"mape_xyz_pct": [8.12, 15.44, 3.70], "rmse_rpy_deg": [8.4, 1.5, 5.0]}}


def evaluate(log, keyframes: bool, normal_prior: str = "level", vertical: str = "rig") -> dict:
    truth = load_truth(log)
    fused = vertical == "fused"
    res = run_log(log, keyframes=keyframes, initial_pose=(int(truth.t_ns[0]), truth.T_world_body[0]),
                  normal_prior=normal_prior, fusion="ekf" if fused else None,
                  odometry_vertical=vertical, fuse_odometry=not fused)
    od = res.odometry_estimates
    idx = [truth.index_at(e.t_ns) for e in od]
    Tt = truth.T_world_body[idx]
    E = pose_errors(np.array([e.T_world_body for e in od]), Tt)
    p = Tt[:, :3, 3]
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    en = np.linalg.norm(E["pos"], axis=1)
    out = {"frames": len(od), "valid_fraction": float(np.mean([e.valid for e in od])),
           "distance_m": float(dist[-1]), "end_drift_pct": float(100 * en[-1] / max(dist[-1], 1e-9)),
           "max_drift_pct_after_1m": float(100 * np.max(en[dist > 1.0] / dist[dist > 1.0])) if np.any(dist > 1) else None,
           "pos_rmse_m": float(np.sqrt(np.mean(en**2))), "angle_rmse_deg": float(np.sqrt(np.mean(E["angle"] ** 2))),
           "mape_xyz_pct": mape(E["pos"], p).tolist(), "rmse_rpy_deg": np.sqrt(np.mean(E["rpy"] ** 2, 0)).tolist(),
           "height_sources": sorted({m.diag.get("height_source", "") for m in res.motions}),
           "stage_ms_median": float(np.median([e.diag["ms"] for e in od])),
           "stage_ms_p99": float(np.percentile([e.diag["ms"] for e in od], 99)), "counts": res.counts["odometry"]}
    phases = np.array([truth.phase[i] for i in idx])
    out["phases"] = {}
    for ph in sorted(set(phases) - {""}):
        sel = phases == ph
        out["phases"][ph] = {"frames": int(sel.sum()), "mape_xyz_pct": mape(E["pos"][sel], p[sel]).tolist(),
                             "rmse_rpy_deg": np.sqrt(np.mean(E["rpy"][sel] ** 2, 0)).tolist(),
                             **({"published": PUBLISHED[ph]} if ph in PUBLISHED else {})}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", default="takeoff,cruise,landing,aggressive,lighting")
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--normal-prior", default="level", choices=["level", "reference", "self"],
                    help="vertical of the flat-terrain prior: the rig attitude (filtered) or the odometry's own")
    ap.add_argument("--vertical", default="fused", choices=["rig", "fused"],
                    help="the reference attitude: an IMU + rig EKF's (default, see above) or the rig's")
    add_rig_argument(ap)
    ap.add_argument("--no-f2f", action="store_true", help="skip the frame-to-frame comparison")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)  # the figure is for one core
    results = []
    for rig_path, rig_name in rigs_of(args):
        for name in args.scenarios.split(","):
            log = ensure_log(name, args.duration, args.seed, rig_path)
            r = {"rig": rig_name, "scenario": name, "normal_prior": args.normal_prior,
                 "vertical": args.vertical, "keyframes": evaluate(log, True, args.normal_prior, args.vertical)}
            if not args.no_f2f:
                f2f = evaluate(log, False, args.normal_prior, args.vertical)
                r["frame_to_frame"] = {k: f2f[k] for k in ("end_drift_pct", "max_drift_pct_after_1m", "pos_rmse_m",
                                                          "angle_rmse_deg", "mape_xyz_pct", "rmse_rpy_deg",
                                                          "stage_ms_median")}
            results.append(r)
            print(json.dumps(r), file=sys.stderr)
    print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
