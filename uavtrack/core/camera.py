"""Pinhole camera with OpenCV's lens models, pure numpy: plumb_bob, rational_polynomial, equidistant.

The default model is OpenCV's five-coefficient one (Bradski & Kaehler, *Learning OpenCV*, ch. 11;
Brown, "Decentering distortion of lenses", 1966): for normalised, undistorted coordinates
``(x, y)`` with ``r^2 = x^2 + y^2``

    x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)
    y_d = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y
    u = fx x_d + cx,  v = fy y_d + cy

``rational_polynomial`` divides the radial factor by ``1 + k4 r^2 + k5 r^4 + k6 r^6`` (OpenCV's
eight-coefficient model); ``equidistant`` is the fisheye model of ``cv2.fisheye`` (Kannala & Brandt,
"A generic camera model and calibration method for conventional, wide-angle, and fish-eye
lenses", PAMI 2006): ``theta = atan(r)``, ``theta_d = theta (1 + k1 theta^2 + ... + k4 theta^8)``,
``x_d = (theta_d / r) x``. The names are ROS ``CameraInfo.distortion_model``'s.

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


DISTORTION_MODELS: dict[str, int] = {"plumb_bob": 5, "rational_polynomial": 8, "equidistant": 4}
"""The lens models (their ROS ``distortion_model`` names) and their coefficient counts."""


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics of one camera.

    Attributes
    ----------
    width, height : image size [px]
    K : (3, 3) camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] [px]
    dist : (n,) distortion coefficients in OpenCV's order for ``distortion_model``:
        ``"plumb_bob"`` (5) k1 k2 p1 p2 k3; ``"rational_polynomial"`` (8) k1 k2 p1 p2 k3 k4 k5 k6;
        ``"equidistant"`` (4) k1 k2 k3 k4 (OpenCV's ``cv2.fisheye``, Kannala & Brandt 2006)
    distortion_model : one of :data:`DISTORTION_MODELS`
    """

    width: int
    height: int
    K: Array
    dist: Array
    distortion_model: str = "plumb_bob"

    def __post_init__(self) -> None:
        n = DISTORTION_MODELS.get(self.distortion_model)
        if n is None:
            raise ValueError(f"unknown distortion model {self.distortion_model!r} "
                             f"(known: {', '.join(DISTORTION_MODELS)})")
        if np.asarray(self.dist).shape != (n,):
            raise ValueError(f"{self.distortion_model} takes {n} distortion coefficients, got {np.size(self.dist)}")

    @staticmethod
    def from_params(width: int, height: int, fx: float, fy: float, cx: float, cy: float,
                    dist: ArrayLike = (0, 0, 0, 0, 0), distortion_model: str = "plumb_bob") -> "CameraModel":
        """A model from its parameters; ``dist`` may be shorter than the model's count (missing
        coefficients are 0, as ROS and OpenCV read a short D) but not longer."""
        n = DISTORTION_MODELS.get(distortion_model)
        if n is None:
            raise ValueError(f"unknown distortion model {distortion_model!r} (known: {', '.join(DISTORTION_MODELS)})")
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        d = np.zeros(n)
        dd = np.asarray(dist, dtype=float).ravel()
        if dd.size > n:
            if np.any(dd[n:]):
                raise ValueError(f"{distortion_model} takes {n} distortion coefficients, got {dd.size}")
            dd = dd[:n]
        d[: dd.size] = dd
        return CameraModel(int(width), int(height), K, d, distortion_model)

    @staticmethod
    def from_ros(width: int, height: int, distortion_model: str, D: ArrayLike, K: ArrayLike,
                 P: ArrayLike | None = None) -> "CameraModel":
        """The model of the images a ROS ``CameraInfo`` describes (REP 104; sensor_msgs/CameraInfo's
        definition): ``K`` (9,) and ``D`` for a raw (distorted) image. A rectified image (all of D
        zero) is described by ``P`` (12,), whose left 3x3 is then its camera matrix, so P is used
        where it differs from K. Raises ValueError for an uncalibrated one (K[0] = 0) or an unknown
        distortion model."""
        Km = np.asarray(K, dtype=float).reshape(3, 3)
        if not Km[0, 0] > 0:
            raise ValueError("uncalibrated (K[0] = 0)")
        d = np.asarray(D, dtype=float).ravel()
        model = distortion_model or "plumb_bob"
        if model not in DISTORTION_MODELS:
            raise ValueError(f"unknown distortion model {model!r} (known: {', '.join(DISTORTION_MODELS)})")
        if P is not None and not np.any(d) and model != "equidistant":
            Pm = np.asarray(P, dtype=float).reshape(3, 4)
            if Pm[0, 0] > 0 and not np.allclose(Pm[:, :3], Km):
                Km = Pm[:, :3]
        if not (np.isclose(Km[0, 1], 0.0) and np.allclose(Km[2], [0, 0, 1])):
            raise ValueError("camera matrix with skew or a bad last row is not supported")
        return CameraModel.from_params(width, height, Km[0, 0], Km[1, 1], Km[0, 2], Km[1, 2], d, model)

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

    @property
    def fisheye(self) -> bool:
        return self.distortion_model == "equidistant"

    # -- normalised <-> distorted normalised ---------------------------------------------
    def _radial(self, r2: Array) -> tuple[Array, Array]:
        """The radial factor s(r^2) with x_d = s x (+ tangential terms) and ds/d(r^2), each (N,).

        plumb_bob: s = 1 + k1 r^2 + k2 r^4 + k3 r^6; rational_polynomial: that over
        1 + k4 r^2 + k5 r^4 + k6 r^6 (OpenCV's ``projectPoints``); equidistant: s = theta_d / r with
        theta = atan r, theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)
        (``cv2.fisheye``), by its series below r = 1e-6."""
        d = self.dist
        if self.distortion_model == "equidistant":
            k1, k2, k3, k4 = d
            r = np.sqrt(r2)
            small = r < 1e-6
            rs = np.where(small, 1.0, r)
            th = np.arctan(rs)
            t2 = th * th
            poly = 1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))
            thd = th * poly
            dthd_dth = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
            dthd_dr = dthd_dth / (1 + rs * rs)
            s = thd / rs
            ds_dr2 = (dthd_dr * rs - thd) / (rs * rs) / (2 * rs)
            s = np.where(small, 1 + (k1 - 1 / 3) * r2, s)
            ds_dr2 = np.where(small, k1 - 1 / 3, ds_dr2)
            return s, ds_dr2
        k1, k2, k3 = d[0], d[1], d[4]
        num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dnum = k1 + r2 * (2 * k2 + 3 * k3 * r2)
        if self.distortion_model == "plumb_bob":
            return num, dnum
        k4, k5, k6 = d[5], d[6], d[7]
        den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
        dden = k4 + r2 * (2 * k5 + 3 * k6 * r2)
        return num / den, (dnum * den - num * dden) / (den * den)

    def _tangential(self) -> tuple[float, float]:
        if self.distortion_model == "equidistant":
            return 0.0, 0.0
        return float(self.dist[2]), float(self.dist[3])

    def distort(self, xy: ArrayLike) -> Array:
        """Apply distortion to normalised points (N, 2) -> distorted normalised points (N, 2)."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        p1, p2 = self._tangential()
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial, _ = self._radial(r2)
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.column_stack([xd, yd])

    def _distort_jacobian(self, xy: Array) -> Array:
        """d(distort)/d(xy), shape (N, 2, 2)."""
        p1, p2 = self._tangential()
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial, dradial_dr2 = self._radial(r2)
        J = np.empty((xy.shape[0], 2, 2))
        J[:, 0, 0] = radial + x * dradial_dr2 * 2 * x + 2 * p1 * y + p2 * 6 * x
        J[:, 0, 1] = x * dradial_dr2 * 2 * y + 2 * p1 * x + p2 * 2 * y
        J[:, 1, 0] = y * dradial_dr2 * 2 * x + p1 * 2 * x + 2 * p2 * y
        J[:, 1, 1] = radial + y * dradial_dr2 * 2 * y + p1 * 6 * y + 2 * p2 * x
        return J

    def undistort(self, xy_d: ArrayLike, iterations: int = 20, tol: float = 1e-14) -> Array:
        """Invert :meth:`distort` (N, 2) -> (N, 2): Newton's method from the distorted point; for
        the equidistant model a one-dimensional Newton on theta (as ``cv2.fisheye.undistortPoints``),
        NaN where theta would reach 90 degrees."""
        xy_d = np.asarray(xy_d, dtype=float).reshape(-1, 2)
        if self.distortion_model == "equidistant":  # theta_d = theta is not the identity: never skipped
            return self._undistort_equidistant(xy_d, iterations, tol)
        if not np.any(self.dist):
            return xy_d.copy()
        xy = xy_d.copy()
        for _ in range(iterations):
            res = self.distort(xy) - xy_d
            if np.max(np.abs(res), initial=0.0) < tol:
                break
            J = self._distort_jacobian(xy)  # its 2 x 2 systems in closed form (a batched solve is slower)
            det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
            xy = xy - np.column_stack([J[:, 1, 1] * res[:, 0] - J[:, 0, 1] * res[:, 1],
                                       J[:, 0, 0] * res[:, 1] - J[:, 1, 0] * res[:, 0]]) / det[:, None]
        return xy

    def _undistort_equidistant(self, xy_d: Array, iterations: int, tol: float) -> Array:
        k1, k2, k3, k4 = self.dist
        thd = np.hypot(xy_d[:, 0], xy_d[:, 1])
        th = np.minimum(thd, np.pi / 2 * 0.999)
        for _ in range(iterations):
            t2 = th * th
            f = th * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - thd
            if np.max(np.abs(f), initial=0.0) < tol:
                break
            df = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
            th = th - f / df
        with np.errstate(invalid="ignore", divide="ignore"):
            scale = np.where(thd > 1e-12, np.tan(th) / np.where(thd > 1e-12, thd, 1.0), 1.0)
        scale = np.where((th >= 0) & (th < np.pi / 2), scale, np.nan)
        return xy_d * scale[:, None]

    def radial_monotone(self, margin: float = 1.05) -> bool:
        """Whether the radial mapping is one-to-one (its distorted radius strictly increasing) from
        the centre out to ``margin`` times the image corner's radius: the condition for the
        distortion to be invertible over the image."""
        r_corner_d = np.hypot(max(self.cx, self.width - self.cx) / self.fx, max(self.cy, self.height - self.cy) / self.fy)
        if self.distortion_model == "equidistant":
            k1, k2, k3, k4 = self.dist
            th = np.linspace(0, np.pi / 2, 2000)[:-1]
            t2 = th * th
            thd = th * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
            reach = thd >= r_corner_d * margin
            upto = int(np.argmax(reach)) + 1 if np.any(reach) else th.size
            return bool(np.any(reach)) and bool(np.all(np.diff(thd[:upto]) > 0))
        r = np.linspace(0, 4.0, 4000)[1:]
        rd = r * self._radial(r * r)[0]
        reach = rd >= r_corner_d * margin
        if not np.any(reach):
            return False
        upto = int(np.argmax(reach)) + 1
        return bool(np.all(np.diff(rd[:upto]) > 0))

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
        """Undistorted normalised coordinates of every pixel centre, shape (height, width, 2), float32,
        read-only.

        Pixel (u, v) has its centre at integer coordinates (OpenCV convention). A pure function
        of the model, memoised (the last few models): the recorder, the tracker and the odometry
        of one process (a sweep task: both, then the next task) compute a camera's grid once.
        """
        key = (self.width, self.height, self.distortion_model, np.asarray(self.K, float).tobytes(),
               np.asarray(self.dist, float).tobytes())
        g = _GRIDS.get(key)
        if g is None:
            u, v = np.meshgrid(np.arange(self.width, dtype=float), np.arange(self.height, dtype=float))
            xy = self.pixels_to_normalized(np.column_stack([u.ravel(), v.ravel()]))
            g = xy.reshape(self.height, self.width, 2).astype(np.float32)
            g.flags.writeable = False
            _GRIDS[key] = g
            while len(_GRIDS) > _GRIDS_MAX:
                _GRIDS.pop(next(iter(_GRIDS)))
        return g


# memo of CameraModel.normalized_grid (a pure function of the model; ~2.4 MB per 640x480 grid)
_GRIDS: dict[tuple, NDArray[np.float32]] = {}
_GRIDS_MAX = 16


def srgb_to_linear(x: NDArray) -> NDArray:
    """sRGB-encoded values in [0, 1] -> linear light in [0, 1] (IEC 61966-2-1): the transfer curve
    of a camera with ``gamma = "srgb"`` undone."""
    x = np.asarray(x, np.float64)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(y: NDArray) -> NDArray:
    """Linear light in [0, 1] -> sRGB-encoded values in [0, 1] (clipped)."""
    y = np.clip(np.asarray(y, np.float64), 0.0, 1.0)
    return np.where(y <= 0.0031308, 12.92 * y, 1.055 * y ** (1 / 2.4) - 0.055)


def sphere_centre_normalized(xy_silhouette: ArrayLike, depth: ArrayLike, radius: float) -> Array:
    """The projection of a sphere's centre from the centre of its silhouette (both undistorted,
    normalised (N, 2)); ``depth`` (N,) is the centre's z in the camera frame [m] (NaN: unchanged).

    Under a pinhole a sphere of radius r centred at C = (X, Y, Z) (camera frame) images as the
    section of its tangent cone (half-angle asin(r / |C|)) by the plane z = 1: an ellipse centred
    at (X, Y) Z / (Z^2 - r^2), the centre's projection (X, Y) / Z pushed away from the principal
    point by the factor 1 / (1 - r^2 / Z^2) (along the radial line the ellipse spans
    tan(theta +- alpha); half their sum is sin(theta) cos(theta) / (cos^2 theta - sin^2 alpha)).
    A blob's area centroid is that ellipse's centre, so the projected centre is the centroid
    scaled by 1 - r^2 / Z^2: 1.6e-4 for a 25 mm marker at 2 m, 0.05-0.1 px at the image's edge,
    a magnification that wand calibration would otherwise absorb as a scale error of the rig."""
    xy = np.asarray(xy_silhouette, dtype=float).reshape(-1, 2)
    z = np.asarray(depth, dtype=float).reshape(-1)
    s = 1.0 - radius * radius / np.where(np.isfinite(z) & (z > radius), z * z, np.inf)
    return xy * s[:, None]
