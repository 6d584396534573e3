"""Benchmark: the rig's centroid errors against the covariances the tracker fitted them with. JSON out.

Runs the tracker over a recorded scenario and, for every observation of its multi-camera 6-DoF
fits, compares the true centroid error (the observation minus the projection of the true marker
position, normalised image) with the covariance the fit used: the whitened error's RMS per camera
and per quartile of the detector's own sigma (1 expected; a trend over the quartiles says the
errors are not a multiple of the detector's model), the static part (each camera-marker pair's
mean over the run) and the rest, the pose error those errors make through the fit's linearisation
(checked against the tracker's: the two NEES agree) and each camera's share of it, the
variance components (factor, floor) the tracker ended with, and per camera how much of its true
error variance its residuals show (under the redundancy numbers, and against the other cameras'
pose: :func:`seen_variance`).

The run's mean position error (a bias every pose shares, which no residual shows) and the NEES
with it removed; ``--specular 0`` runs the same world without highlights on the spheres.

    python -m benchmarks.rig_noise [--rig rigs/lab_realistic.toml] [--scenario hover] [--duration 20]
                                   [--specular 0]
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from benchmarks.rig_tracking import OUT, ensure_log
from uavtrack.adapters.jpeg import JpegImage
from uavtrack.core.rigidfit import Observation, _residuals_jacobian, _stack
from uavtrack.frames import so3_log, transform_points
from uavtrack.logformat import frame_sets_of, load_rig_from_log, load_truth
from uavtrack.tracking import RigTracker


def collect(log, skip: int = 100) -> tuple[RigTracker, list]:
    """Per accepted multi-camera 6-DoF fit after the first ``skip`` sets: (T_est, cov, T_true,
    [(camera, marker, error (2,), cov (2, 2), detector sigma px)])."""
    rig = load_rig_from_log(log)
    truth = load_truth(log)
    tr = RigTracker(rig)
    seen: dict = {}
    orig = tr._with_common_mode

    def spy(fit, used, learn):  # the views the fit rests on
        seen["used"] = {mi: list(v) for mi, v in used.items()}
        return orig(fit, used, learn)

    tr._with_common_mode = spy  # type: ignore[method-assign]
    rows = []
    for k, (t, imgs, stamps) in enumerate(frame_sets_of(log, rig)):
        seen.clear()
        est = tr.process(t, {n: JpegImage(v) for n, v in imgs.items()}, stamps)
        if k < skip or not est.valid or est.mode != "6dof" or "used" not in seen:
            continue
        T = truth.T_world_body[truth.index_at(t)]
        pw = transform_points(T, tr.X_body)
        obs = []
        for mi, views in seen["used"].items():
            for c in views:
                Tc = tr.T_cam_world[c.cam]
                pc = Tc[:3, :3] @ pw[mi] + Tc[:3, 3]
                obs.append((c.cam, mi, c.xy - pc[:2] / pc[2], c.cov, float(np.sqrt(np.trace(c.blob.cov) / 2))))
        if len({o[0] for o in obs}) >= 2:
            rows.append((est.T_world_body, est.cov, T, sorted(obs, key=lambda o: o[0])))
    return tr, rows


def _linearised(tr: RigTracker, T_true, obs, E) -> np.ndarray:
    """The pose error [dtheta, dp] (6,) that observation errors E (K, 2) make through the fit."""
    ol = []
    for cam in sorted({o[0] for o in obs}):
        os_ = [o for o in obs if o[0] == cam]
        ol.append(Observation(tr.T_cam_world[cam], np.array([o[1] for o in os_]), np.zeros((len(os_), 2)),
                              np.array([o[3] for o in os_])))
    st = _stack(ol)
    _, J = _residuals_jacobian(T_true[:3, :3], T_true[:3, 3], tr.X_body, st)
    w = np.einsum("kab,kb->ka", st[4], E).ravel()
    return -np.linalg.solve(J.T @ J, J.T @ w)


def seen_variance(tr: RigTracker, rows: list) -> dict[int, dict[str, float]]:
    """Per camera, over the fits resting on three cameras: the variance of its true centroid errors
    against its covariances (1: right), what its residuals show of it under the redundancy numbers
    (the variance components' view), and what they show against the pose of the other two cameras
    alone (leave one camera out; linearised at the true pose). An error that every camera's view
    agrees with (a marker's apparent centre moved in 3-D) stays out of both."""
    acc: dict[int, np.ndarray] = defaultdict(lambda: np.zeros(6))
    for _, _, T_true, obs in rows:
        cams = sorted({o[0] for o in obs})
        if len(cams) < 3:
            continue
        ol = []
        for cam in cams:
            os_ = [o for o in obs if o[0] == cam]
            ol.append(Observation(tr.T_cam_world[cam], np.array([o[1] for o in os_]), np.zeros((len(os_), 2)),
                                  np.array([o[3] for o in os_])))
        st = _stack(ol)
        _, J = _residuals_jacobian(T_true[:3, :3], T_true[:3, 3], tr.X_body, st)
        w = np.einsum("kab,kb->ka", st[4], np.array([o[2] for o in obs])).ravel()  # whitened true errors
        row_cam = np.repeat([o[0] for o in obs], 2)
        H = J @ np.linalg.solve(J.T @ J, J.T)
        r = w - H @ w
        for c in cams:
            m = row_cam == c
            Jo = J[~m]
            Po = np.linalg.inv(Jo.T @ Jo)
            r_loo = w[m] - J[m] @ (Po @ Jo.T @ w[~m])
            acc[c] += [w[m] @ w[m], m.sum(), r[m] @ r[m], float(np.trace(np.eye(int(m.sum())) - H[np.ix_(m, m)])),
                       r_loo @ r_loo, m.sum() + float(np.trace(J[m] @ Po @ J[m].T))]
    return {c: {"true": float(a[0] / a[1]), "residuals_redundancy": float(a[2] / a[3]),
                "residuals_leave_one_out": float(a[4] / a[5])} for c, a in sorted(acc.items())}


def _nees(x: np.ndarray, covs: np.ndarray) -> list[float]:
    return [float(np.mean([a[:3] @ np.linalg.solve(c[:3, :3], a[:3]) for a, c in zip(x, covs)])),
            float(np.mean([a[3:] @ np.linalg.solve(c[3:, 3:], a[3:]) for a, c in zip(x, covs)]))]


def with_specular(rig_path: str, specular: float) -> str:
    """A copy of the rig file (under benchmarks/out/) whose [lighting] ``specular`` is ``specular``."""
    text = Path(rig_path).read_text()
    new, n = re.subn(r"(?m)^specular\s*=\s*[0-9.eE+-]+", f"specular = {specular:g}", text)
    if n != 1:
        raise SystemExit(f"{rig_path}: no [lighting] specular line to change")
    out = OUT / f"{Path(rig_path).stem}_specular_{specular:g}.toml"
    OUT.mkdir(exist_ok=True)
    if not out.exists() or out.read_text() != new:
        out.write_text(new)
    return str(out)


def evaluate(rig_path: str, scenario: str, duration: float, seed: int) -> dict:
    log = ensure_log(scenario, duration, seed, rig_path)
    tr, rows = collect(log)
    names = [c.name for c in tr.cams]
    flat = [(cam, mi, *e, *np.linalg.cholesky(np.linalg.inv(C)).T @ e, sd) for _, _, _, obs in rows
            for cam, mi, e, C, sd in obs]
    A = np.array(flat)  # camera, marker, error (2), whitened error (2), detector sigma
    res: dict = {"scenario": scenario, "rig": rig_path, "fits": len(rows), "observations": len(A),
                 "whitened_rms": float(np.sqrt(np.mean(A[:, 4:6] ** 2)))}
    res["per_camera"] = {names[int(c)]: {"whitened_rms": float(np.sqrt(np.mean(A[A[:, 0] == c, 4:6] ** 2)))}
                         for c in np.unique(A[:, 0])}
    q = np.quantile(A[:, 6], [0, 0.25, 0.5, 0.75, 1])
    res["by_detector_sigma"] = [{"sigma_px": [float(lo), float(hi)],
                                 "whitened_rms": float(np.sqrt(np.mean(A[(A[:, 6] >= lo) & (A[:, 6] <= hi), 4:6] ** 2)))}
                                for lo, hi in zip(q[:-1], q[1:])]
    mean_e = defaultdict(list)
    for _, _, _, obs in rows:
        for cam, mi, e, _, _ in obs:
            mean_e[(cam, mi)].append(e)
    mean_e = {k: np.mean(v, axis=0) for k, v in mean_e.items()}
    actual, lin, stat, per_cam = [], [], [], defaultdict(list)
    for T_est, _, T_true, obs in rows:
        E = np.array([o[2] for o in obs])
        Es = np.array([mean_e[(o[0], o[1])] for o in obs])
        actual.append(np.concatenate([so3_log(T_true[:3, :3] @ T_est[:3, :3].T), T_true[:3, 3] - T_est[:3, 3]]))
        lin.append(-_linearised(tr, T_true, obs, E))
        stat.append(-_linearised(tr, T_true, obs, Es))
        for cam in {o[0] for o in obs}:
            per_cam[cam].append(-_linearised(tr, T_true, obs, np.where(np.array([o[0] == cam for o in obs])[:, None], E, 0)))
    covs = np.array([r[1] for r in rows])
    res["nees_rot_pos"] = {"tracker": _nees(np.array(actual), covs), "linearised": _nees(np.array(lin), covs),
                           "static_part": _nees(np.array(stat), covs),
                           "each_camera_alone": {names[c]: _nees(np.array(v), covs) for c, v in sorted(per_cam.items())}}
    # the error the run's poses share: a bias the residuals cannot show (every marker's apparent
    # centre moved the same way in the world moves the body), and the NEES without it
    e_pos = -np.array(actual)[:, 3:]  # estimate - truth [m, world]
    bias = e_pos.mean(axis=0)
    C_pos = covs[:, 3:, 3:]
    res["position_bias"] = {
        "mean_error_world_mm": (1e3 * bias).tolist(),
        "rmse_mm": float(1e3 * np.sqrt(np.mean(np.sum(e_pos ** 2, axis=1)))),
        "rmse_bias_removed_mm": float(1e3 * np.sqrt(np.mean(np.sum((e_pos - bias) ** 2, axis=1)))),
        "nees_pos_bias_removed": float(np.mean(np.einsum("ni,nij,nj->n", e_pos - bias, np.linalg.inv(C_pos),
                                                         e_pos - bias)))}
    res["variance_seen_per_camera"] = {names[c]: v for c, v in seen_variance(tr, rows).items()}
    res["noise_at_end"] = {n: {"factor": float(f), "floor_px": float(np.sqrt(b))}
                           for n, f, b in zip(names, tr.noise.factor, tr.noise.floor_px2)}
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rig", default="rigs/lab_realistic.toml")
    ap.add_argument("--scenario", default="hover")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--specular", type=float, default=None,
                    help="the rig with its [lighting] specular set to this (0: no highlights on the spheres)")
    args = ap.parse_args(argv)
    rig = args.rig if args.specular is None else with_specular(args.rig, args.specular)
    json.dump(evaluate(rig, args.scenario, args.duration, args.seed), sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
