"""Extrinsic refinement while tracking (uavtrack/core/extrinsics.py, replay --refine-extrinsics):
the Jacobians against finite differences, the recursive bundle adjustment against a rig whose
truth is known (synthetic, exact projections), and the replay on a recording with a perturbed rig."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from uavtrack.core.extrinsics import ExtrinsicRefiner, FrameObservation, _projection_jacobian, apply_correction
from uavtrack.core.rigidfit import Observation, refine_pose
from uavtrack.core.wand import align_poses
from uavtrack.frames import invert_T, make_T, so3_exp, so3_log
from uavtrack.rig import load_rig


def _rel_errors(T_est: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    """Per camera (mm, deg) after the best rigid alignment of the set (gauge-free)."""
    G = align_poses(T_est, T_true)
    return np.array([(np.linalg.norm((G @ a)[:3, 3] - b[:3, 3]) * 1e3,
                      np.degrees(np.linalg.norm(so3_log((G @ a)[:3, :3].T @ b[:3, :3])))) for a, b in zip(T_est, T_true)])


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000))
def test_the_projection_jacobian_is_the_derivative(seed: int) -> None:
    rng = np.random.default_rng(seed)
    T_cw = make_T(so3_exp(rng.normal(0, 0.3, 3)), np.array([0.1, -0.2, 4.0]) + rng.normal(0, 0.2, 3))
    X = rng.normal(0, 0.5, (4, 3))
    xy, J = _projection_jacobian(T_cw, X)
    h = 1e-7
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        Xp = X @ so3_exp(e[:3]).T + e[3:]
        xy_p, _ = _projection_jacobian(T_cw, Xp)
        assert np.allclose((xy_p - xy) / h, J[:, :, k], atol=1e-5 * (1 + np.abs(J[:, :, k]).max()))


def test_the_refinement_recovers_a_perturbed_rig_from_the_tracked_body() -> None:
    """Three cameras of rigs/lab.toml off by ~2 mm and ~0.1 deg (the part a tracked body can see:
    no common motion, no scale change), 0.1 px noise, body poses tracked with the wrong rig: after
    300 frames every camera is within 0.25 mm and 0.01 deg of the truth (gauge-free), from
    0.5-2.5 mm and 0.03-0.1 deg."""
    rng = np.random.default_rng(3)
    rig = load_rig()
    X_body = rig.vehicle.marker_positions_body
    T_true = np.array([invert_T(c.T_cam_parent) for c in rig.cameras])  # T_world_cam
    C = len(T_true)
    eta = np.concatenate([rng.normal(0, np.radians(0.06), (C, 3)), rng.normal(0, 0.0012, (C, 3))], axis=1)
    ref = ExtrinsicRefiner(T_true)
    # the truth's perturbation without its gauge part (common motion, scale): what can be recovered
    P = np.eye(6 * C) - np.linalg.pinv(ref._GtG) @ ref._GtG
    eta = (P @ eta.ravel()).reshape(C, 6)
    T_start = np.array([apply_correction(T, -e) for T, e in zip(T_true, eta)])
    before = _rel_errors(T_start, T_true)
    ref = ExtrinsicRefiner(T_start)
    sigma = 0.1 / 800
    cur = T_start.copy()
    for k in range(300):
        R = so3_exp(rng.normal(0, 0.3, 3))
        p = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.5, 1.8)])
        X_w = X_body @ R.T + p
        obs, robs = [], []
        for c in range(C):
            T_cw = invert_T(T_true[c])
            pc = X_w @ T_cw[:3, :3].T + T_cw[:3, 3]
            xy = pc[:, :2] / pc[:, 2:] + rng.normal(0, sigma, (len(X_w), 2))
            cov = np.tile(np.eye(2) * sigma**2, (len(X_w), 1, 1))
            idx = np.arange(len(X_w))
            obs.append(FrameObservation(c, idx, xy, cov))
            robs.append(Observation(invert_T(cur[c]), idx, xy, cov))
        T_est, _, _ = refine_pose(make_T(R, p), X_body, robs)
        x_used = ref.x.copy()
        assert ref.add_frame(T_est, X_body, obs, x_used)
        if k % 30 == 29:
            cur = np.array([apply_correction(T, e) for T, e in zip(T_start, ref.solve())])
    after = _rel_errors(cur, T_true)
    assert before[:, 0].max() > 0.5 and before[:, 1].max() > 0.03, before
    assert after[:, 0].max() < 0.25 and after[:, 1].max() < 0.01, after
    assert np.all(ref.sigma[:, 3:] < 0.5e-3)


def test_replay_refines_the_extrinsics_and_writes_the_rig(record_log, tmp_path: Path) -> None:
    """12 s of cruise replayed with a rig off by 2 mm and 0.1 deg per camera: the cameras'
    rotations come within half their error (0.10-0.11 deg -> 0.035-0.042) (a correction is used once it is known to half
    its size, ~8 s here), the refined rig is written beside the output, its corrections are in the
    rig's states and the report plots them."""
    from sim.rigvariants import with_extrinsic_error
    from uavtrack.replay import ReplayOptions, refined_rig_path, replay
    from uavtrack.report import load_run, plots

    start = tmp_path / "start.toml"
    start.write_text(with_extrinsic_error(Path("rigs/lab.toml"), 2.0, 0.1, 1))
    out = tmp_path / "refined.mcap"
    res = replay(record_log("cruise", 12.0), out, ReplayOptions(progress=False, rig=str(start), refine_extrinsics=True))
    assert res.refined_rig == refined_rig_path(out) and res.refined_rig.exists()
    assert "extrinsics refined over" in res.extrinsics_line()
    truth = load_rig()
    T_true = np.array([c.T_parent_cam for c in truth.cameras])
    got = load_rig(res.refined_rig)
    T_start = np.array([load_rig(start).camera(c.name).T_parent_cam for c in truth.cameras])
    T_got = np.array([got.camera(c.name).T_parent_cam for c in truth.cameras])
    before, after = _rel_errors(T_start, T_true), _rel_errors(T_got, T_true)
    assert after[:, 1].max() < before[:, 1].max() / 2, (before, after)
    assert tomllib.loads(res.refined_rig.read_text())["vehicle"] == tomllib.loads(start.read_text())["vehicle"]
    run = load_run(out)
    assert len(run.extrinsics) >= 2
    assert "extrinsics" in plots(run)
