"""The closed loop against an IMU whose samples are stamped late (a real IMU's filter delay, which
the pipeline is not told: a scenario's ``[latency] imu_s``), seeded flights, JSON out.

    python -m benchmarks.imu_delay [--seeds 1,2,3] [--delays 0,0.0025,0.005] [--jobs 2] [--rig R] [--kinds pad,car] [--out F.json]

The pipeline estimates the onboard camera's offset from the IMU and takes it off once it is
shown (the rig's ``onboard_imu_offset``, default "correct"); ``--onboard-imu-offset report``
measures the flights without that.

Per flight: the landing on the pad (``landing``, the rig in view) and on the car (``land_on_car``,
the onboard camera alone, PBVS): how the flight ended, aborted attempts, the touchdown's error and
time, and the fused position RMSE against the truth (``uavtrack report``'s).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path


def flight(kind: str, seed: int, delay_s: float, folder: str, onboard: str = "correct", rig_path: str | None = None) -> dict:
    """One seeded flight with the IMU's stamps ``delay_s`` late: ``kind`` "pad" or "car"."""
    from dataclasses import replace

    from sim.fly import fly
    from sim.scenarios import load_scenario
    from uavtrack.report import compute, load_run
    from uavtrack.rig import DEFAULT_RIG, load_rig

    sc = load_scenario("land_on_car" if kind == "car" else "landing")
    sc = replace(sc, latency=replace(sc.latency, imu_s=delay_s))
    out = Path(folder) / f"{kind}_{seed}_{delay_s:g}.mcap"
    rig = replace(load_rig(rig_path or DEFAULT_RIG), onboard_imu_offset=onboard)
    if kind == "car":
        r = fly(sc, rig, seed, out, mission="land_car", duration=22.0, progress=False)
    else:
        r = fly(sc, rig, seed, out, duration=20.0, progress=False)
    td = r.touchdown or {}
    fused = compute(load_run(out))["sources"]["fused"]["phases"]["all"]
    return {"kind": kind, "seed": seed, "imu_delay_s": delay_s, "final_state": r.final_state,
            "aborts": sum(1 for _, k, t in r.events if k == "controller" and t.startswith("abort")),
            "touchdown_xy_error_m": td.get("xy_error_m"), "touchdown_t_s": td.get("t_s"),
            "on_board": td.get("on_board"), "fused_pos_rmse_m": fused["pos_rmse_m"],
            # the onboard camera's offset from the IMU as the pipeline found it (td, sigma, taken off [ms], shown)
            "onboard_imu_offset_ms": r.onboard_imu_offset_ms}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--delays", default="0,0.0025,0.005", help="IMU stamp delays [s]")
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--onboard-imu-offset", choices=("correct", "report"), default="correct",
                    help="the rig's onboard_imu_offset: take the estimated offset off, or only report it")
    ap.add_argument("--rig", default=None, help="the rig file (default rigs/lab.toml)")
    ap.add_argument("--kinds", default="pad,car", help="which flights: pad, car or both")
    ap.add_argument("--out", default=None, help="JSON file (default: stdout only)")
    args = ap.parse_args()
    kinds = [k for k in args.kinds.split(",") if k]
    if not kinds or any(k not in ("pad", "car") for k in kinds):
        raise SystemExit(f"--kinds: pad and/or car, not {args.kinds!r}")
    seeds = [int(s) for s in args.seeds.split(",")]
    delays = [float(d) for d in args.delays.split(",")]
    with tempfile.TemporaryDirectory() as folder, ProcessPoolExecutor(args.jobs) as pool:
        futs = [pool.submit(flight, k, s, d, folder, args.onboard_imu_offset, args.rig)
                for k in kinds for d in delays for s in seeds]
        runs = [f.result() for f in futs]
    summary = {}
    for k in kinds:
        for d in delays:
            rs = [r for r in runs if r["kind"] == k and r["imu_delay_s"] == d]
            ok = [r for r in rs if r["final_state"] == "done"]
            summary[f"{k}_{d:g}"] = {"flights": len(rs), "landed": len(ok),
                                     "aborts": sum(r["aborts"] for r in rs),
                                     "fused_pos_rmse_m_max": max(r["fused_pos_rmse_m"] for r in rs),
                                     "touchdown_xy_error_m_max": max((r["touchdown_xy_error_m"] for r in ok), default=None)}
    res = {"benchmark": "imu_delay", "rig": args.rig or "rigs/lab.toml", "onboard_imu_offset": args.onboard_imu_offset, "seeds": seeds, "delays_s": delays, "summary": summary, "runs": runs}
    text = json.dumps(res, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
