"""OpenCV calls that are not image primitives: JPEG decoding, PnP, and (odometry) KLT/homography.

Every function returns ``None`` (or an empty result) instead of raising on bad data, so a corrupt
frame costs a diagnostic, not the stage.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray


def decode_jpeg(data: bytes, grey: bool = False) -> NDArray[np.uint8] | None:
    """Decode a JPEG (BGR, or grey); None for empty, truncated or corrupt data."""
    if not data:
        return None
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR)
    except cv2.error:
        return None
    if img is None or img.size == 0:
        return None
    return img


def pnp_ransac(X_body: NDArray, xy: NDArray, reproj_threshold: float = 0.01) -> tuple[NDArray, NDArray] | None:
    """``T_cam_body`` candidates from body points (N, 3) and normalised observations (N, 2).

    N >= 4: EPnP inside RANSAC (OpenCV), refined by Levenberg-Marquardt on the inliers; returns
    (R_cam_body, t_cam_body). N == 3: use :func:`p3p` (up to four solutions).
    """
    if len(X_body) < 4:
        return None
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        X_body.astype(np.float64), xy.astype(np.float64).reshape(-1, 1, 2), np.eye(3), None,
        flags=cv2.SOLVEPNP_EPNP, reprojectionError=reproj_threshold, iterationsCount=50, confidence=0.999)
    if not ok or inl is None or len(inl) < 4:
        return None
    idx = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(X_body[idx].astype(np.float64), xy[idx].reshape(-1, 1, 2).astype(np.float64),
                                      np.eye(3), None, rvec, tvec)
    return cv2.Rodrigues(rvec)[0], tvec.ravel()


def p3p(X_body: NDArray, xy: NDArray) -> list[tuple[NDArray, NDArray]]:
    """All P3P solutions (R_cam_body, t_cam_body) for exactly 3 points (Gao et al. 2003 via OpenCV)."""
    try:
        n, rvecs, tvecs = cv2.solveP3P(X_body.astype(np.float64), xy.reshape(-1, 1, 2).astype(np.float64),
                                       np.eye(3), None, flags=cv2.SOLVEPNP_P3P)
    except cv2.error:
        return []
    return [(cv2.Rodrigues(r)[0], t.ravel()) for r, t in zip(rvecs, tvecs)]


def detect_corners(grey: NDArray[np.uint8], max_corners: int, min_distance: float,
                   mask: NDArray[np.uint8] | None = None, quality: float = 0.002) -> NDArray[np.float32]:
    """Shi-Tomasi corners (N, 2) float32, refined to sub-pixel. ``quality``: the smallest corner
    response kept, relative to the strongest; low, so that a few strong corners (the landing pad's
    letter) do not suppress the faint texture around them."""
    pts = cv2.goodFeaturesToTrack(grey, maxCorners=max_corners, qualityLevel=quality, minDistance=min_distance,
                                  mask=mask, blockSize=7)
    if pts is None:
        return np.zeros((0, 2), np.float32)
    cv2.cornerSubPix(grey, pts, (4, 4), (-1, -1), (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.01))
    return pts.reshape(-1, 2)


KLT_WIN = (15, 15)
KLT_LEVELS = 3
KLT_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)


def track_klt(prev: NDArray[np.uint8], cur: NDArray[np.uint8], pts: NDArray[np.float32], fb_threshold: float = 0.5,
              guess: NDArray[np.float32] | None = None, levels: int = KLT_LEVELS
              ) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Pyramidal Lucas-Kanade (Bouguet) from prev to cur with a forward-backward check.

    ``guess`` (N, 2): predicted positions in cur; the search starts there, so a good prediction
    needs fewer pyramid ``levels`` (each level costs a full-image pyramid and gradient build).
    The backward track starts from the original points and runs on the full-resolution level
    only: a wrong forward track still fails the check, since the backward search converges on
    the prev-image position that matches the forward result, not on the start point.
    Returns the tracked points (N, 2) and a mask (N,) of tracks that survived both directions
    within ``fb_threshold`` px.
    """
    if len(pts) == 0:
        return pts, np.zeros(0, bool)
    p0 = pts.reshape(-1, 1, 2).astype(np.float32)
    if guess is not None:
        p1 = guess.reshape(-1, 1, 2).astype(np.float32).copy()
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, p1, winSize=KLT_WIN, maxLevel=levels, criteria=KLT_CRITERIA,
                                              flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    else:
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, None, winSize=KLT_WIN, maxLevel=levels, criteria=KLT_CRITERIA)
    p0r, st2, _ = cv2.calcOpticalFlowPyrLK(cur, prev, p1, p0.copy(), winSize=KLT_WIN, maxLevel=0, criteria=KLT_CRITERIA,
                                           flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    fb = np.linalg.norm((p0 - p0r).reshape(-1, 2), axis=1)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < fb_threshold)
    return p1.reshape(-1, 2), ok


