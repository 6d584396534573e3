"""The lens fit of the wand calibration (core/lensfit.py): exact recovery on synthetic data,
agreement with OpenCV's calibrateCamera on noisy data, the shift carried through the lens, and the
projection-error measure."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from uavtrack.core.camera import CameraModel
from uavtrack.core.lensfit import distorted_shift, fit_camera, projection_error_px
from uavtrack.frames import make_T
from uavtrack.rig import DEFAULT_RIG, load_rig


def _scene(rng: np.random.Generator, model: CameraModel, n: int = 1500) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points 2-6 m in front of a camera over its whole image (a wand's cover), in a cal frame the
    camera is turned and moved in; their distorted pixels."""
    T = make_T(Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix(), [0.2, -0.1, 0.5])
    uv = np.column_stack([rng.uniform(0, model.width, n), rng.uniform(0, model.height, n)])
    xy = model.pixels_to_normalized(uv)
    z = rng.uniform(2.0, 6.0, n)
    pc = np.column_stack([xy * z[:, None], z])
    Ti = np.linalg.inv(T)
    return T, pc @ Ti[:3, :3].T + Ti[:3, 3], model.project(pc)


def _perturbed(m: CameraModel, rng: np.random.Generator) -> CameraModel:
    d = m.dist * (1 + rng.choice([-1, 1], len(m.dist)) * 0.2) + rng.normal(0, 2e-4, len(m.dist))
    K = m.K.copy()
    K[0, 0] *= 1.005
    K[1, 1] *= 0.996
    K[:2, 2] += [3.0, -2.0]
    return CameraModel(m.width, m.height, K, d, m.distortion_model)


MODELS = {
    "plumb_bob": lambda m: m,
    "rational_polynomial": lambda m: CameraModel(m.width, m.height, m.K, np.r_[m.dist, 0.02, -0.01, 0.005],
                                                 "rational_polynomial"),
    "equidistant": lambda m: CameraModel(m.width, m.height, m.K, np.array([0.05, -0.02, 0.01, -0.003]), "equidistant"),
}


@pytest.mark.parametrize("name", list(MODELS))
def test_fit_recovers_a_lens_exactly(name):
    """Noise-free pixels of known points: from a start 20 % off in every coefficient, 0.4-0.5 % in
    focal length and 2-3 px in the principal point, and a pose off by 0.2 deg and 5 mm, the lens
    projects every pixel of the image where the truth does (within 0.003 px) and the pose is the
    truth's (the weak priors on the coefficients, at the start's values, leave 1e-4 to 2e-3 px in the corners)."""
    rng = np.random.default_rng(3)
    truth = MODELS[name](load_rig(DEFAULT_RIG).cameras[0].model)
    T, P, uv = _scene(rng, truth)
    T0 = make_T(Rotation.from_rotvec(np.radians(0.2) * np.array([0.6, 0.8, 0.0])).as_matrix(), [0.005, 0, 0]) @ T
    fit = fit_camera(_perturbed(truth, rng), T0, P, uv, sigma_px=0.25)
    assert fit.rms_px < 1e-4
    assert np.max(projection_error_px(truth, np.eye(4), fit.model, np.eye(4))) < 3e-3
    np.testing.assert_allclose(fit.T_cam_cal, T, atol=1e-6)


def test_fit_agrees_with_opencv_calibrate_camera_on_noisy_pixels():
    """0.2 px of pixel noise: our fit and cv2.calibrateCamera (from the same start, the intrinsic
    guess and its five coefficients free, one view of non-planar points) find the same lens: their
    images agree within 0.02 px over the whole image, each within 0.15 px of the truth (its corners; the data 0.2 px noisy)."""
    rng = np.random.default_rng(7)
    truth = load_rig(DEFAULT_RIG).cameras[1].model
    T, P, uv = _scene(rng, truth, 2000)
    uv_n = uv + rng.normal(0, 0.2, uv.shape)
    start = _perturbed(truth, rng)
    ours = fit_camera(start, T, P, uv_n, sigma_px=0.2, huber_k=1e3).model  # a plain least squares, as OpenCV's
    flags = cv2.CALIB_USE_INTRINSIC_GUESS
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    _, K, D, rv, tv = cv2.calibrateCamera([P.astype(np.float32)], [uv_n.astype(np.float32)],
                                          (truth.width, truth.height), start.K.copy(), start.dist.copy().reshape(1, 5),
                                          flags=flags, criteria=crit)
    cvm = CameraModel(truth.width, truth.height, K, D.ravel()[:5], "plumb_bob")
    T_cv = make_T(cv2.Rodrigues(rv[0])[0], tv[0].ravel())
    # the same camera's rays: the pose and lens together (a principal point trades with a rotation)
    fit = fit_camera(start, T, P, uv_n, sigma_px=0.2, huber_k=1e3)
    err = np.linalg.norm(cvm.project(P @ T_cv[:3, :3].T + T_cv[:3, 3])
                         - fit.model.project(P @ fit.T_cam_cal[:3, :3].T + fit.T_cam_cal[:3, 3]), axis=1)
    assert np.max(err) < 0.02, np.max(err)
    assert np.max(projection_error_px(truth, T, ours, fit.T_cam_cal)) < 0.15


