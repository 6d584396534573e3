"""Benchmark: rig tracking with cameras that are not synchronised (known offsets, exposure jitter,
stamp noise, dropped frames; the simulator's clock keys) against the same trajectory with a
synchronised rig: position RMSE (truth at each set's time), the multi-view share, and the same sets
without the motion model that moves each observation to the set's time (camera stamps and
rolling-shutter rows); with unknown stamp errors, the tracker's estimate of them and the RMSE with
the estimate applied. JSON out.

    python -m benchmarks.clocks [--scenarios cruise,aggressive] [--duration 20] [--seed 1]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from benchmarks.rig_tracking import OUT
from sim.evaluate import track_against_truth
from sim.record import record
from sim.rigvariants import with_clocks
from sim.scenarios import load_scenario

JITTER = {"time_jitter_s": 0.001, "stamp_noise_s": 0.0002, "drop_rate": 0.01}
UNKNOWN = [0.0032, -0.0087, 0.0096]  # the cameras' stamp errors no file records [s]
CASES = [("synchronised", [0, 0, 0], {}), ("offsets 0/5/11 ms", [0, 5, 11], {}),
         ("offsets 0/5/11 ms + 1 ms jitter, 0.2 ms stamp noise, 1 % drops", [0, 5, 11], JITTER),
         ("offsets 0/13.7/27.2 ms + jitter, noise, drops", [0, 13.7, 27.2], JITTER),
         ("offsets 0/13.7/27.2 ms + jitter, noise, drops + 15 ms rolling shutter", [0, 13.7, 27.2],
          {**JITTER, "readout_s": 0.015}),
         ("synchronised, 15 ms rolling shutter", [0, 0, 0], {"readout_s": 0.015}),
         ("offsets 0/5/11 ms + jitter, noise, drops + unknown stamp errors +3.2/-8.7/+9.6 ms", [0, 5, 11],
          {**JITTER, "stamp_error_s": UNKNOWN}),
         ("offsets 0/5/11 ms, two cameras at 30 Hz and one at 60 Hz", [0, 5, 11], {"rate_hz": [30.0, 30.0, 60.0]})]


def arguments(doc: str, argv: list[str] | None) -> argparse.Namespace:
    """The clock benchmarks' command line: scenarios, duration, seed."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", default="cruise,aggressive")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    OUT.mkdir(exist_ok=True)
    return args


def case_log(name: str, duration: float, seed: int, k: int) -> Path:
    """The recording of ``CASES[k]`` on scenario ``name`` (made once, then reused)."""
    _, offs, keys = CASES[k]
    log = OUT / f"clocks_{name}_{duration:g}_{seed}_{k}.mcap"
    if not log.exists():
        record(load_scenario(name, duration=duration), with_clocks([o / 1000 for o in offs], **keys), seed, log,
               progress=False)
    return log


def main(argv: list[str] | None = None) -> int:
    args = arguments(__doc__ or "", argv)
    results = []
    for name in args.scenarios.split(","):
        base = None
        for k, (case, _, keys) in enumerate(CASES):
            log = case_log(name, args.duration, args.seed, k)
            r = {"scenario": name, "case": case, **track_against_truth(log, True, apply_stamp_errors=False),
                 "without_motion_model": track_against_truth(log, False)}
            if "stamp_error_s" in keys:
                r["stamp_errors_applied"] = track_against_truth(log, True, apply_stamp_errors=True)
            base = base or r["pos_rmse_m"]
            r["rmse_vs_synchronised"] = r["pos_rmse_m"] / base
            print(json.dumps(r), file=sys.stderr)
            results.append(r)
    print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
