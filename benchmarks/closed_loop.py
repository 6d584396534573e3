"""Benchmark: the closed loop (``uavtrack fly``) against the issue's figures. JSON out.

- landings from ``--starts`` seeded start positions over the volume: touchdown error (p95, max),
  vertical speed at touchdown, ground contact before the final descent;
- one external camera blinded for the whole descent;
- all external cameras blind for 3 s during the descent (hold on odometry + IMU, resume, land);
- link loss (the companion stops sending at 8 s): the autopilot's failsafe holds, then lands;
- height control: a 1 m step (1.0 -> 2.0 m), settling time to 2 %, overshoot, steady-state error;
- real time (``--realtime``): latency from image to setpoint leaving the socket, setpoint rate.

    python -m benchmarks.closed_loop [--starts 10] [--seed 1] [--no-realtime]
    python -m benchmarks.closed_loop --scenario landing_windy --landings-only [--starts 6]   # in weather
    python -m benchmarks.closed_loop --weather [--starts 20] [--jobs 2] --out W.json  # the weather issue's table

``--weather``: 20 landings from seeded starts per condition (calm; 3 m/s mean with turbulence sigma
0.3 and 0.5 m/s; gusts to 5 m/s, ``landing_gusty``), each counting its aborted attempts, and the
1 m height step in 3 m/s wind; ``--jobs`` landings at once (one process each).
    python -m benchmarks.closed_loop --only-realtime 2      # the real-time figures alone, on a quiet machine
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from sim.fly import fly
from sim.scenarios import load_scenario
from uavtrack.rig import DEFAULT_RIG, load_rig


def _accuracy(out: Path) -> dict:
    """The flight's rig and fused position RMSE [mm] and mean NEES over the whole run (its report)."""
    from uavtrack.report import compute, load_run

    src = compute(load_run(out))["sources"]
    return {k: {"pos_rmse_mm": 1e3 * src[k]["phases"]["all"]["pos_rmse_m"],
                "nees_pos": src[k]["phases"]["all"].get("nees_pos")} for k in ("rig", "fused") if k in src}


def _land(rig, sc, seed, out, **kw) -> dict:
    r = fly(sc, rig, seed, out, progress=False, **kw)
    td = r.touchdown or {}
    return {"start": kw.get("start"), "final_state": r.final_state, "touchdown": td, "early_contact": r.early_contact,
            "accuracy": _accuracy(out),
            "sim_s": r.sim_s, "wall_s": r.wall_s,
            "events": [(round(t, 2), k, x) for t, k, x in r.events if "vision" not in x][:40],
            "latency_ms": {"p50": float(np.percentile(r.latency_ms, 50)), "p99": float(np.percentile(r.latency_ms, 99))}
            if r.latency_ms else None,
            "setpoint_rate_min_hz": float(1 / max(r.setpoint_gaps_s)) if r.setpoint_gaps_s else None,
            "height_log": r.height_log}


def _attempts(events: list) -> int:
    return 1 + sum(1 for _, k, x in events if k == "controller" and x.startswith("abort "))


def _land_job(job: tuple) -> dict:
    """One landing of the weather table (a process of its own): (condition, i, seed, start, tmp,
    autopilot parameters or None, controller settings or None)."""
    cond, i, seed, start, tmp, ap_params, servo_params, latency_scale = job
    rig = load_rig(DEFAULT_RIG)
    sc = _condition(cond)
    if latency_scale != 1.0:  # the loop's delays scaled (a slower camera and autopilot)
        from dataclasses import replace

        lat = sc.latency
        sc = replace(sc, latency=replace(lat, image_s=lat.image_s * latency_scale,
                                          image_jitter_s=lat.image_jitter_s * latency_scale,
                                          actuation_s=lat.actuation_s * latency_scale))
    r = _land(rig, sc, seed, Path(tmp) / f"{cond}{i}.mcap", start=start, autopilot_params=ap_params,
              servo_params=servo_params)
    r.pop("height_log")
    r["attempts"] = _attempts(r["events"])
    Path(tmp, f"{cond}{i}.mcap").unlink(missing_ok=True)
    Path(tmp, f"{cond}{i}.tlog").unlink(missing_ok=True)
    return r


