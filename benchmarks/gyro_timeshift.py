"""Benchmark: the onboard camera's offset from the IMU (``fusion/timeshift.GyroTimeshift``) on the
simulator's gyro and camera rotations with 0.1 mrad of noise (``sim.imu.camera_gyro_stream``):
the estimate and its sigma against the truth, whether it is shown (taken off), and its cost per
camera frame. Seeded; JSON out.

    python -m benchmarks.gyro_timeshift [--seeds 4,5,6] [--seconds 10] [--out F.json]

Cases: the closed loop's wobble (the rocking an IMU stamped 5 ms late set off in the car
landing), the aggressive flight, and smooth flights (hover, landing) whose rates change between
frames by less than the gyro's noise: there it must stay unsure and show nothing.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from sim.imu import camera_gyro_stream
from uavtrack.fusion.timeshift import GyroTimeshift

CASES = [(None, -0.005), (None, 0.0025), (None, 0.0), ("aggressive", -0.005), ("aggressive", 0.0),
         ("hover", -0.005), ("hover", 0.0), ("landing", -0.005), ("landing", 0.0)]


def run(scenario: str | None, td_true: float, seconds: float, seed: int) -> dict:
    stream = camera_gyro_stream(scenario, td_true, seconds, seed)
    est = GyroTimeshift()
    frames = 0
    t0 = time.perf_counter()
    for ev in stream:
        if ev[0] == "imu":
            est.add_imu(ev[1], ev[2])
        else:
            est.add_motion(*ev[1:])
            frames += 1
    wall = time.perf_counter() - t0
    return {"scenario": scenario or "wobble", "seed": seed, "td_true_ms": td_true * 1e3, "td_ms": est.td * 1e3,
            "sigma_ms": est.sigma * 1e3, "error_ms": (est.td - td_true) * 1e3, "shown": est.shown,
            "updates": est.updates, "frames": frames, "ms_per_frame": wall / max(frames, 1) * 1e3}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="4,5,6")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--out", default=None, help="JSON file (default: stdout only)")
    args = ap.parse_args()
    runs = [run(sc, td, args.seconds, int(s)) for s in args.seeds.split(",") for sc, td in CASES]
    text = json.dumps({"benchmark": "gyro_timeshift", "seconds": args.seconds, "runs": runs}, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
