"""The realistic camera of the simulator: optics and sensor in linear light, then the sRGB curve.

A camera with any of the rig keys ``gamma``, ``vignetting``, ``full_well_e`` or ``psf_sigma_px``
(rigs/README.md) is rendered through this model instead of the plain 8-bit compositing:

1. the scene radiance in linear light, 0..255 linear DN at gain 1 (the background and the rig's
   colours are read as sRGB-encoded values and linearised, IEC 61966-2-1);
2. the optics: a Gaussian point spread function (``psf_sigma_px``) and vignetting, a cos^4-like
   falloff ``V = 1 - v rho^2`` with rho the distance from the principal point relative to the
   farthest image corner (``vignetting`` = v, the loss at that corner);
3. the sensor: exposure gain, then signal-dependent shot noise (Poisson, as Gaussian with variance
   ``signal / full_well_e`` of full scale) plus read noise ``noise_sigma`` [linear DN], both scaled
   by the scenario's pixel-noise scale, and clipping at full scale;
4. the image signal processor: the sRGB transfer curve and 8-bit quantisation.

The noise is drawn from a pre-drawn bank of standard normals (a random window and sign per frame,
like :class:`sim.render.NoiseBank`), so a frame costs a few full-frame array operations.
Pure arrays in, arrays out (the simulator's renderers call it).
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from uavtrack.core.camera import linear_to_srgb
from uavtrack.rig import Camera

F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]
ENCODE_LEVELS = 16384  # the linear signal is quantised to 14 bits before the 8-bit transfer curve


class Sensor:
    """Optics, sensor and transfer curve of one camera (module docstring), for images of ``shape``
    (h, w) or (h, w, 3)."""

    def __init__(self, cam: Camera, shape: tuple[int, ...], rng: np.random.Generator, pad: int = 48):
        self.cam = cam
        self.shape = shape
        h, w = shape[:2]
        m = cam.model
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
        rho2 = ((xx - m.cx) ** 2 + (yy - m.cy) ** 2) / max(
            np.hypot(max(m.cx, w - 1 - m.cx), max(m.cy, h - 1 - m.cy)) ** 2, 1.0)
        vig = (1.0 - cam.vignetting * rho2).astype(np.float32)
        self.vignette = vig if len(shape) == 2 else np.repeat(vig[:, :, None], shape[2], axis=2)
        lut = cam.linear_lut
        self.to_linear = (np.arange(256.0) if lut is None else lut).astype(np.float32)  # 8-bit code -> linear DN
        y = np.arange(ENCODE_LEVELS + 1) / ENCODE_LEVELS
        enc = linear_to_srgb(y) if cam.gamma == "srgb" else y
        self.encode_lut = np.clip(np.round(enc * 255.0), 0, 255).astype(np.uint8)
        self.bank = rng.standard_normal((h + pad, w + pad) + tuple(shape[2:]), dtype=np.float32)
        self.pad = pad
        self.margin = int(np.ceil(3.5 * cam.psf_sigma_px)) + 1 if cam.psf_sigma_px > 0 else 0

    def linear(self, img: U8) -> F32:
        """8-bit sRGB-encoded (or plain) values -> linear DN (float32, same shape)."""
        return self.to_linear[img]

    def blur(self, lin: F32) -> F32:
        """The optics' point spread function over a linear image (or a region of one)."""
        if self.cam.psf_sigma_px <= 0:
            return lin
        return cv2.GaussianBlur(lin, (0, 0), self.cam.psf_sigma_px, borderType=cv2.BORDER_REFLECT)

    def expose(self, irradiance: F32, gain: float, rng: np.random.Generator, noise_scale: float = 1.0) -> U8:
        """Blurred scene irradiance (linear DN at gain 1, full image) -> the 8-bit image: vignetting,
        gain, shot and read noise, clipping, the transfer curve."""
        sig = irradiance * self.vignette
        if gain != 1.0:
            sig *= np.float32(gain)
        np.clip(sig, 0.0, 255.0, out=sig)
        if noise_scale > 0 and (self.cam.full_well_e > 0 or self.cam.noise_sigma > 0):
            var = np.float32((self.cam.noise_sigma * noise_scale) ** 2)
            if self.cam.full_well_e > 0:  # Poisson: variance = electrons; in DN^2, signal * 255 / full well
                var = sig * np.float32(255.0 * noise_scale**2 / self.cam.full_well_e) + var
            oy, ox = rng.integers(0, self.pad, size=2)
            h, w = self.shape[:2]
            n = self.bank[oy:oy + h, ox:ox + w]
            s = np.sqrt(var) if isinstance(var, np.ndarray) else np.float32(np.sqrt(var))
            if rng.integers(0, 2):
                sig -= n * s
            else:
                sig += n * s
        idx = (sig * np.float32(ENCODE_LEVELS / 255.0) + np.float32(0.5))
        np.clip(idx, 0, ENCODE_LEVELS, out=idx)
        return self.encode_lut[idx.astype(np.int32)]
