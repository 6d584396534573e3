"""Colour-blob detection with sub-pixel, coverage-weighted centroids.

Segmentation: per marker colour, a box in OpenCV HSV (from the rig file; the V floor is low and
S is a ratio, so it tolerates exposure changes), then connected components with area and shape
filters.

Centroid: image moments over the blob and a one-pixel fringe, weighted per pixel by the
*coverage* alpha of the marker estimated from the pixel's colour. Each pixel is modelled as
``p = a_s * albedo + (1 - alpha) * b`` (b: local background, median of a ring around the blob),
so ``d = p - b = a_s * albedo - alpha * b`` is linear in (a_s, alpha) and solved by least squares
with a 2x3 pseudo-inverse. ``a_s = alpha * shade * gain`` absorbs shading and exposure, so the
weights are free of the bias that brightness weighting has on a shaded sphere (brighter on top);
the moments are otherwise the classic intensity-weighted ones (Chiorboli & Vecchi, "Comments on
'Design of fiducials for accurate registration using machine vision'", IEEE PAMI 1993).
The centroid covariance is propagated from the per-pixel alpha noise.

Everything here takes arrays and returns arrays; the only OpenCV calls are colour conversion,
``inRange`` and connected components (image primitives, no I/O).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass(frozen=True)
class ColourSpec:
    name: str
    albedo_bgr: Array  # (3,)
    hsv_min: Array  # (3,)
    hsv_max: Array  # (3,)


@dataclass(frozen=True)
class Blob:
    """One detected blob in distorted pixel coordinates (pixel centres at integers)."""

    colour: str
    uv: Array  # (2,) centroid [px]
    cov: Array  # (2, 2) centroid covariance [px^2]
    area: float  # sum of coverage weights [px]
    n_pixels: int  # pixels in the segmentation mask
    radius: float  # equivalent radius sqrt(area / pi) [px]


def colour_mask(hsv: NDArray[np.uint8], c: ColourSpec) -> NDArray[np.uint8]:
    """Binary mask (H, W) of pixels inside the colour's HSV box (hue wraps when min > max)."""
    lo, hi = c.hsv_min.astype(np.uint8), c.hsv_max.astype(np.uint8)
    if lo[0] <= hi[0]:
        return cv2.inRange(hsv, lo, hi)
    a = cv2.inRange(hsv, lo, np.array([179, hi[1], hi[2]], np.uint8))
    b = cv2.inRange(hsv, np.array([0, lo[1], lo[2]], np.uint8), hi)
    return cv2.bitwise_or(a, b)


def coverage_weights(patch_bgr: NDArray, albedo_bgr: Array, bg_bgr: Array,
                     shade_range: tuple[float, float] = (0.2, 2.5)) -> tuple[NDArray, float]:
    """Per-pixel coverage alpha (h, w) of a marker over a background, and the alpha noise
    per unit pixel noise (for the covariance). Pixels whose implied shade a_s / alpha is
    implausible (dark grey body, other colours) get weight 0."""
    a, b = albedo_bgr, -bg_bgr  # d = a_s * a + alpha * b
    aa, ab, bb = a @ a, a @ b, b @ b
    det = aa * bb - ab * ab
    if det <= 1e-9 * aa * bb:  # background colour parallel to the marker's: no coverage signal
        return np.zeros(patch_bgr.shape[:2]), np.inf
    pinv = np.array([bb * a - ab * b, aa * b - ab * a]) / det  # (2, 3) = (A^T A)^-1 A^T
    d = patch_bgr - bg_bgr  # float64 by promotion
    a_s = d @ pinv[0]
    alpha = d @ pinv[1]
    # implied shade a_s / alpha outside the plausible range, written without a division
    bad = (alpha > 0.15) & ((a_s < shade_range[0] * alpha) | (a_s > shade_range[1] * alpha))
    w = np.clip(alpha, 0.0, 1.0)
    w[bad] = 0.0
    return w, float(np.sqrt(pinv[1] @ pinv[1]))


