"""The accuracy report over a run log (``uavtrack replay`` or ``uavtrack fly`` output); docs/metrics.md.

``load_run(path)`` reads truth and estimates; ``compute(run)`` returns the metrics as a nested
dict (the JSON output); ``table(metrics)`` is the terminal view; ``write_html`` the page with
plots; ``export_tum`` the TUM files (estimate, and the truth associated to it) that evo reads.

Association: each estimate is paired with the truth at its own stamp: the truth sample with the
same stamp when there is one (recordings stamp truth at every camera time), otherwise the truth
interpolated between its two neighbours (linear position, geodesic rotation) when both are within
``MAX_GAP_NS``; estimates without truth around them are not scored (and counted).
"""

from __future__ import annotations

import base64
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
from numpy.typing import NDArray

from uavtrack.adapters.mcaplog import ReadReport, read_attachments, read_metadata
from uavtrack.core import metrics as M
from uavtrack.errors import LogError
from uavtrack.logformat import read_run_topics, rig_from_attachments, topics
from uavtrack.frames import T_from_pq_batch, quat_xyzw_from_R, so3_exp, so3_log

Array = NDArray[np.float64]
MAX_GAP_NS = 20_000_000
MAPE_FLOOR_M = 0.1
# The published trinocular / homography odometry figures (odometry alone, 1-minute flights; the seeds' slides).
PUBLISHED = {
    "takeoff": {"mape_x_pct": 13.74, "mape_y_pct": 3.32, "mape_z_pct": 7.26,
                "roll_rmse_deg": 2.8, "pitch_rmse_deg": 1.5, "yaw_rmse_deg": 1.7},
    "landing": {"mape_x_pct": 8.12, "mape_y_pct": 15.44, "mape_z_pct": 3.70,
                "roll_rmse_deg": 8.4, "pitch_rmse_deg": 1.5, "yaw_rmse_deg": 5.0},
}
SOURCES = topics.ESTIMATE_SOURCES


@dataclass
class Track:
    t_ns: NDArray[np.int64]
    T: Array  # (N, 4, 4)
    cov: Array | None = None  # (N, 6, 6)
    frames: int = 0  # estimates produced, valid or not
    invalid_t_ns: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))


@dataclass
class Run:
    path: Path
    meta: dict[str, dict[str, str]]
    truth: Track | None
    truth_phase: list[str]
    truth_vz: Array
    sources: dict[str, Track]
    timing: dict[str, list[float]]
    events: list[tuple[int, str, str]]
    rest_height: float | None
    pad_xy: Array | None
    read: ReadReport
    problems: list[str] = field(default_factory=list)
    truth_air: Array | None = None  # (N, 3) the air's velocity at the truth's times [m/s, world], NaN unknown
    target: dict | None = None  # a target mission: truth and estimates of the board (see _target)
    extrinsics: list[tuple[int, dict]] = field(default_factory=list)  # replay --refine-extrinsics updates


