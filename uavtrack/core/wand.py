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


def ground_frame(placements: list[Array], marker_radius: float, up: Array) -> Array | None:
    """``T_world_cal`` (4, 4) from the wand laid on the floor: ``placements`` [(M, 3), ...] its
    marker centres (in ``cal``, in offset order), each along the world x or y axis from the origin
    or further out along it (``sim.trajectory.WandTrajectory`` lays it along x with marker 0 over
    the origin, along y from the origin, then along x from (1.5, 0) and along y from (0, 1.5)); any
    of them may be missing and their order does not matter. ``up`` (3,): a direction that points
    from the floor to the cameras (cal).

    The placements are labelled by geometry, not by order (a missed first placement used to make
    the second the x axis: the world 180 deg off): z is the normal of the plane through all the
    centres, on the cameras' side; each placement's direction runs from marker 0 to marker M-1
    (away from the origin); the directions fall into two perpendicular groups, and x is the one
    from which the other turns anticlockwise about z. The x and y axes are the lines fitted through
    each group's centres (in the plane; x exactly, y made perpendicular to it); the origin is marker
    0 of the placement laid from it along x (within 0.1 m of where the lines cross), else along y,
    else where the lines cross, moved down onto the floor by the marker radius (onto the plane
    first). None: fewer than one placement
    along each axis, or the placements not at right angles."""
    C = np.concatenate(placements)
    c = C.mean(0)
    _, _, Vt = np.linalg.svd(C - c)
    z = Vt[2] if np.dot(Vt[2], up) > 0 else -Vt[2]
    dirs = [(P[-1] - P[0]) - np.dot(P[-1] - P[0], z) * z for P in placements]
    dirs = [d / np.linalg.norm(d) for d in dirs]
    a = [i for i in range(len(dirs)) if np.dot(dirs[i], dirs[0]) > 0.7]  # along the first one
    b = [i for i in range(len(dirs)) if abs(np.dot(dirs[i], dirs[0])) < 0.3]  # at right angles to it
    if not a or not b or len(a) + len(b) != len(dirs) or any(np.dot(dirs[i], dirs[b[0]]) < 0.7 for i in b):
        return None
    if np.dot(np.cross(dirs[a[0]], dirs[b[0]]), z) < 0:  # the first one is y: swap
        a, b = b, a

    def line(idx: list[int]) -> tuple[Array, Array]:
        P = np.concatenate([placements[i] for i in idx])
        m = P.mean(0)
        d = np.linalg.svd(P - m)[2][0]
        d = d - np.dot(d, z) * z
        d /= np.linalg.norm(d)
        return m, d if np.dot(d, dirs[idx[0]]) > 0 else -d

    (mx, x), (my, dy) = line(a), line(b)
    y = np.cross(z, x)
    # the origin: the point of the x line closest to the y line (both in the plane: where they cross)
    w = mx - my
    den = 1.0 - np.dot(x, dy) ** 2
    s_x = (np.dot(x, dy) * np.dot(dy, w) - np.dot(x, w)) / den
    p0 = mx + s_x * x
    # a placement laid from the origin has marker 0 over it: measured there, not extrapolated (the
    # x axis' first: averaged with the y one's, the origin came out 0.2-0.3 mm worse on all three
    # seeds of benchmarks/calibration.py)
    at0 = [placements[i][0] for i in a + b if np.linalg.norm(placements[i][0] - p0) < 0.1]
    if at0:
        p0 = at0[0]
    o = p0 - np.dot(p0 - c, z) * z - marker_radius * z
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
