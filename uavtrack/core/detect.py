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
The coverage model mixes in linear light when the camera's images are sRGB-encoded (its
``gamma``: the detector undoes the curve first), and coverage 1 goes to the mask's holes, to
too-bright pixels inside it (a specular highlight is desaturated: it leaves the colour box or
the shade range) and to interior pixels the model does not call partly covered.
The centroid covariance is propagated from the per-pixel alpha noise of the fringe; the tracker
scales it by each camera's variance factor from its residuals (``core/noise.py``).

Two steps: :func:`segment_blobs` finds the candidates of one region, :func:`refine_segments`
computes the centroids of any number of regions' candidates in one array batch (the tracker
refines all three cameras' ROIs together: per-call overhead, not arithmetic, dominates at a few
blobs per camera). :func:`refine_centroid` is the same computation for one blob, kept as the
readable reference the batch is tested against.

Everything here takes arrays and returns arrays; the only OpenCV calls are colour conversion,
``inRange``, connected components, a 3x3 dilation and a flood fill (image primitives, no I/O).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage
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


SHADE_RANGE = (0.2, 2.5)  # plausible implied shade a_s / alpha of a marker pixel


def colour_mask(hsv: NDArray[np.uint8], c: ColourSpec) -> NDArray[np.uint8]:
    """Binary mask (H, W) of pixels inside the colour's HSV box (hue wraps when min > max)."""
    lo, hi = c.hsv_min.astype(np.uint8), c.hsv_max.astype(np.uint8)
    if lo[0] <= hi[0]:
        return cv2.inRange(hsv, lo, hi)
    a = cv2.inRange(hsv, lo, np.array([179, hi[1], hi[2]], np.uint8))
    b = cv2.inRange(hsv, np.array([0, lo[1], lo[2]], np.uint8), hi)
    return cv2.bitwise_or(a, b)


def colour_coverage(patch_bgr: NDArray, albedo_bgr: Array, bg_bgr: Array,
                    shade_range: tuple[float, float] = SHADE_RANGE, with_shade: bool = False) -> tuple:
    """The colour model's coverage: per-pixel alpha (h, w) (unclipped); the pixels whose implied
    shade a_s / alpha is implausible (h, w) bool (dark grey body, other colours, highlights); of
    those, the too bright ones (h, w) bool (a specular highlight); and the alpha noise per unit
    pixel noise (inf when the background's colour is the marker's); ``with_shade``: also a_s (h, w),
    the marker's light in each pixel (alpha x shade x gain). ``bg_bgr``: (3,) one background colour,
    or (h, w, 3) one per pixel (a static camera's background model)."""
    if np.ndim(bg_bgr) == 3:  # a background per pixel (h, w, 3): the same model pixel by pixel
        a, b = albedo_bgr, -np.asarray(bg_bgr, np.float64)
        aa, ab, bb = a @ a, b @ a, np.einsum("ijk,ijk->ij", b, b)
        det = aa * bb - ab * ab
        flat = det <= 1e-9 * aa * bb
        det = np.where(flat, np.inf, det)
        p0 = (bb[..., None] * a - ab[..., None] * b) / det[..., None]
        p1 = (aa * b - ab[..., None] * a) / det[..., None]
        d = patch_bgr - bg_bgr
        a_s, alpha = np.einsum("ijk,ijk->ij", d, p0), np.einsum("ijk,ijk->ij", d, p1)
        noise_k = float(np.median(np.sqrt(np.einsum("ijk,ijk->ij", p1, p1))[~flat])) if np.any(~flat) else np.inf
    else:
        a, b = albedo_bgr, -bg_bgr  # d = a_s * a + alpha * b
        aa, ab, bb = a @ a, a @ b, b @ b
        det = aa * bb - ab * ab
        if det <= 1e-9 * aa * bb:  # background colour parallel to the marker's: no coverage signal
            z = np.zeros(patch_bgr.shape[:2])
            return z, np.ones(z.shape, bool), np.zeros(z.shape, bool), np.inf
        pinv = np.array([bb * a - ab * b, aa * b - ab * a]) / det  # (2, 3) = (A^T A)^-1 A^T
        d = patch_bgr - bg_bgr  # float64 by promotion
        a_s = d @ pinv[0]
        alpha = d @ pinv[1]
        flat = False
        noise_k = float(np.sqrt(pinv[1] @ pinv[1]))
    # implied shade a_s / alpha outside the plausible range, written without a division
    covered = alpha > 0.15
    bright = covered & (a_s > shade_range[1] * alpha)
    bad = bright | (covered & (a_s < shade_range[0] * alpha)) | flat
    if with_shade:
        return alpha, bad, bright, noise_k, a_s
    return alpha, bad, bright, noise_k