@settings(max_examples=40, deadline=None)
@given(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(0.0, 1.0), st.floats(0.0, 1.0))
def test_distorted_shift_is_the_lens_jacobian(dx, dy, fu, fv):
    """A shift of an ideal pixel carried to distorted pixels equals distorting the shifted point
    (first order: within 1e-4 px for shifts under 0.5 px)."""
    m = load_rig(DEFAULT_RIG).cameras[2].model
    uv = np.array([[fu * (m.width - 1), fv * (m.height - 1)]])
    ideal = m.undistort_pixels(uv)
    moved = ideal + [dx, dy]
    xy = (moved - m.K[:2, 2]) / [m.fx, m.fy]
    want = m.normalized_to_pixels(xy) - uv
    np.testing.assert_allclose(distorted_shift(m, uv, np.array([[dx, dy]])), want, atol=1e-4)


def test_projection_error_is_zero_for_the_same_camera_and_sees_a_rotation():
    m = load_rig(DEFAULT_RIG).cameras[0].model
    T = make_T(np.eye(3), [0.1, 0.2, 0.3])
    assert np.max(projection_error_px(m, T, m, T)) < 1e-9
    T2 = make_T(Rotation.from_rotvec([0, np.radians(0.01), 0]).as_matrix(), [0, 0, 0]) @ T
    e = projection_error_px(m, T, m, T2)
    assert 0.05 < np.median(e) < 0.15  # 0.01 deg at f ~ 460-500 px: ~0.08 px


def _synthetic_wand(rig, seconds: float, rng: np.random.Generator, noise_px: float):  # noqa: ANN001
    """Wand observations without rendering: a 0 / 200 / 500 mm wand swept through the volume (a
    Lissajous path, its direction turning through every orientation) at 30 Hz, each marker's
    centre projected by the true cameras (with their lenses) plus ``noise_px`` of pixel noise."""
    from uavtrack.calibrate import Observations

    offsets = np.array([0.0, 0.2, 0.5])
    t = np.arange(0.0, seconds, 1 / 30)
    centre = np.column_stack([2.2 * np.sin(0.37 * t), 2.0 * np.sin(0.53 * t + 1.0), 1.2 + 0.9 * np.sin(0.29 * t)])
    d = np.column_stack([np.cos(0.9 * t) * np.cos(0.41 * t), np.sin(0.9 * t) * np.cos(0.41 * t), np.sin(0.41 * t)])
    P = centre[:, None, :] + (offsets - 0.25)[None, :, None] * d[:, None, :]  # (F, M, 3) world
    C, F, M = len(rig.cameras), len(t), len(offsets)
    uv = np.full((C, F, M, 2), np.nan)
    for c, cam in enumerate(rig.cameras):
        Tc = np.linalg.inv(cam.T_parent_cam)
        p = cam.model.project(P.reshape(-1, 3) @ Tc[:3, :3].T + Tc[:3, 3]).reshape(F, M, 2)
        inside = np.all(cam.model.in_image(p.reshape(-1, 2), 2.0).reshape(F, M), axis=1)
        uv[c, inside] = p[inside] + rng.normal(0, noise_px, p[inside].shape)
    t_ns = (t * 1e9).astype(np.int64)
    return Observations(t_ns, uv, np.full(C, F), np.tile(t_ns, (C, 1)), np.full((C, F, M), 4.0)), offsets


