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
