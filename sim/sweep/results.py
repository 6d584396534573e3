"""A sweep's merged results: per condition (every axis but the seed), the median, p95 and worst of
each metric over its seeds and its failures; terminal table, JSON, CSV, HTML with box plots per
axis, and ``--fail-above`` on the aggregates (the rules of ``uavtrack report --fail-above``)."""

from __future__ import annotations

import base64
import csv
import difflib
import html
import io
import json
import math
from pathlib import Path

import numpy as np

from sim.sweep.spec import AXES, SweepSpec, Task, condition_label
from uavtrack.report import json_safe

STATS = ("median", "p95", "worst", "mean", "n")
# leaves where more is better: their worst is the smallest
HIGHER_IS_BETTER = ("availability_pct", "valid", "frames", "n", "n_eff", "landed", "frame_sets")


def higher_is_better(metric: str) -> bool:
    return metric.rsplit(".", 1)[-1] in HIGHER_IS_BETTER


def stats(values: list[float], metric: str) -> dict[str, float | None]:
    """median, p95 (linear interpolation, numpy's default), worst (max, or min where more is
    better), mean and n of ``values``; None where there are none."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], float)
    if not len(v):
        return {"median": None, "p95": None, "worst": None, "mean": None, "n": 0}
    worst = float(v.min() if higher_is_better(metric) else v.max())
    p95 = float(np.percentile(v, 5 if higher_is_better(metric) else 95))
    return {"median": float(np.median(v)), "p95": p95, "worst": worst, "mean": float(v.mean()), "n": int(len(v))}


def aggregate(spec: SweepSpec, tasks: list[Task], results: list[dict | None], extra_metrics: list[str] = ()
              ) -> dict:
    """The summary of a sweep: ``conditions`` (label, settings, counts, per metric its
    :func:`stats`) and ``tasks`` (each task's status and requested metrics)."""
    metrics = list(dict.fromkeys([*spec.metrics, *extra_metrics]))
    varying = spec.varying()
    groups: dict[str, dict] = {}
    per_task = []
    for t, r in zip(tasks, results):
        cond = t.condition()
        label = condition_label(cond, varying)
        g = groups.setdefault(label, {"label": label, "condition": cond, "tasks": 0, "ok": 0, "failures": 0,
                                      "not_run": 0, "failed": [], "warned": [], "values": {m: [] for m in metrics}})
        g["tasks"] += 1
        status = r["status"] if r else "not run"
        if status == "ok":
            g["ok"] += 1
            for m in metrics:
                g["values"][m].append(r["metrics"].get(m))
            if r.get("warnings"):
                g["warned"].append({"seed": t.seed, "warning": r["warnings"][0], "n": len(r["warnings"])})
        elif status == "failed":
            g["failures"] += 1
            g["failed"].append({"seed": t.seed, "error": r.get("error")})
        else:
            g["not_run"] += 1
        per_task.append({"key": r.get("key") if r else None, "folder": r.get("folder") if r else None,
                         "label": label, "seed": t.seed, "status": status, "error": (r or {}).get("error"),
                         "metrics": {m: (r or {}).get("metrics", {}).get(m) for m in metrics},
                         "wall_s": (r or {}).get("timing", {}).get("wall_s"),
                         "peak_rss_mib": (r or {}).get("peak_rss_mib")})
    conds = []
    for g in groups.values():
        values = g.pop("values")
        g["metrics"] = {m: stats(values[m], m) for m in metrics}
        g["values"] = values
        conds.append(g)
    known = sorted({k for r in results if r for k in r.get("metrics", {})})
    return {"name": spec.name, "spec": spec.source, "metrics": metrics, "varying": varying,
            "axes": {k: v for k, v in spec.axes.items()}, "conditions": conds, "tasks": per_task,
            "known_metrics": known}


def _fmt(v: float | None, metric: str) -> str:
    if v is None:
        return "-"
    if metric.endswith("_m"):
        return f"{v * 1000:.3g} mm"
    if metric.endswith("_deg"):
        return f"{v:.3g} deg"
    if metric.endswith("_pct"):
        return f"{v:.1f} %"
    return f"{v:.3g}"


def table(summary: dict) -> str:
    """One block per condition: each metric's median / p95 / worst, then the failures."""
    lines = []
    w = max([len(m) for m in summary["metrics"]] + [6])
    for c in summary["conditions"]:
        head = f"{c['label']}: {c['ok']}/{c['tasks']} ok"
        if c["failures"]:
            head += f", {c['failures']} failed (seeds {', '.join(str(f['seed']) for f in c['failed'])})"
        if c["not_run"]:
            head += f", {c['not_run']} not run"
        lines.append(head)
        lines.append(f"  {'metric':<{w}}  {'median':>11} {'p95':>11} {'worst':>11}   n")
        for m in summary["metrics"]:
            s = c["metrics"][m]
            lines.append(f"  {m:<{w}}  {_fmt(s['median'], m):>11} {_fmt(s['p95'], m):>11} {_fmt(s['worst'], m):>11}"
                         f" {s['n']:>3}")
        for f in c["failed"][:3]:
            lines.append(f"  failed seed {f['seed']}: {f['error']}")
        if c["warned"]:
            w = c["warned"][0]
            lines.append(f"  {len(c['warned'])} task(s) with replay warnings, e.g. seed {w['seed']}: {w['warning']}")
    return "\n".join(lines)


def write_json(summary: dict, path: Path) -> Path:
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps(json_safe(summary), indent=1))
    tmp.replace(path)
    return path


