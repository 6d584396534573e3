"""Benchmark: a landing from (0.3, -0.2, 1.2) in still air and in `landing_windy` (3 m/s, sigma 0.5),
the latter with and without the mock autopilot's velocity-loop integral (MPC_XY_VEL_I_ACC): where
the vehicle settles over 15-25 s (its horizontal offset from the pad), touchdown, the controller's
events, the fused estimate's RMSE and NEES. JSON to benchmarks/results/closed_loop_windy_first.json.

    python benchmarks/closed_loop_wind_offset.py
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np

from sim.fly import fly
from sim.scenarios import load_scenario
from uavtrack.report import compute, flatten, load_run
from uavtrack.rig import DEFAULT_RIG, load_rig

CASES = {"landing": ("landing", None), "landing_windy": ("landing_windy", None),
         "landing_windy_no_velocity_integral": ("landing_windy", {"MPC_XY_VEL_I_ACC": 0.0})}


def main() -> None:
    rig = load_rig(DEFAULT_RIG)
    tmp = Path(tempfile.mkdtemp(prefix="uavtrack_wind_"))
    out = {}
    for case, (scen, params) in CASES.items():
        log = tmp / f"{case}.mcap"
        r = fly(load_scenario(scen), rig, 1, log, start=(0.3, -0.2, 1.2), duration=25.0, progress=False,
                autopilot_params=params)
        run = load_run(log)
        t = run.truth.t_ns * 1e-9
        xy = run.truth.T[(t > 15) & (t < 25), :2, 3]
        f = flatten(compute(run))
        out[case] = {"final_state": r.final_state, "touchdown": r.touchdown, "autopilot_params": params,
                     "xy_offset_from_pad_m_median_15_25s": float(np.median(np.hypot(*xy.T))) if len(xy) else None,
                     "xy_offset_mean_vector_m": xy.mean(0).tolist() if len(xy) else None,
                     "xy_std_m": xy.std(0).tolist() if len(xy) else None,
                     "rig_pos_rmse_m": f.get("rig.all.pos_rmse_m"), "rig_availability_pct": f.get("rig.availability_pct"),
                     "fused_pos_rmse_m": f.get("fused.all.pos_rmse_m"), "fused_nees_pos": f.get("fused.all.nees_pos"),
                     "events": [e for e in r.events if e[1] == "controller"][:12], "wall_s": r.wall_s}
    text = json.dumps(out, indent=1, default=str)
    print(text)
    (Path(__file__).resolve().parent / "results" / "closed_loop_windy_first.json").write_text(text)


if __name__ == "__main__":
    main()
