"""Refinement of the external cameras' extrinsics from a tracked rigid body whose marker layout is
known: a recursive bundle adjustment with the body poses marginalised.

Every multi-camera frame of the tracked body is one bundle-adjustment frame: its pose
``T_world_body`` (6 unknowns, world-frame left perturbation ``eps = [dtheta, dp]``) and every
camera's extrinsic (``eta_c``, the same perturbation of ``T_world_cam``: the camera at
``exp(eta_c) T_world_cam``), observed through the markers' normalised image coordinates. A
marker at ``X_w`` in camera c is at ``p = R_cw X_w + t_cw``; both perturbations act on ``X_w`` in
the camera's view with opposite signs, so ``d xy / d eta_c = -d xy / d eps = -J_c``. Per frame the
pose is eliminated (Schur complement, as in the reduced camera system of Triggs et al., "Bundle
Adjustment - A Modern Synthesis", 2000, sec. 6.1):

    S_cd = delta_cd B_c - B_c A^-1 B_d,   g_c = -J_c^T W r_c + B_c A^-1 sum_d J_d^T W r_d,

with ``B_c = J_c^T W J_c``, ``A = sum_c B_c``, ``r`` the residuals (predicted minus observed) at
the current extrinsics. The frames' information is accumulated about the cameras' total correction
``x`` (relative to the start rig) in information form, each linearised at the estimate of its
time: ``H += S``, ``h += S x_lin - g`` (recursive least squares; ``forget`` < 1 fades old frames so
a camera that moves is followed). A tracked body cannot see a motion common to all cameras (the
whole rig moved: the poses move with it): the gauge holds the cameras' mean correction at zero
(a penalty on ``sum_c x_c``), i.e. the world frame stays the start rig's on average. It also holds
the rig's scale (the cameras' spread about their centroid, to first order): the body's 0.4 m span
fixes it only through the markers' centroids, whose biases (a shaded sphere's centroid is not its
projected centre) showed as a 0.065 % larger rig on a 60 s cruise of ``rigs/lab.toml``, 2.7 mm at
the cameras, where a wand calibration's known lengths measure it better.

Pure math: arrays in, arrays out.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from uavtrack.frames import invert_T, make_T, skew, so3_exp

Array = NDArray[np.float64]

PRIOR_SIGMA = (np.radians(2.0), 0.05)  # the correction's prior std: rotation [rad], translation [m]
SIGNIFICANT_FLOOR = (np.radians(0.005), 0.0002)  # see ExtrinsicRefiner.significant [rad, m]
GAUGE_WEIGHT = 1e6  # the penalty holding the mean correction at zero, relative to the largest information


@dataclass(frozen=True)
class FrameObservation:
    """One camera's markers in one frame: camera index, marker indices (n,), normalised image
    coordinates xy (n, 2) and their covariances (n, 2, 2)."""

    camera: int
    marker_idx: NDArray[np.int64]
    xy: Array
    cov: Array


def apply_correction(T_world_cam: Array, eta: Array) -> Array:
    """``exp(eta) T_world_cam`` (4, 4): the world-frame perturbation ``eta = [dtheta, dp]`` (6,)
    applied as the rigid motion X -> so3_exp(dtheta) X + dp."""
    return make_T(so3_exp(eta[:3]), eta[3:]) @ T_world_cam


def _projection_jacobian(T_cam_world: Array, X_w: Array) -> tuple[Array, Array]:
    """Predicted normalised coordinates (n, 2) of world points X_w (n, 3) in a camera, and their
    Jacobian (n, 2, 6) with respect to the world-frame left perturbation of the points' body."""
    R, t = T_cam_world[:3, :3], T_cam_world[:3, 3]
    p = X_w @ R.T + t
    z = p[:, 2]
    xy = p[:, :2] / z[:, None]
    n = len(X_w)
    dpi = np.zeros((n, 2, 3))
    dpi[:, 0, 0] = dpi[:, 1, 1] = 1.0 / z
    dpi[:, :, 2] = -xy / z[:, None]
    # d X_w / d eps = [-[X_w]x, I] (the body rotated about the world origin, then moved)
    dX = np.concatenate([-np.array([skew(x) for x in X_w]), np.broadcast_to(np.eye(3), (n, 3, 3))], axis=2)
    return xy, dpi @ R @ dX


