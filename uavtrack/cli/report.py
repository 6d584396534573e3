"""``uavtrack report``: accuracy of every source against the truth, per flight phase."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from uavtrack.report import check_bounds, compute, export_tum, json_safe, load_run, parse_bound, table, write_html


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="accuracy report of a run log (replay or fly output)")
    p.add_argument("log", help="run .mcap")
    p.add_argument("--json", default=None, help="write all metrics as JSON here")
    p.add_argument("--html", default=None, help="write an HTML page with plots here")
    p.add_argument("--tum", default=None, metavar="DIR", help="export TUM trajectories (for evo) into DIR")
    p.add_argument("--fail-above", action="append", default=[], metavar="METRIC=VALUE",
                   help="exit 1 if METRIC (e.g. fused.all.pos_rmse_m) is above VALUE (repeatable)")
    p.set_defaults(func=run_report)


def run_report(args: argparse.Namespace) -> int:
    bounds = dict(parse_bound(b) for b in args.fail_above)
    run = load_run(args.log)
    metrics = compute(run)
    print(table(metrics))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(json_safe(metrics), indent=1))
        print(f"wrote {args.json}")
    if args.html:
        print(f"wrote {write_html(metrics, run, args.html)}")
    if args.tum:
        print(f"wrote {len(export_tum(run, args.tum))} TUM files to {args.tum}")
    bad = check_bounds(metrics, bounds)
    if bad:
        print("uavtrack: metrics over their bounds: " + "; ".join(bad))
        return 1
    return 0
