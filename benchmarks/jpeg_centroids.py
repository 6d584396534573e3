"""Benchmark: marker centroid error against the projected truth, before JPEG and after JPEG with
4:4:4 and 4:2:0 chroma sampling (why the rig records 4:4:4).

Renders frames of a scenario directly (no log), detects each visible, unoccluded marker near its
projected centre and reports the RMS and mean error per variant. JSON out.

    python benchmarks/jpeg_centroids.py [--scenario cruise] [--step 7] [--quality 90] [--seed 1]
"""

from __future__ import annotations

import argparse
import json
import sys

import cv2
import numpy as np

from sim.record import T_world_body_at, build_world
from sim.scenarios import load_scenario
from uavtrack.core.detect import ColourSpec, detect_blobs
from uavtrack.frames import transform_points
from uavtrack.rig import load_rig


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="cruise")
    ap.add_argument("--step", type=int, default=7, help="use every step-th frame")
    ap.add_argument("--quality", type=int, default=90)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    rig, sc = load_rig(), load_scenario(args.scenario)
    world = build_world(rig, sc, args.seed)
    cols = {n: ColourSpec(n, c.rgb[::-1].astype(float), c.hsv_min, c.hsv_max) for n, c in rig.colours.items()}
    variants = {"raw": None, "jpeg_444": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444, "jpeg_420": cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420}
    errs: dict[str, list] = {k: [] for k in variants}
    missed = {k: 0 for k in variants}
    n_frames = int(sc.duration * rig.cameras[0].rate_hz)
    for k in range(0, n_frames, args.step):
        T = T_world_body_at(sc, [k / rig.cameras[0].rate_hz])[0]
        for ci, ren in enumerate(world.external):
            img, truth = ren.render([T], 1.0, False, np.random.default_rng([args.seed, ci, k]))
            cam = rig.cameras[ci]
            uv = cam.model.project_world(cam.T_cam_parent, transform_points(T, rig.vehicle.marker_positions_body))
            for name, sampling in variants.items():
                if sampling is None:
                    im = img
                else:
                    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, args.quality,
                                                         cv2.IMWRITE_JPEG_SAMPLING_FACTOR, sampling])
                    im = cv2.imdecode(buf, cv2.IMREAD_COLOR)
                for i, mk in enumerate(rig.vehicle.markers):
                    if truth[i].visible_fraction < 0.999 or not truth[i].in_frame:
                        continue
                    x, y = np.round(uv[i]).astype(int)
                    bl = detect_blobs(im, [cols[mk.colour]], roi=(x - 12, y - 12, x + 13, y + 13))
                    if not bl:
                        missed[name] += 1
                        continue
                    errs[name].append(min((b.uv - uv[i] for b in bl), key=np.linalg.norm))
    out = {"benchmark": "jpeg_centroids", "scenario": sc.name, "seed": args.seed, "quality": args.quality}
    for name, e in errs.items():
        e = np.array(e)
        out[name] = {"markers": len(e), "missed": missed[name], "rms_px": float(np.sqrt(np.mean(np.sum(e**2, 1)))),
                     "mean_px": e.mean(0).tolist(), "p99_px": float(np.percentile(np.linalg.norm(e, axis=1), 99))}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