class ExtrinsicRefiner:
    """The recursive estimate of ``n_cameras`` cameras' extrinsic corrections (see the module
    docstring). ``x`` (C, 6): the current correction of each camera relative to the start rig,
    world frame, [dtheta rad, dp m]; ``sigma`` (C, 6) its standard deviation (gauge held)."""

    def __init__(self, T_world_cam: Array, forget: float = 1.0):
        """``T_world_cam`` (C, 4, 4): the start rig's cameras (the gauge's centres)."""
        self.T_world_cam = np.array(T_world_cam, float)
        self.C = len(T_world_cam)
        self.forget = float(forget)
        prior = np.tile(np.r_[np.full(3, PRIOR_SIGMA[0] ** -2), np.full(3, PRIOR_SIGMA[1] ** -2)], self.C)
        self.H = np.diag(prior)
        self.h = np.zeros(6 * self.C)
        self.x = np.zeros((self.C, 6))
        self.frames = 0
        self._chi2: deque[float] = deque(maxlen=200)  # the last frames' chi2 per degree of freedom
        G = np.zeros((7, 6 * self.C))
        G[:6] = np.tile(np.eye(6), (1, self.C))  # sum_c x_c: the common rigid motion
        # the spread's first-order change: sum_c (p_c - mean)^T dp_c, a camera centre moving by
        # dp_c = dtheta_c x p_c + dp_c under its correction
        P = np.asarray(T_world_cam)[:, :3, 3]
        d = P - P.mean(axis=0)
        for c in range(self.C):
            G[6, 6 * c:6 * c + 3] = -d[c] @ skew(P[c])
            G[6, 6 * c + 3:6 * c + 6] = d[c]
        G[6] /= max(float(np.linalg.norm(G[6])), 1e-9) / np.sqrt(self.C)
        self._GtG = G.T @ G

    def add_frame(self, T_world_body: Array, X_body: Array, obs: list[FrameObservation], x_lin: Array,
                  outlier_ratio: float = 6.0) -> bool:
        """One frame: the tracked pose (4, 4), the marker layout X_body (M, 3), the observations of
        two or more cameras, and the corrections (C, 6) of the extrinsics they were tracked with
        (the linearisation point: the start rig with ``x_lin`` applied). Returns whether it was used: two or more cameras with two or more markers
        each, points in front, and a chi2 per degree of freedom within ``outlier_ratio`` times the
        median of the last frames' (not an absolute bound: the extrinsics' own error, which this
        removes, raises every frame's chi2 at the start)."""
        obs = [o for o in obs if len(o.marker_idx) >= 2]
        if len({o.camera for o in obs}) < 2:
            return False
        x_lin = np.asarray(x_lin, float).reshape(self.C, 6)
        T_cam_world = np.array([invert_T(apply_correction(T, e)) for T, e in zip(self.T_world_cam, x_lin)])
        X_w = X_body @ T_world_body[:3, :3].T + T_world_body[:3, 3]
        B = np.zeros((self.C, 6, 6))
        q = np.zeros((self.C, 6))  # J_c^T W r_c
        chi2, m = 0.0, 0
        for o in obs:
            Tc = T_cam_world[o.camera]
            if np.any((X_w[o.marker_idx] @ Tc[:3, :3].T + Tc[:3, 3])[:, 2] <= 1e-3):
                return False
            xy, J = _projection_jacobian(Tc, X_w[o.marker_idx])
            r = xy - o.xy
            W = np.linalg.inv(o.cov)  # (n, 2, 2)
            B[o.camera] += np.einsum("nai,nab,nbj->ij", J, W, J)
            q[o.camera] += np.einsum("nai,nab,nb->i", J, W, r)
            chi2 += float(np.einsum("na,nab,nb->", r, W, r))
            m += 2 * len(r)
        c2 = chi2 / max(m - 6, 1)
        if len(self._chi2) >= 20 and c2 > outlier_ratio * float(np.median(self._chi2)):
            return False
        self._chi2.append(c2)
        A = B.sum(axis=0)
        try:
            Ainv = np.linalg.inv(A)
        except np.linalg.LinAlgError:
            return False
        cams = sorted({o.camera for o in obs})
        S = np.zeros((6 * self.C, 6 * self.C))
        g = np.zeros(6 * self.C)
        qsum = q.sum(axis=0)
        for c in cams:
            sc = slice(6 * c, 6 * c + 6)
            S[sc, sc] += B[c]
            g[sc] = -q[c] + B[c] @ Ainv @ qsum
            for d in cams:
                S[sc, 6 * d:6 * d + 6] -= B[c] @ Ainv @ B[d]
        self.H *= self.forget
        self.h *= self.forget
        self.H += S
        self.h += S @ x_lin.ravel() - g
        self.frames += 1
        return True

    def _gauged(self) -> Array:
        return self.H + GAUGE_WEIGHT * float(np.max(np.diag(self.H))) * self._GtG

    def solve(self) -> Array:
        """The corrections (C, 6) from the information so far (the gauge held); also kept in ``x``."""
        self.x = np.linalg.solve(self._gauged(), self.h).reshape(self.C, 6)
        return self.x

    def significant(self, floor: tuple[float, float] = SIGNIFICANT_FLOOR) -> NDArray[np.bool_]:
        """(C,) whether each camera's correction is known well enough to use: its rotation and its
        translation each known to half their size, or their sigma under ``floor`` [rad, m] (a
        correction of a camera that was right all along stays insignificant until then)."""
        sd = self.sigma
        ok = []
        for x, s in zip(self.x, sd):
            r = np.linalg.norm(s[:3]) < max(0.5 * np.linalg.norm(x[:3]), floor[0])
            t = np.linalg.norm(s[3:]) < max(0.5 * np.linalg.norm(x[3:]), floor[1])
            ok.append(r and t)
        return np.array(ok)

    @property
    def sigma(self) -> Array:
        """(C, 6) standard deviations of ``x`` under the gauge."""
        return np.sqrt(np.abs(np.diag(np.linalg.inv(self._gauged())))).reshape(self.C, 6)