def write_csv(summary: dict, path: Path) -> Path:
    """One row per condition and metric: the condition's settings, the statistics, the failures."""
    tmp = path.with_name(path.name + ".part")
    axes = [a for a in AXES if a != "seed"]
    with tmp.open("w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["condition", *axes, "metric", *STATS, "tasks", "failures", "not_run"])
        for c in summary["conditions"]:
            cond = [json.dumps(c["condition"].get(a)) if isinstance(c["condition"].get(a), list)
                    else c["condition"].get(a) for a in axes]
            for m in summary["metrics"]:
                s = c["metrics"][m]
                wr.writerow([c["label"], *cond, m, *[s[k] for k in STATS], c["tasks"], c["failures"], c["not_run"]])
    tmp.replace(path)
    return path


def _axis_value_label(axis: str, v: object) -> str:
    return condition_label({axis: v}, [axis])


def box_plots(summary: dict) -> dict[str, bytes]:
    """PNG per varying axis: for each metric a box plot of the tasks' values grouped by the axis'
    value (pooled over the other axes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out: dict[str, bytes] = {}
    axes = summary["varying"] or ["seed"]
    metrics = summary["metrics"]
    for axis in axes:
        fig, axs = plt.subplots(1, len(metrics), figsize=(3.2 * len(metrics) + 1, 3.4), squeeze=False)
        for ax, m in zip(axs[0], metrics):
            groups: dict[str, list[float]] = {}
            for c in summary["conditions"]:
                key = _axis_value_label(axis, c["condition"].get(axis)) if axis != "seed" else "all"
                vals = [x for x in c["values"][m] if x is not None and math.isfinite(x)]
                groups.setdefault(key, []).extend(vals)
            scale = 1000.0 if m.endswith("_m") else 1.0
            data = [np.asarray(v) * scale for v in groups.values()]
            if any(len(d) for d in data):
                ax.boxplot([d if len(d) else [np.nan] for d in data], whis=(5, 95))
                ax.set_xticks(range(1, len(groups) + 1), list(groups), rotation=20, fontsize=7)
            ax.set_title(m + (" [mm]" if scale != 1.0 else ""), fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
        fig.suptitle(f"by {axis}", fontsize=9)
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=90)
        plt.close(fig)
        out[axis] = buf.getvalue()
    return out


def write_html(summary: dict, path: Path, title_extra: str = "") -> Path:
    rows = []
    for c in summary["conditions"]:
        for m in summary["metrics"]:
            s = c["metrics"][m]
            rows.append(f"<tr><td>{html.escape(c['label'])}</td><td>{html.escape(m)}</td>"
                        + "".join(f"<td>{html.escape(_fmt(s[k], m))}</td>" for k in ("median", "p95", "worst"))
                        + f"<td>{s['n']}</td><td>{c['failures']}</td></tr>")
    imgs = "".join(f"<h3>by {html.escape(a)}</h3><img src='data:image/png;base64,{base64.b64encode(p).decode()}'>"
                   for a, p in box_plots(summary).items())
    fails = "".join(f"<li>{html.escape(t['label'])} seed {t['seed']}: {html.escape(str(t['error']))}</li>"
                    for t in summary["tasks"] if t["status"] == "failed")
    page = (f"<!doctype html><meta charset='utf-8'><title>sweep {html.escape(summary['name'])}</title>"
            f"<style>body{{font-family:sans-serif}}td,th{{padding:2px 8px;border-bottom:1px solid #ddd}}</style>"
            f"<h1>Sweep {html.escape(summary['name'])}</h1><p>{html.escape(title_extra)}</p>"
            f"<table><tr><th>condition</th><th>metric</th><th>median</th><th>p95</th><th>worst</th><th>n</th>"
            f"<th>failures</th></tr>{''.join(rows)}</table>{imgs}"
            + (f"<h2>Failures</h2><ul>{fails}</ul>" if fails else ""))
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(page)
    tmp.replace(path)
    return path


def parse_bounds(items: list[str]) -> dict[str, float]:
    """``PATH=VALUE`` items (``METRIC.STAT`` or ``failures``) into a dict; bad ones raise."""
    from uavtrack.errors import UavtrackError
    from uavtrack.report import parse_bound

    out = {}
    for b in items:
        name, value = parse_bound(b, "METRIC.STAT=VALUE")
        out[name] = value
        if name != "failures" and name.rsplit(".", 1)[-1] not in ("median", "p95", "worst", "mean"):
            raise UavtrackError(f"--fail-above: {name!r}: expected METRIC.STAT with STAT median, p95, worst or "
                                f"mean (e.g. fused.all.pos_rmse_m.p95), or failures")
    return out


def check_bounds(summary: dict, bounds: dict[str, float]) -> list[str]:
    """What is over its bound, per condition: an aggregate above it, a metric no task of the
    condition computed, or a name no task computed (with the nearest known ones)."""
    bad = []
    known = set(summary["known_metrics"])
    leaves = {n.rsplit(".", 1)[-1] for n in known}
    for name, lim in bounds.items():
        if name == "failures":
            for c in summary["conditions"]:
                n = c["failures"] + c["not_run"]
                if n > lim:
                    bad.append(f"{c['label']}: failures = {n} > {lim:g}")
            continue
        metric, stat = name.rsplit(".", 1)
        if metric not in known and metric not in summary["metrics"]:
            if metric.rsplit(".", 1)[-1] in leaves:
                bad.append(f"{name}: not computed by any task")
            else:
                near = difflib.get_close_matches(metric, sorted(known), n=3, cutoff=0.5)
                bad.append(f"{name}: unknown metric" + (f" (nearest: {', '.join(near)})" if near else ""))
            continue
        for c in summary["conditions"]:
            v = c["metrics"].get(metric, {}).get(stat)
            if v is None:
                bad.append(f"{c['label']}: {name}: not computed")
            elif not v <= lim:
                bad.append(f"{c['label']}: {name} = {v:.6g} > {lim:g}")
    return bad
