"""Wand calibration, the pure-math pieces: picking the wand in an image, the ground frame, aligning
camera sets (arrays in, arrays out).

A wand is M >= 3 markers on a straight stick at known, asymmetric offsets ``s`` (M,) [m], each of
its own colour. Frames: ``world`` as docs/frames.md (z up); ``cal`` the frame a bundle adjustment
solves in (anchored on one camera's starting pose), related to the world by the ground frame.
"""

from __future__ import annotations

from itertools import product

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def pick_wand(cands: list[Array], offsets: Array, line_tol_px: float = 2.0, ratio_tol: float = 0.12) -> Array | None:
    """The wand's image among candidate blobs: ``cands[k]`` (n_k, 2) the ideal (undistorted)
    pixels of the blobs of marker k's colour. A wand images as collinear points whose spacing
    ratios match the offsets' up to perspective (``ratio_tol``): every
    combination is tried, the one with the smallest line distance that passes both tests is
    returned as (M, 2), None when none or two different ones pass (ambiguous)."""
    s = np.asarray(offsets, float)
    want = (s - s[0]) / (s[-1] - s[0])
    best: tuple[float, Array] | None = None
    ambiguous = False
    if any(len(c) == 0 for c in cands) or np.prod([len(c) for c in cands]) > 4096:
        return None
    for combo in product(*[range(len(c)) for c in cands]):
        P = np.array([cands[k][i] for k, i in enumerate(combo)])
        d = P[-1] - P[0]
        L = np.linalg.norm(d)
        if L < 6.0:
            continue
        u = d / L
        rel = P - P[0]
        along = rel @ u / L
        off = np.abs(rel @ np.array([-u[1], u[0]]))
        if off.max() > line_tol_px or np.abs(along - want).max() > ratio_tol:
            continue
        score = float(off.max())
        if best is not None:
            ambiguous = ambiguous or np.abs(best[1] - P).max() > 3.0
            if score >= best[0]:
                continue
        best = (score, P)
    if best is None or ambiguous:
        return None
    return best[1]


def rigid_align(A: Array, B: Array) -> tuple[Array, Array]:
    """R (3, 3), t (3,) minimising sum |R a_i + t - b_i|^2 over point sets A, B (N, 3) (Kabsch /
    Umeyama without scale)."""
    ca, cb = A.mean(0), B.mean(0)
    H = (A - ca).T @ (B - cb)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca


def align_poses(T_est: Array, T_ref: Array) -> Array:
    """The rigid transform G (4, 4) that best maps a set of camera poses ``T_est`` (N, 4, 4) onto
    ``T_ref`` (the gauge-free comparison of two calibrations): fitted on the camera centres and
    points 1 m along each camera's axes, so it is defined for two cameras too."""
    def pts(T: Array) -> Array:
        return np.concatenate([T[:, :3, 3]] + [T[:, :3, 3] + T[:, :3, k] for k in range(3)])

    R, t = rigid_align(pts(T_est), pts(T_ref))
    G = np.eye(4)
    G[:3, :3], G[:3, 3] = R, t
    return G


def ground_frame(placements: list[Array], marker_radius: float) -> Array:
    """``T_world_cal`` (4, 4) from the wand laid on the floor: ``placements`` [(M, 3), ...] its
    marker centres (in ``cal``, in offset order) in the order it was laid: along the world x axis
    with marker 0 over the origin, along y from the origin, and optionally along x and along y
    further out (the L's arms extended: ``sim.trajectory.WandTrajectory``). z: the normal of the
    plane through all the centres, on the side where y turns anticlockwise from x; x: the
    direction of the line fitted through the x-placements' centres, in that plane; origin: marker 0
    of the first placement, moved down onto the floor by the marker radius."""
    C = np.concatenate(placements)
    c = C.mean(0)
    _, _, Vt = np.linalg.svd(C - c)
    z = Vt[2]
    X = np.concatenate(placements[0::2])
    Y = np.concatenate(placements[1::2])
    _, _, Vx = np.linalg.svd(X - X.mean(0))
    dx = Vx[0] if np.dot(Vx[0], X[-1] - X[0]) > 0 else -Vx[0]
    dy = Y[-1] - Y[0]
    if np.dot(np.cross(dx, dy), z) < 0:
        z = -z
    x = dx - np.dot(dx, z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    p0 = placements[0][0]
    o = p0 - np.dot(p0 - c, z) * z - marker_radius * z  # marker 0's foot on the fitted plane
    R_cal_world = np.column_stack([x, y, z])
    T = np.eye(4)
    T[:3, :3] = R_cal_world.T
    T[:3, 3] = -R_cal_world.T @ o
    return T


def wand_lengths(P: Array) -> Array:
    """(F, M-1) distances from marker 0 to each other marker, for wand points P (F, M, 3)."""
    return np.linalg.norm(P[:, 1:] - P[:, :1], axis=2)


def static_segments(t_s: Array, centre: Array, still_m: float | None = None, min_s: float = 1.0
                    ) -> list[tuple[int, int]]:
    """Index ranges [i0, i1) over which the wand's centre (F, 3) stays within ``still_m`` of the
    range's median for at least ``min_s`` (times t_s (F,) sorted): the placements on the floor.
    ``still_m`` None: from the data, 2 mm or three times the triangulation's own jitter, whichever
    is larger (the 5th percentile of the frame-to-frame steps, which the still frames make; on
    lab_realistic.toml the still wand's centre jitters by 1-6 mm, and a fixed 2 mm found one
    placement of four)."""
    n = len(t_s)
    if still_m is None:
        steps = np.linalg.norm(np.diff(centre, axis=0), axis=1)
        steps = steps[np.isfinite(steps)]
        still_m = max(0.002, 3.0 * float(np.percentile(steps, 5))) if len(steps) else 0.002
    out, i = [], 0
    while i < n:
        j = i + 1
        while j < n and np.linalg.norm(centre[j] - np.median(centre[i:j], axis=0)) < still_m:
            j += 1
        if t_s[j - 1] - t_s[i] >= min_s:
            out.append((i, j))
            i = j
        else:
            i += 1
    return out