def load_run(path: str | Path) -> Run:
    """Read a run log. Raises LogError only when nothing usable is in it."""
    p = Path(path)
    meta = read_metadata(p)  # raises LogError for a missing / non-MCAP file
    rep = ReadReport()
    rt = read_run_topics(p, rep)
    problems = []
    if not rep.complete:
        problems.append(f"log damaged or truncated ({rep.problem}); {rep.messages} complete messages used")
    truth = None
    if rt.truth:
        tt = [t for t, _ in rt.truth]
        o = np.argsort(tt, kind="stable")
        t_arr = np.asarray(tt, np.int64)[o]
        pq = np.asarray([x for _, x in rt.truth])[o]
        truth = Track(t_arr, T_from_pq_batch(pq[:, :3], pq[:, 3:]), frames=len(t_arr))
        phase = [rt.truth_state.get(int(x), (np.nan, ""))[1] for x in t_arr]
        vz_arr = np.array([rt.truth_state.get(int(x), (np.nan, ""))[0] for x in t_arr], float)
    else:
        phase, vz_arr = [], np.zeros(0)
        problems.append(f"no {topics.TRUTH_POSE}: accuracy cannot be computed (availability and timing only)")
    sources = {}
    for s in SOURCES:
        poses = rt.poses[s]
        st = sorted(rt.states[s], key=lambda x: x[0])
        if not st and not poses:
            continue
        valid = [(t, c) for t, v, c in st if v and t in poses] if st else [(t, None) for t in sorted(poses)]
        t_v = np.array([t for t, _ in valid], np.int64)
        if len(t_v):
            pq = np.array([poses[int(t)] for t in t_v])
            T_v = T_from_pq_batch(pq[:, :3], pq[:, 3:])
        else:
            T_v = np.zeros((0, 4, 4))
        covs = [c for _, c in valid]
        # the odometry's covariance is that of its last step, not of the integrated pose: no NEES for it
        cov = np.array([np.reshape(c, (6, 6)) for c in covs], float) if s != "odometry" and covs and all(
            c is not None and len(c) == 36 for c in covs) else None
        inv = np.array([t for t, v, _ in st if not v], np.int64)
        sources[s] = Track(t_v, T_v, cov, frames=len(st) if st else len(t_v), invalid_t_ns=inv)
    rest = pad = None
    try:
        rig = rig_from_attachments(read_attachments(p), str(p))
        rest, pad = rig.vehicle.rest_height + float(rig.pad_position[2]), np.asarray(rig.pad_position[:2], float)
    except LogError:
        pass  # no embedded rig: no landing metrics
    except Exception as e:  # noqa: BLE001 - a bad embedded rig loses the landing metrics only
        problems.append(f"embedded rig unreadable ({type(e).__name__}): no landing metrics")
    if not sources and truth is None:
        raise LogError(f"{p}: no estimates and no truth: nothing to report (is this a run log?)")
    if not sources:
        problems.append("no /estimate/* topics: this looks like a recording; run `uavtrack replay` on it first")
    air = None
    if truth is not None and rt.truth_air:
        air = np.array([rt.truth_air.get(int(x), (np.nan, np.nan, np.nan)) for x in truth.t_ns], float)
    target = None
    if rt.truth_target and rt.target_state:
        tt = np.array(sorted(rt.truth_target), np.int64)
        pq = np.array([rt.truth_target[int(t)] for t in tt])
        target = {"truth": Track(tt, T_from_pq_batch(pq[:, :3], pq[:, 3:]), frames=len(tt)),
                  "states": sorted(rt.target_state, key=lambda j: j["timestamp_ns"])}
    return Run(p, meta, truth, phase, vz_arr, sources, rt.timing, rt.events, rest, pad, rep, problems, air, target,
               rt.extrinsics)


def truth_at(truth: Track, t_ns: Array) -> tuple[Array, NDArray[np.bool_]]:
    """Truth poses at the stamps ``t_ns`` (exact sample or interpolation); mask of those available."""
    t = truth.t_ns
    i = np.searchsorted(t, t_ns)
    out = np.zeros((len(t_ns), 4, 4))
    ok = np.zeros(len(t_ns), bool)
    for k, (ti, ii) in enumerate(zip(t_ns, i)):
        if ii < len(t) and t[ii] == ti:
            out[k], ok[k] = truth.T[ii], True
        elif 0 < ii < len(t) and t[ii] - t[ii - 1] <= MAX_GAP_NS:
            a = (ti - t[ii - 1]) / (t[ii] - t[ii - 1])
            A, B = truth.T[ii - 1], truth.T[ii]
            T = np.eye(4)
            T[:3, :3] = A[:3, :3] @ so3_exp(a * so3_log(A[:3, :3].T @ B[:3, :3]))
            T[:3, 3] = (1 - a) * A[:3, 3] + a * B[:3, 3]
            out[k], ok[k] = T, True
    return out, ok


def _phase_at(run: Run, t_ns: Array) -> list[str]:
    if run.truth is None:
        return [""] * len(t_ns)
    i = np.clip(np.searchsorted(run.truth.t_ns, t_ns, side="right") - 1, 0, len(run.truth.t_ns) - 1)
    return [run.truth_phase[j] for j in i]


