"""Wand bundle adjustment in gtsam: camera poses, wand points with their length constraints,
optionally each camera's focal length and principal point.

Variables: ``X(c)`` the pose ``T_cal_cam`` of camera c (gtsam's camera convention is OpenCV's: z
forward, x right, y down, the pose camera-to-world); ``L(f * M + m)`` marker m of wand frame f;
with ``refine_intrinsics`` ``K(c)`` a ``Cal3_S2`` per camera. Factors: a projection factor per
observation (``GenericProjectionFactorCal3_S2``, or ``GeneralSFMFactor2Cal3_S2`` with the intrinsics
free) on ideal (undistorted) pixels, under a Huber loss (k = 1.345 sigma); ``RangeFactor3`` (Point3-Point3)
between every two markers of a frame at their known distance (the wand's lengths: they fix the
scale and, with three markers, the straightness); a tight prior on the anchor camera's pose
(the gauge: the world frame comes afterwards, from the ground frame). Levenberg-Marquardt.
As Caliscope and Vicon do, the worst observations are pruned and the problem solved again
(:func:`uavtrack.calibrate`). Camera pose covariances from ``gtsam.Marginals``, relative to the
anchor camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import K as KS
from gtsam.symbol_shorthand import L, X
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass
class BundleResult:
    T_cal_cam: Array  # (C, 4, 4)
    K: Array  # (C, 3, 3) the ideal pixels' camera matrices (refined with refine_intrinsics)
    points: Array  # (F, M, 3) wand markers [m, cal]
    residuals: Array  # (N, 2) reprojection residual of each observation [px]
    pose_cov: Array  # (C, 6, 6) over [dtheta, dp] in the cal frame, relative to the anchor camera
    iterations: int
    error: float


def _cal(K: Array) -> gtsam.Cal3_S2:
    return gtsam.Cal3_S2(K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2])


def bundle_adjust(T_cal_cam: Array, K: Array, obs_cam: NDArray[np.int_], obs_point: NDArray[np.int_],
                  obs_uv: Array, points0: Array, offsets: Array, sigma_px: float = 0.25, length_sigma_m: float = 1e-4,
                  anchor: int = 0, refine_intrinsics: bool = False, focal_sigma: float = 0.05,
                  centre_sigma_px: float = 5.0, max_iterations: int = 100, covariances: bool = True) -> BundleResult:
    """Solve the wand problem.

    T_cal_cam (C, 4, 4) starting poses; K (C, 3, 3); observations: camera ``obs_cam`` (N,) sees wand
    point ``obs_point`` (N,) (index f * M + m into ``points0`` (F, M, 3)) at ideal pixel ``obs_uv`` (N, 2);
    ``offsets`` (M,) the markers' positions along the wand [m]."""
    C = len(T_cal_cam)
    F, M = points0.shape[:2]
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    base = gtsam.noiseModel.Isotropic.Sigma(2, sigma_px)
    robust = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.345), base)
    for c in range(C):
        values.insert(X(c), gtsam.Pose3(T_cal_cam[c]))
        if refine_intrinsics:
            values.insert(KS(c), _cal(K[c]))
            f = K[c, 0, 0]
            sig = np.array([focal_sigma * f, focal_sigma * f, 1e-6, centre_sigma_px, centre_sigma_px])
            graph.add(gtsam.PriorFactorCal3_S2(KS(c), _cal(K[c]), gtsam.noiseModel.Diagonal.Sigmas(sig)))
    graph.add(gtsam.PriorFactorPose3(X(anchor), gtsam.Pose3(T_cal_cam[anchor]),
                                     gtsam.noiseModel.Isotropic.Sigma(6, 1e-7)))
    used = np.unique(obs_point)
    for j in used:
        values.insert(L(int(j)), gtsam.Point3(*points0.reshape(-1, 3)[j]))
    cals = [_cal(K[c]) for c in range(C)]
    for c, j, uv in zip(obs_cam, obs_point, obs_uv):
        meas = gtsam.Point2(float(uv[0]), float(uv[1]))
        if refine_intrinsics:
            graph.add(gtsam.GeneralSFMFactor2Cal3_S2(meas, robust, X(int(c)), L(int(j)), KS(int(c))))
        else:
            graph.add(gtsam.GenericProjectionFactorCal3_S2(meas, robust, X(int(c)), L(int(j)), cals[int(c)]))
    rn = gtsam.noiseModel.Isotropic.Sigma(1, length_sigma_m)
    have = set(int(j) for j in used)
    for f in range(F):
        for a in range(M):
            for b in range(a + 1, M):
                ja, jb = f * M + a, f * M + b
                if ja in have and jb in have:
                    graph.add(gtsam.RangeFactor3(L(ja), L(jb), float(abs(offsets[b] - offsets[a])), rn))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-12)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    res = opt.optimize()
    T_out = np.array([res.atPose3(X(c)).matrix() for c in range(C)])
    K_out = np.array([res.atCal3_S2(KS(c)).K() for c in range(C)]) if refine_intrinsics else np.array(K, float)
    P = points0.reshape(-1, 3).copy()
    for j in used:
        P[j] = res.atPoint3(L(int(j)))
    resid = np.empty((len(obs_cam), 2))
    cams = [gtsam.PinholeCameraCal3_S2(gtsam.Pose3(T_out[c]), _cal(K_out[c])) for c in range(C)]
    for i, (c, j, uv) in enumerate(zip(obs_cam, obs_point, obs_uv)):
        try:
            resid[i] = np.asarray(cams[int(c)].project(gtsam.Point3(*P[j]))) - uv
        except RuntimeError:  # behind the camera (CheiralityException)
            resid[i] = np.nan
    cov = np.full((C, 6, 6), np.nan)
    if covariances:
        try:
            marg = gtsam.Marginals(graph, res)
            for c in range(C):
                S = marg.marginalCovariance(X(c))  # [omega, v] in the camera frame (right perturbation)
                R = T_out[c, :3, :3]
                A = np.zeros((6, 6))
                A[:3, :3], A[3:, 3:] = R, R  # to the cal frame's axes (the position part to first order)
                cov[c] = A @ S @ A.T
        except RuntimeError:
            pass
    return BundleResult(T_out, K_out, P.reshape(F, M, 3), resid, cov, int(opt.iterations()), float(opt.error()))