def align_through_warp(ref: NDArray[np.uint8], cur: NDArray[np.uint8], pts_ref: NDArray[np.float32],
                       H: NDArray) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Positions in cur of ``pts_ref`` (N, 2), by Lucas-Kanade of ref against cur warped into ref's
    frame by H (ref -> cur, pixels), starting at the points themselves (full resolution only),
    mapped back through H. Returns the positions and the status mask."""
    if len(pts_ref) == 0:
        return pts_ref, np.zeros(0, bool)
    h, w = ref.shape[:2]
    warped = cv2.warpPerspective(cur, H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                 borderMode=cv2.BORDER_REPLICATE)
    p0 = pts_ref.reshape(-1, 1, 2).astype(np.float32)
    q, st, _ = cv2.calcOpticalFlowPyrLK(ref, warped, p0, p0.copy(), winSize=KLT_WIN, maxLevel=0, criteria=KLT_CRITERIA,
                                        flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    return apply_homography(H, q.reshape(-1, 2)), st.ravel() == 1


def fit_homography_lsq(p0: NDArray, p1: NDArray) -> NDArray | None:
    """Least-squares homography p1 ~ H p0 (pixels, no outlier rejection: for prediction only)."""
    if len(p0) < 8:
        return None
    try:
        H, _ = cv2.findHomography(p0.astype(np.float64), p1.astype(np.float64), 0)
    except cv2.error:
        return None
    return H if H is not None and np.all(np.isfinite(H)) else None


def apply_homography(H: NDArray, pts: NDArray) -> NDArray[np.float32]:
    """Points (N, 2) mapped by H (3, 3)."""
    return cv2.perspectiveTransform(pts.reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 2).astype(np.float32)


def find_homography(x1: NDArray, x2: NDArray, threshold: float) -> tuple[NDArray | None, NDArray[np.bool_]]:
    """Robust homography x2 ~ H x1 on normalised points (USAC MAGSAC++, LM-refined on the inliers);
    ``threshold`` in the points' units. Returns (H or None, inlier mask).

    The points are scaled so the threshold is 1 unit before OpenCV sees them: MAGSAC++ on raw
    normalised coordinates (threshold ~2e-3) returns wrong models on well-conditioned data
    (`python -m benchmarks.odometry_checks --only magsac`, blurred `aggressive` frames: 45-105 of
    125-131 inliers at 0.5-1.3 px median residual, where the scaled points keep 123-130 at 0.23 px)."""
    if len(x1) < 8:
        return None, np.zeros(len(x1), bool)
    s = 1.0 / threshold
    try:
        Hs, mask = cv2.findHomography(x1.astype(np.float64) * s, x2.astype(np.float64) * s, cv2.USAC_MAGSAC, 1.0,
                                      maxIters=500, confidence=0.999)
    except cv2.error:
        return None, np.zeros(len(x1), bool)
    if Hs is None or mask is None:
        return None, np.zeros(len(x1), bool)
    H = np.diag([1.0 / s, 1.0 / s, 1.0]) @ Hs @ np.diag([s, s, 1.0])
    return H, mask.ravel().astype(bool)


def bayer_rggb_to_bgr(mosaic: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Demosaic an RGGB Bayer image (H, W) to BGR (H, W, 3). OpenCV names Bayer patterns by the
    second row's first two pixels, so ROS's ``bayer_rggb8`` is its ``BayerBG`` (as cv_bridge maps it)."""
    return cv2.cvtColor(mosaic, cv2.COLOR_BayerBG2BGR)