def _block(E: dict[str, Array], T_est: Array, T_ref: Array, cov: Array | None) -> dict:
    p, r = E["pos"], E["rpy"]
    b: dict = {"n": int(len(p))}
    if not len(p):
        return b
    b["pos_rmse_m"] = float(np.sqrt(np.mean(np.sum(p**2, axis=1))))
    for i, ax in enumerate("xyz"):
        b[f"pos_rmse_{ax}_m"] = float(M.rmse(p[:, i]))
        b[f"pos_mean_{ax}_m"] = float(np.mean(p[:, i]))
        b[f"pos_max_{ax}_m"] = float(np.max(np.abs(p[:, i])))
    mp = M.mape(p, T_ref[:, :3, 3], MAPE_FLOOR_M)
    for i, ax in enumerate("xyz"):
        b[f"mape_{ax}_pct"] = float(mp[i])
    for i, ax in enumerate(("roll", "pitch", "yaw")):
        b[f"{ax}_rmse_deg"] = float(M.rmse(r[:, i]))
    b["ate"] = M.stats(M.ape_translation(T_est, T_ref))
    if cov is not None:
        nr, npos = M.nees(T_est, T_ref, cov)
        b["nees_rot"] = float(np.nanmean(nr))
        b["nees_pos"] = float(np.nanmean(npos))
        # the consistency test per run and source (docs/metrics.md): mean NEES against chi-square
        # bounds for the effective number of independent samples
        b["nees_rot_test"], b["nees_pos_test"] = M.nees_test(nr), M.nees_test(npos)
        verdicts = [t["consistent"] for t in (b["nees_rot_test"], b["nees_pos_test"]) if t["consistent"] is not None]
        b["covariance"] = ("consistent" if all(verdicts) else "covariance not consistent") if verdicts else "untested"
    return b


def compute(run: Run) -> dict:
    """All metrics (see docs/metrics.md for definitions)."""
    out: dict = {"log": str(run.path), "kind": run.meta.get(topics.META, {}).get("kind", ""),
                 "scenario": run.meta.get(topics.META, {}).get("scenario", ""),
                 "association": f"truth at the estimate stamp (exact, or interpolated across <= {MAX_GAP_NS / 1e6:g} ms)",
                 "mape_floor_m": MAPE_FLOOR_M, "published": PUBLISHED, "problems": list(run.problems), "sources": {}}
    for name, tr in run.sources.items():
        s: dict = {"frames": tr.frames, "valid": int(len(tr.t_ns)),
                   "availability_pct": 100.0 * len(tr.t_ns) / tr.frames if tr.frames else float("nan")}
        if run.truth is not None and len(tr.t_ns):
            T_ref, ok = truth_at(run.truth, tr.t_ns)
            s["unscored"] = int((~ok).sum())
            T_est, T_ref, t_ok = tr.T[ok], T_ref[ok], tr.t_ns[ok]
            cov = tr.cov[ok] if tr.cov is not None else None
            E = M.pose_errors(T_est, T_ref)
            phases = np.array(_phase_at(run, t_ok))
            s["phases"] = {"all": _block(E, T_est, T_ref, cov)}
            for ph in sorted(set(phases) - {""}):
                sel = phases == ph
                s["phases"][ph] = _block({k: v[sel] for k, v in E.items()}, T_est[sel], T_ref[sel],
                                         cov[sel] if cov is not None else None)
            dt = np.median(np.diff(t_ok)) * 1e-9 if len(t_ok) > 2 else float("nan")
            n_per_s = max(int(round(1.0 / dt)), 1) if np.isfinite(dt) and dt > 0 else 1
            s["rpe_per_s"] = {**M.stats(M.rpe_translation(T_est, T_ref, M.pairs_by_index(len(T_est), n_per_s))),
                              "delta_frames": n_per_s}
            s["rpe_per_m"] = M.stats(M.rpe_translation(T_est, T_ref, M.pairs_by_path(T_est[:, :3, 3], 1.0)))
            travelled = float(np.sum(np.linalg.norm(np.diff(T_ref[:, :3, 3], axis=0), axis=1)))
            s["travelled_m"] = travelled
            if len(E["pos"]):
                s["end_drift_pct"] = float(100 * np.linalg.norm(E["pos"][-1]) / travelled) if travelled > 0 else None
        out["sources"][name] = s
    out["latency_ms"] = {k: {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)), "n": len(v)}
                         for k, v in sorted(run.timing.items()) if v}
    out["landing"] = _landing(run)
    out["target"] = _target(run)
    out["events"] = [{"t_s": t * 1e-9, "kind": k, "text": x} for t, k, x in run.events
                     if not x.startswith("EKF: ")][:200]
    return out


