"""Benchmark: offsets nobody told us. The cameras' stamps carry constant errors of +3.2 / -8.7 /
+9.6 ms (the simulator's ``stamp_error_s``, in no file the pipeline reads as such) on top of known
offsets 0/5/11 ms, jitter, stamp noise and drops (``benchmarks.clocks``'s last case). The pipeline
runs with the rig's ``stamp_errors = "correct"``: each camera's error relative to the others
(core/clockcal.py) and the cameras' common offset from the IMU (fusion/timeshift.py) are estimated
online and used. Reported: both estimates against the truth after 10 s and at the end with their
sigmas, and the rig's and the fused position RMSE against the truth at the poses' times (after
10 s), beside the same trajectory with synchronised cameras. JSON out.

    python -m benchmarks.clock_offsets [--scenarios cruise,aggressive] [--duration 20] [--seed 1]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from benchmarks.clocks import arguments, case_log
from benchmarks.rig_tracking import OUT
from uavtrack.adapters.mcaplog import McapLogWriter, read_attachments, read_messages
from uavtrack.logformat import load_rig_from_log, load_truth
from uavtrack.pipeline import Pipeline, run_log

UNKNOWN_CASE = 6  # benchmarks.clocks CASES index: unknown stamp errors


def _with_correction(log: Path, out: Path) -> None:
    """A copy of ``log`` whose embedded rig says ``stamp_errors = "correct"``."""
    w = McapLogWriter(out)
    for name, d in read_attachments(log).items():
        if name == "rig.toml":
            text = d.decode()
            d = text.replace("\n[", '\nstamp_errors = "correct"\n\n[', 1).encode()
        w.attach(name, d, "application/toml")
    for m in read_messages(log):
        w.write_copy(m)
    w.close()


def _rmse(est: list, truth, after_ns: int) -> float:
    """Position RMSE [m] of the valid estimates at or after ``after_ns`` against the truth at their times."""
    e = [np.linalg.norm(x.T_world_body[:3, 3] - truth.position_at(x.t_ns)) for x in est if x.valid and x.t_ns >= after_ns]
    return float(np.sqrt(np.mean(np.square(e)))) if e else float("nan")


def run(log: Path) -> dict:
    rig = load_rig_from_log(log)
    truth = load_truth(log)
    e_true = np.array([c.stamp_error_s for c in rig.cameras])
    rel = (e_true - e_true.mean()) * 1e3
    snap: dict = {}

    def snapshot(pipe: Pipeline, t_ns: int | None) -> None:
        """The estimates after 10 s and at the end."""
        key = "end" if t_ns is None else "10s"
        if key in snap or (t_ns is not None and t_ns < 10e9):
            return
        assert pipe.tracker is not None
        st = pipe.tracker.stamp_errors
        snap[key] = {"camera_imu_ms": pipe.timeshift.td * 1e3, "camera_imu_sigma_ms": pipe.timeshift.sigma * 1e3,
                     "camera_imu_misfit_ms": pipe.timeshift.td * 1e3 - e_true.mean() * 1e3,
                     "stamp_errors_misfit_ms": {c.name: float(x * 1e3 - r) for c, x, r in zip(rig.cameras, st.e, rel)},
                     "stamp_errors_sigma_ms": {c.name: float(s * 1e3) for c, s in zip(rig.cameras, st.sigma)}}

    res = run_log(log, fusion="ekf", observe=snapshot)
    return {"true_stamp_errors_ms": (e_true * 1e3).tolist(), "true_camera_imu_ms": float(e_true.mean() * 1e3), **snap,
            "rig_pos_rmse_after_10s_m": _rmse(res.rig_estimates, truth, int(10e9)),
            "fused_pos_rmse_after_10s_m": _rmse(res.fused_estimates, truth, int(10e9))}


def main(argv: list[str] | None = None) -> int:
    args = arguments(__doc__ or "", argv)
    results = []
    for name in args.scenarios.split(","):
        r: dict = {"scenario": name}
        for label, k in (("synchronised", 0), ("unknown stamp errors", UNKNOWN_CASE)):
            log = case_log(name, args.duration, args.seed, k)
            fixed = OUT / f"clocks_{name}_{args.duration:g}_{args.seed}_{k}_correct.mcap"
            if not fixed.exists():
                _with_correction(log, fixed)
            r[label] = run(fixed)
        print(json.dumps(r), file=sys.stderr)
        results.append(r)
    print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