def encode_png(img: NDArray[np.uint8], level: int = 1) -> bytes:
    """Lossless PNG of an 8-bit image (compression ``level`` 0-9; 1 is fast)."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img), [cv2.IMWRITE_PNG_COMPRESSION, level])
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


_ARUCO_DETECTORS: dict[str, object] = {}


def detect_aruco(grey: NDArray[np.uint8], dictionary: str) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """ArUco markers of ``dictionary`` (an OpenCV name, e.g. "DICT_4X4_50") in a grey image:
    ids (N,) and corners (N, 4, 2) [px, distorted image], each refined to sub-pixel on the image
    gradient (CORNER_REFINE_SUBPIX; Garrido-Jurado et al., "Automatic generation and detection of
    highly reliable fiducial markers under occlusion", Pattern Recognition 2014)."""
    det = _ARUCO_DETECTORS.get(dictionary)
    if det is None:
        p = cv2.aruco.DetectorParameters()
        p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        p.cornerRefinementWinSize = 4
        p.cornerRefinementMinAccuracy = 0.01
        p.minMarkerPerimeterRate = 0.03  # markers down to ~12 px across (a 13 cm marker at 4 m)
        det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)), p)
        _ARUCO_DETECTORS[dictionary] = det
    corners, ids, _ = det.detectMarkers(grey)  # type: ignore[attr-defined]
    if ids is None or len(ids) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 4, 2))
    return ids.ravel().astype(np.int64), np.array([c.reshape(4, 2) for c in corners], np.float64)


def pnp_planar(X_pad: NDArray, xy: NDArray, reproj_threshold: float) -> tuple[NDArray, NDArray, NDArray] | None:
    """``T_cam_pad`` of a planar target (points with z = 0 in the pad frame, (N, 3)) from
    normalised observations (N, 2): RANSAC over P3P samples (Ke & Roumeliotis' AP3P) for the
    inliers, IPPE on them (Collins & Bartoli, "Infinitesimal plane-based pose estimation", IJCV
    2014: the planar pose without P3P's ambiguities), then Levenberg-Marquardt. Fewer than 8
    points (one marker): IPPE on all. Every inlier must reproject within ``reproj_threshold``
    (normalised units). Returns (R_cam_pad, t_cam_pad, inlier mask (N,)) or None."""
    if len(X_pad) < 4:
        return None
    X = X_pad.astype(np.float64)
    x = xy.astype(np.float64).reshape(-1, 1, 2)
    mask = np.ones(len(X), bool)
    if len(X) >= 8:
        try:
            ok, _, _, inl = cv2.solvePnPRansac(X, x, np.eye(3), None, flags=cv2.SOLVEPNP_AP3P,
                                               reprojectionError=reproj_threshold, iterationsCount=80,
                                               confidence=0.999)
        except cv2.error:
            ok, inl = False, None
        if ok and inl is not None and len(inl) >= 4:
            mask[:] = False
            mask[inl.ravel()] = True
    try:
        ok, rvec, tvec = cv2.solvePnP(X[mask], x[mask], np.eye(3), None, flags=cv2.SOLVEPNP_IPPE)
    except cv2.error:
        return None
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(X[mask], x[mask], np.eye(3), None, rvec, tvec)
    R = cv2.Rodrigues(rvec)[0]
    Xc = X @ R.T + tvec.ravel()
    if np.any(Xc[mask, 2] <= 0):
        return None
    res = np.linalg.norm(Xc[:, :2] / Xc[:, 2:3] - xy, axis=1)
    mask &= res <= reproj_threshold
    if mask.sum() < 4:
        return None
    return R, tvec.ravel(), mask


def essential_pose(x1: NDArray, x2: NDArray, threshold: float) -> tuple[NDArray, NDArray, NDArray[np.bool_]] | None:
    """The relative pose of two calibrated views from normalised image points x1, x2 (N, 2): R (3,
    3), t (3,) unit length, with X2 = R X1 + t (camera 1 to camera 2), and the inlier mask (N,);
    RANSAC on the essential matrix (Nister's five-point solver) with ``threshold`` in normalised
    units, the chirality check of ``cv2.recoverPose``. None when too few points or no solution."""
    if len(x1) < 8:
        return None
    a, b = np.ascontiguousarray(x1, np.float64), np.ascontiguousarray(x2, np.float64)
    E, mask = cv2.findEssentialMat(a, b, np.eye(3), method=cv2.RANSAC, prob=0.9999, threshold=threshold)
    if E is None or E.shape != (3, 3):
        return None
    n, R, t, mask2 = cv2.recoverPose(E, a, b, np.eye(3), mask=mask)
    if n < 8:
        return None
    return R, t.ravel() / max(float(np.linalg.norm(t)), 1e-12), mask2.ravel() > 0