def _landing(run: Run) -> dict | None:
    """Touchdown from the truth: the first sample at the landed height after a descent through
    5 cm above it; error from the pad centre and the vertical speed just before."""
    tr = run.truth
    if tr is None or run.rest_height is None or len(tr.t_ns) < 3:
        return None
    z = tr.T[:, 2, 3]
    above = z > run.rest_height + 0.05
    on = z <= run.rest_height + 0.002
    for i in range(1, len(z)):
        if on[i] and above[:i].any():
            j = max(i - 1, 0)
            vz = float(run.truth_vz[j]) if np.isfinite(run.truth_vz[j]) else float(
                (z[i] - z[i - 2]) / ((tr.t_ns[i] - tr.t_ns[i - 2]) * 1e-9))
            xy = tr.T[i, :2, 3] - (run.pad_xy if run.pad_xy is not None else 0.0)
            return {"t_s": float(tr.t_ns[i] * 1e-9), "xy_error_m": float(np.hypot(*xy)),
                    "vertical_speed_m_s": abs(vz)}
    return None


def _target(run: Run) -> dict | None:
    """The landing target (a car's board): the filter's world position and yaw against
    ``/truth/target/pose``; each detection's board position in the camera against the truth seen
    from the true camera (needs the vehicle's truth and the rig); detections per onboard frame
    after the first and the longest gap between them."""
    if run.target is None:
        return None
    tr: Track = run.target["truth"]
    st = run.target["states"]
    t = np.array([j["timestamp_ns"] for j in st], np.int64)
    det = np.array([bool(j["detected"]) for j in st])
    out: dict = {"frames": len(st), "detected": int(det.sum())}
    if det.any():
        first = int(np.argmax(det))
        out["in_image_pct"] = float(100 * det[first:].mean())
        td = t[first:][det[first:]]
        out["longest_gap_s"] = float(np.max(np.diff(td)) * 1e-9) if len(td) > 1 else None
    usable = [i for i, j in enumerate(st) if j["status"] in ("tracking", "predicting") and j["position"][0] is not None]
    if usable:
        T_ref, ok = truth_at(tr, t[usable])
        P = np.array([st[i]["position"] for i in usable], float)[ok]
        yaw = np.array([st[i]["yaw"] for i in usable], float)[ok]
        e = P - T_ref[ok][:, :3, 3]
        yaw_t = np.arctan2(T_ref[ok][:, 1, 0], T_ref[ok][:, 0, 0])
        ey = (yaw - yaw_t + np.pi) % (2 * np.pi) - np.pi
        out["world"] = {"n": int(ok.sum()), "pos_rmse_m": float(np.sqrt(np.mean(np.sum(e**2, 1)))),
                        "yaw_rmse_deg": float(np.degrees(np.sqrt(np.mean(ey**2))))}
    return out


