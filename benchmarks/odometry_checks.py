"""Benchmark: the measurements behind three odometry design choices (JSON out, seeded).

1. ``magsac``: MAGSAC++ homographies on raw normalised coordinates vs on pixel-scaled ones (what
   ``adapters.opencv.find_homography`` does), fresh KLT tracks between consecutive blurred
   `aggressive` frames: inliers and median transfer residual.
2. ``realign``: a rendered pure climb (no lateral motion, truth as the reference) with and
   without re-aligning the tracks on the keyframe (``odometry.REALIGN_EVERY``): end error.
3. ``tilt_prior``: `takeoff` with the truth as the reference, without the tilt prior, with the
   default 0.05 deg and with 0.01 deg: end drift and MAPE.

    python -m benchmarks.odometry_checks [--only magsac,realign,tilt_prior]
"""

from __future__ import annotations

import argparse
import json
import sys

import cv2
import numpy as np

import uavtrack.odometry as odo
from benchmarks.rig_tracking import ensure_log
from uavtrack.adapters import opencv as cvad
from uavtrack.logformat import iter_images, load_rig_from_log, load_truth
from uavtrack.core.metrics import mape, pose_errors
from uavtrack.frames import make_T, so3_exp


def magsac(first: int = 50, n: int = 5) -> list[dict]:
    log = ensure_log("aggressive", None, 1)
    rig = load_rig_from_log(log)
    m = rig.onboard.model
    grid = m.normalized_grid()
    frames = [cvad.decode_jpeg(im.jpeg, grey=True) for k, im in enumerate(iter_images(log, {"down"}))
              if first <= k <= first + n]
    out = []
    for k in range(len(frames) - 1):
        pts = cvad.detect_corners(frames[k], 180, 14.2)
        p, ok = cvad.track_klt(frames[k], frames[k + 1], pts)
        x1, x2 = m.lookup_normalized(grid, pts[ok]), m.lookup_normalized(grid, p[ok])
        row = {"frame": first + k, "tracks": int(ok.sum())}
        for name, scale in (("raw_normalised", 1.0), ("pixel_scaled", m.fx)):
            H, inl = cv2.findHomography(x1 * scale, x2 * scale, cv2.USAC_MAGSAC, scale / m.fx,
                                        maxIters=500, confidence=0.999)
            X = np.column_stack([x1 * scale, np.ones(len(x1))]) @ H.T
            r = np.linalg.norm(X[:, :2] / X[:, 2:] - x2 * scale, axis=1) * m.fx / scale
            row[name] = {"inliers": int(inl.sum()), "median_residual_px": float(np.median(r))}
        out.append(row)
    return out


def realign(climbs=((0.5, 1.0), (1.0, 1.5), (0.2, 0.4)), n: int = 60) -> list[dict]:
    from sim.render import OnboardRenderer
    from sim.world import make_ground
    from uavtrack.rig import load_rig

    rig = load_rig()
    rng = np.random.default_rng(1)
    renderer = OnboardRenderer(rig, make_ground(rng, rig), rng)
    out = []
    default = odo.REALIGN_EVERY
    for z0, z1 in climbs:
        row = {"climb_m": [z0, z1]}
        for name, every in (("realigned", default), ("chained_only", 10**9)):
            odo.REALIGN_EVERY = every
            poses = [make_T(so3_exp([0, 0, 0]), [1.0, 0.7, z0 + (z1 - z0) * k / n]) for k in range(n + 1)]
            od = odo.HomographyOdometry(rig)
            od.reset(0, poses[0])
            for k, T in enumerate(poses):
                est, _ = od.process(int(k * 33_333_333), renderer.render([T], 1.0, np.random.default_rng([1, k])), T)
            row[name + "_end_error_mm"] = float(np.linalg.norm(pose_errors(est.T_world_body[None], T[None])["pos"][0]) * 1e3)
        odo.REALIGN_EVERY = default
        out.append(row)
    return out


def tilt_prior() -> list[dict]:
    log = ensure_log("takeoff", None, 1)
    rig, truth = load_rig_from_log(log), load_truth(log)
    frames = [(im.t_ns, cvad.decode_jpeg(im.jpeg, grey=True)) for im in iter_images(log, {"down"})]
    out = []
    for sigma in (0.0, odo.TILT_PRIOR_SIGMA, odo.FUSED_TILT_PRIOR_SIGMA):
        od = odo.HomographyOdometry(rig)
        est, tru = [], []
        for t, img in frames:
            T = truth.T_world_body[truth.index_at(t)]
            if not od.initialised:
                od.reset(t, T)
            est.append(od.process(t, img, T, ref_tilt_sigma_deg=sigma)[0].T_world_body)
            tru.append(T)
        E = pose_errors(np.array(est), np.array(tru))
        p = np.array(tru)[:, :3, 3]
        dist = float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))
        out.append({"tilt_prior_sigma_deg": sigma or None, "end_drift_pct": float(100 * np.linalg.norm(E["pos"][-1]) / dist),
                    "mape_xyz_pct": mape(E["pos"], p).tolist(), "rmse_rpy_deg": np.sqrt(np.mean(E["rpy"] ** 2, 0)).tolist()})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", default="magsac,realign,tilt_prior")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    checks = {"magsac": magsac, "realign": realign, "tilt_prior": tilt_prior}
    print(json.dumps({k: checks[k]() for k in args.only.split(",")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
