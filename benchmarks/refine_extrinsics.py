"""Benchmark: the extrinsics refined while tracking (``uavtrack replay --refine-extrinsics``).

A cruise recording on ``rigs/lab.toml`` is replayed with the rig's cameras off by ``--mm`` and
``--deg`` per camera (``sim.rigvariants.with_extrinsic_error``, one seed per perturbation). Per
seed: each camera's relative error (after the best rigid alignment of the camera set, gauge-free)
of the start rig and of the refined rig (``OUT.rig.toml``); the same after the best similarity
alignment (what is left once the rig's scale is taken out: the refinement holds the start rig's
scale, see ``uavtrack/core/extrinsics.py``); the rig's position RMSE after aligning the trajectory
to the truth by the best rigid transform (as evo does), for the true rig, the start rig, the
refining run itself (whole and its second half) and a second replay with the refined rig. JSON out.

    python -m benchmarks.refine_extrinsics [--seeds 1,2] [--duration 60] [--mm 2] [--deg 0.1]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.rig_tracking import OUT, ensure_log
from sim.rigvariants import with_extrinsic_error
from uavtrack.core.wand import align_poses, rigid_align
from uavtrack.frames import so3_log
from uavtrack.replay import ReplayOptions, replay
from uavtrack.report import load_run, truth_at
from uavtrack.rig import load_rig

ROOT = Path(__file__).resolve().parents[1]
LAB = ROOT / "rigs" / "lab.toml"


def relative_errors(rig_path: Path, truth_path: Path = LAB) -> dict:
    """Per camera [mm, deg] after the best rigid alignment of the camera set to the truth's, and
    the centre error [mm] after the best similarity alignment with its scale."""
    truth, got = load_rig(truth_path), load_rig(rig_path)
    Tt = np.array([c.T_parent_cam for c in truth.cameras])
    Tg = np.array([got.camera(c.name).T_parent_cam for c in truth.cameras])
    G = align_poses(Tg, Tt)
    rel = {c.name: {"mm": float(np.linalg.norm((G @ a)[:3, 3] - b[:3, 3]) * 1e3),
                    "deg": float(np.degrees(np.linalg.norm(so3_log((G @ a)[:3, :3].T @ b[:3, :3]))))}
           for c, a, b in zip(truth.cameras, Tg, Tt)}
    A, B = Tg[:, :3, 3], Tt[:, :3, 3]
    ca, cb = A.mean(0), B.mean(0)
    U, S, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    s = float(np.trace(np.diag(S) @ D) / np.sum((A - ca) ** 2))
    res = np.linalg.norm(s * (A - ca) @ R.T + cb - B, axis=1) * 1e3
    return {"relative": rel, "scale_vs_truth": 1.0 / s,
            "after_similarity_mm": {c.name: float(r) for c, r in zip(truth.cameras, res)}}


def aligned_rmse(out: Path, second_half: bool = False) -> float:
    """The rig's position RMSE [m] after the best rigid alignment of its trajectory to the truth."""
    run = load_run(out)
    tr = run.sources["rig"]
    T_ref, ok = truth_at(run.truth, tr.t_ns)
    A, B = tr.T[ok][:, :3, 3], T_ref[ok][:, :3, 3]
    if second_half:
        A, B = A[len(A) // 2:], B[len(B) // 2:]
    R, t = rigid_align(A, B)
    return float(np.sqrt(np.mean(np.sum((A @ R.T + t - B) ** 2, axis=1))))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="1,2")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--mm", type=float, default=2.0)
    ap.add_argument("--deg", type=float, default=0.1)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "refine_extrinsics.json"))
    args = ap.parse_args(argv)
    OUT.mkdir(parents=True, exist_ok=True)
    log = ensure_log("cruise", args.duration, 1)
    true_out = OUT / f"refine_true_{args.duration:g}.mcap"
    replay(log, true_out, ReplayOptions(progress=False))
    results = {"scenario": "cruise", "duration_s": args.duration, "perturbation": {"mm": args.mm, "deg": args.deg},
               "true_rig_aligned_rmse_mm": aligned_rmse(true_out) * 1e3,
               "true_rig_aligned_rmse_second_half_mm": aligned_rmse(true_out, True) * 1e3, "seeds": []}
    for seed in [int(s) for s in args.seeds.split(",")]:
        start = OUT / f"refine_start_{seed}.toml"
        start.write_text(with_extrinsic_error(LAB, args.mm, args.deg, seed))
        outs = {k: OUT / f"refine_{k}_{seed}.mcap" for k in ("start", "refining", "refined")}
        replay(log, outs["start"], ReplayOptions(progress=False, rig=str(start)))
        t0 = time.perf_counter()
        res = replay(log, outs["refining"], ReplayOptions(progress=False, rig=str(start), refine_extrinsics=True))
        wall = time.perf_counter() - t0
        if res.refined_rig is None:
            results["seeds"].append({"seed": seed, "error": "no refined rig written"})
            continue
        replay(log, outs["refined"], ReplayOptions(progress=False, rig=str(res.refined_rig)))
        r = {"seed": seed, "start": relative_errors(start), "refined": relative_errors(res.refined_rig),
             "frames": res.extrinsics["frames"] if res.extrinsics else 0, "refining_replay_wall_s": wall,
             "aligned_rmse_mm": {"start_rig": aligned_rmse(outs["start"]) * 1e3,
                                 "refining_run": aligned_rmse(outs["refining"]) * 1e3,
                                 "refining_run_second_half": aligned_rmse(outs["refining"], True) * 1e3,
                                 "refined_rig": aligned_rmse(outs["refined"]) * 1e3}}
        r["aligned_rmse_ratio_refined_vs_true"] = r["aligned_rmse_mm"]["refined_rig"] / results["true_rig_aligned_rmse_mm"]
        r["shrink"] = {c: {"mm": r["start"]["relative"][c]["mm"] / r["refined"]["relative"][c]["mm"],
                           "deg": r["start"]["relative"][c]["deg"] / r["refined"]["relative"][c]["deg"]}
                       for c in r["start"]["relative"]}
        print(json.dumps(r), file=sys.stderr)
        results["seeds"].append(r)
    Path(args.out).write_text(json.dumps(results, indent=1))
    print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