def refine_centroid(img_bgr: NDArray[np.uint8], mask_local: NDArray[np.bool_], X0: int, Y0: int,
                    colour: ColourSpec, noise_sigma: float = 2.0, ring: int = 3) -> Blob | None:
    """Coverage-weighted centroid of one blob.

    ``mask_local`` (h, w) marks the blob's segmented pixels in the box starting at (X0, Y0), which
    should extend one pixel beyond the blob on every side (for the anti-aliased fringe). The
    background is the median of a ``ring``-pixel frame around that box.
    """
    H, W = img_bgr.shape[:2]
    h, w_ = mask_local.shape
    X1, Y1 = X0 + w_, Y0 + h
    oX0, oY0, oX1, oY1 = max(X0 - ring, 0), max(Y0 - ring, 0), min(X1 + ring, W), min(Y1 + ring, H)
    outer = img_bgr[oY0:oY1, oX0:oX1]
    iy0, ix0 = Y0 - oY0, X0 - oX0
    frame = np.ones(outer.shape[:2], bool)
    frame[iy0:iy0 + h, ix0:ix0 + w_] = False
    ring_px = outer[frame]
    if len(ring_px) < 4:
        return None
    k = len(ring_px) // 2
    bg = np.partition(ring_px, k, axis=0)[k].astype(np.float64)  # per-channel (upper) median
    patch = outer[iy0:iy0 + h, ix0:ix0 + w_]
    support = cv2.dilate(mask_local.view(np.uint8), _K3)
    w, k = coverage_weights(patch, colour.albedo_bgr, bg)
    w *= support
    s = float(w.sum())
    if s < 0.5 or not np.isfinite(k):
        return None
    xs = np.arange(X0, X1, dtype=np.float64)
    ys = np.arange(Y0, Y1, dtype=np.float64)
    u = float(w.sum(0) @ xs) / s
    v = float(w.sum(1) @ ys) / s
    # covariance: alpha noise sigma_a = k * noise_sigma per pixel, independent pixels in the support
    m = (w > 0).astype(np.float64)
    dx, dy = xs - u, ys - v
    c = (k * noise_sigma / s) ** 2
    cxy = float(dy @ m @ dx)
    cov = np.array([[c * float(m.sum(0) @ (dx * dx)) + FLOOR2, c * cxy],
                    [c * cxy, c * float(m.sum(1) @ (dy * dy)) + FLOOR2]])
    return Blob(colour.name, np.array([u, v]), cov, s, int(np.count_nonzero(mask_local)), float(np.sqrt(s / np.pi)))


_K3 = np.ones((3, 3), np.uint8)
# Error the alpha-noise model does not see (JPEG, background structure under the fringe, lens):
# the measured centroid error on the default rig is 0.06-0.07 px per axis RMS for whole markers
# (benchmarks/rig_tracking.py, centroid_noise_px_per_axis); the floor is set a little above it.
CENTROID_FLOOR_PX = 0.09
FLOOR2 = CENTROID_FLOOR_PX**2


