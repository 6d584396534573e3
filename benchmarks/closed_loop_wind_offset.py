"""Benchmark: a landing from (0.3, -0.2, 1.2) in still air and in `landing_windy` (3 m/s, sigma 0.5):
where the vehicle settles over 15-25 s (its horizontal offset from the pad), touchdown, the
controller's events. JSON to benchmarks/results/closed_loop_windy_first.json.

    python benchmarks/closed_loop_wind_offset.py
"""
import json
import tempfile
from pathlib import Path

import numpy as np
from sim.fly import fly
from sim.scenarios import load_scenario
from uavtrack.report import load_run
from uavtrack.rig import DEFAULT_RIG, load_rig
rig = load_rig(DEFAULT_RIG)
out = {}
tmp = tempfile.mkdtemp(prefix="uavtrack_wind_")
for name in ("landing", "landing_windy"):
    r = fly(load_scenario(name), rig, 1, f"{tmp}/{name}.mcap", start=(0.3, -0.2, 1.2), duration=25.0, progress=False)
    tr = load_run(f"{tmp}/{name}.mcap").truth
    t = tr.t_ns * 1e-9
    late = (t > 15) & (t < 25)
    xy = tr.T[late, :2, 3]
    out[name] = {"final_state": r.final_state, "touchdown": r.touchdown,
                 "xy_offset_from_pad_m_median_15_25s": float(np.median(np.hypot(*xy.T))),
                 "xy_offset_mean_vector_m": xy.mean(0).tolist(), "xy_std_m": xy.std(0).tolist(),
                 "events": [e for e in r.events if e[1] == "controller"][:12], "wall_s": r.wall_s}
print(json.dumps(out, indent=1, default=str))
json.dump(out, open(str(Path(__file__).resolve().parent / "results" / "closed_loop_windy_first.json"), "w"), indent=1, default=str)
