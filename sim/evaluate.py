"""Scoring a recording's rig tracking against its truth (for tests and benchmarks, not the report)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from uavtrack.adapters.jpeg import decoded_jpeg
from uavtrack.logformat import frame_sets_of, load_rig_from_log, load_truth
from uavtrack.tracking import RigTracker


def track_against_truth(log: str | Path, use_stamps: bool = True, skip: int = 5,
                        apply_stamp_errors: bool | None = None) -> dict:
    """Run the rig tracker over ``log``'s frame sets (the pipeline's grouping; ``use_stamps=False``
    ignores the images' own stamps and rolling-shutter rows, i.e. no motion model between the
    observations) and score each valid pose
    against the truth interpolated at its set's time, after the first ``skip`` sets: position RMSE
    and max [m], the mean position NEES (3 expected of a consistent covariance), and the share of
    6-DoF poses from two or more cameras [%]. With the simulator's unknown stamp errors in the rig
    (``stamp_error_s``): the tracker's estimate of them against the truth (both zero mean over the
    cameras) after 10 s and at the end [ms], and the RMSE also against the truth at each set's true
    time (the cameras' mean stamp error taken off: the part only an IMU could tell)."""
    rig = load_rig_from_log(log)
    tr = RigTracker(rig, motion_compensation=use_stamps, apply_stamp_errors=apply_stamp_errors)
    truth = load_truth(log)
    e_true = np.array([c.stamp_error_s for c in rig.cameras])
    common_ns = float(e_true.mean()) * 1e9
    errs, errs_true, nees, multi, n = [], [], [], 0, 0
    at_10s = None
    for t, imgs, stamps in frame_sets_of(log, rig):
        e = tr.process(t, {c: decoded_jpeg(j) for c, j in imgs.items()}, stamps if use_stamps else None)
        if at_10s is None and t >= 10e9:
            at_10s = tr.stamp_errors.e.copy()
        n += 1
        if e.valid and n > skip:
            d = e.T_world_body[:3, 3] - truth.position_at(t)
            errs.append(float(np.linalg.norm(d)))
            errs_true.append(float(np.linalg.norm(e.T_world_body[:3, 3] - truth.position_at(t - common_ns))))
            nees.append(float(d @ np.linalg.solve(e.cov[3:, 3:], d)))
            multi += e.mode == "6dof" and len(e.diag.get("cameras_used", [])) >= 2
    names = [c.name for c in rig.cameras]
    rel = (e_true - e_true.mean()) * 1e3

    def err_ms(est: np.ndarray | None) -> dict:
        return {} if est is None else {c: float(x * 1e3 - r) for c, x, r in zip(names, est, rel)}

    return {"frame_sets": n, "pos_rmse_m": float(np.sqrt(np.mean(np.square(errs)))) if errs else float("nan"),
            "pos_rmse_true_time_m": float(np.sqrt(np.mean(np.square(errs_true)))) if errs_true else float("nan"),
            "stamp_errors_true_ms": dict(zip(names, rel.tolist())),
            "stamp_errors_ms": {c: float(x * 1e3) for c, x in zip(names, tr.stamp_errors.e)},
            "stamp_errors_sigma_ms": {c: float(x * 1e3) for c, x in zip(names, tr.stamp_errors.sigma)},
            "stamp_error_misfit_10s_ms": err_ms(at_10s), "stamp_error_misfit_end_ms": err_ms(tr.stamp_errors.e),
            "pos_max_m": max(errs) if errs else float("nan"),
            "nees_pos": float(np.mean(nees)) if nees else float("nan"),
            "multi_view_pct": 100.0 * multi / max(n - skip, 1)}