def refine_centroid(img_bgr: NDArray[np.uint8], mask_local: NDArray[np.bool_], X0: int, Y0: int,
                    colour: ColourSpec, noise_sigma: float = 2.0, ring: int = 3,
                    linear: NDArray | None = None, band: tuple[Array, float] | None = None,
                    background: NDArray[np.uint8] | None = None,
                    fringe: NDArray[np.bool_] | None = None) -> Blob | None:
    """Coverage-weighted centroid of one blob.

    ``mask_local`` (h, w) marks the blob's segmented pixels in the box starting at (X0, Y0), which
    should extend one pixel beyond the blob on every side (for the anti-aliased fringe). The
    background is the median of a ``ring``-pixel frame around that box. ``linear`` (256,): the
    camera's transfer curve inverted (8-bit code -> linear light), so that the coverage model
    mixes in linear light, as light does; None: the codes are taken as linear.

    Weights: each pixel of the mask (holes filled) dilated by one has its colour-model coverage
    (:func:`colour_coverage`), except that coverage 1 goes to the mask's holes and too-bright
    pixels (a specular highlight: desaturated, it falls out of the colour box or past the shade
    range) and to interior pixels that the colour model does not call partly covered.

    ``band`` = (d (2,) a unit direction, half-width [px]): a rod through the marker along ``d``
    (a calibration wand's stick). Where a dark rod leaves the sphere's outline, its fringe pixels
    mix marker and rod, not marker and background, and the colour model calls them covered: the
    centroid is pulled toward the rod (a wand's end markers inward, which shortens every image of
    the wand and makes a wand-calibrated rig too large). With ``band``, the pixels within the
    half-width of the line through the first centroid along ``d`` and within a pixel of the
    outline or past it take their coverage from the marker's own light instead of the contrast
    with the background (a rod adds little light): a_s over the shade of the outline at that
    pixel, from the sphere's shading fitted over its interior (linear in the normal: first-order
    spherical harmonics, Ramamoorthi & Hanrahan 2001), at both ends. The fit needs six interior
    pixels: a marker under ~3 px in radius keeps its pull. On synthetic shaded markers 4-10 px in
    radius (tests) a rod's pull of 0.025-0.042 px falls to 0.005-0.010 px.

    ``fringe`` (h, w): pixels beyond that one-pixel dilation that also take their coverage: the
    weak colour box's pixels near the blob that :func:`segment_blobs` gives a subsampled image.

    ``background`` (H, W, 3), the image a static camera sees without the marker (a per-pixel
    median over many frames): the coverage model then mixes each pixel with its own background
    instead of the ring's median, which is wrong wherever the marker lies over an edge of the
    scene (a wand laid still on a patterned floor: a bias that no averaging removes). Used only where
    the ring agrees with the model (median absolute difference within 3 noise sigmas and 4 grey
    levels: the light, the exposure or the scene has not changed).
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
    albedo = colour.albedo_bgr
    if background is not None:
        bouter = background[oY0:oY1, oX0:oX1]
        if np.median(np.abs(bouter[frame].astype(np.int16) - ring_px)) <= max(4.0, 3.0 * noise_sigma):
            bg = bouter[iy0:iy0 + h, ix0:ix0 + w_]
    if linear is not None:
        bg, patch, albedo = linear[bg.astype(np.intp)], linear[patch], np.interp(albedo, np.arange(256), linear)
    else:
        bg = bg.astype(np.float64)
    filled = fill_holes(mask_local)
    inner = interior(filled)
    support = cv2.dilate(filled.view(np.uint8), _K3).astype(bool)
    if fringe is not None:
        support |= fringe
    alpha, bad, bright, k, a_s = colour_coverage(patch, albedo, bg, with_shade=True)
    if not np.isfinite(k):
        return None
    w = np.where(bad, 0.0, np.clip(alpha, 0.0, 1.0)) * support
    w[(filled & (~mask_local | bright)) | (inner & (bad | (alpha > 0.5)))] = 1.0
    s = float(w.sum())
    if s < 0.5:
        return None
    xs = np.arange(X0, X1, dtype=np.float64)
    ys = np.arange(Y0, Y1, dtype=np.float64)
    u = float(w.sum(0) @ xs) / s
    v = float(w.sum(1) @ ys) / s
    if band is not None:
        d, hw = np.asarray(band[0], float), float(band[1])
        off = np.abs((xs[None, :] - u) * -d[1] + (ys[:, None] - v) * d[0])  # distance to the line [px]
        # the marker's shade as a sphere under smooth light (first-order spherical harmonics):
        # linear in its normal n = ((x - u) / R, (y - v) / R, sqrt(1 - r^2 / R^2)), fitted to the
        # interior's implied shade a_s / alpha, and taken on the outline (n_z = 0) at each band pixel
        R = np.sqrt(s / np.pi)
        nx, ny = np.broadcast_arrays((xs[None, :] - u) / R, (ys[:, None] - v) / R)
        rr = np.hypot(nx, ny)
        good = inner & ~bad & (alpha > 0.5)
        cut = (off < hw) & support & (rr > 1.0 - 1.0 / R)  # within a pixel of the outline, or past it
        if np.count_nonzero(good) >= 6 and np.any(cut):
            A = np.column_stack([np.ones(np.count_nonzero(good)), nx[good], ny[good],
                                 np.sqrt(np.clip(1.0 - rr[good] ** 2, 0.0, 1.0))])
            coef = np.linalg.lstsq(A, a_s[good] / alpha[good], rcond=None)[0]
            rim = np.maximum(rr, 1e-9)
            shade_rim = coef[0] + (coef[1] * nx + coef[2] * ny) / rim
            ok = cut & (shade_rim > 0.05 * coef[0])
            w[ok] = np.clip(a_s[ok] / shade_rim[ok], 0.0, 1.0)
        s = float(w.sum())
        if s < 0.5:
            return None
        u = float(w.sum(0) @ xs) / s
        v = float(w.sum(1) @ ys) / s
    # covariance: alpha noise sigma_a = k * noise_sigma per fringe pixel (0 < w < 1), independent
    m = ((w > 0) & (w < 1)).astype(np.float64)
    dx, dy = xs - u, ys - v
    c = (k * noise_sigma / s) ** 2
    cxy = float(dy @ m @ dx)
    cov = np.array([[c * float(m.sum(0) @ (dx * dx)) + FLOOR2, c * cxy],
                    [c * cxy, c * float(m.sum(1) @ (dy * dy)) + FLOOR2]])
    return Blob(colour.name, np.array([u, v]), cov, s, int(np.count_nonzero(mask_local)), float(np.sqrt(s / np.pi)))


def fill_holes(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """The mask with its holes filled: pixels not reachable from the box's border through
    unmasked pixels (4-connected). A specular highlight is desaturated and falls out of the
    colour box, leaving a hole inside the marker's disc."""
    h, w = mask.shape
    bg = np.ones((h + 2, w + 2), np.uint8)  # 1: not the blob (a frame of it around the box), 0: the blob
    bg[1:-1, 1:-1] = ~mask
    cv2.floodFill(bg, None, (0, 0), 2)  # 4-connected from the frame: what stays 1 is enclosed
    return mask | (bg[1:-1, 1:-1] == 1)


