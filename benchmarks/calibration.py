"""Benchmark: wand calibration against the truth (issue: rig calibration). For each seed: record a
wand log on the true rig, calibrate from a start rig whose cameras are off by ``--start-mm`` and
``--start-deg`` (random directions, seeded), and measure (a) the *relative* calibration: each
camera's pose error after aligning the calibrated camera set to the true one by the best rigid
transform (gauge-free), (b) the *world* alignment (the ground frame's work): the pose errors as
they are, and the world frame's own error (its axes' rotation, its origin's offset), (c) the
reprojection RMS, (d) the calibration's wall time; and, with ``--tracking``, the rig
RMSE of hover / cruise / landing replayed with the calibrated rig against the true rig; with an
unsynchronised rig (``benchmarks/rigs/lab_unsynchronised.toml``: known offsets and stamp errors
only the simulator knows), the estimated stamp errors against the true ones. JSON out.

    python benchmarks/calibration.py [--rig rigs/lab.toml] [--seeds 1,2,3] [--duration 60] [--intrinsics [--fix-distortion]]
                                     [--start-focal-pct P] [--start-dist-pct P] [--tracking]
                                     [--scenario wand|FILE.toml] [--specular S]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.rig_noise import with_specular  # noqa: E402
from benchmarks.rig_tracking import OUT  # noqa: E402
from sim.rigvariants import with_extrinsic_error  # noqa: E402
from uavtrack.core.wand import align_poses  # noqa: E402
from uavtrack.frames import so3_log  # noqa: E402
from uavtrack.rig import load_rig  # noqa: E402


def perturbed(rig_path: Path, mm: float, deg: float, seed: int, out: Path, focal_pct: float = 0.0,
              dist_pct: float = 0.0) -> Path:
    """The start rig: ``sim.rigvariants.with_extrinsic_error`` written to ``out``."""
    out.write_text(with_extrinsic_error(rig_path, mm, deg, seed, focal_pct, dist_pct))
    return out


def camera_errors_px(truth, got, G: np.ndarray) -> dict[str, dict[str, float]]:  # noqa: ANN001
    """Per camera, how far the calibrated camera (pose aligned by ``G``, lens and all) projects
    points that the true camera sees over its whole image at 2 / 4 / 6 m (median and max [px]);
    and its lens alone against the truth's (``lens_*``: the pixel field, pose ignored)."""
    from uavtrack.core.lensfit import projection_error_px

    out = {}
    for c in truth.cameras:
        g = got.camera(c.name)
        e = projection_error_px(c.model, np.linalg.inv(c.T_parent_cam), g.model, np.linalg.inv(G @ g.T_parent_cam))
        lens = projection_error_px(c.model, np.eye(4), g.model, np.eye(4), depths=(1.0,))
        out[c.name] = {"median": float(np.median(e)), "max": float(np.max(e)),
                       "lens_median": float(np.median(lens)), "lens_max": float(np.max(lens))}
    return out


def pose_err(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    return (float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]) * 1e3),
            float(np.degrees(np.linalg.norm(so3_log(T_a[:3, :3].T @ T_b[:3, :3])))))


def scale_ppm(got: Path | str, truth: Path | str) -> float:
    """The calibrated camera set's scale against the truth's: the RMS distance of the camera
    centres from their mean, over the truth's, less 1 [ppm] (what a rigid alignment cannot take out)."""
    t, g = load_rig(truth), load_rig(got)
    A = np.array([g.camera(c.name).T_parent_cam[:3, 3] for c in t.cameras])
    B = np.array([c.T_parent_cam[:3, 3] for c in t.cameras])
    return float(1e6 * (np.sqrt(((A - A.mean(0)) ** 2).sum() / ((B - B.mean(0)) ** 2).sum()) - 1))


def scenario_tag(scenario: str) -> str:
    """What a wand scenario other than the built-in adds to the names of its files under OUT."""
    return "" if scenario == "wand" else f"{Path(scenario).stem}_"


