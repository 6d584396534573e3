"""Benchmark: sweep throughput on this machine, and a two-node Ray cluster on one machine.

``throughput`` (default): the same N tasks (a spec of scenarios x seeds) run three ways, each into
its own folder: one after another in this process (``uavtrack sweep --serial``: the pipeline in
one process), on a local Ray with ``--max-parallel`` one-process tasks at once, and as a plain
shell loop of ``uavtrack sim record`` + ``uavtrack replay`` (its default worker mode) +
``uavtrack report``. Gives wall time and tasks per hour for each, the speed-up of the sweep over
the sequential run, and whether every task's metrics agree between the three (timing aside).

``cluster``: ``ray start --head`` on 127.0.0.1 plus a second node joining it (1 CPU each), then the
example spec (``uavtrack sweep --example``) with ``--address``; which nodes ran tasks.

    python -m benchmarks.sweep [--tasks 20] [--duration 2] [--max-parallel 2] [--out benchmarks/results/sweep.json]
    python -m benchmarks.sweep --cluster [--out benchmarks/results/sweep_cluster.json]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

OUT = Path(__file__).resolve().parent / "out" / "sweep"
RESULTS = Path(__file__).resolve().parent / "results"


def _spec(n_tasks: int, duration: float) -> str:
    seeds = (n_tasks + 1) // 2
    return (f'name = "bench"\nmode = "replay"\nduration_s = {duration}\n'
            f'metrics = ["rig.all.pos_rmse_m", "fused.all.pos_rmse_m", "fused.all.nees_pos"]\n'
            f'[axes]\nscenario = ["hover", "cruise"]\nseed = {{first = 1, count = {seeds}}}\n')


def _sweep(spec: Path, out: Path, *extra: str) -> float:
    t0 = time.perf_counter()
    subprocess.run(["uavtrack", "sweep", str(spec), "--out-dir", str(out), *extra], check=True,
                   stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def _metrics_of(folder: Path) -> dict[str, dict]:
    out = {}
    for r in folder.glob("tasks/*/result.json"):
        d = json.loads(r.read_text())
        out[f"{d['task']['scenario']}_{d['task']['seed']}"] = d["metrics"]
    return out


def _plain_loop(n_tasks: int, duration: float, out: Path) -> tuple[float, dict[str, dict]]:
    """record + replay (default worker mode) + report per task, as a user's shell loop would."""
    from uavtrack.report import flatten

    out.mkdir(parents=True, exist_ok=True)
    metrics = {}
    t0 = time.perf_counter()
    seeds = (n_tasks + 1) // 2
    for scen in ("hover", "cruise"):
        for seed in range(1, seeds + 1):
            log, run, js = out / f"{scen}_{seed}.mcap", out / f"{scen}_{seed}_run.mcap", out / f"{scen}_{seed}.json"
            subprocess.run(["uavtrack", "sim", "record", "--scenario", scen, "--seed", str(seed), "--duration",
                            str(duration), "--out", str(log)], check=True, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
            subprocess.run(["uavtrack", "replay", str(log), "--out", str(run)], check=True, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
            subprocess.run(["uavtrack", "report", str(run), "--json", str(js)], check=True, stdout=subprocess.DEVNULL)
            metrics[f"{scen}_{seed}"] = {k: v for k, v in flatten(json.loads(js.read_text())).items()
                                         if not k.startswith(("latency.", "latency_ms."))}
            log.unlink()
            run.unlink()
    return time.perf_counter() - t0, metrics


def _compare(a: dict[str, dict], b: dict[str, dict]) -> dict:
    common = sorted(set(a) & set(b))
    diffs = {}
    only: set[str] = set()
    for k in common:
        keys = set(a[k]) & set(b[k])  # a metric only one side computes (the sweep's replay.frame_sets) is listed apart
        only |= set(a[k]) ^ set(b[k])
        d = [m for m in keys if a[k][m] != b[k][m]]
        if d:
            diffs[k] = {"n_different": len(d), "example": sorted(d)[:3],
                        "max_abs_diff": max(abs(a[k][m] - b[k][m]) for m in d)}
    return {"tasks_compared": len(common), "metrics_compared_per_task": len(keys) if common else 0,
            "identical": not diffs and len(common) == len(a) == len(b), "differences": diffs,
            "metrics_on_one_side_only": sorted(only)}


def throughput(args: argparse.Namespace) -> dict:
    shutil.rmtree(OUT, ignore_errors=True)
    OUT.mkdir(parents=True)
    spec = OUT / "bench.toml"
    spec.write_text(_spec(args.tasks, args.duration))
    n = 2 * ((args.tasks + 1) // 2)
    seq_s = _sweep(spec, OUT / "serial", "--serial")
    par_s = _sweep(spec, OUT / "ray", "--max-parallel", str(args.max_parallel))
    rerun_s = _sweep(spec, OUT / "ray", "--max-parallel", str(args.max_parallel))  # all done: skipped
    plain_s, plain_m = _plain_loop(args.tasks, args.duration, OUT / "plain")
    seq_m, par_m = _metrics_of(OUT / "serial"), _metrics_of(OUT / "ray")
    summary = json.loads((OUT / "ray" / "summary.json").read_text())
    peak = max(t["peak_rss_mib"] or 0 for t in summary["tasks"])
    return {
        "tasks": n, "duration_s": args.duration, "max_parallel": args.max_parallel,
        "sequential_one_process_s": seq_s, "sweep_ray_s": par_s, "plain_replay_loop_s": plain_s,
        "rerun_all_done_s": rerun_s,
        "speedup_sweep_vs_sequential": seq_s / par_s,
        "tasks_per_hour": {"sequential_one_process": n / seq_s * 3600, "sweep_ray": n / par_s * 3600,
                           "plain_replay_loop": n / plain_s * 3600},
        "peak_task_rss_mib": peak,
        "metrics_sweep_vs_sequential": _compare(par_m, seq_m),
        "metrics_sweep_vs_plain_replay": _compare(par_m, plain_m),
    }


def cluster(args: argparse.Namespace) -> dict:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    addr = f"127.0.0.1:{port}"
    shutil.rmtree(OUT / "cluster", ignore_errors=True)
    (OUT / "cluster").mkdir(parents=True)
    spec = OUT / "cluster" / "example.toml"
    spec.write_text(subprocess.run(["uavtrack", "sweep", "--example"], check=True, capture_output=True,
                                   text=True).stdout)
    t0 = time.perf_counter()
    ray = [sys.executable, "-m", "ray.scripts.scripts"]
    try:
        subprocess.run([*ray, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}", "--num-cpus=1",
                        "--include-dashboard=false", "--disable-usage-stats"], check=True, capture_output=True)
        subprocess.run([*ray, "start", f"--address={addr}", "--node-ip-address=127.0.0.1", "--num-cpus=1"],
                       check=True, capture_output=True)
        up_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        p = subprocess.run(["uavtrack", "sweep", str(spec), "--out-dir", str(OUT / "cluster" / "out"), "--address",
                            addr], capture_output=True, text=True)
        sweep_s = time.perf_counter() - t1
    finally:
        subprocess.run([*ray, "stop", "--force"], capture_output=True)
    summary = json.loads((OUT / "cluster" / "out" / "summary.json").read_text())
    ran = [json.loads((OUT / "cluster" / "out" / "tasks" / t["folder"] / "result.json").read_text())
           for t in summary["tasks"]]
    nodes = {}
    for r in ran:
        nodes.setdefault(r["node"], []).append(r["folder"])
    return {"address": addr, "exit_code": p.returncode, "cluster": summary["run"]["cluster"],
            "cluster_up_s": up_s, "sweep_s": sweep_s, "tasks": len(summary["tasks"]),
            "ok": sum(t["status"] == "ok" for t in summary["tasks"]), "tasks_by_node": nodes,
            "stdout_tail": p.stdout.splitlines()[-3:], "stderr_tail": p.stderr.splitlines()[-3:]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", type=int, default=20)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--max-parallel", type=int, default=2)
    ap.add_argument("--cluster", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    res = cluster(args) if args.cluster else throughput(args)
    out = Path(args.out or RESULTS / ("sweep_cluster.json" if args.cluster else "sweep.json"))
    out.write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
