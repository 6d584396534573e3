"""Benchmark: marker centroid error against the projected truth, per rig, before JPEG and after
the camera's own JPEG (and 4:2:0 when the camera records 4:4:4), with and without the specular
highlights of the rig's sun (``lighting.specular``).

Renders frames of a scenario directly (no log), detects each visible, unoccluded marker near its
projected centre with the tracker's detector (the camera's transfer curve undone when it has
``gamma = "srgb"``; ``jpeg_not_linearised``: without that; a 4:2:0 JPEG's blobs with their fringes
as the tracker takes them, ``jpeg_420_no_fringe``: without; ``jpeg_fringe``: a full-chroma JPEG
with them, which the tracker does not give it; ``--bayer``: through a Bayer sensor, demosaiced) and reports the RMS, the mean (bias) overall and per colour, and the p99.
JSON out.

    python benchmarks/jpeg_centroids.py [--rig rigs/lab_realistic.toml] [--scenario cruise] [--step 7] [--seed 1] [--sphere]
                                        [--bayer]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run as a script: the repo root for `benchmarks`
from benchmarks.rig_tracking import add_rig_argument, rigs_of  # noqa: E402
from sim.record import T_world_body_at, build_world
from sim.scenarios import load_scenario
from sim.ros2bag import rggb_mosaic
from uavtrack.adapters.jpeg import encode_jpeg
from uavtrack.adapters.opencv import bayer_rggb_to_bgr
from uavtrack.core.detect import ColourSpec, detect_blobs, refine_spheres
from uavtrack.frames import transform_points
from uavtrack.rig import Rig, load_rig
from uavtrack.tracking import chroma_grow

def measure(rig: Rig, scenario: str, step: int, seed: int, sphere: bool = False, bayer: bool = False) -> dict:
    sc = load_scenario(scenario)
    world = build_world(rig, sc, seed)
    cols = {n: ColourSpec(n, c.rgb[::-1].astype(float), c.hsv_min, c.hsv_max) for n, c in rig.colours.items()}
    sub420 = rig.cameras[0].jpeg_sampling == "420"
    variants = ["raw", "jpeg"] + (["jpeg_420", "jpeg_fringe"] if not sub420 else []) + \
        (["jpeg_not_linearised"] if rig.cameras[0].gamma == "srgb" else []) + ["jpeg_420_no_fringe"] + \
        (["bayer", "bayer_fringe"] if bayer else [])
    if sphere:  # each variant also through the sphere model (core/spherefit.py) over its coverage blob
        variants = variants + [v + "_sphere" for v in variants]
    errs: dict[str, list] = {k: [] for k in variants}
    by_colour: dict[str, dict[str, list]] = {k: {c: [] for c in cols} for k in variants}
    missed = {k: 0 for k in variants}
    n_frames = int(sc.duration * rig.cameras[0].rate_hz)
    for k in range(0, n_frames, step):
        T = T_world_body_at(sc, [k / rig.cameras[0].rate_hz])[0]
        for ci, ren in enumerate(world.external):
            img, truth = ren.render([T], 1.0, False, np.random.default_rng([seed, ci, k]))
            cam = rig.cameras[ci]
            uv = cam.model.project_world(cam.T_cam_parent, transform_points(T, rig.vehicle.marker_positions_body))
            for name in [v for v in variants if not v.endswith("_sphere")]:
                # the 4:2:0 JPEGs' fringes as the tracker takes them (tracking._grow), or without
                c420 = name.startswith("jpeg_420") or (name.startswith("jpeg") and sub420)
                grow = chroma_grow((c420 and name != "jpeg_420_no_fringe") or name == "jpeg_fringe")
                if name == "raw":
                    im = img
                elif name.startswith("bayer"):  # the render through a Bayer sensor, demosaiced as a raw bag's
                    im = bayer_rggb_to_bgr(rggb_mosaic(img))
                    grow = chroma_grow(name == "bayer_fringe")
                else:
                    im = cv2.imdecode(np.frombuffer(encode_jpeg(img, cam.jpeg_quality, "420" if c420
                                                                else cam.jpeg_sampling, cam.jpeg_restart), np.uint8),
                                      cv2.IMREAD_COLOR)
                for i, mk in enumerate(rig.vehicle.markers):
                    if truth[i].visible_fraction < 0.999 or not truth[i].in_frame:
                        continue
                    x, y = np.round(uv[i]).astype(int)
                    bl = detect_blobs(im, [cols[mk.colour]], roi=(x - 12, y - 12, x + 13, y + 13),
                                      noise_sigma=cam.noise_sigma,
                                      linear=None if name == "jpeg_not_linearised" else cam.linear_lut, grow=grow)
                    if not bl:
                        missed[name] += 1
                        continue
                    e = min((b.uv - uv[i] for b in bl), key=np.linalg.norm)
                    errs[name].append(e)
                    by_colour[name][mk.colour].append(e)
                    if sphere:
                        lin = None if name == "jpeg_not_linearised" else cam.linear_lut
                        bs = refine_spheres([(im, (0, 0), bl)], cols, [lin], [c420])[0]
                        e = min((b.uv - uv[i] for b in bs), key=np.linalg.norm)
                        errs[name + "_sphere"].append(e)
                        by_colour[name + "_sphere"][mk.colour].append(e)
    out: dict = {}
    for name, e in errs.items():
        e = np.array(e).reshape(-1, 2)
        out[name] = {"markers": len(e), "missed": missed[name],
                     "rms_px": float(np.sqrt(np.mean(np.sum(e**2, 1)))) if len(e) else float("nan"),
                     "mean_px": e.mean(0).tolist() if len(e) else None,
                     "p99_px": float(np.percentile(np.linalg.norm(e, axis=1), 99)) if len(e) else float("nan"),
                     "mean_px_by_colour": {c: np.mean(v, axis=0).round(4).tolist() for c, v in by_colour[name].items() if v}}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_rig_argument(ap)
    ap.add_argument("--scenario", default="cruise")
    ap.add_argument("--step", type=int, default=7, help="use every step-th frame")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--sphere", action="store_true", help="also the sphere-model centroid (centroid = \"sphere\")")
    ap.add_argument("--bayer", action="store_true",
                    help="also the render through a Bayer RGGB sensor, demosaiced, without and with the 4:2:0 fringes")
    args = ap.parse_args(argv)
    results = []
    for path, _ in rigs_of(args):
        rig = load_rig(path)
        res = {"benchmark": "jpeg_centroids", "rig": rig.name, "scenario": args.scenario, "seed": args.seed,
               "highlights": measure(rig, args.scenario, args.step, args.seed, args.sphere, args.bayer)}
        if rig.specular > 0:
            res["no_highlights"] = measure(dataclasses.replace(rig, specular=0.0), args.scenario, args.step, args.seed,
                                          args.sphere, args.bayer)
        results.append(res)
    print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
