"""Benchmark: external trinocular tracking on recorded scenarios, against the truth and the CRLB.

For each scenario (recorded with the default rig and seed, cached under benchmarks/out/):
position RMSE, roll/pitch/yaw RMSE, availability on frames where >= 2 cameras see >= 3 markers,
the Cramer-Rao lower bound on position for the observations of each frame with the measured
centroid noise, per-scenario specials (occlusion: while blind and PnP-only; distractors: worst
error; fov_exit: re-acquisition delay; lighting: availability), and per-frame-set time of the
stage with ROI tracking and with full-frame search, decoding timed separately. JSON out.

    python benchmarks/rig_tracking.py [--scenarios hover,cruise,...] [--duration 30] [--seed 1]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
import tomllib
from pathlib import Path

import cv2
import numpy as np

from sim.record import RECORDING_FORMAT, record
from sim.scenarios import load_scenario
from uavtrack.adapters.mcaplog import read_attachments, read_metadata
from uavtrack.adapters.opencv import decode_jpeg
from uavtrack.logformat import frame_sets_of, load_marker_truth, load_rig_from_log, load_truth
from uavtrack.adapters.jpeg import JpegImage, chroma_subsampled
from uavtrack.core.detect import ColourSpec, detect_blobs, refine_spheres
from uavtrack.core.metrics import nees, pose_errors, summary
from uavtrack.core.rigidfit import Observation, fisher_information
from uavtrack.frames import transform_points
from uavtrack.rig import load_rig
from uavtrack.tracking import RigTracker, chroma_grow

OUT = Path(__file__).resolve().parent / "out"
ROOT = Path(__file__).resolve().parent.parent
DEFAULT_RIGS = (ROOT / "rigs" / "lab.toml", ROOT / "rigs" / "lab_realistic.toml")


def add_rig_argument(ap: argparse.ArgumentParser) -> None:
    """The benchmarks' ``--rig`` (repeatable; default both rigs side by side)."""
    ap.add_argument("--rig", action="append", default=None,
                    help="rig file (repeatable; default rigs/lab.toml and rigs/lab_realistic.toml side by side)")


def rigs_of(args: argparse.Namespace) -> list[tuple[str | None, str]]:
    """Per rig asked for: (its path, None for the default rigs/lab.toml, as ensure_log and
    load_rig take it; its name for the results)."""
    paths = args.rig or [str(p) for p in DEFAULT_RIGS]
    return [(None if Path(p).resolve() == DEFAULT_RIGS[0] else p, Path(p).stem) for p in paths]
ALL = ["hover", "cruise", "landing", "occlusion", "distractors", "fov_exit", "lighting"]


def ensure_log(name: str, duration: float | None, seed: int, rig_path: str | None = None) -> Path:
    """The scenario recorded with a rig (default rigs/lab.toml), cached under benchmarks/out/."""
    OUT.mkdir(exist_ok=True)
    tag = "" if rig_path is None else f"{Path(rig_path).stem}_"
    p = OUT / f"{tag}{name}_{duration or 'full'}_{seed}.mcap"
    # a log cached by an older recorder (another image encoding) is recorded again
    if p.exists() and read_metadata(p).get("uavtrack", {}).get("format") != RECORDING_FORMAT:
        p.unlink()
    if not p.exists():
        record(load_scenario(name, duration=duration), load_rig(rig_path), seed, p, progress=False)
    return p


def with_centroid(rig, centroid: str | None):
    """The rig with every camera's ``centroid`` set (None: as the rig says)."""
    if centroid is None:
        return rig
    return dataclasses.replace(rig, cameras=[dataclasses.replace(c, centroid=centroid) for c in rig.cameras])


def run_tracker(log: Path, roi: bool, centroid: str | None = None):
    rig = with_centroid(load_rig_from_log(log), centroid)
    tr = RigTracker(rig, roi_tracking=roi)
    out, decode_ms = [], []
    for t, imgs, stamps in frame_sets_of(log, rig):
        t0 = time.perf_counter()
        dec = {k: JpegImage(v) for k, v in imgs.items()}
        for im in dec.values():
            im.array()  # decoded here, timed apart from the stage (the JPEG's chroma sampling stays known)
        decode_ms.append((time.perf_counter() - t0) * 1e3)
        out.append(tr.process(t, dec, stamps))
    return rig, out, decode_ms, tr


