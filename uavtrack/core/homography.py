"""Planar homography geometry for the onboard camera (pure numpy).

For two views of a plane with unit normal ``n`` (in frame 1, pointing from the camera to the
plane) at distance ``d`` from camera 1, calibrated points satisfy ``x2 ~ H x1`` with

    H = R + (1/d) t n^T,      X2 = R X1 + t   (R = R_c2_c1, t = t_c2_c1)

:func:`decompose` implements the SVD-based decomposition of Ma, Soatto, Kosecka & Sastry,
*An Invitation to 3-D Vision*, Springer 2004, sec. 5.3.3 (Theorem 5.19 and the algorithm that
follows), giving four solutions {R, t/d, n}; :func:`select` keeps the physically valid one
(visibility ``n^T x1 > 0`` for the observed points, then the flat-terrain prior, then
temporal consistency). :func:`relative_pose_information` gives the Fisher information of the
relative pose from the inlier correspondences, for the between-pose covariance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from uavtrack.core.triangulate import projection_jacobian
from uavtrack.frames import skew, skew_stack, so3_exp

Array = NDArray[np.float64]


@dataclass(frozen=True)
class PlanarMotion:
    R: Array  # (3, 3) R_c2_c1
    t_over_d: Array  # (3,) t_c2_c1 / d
    n: Array  # (3,) unit plane normal in frame 1 (camera -> plane)


def normalize(H: Array, x1: Array | None = None) -> Array:
    """Scale H so that its middle singular value is 1 and ``x2^T H x1 > 0`` (positive depth)."""
    H = np.asarray(H, float)
    s = np.linalg.svd(H, compute_uv=False)
    Hn = H / s[1]
    if x1 is not None and len(x1):
        X1 = np.column_stack([x1, np.ones(len(x1))])
        # x2 ~ H x1 with positive depth: the third coordinate of H x1 must be positive for most points
        if np.median((X1 @ Hn.T)[:, 2]) < 0:
            Hn = -Hn
    return Hn


def decompose(H: Array) -> list[PlanarMotion]:
    """The four {R, t/d, n} solutions of a normalised homography (MASKS sec. 5.3.3)."""
    H = np.asarray(H, float)
    U_, S, Vt = np.linalg.svd(H.T @ H)
    s1, s2, s3 = S  # eigenvalues sigma_i^2, descending; s2 == 1 after normalisation
    V = Vt.T
    if np.linalg.det(V) < 0:
        V = -V
    v1, v2, v3 = V[:, 0], V[:, 1], V[:, 2]
    if s1 - s3 < 1e-10:  # no translation: H is a rotation, the plane is unobservable
        Ur, _, Vr = np.linalg.svd(H)
        R = Ur @ np.diag([1, 1, np.linalg.det(Ur @ Vr)]) @ Vr
        return [PlanarMotion(R, np.zeros(3), np.array([0.0, 0.0, 1.0]))]
    a, b = np.sqrt(max(1 - s3, 0.0)), np.sqrt(max(s1 - 1, 0.0))
    c = np.sqrt(s1 - s3)
    u1 = (a * v1 + b * v3) / c
    u2 = (a * v1 - b * v3) / c
    sols = []
    for u in (u1, u2):
        U = np.column_stack([v2, u, np.cross(v2, u)])
        Hv2, Hu = H @ v2, H @ u
        W = np.column_stack([Hv2, Hu, np.cross(Hv2, Hu)])
        R = W @ U.T
        n = np.cross(v2, u)
        t = (H - R) @ n
        sols.append(PlanarMotion(R, t, n))
        sols.append(PlanarMotion(R, -t, -n))
    return sols


def select(sols: list[PlanarMotion], x1: Array, n_prior: Array | None = None,
           t_prev: Array | None = None) -> PlanarMotion | None:
    """Keep the solution with all points in front (``n^T x1 > 0`` for >= 90 % of points), then the
    one whose normal is closest to ``n_prior`` (the world vertical seen from camera 1), then the one
    closest to the previous motion."""
    X1 = np.column_stack([x1, np.ones(len(x1))])
    valid = [s for s in sols if np.mean(X1 @ s.n > 0) >= 0.9]
    if not valid:
        return None
    if n_prior is not None:
        best = max(s.n @ n_prior for s in valid)
        valid = [s for s in valid if s.n @ n_prior >= best - 1e-6]
    if t_prev is not None and len(valid) > 1:
        valid.sort(key=lambda s: float(np.linalg.norm(s.t_over_d - t_prev)))
    return valid[0]


def homography_from_motion(R: Array, t_over_d: Array, n: Array) -> Array:
    """H = R + (t/d) n^T."""
    return R + np.outer(t_over_d, n)


def relative_pose_information(x1: Array, x2: Array, R: Array, t: Array, n: Array, d: float, sigma: float) -> Array:
    """Fisher information (6, 6) of the relative pose of camera 2 w.r.t. camera 1 from planar
    correspondences, with the plane known.

    Parameters perturb ``T_c1_c2`` on the left in frame c1, ``[dtheta, dp]`` (docs/frames.md):
    ``R_c1_c2 <- exp(dtheta) R_c1_c2``, ``p_c1_c2 <- p_c1_c2 + dp``. Each point X1 = d x1 / (n^T x1)
    projects to ``pi(R_c2_c1 (X1 - p_c1_c2))`` with ``R_c2_c1 = R_c1_c2^T``.
    x1, x2 : (N, 2) normalised points; R, t : motion X2 = R X1 + t; sigma : normalised noise per axis.
    """
    # X1 = d x1 / (n^T x1) on the plane; X2 = R_c2_c1 (X1 - p_c1_c2);
    # d X2 / d dtheta = R12^T [X1 - p12]x ; d X2 / d dp = -R12^T
    _, J = _planar_residuals(x1, x2, R.T, -R.T @ t, n, d)
    J = J.reshape(-1, 6)
    return J.T @ J / sigma**2


def _planar_residuals(x1: Array, x2: Array, R12: Array, p12: Array, n: Array, d: float) -> tuple[Array, Array]:
    """Transfer residuals (N, 2) and Jacobian (N, 2, 6) w.r.t. [dtheta, dp] of T_c1_c2."""
    X1h = np.column_stack([x1, np.ones(len(x1))])
    X1 = X1h * (d / (X1h @ n))[:, None]
    Xrel = X1 - p12
    X2 = Xrel @ R12
    r = X2[:, :2] / X2[:, 2:3] - x2
    Jp = projection_jacobian(X2)
    dth = np.einsum("ji,njk->nik", R12, skew_stack(Xrel))
    dp = np.broadcast_to(-R12.T, (len(x1), 3, 3))
    return r, np.einsum("nab,nbc->nac", Jp, np.concatenate([dth, dp], axis=2))


def refine_planar_pose(x1: Array, x2: Array, R21: Array, t21: Array, n: Array, d: float,
                       iterations: int = 6, n2_prior: Array | None = None, sigma_px: float = 1.0,
                       sigma_tilt: float = np.inf) -> tuple[Array, Array, float]:
    """Refine the motion (X2 = R21 X1 + t21) over its 6 DoF with the plane (n, d) held fixed, by
    Gauss-Newton on the transfer error of the correspondences. Fixing the plane removes the two
    degrees of freedom of H that trade off against rotation (plane tilt vs rotation ambiguity of
    small-baseline homographies). Returns (R21, t21, residual RMS per axis).

    ``n2_prior`` (3,): the plane normal expected in camera 2 (the vertical of an attitude
    estimate), weighted with ``sigma_tilt`` [rad] against the points' ``sigma_px`` (normalised
    units): a prior on the tilt of the motion, which otherwise trades off against translation
    (a small rotation and a translation d * angle move the image alike), as in inertially aided
    homography odometry."""
    R12, p12 = R21.T.copy(), -R21.T @ t21
    use_prior = n2_prior is not None and np.isfinite(sigma_tilt)
    for _ in range(iterations):
        r, J = _planar_residuals(x1, x2, R12, p12, n, d)
        Jf = J.reshape(-1, 6) / sigma_px
        rf = r.ravel() / sigma_px
        if use_prior:
            # n2 = R12^T n; with R12 <- exp(dth) R12: d n2 / d dth = R12^T [n]x
            Jt = np.zeros((3, 6))
            Jt[:, :3] = R12.T @ skew(n) / sigma_tilt
            rt = (R12.T @ n - n2_prior) / sigma_tilt
            Jf, rf = np.vstack([Jf, Jt]), np.concatenate([rf, rt])
        step = np.linalg.lstsq(Jf.T @ Jf, -Jf.T @ rf, rcond=None)[0]
        R12 = so3_exp(step[:3]) @ R12
        p12 = p12 + step[3:]
        if np.linalg.norm(step) < 1e-9:  # rad / m: far below any noise
            break
    r, _ = _planar_residuals(x1, x2, R12, p12, n, d)
    return R12.T, -R12.T @ p12, float(np.sqrt(np.mean(r**2)))