def ensure_wand(rig_path: Path, seed: int, duration: float, scenario: str = "wand") -> Path:
    log = OUT / f"wand_{scenario_tag(scenario)}{rig_path.stem}_{duration:g}_{seed}.mcap"
    if not log.exists():
        subprocess.run([sys.executable, "-m", "uavtrack.cli", "sim", "record", "--scenario", scenario, "--seed", str(seed),
                        "--duration", str(duration), "--rig", str(rig_path), "--out", str(log)], check=True,
                       capture_output=True)
    return log


def rig_rmse(log: Path, rig: Path | None, tag: str) -> tuple[float, float]:
    """The rig's position RMSE [m] against the truth as it is, and after aligning the trajectory
    to the truth by the best rigid transform (as evo's alignment does: blind to an error common to
    the whole rig, such as the world frame's)."""
    from uavtrack.core.wand import rigid_align
    from uavtrack.replay import ReplayOptions, replay
    from uavtrack.report import compute, load_run, truth_at

    out = OUT / f"calrun_{log.stem}_{tag}.mcap"
    replay(log, out, ReplayOptions(progress=False, rig=str(rig) if rig else None))
    run = load_run(out)
    tr = run.sources["rig"]
    T_ref, ok = truth_at(run.truth, tr.t_ns)
    A, B = tr.T[ok][:, :3, 3], T_ref[ok][:, :3, 3]
    R, t = rigid_align(A, B)
    aligned = float(np.sqrt(np.mean(np.sum((A @ R.T + t - B) ** 2, axis=1))))
    return float(compute(run)["sources"]["rig"]["phases"]["all"]["pos_rmse_m"]), aligned


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rig", default=str(ROOT / "rigs" / "lab.toml"))
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--start-mm", type=float, default=5.0)
    ap.add_argument("--start-deg", type=float, default=0.5)
    ap.add_argument("--start-focal-pct", type=float, default=0.0)
    ap.add_argument("--start-dist-pct", type=float, default=0.0,
                    help="the start rig's distortion coefficients each off by this many %% (seeded signs)")
    ap.add_argument("--intrinsics", action="store_true")
    ap.add_argument("--fix-distortion", action="store_true", help="with --intrinsics: the lens distortion held")
    ap.add_argument("--scenario", default="wand", help="the wand scenario (a name or a file; default: wand)")
    ap.add_argument("--specular", type=float, default=None,
                    help="the rig with its [lighting] specular set to this (0: no highlights on the spheres)")
    ap.add_argument("--tracking", action="store_true", help="also replay hover, cruise and landing with the result")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    rig_path = Path(args.rig if args.specular is None else with_specular(args.rig, args.specular))
    truth = load_rig(rig_path)
    results = []
    for seed in [int(s) for s in args.seeds.split(",")]:
        log = ensure_wand(rig_path, seed, args.duration, args.scenario)
        tag = f"_f{args.start_focal_pct:g}" if args.start_focal_pct else ""  # its own file: runs share OUT
        tag += f"_d{args.start_dist_pct:g}" if args.start_dist_pct else ""
        start = perturbed(rig_path, args.start_mm, args.start_deg, seed, OUT / f"start_{rig_path.stem}_{seed}{tag}.toml",
                          args.start_focal_pct, args.start_dist_pct)
        k_tag = ("_K" + ("fixdist" if args.fix_distortion else "")) if args.intrinsics else ""
        cal = OUT / f"calibrated_{scenario_tag(args.scenario)}{rig_path.stem}_{seed}{tag}{k_tag}.toml"
        flags = (["--intrinsics"] if args.intrinsics else []) + (["--fix-distortion"] if args.fix_distortion else [])
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, "-m", "uavtrack.cli", "calibrate", str(log), "--rig", str(start), "--out",
                            str(cal), "--json", str(cal.with_suffix(".json"))] + flags,
                           capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if p.returncode:
            results.append({"seed": seed, "error": p.stderr.strip()[-300:]})
            continue
        got = load_rig(cal)
        Tt = np.array([c.T_parent_cam for c in truth.cameras])
        Tg = np.array([got.camera(c.name).T_parent_cam for c in truth.cameras])
        G = align_poses(Tg, Tt)
        rel = [pose_err(G @ a, b) for a, b in zip(Tg, Tt)]
        world = [pose_err(a, b) for a, b in zip(Tg, Tt)]
        # the world frame's own error: G maps the calibrated world onto the true one (p_true = R p + t);
        # its rotation is the axes' error, its translation the origin's (the per-camera world errors
        # add the rotation times each camera's lever arm: 0.01 deg is 0.8 mm at 4.5 m)
        world_frame = {"deg": float(np.degrees(np.linalg.norm(so3_log(G[:3, :3])))),
                       "origin_mm": float(np.linalg.norm(G[:3, 3]) * 1e3)}
        start_rig = load_rig(start)
        before = [pose_err(start_rig.camera(c.name).T_parent_cam, c.T_parent_cam) for c in truth.cameras]
        rep = json.loads(cal.with_suffix(".json").read_text())
        r = {"seed": seed, "rig": rig_path.name, "scenario": args.scenario, "duration_s": args.duration,
             "intrinsics": args.intrinsics, "distortion_refined": args.intrinsics and not args.fix_distortion,
             "start_focal_pct": args.start_focal_pct, "start_dist_pct": args.start_dist_pct,
             "calibrate_wall_s": wall,
             "start_error": {c.name: {"mm": e[0], "deg": e[1]} for c, e in zip(truth.cameras, before)},
             "relative_error": {c.name: {"mm": e[0], "deg": e[1]} for c, e in zip(truth.cameras, rel)},
             "world_error": {c.name: {"mm": e[0], "deg": e[1]} for c, e in zip(truth.cameras, world)},
             "world_frame_error": world_frame,
             "scale_ppm": scale_ppm(cal, rig_path),
             "projection_error_px": camera_errors_px(truth, got, G),
             "start_projection_error_px": camera_errors_px(truth, start_rig, align_poses(
                 np.array([start_rig.camera(c.name).T_parent_cam for c in truth.cameras]), Tt)),
             "reprojection_rms_px": {n: c["reprojection_rms_px"] for n, c in rep["cameras"].items()},
             "wand_length_error_mm": rep["wand_length_error_mm"]}
        if rep.get("stamp_errors_ms"):  # unsynchronised cameras: the estimate against the simulator's truth
            e_true = np.array([c.stamp_error_s for c in truth.cameras]) * 1e3
            r["stamp_errors_ms"] = {c.name: {"estimated": rep["stamp_errors_ms"][c.name]["error"],
                                             "sigma": rep["stamp_errors_ms"][c.name]["sigma"],
                                             "true": float(e - e_true.mean())}
                                    for c, e in zip(truth.cameras, e_true) if c.name in rep["stamp_errors_ms"]}
        if args.intrinsics:
            r["focal_error_pct"] = {c.name: 100 * (got.camera(c.name).model.fx / c.model.fx - 1) for c in truth.cameras}
        if args.tracking:
            from benchmarks.rig_tracking import ensure_log

            r["tracking"] = {}
            for sc in ("hover", "cruise", "landing"):
                lg = ensure_log(sc, 20.0, 1, None if rig_path.resolve() == (ROOT / "rigs" / "lab.toml").resolve()
                                else str(rig_path))
                (a, a_al), (b, b_al) = rig_rmse(lg, None, "true"), rig_rmse(lg, cal, f"cal{seed}")
                (c, c_al) = rig_rmse(lg, start, f"start{seed}")
                r["tracking"][sc] = {"true_rig_mm": a * 1e3, "calibrated_rig_mm": b * 1e3, "ratio": b / a,
                                     "start_rig_mm": c * 1e3, "aligned": {"true_rig_mm": a_al * 1e3,
                                                                          "calibrated_rig_mm": b_al * 1e3,
                                                                          "start_rig_mm": c_al * 1e3,
                                                                          "ratio": b_al / a_al}}
        results.append(r)
        print(json.dumps(r), file=sys.stderr)
    out = Path(args.out) if args.out else ROOT / "benchmarks" / "results" / (
        f"calibration_{rig_path.stem}{'_intrinsics' if args.intrinsics else ''}"
        f"{'_fixdist' if args.intrinsics and args.fix_distortion else ''}"
        f"{f'_dist{args.start_dist_pct:g}' if args.start_dist_pct else ''}.json")
    out.write_text(json.dumps(results, indent=1))
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
