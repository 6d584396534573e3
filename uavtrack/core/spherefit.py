"""Model-based marker centroids: a blurred, shaded sphere with a specular highlight, fitted to the
pixels as the camera forms them (linear light, its transfer curve, JPEG's 4:2:0 chroma).

The coverage centroid (:mod:`uavtrack.core.detect`) weighs each pixel by how much of it the
marker covers, from its colour; it is unbiased where the colour model holds, and that fails in
three ways on real cameras: a specular highlight is a desaturated spot off the centre (the
centroid leans toward it), 4:2:0 JPEG halves the chroma's resolution (the colour, and so the
coverage, of a marker 2-3 px in radius is smeared over twice that), and the sRGB curve mixes
edge pixels in a way the colour model undoes only approximately. Here the image of one marker is
predicted instead, and its parameters fitted by Gauss-Newton (Levenberg-Marquardt) on the decoded
luma at full resolution and the chroma at the JPEG's own half resolution, so that no step of the
camera is undone approximately:

- coverage ``alpha(x) = erfc((|x - c| - R) / (sqrt(2) s)) / 2``: a disc of radius R about the
  centre c, its edge blurred by a Gaussian of sigma s (optics, pixel area, defocus); the
  error-function edge of a blurred disc (exact for a straight edge; for R of 2 px and s of 0.8 px it
  moves the radius, not the centre, because it is symmetric about c);
- radiance in linear light ``L = (1 - alpha) B + alpha (A (1 + g . (x - c) / R) + h G)``: the
  marker's colour A (3,) shaded linearly across the disc (g (2,)), a white highlight h G, G a
  Gaussian of sigma 0.3 R at c + R (hx, hy) (Blinn-Phong's lobe on a sphere at a shininess of
  tens), and a background B plane per channel;
- the camera's transfer curve (sRGB when the rig says ``gamma = "srgb"``, else none), then
  JFIF's RGB -> YCbCr; with 4:2:0 chroma, the predicted Cb and Cr are averaged over the JPEG's
  2x2 blocks (encoders' box filter) and blurred by [1/8, 3/4, 1/8], which is what averaging the
  decoder's triangle ("fancy", libjpeg) upsampling over the same blocks gives, and compared with
  the decoded chroma averaged over those blocks. Pixel grid: the blocks start at even image
  coordinates.

Robust: pixels the colour model calls neither marker nor background (the dark airframe, another
marker) are left out; the rest are weighted by Cauchy's loss on the residual over the noise, the
noise estimated from the batch's own residuals (normalised median absolute deviation), not read
from the rig file. Weak priors hold R to the coverage radius (25 %) and s to 0.8 +- 0.4 px.
The centroid covariance is the Gauss-Newton one, sigma^2 (J^T W J)^-1, for (u, v).

Method: least-squares fitting of a parametric spot model, e.g. Mikhail, Akey & Mitchell,
"Detection and sub-pixel location of photogrammetric targets in digital images", Photogrammetria
39 (1984), with the image formation of a colour camera and its JPEG added; the highlight lobe after
Blinn, "Models of light reflection for computer synthesized pictures", SIGGRAPH 1977.

Everything here takes arrays and returns arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.special import erfc

from uavtrack.core.camera import linear_to_srgb, srgb_to_linear

Array = NDArray[np.float64]

RGB_TO_YCC = np.array([[0.299, 0.587, 0.114],
                       [-0.168736, -0.331264, 0.5],
                       [0.5, -0.418688, -0.081312]])  # JFIF (ITU-R BT.601 full range), RGB -> Y Cb Cr
K3 = (0.125, 0.75, 0.125)  # 2x2 block mean of libjpeg's triangle upsampling, per axis
N_PARAMS = 21  # u v R s | A (3) | g (2) | B (3) | dB/dx (3) | dB/dy (3) | h hx hy
HL_SIGMA = 0.3  # the highlight's sigma over R
SQRT2 = np.sqrt(2.0)


@dataclass(frozen=True)
class SphereFit:
    """Fitted markers (N,): centres ``uv`` (N, 2) in image pixels (pixel centres at integers),
    ``cov`` (N, 2, 2) [px^2], radii ``R`` (N,) and edge blurs ``s`` (N,) [px], highlight
    amplitude ``h`` (N,) [linear DN], ``ok`` (N,) converged inside the bounds, and the noise the
    residuals showed [code values]."""

    uv: Array
    cov: Array
    R: Array
    s: Array
    h: Array
    ok: NDArray[np.bool_]
    noise: float


def patch_origin(u: float, v: float, half: int) -> tuple[int, int]:
    """Top-left corner (x0, y0) of a (2 half + 2)-pixel square patch around (u, v), on even image
    coordinates (the JPEG's chroma blocks)."""
    x0 = int(np.floor(u)) - half
    y0 = int(np.floor(v)) - half
    return x0 - (x0 % 2), y0 - (y0 % 2)


def _half(c: Array) -> Array:
    """Mean over 2x2 blocks of the last two axes of (..., 2h, 2w): (..., h, w)."""
    return 0.25 * (c[..., 0::2, 0::2] + c[..., 1::2, 0::2] + c[..., 0::2, 1::2] + c[..., 1::2, 1::2])


def _kblur(c: Array, ax: tuple[int, int]) -> Array:
    """[1/8, 3/4, 1/8] along both axes ``ax`` of c, edges replicated."""
    for a in ax:
        c = np.moveaxis(c, a, -1)
        p = np.concatenate([c[..., :1], c, c[..., -1:]], axis=-1)
        c = np.moveaxis(K3[0] * p[..., :-2] + K3[1] * p[..., 1:-1] + K3[2] * p[..., 2:], -1, a)
    return c


def _enc(L: Array, srgb: bool) -> tuple[Array, Array]:
    """Transfer curve and its derivative: code values (0..255) from linear light (0..255)."""
    if not srgb:
        return L, np.ones_like(L)
    lin = np.clip(L / 255.0, 1e-7, None)
    E = 255.0 * linear_to_srgb(lin)
    dE = np.where(lin <= 0.0031308, 12.92, 1.055 / 2.4 * lin ** (1.0 / 2.4 - 1.0))
    return E, dE


def _residuals(p: Array, geo: dict, jac: bool) -> tuple[Array, Array | None]:
    """Residuals (N, m) [code values] of the model at parameters p (N, P) against the patches
    described by ``geo`` (:func:`geometry`), and with ``jac`` their Jacobian (N, m, P)."""
    xs, ys, Yo, Co, okY, okC = geo["xs"], geo["ys"], geo["Yo"], geo["Co"], geo["okY"], geo["okC"]
    srgb, chroma_420, cw = geo["srgb"], geo["chroma_420"], geo["cw"]
    N, P = p.shape
    u, v, R, s = p[:, 0, None, None], p[:, 1, None, None], p[:, 2, None, None], p[:, 3, None, None]
    A, g, B0 = p[:, None, None, 4:7], p[:, 7:9], p[:, None, None, 9:12]
    Bx, By = p[:, None, None, 12:15], p[:, None, None, 15:18]
    h, hx, hy = p[:, 18, None, None], p[:, 19, None, None], p[:, 20, None, None]
    X, Y = xs - u, ys - v
    d = np.maximum(np.hypot(X, Y), 1e-6)
    z = (d - R) / (SQRT2 * s)
    al = 0.5 * erfc(z)
    sh = 1.0 + (g[:, 0, None, None] * X + g[:, 1, None, None] * Y) / R
    w2 = (HL_SIGMA * R) ** 2
    qx, qy = X - hx * R, Y - hy * R
    G = np.exp(-(qx ** 2 + qy ** 2) / (2.0 * w2))
    Mk = A * sh[..., None] + (h * G)[..., None]
    Bk = B0 + X[..., None] * Bx + Y[..., None] * By
    L = (1.0 - al)[..., None] * Bk + al[..., None] * Mk
    E, dE = _enc(L, srgb)
    pred = E @ RGB_TO_YCC.T
    rY = (pred[..., 0] - Yo) * okY
    Cp = np.moveaxis(pred[..., 1:], -1, 1)
    if chroma_420:
        Cp = _kblur(_half(Cp), (2, 3))
    rC = cw * (Cp - Co) * okC[:, None]
    r = np.concatenate([rY.reshape(N, -1), rC.reshape(N, -1)], axis=1)
    if not jac:
        return r, None
    # dL / dparam, param first: (P, N, n, n, 3)
    dL = np.zeros((P,) + L.shape)
    D = Mk - Bk
    dal_dz = -np.exp(-z ** 2) / np.sqrt(np.pi)
    k = dal_dz / (SQRT2 * s)
    a_ = al[..., None]
    na_ = 1.0 - a_
    hG = (h * G)[..., None]
    R3 = R[..., None]
    g0, g1 = g[:, 0, None, None, None], g[:, 1, None, None, None]
    # the coverage, the marker's shading and highlight, and the background plane move with (u, v, R, s)
    dL[0] = D * (k * (-X / d))[..., None] + a_ * (A * (-g0 / R3) + hG * (qx / w2)[..., None]) - na_ * Bx
    dL[1] = D * (k * (-Y / d))[..., None] + a_ * (A * (-g1 / R3) + hG * (qy / w2)[..., None]) - na_ * By
    dexp_dR = (qx * hx + qy * hy) / w2 + (qx ** 2 + qy ** 2) / (w2 * R)
    dL[2] = D * (-k)[..., None] + a_ * (-A * ((g0 * X[..., None] + g1 * Y[..., None]) / R3 ** 2) + hG * dexp_dR[..., None])
    dL[3] = D * (dal_dz * (-z / s))[..., None]
    for c in range(3):
        dL[4 + c, ..., c] = al * sh
        dL[9 + c, ..., c] = 1.0 - al
        dL[12 + c, ..., c] = (1.0 - al) * X
        dL[15 + c, ..., c] = (1.0 - al) * Y
    dL[7] = (a_ * A) * (X / R)[..., None]
    dL[8] = (a_ * A) * (Y / R)[..., None]
    aG = al * G
    dL[18] = aG[..., None]
    dL[19] = (aG * h * qx / w2 * R)[..., None]
    dL[20] = (aG * h * qy / w2 * R)[..., None]
    dE_ = dL * dE  # (P, N, n, n, 3)
    dYC = dE_ @ RGB_TO_YCC.T  # (P, N, n, n, 3): Y Cb Cr
    dY = np.moveaxis(dYC[..., 0] * okY, 0, -1)  # (N, n, n, P)
    dC = np.moveaxis(dYC[..., 1:], -1, 2)  # (P, N, 2, n, n)
    if chroma_420:
        dC = _kblur(_half(dC), (3, 4))
    dC = np.moveaxis(cw * dC * okC[:, None], 0, -1)  # (N, 2, m, m, P)
    J = np.concatenate([dY.reshape(N, -1, P), dC.reshape(N, -1, P)], axis=1)
    return r, J


def geometry(patches: NDArray[np.uint8], x0y0: NDArray, use: NDArray[np.bool_], srgb: bool,
             chroma_420: bool) -> dict:
    """The observations of N patches as :func:`_residuals` takes them: pixel coordinates, luma,
    chroma (at half resolution with ``chroma_420``), the pixels used, the transfer curve."""
    n = patches.shape[1]
    ycc = patches[..., ::-1].astype(np.float64) @ RGB_TO_YCC.T
    Co = np.moveaxis(ycc[..., 1:], -1, 1)  # (N, 2, n, n)
    okY = use.astype(np.float64)
    return dict(xs=x0y0[:, 0, None, None] + np.arange(n)[None, None, :] + np.zeros((1, n, 1)),
                ys=x0y0[:, 1, None, None] + np.arange(n)[None, :, None] + np.zeros((1, 1, n)),
                Yo=ycc[..., 0], Co=_half(Co) if chroma_420 else Co, okY=okY,
                okC=(_half(okY) > 0.99).astype(np.float64) if chroma_420 else okY,
                srgb=srgb, chroma_420=chroma_420, cw=2.0 if chroma_420 else 1.0)  # a block mean of 4 px: half the noise


def fit_spheres(patches: NDArray[np.uint8], x0y0: NDArray, uv0: Array, R0: Array, use: NDArray[np.bool_],
                srgb: bool, chroma_420: bool, iterations: int = 12, cauchy_scale: float = 1.0) -> SphereFit:
    """Fit the sphere model to N marker patches in one batch.

    patches (N, n, n, 3) BGR code values, n even, the patch of marker i starting at image pixel
    ``x0y0[i]`` (even coordinates when ``chroma_420``; :func:`patch_origin`); uv0 (N, 2) starting
    centres and R0 (N,) radii (the coverage centroid's); use (N, n, n) the pixels the model may
    explain (marker or background, not another object). Returns the fitted :class:`SphereFit`.
    """
    N, n = patches.shape[:2]
    P = N_PARAMS
    rgb = patches[..., ::-1].astype(np.float64)
    geo = geometry(patches, x0y0, use, srgb, chroma_420)
    xs, ys, Yo, okY, okC = geo["xs"], geo["ys"], geo["Yo"], geo["okY"], geo["okC"]
    lin = 255.0 * srgb_to_linear(np.clip(rgb, 0, 255) / 255.0) if srgb else rgb
    # start: background the median of the patch's frame, colour the mean of its inner pixels,
    # the highlight at the brightest inner pixel
    d0 = np.hypot(xs - uv0[:, 0, None, None], ys - uv0[:, 1, None, None])
    frame = np.zeros((n, n), bool)
    frame[:2], frame[-2:], frame[:, :2], frame[:, -2:] = True, True, True, True
    p = np.zeros((N, P))
    p[:, 0:2], p[:, 2], p[:, 3] = uv0, R0, 0.8
    for i in range(N):
        fr = frame & use[i]
        p[i, 9:12] = np.median(lin[i][fr if fr.sum() >= 4 else frame], axis=0)
        inner = (d0[i] < max(R0[i] - 0.7, 0.8)) & use[i]
        if not inner.any():
            inner = d0[i] < R0[i] + 0.5
        p[i, 4:7] = np.mean(lin[i][inner], axis=0)
        k = np.argmax(np.where(inner, Yo[i], -np.inf))
        p[i, 19:21] = np.clip([(xs[i].flat[k] - uv0[i, 0]) / R0[i], (ys[i].flat[k] - uv0[i, 1]) / R0[i]], -0.8, 0.8)
    lo = np.column_stack([uv0 - 2.0, np.maximum(0.5, 0.4 * R0), np.full(N, 0.3)])
    hi = np.column_stack([uv0 + 2.0, 2.0 * R0 + 2.0, np.full(N, 2.0)])

    def priors(p: Array) -> tuple[Array, Array]:
        sdR = 0.25 * R0
        rp = np.column_stack([(p[:, 2] - R0) / sdR, (p[:, 3] - 0.8) / 0.4])
        Jp = np.zeros((N, 2, P))
        Jp[:, 0, 2], Jp[:, 1, 3] = 1.0 / sdR, 1.0 / 0.4
        return rp, Jp

    def cost(r: Array, sigma: float, p: Array) -> Array:
        z2 = (r / (sigma * cauchy_scale)) ** 2
        return np.sum(np.log1p(z2), axis=1) * cauchy_scale ** 2 + np.sum(priors(p)[0] ** 2, axis=1)

    r, J = _residuals(p, geo, True)
    nz = np.concatenate([okY.reshape(N, -1), np.repeat(okC.reshape(N, 1, -1), 2, 1).reshape(N, -1)], axis=1) > 0
    sigma = max(0.5, 1.4826 * float(np.median(np.abs(r[nz])))) if nz.any() else 1.0
    c0 = cost(r, sigma, p)
    lam = np.full(N, 1e-3)
    for it in range(iterations):
        if it == 3:  # the noise from the batch's residuals once the fits have settled
            sigma = max(0.5, 1.4826 * float(np.median(np.abs(r[nz]))))
            c0 = cost(r, sigma, p)
        wt = 1.0 / (1.0 + (r / (sigma * cauchy_scale)) ** 2)  # IRLS weights of Cauchy's loss
        rp, Jp = priors(p)
        Jw = J * (wt / sigma ** 2)[..., None]
        H = np.matmul(Jw.transpose(0, 2, 1), J) + np.matmul(Jp.transpose(0, 2, 1), Jp)
        gvec = np.matmul(Jw.transpose(0, 2, 1), r[..., None])[..., 0] + np.matmul(Jp.transpose(0, 2, 1), rp[..., None])[..., 0]
        dg = np.maximum(np.einsum("npp->np", H), 1e-9)
        step = -np.linalg.solve(H + lam[:, None, None] * dg[:, :, None] * np.eye(P), gvec[..., None])[..., 0]
        pn = p + step
        pn[:, 18] = np.maximum(pn[:, 18], 0.0)
        pn[:, 19:21] = np.clip(pn[:, 19:21], -0.9, 0.9)
        pn[:, :4] = np.clip(pn[:, :4], lo, hi)
        rn, Jn = _residuals(pn, geo, True)
        cn = cost(rn, sigma, pn)
        better = cn < c0
        p = np.where(better[:, None], pn, p)
        r = np.where(better[:, None], rn, r)
        J = np.where(better[:, None, None], Jn, J)
        c0 = np.where(better, cn, c0)
        lam = np.where(better, np.maximum(lam / 3.0, 1e-7), lam * 4.0)
    wt = 1.0 / (1.0 + (r / (sigma * cauchy_scale)) ** 2)
    rp, Jp = priors(p)
    Jw = J * (wt / sigma ** 2)[..., None]
    H = np.matmul(Jw.transpose(0, 2, 1), J) + np.matmul(Jp.transpose(0, 2, 1), Jp)
    try:
        cov = np.linalg.inv(H + 1e-9 * np.eye(P))[:, :2, :2]
    except np.linalg.LinAlgError:
        cov = np.full((N, 2, 2), np.nan)
    inside = np.all((p[:, :4] > lo + 1e-6) & (p[:, :4] < hi - 1e-6), axis=1)
    ok = inside & np.all(np.isfinite(cov.reshape(N, -1)), axis=1) & (cov[:, 0, 0] > 0) & (cov[:, 1, 1] > 0)
    return SphereFit(p[:, :2].copy(), cov, p[:, 2].copy(), p[:, 3].copy(), p[:, 18].copy(), ok, sigma)
