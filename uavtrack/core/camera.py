"""Pinhole camera with radial-tangential (Brown-Conrady) distortion, pure numpy.

The model is OpenCV's five-coefficient one (Bradski & Kaehler, *Learning OpenCV*, ch. 11;
Brown, "Decentering distortion of lenses", 1966): for normalised, undistorted coordinates
``(x, y)`` with ``r^2 = x^2 + y^2``

    x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)
    y_d = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y
    u = fx x_d + cx,  v = fy y_d + cy

Camera frame ``cam``: OpenCV convention, x right, y down, z along the optical axis.
Undistortion inverts the polynomial by Newton's method with the analytic Jacobian, to
1e-12 in normalised units (OpenCV's ``undistortPoints`` uses a fixed-point iteration with
five steps by default, which is why tests compare against ``undistortPointsIter``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from uavtrack.frames import transform_points

Array = NDArray[np.float64]


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics of one camera.

    Attributes
    ----------
    width, height : image size [px]
    K : (3, 3) camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] [px]
    dist : (5,) distortion (k1, k2, p1, p2, k3), OpenCV order
    """

    width: int
    height: int
    K: Array
    dist: Array

    @staticmethod
    def from_params(width: int, height: int, fx: float, fy: float, cx: float, cy: float,
                    dist: ArrayLike = (0, 0, 0, 0, 0)) -> "CameraModel":
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        d = np.zeros(5)
        dd = np.asarray(dist, dtype=float).ravel()
        d[: dd.size] = dd
        return CameraModel(int(width), int(height), K, d)

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    # -- normalised <-> distorted normalised ---------------------------------------------
    def distort(self, xy: ArrayLike) -> Array:
        """Apply distortion to normalised points (N, 2) -> distorted normalised points (N, 2)."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        k1, k2, p1, p2, k3 = self.dist
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.column_stack([xd, yd])

    def _distort_jacobian(self, xy: Array) -> Array:
        """d(distort)/d(xy), shape (N, 2, 2)."""
        k1, k2, p1, p2, k3 = self.dist
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial_dr2 = k1 + r2 * (2 * k2 + 3 * k3 * r2)
        J = np.empty((xy.shape[0], 2, 2))
        J[:, 0, 0] = radial + x * dradial_dr2 * 2 * x + 2 * p1 * y + p2 * 6 * x
        J[:, 0, 1] = x * dradial_dr2 * 2 * y + 2 * p1 * x + p2 * 2 * y
        J[:, 1, 0] = y * dradial_dr2 * 2 * x + p1 * 2 * x + 2 * p2 * y
        J[:, 1, 1] = radial + y * dradial_dr2 * 2 * y + p1 * 6 * y + 2 * p2 * x
        return J

    def undistort(self, xy_d: ArrayLike, iterations: int = 20, tol: float = 1e-14) -> Array:
        """Invert :meth:`distort` (N, 2) -> (N, 2) by Newton's method (start: the distorted point)."""
        xy_d = np.asarray(xy_d, dtype=float).reshape(-1, 2)
        if not np.any(self.dist):
            return xy_d.copy()
        xy = xy_d.copy()
        for _ in range(iterations):
            res = self.distort(xy) - xy_d
            if np.max(np.abs(res), initial=0.0) < tol:
                break
            J = self._distort_jacobian(xy)
            xy = xy - np.linalg.solve(J, res[:, :, None])[:, :, 0]
        return xy

    # -- pixels ---------------------------------------------------------------------------
    def normalized_to_pixels(self, xy: ArrayLike) -> Array:
        """Undistorted normalised (N, 2) -> distorted pixels (N, 2)."""
        d = self.distort(xy)
        return np.column_stack([self.fx * d[:, 0] + self.cx, self.fy * d[:, 1] + self.cy])

    def pixels_to_normalized(self, uv: ArrayLike) -> Array:
        """Distorted pixels (N, 2) -> undistorted normalised coordinates (N, 2)."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        xd = np.column_stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy])
        return self.undistort(xd)

    def undistort_pixels(self, uv: ArrayLike) -> Array:
        """Distorted pixels (N, 2) -> ideal (distortion-free) pixels (N, 2) with the same K."""
        xy = self.pixels_to_normalized(uv)
        return np.column_stack([self.fx * xy[:, 0] + self.cx, self.fy * xy[:, 1] + self.cy])

    def normalized_cov(self, xy: ArrayLike, cov_px: ArrayLike) -> Array:
        """Map pixel covariances (N, 2, 2) of observations at undistorted normalised points (N, 2)
        to normalised coordinates, through the inverse of d(pixels)/d(normalised)."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        J = self._distort_jacobian(xy) * np.array([self.fx, self.fy])[None, :, None]  # d(uv)/d(xy)
        A = np.linalg.inv(J)
        return np.einsum("nab,nbc,ndc->nad", A, np.asarray(cov_px, float).reshape(-1, 2, 2), A)

    def project(self, p_cam: ArrayLike) -> Array:
        """Project points in the camera frame (N, 3) to distorted pixels (N, 2).

        Points with z <= 0 (behind the camera) give NaN.
        """
        p = np.asarray(p_cam, dtype=float).reshape(-1, 3)
        z = p[:, 2]
        if np.all(z > 0):
            return self.normalized_to_pixels(p[:, :2] / z[:, None])
        zs = np.where(z > 0, z, 1.0)
        xy = p[:, :2] / zs[:, None]
        xy[z <= 0] = np.nan
        return self.normalized_to_pixels(xy)

    def project_world(self, T_cam_world: ArrayLike, p_world: ArrayLike) -> Array:
        """Project world points (N, 3) through a camera with extrinsics ``T_cam_world`` (4, 4)."""
        return self.project(transform_points(T_cam_world, p_world))

    def rays(self, uv: ArrayLike) -> Array:
        """Back-project distorted pixels (N, 2) to unit direction vectors in the camera frame (N, 3)."""
        xy = self.pixels_to_normalized(uv)
        d = np.column_stack([xy, np.ones(len(xy))])
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def in_image(self, uv: ArrayLike, margin: float = 0.0) -> NDArray[np.bool_]:
        """Mask (N,) of pixels inside the image by at least ``margin`` px."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        with np.errstate(invalid="ignore"):
            return (
                (uv[:, 0] >= -0.5 + margin)
                & (uv[:, 0] <= self.width - 0.5 - margin)
                & (uv[:, 1] >= -0.5 + margin)
                & (uv[:, 1] <= self.height - 0.5 - margin)
            )

    def lookup_normalized(self, grid: NDArray[np.float32], uv: ArrayLike) -> Array:
        """Undistorted normalised coordinates (N, 2) of pixels by bilinear interpolation in a
        :meth:`normalized_grid` (the map is smooth: below 1e-3 px of the float32 grid's rounding),
        extrapolated from the outermost cells over the half pixel between the outer pixel centres and
        the image edge; points outside the image fall back to Newton's method."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        inside = (uv[:, 0] >= -0.5) & (uv[:, 0] <= self.width - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= self.height - 0.5)
        out = np.empty_like(uv)
        if np.any(inside):
            u, v = uv[inside, 0], uv[inside, 1]
            u0 = np.clip(np.floor(u).astype(int), 0, self.width - 2)
            v0 = np.clip(np.floor(v).astype(int), 0, self.height - 2)
            fu, fv = (u - u0)[:, None], (v - v0)[:, None]
            g00, g01 = grid[v0, u0], grid[v0, u0 + 1]
            g10, g11 = grid[v0 + 1, u0], grid[v0 + 1, u0 + 1]
            out[inside] = (1 - fv) * ((1 - fu) * g00 + fu * g01) + fv * ((1 - fu) * g10 + fu * g11)
        if not np.all(inside):
            out[~inside] = self.pixels_to_normalized(uv[~inside])
        return out

    def normalized_grid(self) -> NDArray[np.float32]:
        """Undistorted normalised coordinates of every pixel centre, shape (height, width, 2), float32.

        Pixel (u, v) has its centre at integer coordinates (OpenCV convention).
        """
        u, v = np.meshgrid(np.arange(self.width, dtype=float), np.arange(self.height, dtype=float))
        xy = self.pixels_to_normalized(np.column_stack([u.ravel(), v.ravel()]))
        return xy.reshape(self.height, self.width, 2).astype(np.float32)


def srgb_to_linear(x: NDArray) -> NDArray:
    """sRGB-encoded values in [0, 1] -> linear light in [0, 1] (IEC 61966-2-1): the transfer curve
    of a camera with ``gamma = "srgb"`` undone."""
    x = np.asarray(x, np.float64)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(y: NDArray) -> NDArray:
    """Linear light in [0, 1] -> sRGB-encoded values in [0, 1] (clipped)."""
    y = np.clip(np.asarray(y, np.float64), 0.0, 1.0)
    return np.where(y <= 0.0031308, 12.92 * y, 1.055 * y ** (1 / 2.4) - 0.055)