def json_safe(x: object) -> object:
    """``x`` (nested dicts and lists) with every non-finite float as None: strict JSON."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, list):
        return [json_safe(v) for v in x]
    return x


def parse_bound(item: str, what: str = "METRIC=VALUE") -> tuple[str, float]:
    """One ``--fail-above`` item, ``NAME=VALUE``, as (name, value); a bad one raises
    :class:`UavtrackError` with the rule (a finite number for a named metric)."""
    from uavtrack.errors import UavtrackError

    name, _, val = item.partition("=")
    try:
        v = float(val)
    except ValueError:
        raise UavtrackError(f"--fail-above: expected {what}, got {item!r}") from None
    if not name or not math.isfinite(v):
        raise UavtrackError(f"--fail-above: {item!r}: the bound must be a finite number for a named metric")
    return name, v


def _leaves(x: object, prefix: str) -> Iterator[tuple[str, object]]:
    """Every leaf of a nested dict as (dotted path, value) (lists are not descended into)."""
    if isinstance(x, dict):
        for k, v in x.items():
            yield from _leaves(v, f"{prefix}.{k}" if prefix else str(k))
    else:
        yield prefix, x


def flatten(metrics: dict) -> dict[str, float]:
    """Every number of the metrics (the JSON output) by its dotted path, e.g.
    ``sources.fused.phases.all.ate.rmse`` or ``landing.xy_error_m``; per source also the short
    form without ``sources.`` and ``phases.`` (``fused.all.ate.rmse``, ``fused.all.pos_rmse_m``,
    ``fused.rpe_per_m.rmse``), and ``latency.<stage>.p99`` for ``latency_ms``: the names
    ``--fail-above`` takes. Numbers that could not be computed (None, NaN) are left out."""
    flat: dict[str, float] = {}

    def put(name: str, v: object) -> None:
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            flat[name] = float(v)

    for path, v in _leaves(metrics, ""):
        put(path, v)
    for src, d in metrics.get("sources", {}).items():
        for path, v in _leaves(d, ""):
            put(f"{src}.{path.removeprefix('phases.')}", v)
            if path.startswith("phases.") and path.count(".") == 3:  # fused.all.ate_rmse (older name)
                ph, k, k2 = path.split(".")[1:]
                put(f"{src}.{ph}.{k}_{k2}", v)
    for k, v in metrics.get("latency_ms", {}).items():
        for q in ("p50", "p99"):
            put(f"latency.{k}.{q}", v.get(q))
    return flat


def metric_names(metrics: dict) -> set[str]:
    """Every name :func:`flatten` could give for a log with these sources (computed or not)."""
    out = set(flatten(metrics))
    for path, v in _leaves(metrics, ""):
        if v is None or (isinstance(v, float) and not math.isfinite(v)):
            out.add(path)
    return out


def check_bounds(metrics: dict, bounds: dict[str, float]) -> list[str]:
    """What is over its bound, one text per bound: a metric above it, a known metric this log did
    not compute, or an unknown name (with the nearest known ones)."""
    import difflib

    flat = flatten(metrics)
    names = metric_names(metrics)
    leaves = {n.rsplit(".", 1)[-1] for n in names}
    bad = []
    for k, lim in bounds.items():
        if not math.isfinite(lim):
            raise ValueError(f"bound for {k} is not a finite number ({lim})")
        if k in flat:
            if not flat[k] <= lim:
                bad.append(f"{k} = {flat[k]:.6g} > {lim:g}")
        elif k in names or (k.split(".", 1)[0] in SOURCES + ("landing", "latency") and k.rsplit(".", 1)[-1] in leaves):
            bad.append(f"{k}: not computed for this log")
        else:
            near = difflib.get_close_matches(k, sorted(names), n=3, cutoff=0.5)
            bad.append(f"{k}: unknown metric" + (f" (nearest: {', '.join(near)})" if near else ""))
    return bad


def table(metrics: dict) -> str:
    """The terminal summary."""
    lines = [f"uavtrack report: {metrics['log']}  ({metrics['kind'] or 'log'}"
             + (f", scenario {metrics['scenario']}" if metrics["scenario"] else "") + ")"]
    for p in metrics["problems"]:
        lines.append(f"  note: {p}")
    hdr = (f"{'source':9} {'phase':8} {'n':>5} {'avail%':>7} {'pos mm':>8} {'x mm':>7} {'y mm':>7} {'z mm':>7} "
           f"{'MAPE x/y/z %':>18} {'roll/pitch/yaw deg':>20} {'NEES r/p':>11}")
    lines += ["", hdr, "-" * len(hdr)]
    for s, d in metrics["sources"].items():
        for ph, b in d.get("phases", {"all": {"n": 0}}).items():
            if not b.get("n"):
                lines.append(f"{s:9} {ph:8} {0:>5} {d['availability_pct']:7.1f}  (no scored estimates)")
                continue
            nees = f"{b['nees_rot']:5.1f}/{b['nees_pos']:<5.1f}" if "nees_rot" in b else "-"
            if b.get("covariance") == "covariance not consistent":
                nees += " !"  # explained under the table
            lines.append(
                f"{s:9} {ph:8} {b['n']:>5} {d['availability_pct']:7.1f} {b['pos_rmse_m'] * 1e3:8.2f} "
                f"{b['pos_rmse_x_m'] * 1e3:7.2f} {b['pos_rmse_y_m'] * 1e3:7.2f} {b['pos_rmse_z_m'] * 1e3:7.2f} "
                f"{b['mape_x_pct']:6.2f}/{b['mape_y_pct']:5.2f}/{b['mape_z_pct']:5.2f} "
                f"{b['roll_rmse_deg']:6.3f}/{b['pitch_rmse_deg']:6.3f}/{b['yaw_rmse_deg']:6.3f} {nees:>11}")
        if "rpe_per_m" in d:
            lines.append(f"{'':9} RPE {d['rpe_per_m']['rmse'] * 1e3:.2f} mm per m, {d['rpe_per_s']['rmse'] * 1e3:.2f} mm per s;"
                         f" ATE {d['phases']['all']['ate']['rmse'] * 1e3:.2f} mm")
    bad = [f"{s} {ph}" for s, d in metrics["sources"].items() for ph, b in d.get("phases", {}).items()
           if b.get("covariance") == "covariance not consistent"]
    if bad:
        lo, hi = M.NEES_BAND
        lines.append(f"! covariance not consistent (mean NEES outside [{lo:g}, {hi:g}], 3 expected): " + ", ".join(bad))
    lines.append("")
    lines.append("published (odometry alone): " + "; ".join(
        f"{ph} MAPE {v['mape_x_pct']}/{v['mape_y_pct']}/{v['mape_z_pct']} %, RMSE {v['roll_rmse_deg']}/"
        f"{v['pitch_rmse_deg']}/{v['yaw_rmse_deg']} deg" for ph, v in PUBLISHED.items()))
    if metrics.get("landing"):
        ld = metrics["landing"]
        lines.append(f"touchdown at {ld['t_s']:.2f} s: {ld['xy_error_m'] * 100:.2f} cm from the pad centre, "
                     f"vertical speed {ld['vertical_speed_m_s']:.2f} m/s")
    if metrics.get("target"):
        tg = metrics["target"]
        w = tg.get("world", {})
        lines.append(f"target: detected in {tg['detected']}/{tg['frames']} onboard frames"
                     + (f" ({tg['in_image_pct']:.1f} % after the first, longest gap {tg['longest_gap_s']:.2f} s)"
                        if tg.get("longest_gap_s") is not None else "")
                     + (f"; world position RMSE {w['pos_rmse_m'] * 100:.1f} cm, yaw {w['yaw_rmse_deg']:.2f} deg "
                        "(includes the vehicle's own drift)" if w else ""))
    if metrics.get("latency_ms"):
        lines.append("stage time p50/p99 ms: " + ", ".join(
            f"{k.removesuffix('_ms')} {v['p50']:.2f}/{v['p99']:.2f}" for k, v in metrics["latency_ms"].items()))
    return "\n".join(lines)


def export_tum(run: Run, out_dir: str | Path) -> list[Path]:
    """``<source>.tum`` (the estimate) and ``<source>_truth.tum`` (the truth associated to each of its
    poses), TUM format (t x y z qx qy qz qw, seconds)."""
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    written = []
    for name, tr in run.sources.items():
        if not len(tr.t_ns):
            continue
        T_est, t_ns = tr.T, tr.t_ns
        T_ref = None
        if run.truth is not None:
            T_ref, ok = truth_at(run.truth, t_ns)
            T_est, t_ns, T_ref = T_est[ok], t_ns[ok], T_ref[ok]
        for suffix, Ts in (("", T_est), ("_truth", T_ref)):
            if Ts is None:
                continue
            path = d / f"{name}{suffix}.tum"
            with open(path, "w") as f:
                for t, T in zip(t_ns, Ts):
                    q = quat_xyzw_from_R(T[:3, :3])
                    f.write(f"{t * 1e-9:.9f} {T[0, 3]:.12f} {T[1, 3]:.12f} {T[2, 3]:.12f} "
                            f"{q[0]:.12f} {q[1]:.12f} {q[2]:.12f} {q[3]:.12f}\n")
            written.append(path)
    return written


# -- plots and HTML ---------------------------------------------------------------------------------
def draw_target_servo(run: Run, ax_img, ax_side, title: str = "") -> bool:  # noqa: ANN001
    """The servoing on a target as the lecture contrasts IBVS and PBVS: the board centre's image
    trajectory (normalised coordinates x/z, y/z of each detection's ``t_cam_pad``, coloured by time)
    on ``ax_img``, and the camera's path relative to the board (truth: along the board's x against
    the height over it) on ``ax_side``. False when the run has no target detections."""
    if run.target is None:
        return False
    st = [j for j in run.target["states"] if j["detected"] and j.get("t_cam_pad") is not None]
    if not st:
        return False
    t = np.array([j["timestamp_ns"] for j in st], np.int64)
    c = np.array([j["t_cam_pad"] for j in st], float)
    ok = c[:, 2] > 0.05
    sc = ax_img.scatter(c[ok, 0] / c[ok, 2], c[ok, 1] / c[ok, 2], c=(t[ok] - t[0]) * 1e-9, s=3, cmap="viridis")
    ax_img.plot([0], [0], "+", color="tab:red", ms=12, label="image centre")
    ax_img.set(xlabel="x / z (camera right)", ylabel="y / z (camera down)", title=f"{title} board centre in the image")
    ax_img.invert_yaxis()
    ax_img.set_aspect("equal", adjustable="datalim")
    ax_img.legend(fontsize=8)
    ax_img.figure.colorbar(sc, ax=ax_img, label="t [s] from the first detection")
    tr: Track = run.target["truth"]
    if run.truth is not None:
        T_pad, okp = truth_at(tr, run.truth.t_ns)
        rel = np.einsum("nji,nj->ni", T_pad[:, :3, :3], run.truth.T[:, :3, 3] - T_pad[:, :3, 3])[okp]
        tt = (run.truth.t_ns[okp] - t[0]) * 1e-9
        keep = tt >= 0
        ax_side.scatter(rel[keep, 0], rel[keep, 2], c=tt[keep], s=2, cmap="viridis")
        ax_side.axhline(0.0, color="k", lw=0.8)
        ax_side.axvspan(-0.45, 0.45, ymax=0.03, color="tab:gray", alpha=0.5)
        ax_side.set(xlabel="along the board [m]", ylabel="body over the board [m]",
                    title=f"{title} camera path relative to the board (truth)")
        ax_side.grid(alpha=0.3)
    return True


def plots(run: Run) -> dict[str, bytes]:
    """PNG plots: trajectories (top, side), per-axis error vs time (phases shaded, outages marked),
    error histograms."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pngs: dict[str, bytes] = {}

    def save(fig, name: str) -> None:
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
        plt.close(fig)
        pngs[name] = buf.getvalue()

    colours = {"rig": "tab:blue", "odometry": "tab:orange", "fused": "tab:green"}
    fig, ax = plt.subplots(1, 2, figsize=(12, 5))
    if run.truth is not None:
        ax[0].plot(run.truth.T[:, 0, 3], run.truth.T[:, 1, 3], "k-", lw=2, label="truth")
        ax[1].plot(run.truth.t_ns * 1e-9, run.truth.T[:, 2, 3], "k-", lw=2, label="truth")
    for s, tr in run.sources.items():
        ax[0].plot(tr.T[:, 0, 3], tr.T[:, 1, 3], ".", ms=2, color=colours.get(s), label=s)
        ax[1].plot(tr.t_ns * 1e-9, tr.T[:, 2, 3], ".", ms=2, color=colours.get(s), label=s)
    ax[0].set(xlabel="x [m]", ylabel="y [m]", title="top view", aspect="equal")
    ax[1].set(xlabel="t [s]", ylabel="z [m]", title="side view (height)")
    for a in ax:
        a.legend(loc="best", fontsize=8)
        a.grid(alpha=0.3)
    save(fig, "trajectory")
    if run.truth is None:
        return pngs
    fig, axes = plt.subplots(3, 1, figsize=(12, 8), sharex=True)
    errs: dict[str, Array] = {}
    for s, tr in run.sources.items():
        if not len(tr.t_ns):
            continue
        T_ref, ok = truth_at(run.truth, tr.t_ns)
        e = (tr.T[ok, :3, 3] - T_ref[ok, :3, 3]) * 1e3
        errs[s] = e
        for i in range(3):
            axes[i].plot(tr.t_ns[ok] * 1e-9, e[:, i], lw=0.8, color=colours.get(s), label=s)
    # phases shaded, rig outages marked
    ph = run.truth_phase
    t = run.truth.t_ns * 1e-9
    shades = {"takeoff": "#fde0c5", "cruise": "#e0ecf8", "landing": "#e2f5e1", "hover": "#f3e5f5", "ground": "#eeeeee"}
    start = 0
    for i in range(1, len(ph) + 1):
        if i == len(ph) or ph[i] != ph[start]:
            for a in axes:
                a.axvspan(t[start], t[i - 1], color=shades.get(ph[start], "white"), alpha=0.5, lw=0)
            start = i
    rig = run.sources.get("rig")
    if rig is not None and len(rig.invalid_t_ns):
        for a in axes:
            a.plot(rig.invalid_t_ns * 1e-9, np.zeros(len(rig.invalid_t_ns)), "r|", ms=8, label="rig lost")
    for i, ax_name in enumerate("xyz"):
        axes[i].set_ylabel(f"{ax_name} error [mm]")
        axes[i].grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[2].set_xlabel("t [s] (shaded: flight phases)")
    save(fig, "errors")
    fig, axes = plt.subplots(1, max(len(errs), 1), figsize=(4 * max(len(errs), 1), 3.5))
    axes = np.atleast_1d(axes)
    for a, (s, e) in zip(axes, errs.items()):
        n = np.linalg.norm(e, axis=1)
        a.hist(n, bins=50, color=colours.get(s))
        a.set(title=f"{s}: |position error|", xlabel="mm")
    save(fig, "histograms")
    if run.truth_air is not None and run.pad_xy is not None and np.any(np.isfinite(run.truth_air)):
        # the landing in weather: the lateral error from the pad over the descent, beside the wind
        t = run.truth.t_ns * 1e-9
        lat = np.hypot(*(run.truth.T[:, :2, 3] - run.pad_xy).T) * 100
        near = lat < 30.0  # over the pad (the approach's far part would squash the scale)
        fig, a1 = plt.subplots(figsize=(12, 4))
        a1.plot(t[near], lat[near], ".", ms=1.5, color="tab:green", label="lateral error from the pad (truth)")
        a1.set(xlabel="t [s]", ylabel="lateral error [cm]", title="landing in weather")
        a1.grid(alpha=0.3)
        a2 = a1.twinx()
        a2.plot(t, np.hypot(run.truth_air[:, 0], run.truth_air[:, 1]), lw=0.8, color="tab:gray", label="wind speed")
        a2.set_ylabel("horizontal wind [m/s]")
        for t_ev, kind, text in run.events:
            if kind == "controller" and (text.startswith("abort") or "->descend" in text or "->touchdown" in text):
                a1.axvline(t_ev * 1e-9, color="tab:red" if text.startswith("abort") else "tab:blue", lw=0.8, alpha=0.7)
        h1, l1 = a1.get_legend_handles_labels()
        h2, l2 = a2.get_legend_handles_labels()
        a1.legend(h1 + h2, l1 + l2, loc="upper right", fontsize=8)
        save(fig, "landing_wind")
    if run.extrinsics:
        # replay --refine-extrinsics: each camera's correction over the run (world frame, relative to
        # the given rig), with its 1-sigma band
        t = np.array([t for t, _ in run.extrinsics]) * 1e-9
        cams = [k for k in run.extrinsics[-1][1] if k != "frames"]
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(12, 6), sharex=True)
        for k, cam in enumerate(cams):
            x = np.array([u[cam]["correction"] for _, u in run.extrinsics if cam in u])
            sd = np.array([u[cam]["sigma"] for _, u in run.extrinsics if cam in u])
            tc = t[[cam in u for _, u in run.extrinsics]]
            for j, lab in enumerate("xyz"):
                col = plt.cm.tab10(3 * k + j)
                a1.plot(tc, np.degrees(x[:, j]), color=col, label=f"{cam} d{lab}")
                a1.fill_between(tc, np.degrees(x[:, j] - sd[:, j]), np.degrees(x[:, j] + sd[:, j]), color=col, alpha=0.2)
                a2.plot(tc, x[:, 3 + j] * 1e3, color=col, label=f"{cam} {lab}")
                a2.fill_between(tc, (x[:, 3 + j] - sd[:, 3 + j]) * 1e3, (x[:, 3 + j] + sd[:, 3 + j]) * 1e3, color=col,
                                alpha=0.2)
        a1.set(ylabel="rotation correction [deg]", title="extrinsics refined while tracking (world frame, from the given rig)")
        a2.set(ylabel="translation correction [mm]", xlabel="t [s]")
        for a in (a1, a2):
            a.grid(alpha=0.3)
            a.legend(fontsize=7, ncol=len(cams), loc="upper right")
        save(fig, "extrinsics")
    if run.target is not None:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 5))
        servo = next((m["servo"] for m in run.meta.values() if "servo" in m), "")
        if draw_target_servo(run, a1, a2, servo.upper()):
            save(fig, "target_servo")
        else:
            plt.close(fig)
    return pngs


def write_html(metrics: dict, run: Run, path: str | Path) -> Path:
    import html

    p = Path(path)
    imgs = "".join(f'<h2>{html.escape(k)}</h2><img src="data:image/png;base64,{base64.b64encode(v).decode()}">'
                   for k, v in plots(run).items())
    page = (f"<!doctype html><meta charset='utf-8'><title>uavtrack report</title>"
            f"<style>body{{font-family:sans-serif;max-width:1300px;margin:auto}}pre{{font-size:12px}}</style>"
            f"<h1>uavtrack report</h1><pre>{html.escape(table(metrics))}</pre>{imgs}"
            f"<h2>metrics (JSON)</h2><pre>{html.escape(json.dumps(metrics, indent=1, default=str))}</pre>")
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(page)
    return p
