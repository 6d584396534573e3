"""Multi-view triangulation of points from undistorted, normalised observations.

Linear step: for every view i with extrinsics ``T_cam_world = [R | t]`` and normalised
observation (x, y), the projection constraints are linear in the world point L:

    (x r3 - r1) . L = t1 - x t3,    (y r3 - r2) . L = t2 - y t3

(r_k rows of R), stacked into ``A L = b`` and solved by (weighted) linear least squares
(Hartley & Zisserman, *Multiple View Geometry*, 2nd ed., sec. 12.2, inhomogeneous form).
Nonlinear step: Gauss-Newton on the whitened normalised reprojection error, whose final
normal matrix gives the point covariance (H&Z sec. 5.2.3).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def projection_jacobian(p_cam: Array) -> Array:
    """d(x/z, y/z)/d(p_cam) for points (N, 3) -> (N, 2, 3)."""
    x, y, z = p_cam[:, 0], p_cam[:, 1], p_cam[:, 2]
    J = np.zeros((len(p_cam), 2, 3))
    J[:, 0, 0] = 1 / z
    J[:, 0, 2] = -x / z**2
    J[:, 1, 1] = 1 / z
    J[:, 1, 2] = -y / z**2
    return J


def triangulate_linear(T_cam_world: Array, xy: Array, weights: Array | None = None) -> Array:
    """Linear least-squares point (3,) from V >= 2 views.

    T_cam_world : (V, 4, 4) extrinsics; xy : (V, 2) normalised observations; weights : (V,) optional.
    """
    R = T_cam_world[:, :3, :3]
    t = T_cam_world[:, :3, 3]
    x, y = xy[:, 0:1], xy[:, 1:2]
    A = np.concatenate([x * R[:, 2] - R[:, 0], y * R[:, 2] - R[:, 1]], axis=0)
    b = np.concatenate([t[:, 0] - x[:, 0] * t[:, 2], t[:, 1] - y[:, 0] * t[:, 2]])
    if weights is not None:
        w = np.sqrt(np.concatenate([weights, weights]))
        A, b = A * w[:, None], b * w
    L, *_ = np.linalg.lstsq(A, b, rcond=None)
    return L


def triangulate(T_cam_world: Array, xy: Array, cov_xy: Array, iterations: int = 2) -> tuple[Array, Array, Array]:
    """Refined point, its covariance and the whitened residuals.

    T_cam_world : (V, 4, 4); xy : (V, 2) normalised observations; cov_xy : (V, 2, 2) their
    covariances (normalised units). Returns (p_world (3,), cov (3, 3), residuals (V, 2)
    normalised, unwhitened).
    """
    W = np.linalg.inv(cov_xy)  # (V, 2, 2)
    L = triangulate_linear(T_cam_world, xy, 1.0 / np.trace(cov_xy, axis1=1, axis2=2))
    R = T_cam_world[:, :3, :3]
    t = T_cam_world[:, :3, 3]
    H = np.eye(3)
    for _ in range(iterations):
        pc = np.einsum("vij,j->vi", R, L) + t
        if np.any(pc[:, 2] <= 1e-6):
            break
        r = pc[:, :2] / pc[:, 2:3] - xy
        J = np.einsum("vab,vbc->vac", projection_jacobian(pc), R)  # (V, 2, 3)
        H = np.einsum("vai,vab,vbj->ij", J, W, J)
        g = np.einsum("vai,vab,vb->i", J, W, r)
        step = np.linalg.solve(H, -g)
        L = L + step
        if np.linalg.norm(step) < 1e-9:
            break
    pc = np.einsum("vij,j->vi", R, L) + t
    res = pc[:, :2] / pc[:, 2:3] - xy
    return L, np.linalg.inv(H), res  # H of the last step: the point moved by < 1e-9


def triangulate_many(T_cam_world: Array, xy: Array, cov_xy: Array, present: NDArray[np.bool_],
                     iterations: int = 2) -> tuple[Array, Array, Array]:
    """:func:`triangulate` for M points at once over the same V cameras.

    xy : (M, V, 2), cov_xy : (M, V, 2, 2), present : (M, V) which views exist (each point needs
    >= 2). Returns points (M, 3), covariances (M, 3, 3), residuals (M, V, 2) (0 where absent).
    """
    R = T_cam_world[:, :3, :3]  # (V, 3, 3)
    t = T_cam_world[:, :3, 3]  # (V, 3)
    pres = present.astype(float)
    cov_safe = np.where(present[..., None, None], cov_xy, np.eye(2))
    W = np.linalg.inv(cov_safe) * pres[..., None, None]  # (M, V, 2, 2)
    # linear step: rows (x r3 - r1), (y r3 - r2) per view, weighted by 1 / trace(cov)
    x, y = xy[..., 0:1], xy[..., 1:2]  # (M, V, 1)
    A1 = x * R[None, :, 2] - R[None, :, 0]
    A2 = y * R[None, :, 2] - R[None, :, 1]
    b1 = t[None, :, 0] - x[..., 0] * t[None, :, 2]
    b2 = t[None, :, 1] - y[..., 0] * t[None, :, 2]
    wl = pres / np.trace(cov_safe, axis1=2, axis2=3)  # (M, V)
    AtA = np.einsum("mv,mvi,mvj->mij", wl, A1, A1) + np.einsum("mv,mvi,mvj->mij", wl, A2, A2)
    Atb = np.einsum("mv,mvi,mv->mi", wl, A1, b1) + np.einsum("mv,mvi,mv->mi", wl, A2, b2)
    L = np.linalg.solve(AtA, Atb[..., None])[..., 0]  # (M, 3)
    H = AtA
    for _ in range(iterations):
        pc = np.einsum("vij,mj->mvi", R, L) + t[None]  # (M, V, 3)
        z = np.where(np.abs(pc[..., 2]) > 1e-9, pc[..., 2], 1e-9)
        r = (pc[..., :2] / z[..., None] - xy) * pres[..., None]
        J = np.zeros(pc.shape[:2] + (2, 3))
        J[..., 0, 0] = 1 / z
        J[..., 0, 2] = -pc[..., 0] / z**2
        J[..., 1, 1] = 1 / z
        J[..., 1, 2] = -pc[..., 1] / z**2
        J = np.einsum("mvab,vbc->mvac", J, R)
        H = np.einsum("mvai,mvab,mvbj->mij", J, W, J)
        g = np.einsum("mvai,mvab,mvb->mi", J, W, r)
        L = L + np.linalg.solve(H, -g[..., None])[..., 0]
    pc = np.einsum("vij,mj->mvi", R, L) + t[None]
    res = (pc[..., :2] / pc[..., 2:3] - xy) * pres[..., None]
    return L, np.linalg.inv(H), res
