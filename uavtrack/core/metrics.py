"""Accuracy metrics on associated pose pairs (pure numpy).

Errors are estimate minus truth. Attitude errors are reported two ways: per Euler angle
(roll, pitch, yaw differences wrapped to [-180, 180) deg, the metric of the published
trinocular/homography results) and as the angle of ``R_true^T R_est``.
MAPE per axis is ``mean |e| / max(|true|, floor)`` over the samples (floor documented by the caller,
default 0.1 m), in percent.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from uavtrack.frames import rpy_from_R, so3_log

Array = NDArray[np.float64]


def pose_errors(T_est: Array, T_true: Array) -> dict[str, Array]:
    """Per-sample errors for poses (N, 4, 4): ``pos`` (N, 3) [m], ``rpy`` (N, 3) [deg], ``angle`` (N,) [deg]."""
    dp = T_est[:, :3, 3] - T_true[:, :3, 3]
    rpy_e = np.array([rpy_from_R(R) for R in T_est[:, :3, :3]])
    rpy_t = np.array([rpy_from_R(R) for R in T_true[:, :3, :3]])
    drpy = (np.degrees(rpy_e - rpy_t) + 180.0) % 360.0 - 180.0
    ang = np.array([np.degrees(np.linalg.norm(so3_log(Rt.T @ Re))) for Re, Rt in zip(T_est[:, :3, :3], T_true[:, :3, :3])])
    return {"pos": dp, "rpy": drpy, "angle": ang}


def rmse(e: Array, axis: int = 0) -> Array:
    """Root mean square along ``axis`` (NaN for no samples)."""
    e = np.asarray(e, float)
    if e.size == 0:
        return np.full(e.shape[1:] if e.ndim > 1 else (), np.nan)
    return np.sqrt(np.mean(e**2, axis=axis))


def mape(e: Array, true: Array, floor: float = 0.1) -> Array:
    """Mean absolute percentage error per column: 100 * mean(|e| / max(|true|, floor))."""
    if len(e) == 0:
        return np.full(np.asarray(e).shape[1:], np.nan)
    return 100.0 * np.mean(np.abs(e) / np.maximum(np.abs(true), floor), axis=0)


def summary(errs: dict[str, Array]) -> dict[str, float]:
    """Position RMSE (3-D and per axis) [m] and Euler-angle RMSE [deg] of :func:`pose_errors` output."""
    p, r = errs["pos"], errs["rpy"]
    out = {"n": int(len(p))}
    if len(p):
        out["pos_rmse_m"] = float(np.sqrt(np.mean(np.sum(p**2, axis=1))))
        for i, ax in enumerate("xyz"):
            out[f"pos_rmse_{ax}_m"] = float(rmse(p[:, i]))
        out["pos_max_m"] = float(np.max(np.linalg.norm(p, axis=1)))
        for i, ax in enumerate(("roll", "pitch", "yaw")):
            out[f"{ax}_rmse_deg"] = float(rmse(r[:, i]))
    return out