def interior(filled: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Pixels whose 8 neighbours are all in the (filled) mask: wholly covered by the marker,
    coverage 1 whatever their colour says (highlights, saturation, mixed chroma)."""
    return ndimage.binary_erosion(filled, _S3, border_value=0)


def _rowdot(x: Array, y: Array) -> Array:
    """Row-wise dot products (n,) of (n, 3) arrays, rounded as ``x[i] @ y[i]`` is."""
    return np.matmul(x[:, None, :], y[:, :, None])[:, 0, 0]


@dataclass
class Segments:
    """Candidate blobs of one searched region, before refinement (see :func:`segment_blobs`)."""

    sub: NDArray[np.uint8]  # (h, w, 3) the searched region of the image
    offset: tuple[int, int]  # the region's top-left corner in the image (x, y) [px]
    masks: list[NDArray[np.bool_]]  # per blob (h_i, w_i): its segmented pixels in its box
    corners: list[tuple[int, int]]  # per blob: its box's top-left corner (X0, Y0) in ``sub``
    colours: list[ColourSpec]  # per blob
    noise_sigma: float  # image noise [grey levels]
    linear: NDArray | None = None  # (256,) the camera's transfer curve inverted (code -> linear), None: linear
    fringes: list[NDArray[np.bool_]] | None = None  # per blob (h_i, w_i): its colour's weak box's pixels


def refine_segments(segs: list[Segments], ring: int = 3) -> list[list[Blob]]:
    """:func:`refine_centroid` for every candidate of several regions at once (same arithmetic).

    All boxes are padded to the largest one and the regions, each framed by ``ring`` pixels marked
    invalid, are stacked into one canvas, so the ring median, the fringe dilation, the coverage
    weights and the moments are array operations over the stack (n, h, w) instead of one Python
    call per blob. Returns, per region, its refined blobs in image coordinates (rejected ones left
    out).
    """
    n = sum(len(sg.masks) for sg in segs)
    if n == 0:
        return [[] for _ in segs]
    masks = [m for sg in segs for m in sg.masks]
    colours = [c for sg in segs for c in sg.colours]
    seg_of = np.repeat(np.arange(len(segs)), [len(sg.masks) for sg in segs])
    hs = np.array([m.shape[0] for m in masks])
    ws = np.array([m.shape[1] for m in masks])
    hm, wm = int(hs.max()), int(ws.max())
    r = ring
    hb, wb = hm + 2 * r, wm + 2 * r
    # one canvas: each region with r invalid pixels before it and room for the largest box after
    heights = [sg.sub.shape[0] + r + hb for sg in segs]
    row0 = np.concatenate([[0], np.cumsum(heights)[:-1]])
    pad = np.zeros((int(sum(heights)), max(sg.sub.shape[1] for sg in segs) + r + wb, 3), np.uint8)
    valid = np.zeros(pad.shape[:2], bool)
    for k, sg in enumerate(segs):
        h, w = sg.sub.shape[:2]
        pad[row0[k] + r:row0[k] + r + h, r:r + w] = sg.sub
        valid[row0[k] + r:row0[k] + r + h, r:r + w] = True
    X0 = np.array([c[0] for sg in segs for c in sg.corners])
    Y0 = np.array([c[1] for sg in segs for c in sg.corners])
    noise = np.array([sg.noise_sigma for sg in segs])[seg_of]
    rows = (row0[seg_of][:, None] + Y0[:, None] + np.arange(hb))[:, :, None]  # (n, hb, 1)
    cols = (X0[:, None] + np.arange(wb))[:, None, :]  # (n, 1, wb)
    outer = pad[rows, cols]  # (n, hb, wb, 3); the outer box of blob i starts at (X0 - r, Y0 - r)
    yy = np.arange(hb)[None, :, None]
    xx = np.arange(wb)[None, None, :]
    in_outer = (yy < (hs + 2 * r)[:, None, None]) & (xx < (ws + 2 * r)[:, None, None]) & valid[rows, cols]
    in_box = (yy >= r) & (xx >= r) & (yy < (hs + r)[:, None, None]) & (xx < (ws + r)[:, None, None])
    ring_m = in_outer & ~in_box  # (n, hb, wb)
    cnt = ring_m.sum((1, 2))
    # per-channel rank-(cnt // 2) element of the ring (the upper median), as np.partition takes it
    vals = np.where(ring_m[..., None], outer.astype(np.int16), np.int16(1024)).reshape(n, -1, 3)
    vals.sort(axis=1)
    bg = vals[np.arange(n), np.minimum(cnt // 2, vals.shape[1] - 1)].astype(np.float64)  # (n, 3)
    patch = outer[:, r:r + hm, r:r + wm]  # (n, hm, wm, 3)
    a = np.array([c.albedo_bgr for c in colours], np.float64)  # (n, 3)
    if any(sg.linear is not None for sg in segs):  # mix in linear light: one lookup table per region
        luts = np.stack([np.arange(256, dtype=np.float64) if sg.linear is None else np.asarray(sg.linear, np.float64)
                         for sg in segs])
        base = (seg_of * 256)[:, None]
        flat = luts.ravel()
        # a blob whose box fills its region has no ring (cnt 0, bg 1024): dropped below (keep)
        bg = flat[base + np.minimum(bg, 255).astype(np.intp)]
        patch = flat[base[:, :, None, None] + patch]
        a = np.stack([np.interp(a[i], np.arange(256), luts[seg_of[i]]) for i in range(n)])
    box = in_box[:, r:r + hm, r:r + wm]
    m = np.zeros((n, hm + 2, wm + 2), bool)
    holes = np.zeros((n, hm, wm), bool)  # the filled mask's pixels that the mask lacks
    for i, mk in enumerate(masks):
        f = fill_holes(mk)
        m[i, 1:1 + mk.shape[0], 1:1 + mk.shape[1]] = f
        holes[i, :mk.shape[0], :mk.shape[1]] = f & ~mk
    support = np.zeros((n, hm, wm), bool)  # 3x3 dilation inside the box (cv2.dilate's border)
    inner = np.ones((n, hm, wm), bool)  # 3x3 erosion (interior)
    for dy in range(3):
        for dx in range(3):
            support |= m[:, dy:dy + hm, dx:dx + wm]
            inner &= m[:, dy:dy + hm, dx:dx + wm]
    fringes = [f for sg in segs for f in (sg.fringes if sg.fringes is not None else [None] * len(sg.masks))]
    for i, f in enumerate(fringes):
        if f is not None:
            support[i, :f.shape[0], :f.shape[1]] |= f
    support &= box
    # coverage weights (colour_coverage, per blob)
    b = -bg
    aa, ab, bb = _rowdot(a, a), _rowdot(a, b), _rowdot(b, b)
    det = aa * bb - ab * ab
    ok = det > 1e-9 * aa * bb
    det_s = np.where(ok, det, 1.0)
    p0 = (bb[:, None] * a - ab[:, None] * b) / det_s[:, None]
    p1 = (aa[:, None] * b - ab[:, None] * a) / det_s[:, None]
    d = patch - bg[:, None, None, :]
    # matmul, as in colour_coverage: the shade gate compares quantised values that can tie exactly,
    # so the batch rounds the same way as the one-blob function
    a_s = np.matmul(d.reshape(n, -1, 3), p0[:, :, None]).reshape(n, hm, wm)
    alpha = np.matmul(d.reshape(n, -1, 3), p1[:, :, None]).reshape(n, hm, wm)
    covered = alpha > 0.15
    bright = covered & (a_s > SHADE_RANGE[1] * alpha)
    bad = bright | (covered & (a_s < SHADE_RANGE[0] * alpha))
    w = np.clip(alpha, 0.0, 1.0)
    w[bad | ~support] = 0.0
    filled = m[:, 1:1 + hm, 1:1 + wm]
    w[holes | (filled & bright) | (inner & (bad | (alpha > 0.5)))] = 1.0
    k = np.sqrt(_rowdot(p1, p1))
    s = w.sum((1, 2))
    keep = ok & (s >= 0.5) & (cnt >= 4)
    s_ = np.where(keep, s, 1.0)
    xs = X0[:, None] + np.arange(wm)[None, :].astype(np.float64)  # (n, wm)
    ys = Y0[:, None] + np.arange(hm)[None, :].astype(np.float64)
    u = (w.sum(1) * xs).sum(1) / s_
    v = (w.sum(2) * ys).sum(1) / s_
    mm = ((w > 0) & (w < 1)).astype(np.float64)
    dx_ = xs - u[:, None]
    dy_ = ys - v[:, None]
    c = (k * noise / s_) ** 2
    cxy = np.einsum("nh,nhw,nw->n", dy_, mm, dx_)
    cxx = (mm.sum(1) * dx_ * dx_).sum(1)
    cyy = (mm.sum(2) * dy_ * dy_).sum(1)
    out: list[list[Blob]] = [[] for _ in segs]
    for i in np.nonzero(keep)[0]:
        ox, oy = segs[seg_of[i]].offset
        cov = np.array([[c[i] * cxx[i] + FLOOR2, c[i] * cxy[i]], [c[i] * cxy[i], c[i] * cyy[i] + FLOOR2]])
        out[seg_of[i]].append(Blob(colours[i].name, np.array([u[i] + ox, v[i] + oy]), cov, float(s[i]),
                                   int(np.count_nonzero(masks[i])), float(np.sqrt(s[i] / np.pi))))
    return out


_K3 = np.ones((3, 3), np.uint8)
# A subsampled image's fringe (``segment_blobs(grow=...)``): 4:2:0 chroma is one sample per 2x2
# pixels, and the decoder's triangle upsampling spreads each sample over +-2 pixels, so a colour
# edge reaches about 3 pixels past the pixel it lies in.
FRINGE_PX = 3
_S3 = np.ones((3, 3), bool)
# Error the alpha-noise model does not see (JPEG, background structure under the fringe, lens):
# the floor is set a little above the measured centroid error of whole markers on the default rig
# (benchmarks/rig_tracking.py, centroid_noise_px_per_axis; figures in benchmarks/README.md).
CENTROID_FLOOR_PX = 0.09
FLOOR2 = CENTROID_FLOOR_PX**2


def detect_blobs(img_bgr: NDArray[np.uint8], colours: list[ColourSpec], roi: tuple[int, int, int, int] | None = None,
                 min_area: int = 3, max_area: int = 2500, min_fill: float = 0.35, max_aspect: float = 2.5,
                 noise_sigma: float = 2.0, linear: NDArray | None = None, grow: float = 1.0) -> list[Blob]:
    """All blobs of the given colours in the image (or inside ``roi`` = (x0, y0, x1, y1)):
    :func:`segment_blobs` then :func:`refine_segments`."""
    seg = segment_blobs(img_bgr, colours, roi, min_area, max_area, min_fill, max_aspect, noise_sigma, linear=linear,
                        grow=grow)
    return refine_segments([seg])[0] if seg is not None else []


def segment_blobs(img_bgr: NDArray[np.uint8], colours: list[ColourSpec], roi: tuple[int, int, int, int] | None = None,
                  min_area: int = 3, max_area: int = 2500, min_fill: float = 0.35, max_aspect: float = 2.5,
                  noise_sigma: float = 2.0, offset: tuple[int, int] = (0, 0),
                  linear: NDArray | None = None, grow: float = 1.0) -> Segments | None:
    """Candidate blobs of the given colours in the image (or inside ``roi`` = (x0, y0, x1, y1)),
    None when the region is empty. ``offset``: where ``img_bgr``'s top-left pixel lies in the whole
    image when it is itself a crop (the blobs come out in whole-image pixels).

    Shape filter: mask area in [min_area, max_area] px, fill ratio area / bbox area >= min_fill,
    bbox aspect <= max_aspect (a sphere images as a near-circle; tape and cables do not).

    ``grow`` < 1: each blob's *fringe*, the pixels whose colour is in its box with the saturation
    floor scaled by ``grow`` and that are reached from its mask through such pixels in
    :data:`FRINGE_PX` steps (8-connected), also takes its coverage weights
    (:func:`refine_segments`), and each box is that much larger. For subsampled chroma (a 4:2:0
    JPEG), whose colour edges spread past the one-pixel dilation that suffices at full chroma
    resolution: the marker's light beyond it was left out, most of all beside a highlight, whose
    white dilutes its neighbours' chroma (centroids 0.72 -> 0.58 px RMS on the realistic rig's
    cruise after its 4:2:0 JPEG, the vertical bias 0.31 -> 0.21 px; on lab.toml's 4:4:4 JPEG it
    would be 0.143 -> 0.150 px, so the tracker gives it only subsampled images; ``benchmarks/jpeg_centroids.py``,
    ``benchmarks/results/rig_tracking_fringe_420.json`` for the poses).
    """
    H, W = img_bgr.shape[:2]
    if roi is None:
        ox, oy, sub = offset[0], offset[1], img_bgr
    else:
        x0, y0, x1, y1 = max(roi[0], 0), max(roi[1], 0), min(roi[2], W), min(roi[3], H)
        if x1 - x0 < 3 or y1 - y0 < 3:
            return None
        ox, oy, sub = offset[0] + x0, offset[1] + y0, img_bgr[y0:y1, x0:x1]
    hsv = cv2.cvtColor(sub, cv2.COLOR_BGR2HSV)
    # one labelling for all colours: the colour boxes are disjoint, so a class image
    # (0 = none, i + 1 = colour i) separates them; components are split by class below
    cls = np.zeros(hsv.shape[:2], np.uint8)
    for i, c in enumerate(colours):
        cls[colour_mask(hsv, c) > 0] = i + 1
    weak = None
    if grow < 1.0:
        weak = np.zeros(hsv.shape[:2], np.uint8)
        for i, c in enumerate(colours):
            wc = ColourSpec(c.name, c.albedo_bgr, np.array([c.hsv_min[0], np.floor(grow * c.hsv_min[1]), c.hsv_min[2]]),
                            c.hsv_max)
            weak[colour_mask(hsv, wc) > 0] = i + 1
    P = 1 if weak is None else FRINGE_PX
    n, labels, stats, _ = cv2.connectedComponentsWithStats((cls > 0).view(np.uint8), connectivity=8)
    def shape_ok(area: int, bw: int, bh: int) -> bool:
        return (min_area <= area <= max_area and area / float(bw * bh) >= min_fill
                and max(bw, bh) / max(min(bw, bh), 1) <= max_aspect)

    todo_m: list[NDArray[np.bool_]] = []
    todo_xy: list[tuple[int, int]] = []
    todo_c: list[ColourSpec] = []
    todo_f: list[NDArray[np.bool_]] = []
    for j in range(1, n):
        bx, by, bw, bh, area = stats[j]
        if area < min_area or area > max_area * len(colours):
            continue
        X0, Y0 = max(bx - P, 0), max(by - P, 0)
        X1, Y1 = min(bx + bw + P, sub.shape[1]), min(by + bh + P, sub.shape[0])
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
            todo_m.append(m)
            todo_xy.append((int(X0), int(Y0)))
            todo_c.append(colours[i])
            if weak is not None:
                # the weak box's pixels reached from the mask through weak pixels in FRINGE_PX steps
                # (a slightly coloured speck of the background nearby is not the marker's light)
                wk = (weak[Y0:Y1, X0:X1] == i + 1).view(np.uint8)
                f = m.view(np.uint8)
                for _ in range(FRINGE_PX):
                    f = cv2.dilate(f, _K3) & wk
                todo_f.append(f.astype(bool))
    return Segments(sub, (ox, oy), todo_m, todo_xy, todo_c, noise_sigma, linear, None if weak is None else todo_f)


def detect_blobs_coarse_to_fine(img_bgr: NDArray[np.uint8], colours: list[ColourSpec], noise_sigma: float = 2.0,
                                pad: int = 5, linear: NDArray | None = None, **kw) -> list[Blob]:
    """Full-frame search at half resolution, then :func:`segment_blobs` at full resolution only in
    boxes around the candidates (about 4x less work than a full-resolution search), all refined in
    one :func:`refine_segments` batch."""
    small = cv2.resize(img_bgr, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    hsv = cv2.cvtColor(small, cv2.COLOR_BGR2HSV)
    segs: list[Segments] = []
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
            sg = segment_blobs(img_bgr, [c], roi=roi, noise_sigma=noise_sigma, linear=linear, **kw)
            if sg is not None and sg.masks:
                segs.append(sg)
    out = [b for blobs in refine_segments(segs) for b in blobs]
    # boxes of neighbouring candidates can overlap: keep one blob per location
    uniq: list[Blob] = []
    for b in out:
        if not any(u.colour == b.colour and np.linalg.norm(u.uv - b.uv) < 1.0 for u in uniq):
            uniq.append(b)
    return uniq


SPHERE_MAX_RADIUS_PX = 10.0  # larger markers keep the coverage centroid (the fit's cost grows as R^2; not measured above)


def refine_spheres(regions: list[tuple[NDArray[np.uint8], tuple[int, int], list[Blob]]],
                   colours: dict[str, ColourSpec], linear: list[NDArray | None], chroma_420: list[bool],
                   pad: int = 2) -> list[list[Blob]]:
    """The blobs of several regions with their centroids from the sphere model
    (:func:`uavtrack.core.spherefit.fit_spheres`), fitted in batches of one transfer curve and
    chroma sampling. ``regions``: per region, the image (or a crop of it), the crop's top-left
    corner in the whole image (x, y) (the JPEG's chroma blocks start at even whole-image
    coordinates) and its coverage blobs (whole-image pixels); ``linear``, ``chroma_420``: per region,
    the camera's transfer curve inverted (None: linear codes) and whether the JPEG had 4:2:0 chroma.
    The pixels the colour model calls neither this marker nor background are left out of the fit,
    and so are their neighbours (they mix that object in).
    A blob keeps its coverage centroid where the fit fails, leaves its bounds, moves it more than a
    pixel or its patch leaves the region, and when its radius is over ``SPHERE_MAX_RADIUS_PX``; its
    covariance stays the coverage one (see below).

    Measured (``python benchmarks/jpeg_centroids.py --rig rigs/lab_realistic.toml --sphere`` and
    ``python -m benchmarks.rig_tracking --rig rigs/lab_realistic.toml --centroid sphere``; the README's
    known gaps): better centroids against the projected truth, yet a worse tracked pose on a
    recorded hover, mixed elsewhere, at six times the stage's CPU, so it is not the default."""
    from uavtrack.core.spherefit import fit_spheres, patch_origin

    out = [list(b) for _, _, b in regions]
    groups: dict[tuple[bool, bool], list[tuple[int, int]]] = {}
    for ri, (_, _, blobs) in enumerate(regions):
        for bi, b in enumerate(blobs):
            if b.radius <= SPHERE_MAX_RADIUS_PX and b.colour in colours:
                groups.setdefault((linear[ri] is not None, chroma_420[ri]), []).append((ri, bi))
    for (srgb, c420), members in groups.items():
        hh = int(np.ceil(max(max(regions[ri][2][bi].radius, 1.0) for ri, bi in members))) + pad
        n = 2 * hh + 2
        P, XY, U, R, USE, idx = [], [], [], [], [], []
        for ri, bi in members:
            img, (ox, oy), blobs = regions[ri]
            b = blobs[bi]
            x0, y0 = patch_origin(b.uv[0], b.uv[1], hh)
            lx, ly = x0 - ox, y0 - oy
            if lx < 0 or ly < 0 or lx + n > img.shape[1] or ly + n > img.shape[0]:
                continue
            pt = img[ly:ly + n, lx:lx + n]
            lut = linear[ri]
            L = lut[pt] if lut is not None else pt.astype(np.float64)
            edge = np.concatenate([L[:2].reshape(-1, 3), L[-2:].reshape(-1, 3), L[:, :2].reshape(-1, 3), L[:, -2:].reshape(-1, 3)])
            bg = np.median(edge, axis=0)
            alb = colours[b.colour].albedo_bgr
            alb = np.interp(alb, np.arange(256), lut) if lut is not None else alb
            _, bad, bright, k = colour_coverage(L, alb, bg)
            if not np.isfinite(k):
                continue
            R0 = max(b.radius, 1.0)
            d0 = np.hypot(np.arange(x0, x0 + n)[None, :] - b.uv[0], np.arange(y0, y0 + n)[:, None] - b.uv[1])
            # airframe or another marker, not this model's, and the pixels they mix into
            other = cv2.dilate((bad & ~(bright & (d0 < R0 + 0.5))).view(np.uint8), _K3).astype(bool)
            use = ~other & (d0 <= R0 + pad + 1)
            P.append(pt)
            XY.append((x0, y0))
            U.append(b.uv)
            R.append(R0)
            USE.append(use)
            idx.append((ri, bi))
        if not P:
            continue
        try:
            with np.errstate(all="ignore"):
                f = fit_spheres(np.array(P), np.array(XY), np.array(U), np.array(R), np.array(USE), srgb, c420,
                                iterations=8)
        except np.linalg.LinAlgError:  # a degenerate batch: every blob keeps its coverage centroid
            continue
        for j, (ri, bi) in enumerate(idx):
            b = out[ri][bi]
            if not f.ok[j] or np.linalg.norm(f.uv[j] - b.uv) > 1.0:
                continue
            # the coverage covariance is kept: the fit's own, sigma^2 (J^T W J)^-1, is not yet checked
            # against the truth (the tracker's variance factors scale either from the residuals)
            out[ri][bi] = Blob(b.colour, f.uv[j].copy(), b.cov, b.area, b.n_pixels, b.radius)
    return out
