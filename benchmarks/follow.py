"""Follow a car and land on it (issue targets), seeded closed-loop flights, JSON out.

    python -m benchmarks.follow [--runs 10] [--jobs 2] [--out benchmarks/results/follow.json]

Conditions: following the ``follow_car`` path (1-3 m/s, curves, a stop) with PBVS; landing on the
``land_on_car`` car (1 m/s) with PBVS, with IBVS, and handed to the mock autopilot's precision
landing on LANDING_TARGET (``--landing autopilot``). Per run, from the flight's log against the
simulator's truth: the fraction of onboard frames with the board detected after the first
acquisition and the longest gap; the horizontal following error (the body against the car's
board plus the follow offset, truth; steady phase: after the first 6 s); the board's position and
yaw in the camera (the PnP, each detection) against truth, with its NEES, within 2.5-3.5 m range;
the target filter's world position error; the touchdown (error from the board's centre, vertical
and horizontal speed relative to the roof, what it landed on, aborted attempts, time).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

CONDITIONS = {"follow_pbvs": ("follow_car", "follow", "pbvs", "companion"),
              "land_pbvs": ("land_on_car", "land_car", "pbvs", "companion"),
              "land_ibvs": ("land_on_car", "land_car", "ibvs", "companion"),
              "land_precland": ("land_on_car", "land_car", "pbvs", "autopilot"),
              # the same landing in a 3 m/s wind with turbulence (not in the default set)
              "land_pbvs_wind3": ("land_on_car_windy", "land_car", "pbvs", "companion"),
              "land_ibvs_wind3": ("land_on_car_windy", "land_car", "ibvs", "companion")}
DEFAULT_CONDITIONS = ("follow_pbvs", "land_pbvs", "land_ibvs", "land_precland")


def _interp(ts: np.ndarray, vals: np.ndarray, t: float) -> np.ndarray:
    i = int(np.clip(np.searchsorted(ts, t), 1, len(ts) - 1))
    return vals[i] if abs(ts[i] - t) < abs(ts[i - 1] - t) else vals[i - 1]


def run_one(cond: str, seed: int, rig_path: str | None = None, keep: str | None = None) -> dict:
    from sim.fly import fly
    from sim.scenarios import load_scenario
    from uavtrack.adapters.mcaplog import ReadReport
    from uavtrack.core.target_servo import TargetServoConfig
    from uavtrack.frames import T_from_pq_batch, invert_T, so3_exp, so3_log
    from uavtrack.logformat.runlog import read_run_topics
    from uavtrack.rig import DEFAULT_RIG, load_rig

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    scen, mission, law, landing = CONDITIONS[cond]
    rig = load_rig(rig_path or DEFAULT_RIG)
    with tempfile.TemporaryDirectory() as d:
        out = Path(keep) if keep else Path(d) / "f.mcap"
        r = fly(load_scenario(scen), rig, seed, out, mission=mission, servo=law, landing=landing, progress=False,
                duration=30.0 if landing == "autopilot" else None)
        rt = read_run_topics(out, ReadReport())
    tb = np.array([t for t, _ in rt.truth]) * 1e-9
    pq = np.array([x for _, x in rt.truth])
    Tb = T_from_pq_batch(pq[:, :3], pq[:, 3:])
    tt = np.array(sorted(rt.truth_target)) * 1e-9
    pq = np.array([rt.truth_target[k] for k in sorted(rt.truth_target)])
    Tt = T_from_pq_batch(pq[:, :3], pq[:, 3:])
    T_bc = rig.onboard.T_parent_cam
    off = np.array(TargetServoConfig().follow_offset)
    if mission == "land_car":
        off[:2] = 0.0
    states = sorted(rt.target_state, key=lambda j: j["timestamp_ns"])
    t_s = np.array([j["timestamp_ns"] for j in states]) * 1e-9
    det = np.array([bool(j["detected"]) for j in states])
    res: dict = {"condition": cond, "seed": seed, "rig": rig.name, "final_state": r.final_state, "sim_s": r.sim_s, "wall_s": r.wall_s}
    if det.any():
        first = int(np.argmax(det))
        after = det[first:]
        res["in_image_fraction"] = float(after.mean())
        idx = np.flatnonzero(after)
        res["longest_gap_s"] = float(np.max(np.diff(t_s[first:][idx]))) if len(idx) > 1 else float("inf")
    rel_err, yaw_err, nees, world_err = [], [], [], []
    for j, t in zip(states, t_s):
        T_pad = _interp(tt, Tt, t)
        if j["detected"] and j["t_cam_pad"] is not None:
            T_cam = _interp(tb, Tb, t) @ T_bc
            T_true = invert_T(T_cam) @ T_pad
            rng_m = float(np.linalg.norm(T_true[:3, 3]))
            if 2.5 <= rng_m <= 3.5:
                R_est = so3_exp(np.array(j["r_cam_pad"], float))
                e = np.concatenate([so3_log(T_true[:3, :3] @ R_est.T), np.array(j["t_cam_pad"]) - T_true[:3, 3]])
                rel_err.append(np.linalg.norm(e[3:]))
                # yaw about the board's normal
                yaw_err.append(float(np.degrees(abs(so3_log(T_true[:3, :3].T @ R_est)[2]))))
                C = np.array(j["cov_cam"], float).reshape(6, 6)
                nees.append(float(e @ np.linalg.solve(C, e)))
        if j["position"][0] is not None and j["status"] in ("tracking", "predicting"):
            world_err.append(float(np.linalg.norm(np.array(j["position"]) - T_pad[:3, 3])))
    if rel_err:
        res["target_position_rms_m_3m"] = float(np.sqrt(np.mean(np.square(rel_err))))
        res["target_yaw_rms_deg_3m"] = float(np.sqrt(np.mean(np.square(yaw_err))))
        res["target_nees_3m"] = float(np.mean(nees))
        res["target_samples_3m"] = len(rel_err)
    if world_err:
        res["target_world_rms_m"] = float(np.sqrt(np.mean(np.square(world_err))))
    if mission == "follow":
        sel = tb >= 6.0
        errs = []
        for t, T in zip(tb[sel][::20], Tb[sel][::20]):
            Tp = _interp(tt, Tt, t)
            goal = Tp[:3, 3] + Tp[:3, :3] @ off
            errs.append(float(np.hypot(*(T[:3, 3] - goal)[:2])))
        res["follow_error_rms_m"] = float(np.sqrt(np.mean(np.square(errs))))
        res["follow_error_p95_m"] = float(np.percentile(errs, 95))
    else:
        res["touchdown"] = r.touchdown
        res["aborts"] = sum(1 for _, k, t in r.events if k == "controller" and t.startswith("abort "))
        tr = [(t, text) for t, k, text in r.events if k == "controller" and (text.endswith("->descend") or text.endswith("->precland"))]
        res["first_descent_s"] = tr[0][0] if tr else None
    return res


def _summary(runs: list[dict]) -> dict:
    out: dict = {}
    for cond in CONDITIONS:
        rs = [r for r in runs if r["condition"] == cond]
        if not rs:
            continue
        s: dict = {"runs": len(rs)}
        for k in ("in_image_fraction", "longest_gap_s", "follow_error_rms_m", "target_position_rms_m_3m",
                  "target_yaw_rms_deg_3m", "target_nees_3m", "target_world_rms_m"):
            v = [r[k] for r in rs if k in r]
            if v:
                s[k] = {"median": float(np.median(v)), "worst": float(np.max(v) if k != "in_image_fraction" else np.min(v))}
        tds = [r["touchdown"] for r in rs if r.get("touchdown")]
        if tds:
            e = [t["xy_error_m"] for t in tds]
            s["touchdown_error_p95_m"] = float(np.percentile(e, 95))
            s["touchdown_error_median_m"] = float(np.median(e))
            s["touchdown_vz_rel_max_m_s"] = float(max(abs(t["vz_m_s"]) for t in tds))
            s["touchdown_vxy_rel_max_m_s"] = float(max(t.get("v_xy_rel_m_s", 0.0) for t in tds))
            s["landed_on_board"] = sum(1 for t in tds if t.get("on_board"))
            s["landed"] = sum(1 for r in rs if r["final_state"] == "done")
            s["aborts"] = sum(r.get("aborts", 0) for r in rs)
            # convergence: the first descent (over the board for 1.5 s), and the touchdown, from the start
            fd = [r["first_descent_s"] for r in rs if r.get("first_descent_s") is not None]
            if fd:
                s["first_descent_s_median"] = float(np.median(fd))
            s["touchdown_t_s_median"] = float(np.median([t["t_s"] for t in tds]))
        out[cond] = s
    return out


def _plot_side_by_side(logs: list[str], png: str) -> None:
    """The report's target-servo panels (uavtrack.report.draw_target_servo) for each log, one row each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from uavtrack.report import draw_target_servo, load_run

    fig, axes = plt.subplots(len(logs), 2, figsize=(12, 5 * len(logs)), squeeze=False)
    for row, log in zip(axes, logs):
        draw_target_servo(load_run(log), row[0], row[1], Path(log).stem.replace("land_", "").upper())
    fig.savefig(png, dpi=90, bbox_inches="tight")
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--conditions", default=",".join(DEFAULT_CONDITIONS), help=f"of {', '.join(CONDITIONS)}")
    ap.add_argument("--rig", default=None, help="rig file (default rigs/lab.toml; e.g. rigs/lab_realistic.toml)")
    ap.add_argument("--out", default="benchmarks/results/follow.json")
    ap.add_argument("--plot", default=None, help="PNG: seed 1's landings by PBVS and by IBVS side by side")
    a = ap.parse_args()
    conds = a.conditions.split(",")
    tasks = [(c, seed) for c in conds for seed in range(1, a.runs + 1)]
    keep_dir = Path(tempfile.mkdtemp(prefix="follow-"))
    keeps = [str(keep_dir / f"{c}.mcap") if a.plot and seed == 1 and c in ("land_pbvs", "land_ibvs") else None
             for c, seed in tasks]
    with ProcessPoolExecutor(a.jobs) as ex:
        runs = list(ex.map(run_one, *zip(*tasks), [a.rig] * len(tasks), keeps))
    if a.plot:
        _plot_side_by_side([k for k in keeps if k], a.plot)
    result = {"benchmark": "follow", "rig": a.rig or "rigs/lab.toml", "runs_per_condition": a.runs, "summary": _summary(runs), "runs": runs}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(result, indent=1, default=float))
    print(json.dumps(result["summary"], indent=1))


if __name__ == "__main__":
    main()
