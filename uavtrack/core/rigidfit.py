"""Vehicle pose from markers: rigid-body fits and a reprojection-error pose refinement.

* :func:`kabsch` -- 6-DoF fit of body points X to world points Y by SVD, maximising
  trace(R^T sum Y_i X_i^T) with det R = +1 (Umeyama, "Least-squares estimation of transformation
  parameters between two point patterns", IEEE PAMI 1991, eq. 39-41; no scale).
* :func:`yaw_fit` -- planar fit (rotation about the vertical plus translation) as linear least
  squares in (cos psi, sin psi, t_x, t_y), the classic trinocular landing method; needs >= 2 markers.
* :func:`refine_pose` -- Gauss-Newton on the whitened normalised reprojection error of every
  marker observation in every camera (multi-view bundle adjustment of the 6 pose parameters with
  the marker geometry known; with one camera it is PnP refinement). Its normal matrix at the
  truth is the Fisher information, so ``inv(H)`` is the Cramer-Rao bound for these observations.

Pose perturbation convention (documented in docs/frames.md): ``T_world_body <- (exp(dtheta), dp) o T``,
i.e. ``R <- exp([dtheta]x) R`` and ``p <- p + dp``, with dtheta and dp in the world frame; covariances
are 6x6 over ``[dtheta, dp]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from uavtrack.core.triangulate import projection_jacobian
from uavtrack.frames import make_T, skew_stack, so3_exp

Array = NDArray[np.float64]


def kabsch(X_body: Array, Y_world: Array, weights: Array | None = None) -> tuple[Array, Array]:
    """``R_world_body`` (3, 3) and ``p_world_body`` (3,) minimising sum w_i |R X_i + p - Y_i|^2.

    X_body, Y_world : (N, 3) with N >= 3 non-collinear points.
    """
    w = np.ones(len(X_body)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    mx = w @ X_body
    my = w @ Y_world
    S = (Y_world - my).T @ ((X_body - mx) * w[:, None])  # sum w Y X^T (centred)
    U, _, Vt = np.linalg.svd(S)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    return R, my - R @ mx


def yaw_fit(X_body: Array, Y_world: Array, R_tilt: Array | None = None) -> tuple[float, Array]:
    """Yaw [rad] and position (3,) from >= 2 markers, assuming the tilt ``R_tilt`` (default level).

    Model: Y_i = Rz(psi) R_tilt X_i + p. Linear in (c, s, p_x, p_y); p_z is the mean height offset.
    """
    Xt = X_body @ (np.eye(3) if R_tilt is None else R_tilt).T
    n = len(Xt)
    A = np.zeros((2 * n, 4))
    A[0::2] = np.column_stack([Xt[:, 0], -Xt[:, 1], np.ones(n), np.zeros(n)])
    A[1::2] = np.column_stack([Xt[:, 1], Xt[:, 0], np.zeros(n), np.ones(n)])
    b = Y_world[:, :2].ravel()
    (c, s, px, py), *_ = np.linalg.lstsq(A, b, rcond=None)
    psi = float(np.arctan2(s, c))
    pz = float(np.mean(Y_world[:, 2] - Xt[:, 2]))
    return psi, np.array([px, py, pz])


@dataclass(frozen=True)
class Observation:
    """Markers seen by one camera: indices into the body marker list, normalised observations and covariances."""

    T_cam_world: Array  # (4, 4)
    marker_idx: NDArray[np.int_]  # (K,)
    xy: Array  # (K, 2) undistorted normalised
    cov: Array  # (K, 2, 2) in normalised units


def _stack(obs: list[Observation]) -> tuple[Array, Array, NDArray[np.int_], Array, Array]:
    """All observations as arrays: R_cam_world (K, 3, 3), t (K, 3), marker index (K,), xy (K, 2),
    whitening L^T (K, 2, 2) with inv(cov) = L L^T."""
    Rc = np.concatenate([np.broadcast_to(o.T_cam_world[:3, :3], (len(o.marker_idx), 3, 3)) for o in obs])
    tc = np.concatenate([np.broadcast_to(o.T_cam_world[:3, 3], (len(o.marker_idx), 3)) for o in obs])
    mi = np.concatenate([o.marker_idx for o in obs])
    xy = np.concatenate([o.xy for o in obs])
    return Rc, tc, mi, xy, whitening_2x2(np.concatenate([o.cov for o in obs]))


def whitening_2x2(cov: Array) -> Array:
    """Upper-triangular ``L^T`` (K, 2, 2) with inv(cov) = L L^T (Cholesky of the information), in
    closed form for symmetric positive definite 2x2 covariances (K, 2, 2)."""
    a, b, c = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    det = a * c - b * b
    if not np.all((a > 0) & (det > 0)):
        raise np.linalg.LinAlgError("covariance not positive definite")
    # inv(cov) = [[c, -b], [-b, a]] / det = [[l11, 0], [l21, l22]] [[l11, l21], [0, l22]]
    l11 = np.sqrt(c / det)
    l21 = -b / det / l11
    l22 = np.sqrt(a / det - l21 * l21)
    Lt = np.zeros((len(cov), 2, 2))
    Lt[:, 0, 0], Lt[:, 0, 1], Lt[:, 1, 1] = l11, l21, l22
    return Lt


def _residuals_jacobian(R: Array, p: Array, X_body: Array, st: tuple) -> tuple[Array, Array]:
    """Whitened residuals (2K,) and Jacobian (2K, 6) over [dtheta, dp] (world)."""
    Rc, tc, mi, xy, Lt = st
    Xw_rel = X_body[mi] @ R.T  # R X (world, relative to the body origin)
    pc = np.einsum("kij,kj->ki", Rc, Xw_rel + p) + tc
    r = pc[:, :2] / pc[:, 2:3] - xy
    Jp = projection_jacobian(pc)  # (K, 2, 3)
    JpR = np.einsum("kab,kbc->kac", Jp, Rc)  # d r / d p_world (K, 2, 3)
    Jth = -np.einsum("kac,kcd->kad", JpR, skew_stack(Xw_rel))
    J = np.concatenate([Jth, JpR], axis=2)  # (K, 2, 6)
    return np.einsum("kab,kb->ka", Lt, r).ravel(), np.einsum("kab,kbc->kac", Lt, J).reshape(-1, 6)


def refine_pose(T_world_body: Array, X_body: Array, obs: list[Observation], iterations: int = 8
                ) -> tuple[Array, Array, float]:
    """Gauss-Newton pose refinement. Returns (T_world_body, cov 6x6 over [dtheta, dp], chi2)."""
    R, p = T_world_body[:3, :3].copy(), T_world_body[:3, 3].copy()
    st = _stack(obs)
    for _ in range(iterations):
        r, J = _residuals_jacobian(R, p, X_body, st)
        H = J.T @ J
        try:
            step = np.linalg.solve(H, -J.T @ r)
        except np.linalg.LinAlgError:  # rank-deficient (e.g. 2 markers in one view): least squares
            step = np.linalg.lstsq(H, -J.T @ r, rcond=None)[0]
        R = so3_exp(step[:3]) @ R
        p = p + step[3:]
        if np.linalg.norm(step) < 1e-6:  # 1 um / 1 urad: far below the noise (0.5 mm, 2 mrad)
            break
    r, J = _residuals_jacobian(R, p, X_body, st)
    # the covariance from one symmetric eigendecomposition (H is symmetric positive semi-definite):
    # the inverse when well conditioned, the pseudo-inverse otherwise
    ev, V = np.linalg.eigh(J.T @ J)  # ascending
    keep = ev > max(ev[-1], 0.0) * 1e-12
    cov = (V * np.divide(1.0, ev, out=np.zeros_like(ev), where=keep)) @ V.T
    return make_T(R, p), cov, float(r @ r)


def fisher_information(T_world_body: Array, X_body: Array, obs: list[Observation]) -> Array:
    """Fisher information (6, 6) of the pose for these observations (at the given pose)."""
    _, J = _residuals_jacobian(T_world_body[:3, :3], T_world_body[:3, 3], X_body, _stack(obs))
    return J.T @ J


def time_offset_information(T_world_body: Array, X_body: Array, obs: list[Observation], u_xy: list[Array]
                            ) -> tuple[Array, Array, float]:
    """What one pose fit says about each camera's clock error, the pose eliminated.

    Model: an observation exposed ``d_c`` before the time it was given (its camera's stamp error
    not yet taken off) sits ``u d_c`` short of where the pose projects it, ``u`` its image
    velocity (normalised units per s). Linearised at the refined pose (whose gradient vanishes),
    the joint least squares over the pose and d gives, for d alone, the Schur complement
    ``H = U^T (I - J (J^T J)^+ J^T) U`` and ``g = U^T r`` with whitened residuals r (projection
    minus observation), Jacobian J over the pose and U over d: ``d ~ N(H^+ g, H^+)`` (online
    temporal calibration, Li and Mourikis, IJRR 2014, with the pose marginalised instead of kept in
    a filter state).

    ``obs`` as for :func:`refine_pose` (one entry per camera), ``u_xy`` one (K, 2) array of image
    velocities per entry. Returns (H (n, n), g (n,), chi2) over the entries' cameras in order. A
    time shift common to every camera moves the whole body and is absorbed by the pose: H has that
    direction in its null space."""
    st = _stack(obs)
    r, J = _residuals_jacobian(T_world_body[:3, :3], T_world_body[:3, 3], X_body, st)
    Lt = st[4]
    U = np.zeros((len(r), len(obs)))
    k0 = 0
    for c, (o, u) in enumerate(zip(obs, u_xy)):
        k = len(o.marker_idx)
        U[2 * k0:2 * (k0 + k), c] = np.einsum("kab,kb->ka", Lt[k0:k0 + k], u).ravel()
        k0 += k
    JtU = J.T @ U
    H = U.T @ U - JtU.T @ np.linalg.pinv(J.T @ J) @ JtU
    return 0.5 * (H + H.T), U.T @ r, float(r @ r)


def redundancy_numbers(T_world_body: Array, X_body: Array, obs: list[Observation], cov: Array | None = None) -> Array:
    """Each observation's redundancy number r_k = 2 - tr(H_kk) (K,), with H = J (J^T J)^-1 J^T the
    whitened hat matrix of the fit (``cov`` (6, 6) = (J^T J)^-1, whitened J; computed here when
    None), in the order of ``obs``.
    They sum to 2K - 6 (the fit's redundancy) and say how much of an observation's error its
    residual shows: E[r_k^T C_k^-1 r_k] = r_k under the model (Foerstner, AVN 1979; Foerstner and
    Wrobel, *Photogrammetric Computer Vision*, 2016, sec. 4.6.1). An observation the fit leans on
    (a precise camera, a marker few others see) has a small one: its residuals hide its errors."""
    st = _stack(obs)
    _, J = _residuals_jacobian(T_world_body[:3, :3], T_world_body[:3, 3], X_body, st)
    if cov is None:
        cov = np.linalg.inv(J.T @ J)
    h = np.einsum("ia,ab,ib->i", J, cov, J)  # diag of the hat matrix (2K,)
    return 2.0 - h.reshape(-1, 2).sum(axis=1)


def common_mode_terms(T_world_body: Array, X_body: Array, obs: list[Observation], cov: Array
                      ) -> tuple[list[Array], list[Array], list[Array]]:
    """How an error common to all of one camera's observations (a shift delta_c (2,) in its
    normalised image, shared by its markers: a highlight on the same side of every sphere, chroma
    subsampling, a calibration error) enters the pose and the residuals of a least-squares fit
    weighted by the observations' own covariances.

    ``cov`` (6, 6) is the fit's covariance (J^T J)^-1 (whitened J). For camera entry c, with G_c
    the whitened map from delta_c to its observations, returns per entry:
    ``B_c = (J^T J)^-1 J^T G_c`` (6, 2): the pose error per unit delta_c, so a common-mode
    covariance S_c adds ``B_c S_c B_c^T`` to the pose's (the sandwich covariance of a least-squares
    estimator whose noise is not the one it weighted with; e.g. Foerstner and Wrobel,
    *Photogrammetric Computer Vision*, 2016, sec. 4.2.3);
    ``Q_c`` (2, 2): the mean (de-whitened) residual of the camera's observations per unit delta_c
    (the part of the shift the pose does not absorb, what the residuals can show);
    ``W_c`` (2, 2): the white noise's contribution to the covariance of that mean residual."""
    st = _stack(obs)
    _, J = _residuals_jacobian(T_world_body[:3, :3], T_world_body[:3, 3], X_body, st)
    Lt = st[4]
    K = len(Lt)
    P = J @ cov @ J.T  # hat matrix (2K, 2K) in whitened coordinates
    # de-whitening (K, 2, 2): the inverse of the upper-triangular L^T in closed form
    Linv = np.zeros_like(Lt)
    Linv[:, 0, 0], Linv[:, 1, 1] = 1.0 / Lt[:, 0, 0], 1.0 / Lt[:, 1, 1]
    Linv[:, 0, 1] = -Lt[:, 0, 1] / (Lt[:, 0, 0] * Lt[:, 1, 1])
    B, Q, W = [], [], []
    k0 = 0
    for o in obs:
        k = len(o.marker_idx)
        G = np.zeros((2 * K, 2))
        G[2 * k0:2 * (k0 + k)] = Lt[k0:k0 + k].reshape(-1, 2)
        B.append(cov @ (J.T @ G))
        R = P @ G - G  # whitened residuals (projection - observation) per unit delta: -(I - P) G
        D = np.zeros((2, 2 * K))  # mean de-whitened residual of this camera's observations
        for j in range(k):
            D[:, 2 * (k0 + j):2 * (k0 + j) + 2] = Linv[k0 + j] / k
        Q.append(D @ R)
        W.append(D @ (np.eye(2 * K) - P) @ D.T)  # white whitened noise: cov of (I - P) e is (I - P)
        k0 += k
    return B, Q, W
