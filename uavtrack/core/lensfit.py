"""The cameras' intrinsics and lens distortion from wand observations: the lenses with the poses.

The wand calibration (:mod:`uavtrack.calibrate`) solves the cameras' poses and the wand's points
on ideal (undistorted) pixels in gtsam, whose calibrations cover only part of our lens models
(``Cal3DS2`` has no k3, none has OpenCV's rational model). With ``--intrinsics`` every active
camera's K and all distortion coefficients of its model are fitted with the poses to the
*distorted* observations, the points eliminated by triangulation (:func:`fit_lenses`; variable
projection, Golub and Pereyra 1973), before the bundle adjustment's iterations; its points and
the wand's lengths then follow on the new ideal pixels. Solving a lens alone against fixed points
and alternating with the bundle adjustment (block coordinate descent, the refinement stage of
Zhang, "A flexible new technique for camera calibration", PAMI 2000, sec. 3.3) crawled: it still
moved the lenses by 0.7-0.9 px a round after eight rounds on a 60 s wand. :func:`fit_camera` is
that single-camera resection with the lens free, against known points (checked against OpenCV's
``calibrateCamera`` in the tests).

Pure numpy / scipy: arrays in, arrays out. Frames: ``T_cam_cal`` (4, 4) maps points of the
calibration frame ``cal`` into the camera frame (OpenCV's: z forward, x right, y down);
``T_cal_cam`` its inverse.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from uavtrack.core.camera import CameraModel

Array = NDArray[np.float64]

# weak priors on the coefficients (sigma, the start's value as mean): they only hold directions the
# observations do not reach (high orders beyond the field the wand covered); a pixel's worth of
# distortion at the image corner is ~0.005 in k1 for these lenses
DIST_PRIOR_SIGMA: dict[str, Array] = {
    "plumb_bob": np.array([0.1, 0.1, 0.01, 0.01, 0.1]),  # k1 k2 p1 p2 k3
    "rational_polynomial": np.array([0.1, 0.1, 0.01, 0.01, 0.1, 0.1, 0.1, 0.1]),
    "equidistant": np.array([0.1, 0.1, 0.1, 0.1]),
}


@dataclass(frozen=True)
class LensFit:
    model: CameraModel  # the fitted intrinsics and distortion
    T_cam_cal: Array  # (4, 4) the fitted pose
    rms_px: float  # reprojection RMS of the inliers' distorted pixels
    observations: int


def _with(model: CameraModel, k4: Array, dist: Array) -> CameraModel:
    fx, fy, cx, cy = k4
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return CameraModel(model.width, model.height, K, np.asarray(dist, float), model.distortion_model)


def fit_camera(model: CameraModel, T_cam_cal: Array, points_cal: Array, uv: Array, sigma_px: float = 0.25,
               free_distortion: bool = True, dist_sigma: Array | None = None, huber_k: float = 1.345) -> LensFit:
    """Fit one camera's pose, K (fx, fy, cx, cy) and (``free_distortion``) all distortion
    coefficients of its model to distorted pixels ``uv`` (N, 2) of known points ``points_cal``
    (N, 3) [m, cal frame], starting from ``model`` and ``T_cam_cal``. Huber loss at ``huber_k``
    sigma (``sigma_px``); the coefficients have weak priors at the start's values
    (:data:`DIST_PRIOR_SIGMA`, or ``dist_sigma`` (n,)). The pose's perturbation is a left
    rotation vector and a translation of ``T_cam_cal``."""
    P = np.asarray(points_cal, float).reshape(-1, 3)
    uv = np.asarray(uv, float).reshape(-1, 2)
    ok = np.all(np.isfinite(P), axis=1) & np.all(np.isfinite(uv), axis=1)
    P, uv = P[ok], uv[ok]
    if len(P) < 10:
        raise ValueError(f"{len(P)} observations: too few to fit a camera")
    R0, t0 = np.asarray(T_cam_cal[:3, :3], float), np.asarray(T_cam_cal[:3, 3], float)
    k0 = np.array([model.fx, model.fy, model.cx, model.cy])
    d0 = np.asarray(model.dist, float)
    nd = len(d0) if free_distortion else 0
    sig_d = (np.asarray(dist_sigma, float) if dist_sigma is not None else DIST_PRIOR_SIGMA[model.distortion_model])
    scale_k = np.array([k0[0], k0[1], 1.0, 1.0])  # fx, fy relative; cx, cy in pixels

    def unpack(x: Array) -> tuple[Array, Array, Array, Array]:
        R = Rotation.from_rotvec(x[:3]).as_matrix() @ R0
        t = t0 + x[3:6]
        k = k0 + x[6:10] * scale_k
        d = d0.copy()
        if nd:
            d = d0 + x[10:10 + nd]
        return R, t, k, d

    def fun(x: Array) -> Array:
        R, t, k, d = unpack(x)
        pc = P @ R.T + t
        m = _with(model, k, d)
        r = ((m.project(pc) - uv) / sigma_px).ravel()
        r = np.nan_to_num(r, nan=1e3)
        if nd:
            r = np.concatenate([r, (d - d0) / sig_d])
        return r

    x0 = np.zeros(10 + nd)
    # the rotation's perturbation in radians, the translation in metres, the focal lengths as a fraction
    x_scale = np.r_[np.full(3, 1e-3), np.full(3, 1e-3), np.full(2, 1e-3), np.full(2, 0.5), sig_d[:nd] * 0.01]
    sol = least_squares(fun, x0, method="trf", loss="huber", f_scale=huber_k, x_scale=x_scale, max_nfev=60,
                        xtol=1e-12, ftol=1e-12, gtol=1e-12)
    R, t, k, d = unpack(sol.x)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    m = _with(model, k, d)
    e = np.linalg.norm(m.project(P @ R.T + t) - uv, axis=1)
    inl = e < 3 * huber_k * sigma_px
    return LensFit(m, T, float(np.sqrt(np.mean(e[inl] ** 2))) if np.any(inl) else float("nan"), int(len(P)))


def distorted_shift(model: CameraModel, uv_distorted: Array, shift_ideal: Array) -> Array:
    """A small shift ``shift_ideal`` (N, 2) of ideal pixels (same K) at the observations
    ``uv_distorted`` (N, 2), carried to distorted pixels through the lens's Jacobian: the
    corrections the calibration applies on ideal pixels (a sphere's centre, the timing, the
    centroid biases), as the lens fit needs them on its distorted pixels."""
    f = np.array([model.fx, model.fy])
    xy = model.pixels_to_normalized(uv_distorted)
    J = model._distort_jacobian(xy)  # d(distorted normalised)/d(normalised), (N, 2, 2)
    return np.einsum("nab,nb->na", J, np.asarray(shift_ideal, float) / f) * f


def projection_error_px(model_a: CameraModel, T_cam_world_a: Array, model_b: CameraModel, T_cam_world_b: Array,
                        depths: tuple[float, ...] = (2.0, 4.0, 6.0), grid: tuple[int, int] = (16, 12)) -> Array:
    """How far camera b projects the points camera a sees over its image, (n,) [px]: points on
    camera a's rays through a ``grid`` of its pixels (its whole image) at ``depths`` [m] along its
    axis, projected by both. The measure of a calibration that intrinsics and pose can trade in
    (a principal point against a rotation)."""
    gx, gy = grid
    u, v = np.meshgrid(np.linspace(0.5, model_a.width - 0.5, gx), np.linspace(0.5, model_a.height - 0.5, gy))
    uv = np.column_stack([u.ravel(), v.ravel()])
    xy = model_a.pixels_to_normalized(uv)
    out = []
    Ta_inv = np.linalg.inv(T_cam_world_a)
    for z in depths:
        pa = np.column_stack([xy * z, np.full(len(xy), z)])
        pw = pa @ Ta_inv[:3, :3].T + Ta_inv[:3, 3]
        pb = pw @ np.asarray(T_cam_world_b)[:3, :3].T + np.asarray(T_cam_world_b)[:3, 3]
        out.append(np.linalg.norm(model_b.project(pb) - model_a.project(pa), axis=1))
    return np.concatenate(out)


def _triangulate_linear(T_cam_cal: Array, xy: Array, present: NDArray[np.bool_]) -> Array:
    """Points (N, 3) from normalised undistorted views ``xy`` (N, V, 2) of cameras ``T_cam_cal``
    (V, 4, 4) where ``present`` (N, V): the linear (DLT) step of
    :func:`uavtrack.core.triangulate.triangulate_many` with equal weights, its normal equations
    summed directly (the lens fit calls it ~50 times per iteration)."""
    R, t = T_cam_cal[:, :3, :3], T_cam_cal[:, :3, 3]
    w = present.astype(float)[..., None]  # (N, V, 1)
    x, y = xy[..., 0:1], xy[..., 1:2]
    A1 = x * R[None, :, 2] - R[None, :, 0]  # (N, V, 3)
    A2 = y * R[None, :, 2] - R[None, :, 1]
    b1 = t[None, :, 0:1] - x * t[None, :, 2:3]  # (N, V, 1)
    b2 = t[None, :, 1:2] - y * t[None, :, 2:3]
    A1w, A2w = A1 * w, A2 * w
    AtA = (A1w[..., :, None] * A1[..., None, :] + A2w[..., :, None] * A2[..., None, :]).sum(1)
    Atb = (A1w * b1 + A2w * b2).sum(1)
    return _solve3(AtA, Atb)


def _solve3(A: Array, b: Array) -> Array:
    """Solve the (N, 3, 3) systems A x = b (N, 3) by the adjugate (numpy's batched solve costs
    ~1 ms for a few thousand)."""
    c0 = np.cross(A[:, 1], A[:, 2])
    c1 = np.cross(A[:, 2], A[:, 0])
    c2 = np.cross(A[:, 0], A[:, 1])
    det = np.sum(A[:, 0] * c0, axis=1)
    adj_b = c0 * b[:, 0:1] + c1 * b[:, 1:2] + c2 * b[:, 2:3]  # A symmetric: adj(A) b = sum_i c_i b_i
    return adj_b / det[:, None]


@dataclass(frozen=True)
class LensesFit:
    models: list[CameraModel]  # (C,) the fitted lenses (the inactive cameras' as given)
    T_cal_cam: Array  # (C, 4, 4) the fitted poses (the anchor's held)
    rms_px: float  # reprojection RMS of the inliers [px]
    evaluations: int


def fit_lenses(models: list[CameraModel], T_cal_cam: Array, uv: Array, active: list[int], anchor: int,
               sigma_px: float = 0.25, dist_sigma: dict[str, Array] | None = None, huber_k: float = 1.345,
               focal_sigma: float = 0.05, centre_sigma_px: float = 5.0, max_points: int = 1500,
               max_nfev: int = 100) -> LensesFit:
    """Every active camera's lens (K and all distortion coefficients) and pose at once, the points
    eliminated (variable projection): for given lenses and poses each point is triangulated from
    the cameras that see it (linear least squares on the normalised rays, :func:`_triangulate_linear`)
    and its reprojections into them compared with the distorted pixels ``uv`` (C, N, 2)
    (NaN where a camera does not see point n). A camera's lens alone would trade its distortion
    against its pose and the points (block-wise alternation with the bundle adjustment moved the
    lenses by 0.7-0.9 px a round after eight rounds on a 60 s wand): here they are solved together.
    Gauge: the anchor's pose is held; the scale by the anchor's distance to the nearest other
    active camera (the wand's lengths fix the scale afterwards, in the bundle adjustment).
    scipy's trust-region reflective least squares on a Huber loss at ``huber_k`` sigma,
    finite-difference Jacobian (the parameters are few: 4 + n per lens, 6 per pose), on at most
    ``max_points`` points (evenly thinned); K has the bundle adjustment's priors (``focal_sigma``
    relative, ``centre_sigma_px``), the coefficients :data:`DIST_PRIOR_SIGMA`'s."""
    uv = np.asarray(uv, float)
    seen = np.all(np.isfinite(uv), axis=2)  # (C, N)
    use = np.nonzero(seen[active].sum(0) >= 2)[0]
    if len(use) > max_points:  # evenly thinned: the lens parameters are few
        use = use[np.linspace(0, len(use) - 1, max_points).round().astype(int)]
    uv = uv[:, use]
    seen = seen[:, use]
    act = list(active)
    others = [c for c in act if c != anchor]
    T0 = np.asarray(T_cal_cam, float)
    ref = min(others, key=lambda c: np.linalg.norm(T0[c][:3, 3] - T0[anchor][:3, 3])) if others else None
    base0 = float(np.linalg.norm(T0[ref][:3, 3] - T0[anchor][:3, 3])) if ref is not None else 1.0
    sig = dist_sigma or DIST_PRIOR_SIGMA
    layout: list[tuple[int, str, int]] = []  # (camera, block, size)
    for c in act:
        if c != anchor:
            layout.append((c, "pose", 6))
        layout.append((c, "k", 4))
        layout.append((c, "d", len(models[c].dist)))
    sizes = [n for _, _, n in layout]
    offs = np.cumsum([0] + sizes)
    k0 = {c: np.array([models[c].fx, models[c].fy, models[c].cx, models[c].cy]) for c in act}

    def unpack(x: Array) -> tuple[list[CameraModel], Array]:
        ms = list(models)
        T = T0.copy()
        ks: dict[int, Array] = {}
        ds: dict[int, Array] = {}
        for (c, blk, n), o in zip(layout, offs[:-1]):
            v = x[o:o + n]
            if blk == "pose":
                T[c] = T0[c].copy()
                T[c][:3, :3] = Rotation.from_rotvec(v[:3]).as_matrix() @ T0[c][:3, :3]
                T[c][:3, 3] = T0[c][:3, 3] + v[3:]
            elif blk == "k":
                ks[c] = k0[c] + v * np.array([k0[c][0], k0[c][1], 1.0, 1.0])
            else:
                ds[c] = np.asarray(models[c].dist, float) + v
        for c in act:
            ms[c] = _with(models[c], ks[c], ds[c])
        return ms, T

    Vs = np.array(act)
    pres = seen[Vs].T  # (N, V)

    def fun(x: Array) -> Array:
        ms, T = unpack(x)
        T_cam_cal = np.array([np.linalg.inv(T[c]) for c in act])
        xy = np.zeros((uv.shape[1], len(act), 2))
        for i, c in enumerate(act):
            s = seen[c]
            xy[s, i] = ms[c].pixels_to_normalized(uv[c, s])
        pres_ok = pres & np.all(np.isfinite(xy), axis=2)
        P = _triangulate_linear(T_cam_cal, np.nan_to_num(xy), pres_ok)
        out = []
        for i, c in enumerate(act):
            s = seen[c]
            pc = P[s] @ T_cam_cal[i, :3, :3].T + T_cam_cal[i, :3, 3]
            r = (ms[c].project(pc) - uv[c, s]) / sigma_px
            out.append(np.nan_to_num(r, nan=1e3).ravel())
        for c in act:  # the coefficients' weak priors, and K's as the bundle adjustment has them
            o = offs[layout.index((c, "d", len(models[c].dist)))]
            out.append(x[o:o + len(models[c].dist)] / sig[models[c].distortion_model])
            o = offs[layout.index((c, "k", 4))]
            out.append(x[o:o + 4] / np.array([focal_sigma, focal_sigma,
                                                                               centre_sigma_px, centre_sigma_px]))
        if ref is not None:  # the scale's gauge
            out.append(np.array([(np.linalg.norm(T[ref][:3, 3] - T[anchor][:3, 3]) - base0) / 1e-6]))
        return np.concatenate(out)

    x_scale = []
    for c, blk, n in layout:
        if blk == "pose":
            x_scale += [1e-3] * 6
        elif blk == "k":
            x_scale += [1e-3, 1e-3, 0.5, 0.5]
        else:
            x_scale += list(sig[models[c].distortion_model] * 0.01)
    sol = least_squares(fun, np.zeros(offs[-1]), method="trf", loss="huber", f_scale=huber_k,
                        x_scale=np.array(x_scale), max_nfev=max_nfev, xtol=1e-10, ftol=1e-10, gtol=1e-10)
    ms, T = unpack(sol.x)
    r = sol.fun[: 2 * int(seen[act].sum())] * sigma_px
    e = np.hypot(r[0::2], r[1::2])
    inl = e < 3 * huber_k * sigma_px
    return LensesFit(ms, T, float(np.sqrt(np.mean(e[inl] ** 2))) if np.any(inl) else float("nan"), int(sol.nfev))
