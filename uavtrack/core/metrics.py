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


# -- trajectory metrics with evo's definitions (Sturm et al., "A benchmark for the evaluation of
# RGB-D SLAM systems", IROS 2012, eq. 1-2; as evo_ape / evo_rpe compute them) -------------------
def stats(e: Array) -> dict[str, float]:
    """evo's statistics of an error array: rmse, mean, median, std (population), min, max, sse."""
    e = np.asarray(e, float)
    if e.size == 0:
        return {k: float("nan") for k in ("rmse", "mean", "median", "std", "min", "max", "sse")}
    return {"rmse": float(np.sqrt(np.mean(e**2))), "mean": float(np.mean(e)), "median": float(np.median(e)),
            "std": float(np.std(e)), "min": float(np.min(e)), "max": float(np.max(e)), "sse": float(np.sum(e**2))}


def ape_translation(T_est: Array, T_ref: Array) -> Array:
    """APE, translation part, no alignment: ``|| trans(T_ref^-1 T_est) ||`` per pose (N,) [m]."""
    d = T_est[:, :3, 3] - T_ref[:, :3, 3]
    return np.linalg.norm(np.einsum("nji,nj->ni", T_ref[:, :3, :3], d), axis=1)


def pairs_by_index(n: int, delta: int) -> list[tuple[int, int]]:
    """Consecutive pairs ``delta`` poses apart (evo ``filter_pairs_by_index``, all_pairs=False)."""
    ids = np.arange(0, n, delta, dtype=int)
    return [(int(i), int(j)) for i, j in zip(ids, ids[1:])]


def pairs_by_path(positions: Array, delta: float) -> list[tuple[int, int]]:
    """Consecutive pairs ``delta`` metres of travelled path apart (evo ``filter_pairs_by_path``)."""
    if len(positions) == 0:
        return []
    ids, path = [0], 0.0
    for i in range(1, len(positions)):
        path += float(np.linalg.norm(positions[i] - positions[i - 1]))
        if path >= delta:
            ids.append(i)
            path = 0.0
    return [(i, j) for i, j in zip(ids, ids[1:])]


def rpe_translation(T_est: Array, T_ref: Array, pairs: list[tuple[int, int]]) -> Array:
    """RPE, translation part: ``|| trans((Q_i^-1 Q_j)^-1 (P_i^-1 P_j)) ||`` per pair [m]."""
    out = np.empty(len(pairs))
    for k, (i, j) in enumerate(pairs):
        Q = np.linalg.inv(T_ref[i]) @ T_ref[j]
        P = np.linalg.inv(T_est[i]) @ T_est[j]
        out[k] = np.linalg.norm((np.linalg.inv(Q) @ P)[:3, 3])
    return out


def nees(T_est: Array, T_ref: Array, cov: Array) -> tuple[Array, Array]:
    """Normalised estimation error squared of the rotation and position parts (3 dof each) per pose,
    with errors as the left perturbations of docs/frames.md (truth = exp(dtheta) estimate)."""
    rot, pos = np.empty(len(T_est)), np.empty(len(T_est))
    for k in range(len(T_est)):
        dth = so3_log(T_ref[k, :3, :3] @ T_est[k, :3, :3].T)
        dp = T_ref[k, :3, 3] - T_est[k, :3, 3]
        try:
            rot[k] = dth @ np.linalg.solve(cov[k, :3, :3], dth)
            pos[k] = dp @ np.linalg.solve(cov[k, 3:, 3:], dp)
        except np.linalg.LinAlgError:
            rot[k] = pos[k] = np.nan
    return rot, pos


def autocorrelation_time(x: Array, c: float = 5.0) -> float:
    """Integrated autocorrelation time tau = 1 + 2 sum_k rho_k of a series (n,), in samples, with
    Sokal's automatic window (the smallest W with W >= c tau(W); Sokal, "Monte Carlo methods in
    statistical mechanics", 1997, sec. 3). The mean of n samples has the variance of n / tau
    independent ones. 1 for white noise; NaN for fewer than 4 samples."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    n = len(x)
    if n < 4:
        return float("nan")
    d = x - x.mean()
    var = float(d @ d)
    if var <= 0:
        return 1.0
    m = 1 << int(np.ceil(np.log2(2 * n)))
    f = np.fft.rfft(d, m)
    rho = np.fft.irfft(f * np.conj(f), m)[:n] / var
    taus = 2.0 * np.cumsum(rho) - 1.0  # tau(W) = 1 + 2 sum_{k=1..W} rho_k
    w = np.arange(n)
    ok = w >= c * taus
    W = int(np.argmax(ok)) if ok.any() else n - 1
    return float(max(taus[W], 1.0))


NEES_BAND = (1.5, 6.0)  # a run's mean NEES (3 dof) outside this band: "covariance not consistent"


def nees_test(values: Array, dof: int = 3, alpha: float = 0.05) -> dict:
    """Consistency of one run's NEES series (n,) with ``dof`` degrees of freedom (Bar-Shalom, Li and
    Kirubarajan, *Estimation with Applications to Tracking and Navigation*, 2001, sec. 5.4.2): the
    mean NEES against the two-sided chi-square bounds of the mean of n_eff independent samples,
    n_eff = n / tau with tau the series' integrated autocorrelation time (errors of successive
    frames are correlated: n samples are worth far fewer). Returns mean, n, tau, n_eff, the
    (1 - alpha) bounds, ``within_bounds`` and ``consistent`` (mean inside :data:`NEES_BAND`)."""
    from scipy.stats import chi2

    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if len(v) < 4:
        return {"n": int(len(v)), "mean": float(np.mean(v)) if len(v) else float("nan"), "consistent": None}
    tau = autocorrelation_time(v)
    n_eff = max(len(v) / tau, 1.0)
    lo, hi = chi2.ppf([alpha / 2, 1 - alpha / 2], dof * n_eff) / n_eff
    mean = float(np.mean(v))
    return {"n": int(len(v)), "mean": mean, "tau": tau, "n_eff": float(n_eff), "bounds": [float(lo), float(hi)],
            "within_bounds": bool(lo <= mean <= hi), "consistent": bool(NEES_BAND[0] <= mean <= NEES_BAND[1])}