def test_calibrate_refines_a_poorly_known_lens_on_exact_observations():
    """The whole solve (uavtrack.calibrate.calibrate) on 40 s of synthetic wand observations with
    0.05 px of noise (unbiased centroids, no rendering): from lenses 10 % off in every distortion
    coefficient and 0.5 % in focal length, and poses off by 5 mm / 0.5 deg, ``intrinsics`` with
    the distortion refined projects what the true cameras see (over their whole images, 2-6 m) at
    least 5x closer than the start and 3x closer than freeing K alone, within 0.2 px (median;
    measured 0.05-0.08 against 0.54-0.74 and the start's 3.9-4.5). The wave covers 62-77 % of each
    image (8 x 6 cells); at 27-33 % (a path half the size) the same solve gave 0.16-0.32 px: the
    lens beyond the wand's cover is extrapolated."""
    import tomllib

    from sim.rigvariants import with_extrinsic_error
    from uavtrack.calibrate import Wand, calibrate
    from uavtrack.core.wand import align_poses
    from uavtrack.rig import rig_from_text

    truth = load_rig(DEFAULT_RIG)
    rng = np.random.default_rng(5)
    obs, offsets = _synthetic_wand(truth, 40.0, rng, 0.05)
    text = with_extrinsic_error(DEFAULT_RIG, 5.0, 0.5, 11, focal_pct=0.5, dist_pct=10.0)
    start = rig_from_text(text)
    wand = Wand(("a", "b", "c"), ("red", "green", "blue"), offsets, 1e-4)  # point markers: no sphere correction
    Tt = np.array([c.T_parent_cam for c in truth.cameras])

    def errors(rig) -> np.ndarray:  # noqa: ANN001
        Tg = np.array([rig.camera(c.name).T_parent_cam for c in truth.cameras])
        G = align_poses(Tg, Tt)
        return np.array([np.median(projection_error_px(c.model, np.linalg.inv(c.T_parent_cam), rig.camera(c.name).model,
                                                       np.linalg.inv(G @ rig.camera(c.name).T_parent_cam)))
                         for c in truth.cameras])

    table = tomllib.loads(text)
    lens = calibrate(obs, start, wand, intrinsics=True, start_table=table)
    k_only = calibrate(obs, start, wand, intrinsics=True, distortion=False, start_table=table)
    e_start, e_lens, e_k = errors(start), errors(lens.rig), errors(k_only.rig)
    assert np.all(e_lens < 0.2) and np.all(e_lens * 5 < e_start) and np.all(e_lens * 3 < e_k), (e_lens, e_start, e_k)
    assert all(v["refined"] and v["moved_px_max"] > 0.5 for v in lens.report["lens"].values())


@pytest.mark.parametrize("name", list(MODELS))
def test_fit_lenses_recovers_every_lens_model_with_the_points_eliminated(name):
    """Three cameras of every lens model see the same noise-free points: from lenses 20 % off in
    every coefficient (0.4-0.5 % in focal length, 2-3 px in the principal point) and the cameras
    off by 0.2 deg, fit_lenses (the anchor held, the scale by one baseline) finds cameras that
    project every point of their images where the true ones do, within 0.03 px (what the
    coefficients' weak priors at the start's values leave), once K's priors
    are let go: with the default 5 px prior on the principal points at the start's (here 2-3 px
    off) it stays 0.4-1.1 px off, so weakly do the points tell a principal point from a turn of
    the camera."""
    from uavtrack.core.lensfit import fit_lenses

    rng = np.random.default_rng(11)
    rig = load_rig(DEFAULT_RIG)
    models = [MODELS[name](c.model) for c in rig.cameras[:3]]
    T = np.array([c.T_parent_cam for c in rig.cameras[:3]])
    P = np.column_stack([rng.uniform(-2.5, 2.5, 1500), rng.uniform(-2.5, 2.5, 1500), rng.uniform(0.1, 2.6, 1500)])
    uv = np.full((3, len(P), 2), np.nan)
    for c in range(3):
        Tc = np.linalg.inv(T[c])
        u = models[c].project(P @ Tc[:3, :3].T + Tc[:3, 3])
        ok = models[c].in_image(u)
        uv[c, ok] = u[ok]
    T0 = T.copy()
    for c in (1, 2):
        T0[c] = T[c] @ make_T(Rotation.from_rotvec(np.radians(0.2) * np.array([0.0, 0.6, 0.8])).as_matrix(), [0, 0, 0])
    fit = fit_lenses([_perturbed(m, rng) for m in models], T0, uv, [0, 1, 2], 0, sigma_px=0.1, focal_sigma=10.0,
                     centre_sigma_px=1e4)
    for c in range(3):
        e = projection_error_px(models[c], np.linalg.inv(T[c]), fit.models[c], np.linalg.inv(fit.T_cal_cam[c]))
        assert np.max(e) < 0.03, (name, c, np.max(e))
