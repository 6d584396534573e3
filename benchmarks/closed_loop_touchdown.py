"""Benchmark: where a calm landing's touchdown error comes from. JSON out.

Flies ``--starts`` landings in calm air from the weather table's seeded starts (as
``benchmarks/closed_loop.py --weather --conditions calm``) and records the mock autopilot's own
position estimate beside the truth at every dynamics step. At contact it splits the horizontal
touchdown error (truth - pad) into the autopilot estimator's error (estimate - truth) and what
the control loop left (estimate - pad: where the autopilot believed itself), with the
estimator's RMS error per axis over the last 0.5 s before contact.

    python -m benchmarks.closed_loop_touchdown [--starts 4] [--autopilot-param EKF2_EVP_NOISE=0.01 ...]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from sim.autopilot.core import MockAutopilot
from sim.fly import fly
from sim.scenarios import load_scenario
from uavtrack.rig import DEFAULT_RIG, load_rig


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--starts", type=int, default=4)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--autopilot-param", action="append", default=[], metavar="NAME=VALUE")
    args = ap.parse_args(argv)
    params = {k: float(v) for k, _, v in (p.partition("=") for p in args.autopilot_param)} or None
    log: list[tuple] = []
    step = MockAutopilot.step

    def logged(self, dt):  # noqa: ANN001, ANN202 - the autopilot's step, with its estimate and the truth kept
        r = step(self, dt)
        log.append((self.now, *self.state.p_world, *self.est.p_est))
        return r

    MockAutopilot.step = logged  # type: ignore[method-assign]
    rig = load_rig(DEFAULT_RIG)
    pad = rig.pad_position[:2]
    rng = np.random.default_rng(args.seed)  # the weather table's starts
    tmp = Path(tempfile.mkdtemp(prefix="uavtrack_td_"))
    out = []
    for i in range(args.starts):
        start = (float(rng.uniform(-2.0, 2.0)), float(rng.uniform(-2.0, 2.0)), float(rng.uniform(0.8, 2.2)))
        log.clear()
        r = fly(load_scenario("landing", duration=60.0), rig, args.seed + i, tmp / f"l{i}.mcap", progress=False,
                start=start, autopilot_params=params)
        if not r.touchdown:
            out.append({"start": start, "touchdown": None})
            continue
        a = np.array(log)
        k = int(np.searchsorted(a[:, 0] - a[0, 0], r.touchdown["t_s"]))
        last = slice(max(k - 500, 0), k)  # 0.5 s at the 1 ms dynamics step
        out.append({"start": start, "touchdown_xy_error_m": r.touchdown["xy_error_m"],
                    "truth_minus_pad_m": (a[k - 1, 1:3] - pad).tolist(),
                    "estimate_minus_truth_m": (a[k - 1, 4:6] - a[k - 1, 1:3]).tolist(),
                    "estimate_minus_pad_m": (a[k - 1, 4:6] - pad).tolist(),
                    "estimate_error_rms_last_0.5s_m": np.sqrt(np.mean((a[last, 4:6] - a[last, 1:3]) ** 2, axis=0)).tolist()})
        for p in tmp.glob(f"l{i}.*"):
            p.unlink()
    json.dump({"autopilot_params": params, "landings": out}, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
