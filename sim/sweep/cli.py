"""``uavtrack sweep SPEC.toml --out-dir DIR``: Monte Carlo sweeps on Ray (docs/sweeps.md)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from uavtrack.errors import UavtrackError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep", help="Monte Carlo sweep over scenarios, seeds and perturbations, on Ray")
    p.add_argument("spec", nargs="?", help="sweep spec .toml (see --example)")
    p.add_argument("--example", action="store_true", help="print a small runnable spec and exit")
    p.add_argument("--out-dir", default="runs/sweep", help="task folders and merged results (default runs/sweep)")
    p.add_argument("--address", default=None, metavar="auto|HOST:PORT",
                   help="an existing Ray cluster (default: a local Ray on this machine's cores)")
    p.add_argument("--max-parallel", type=int, default=None, metavar="N",
                   help="tasks in flight at once (default: the cluster's CPUs)")
    p.add_argument("--keep-logs", choices=("none", "failed", "all"), default="none",
                   help="which tasks keep their .mcap / .tlog files (default none: metrics, rigs and reports only)")
    p.add_argument("--retry-failed", action="store_true", help="run again the tasks that failed before")
    p.add_argument("--serial", action="store_true", help="run the tasks one after another in this process, without Ray")
    p.add_argument("--only", action="append", default=None, metavar="KEY", help="run only this task (repeatable)")
    p.add_argument("--list", action="store_true", help="list the tasks, their keys and whether they are done")
    p.add_argument("--fail-above", action="append", default=[], metavar="METRIC.STAT=VALUE",
                   help="exit 1 if an aggregate is above VALUE in any condition (e.g. fused.all.pos_rmse_m.p95=0.002; "
                        "failures=0); repeatable")
    p.set_defaults(func=run_sweep_cmd)


def _previous_runs(path: Path) -> list[dict]:
    """The ``runs`` of an earlier summary in this folder (a rerun that only skipped keeps the
    figures of the runs that did the work)."""
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        return []
    runs = old.get("runs") if isinstance(old, dict) else None
    return [r for r in runs if isinstance(r, dict)] if isinstance(runs, list) else []


def run_sweep_cmd(args: argparse.Namespace) -> int:
    from sim.sweep.spec import EXAMPLE, load_spec

    if args.example:
        sys.stdout.write(EXAMPLE)
        return 0
    if not args.spec:
        raise UavtrackError("sweep: give a spec file (uavtrack sweep --example > sweep.toml)")
    if args.max_parallel is not None and args.max_parallel < 1:
        raise UavtrackError("--max-parallel must be >= 1")
    from sim.sweep import results as R
    from sim.sweep.driver import _import_ray, run_sweep
    from sim.sweep.spec import code_version, task_key

    bounds = R.parse_bounds(args.fail_above)
    spec = load_spec(args.spec)
    out = Path(args.out_dir)
    if args.list:
        code = code_version()
        for t in spec.tasks:
            k = task_key(t, code)
            done = (out / "tasks" / f"{t.folder}_{k}" / "result.json").is_file()
            print(f"{k}  {'done' if done else 'todo'}  {json.dumps(t.settings())}")
        return 0
    if not args.serial:
        _import_ray()  # before any work: one line if it is missing
    from uavtrack.signals import StopSignals

    print(f"sweep {spec.name}: {len(spec.tasks)} tasks ({', '.join(spec.varying()) or 'seeds only'} x seeds) "
          f"-> {out}", flush=True)
    with StopSignals() as sig:
        oc = run_sweep(spec, out, address=args.address, max_parallel=args.max_parallel, keep_logs=args.keep_logs,
                       retry_failed=args.retry_failed, serial=args.serial, only=args.only, stop=sig.event)
    metric_names = [b.rsplit(".", 1)[0] for b in bounds if b != "failures"]
    summary = R.aggregate(spec, oc.tasks, oc.results, metric_names)
    ran_s = sum((r or {}).get("timing", {}).get("wall_s", 0.0) for r in oc.results if r)
    summary["run"] = {"wall_s": oc.wall_s, "ran": oc.ran, "skipped": oc.skipped, "failures": oc.failures,
                      "interrupted": oc.interrupted, "cluster": oc.cluster, "keep_logs": args.keep_logs,
                      "task_s_total": ran_s,
                      "tasks_per_hour": oc.ran / oc.wall_s * 3600 if oc.ran and oc.wall_s > 0 else None}
    out.mkdir(parents=True, exist_ok=True)
    summary["runs"] = _previous_runs(out / "summary.json")[-19:] + [summary["run"]]  # every invocation's, newest last
    R.write_json(summary, out / "summary.json")
    R.write_csv(summary, out / "summary.csv")
    cl = oc.cluster
    where = (f"{cl.get('nodes', 1)} node(s), {cl.get('cpus', 1)} CPUs, {cl.get('in_flight', 1)} in flight"
             if cl.get("backend") == "ray" else "this process, one task at a time" if cl else "nothing to run")
    line = (f"{oc.ran} tasks run, {oc.skipped} already done, {oc.failures} failed, in {oc.wall_s:.0f} s ({where})"
            + ("; interrupted: a rerun resumes" if oc.interrupted else ""))
    R.write_html(summary, out / "report.html", line)
    print(R.table(summary))
    print(line)
    print(f"wrote {out / 'summary.json'}, {out / 'summary.csv'}, {out / 'report.html'}")
    if oc.interrupted:
        return sig.exit_code or 130
    bad = R.check_bounds(summary, bounds)
    if bad:
        print("uavtrack: aggregates over their bounds: " + "; ".join(bad))
        return 1
    return 0