def centroid_noise(log: Path, rig, truth, vis, step: int = 5) -> float:
    """Measured RMS [px] of blob centroids vs projected truth (visible, unoccluded markers), with
    each camera's centroid (``centroid = "sphere"``: the sphere model over the coverage blob) and the
    tracker's 4:2:0 fringes."""
    cols = {n: ColourSpec(n, c.rgb[::-1].astype(float), c.hsv_min, c.hsv_max) for n, c in rig.colours.items()}
    errs = []
    for k, (t, imgs, _) in enumerate(frame_sets_of(log, rig)):
        if k % step:
            continue
        T = truth.T_world_body[truth.index_at(t)]
        for name, jpeg in imgs.items():
            cam = rig.camera(name)
            img = decode_jpeg(jpeg)
            c420 = chroma_subsampled(jpeg)
            sphere = cam.centroid == "sphere"
            uv = cam.model.project_world(cam.T_cam_parent, transform_points(T, rig.vehicle.marker_positions_body))
            for i, mk in enumerate(rig.vehicle.markers):
                info = vis.get((name, t), [{}] * len(rig.vehicle.markers))[i]
                if info.get("visible_fraction", 0) < 0.999 or not info.get("in_frame"):
                    continue
                x, y = np.round(uv[i]).astype(int)
                bl = detect_blobs(img, [cols[mk.colour]], roi=(x - 12, y - 12, x + 13, y + 13),
                                  noise_sigma=cam.noise_sigma, linear=cam.linear_lut,
                                  grow=chroma_grow(c420))  # the tracker's rule
                if bl and sphere:
                    bl = refine_spheres([(img, (0, 0), bl)], cols, [cam.linear_lut], [c420])[0]
                if bl:
                    errs.append(min((b.uv - uv[i] for b in bl), key=np.linalg.norm))
    e = np.array(errs)
    return float(np.sqrt(np.mean(e**2))) if len(e) else float("nan")


def crlb_position(rig, T: np.ndarray, seen: dict[str, list[int]], sigma_px: float) -> float:
    """sqrt(trace) of the position block of the inverse Fisher information for these views."""
    obs = []
    for name, idx in seen.items():
        if not idx:
            continue
        cam = rig.camera(name)
        pw = transform_points(T, rig.vehicle.marker_positions_body[idx])
        pc = transform_points(cam.T_cam_parent, pw)
        xy = pc[:, :2] / pc[:, 2:3]
        cov = cam.model.normalized_cov(xy, np.tile(np.eye(2) * sigma_px**2, (len(idx), 1, 1)))
        obs.append(Observation(cam.T_cam_parent, np.array(idx), xy, cov))
    try:
        C = np.linalg.inv(fisher_information(T, rig.vehicle.marker_positions_body, obs))
    except np.linalg.LinAlgError:
        return float("nan")
    return float(np.sqrt(np.trace(C[3:, 3:])))


