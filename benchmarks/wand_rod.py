"""Benchmark: what the calibration wand's rod does to the calibration (issue: rig calibration).

The same seeded wave is recorded twice on ``rigs/lab.toml``, with the scenario's rod and without it
(``stick_radius = 0``): (a) each end marker's centroid difference between the two renders of the
same frame, along the rod, with and without ``refine_centroid``'s band (the rod's pull on the
centroid, by the marker's image radius); (b) both logs calibrated from the same perturbed start rig:
the calibrated rig's scale against the truth (camera centres, best similarity) and the share of
marker images too small for the band (the report's ``small_markers_pct``). JSON out.

    python -m benchmarks.wand_rod [--seed 1] [--duration 30] [--frames 220]
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from benchmarks.calibration import perturbed, scale_ppm
from benchmarks.rig_tracking import OUT
from uavtrack.adapters.opencv import decode_jpeg
from uavtrack.core.detect import ColourSpec, detect_blobs_coarse_to_fine, refine_centroid, segment_blobs
from uavtrack.logformat import iter_images
from uavtrack.rig import load_rig

ROOT = Path(__file__).resolve().parents[1]
LAB = ROOT / "rigs" / "lab.toml"


def record(rod: bool, seed: int, duration: float) -> Path:
    out = OUT / f"wand_{'rod' if rod else 'norod'}_{duration:g}_{seed}.mcap"
    if out.exists():
        return out
    sc = (ROOT / "sim" / "scenarios" / "wand.toml").read_text()
    if not rod:
        sc = sc.replace("stick_radius = 0.003", "stick_radius = 0.0")
    spec = OUT / f"wand_{'rod' if rod else 'norod'}.toml"
    spec.write_text(sc)
    subprocess.run([sys.executable, "-m", "uavtrack.cli", "sim", "record", "--scenario", str(spec), "--seed", str(seed),
                    "--duration", str(duration), "--rig", str(LAB), "--out", str(out)], check=True, capture_output=True)
    return out


def paired_pull(rod_log: Path, norod_log: Path, frames: int) -> dict:
    """Each end marker's centroid (rod render minus no-rod render) along the rod [px], plain and
    with the band, binned by the marker's image radius."""
    rig = load_rig(LAB)
    cols = [ColourSpec(c, rig.colours[c].rgb[::-1].astype(float), rig.colours[c].hsv_min, rig.colours[c].hsv_max)
            for c in ("red", "green", "blue")]
    rows = []
    for cam in [c.name for c in rig.cameras]:
        pairs = zip(itertools.islice(iter_images(rod_log, {cam}), 0, 3 * frames, 3),
                    itertools.islice(iter_images(norod_log, {cam}), 0, 3 * frames, 3))
        for a, b in pairs:
            ia, ib = decode_jpeg(a.jpeg), decode_jpeg(b.jpeg)
            bl = detect_blobs_coarse_to_fine(ib, cols)
            if sorted(x.colour for x in bl) != sorted(c.name for c in cols):
                continue
            bl = sorted(bl, key=lambda x: [c.name for c in cols].index(x.colour))
            P = np.array([x.uv for x in bl])
            if min(np.linalg.norm(P[1] - P[0]), np.linalg.norm(P[2] - P[1])) < 10:
                continue
            for k in (0, 2):  # the end markers: the rod leaves them toward the others
                d = P[2 - k] - P[k]
                d /= np.linalg.norm(d)
                got = []
                for band in (None, (d, 0.4 * bl[k].radius + 1.0)):
                    uv = []
                    for img in (ia, ib):
                        u, v = P[k]
                        pad = int(np.ceil(bl[k].radius)) + 4
                        sg = segment_blobs(img, [cols[k]], roi=(int(u) - pad, int(v) - pad, int(u) + pad + 2, int(v) + pad + 2))
                        if sg is None or not sg.masks:
                            break
                        j = int(np.argmin([np.hypot(*(np.array(np.nonzero(m)[::-1]).mean(1) + cn + np.array(sg.offset) - P[k]))
                                           for m, cn in zip(sg.masks, sg.corners)]))
                        r = refine_centroid(img, sg.masks[j], sg.corners[j][0] + sg.offset[0], sg.corners[j][1] + sg.offset[1],
                                            cols[k], band=band)
                        if r is None:
                            break
                        uv.append(r.uv)
                    if len(uv) == 2:
                        got.append(float((uv[0] - uv[1]) @ d))
                if len(got) == 2:
                    rows.append((bl[k].radius, *got))
    R = np.array(rows)
    out = {}
    for lo, hi in ((0.0, 3.0), (3.0, 99.0)):
        s = (R[:, 0] >= lo) & (R[:, 0] < hi)
        if s.any():
            out[f"radius_{lo:g}-{hi:g}px"] = {"n": int(s.sum()),
                                              "plain_px": float(R[s, 1].mean()), "band_px": float(R[s, 2].mean()),
                                              "se_px": float(R[s, 1:].std(0).max() / np.sqrt(s.sum()))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--frames", type=int, default=220, help="frames per camera for the paired centroids")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "wand_rod.json"))
    args = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    logs = {rod: record(rod, args.seed, args.duration) for rod in (True, False)}
    start = perturbed(LAB, 5.0, 0.5, args.seed, OUT / f"start_wand_rod_{args.seed}.toml")
    res: dict = {"seed": args.seed, "duration_s": args.duration, "calibration": {}}
    for rod, log in logs.items():
        cal = OUT / f"calibrated_wand_{'rod' if rod else 'norod'}_{args.seed}.toml"
        subprocess.run([sys.executable, "-m", "uavtrack.cli", "calibrate", str(log), "--rig", str(start), "--out",
                        str(cal), "--json", str(cal.with_suffix(".json"))], check=True, capture_output=True)
        rep = json.loads(cal.with_suffix(".json").read_text())
        res["calibration"]["rod" if rod else "no_rod"] = {
            "scale_ppm": scale_ppm(cal, LAB),
            "small_markers_pct": {n: c["small_markers_pct"] for n, c in rep["cameras"].items()}}
    res["end_marker_pull_toward_rod"] = paired_pull(logs[True], logs[False], args.frames)
    Path(args.out).write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