WEATHER = ("calm", "wind3_sigma0.3", "wind3_sigma0.5", "gusts5")


def _condition(name: str):  # noqa: ANN202 - a sim.scenarios.Scenario
    from dataclasses import replace

    if name == "calm":
        return load_scenario("landing", duration=60.0)
    if name == "gusts5":
        return load_scenario("landing_gusty", duration=60.0)
    sc = load_scenario("landing_windy", duration=60.0)  # 3 m/s, sigma 0.5
    if name == "wind3_sigma0.3":
        sc = replace(sc, wind=replace(sc.wind, sigma_m_s=0.3))
    return sc


def _summary(runs: list[dict]) -> dict:
    td = [r["touchdown"] for r in runs if r["touchdown"] and r["final_state"] == "done"]
    err = np.array([t["xy_error_m"] for t in td])
    vz = np.array([abs(t["vz_m_s"]) for t in td])
    tilt = np.array([max(t.get("tilt_deg", 0.0), t.get("tilt_final_max_deg", 0.0)) for t in td])
    att = np.array([r["attempts"] for r in runs])
    return {"runs": len(runs), "landed": len(td),
            "xy_error_p50_m": float(np.percentile(err, 50)) if len(err) else None,
            "xy_error_p95_m": float(np.percentile(err, 95)) if len(err) else None,
            "xy_error_max_m": float(err.max()) if len(err) else None,
            "vz_max_m_s": float(vz.max()) if len(vz) else None,
            # tip-over: the largest tilt over the final descent and at contact (a quadrotor on skids
            # tips past ~30-45 deg; PX4's land detector wants < ~8 deg)
            "tilt_max_deg": float(tilt.max()) if len(tilt) else None,
            "early_contacts": sum(r["early_contact"] for r in runs),
            "aborts": int(att.sum() - len(att)),
            "landed_within_2_attempts_pct": 100.0 * sum(r["final_state"] == "done" and r["attempts"] <= 2
                                                         for r in runs) / max(len(runs), 1),
            "final_states": {k: sum(r["final_state"] == k for r in runs) for k in sorted({r["final_state"] for r in runs})},
            "sim_s_median": float(np.median([r["touchdown"]["t_s"] for r in runs if r["touchdown"]]))
            if td else None}


def weather(args: argparse.Namespace) -> int:
    import multiprocessing as mp

    from tqdm import tqdm

    tmp = Path(tempfile.mkdtemp(prefix="uavtrack_wx_"))
    conds = args.conditions.split(",") if args.conditions else list(WEATHER)
    ap_params = _params(args.autopilot_param)
    servo_params = _params(args.servo_param)
    only = {int(x) for x in args.only_starts.split(",")} if args.only_starts else None
    jobs = []
    for cond in conds:
        rng = np.random.default_rng(args.seed)  # the same starts in every condition
        for i in range(args.starts):
            start = (float(rng.uniform(-2.0, 2.0)), float(rng.uniform(-2.0, 2.0)), float(rng.uniform(0.8, 2.2)))
            if only is None or i in only:
                jobs.append((cond, i, args.seed + i, start, str(tmp), ap_params, servo_params, args.latency_scale))
    res: dict = {"conditions": {}, "starts": args.starts, "seed": args.seed, "autopilot_params": ap_params,
                 "servo_params": servo_params, "only_starts": sorted(only) if only else None,
                 "latency_scale": args.latency_scale}
    runs: dict[str, list] = {c: [] for c in conds}
    with mp.get_context("fork").Pool(args.jobs, maxtasksperchild=1) as pool:
        for job, r in zip(jobs, tqdm(pool.imap(_land_job, jobs), total=len(jobs), desc="landings")):
            r.pop("latency_ms", None)
            runs[job[0]].append(r)
    for c in conds:
        res["conditions"][c] = {"summary": _summary(runs[c]), "landings": [
            {**{k: r[k] for k in ("start", "final_state", "touchdown", "early_contact", "attempts", "wall_s")},
             # the controller's decisions (aborts, lulls, retries: where the figures above come from)
             "decisions": [(t, x) for t, k, x in r["events"] if k == "controller"]}
            for r in runs[c]]}
        print(c, json.dumps(res["conditions"][c]["summary"]), file=sys.stderr)
    if args.no_height_step:
        return _emit(res, args.out)
    # the height step in 3 m/s wind (turbulence sigma 0.3)
    from dataclasses import replace

    rig = load_rig(DEFAULT_RIG)
    hv = load_scenario("hover", duration=14.0)
    hv = replace(hv, wind=replace(_condition("wind3_sigma0.3").wind))
    r = fly(hv, rig, args.seed, tmp / "height.mcap", mission="height", start=(0.0, 0.0, 1.0),
            height_steps=[(0.0, 1.0), (6.0, 2.0)], progress=False, autopilot_params=ap_params,
            servo_params=servo_params)
    res["height_step_wind3"] = _height_step(np.array(r.height_log), 6.0, 1.0, 2.0)
    return _emit(res, args.out)


