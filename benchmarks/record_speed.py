"""Benchmark: record a 60 s landing scenario (3 external + 1 onboard camera, 640x480, 30 Hz).

Prints JSON: wall time, frame sets per second, real-time factor, peak memory (main process and
the largest render worker), and the log size. Seeded; run it as

    python benchmarks/record_speed.py [--duration 60] [--scenario landing] [--seed 1] [--rig rigs/lab_realistic.toml]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
from pathlib import Path

from sim.record import record
from sim.scenarios import load_scenario
from uavtrack.rig import load_rig


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="landing")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--keep", default=None, help="keep the log at this path")
    ap.add_argument("--rig", default=None, help="rig file (default rigs/lab.toml)")
    args = ap.parse_args(argv)
    sc = load_scenario(args.scenario, duration=args.duration)
    rig = load_rig(args.rig)
    with tempfile.TemporaryDirectory() as d:
        out = Path(args.keep) if args.keep else Path(d) / "bench.mcap"
        st = record(sc, rig, args.seed, out, progress=False)
    self_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    child_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    print(json.dumps({
        "benchmark": "record_speed", "rig": rig.name, "scenario": sc.name, "seed": args.seed, "duration_s": st.duration_s,
        "frame_sets": st.frame_sets, "images": st.images, "wall_s": round(st.wall_s, 2),
        "frame_sets_per_s": round(st.frame_sets_per_s, 1), "realtime_factor": round(st.duration_s / st.wall_s, 2),
        "peak_rss_main_mib": round(self_kb / 1024, 1), "peak_rss_worker_mib": round(child_kb / 1024, 1),
        "log_mib": round(st.bytes / 2**20, 1),
    }, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
