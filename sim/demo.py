"""``uavtrack demo``: record a landing, start the mock autopilot, replay the log through the daemon
sending MAVLink to it, write the report (HTML + JSON) and print the summary table."""

from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path

import numpy as np

from sim.autopilot import MockAutopilot
from sim.record import record
from sim.scenarios import load_scenario
from uavtrack.adapters.mavlink import UdpTransport
from uavtrack.errors import UavtrackError
from uavtrack.replay import ReplayOptions, replay
from uavtrack.report import compute, load_run, table, write_html
from uavtrack.rig import DEFAULT_RIG, load_rig
from uavtrack.signals import StopSignals


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="record a landing, replay it to the mock autopilot, print the accuracy report")
    p.add_argument("--out-dir", default="runs/demo", help="where the log, run, report and metrics go (default runs/demo)")
    p.add_argument("--scenario", default="landing")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--duration", type=float, default=None, help="shorten the scenario [s]")
    p.add_argument("--fusion", choices=("ekf", "graph"), default="ekf")
    p.set_defaults(func=run_demo)


def _autopilot() -> tuple[MockAutopilot, UdpTransport]:
    """The mock on PX4 SITL's port 14580 (streaming to 14540 / 14550), or an ephemeral port if taken."""
    peers = [("127.0.0.1", 14540), ("127.0.0.1", 14550)]
    try:
        tr = UdpTransport(("127.0.0.1", 14580), peers)
    except OSError:
        tr = UdpTransport(("127.0.0.1", 0), peers)
    return MockAutopilot(tr, rng=np.random.default_rng(0)), tr


def run_demo(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scenario = load_scenario(args.scenario, duration=args.duration)
    rig = load_rig(DEFAULT_RIG)
    log = out / f"{scenario.name}.mcap"
    print(f"[1/4] recording {scenario.name} ({scenario.duration:g} s, seed {args.seed}) -> {log}", flush=True)
    with StopSignals() as sig:
        return _demo(args, out, scenario, rig, log, sig, t0)


def _demo(args: argparse.Namespace, out: Path, scenario, rig, log: Path, sig: StopSignals, t0: float) -> int:  # noqa: ANN001
    """The demo's steps; a first SIGINT / SIGTERM ends the step in progress with a whole output and
    skips the rest (exit 128 + the signal)."""
    st = record(scenario, rig, args.seed, log, progress=True, stop=sig.event)
    print(f"      {st.frame_sets} frame sets in {st.wall_s:.1f} s", flush=True)
    if sig.event.is_set():
        print(f"stopped: {log} holds {st.duration_s:g} s", flush=True)
        return sig.exit_code
    ap, tr = _autopilot()
    stop = threading.Event()
    th = threading.Thread(target=ap.serve, args=(stop,), daemon=True)
    th.start()
    host, port = tr.address
    print(f"[2/4] mock autopilot (PX4 modes) on {host}:{port}", flush=True)
    run_path = out / f"{scenario.name}_run.mcap"
    print(f"[3/4] replaying through the pipeline (fusion {args.fusion}), MAVLink to udpout:{host}:{port}", flush=True)
    try:
        r = replay(log, run_path, ReplayOptions(fusion=args.fusion, mavlink=f"udpout:{host}:{port}"), sig.event)
    finally:
        stop.set()
        th.join(5)
        ap.close()
    print(f"      {r.frame_sets} frame sets, {r.log_s:.1f} s of log in {r.wall_s:.1f} s ({r.speed:.2f}x real time); "
          f"the autopilot received {ap.counts['rx_SET_POSITION_TARGET_LOCAL_NED']} setpoints and "
          f"{ap.vision_count} vision poses", flush=True)
    if sig.event.is_set():
        print(f"stopped: {run_path} holds what was replayed (valid, marked interrupted)", flush=True)
        return sig.exit_code
    if not ap.counts["rx_SET_POSITION_TARGET_LOCAL_NED"]:
        raise UavtrackError("the mock autopilot received no setpoints: MAVLink link failed")
    print("[4/4] report", flush=True)
    run = load_run(run_path)
    metrics = compute(run)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1, default=lambda x: None))
    write_html(metrics, run, out / "report.html")
    print()
    print(table(metrics))
    print(f"\nwrote {log}, {run_path} (+ .tlog), {out / 'report.html'}, {out / 'metrics.json'} "
          f"in {time.perf_counter() - t0:.0f} s")
    return 0
