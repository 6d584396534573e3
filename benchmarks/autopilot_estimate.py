"""Benchmark: how far the mock autopilot's own estimate is from the truth in a closed-loop run log.

The autopilot reports its estimate in LOCAL_POSITION_NED (position and velocity, the velocity its
cascade flies on once vision is fused); ``uavtrack fly`` logs that message decoded
(``/mavlink/LOCAL_POSITION_NED``, direction "in") beside the truth. Per log: RMS and p95 of the
horizontal and vertical velocity error and of the position error, after vision is fused
(``--after`` seconds, default 2). JSON out.

    uavtrack fly --scenario landing --seed 3 --start 0.25,-0.2,0.9 --duration 16 --out runs/f.mcap
    python -m benchmarks.autopilot_estimate runs/f.mcap [--out results/autopilot_estimate.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from uavtrack.adapters import mavlink as ml
from uavtrack.adapters.mcaplog import read_messages
from uavtrack.logformat import topics as tp
from uavtrack.logformat.recording import load_truth


def measure(path: Path, after_s: float) -> dict:
    truth = load_truth(path)
    dv, dp = [], []
    for m in read_messages(path, {tp.mavlink_decoded("LOCAL_POSITION_NED")}):
        j = json.loads(m.data)
        if j.get("direction") != "in" or m.log_time_ns * 1e-9 < after_s:
            continue
        i = truth.index_at(m.log_time_ns)
        v = ml.world_from_ned([j["vx"], j["vy"], j["vz"]])
        p = ml.world_from_ned([j["x"], j["y"], j["z"]])
        dv.append(v - truth.velocity[i])
        dp.append(p - truth.T_world_body[i][:3, 3])
    if not dv:
        return {"log": str(path), "samples": 0}
    dv_a, dp_a = np.array(dv), np.array(dp)
    h, z = np.hypot(dv_a[:, 0], dv_a[:, 1]), np.abs(dv_a[:, 2])
    pe = np.linalg.norm(dp_a, axis=1)
    return {"log": str(path), "samples": len(dv),
            "velocity_error_xy_m_s": {"rms": float(np.sqrt(np.mean(h**2))), "p95": float(np.percentile(h, 95))},
            "velocity_error_z_m_s": {"rms": float(np.sqrt(np.mean(z**2))), "p95": float(np.percentile(z, 95))},
            "position_error_m": {"rms": float(np.sqrt(np.mean(pe**2))), "p95": float(np.percentile(pe, 95))}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("logs", nargs="+", type=Path)
    ap.add_argument("--after", type=float, default=2.0, help="ignore the first seconds (before vision is fused)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    res = {"runs": [measure(p, args.after) for p in args.logs]}
    text = json.dumps(res, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