def evaluate(name: str, duration: float | None, seed: int, timing: bool, rig_path: str | None = None,
             centroid: str | None = None) -> dict:
    log = ensure_log(name, duration, seed, rig_path)
    rig, ests, decode_ms, tr = run_tracker(log, roi=True, centroid=centroid)
    counts = tr.counts
    truth = load_truth(log)
    vis = load_marker_truth(log)
    sc = tomllib.loads(read_attachments(log)["scenario.toml"].decode())
    blind = [(e["t0"], e["t1"]) for e in sc.get("events", []) if e.get("type") == "blind"]
    sigma = centroid_noise(log, rig, truth, vis)
    rows = []
    for e in ests:
        seen = {c.name: [i for i, m in enumerate(vis.get((c.name, e.t_ns), [])) if m["visible_fraction"] > 0.5
                         and m["in_frame"]] for c in rig.cameras}
        n_cams3 = sum(1 for v in seen.values() if len(v) >= 3)
        trackable = n_cams3 >= 2 or sum(len(v) >= 2 for v in seen.values()) >= 2
        T_true = truth.T_world_body[truth.index_at(e.t_ns)]
        rows.append((e, T_true, seen, n_cams3, trackable))
    valid = [r for r in rows if r[0].valid]
    errs = pose_errors(np.array([r[0].T_world_body for r in valid]), np.array([r[1] for r in valid])) if valid \
        else {"pos": np.zeros((0, 3)), "rpy": np.zeros((0, 3)), "angle": np.zeros(0)}
    res = {"scenario": name, "log": log.name, "frame_sets": len(rows), "centroid_noise_px_per_axis": sigma / np.sqrt(2),
           "centroid_noise_px_rms": sigma, **summary(errs)}
    eligible = [r for r in rows if r[3] >= 2]
    six = [i for i, r in enumerate(valid) if r[0].mode == "6dof"]
    if six:
        nr, npos = nees(np.array([valid[i][0].T_world_body for i in six]), np.array([valid[i][1] for i in six]),
                        np.array([valid[i][0].cov for i in six]))
        res["nees_rot"], res["nees_pos"] = float(np.mean(nr)), float(np.mean(npos))
    if six:  # the multi-camera poses alone (a few one-camera PnP poses can dominate the RMSE)
        n6 = np.linalg.norm(errs["pos"][six], axis=1)
        res["pos_rmse_6dof_m"] = float(np.sqrt(np.mean(n6**2)))
        res["pos_max_6dof_m"] = float(n6.max())
    if valid:
        res["pos_median_m"] = float(np.median(np.linalg.norm(errs["pos"], axis=1)))
    res["availability_2cams_3markers"] = float(np.mean([r[0].valid for r in eligible])) if eligible else float("nan")
    res["availability_all"] = float(np.mean([r[0].valid for r in rows]))
    cr = [crlb_position(rig, r[1], {k: v for k, v in r[2].items() if k in r[0].diag.get("cameras_used", [])},
                        sigma / np.sqrt(2)) for r in valid[::3] if r[0].mode == "6dof"]
    cr = np.array([c for c in cr if np.isfinite(c)])
    if len(cr):
        res["crlb_pos_rms_m"] = float(np.sqrt(np.mean(cr**2)))
        res["rmse_over_crlb"] = res["pos_rmse_m"] / res["crlb_pos_rms_m"]
    res["modes"] = {m: sum(1 for r in rows if r[0].mode == m) for m in {r[0].mode for r in rows}}
    res["counts"] = dict(counts)
    # the variance components the residuals showed, at the end (core/noise.VarianceFactors)
    res["noise_at_end"] = {c.name: {"factor": float(f), "floor_px": float(np.sqrt(b))}
                           for c, f, b in zip(rig.cameras, tr.noise.factor, tr.noise.floor_px2)}
    # specials
    if blind:
        def in_blind(t):
            return any(a <= t * 1e-9 <= b for a, b in blind)
        # one camera blind, two still see the vehicle (the figure of the issue); PnP-only apart
        sel = [i for i, r in enumerate(valid) if in_blind(r[0].t_ns) and r[0].mode != "pnp"]
        res["while_one_camera_blind"] = summary({k: v[sel] for k, v in errs.items()})
        sel = [i for i, r in enumerate(valid) if r[0].mode == "pnp"]
        res["pnp_only"] = summary({k: v[sel] for k, v in errs.items()})
    res["outputs_over_5cm"] = int(np.sum(np.linalg.norm(errs["pos"], axis=1) > 0.05))
    # re-acquisition: from a frame that becomes trackable after >= 0.3 s not trackable, to the first valid pose
    delays, gap_start = [], None
    for r in rows:
        if not r[4]:
            gap_start = gap_start or r[0].t_ns
            continue
        if gap_start is not None:
            t_back = r[0].t_ns
            if (t_back - gap_start) * 1e-9 >= 0.3:
                later = [x[0].t_ns for x in rows if x[0].t_ns >= t_back and x[0].valid]
                delays.append(((later[0] - t_back) * 1e-9) if later else float("inf"))
            gap_start = None
    if delays:
        res["reacquire_delay_max_s"] = float(max(delays))
        res["reacquisitions"] = len(delays)
    ms = np.array([e.diag.get("ms", np.nan) for e in ests])
    res["stage_ms_roi_median"] = float(np.nanmedian(ms))
    res["stage_ms_roi_p99"] = float(np.nanpercentile(ms, 99))
    res["decode_ms_per_frame_set_median"] = float(np.median(decode_ms))
    if timing:
        _, full, _, _ = run_tracker(log, roi=False, centroid=centroid)
        msf = np.array([e.diag.get("ms", np.nan) for e in full])
        res["stage_ms_full_median"] = float(np.nanmedian(msf))
        res["stage_ms_full_p99"] = float(np.nanpercentile(msf, 99))
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", default=",".join(ALL))
    ap.add_argument("--duration", type=float, default=None, help="cut every scenario to this length [s]")
    ap.add_argument("--seed", type=int, default=1)
    add_rig_argument(ap)
    ap.add_argument("--no-timing", action="store_true", help="skip the full-frame timing run")
    ap.add_argument("--centroid", choices=("coverage", "sphere"), default=None,
                    help="every camera's marker centroid (default: as the recorded rig says)")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)  # the speed figures are for one core
    results = [dict(evaluate(n, args.duration, args.seed, timing=(n == "cruise" and not args.no_timing),
                             rig_path=path, centroid=args.centroid), rig=name, centroid=args.centroid or "rig")
               for path, name in rigs_of(args) for n in args.scenarios.split(",")]
    print(json.dumps(results, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