def detect_blobs(img_bgr: NDArray[np.uint8], colours: list[ColourSpec], roi: tuple[int, int, int, int] | None = None,
                 min_area: int = 3, max_area: int = 2500, min_fill: float = 0.35, max_aspect: float = 2.5,
                 noise_sigma: float = 2.0) -> list[Blob]:
    """All blobs of the given colours in the image (or inside ``roi`` = (x0, y0, x1, y1)).

    Shape filter: mask area in [min_area, max_area] px, fill ratio area / bbox area >= min_fill,
    bbox aspect <= max_aspect (a sphere images as a near-circle; tape and cables do not).
    """
    H, W = img_bgr.shape[:2]
    if roi is None:
        ox, oy, sub = 0, 0, img_bgr
    else:
        x0, y0, x1, y1 = max(roi[0], 0), max(roi[1], 0), min(roi[2], W), min(roi[3], H)
        if x1 - x0 < 3 or y1 - y0 < 3:
            return []
        ox, oy, sub = x0, y0, img_bgr[y0:y1, x0:x1]
    hsv = cv2.cvtColor(sub, cv2.COLOR_BGR2HSV)
    blobs: list[Blob] = []
    # one labelling for all colours: the colour boxes are disjoint, so a class image
    # (0 = none, i + 1 = colour i) separates them; components are split by class below
    cls = np.zeros(hsv.shape[:2], np.uint8)
    for i, c in enumerate(colours):
        cls[colour_mask(hsv, c) > 0] = i + 1
    n, labels, stats, _ = cv2.connectedComponentsWithStats((cls > 0).view(np.uint8), connectivity=8)
    def shape_ok(area: int, bw: int, bh: int) -> bool:
        return (min_area <= area <= max_area and area / float(bw * bh) >= min_fill
                and max(bw, bh) / max(min(bw, bh), 1) <= max_aspect)

    for j in range(1, n):
        bx, by, bw, bh, area = stats[j]
        if area < min_area or area > max_area * len(colours):
            continue
        X0, Y0 = max(bx - 1, 0), max(by - 1, 0)
        X1, Y1 = min(bx + bw + 1, sub.shape[1]), min(by + bh + 1, sub.shape[0])
        comp = labels[Y0:Y1, X0:X1] == j
        cl = cls[Y0:Y1, X0:X1]
        ids = np.bincount(cl[comp], minlength=len(colours) + 1)[1:]
        single = np.count_nonzero(ids) == 1
        for i in np.nonzero(ids)[0]:  # usually one colour per component
            if single:
                m = comp
                if not shape_ok(int(area), int(bw), int(bh)):
                    continue
            else:  # touching blobs of different colours: judge each colour's part on its own
                m = comp & (cl == i + 1)
                ys, xs = np.nonzero(m)
                if not shape_ok(len(xs), int(np.ptp(xs)) + 1, int(np.ptp(ys)) + 1):
                    continue
            b = refine_centroid(sub, m, X0, Y0, colours[i], noise_sigma)
            if b is not None:
                blobs.append(Blob(b.colour, b.uv + (ox, oy), b.cov, b.area, b.n_pixels, b.radius))
    return blobs


def detect_blobs_coarse_to_fine(img_bgr: NDArray[np.uint8], colours: list[ColourSpec], noise_sigma: float = 2.0,
                                pad: int = 5, **kw) -> list[Blob]:
    """Full-frame search at half resolution, then :func:`detect_blobs` at full resolution only in
    boxes around the candidates (about 4x less work than a full-resolution search)."""
    small = cv2.resize(img_bgr, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    hsv = cv2.cvtColor(small, cv2.COLOR_BGR2HSV)
    out: list[Blob] = []
    for c in colours:
        # a looser saturation floor at half resolution: small blobs are diluted by the averaging
        loose = ColourSpec(c.name, c.albedo_bgr, c.hsv_min * np.array([1.0, 0.7, 0.7]), c.hsv_max)
        mask = colour_mask(hsv, loose)
        n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        for i in range(1, n):
            bx, by, bw, bh, area = stats[i]
            if area > kw.get("max_area", 2500) // 4 + 4:
                continue
            roi = (2 * bx - pad, 2 * by - pad, 2 * (bx + bw) + pad, 2 * (by + bh) + pad)
            out += detect_blobs(img_bgr, [c], roi=roi, noise_sigma=noise_sigma, **kw)
    # boxes of neighbouring candidates can overlap: keep one blob per location
    uniq: list[Blob] = []
    for b in out:
        if not any(u.colour == b.colour and np.linalg.norm(u.uv - b.uv) < 1.0 for u in uniq):
            uniq.append(b)
    return uniq