def _median(xs: list) -> float | None:
    v = [x for x in xs if x is not None]
    return float(np.median(v)) if v else None


def _params(items: list[str]) -> dict[str, float] | None:
    """NAME=VALUE strings as a dict of numbers (None when there are none)."""
    out = {}
    for p in items:
        k, eq, v = p.partition("=")
        if not eq:
            raise SystemExit(f"{p!r}: expected NAME=VALUE")
        out[k.strip()] = float(v)
    return out or None


def _height_step(h: np.ndarray, t_step: float, z0: float, z1: float) -> dict:
    after = h[h[:, 0] >= t_step]
    z = after[:, 1]
    outside = after[np.abs(z - z1) > 0.02 * abs(z1 - z0), 0]
    return {"from_m": z0, "to_m": z1, "overshoot_pct": float(100 * max(z.max() - z1, 0) / abs(z1 - z0)),
            "settle_2pct_s": float((outside.max() if len(outside) else t_step) - t_step),
            "steady_state_error_m": float(abs(np.mean(z[-30:]) - z1))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--starts", type=int, default=10)
    ap.add_argument("--rig-errors", choices=("white", "markov"), default="white",
                    help="the fusion's model of the rig's correlated errors (landings from seeded starts)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--rig", default=DEFAULT_RIG, help="the rig file (not with --weather: lab.toml there)")
    ap.add_argument("--no-realtime", action="store_true")
    ap.add_argument("--scenario", default="landing", help="the landings' scenario (its [wind], noise, events)")
    ap.add_argument("--landings-only", action="store_true", help="only the landings from seeded starts")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    ap.add_argument("--autopilot-param", action="append", default=[], metavar="NAME=VALUE",
                    help="a mock autopilot parameter for the landings (e.g. MPC_XY_VEL_I_ACC=0: no velocity integral)")
    ap.add_argument("--servo-param", action="append", default=[], metavar="NAME=VALUE",
                    help="a landing controller setting (uavtrack/core/servo.py ServoConfig, e.g. dob_bandwidth=4)")
    ap.add_argument("--only-starts", default=None, metavar="I,J",
                    help="with --weather: only these of the seeded starts (0-based; the others still drawn)")
    ap.add_argument("--latency-scale", type=float, default=1.0,
                    help="with --weather: the scenarios' [latency] delays times this (the controller told so too)")
    ap.add_argument("--no-height-step", action="store_true", help="with --weather: skip the height step")
    ap.add_argument("--only-realtime", type=int, default=0, metavar="N",
                    help="only N real-time landings (run it on a quiet machine: it measures latency)")
    ap.add_argument("--weather", action="store_true", help="the weather table (see above)")
    ap.add_argument("--conditions", default=None, help=f"with --weather: some of {','.join(WEATHER)}")
    ap.add_argument("--jobs", type=int, default=2, help="with --weather: landings at once")
    args = ap.parse_args(argv)
    if args.weather:
        if args.rig != DEFAULT_RIG:
            raise SystemExit("--weather flies rigs/lab.toml; --rig is for the other figures")
        return weather(args)
    rig = load_rig(args.rig)
    sc = load_scenario(args.scenario, duration=45.0)
    ap_params = _params(args.autopilot_param)
    if args.only_realtime:
        tmp = Path(tempfile.mkdtemp(prefix="uavtrack_rt_"))
        runs = []
        for i in range(args.only_realtime):
            r = _land(rig, sc, args.seed, tmp / f"realtime{i}.mcap", realtime=True, duration=20.0)
            r.pop("height_log")
            runs.append(r)
        print(json.dumps({"realtime": runs}, indent=1, default=str))
        return 0
    rng = np.random.default_rng(args.seed)
    tmp = Path(tempfile.mkdtemp(prefix="uavtrack_cl_"))
    res: dict = {"landings": []}
    for i in range(args.starts):
        start = (float(rng.uniform(-2.0, 2.0)), float(rng.uniform(-2.0, 2.0)), float(rng.uniform(0.8, 2.2)))
        r = _land(rig, sc, args.seed + i, tmp / f"land{i}.mcap", start=start, autopilot_params=ap_params,
                  rig_errors=args.rig_errors)
        r.pop("height_log")
        res["landings"].append(r)
        print(json.dumps({k: r[k] for k in ("start", "final_state", "touchdown", "early_contact")}), file=sys.stderr)
    td = [r["touchdown"] for r in res["landings"] if r["touchdown"]]
    err = np.array([t["xy_error_m"] for t in td])
    vz = np.array([abs(t["vz_m_s"]) for t in td])
    res["landing_summary"] = {
        "landed": len(td), "of": args.starts,
        "done": sum(r["final_state"] == "done" for r in res["landings"]),
        "xy_error_p95_m": float(np.percentile(err, 95)) if len(err) else None,
        "xy_error_max_m": float(err.max()) if len(err) else None,
        "vz_max_m_s": float(vz.max()) if len(vz) else None,
        "early_contacts": sum(r["early_contact"] for r in res["landings"]),
        "scenario": sc.name, "wind": str(sc.wind) if sc.wind else None, "autopilot_params": ap_params,
        "rig_errors": args.rig_errors, "rig": rig.name,
        "rig_rmse_mm_median": _median([r["accuracy"].get("rig", {}).get("pos_rmse_mm") for r in res["landings"]]),
        "fused_rmse_mm_median": _median([r["accuracy"].get("fused", {}).get("pos_rmse_mm") for r in res["landings"]])}
    if args.landings_only:
        return _emit(res, args.out)
    # descent under stress, from the landing scenario's start
    r = _land(rig, sc, args.seed, tmp / "blind1.mcap", blind=[("ext2", 8.0, 45.0)])
    r.pop("height_log")
    res["one_camera_blind_descent"] = r
    r = _land(rig, sc, args.seed, tmp / "outage.mcap", blind=[("all", 8.0, 11.0)])
    r.pop("height_log")
    res["all_blind_3s_descent"] = r
    r = _land(rig, sc, args.seed, tmp / "link.mcap", kill_bridge_at=8.0, duration=25.0)
    r.pop("height_log")
    res["link_loss"] = r
    # height step
    r = fly(load_scenario("hover", duration=14.0), rig, args.seed, tmp / "height.mcap", mission="height",
            start=(0.0, 0.0, 1.0), height_steps=[(0.0, 1.0), (6.0, 2.0)], progress=False)
    res["height_step"] = _height_step(np.array(r.height_log), 6.0, 1.0, 2.0)
    if not args.no_realtime:
        r = _land(rig, sc, args.seed, tmp / "realtime.mcap", realtime=True, duration=20.0)
        r.pop("height_log")
        res["realtime"] = r
    return _emit(res, args.out)


def _emit(res: dict, out: str | None) -> int:
    text = json.dumps(res, indent=1, default=str)
    print(text)
    if out:
        Path(out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
