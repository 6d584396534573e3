"""Scoring a recording's rig tracking against its truth (for tests and benchmarks, not the report)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from uavtrack.adapters.opencv import decode_jpeg
from uavtrack.logformat import frame_sets_of, load_rig_from_log, load_truth
from uavtrack.tracking import RigTracker


def track_against_truth(log: str | Path, use_stamps: bool = True, skip: int = 5) -> dict:
    """Run the rig tracker over ``log``'s frame sets (the pipeline's grouping; ``use_stamps=False``
    ignores the images' own stamps, i.e. no motion model between cameras) and score each valid pose
    against the truth interpolated at its set's time, after the first ``skip`` sets: position RMSE
    and max [m], the mean position NEES (3 expected of a consistent covariance), and the share of
    6-DoF poses from two or more cameras [%]."""
    rig = load_rig_from_log(log)
    tr, truth = RigTracker(rig), load_truth(log)
    errs, nees, multi, n = [], [], 0, 0
    for t, imgs, stamps in frame_sets_of(log, rig):
        e = tr.process(t, {c: decode_jpeg(j) for c, j in imgs.items()}, stamps if use_stamps else None)
        n += 1
        if e.valid and n > skip:
            p = np.array([np.interp(t, truth.t_ns, truth.T_world_body[:, k, 3]) for k in range(3)])
            d = e.T_world_body[:3, 3] - p
            errs.append(float(np.linalg.norm(d)))
            nees.append(float(d @ np.linalg.solve(e.cov[3:, 3:], d)))
            multi += e.mode == "6dof" and len(e.diag.get("cameras_used", [])) >= 2
    return {"frame_sets": n, "pos_rmse_m": float(np.sqrt(np.mean(np.square(errs)))) if errs else float("nan"),
            "pos_max_m": max(errs) if errs else float("nan"),
            "nees_pos": float(np.mean(nees)) if nees else float("nan"),
            "multi_view_pct": 100.0 * multi / max(n - skip, 1)}
