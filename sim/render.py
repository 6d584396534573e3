"""Image rendering for the external rig and the onboard camera.

External cameras: each marker is a sphere and the airframe an ellipsoid (a calibration wand's rod
and posts capped cylinders, ``Vehicle.rods``); every pixel of their
bounding box is supersampled (4 x 4 rays through the distorted lens model), the rays are
intersected exactly with the spheres and the ellipsoid (nearest hit wins, so markers are hidden
by each other and by the body, and by the arms when the rig has them), shaded with hemispherical
overhead lighting plus, when the rig has a sun (``lighting.specular``), a Blinn-Phong highlight on
the spheres; translucent propeller discs are laid over what lies behind them; everything is
composited over the background with the sub-pixel coverage (anti-aliasing). A camera with the
realistic sensor keys is composited in linear light and exposed through ``sim/sensor.py``
(optics blur, vignetting, shot and read noise, the sRGB curve). A rolling shutter
(``readout_s``) exposes each supersample row at its own time: its rays meet the vehicle where the
trajectory has it then. Motion blur averages several renders over the exposure. Gain, saturation, read noise and JPEG follow. Blob centroids are
therefore only as good as the rendering: nothing is added to true pixel positions.

Onboard camera: every pixel's ray (through the distorted lens) meets the ground plane z = 0; the
plane-to-image map is a homography, applied exactly to each pixel's undistorted coordinates, and
the ground texture is sampled with trilinear mip-mapping (two pyramid levels blended) to avoid
aliasing when high.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from sim.car import board_texture, car_boxes
from sim.sensor import Sensor
from sim.world import GroundTexture
from uavtrack.core.target import TargetSpec
from uavtrack.frames import invert_T
from uavtrack.rig import Camera, Rig

U8 = NDArray[np.uint8]
PoseOfRow = Callable[[NDArray], NDArray]  # image rows v (k,) [px] -> T_world_body (k, 4, 4) at their exposure
SUPERSAMPLE = 4  # supersampling per axis for small markers


@dataclass
class MarkerTruth:
    """Truth for one marker in one external image (for tests and detection benchmarks)."""

    visible_fraction: float  # fraction of its silhouette that is not hidden (0 if out of frame)
    in_frame: bool  # whole silhouette inside the image


class NoiseBank:
    """Pre-drawn Gaussian read noise, split into saturating positive and negative parts; a frame
    takes a random window, so adding noise costs two saturating uint8 additions."""

    def __init__(self, rng: np.random.Generator, shape: tuple[int, ...], sigma: float, pad: int = 64):
        n = rng.normal(0.0, sigma, size=(shape[0] + pad, shape[1] + pad) + shape[2:]).round()
        self.pos = np.clip(n, 0, 255).astype(np.uint8)
        self.neg = np.clip(-n, 0, 255).astype(np.uint8)
        self.shape = shape
        self.pad = pad

    def apply(self, img: U8, rng: np.random.Generator, scale: float = 1.0) -> U8:
        if scale <= 0:
            return img
        oy, ox = rng.integers(0, self.pad, size=2)
        h, w = self.shape[:2]
        p, n = self.pos[oy:oy + h, ox:ox + w], self.neg[oy:oy + h, ox:ox + w]
        if rng.integers(0, 2):
            p, n = n, p
        if scale != 1.0:
            p = cv2.convertScaleAbs(p, alpha=scale)
            n = cv2.convertScaleAbs(n, alpha=scale)
        return cv2.subtract(cv2.add(img, p), n)


class ExternalRenderer:
    """Renders one external camera (BGR uint8)."""

    def __init__(self, rig: Rig, cam: Camera, background: U8, rng: np.random.Generator):
        self.rig = rig
        self.cam = cam
        self.model = cam.model
        self.T_cam_world = cam.T_cam_parent
        self.R_world_cam = cam.T_parent_cam[:3, :3]
        self.background = background
        grid = self.model.normalized_grid()
        self.grid_x = np.ascontiguousarray(grid[:, :, 0])
        self.grid_y = np.ascontiguousarray(grid[:, :, 1])
        self.noise = NoiseBank(rng, background.shape, cam.noise_sigma)
        v = rig.vehicle
        self.marker_rgb = np.array([rig.colours[m.colour].rgb for m in v.markers], float)
        self.body_rgb = v.body_rgb.astype(float)
        self.ambient = rig.ambient
        # the realistic camera (sim/sensor.py): radiance in linear light
        self.sensor: Sensor | None = None
        if cam.realistic_sensor:
            self.sensor = Sensor(cam, background.shape, np.random.default_rng(rng.integers(2**63)))
            self.marker_rgb = self.sensor.linear(np.round(self.marker_rgb).astype(np.uint8)).astype(float)
            self.body_rgb = self.sensor.linear(np.round(self.body_rgb).astype(np.uint8)).astype(float)
            self.bg_linear = self.sensor.linear(background)
            self.bg_blurred = self.sensor.blur(self.bg_linear)
        # the arms (ellipsoids from the body origin to each propeller hub) and the propeller discs
        self.arms: list[tuple[NDArray, NDArray, NDArray]] = []  # (centre (3,), R_body_arm (3, 3), radii (3,))
        if v.arm_radius > 0:
            for hub, _ in v.propellers:
                L = float(np.linalg.norm(hub))
                x = hub / max(L, 1e-9)
                z = np.array([0.0, 0.0, 1.0]) - x[2] * x
                z /= np.linalg.norm(z)
                self.arms.append((hub / 2, np.column_stack([x, np.cross(z, x), z]),
                                  np.array([L / 2, v.arm_radius, v.arm_radius])))
        # capped cylinders (a wand's rod and posts): (centre (3,), R_body_rod (3, 3), half-length, radius)
        self.rods: list[tuple[NDArray, NDArray, float, float]] = []
        for p0, p1, r in v.rods:
            ax = np.asarray(p1, float) - np.asarray(p0, float)
            L = float(np.linalg.norm(ax))
            x = ax / max(L, 1e-12)
            z = np.cross(x, [1.0, 0.0, 0.0] if abs(x[0]) < 0.9 else [0.0, 1.0, 0.0])
            z /= np.linalg.norm(z)
            self.rods.append(((np.asarray(p0, float) + np.asarray(p1, float)) / 2, np.column_stack([x, np.cross(z, x), z]),
                              L / 2, float(r)))
        self.sun_cam = self.T_cam_world[:3, :3] @ rig.sun  # towards the sun, camera frame

    def _footprint(self, T_world_body: NDArray) -> tuple[NDArray, NDArray, NDArray] | None:
        """(centres (n, 3) in the camera [m], their pixels (n, 2), their radii on the image
        (n,) [px, generous]) of the markers, the body, the arms and the propeller discs at one pose
        (n = M + 1 + arms + discs), or None when something is too close to the camera or behind it."""
        v = self.rig.vehicle
        T_cam_body = self.T_cam_world @ T_world_body
        extra = np.array([a[0] for a in self.arms] + [c for c, _, _, _ in self.rods]
                         + [hub for hub, _ in v.propellers]).reshape(-1, 3)
        centres = np.vstack([v.marker_positions_body @ T_cam_body[:3, :3].T + T_cam_body[:3, 3], T_cam_body[:3, 3],
                             extra @ T_cam_body[:3, :3].T + T_cam_body[:3, 3]])
        radii = np.concatenate([np.full(len(v.markers), v.marker_radius), [v.body_radii.max()],
                                [a[2].max() for a in self.arms], [h + r for _, _, h, r in self.rods],
                                [r for _, r in v.propellers]])
        if np.any(centres[:, 2] <= radii + 0.05):
            return None
        uv = self.model.project(centres)
        return centres, uv, np.maximum(self.model.fx, self.model.fy) * radii / centres[:, 2] * 1.25 + 2.0

    def render_radiance(self, pose: NDArray | PoseOfRow
                        ) -> tuple[NDArray | None, tuple[int, int, int, int], list[MarkerTruth]]:
        """Render the vehicle during one exposure.

        ``pose``: T_world_body (4, 4) for a global shutter, or for a rolling shutter a function
        from image rows v (k,) [px] to the poses (k, 4, 4) at each row's exposure: every supersample
        row is then intersected with the vehicle where it was when that row was exposed.
        Returns (fg, bbox, truth): fg (h, w, 4) float32 = premultiplied RGB sum and coverage
        over the bbox (x0, y0, x1, y1) [px, exclusive], or None when nothing is in view.
        """
        v = self.rig.vehicle
        m = self.model
        nm = len(v.markers)
        truth = [MarkerTruth(0.0, False) for _ in range(nm)]
        if callable(pose):  # the footprint over the readout: union of the first and last rows'
            ends = pose(np.array([0.0, m.height - 1.0]))
            fps = [self._footprint(T) for T in ends]
        else:
            fps = [self._footprint(pose)]
        if any(f is None for f in fps):
            return None, (0, 0, 0, 0), truth  # too close or behind: not rendered
        lo = np.min([f[1] - f[2][:, None] for f in fps], axis=0)  # (M+1, 2) per object, over the readout
        hi = np.max([f[1] + f[2][:, None] for f in fps], axis=0)
        r_px = np.min([f[2] for f in fps], axis=0)
        x0, x1 = int(np.floor(lo[:, 0].min())), int(np.ceil(hi[:, 0].max())) + 1
        y0, y1 = int(np.floor(lo[:, 1].min())), int(np.ceil(hi[:, 1].max())) + 1
        in_frame = [bool(lo[i, 0] >= 0 and hi[i, 0] < m.width and lo[i, 1] >= 0 and hi[i, 1] < m.height)
                    for i in range(nm)]
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, m.width), min(y1, m.height)
        if x1 <= x0 or y1 <= y0:
            return None, (0, 0, 0, 0), truth
        w, h = x1 - x0, y1 - y0
        # supersampling: 4 x 4 while markers are small, 2 x 2 once they span more than ~4 px radius
        SS = SUPERSAMPLE if r_px[:nm].min() < 6.0 else 2
        # supersample positions (pixel centres at integers); rays through the lens model
        off = (np.arange(SS) + 0.5) / SS - 0.5
        us = (x0 + np.arange(w)[:, None] + off[None, :]).ravel().astype(np.float32)
        vs = (y0 + np.arange(h)[:, None] + off[None, :]).ravel().astype(np.float32)
        mu, mv = np.meshgrid(us, vs)
        rx = cv2.remap(self.grid_x, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        ry = cv2.remap(self.grid_y, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        # the pose per supersample row (k = 1 for a global shutter: broadcast over the rows)
        Tw = _rows_pose(pose, vs.astype(np.float64)) if callable(pose) else pose[None]  # (k, 4, 4)
        T_cb = self.T_cam_world[None] @ Tw
        R_cb, t_cb = T_cb[:, :3, :3], T_cb[:, :3, 3]
        c_rows = np.einsum("kij,mj->kmi", R_cb, v.marker_positions_body) + t_cb[:, None, :]  # (k, M, 3)
        R_bc = np.transpose(R_cb, (0, 2, 1))
        inv_r = 1.0 / v.body_radii
        o_rows = np.einsum("kij,kj->ki", R_bc, -t_cb) * inv_r  # (k, 3) camera centre, body axes scaled
        zr_rows = Tw[:, 2, :3]  # (k, 3) world z of the body axes

        def rows(a: NDArray, a0: int, a1: int) -> NDArray:
            return a if len(a) == 1 else a[a0:a1]

        n_arm, n_rod, n_disc = len(self.arms), len(self.rods), len(v.propellers)
        n_obj = nm + 1 + n_arm + n_rod  # opaque: markers, body, arms, rods; the discs are translucent, after them
        # z-buffer over the supersamples: nearest depth, object id (-1: background) and shade
        zbuf = np.full(rx.shape, np.inf, np.float32)
        ibuf = np.full(rx.shape, -1, np.int8)
        sbuf = np.zeros(rx.shape, np.float32)
        hbuf = np.zeros(rx.shape, np.float32) if self.rig.specular > 0 else None  # specular highlight
        R_world_cam_z = self.R_world_cam[2, :]
        n_sil = np.zeros(nm, int)
        boxes = []
        for i in range(n_obj + n_disc):
            # only the object's own sub-box of samples
            sx0 = max(int((lo[i, 0] - x0) * SS), 0)
            sx1 = min(int(np.ceil((hi[i, 0] - x0) * SS)), w * SS)
            sy0 = max(int((lo[i, 1] - y0) * SS), 0)
            sy1 = min(int(np.ceil((hi[i, 1] - y0) * SS)), h * SS)
            boxes.append((sy0, sy1, sx0, sx1))
            if sx1 <= sx0 or sy1 <= sy0 or i >= n_obj:
                continue
            x = rx[sy0:sy1, sx0:sx1].astype(np.float64)
            y = ry[sy0:sy1, sx0:sx1].astype(np.float64)
            spec = None
            if i < nm:  # sphere: |lam d - c|^2 = r^2 with d = (x, y, 1)
                c = rows(c_rows[:, i], sy0, sy1)  # (k, 3)
                c0, c1, c2 = c[:, 0:1], c[:, 1:2], c[:, 2:3]
                dd = x * x + y * y + 1.0
                dc = x * c0 + y * c1 + c2
                disc = dc * dc - dd * ((c * c).sum(1)[:, None] - v.marker_radius**2)
                hit = disc >= 0
                lam = (dc - np.sqrt(np.where(hit, disc, 0.0))) / dd
                nz = ((lam * x - c0) * R_world_cam_z[0] + (lam * y - c1) * R_world_cam_z[1]
                      + (lam - c2) * R_world_cam_z[2]) / v.marker_radius
                if hbuf is not None:  # Blinn-Phong: (n . h)^s, h halfway between the sun and the eye
                    l_c = self.sun_cam
                    inv_d = 1.0 / np.sqrt(dd)
                    h0, h1, h2 = l_c[0] - x * inv_d, l_c[1] - y * inv_d, l_c[2] - inv_d
                    inv_h = 1.0 / np.sqrt(h0 * h0 + h1 * h1 + h2 * h2)
                    ndh = ((lam * x - c0) * h0 + (lam * y - c1) * h1 + (lam - c2) * h2) * inv_h / v.marker_radius
                    spec = np.maximum(ndh, 0.0) ** self.rig.shininess
            elif i == nm:  # the airframe: in body axes scaled to the unit sphere, ray o_e + lam d_e
                hit, lam, nz = _ellipsoid_hit(x, y, rows(R_bc, sy0, sy1), rows(o_rows, sy0, sy1), inv_r,
                                              rows(zr_rows, sy0, sy1))
            elif i >= nm + 1 + n_arm:  # a rod: a capped cylinder in its own axes (x along it)
                cr, Rr, hr, rr = self.rods[i - nm - 1 - n_arm]
                o_b = rows(o_rows, sy0, sy1) * v.body_radii  # camera centre in the body frame
                A = np.einsum("ji,kjl->kil", Rr, rows(R_bc, sy0, sy1))  # R_rod_body R_body_cam
                hit, lam, nz = _cylinder_hit(x, y, A, (o_b - cr) @ Rr, hr, rr, rows(zr_rows, sy0, sy1) @ Rr)
            else:  # an arm: the same in the arm's own axes
                ca, Ra, ra = self.arms[i - nm - 1]
                inv_ra = 1.0 / ra
                A = np.einsum("ji,kjl->kil", Ra, rows(R_bc, sy0, sy1))  # R_arm_body R_body_cam
                o_b = rows(o_rows, sy0, sy1) * v.body_radii  # camera centre in the body frame
                hit, lam, nz = _ellipsoid_hit(x, y, A, ((o_b - ca) @ Ra) * inv_ra, inv_ra,
                                              rows(zr_rows, sy0, sy1) @ Ra)
            hit &= lam > 0
            if i < nm:
                n_sil[i] = int(hit.sum())
            zb = zbuf[sy0:sy1, sx0:sx1]
            closer = hit & (lam < zb)
            zb[closer] = lam[closer]
            ibuf[sy0:sy1, sx0:sx1][closer] = min(i, nm)  # arms take the body's colour
            sbuf[sy0:sy1, sx0:sx1][closer] = (self.ambient + (1 - self.ambient) * 0.5 * (1 + nz))[closer]
            if hbuf is not None:
                hbuf[sy0:sy1, sx0:sx1][closer] = spec[closer] if spec is not None else 0.0
        rgb = np.vstack([self.marker_rgb, self.body_rgb, np.zeros(3)]).astype(np.float32)  # id -1 -> row nm + 1
        any_hit = ibuf >= 0
        col = rgb[ibuf] * sbuf[..., None]  # background rows give 0 (sbuf = 0 there)
        if hbuf is not None:  # a white highlight of `specular` x full scale
            col += (hbuf * np.float32(255.0 * self.rig.specular))[..., None]
        fg = np.concatenate([col, any_hit[..., None].astype(np.float32)], axis=-1)
        for j, (hub, r_p) in enumerate(v.propellers):  # translucent discs in the body's x-y plane at the hub
            sy0, sy1, sx0, sx1 = boxes[n_obj + j]
            if sx1 <= sx0 or sy1 <= sy0:
                continue
            x = rx[sy0:sy1, sx0:sx1].astype(np.float64)
            y = ry[sy0:sy1, sx0:sx1].astype(np.float64)
            Rk = rows(R_cb, sy0, sy1)
            n_c = Rk[:, :, 2]  # (k, 3) body z in the camera
            h_c = Rk @ hub + rows(t_cb, sy0, sy1)  # (k, 3) hub in the camera
            den = n_c[:, 0:1] * x + n_c[:, 1:2] * y + n_c[:, 2:3]
            lam = (n_c * h_c).sum(1)[:, None] / np.where(np.abs(den) > 1e-12, den, 1e-12)
            d0, d1, d2 = lam * x - h_c[:, 0:1], lam * y - h_c[:, 1:2], lam - h_c[:, 2:3]
            on = (lam > 0) & (d0 * d0 + d1 * d1 + d2 * d2 < r_p * r_p) & (lam < zbuf[sy0:sy1, sx0:sx1])
            if not on.any():
                continue
            a_p = np.float32(v.propeller_opacity)
            shade = self.ambient + (1 - self.ambient) * 0.5 * (1 + abs(float(rows(zr_rows, sy0, sy1)[:, 2].mean())))
            f = fg[sy0:sy1, sx0:sx1]
            f[on] = (1 - a_p) * f[on] + a_p * np.append(self.body_rgb * shade, 1.0).astype(np.float32)
        fg = fg.reshape(h, SS, w, SS, 4).sum(axis=(1, 3)) * (1.0 / (SS * SS))
        for i in range(nm):
            sy0, sy1, sx0, sx1 = boxes[i]
            vis = int((ibuf[sy0:sy1, sx0:sx1] == i).sum()) if n_sil[i] else 0
            truth[i] = MarkerTruth(float(vis / n_sil[i]) if n_sil[i] else 0.0, bool(in_frame[i] and n_sil[i] > 0))
        return fg.astype(np.float32), (x0, y0, x1, y1), truth

    def render(self, poses: list[NDArray] | list[PoseOfRow], gain: float, blinded: bool, rng: np.random.Generator,
               noise_scale: float = 1.0) -> tuple[U8, list[MarkerTruth]]:
        """Render one exposure: ``poses`` are the vehicle at sub-exposure instants (averaged: motion
        blur), each T_world_body or, for a rolling shutter, a function of the image row
        (:meth:`render_radiance`); the middle one gives the marker truth."""
        renders = [self.render_radiance(T) for T in poses]
        truth_mid = renders[len(renders) // 2][2]
        if blinded:
            truth_mid = [MarkerTruth(0.0, t.in_frame) for t in truth_mid]
        if self.sensor is not None:
            return self._expose(renders, gain, blinded, rng, noise_scale), truth_mid
        img = self.background.copy()
        comp = _accumulate(renders)
        if comp is not None:
            acc, (x0, y0, x1, y1) = comp
            bg = img[y0:y1, x0:x1].astype(np.float32)
            out = acc[..., 2::-1] + (1.0 - acc[..., 3:4]) * bg  # fg is RGB, image BGR
            img[y0:y1, x0:x1] = np.clip(out + 0.5, 0, 255).astype(np.uint8)
        if blinded:
            img = np.full_like(img, 6)
        elif gain != 1.0:
            img = cv2.convertScaleAbs(img, alpha=gain)
        return self.noise.apply(img, rng, noise_scale), truth_mid

    def _expose(self, renders: list, gain: float, blinded: bool, rng: np.random.Generator, noise_scale: float) -> U8:
        """The realistic camera (sim/sensor.py): the renders composited over the background in
        linear light, the optics' blur over the changed region only (the background's is
        precomputed), then vignetting, gain, noise and the sRGB curve over the whole image."""
        sen = self.sensor
        assert sen is not None
        if blinded:
            return np.full_like(self.background, 6)
        irr = self.bg_blurred.copy()
        comp = _accumulate(renders)
        if comp is not None:
            acc, (x0, y0, x1, y1) = comp
            H, W = irr.shape[:2]
            m = sen.margin
            X0, Y0, X1, Y1 = max(x0 - 2 * m, 0), max(y0 - 2 * m, 0), min(x1 + 2 * m, W), min(y1 + 2 * m, H)
            lin = self.bg_linear[Y0:Y1, X0:X1].copy()
            sub = lin[y0 - Y0:y1 - Y0, x0 - X0:x1 - X0]
            sub[:] = acc[..., 2::-1] + (1.0 - acc[..., 3:4]) * sub  # fg is RGB, image BGR
            bl = sen.blur(lin)
            ix0, iy0 = max(x0 - m, 0), max(y0 - m, 0)
            ix1, iy1 = min(x1 + m, W), min(y1 + m, H)
            irr[iy0:iy1, ix0:ix1] = bl[iy0 - Y0:iy1 - Y0, ix0 - X0:ix1 - X0]
        return sen.expose(irr, gain, rng, noise_scale)


def _accumulate(renders: list) -> tuple[NDArray, tuple[int, int, int, int]] | None:
    """The mean of the sub-exposures' foregrounds (premultiplied RGB + coverage, float32) over the
    union of their boxes (x0, y0, x1, y1), or None when none has anything in view."""
    boxes = [b for fg, b, _ in renders if fg is not None]
    if not boxes:
        return None
    x0, y0 = min(b[0] for b in boxes), min(b[1] for b in boxes)
    x1, y1 = max(b[2] for b in boxes), max(b[3] for b in boxes)
    acc = np.zeros((y1 - y0, x1 - x0, 4), np.float32)
    for fg, b, _ in renders:
        if fg is not None:
            acc[b[1] - y0:b[3] - y0, b[0] - x0:b[2] - x0] += fg
    acc /= len(renders)
    return acc, (x0, y0, x1, y1)


ROW_KNOTS = 9  # rolling shutter: poses evaluated at this many rows of the box, interpolated between


def _rows_pose(pose: PoseOfRow, v: NDArray) -> NDArray:
    """The poses (k, 4, 4) of rows v (k,) [px]: ``pose`` at ROW_KNOTS rows spanning them, linearly
    interpolated element-wise in between (the body turns by at most ~0.01 rad between knots over a
    readout: the interpolated rotation is off orthonormal by ~1e-5, a few um at the markers)."""
    if len(v) <= ROW_KNOTS:
        return pose(v)
    knots = np.linspace(v.min(), v.max(), ROW_KNOTS)
    Tk = pose(knots).reshape(ROW_KNOTS, 16)
    out = np.empty((len(v), 16))
    for j in range(16):
        out[:, j] = np.interp(v, knots, Tk[:, j])
    return out.reshape(-1, 4, 4)


def _ellipsoid_hit(x: NDArray, y: NDArray, A: NDArray, o_e: NDArray, inv_r: NDArray, zr: NDArray
                   ) -> tuple[NDArray, NDArray, NDArray]:
    """Rays d = (x, y, 1) (camera) against an ellipsoid: in its axes scaled to the unit sphere the
    ray is o_e + lam d_e with d_e = diag(inv_r) A d. A (k, 3, 3): R_ellipsoid_cam per supersample
    row (k = 1: all rows), o_e (k, 3) the camera centre there, zr (k, 3) the world z of the
    ellipsoid's axes. Returns (hit, lam, world z of the surface normal), each shaped like x."""
    oe0, oe1, oe2 = o_e[:, 0:1], o_e[:, 1:2], o_e[:, 2:3]
    d_e0 = (A[:, 0, 0, None] * x + A[:, 0, 1, None] * y + A[:, 0, 2, None]) * inv_r[0]
    d_e1 = (A[:, 1, 0, None] * x + A[:, 1, 1, None] * y + A[:, 1, 2, None]) * inv_r[1]
    d_e2 = (A[:, 2, 0, None] * x + A[:, 2, 1, None] * y + A[:, 2, 2, None]) * inv_r[2]
    a = d_e0 * d_e0 + d_e1 * d_e1 + d_e2 * d_e2
    b = d_e0 * oe0 + d_e1 * oe1 + d_e2 * oe2
    disc = b * b - a * ((o_e * o_e).sum(1)[:, None] - 1.0)
    hit = disc >= 0
    lam = (-b - np.sqrt(np.where(hit, disc, 0.0))) / a
    # normal = gradient of the ellipsoid in its axes; its world z
    g0 = (oe0 + lam * d_e0) * inv_r[0]
    g1 = (oe1 + lam * d_e1) * inv_r[1]
    g2 = (oe2 + lam * d_e2) * inv_r[2]
    nz = ((g0 * zr[:, 0:1] + g1 * zr[:, 1:2] + g2 * zr[:, 2:3])
          / np.maximum(np.sqrt(g0 * g0 + g1 * g1 + g2 * g2), 1e-12))
    return hit, lam, nz


def _cylinder_hit(x: NDArray, y: NDArray, A: NDArray, o_b: NDArray, half: float, r: float, zr: NDArray
                  ) -> tuple[NDArray, NDArray, NDArray]:
    """Rays d = (x, y, 1) (camera) against a cylinder of radius ``r`` along its x axis from -half to
    +half, with flat caps: A (k, 3, 3) R_cylinder_cam per supersample row, o_b (k, 3) the camera
    centre in the cylinder's axes, zr (k, 3) the world z of its axes. Returns (hit, lam, world z of
    the surface normal) of the nearest surface in front, each shaped like x."""
    o0, o1, o2 = o_b[:, 0:1], o_b[:, 1:2], o_b[:, 2:3]
    d0 = A[:, 0, 0, None] * x + A[:, 0, 1, None] * y + A[:, 0, 2, None]
    d1 = A[:, 1, 0, None] * x + A[:, 1, 1, None] * y + A[:, 1, 2, None]
    d2 = A[:, 2, 0, None] * x + A[:, 2, 1, None] * y + A[:, 2, 2, None]
    # the side: (o1 + lam d1)^2 + (o2 + lam d2)^2 = r^2, the nearer root, within the length
    a = d1 * d1 + d2 * d2
    b = d1 * o1 + d2 * o2
    disc = b * b - a * (o1 * o1 + o2 * o2 - r * r)
    side = (disc >= 0) & (a > 1e-18)
    lam_s = np.where(side, (-b - np.sqrt(np.where(side, disc, 0.0))) / np.where(side, a, 1.0), 0.0)
    side &= (lam_s > 0) & (np.abs(o0 + lam_s * d0) <= half)
    lam = np.where(side, lam_s, np.inf)
    nz = np.where(side, ((o1 + lam_s * d1) * zr[:, 1:2] + (o2 + lam_s * d2) * zr[:, 2:3]) / r, 0.0)
    for sgn in (-1.0, 1.0):  # the caps: the planes x = -+half, within the radius
        ok_d = np.abs(d0) > 1e-18
        lam_c = np.where(ok_d, (sgn * half - o0) / np.where(ok_d, d0, 1.0), 0.0)
        yc, zc = o1 + lam_c * d1, o2 + lam_c * d2
        cap = ok_d & (lam_c > 0) & (yc * yc + zc * zc <= r * r) & (lam_c < lam)
        lam = np.where(cap, lam_c, lam)
        nz = np.where(cap, sgn * zr[:, 0:1], nz)
    hit = np.isfinite(lam)
    return hit, np.where(hit, lam, 0.0), nz


class OnboardRenderer:
    """Renders the onboard downward camera (grey uint8) over the ground texture.

    Two exact stages: the ground-to-ideal-image homography (``cv2.warpPerspective`` of the
    texture into an undistorted canvas large enough for the lens' field of view), then the fixed
    lens distortion (``cv2.remap`` with a map computed once from the camera model).
    """

    def __init__(self, rig: Rig, ground: GroundTexture, rng: np.random.Generator):
        self.cam = rig.onboard
        self.model = m = rig.onboard.model
        self.ground = ground
        g = m.normalized_grid().astype(np.float64)  # (H, W, 2) undistorted normalised coords per pixel
        # ideal canvas: same focal length, big enough to hold every pixel's undistorted position
        u = m.fx * g[:, :, 0] + m.cx
        v = m.fy * g[:, :, 1] + m.cy
        self.pad_x = int(np.ceil(max(0.0, -u.min(), u.max() - (m.width - 1)))) + 2
        self.pad_y = int(np.ceil(max(0.0, -v.min(), v.max() - (m.height - 1)))) + 2
        self.canvas = (m.width + 2 * self.pad_x, m.height + 2 * self.pad_y)
        self.K_canvas = m.K.copy()
        self.K_canvas[0, 2] += self.pad_x
        self.K_canvas[1, 2] += self.pad_y
        self.map1, self.map2 = cv2.convertMaps((u + self.pad_x).astype(np.float32),
                                               (v + self.pad_y).astype(np.float32), cv2.CV_16SC2)
        self.noise = NoiseBank(rng, (m.height, m.width), self.cam.noise_sigma)
        self.K_canvas_inv = np.linalg.inv(self.K_canvas)
        self.sensor = (Sensor(self.cam, (m.height, m.width), np.random.default_rng(rng.integers(2**63)))
                       if self.cam.realistic_sensor else None)
        self.car: tuple[TargetSpec, list[U8], float] | None = None

    def _sample(self, T_world_cam: NDArray, level: int, detail: bool = False) -> U8:
        R, C = T_world_cam[:3, :3], T_world_cam[:3, 3]
        if detail:
            tex = self.ground.detail[level]
            s = self.ground.detail_size_m / self.ground.detail[0].shape[0] * 2**level
        else:
            tex = self.ground.levels[level]
            s = self.ground.metres_per_px * 2**level
        half = self.ground.size_m / 2
        # normalised (x, y, 1) -> ground (X, Y, 1): rows C_x M_z - C_z M_x, C_y M_z - C_z M_y, M_z (M = R_world_cam)
        H_ground_norm = np.vstack([C[0] * R[2] - C[2] * R[0], C[1] * R[2] - C[2] * R[1], R[2]])
        # texture pixel of a ground point: level-0 pixel j is centred at (j + 0.5) s0, and pyrDown centres
        # level-l pixel i on level-0 pixel 2^l i, i.e. at (2^l i + 0.5) s0 (not at (i + 0.5) s_l: that
        # would shift each level by (2^l - 1) / 2 texels, and the ground would slide as the camera
        # climbs through the levels of detail)
        off = half / s - 0.5 / 2**level
        A = np.array([[1 / s, 0, off], [0, 1 / s, off], [0, 0, 1]])
        M = A @ H_ground_norm @ self.K_canvas_inv  # canvas pixel -> texture pixel
        # keep texture coordinates near the first period (the texture repeats every n px)
        n = tex.shape[0]
        c = M @ np.array([self.canvas[0] / 2, self.canvas[1] / 2, 1.0])
        if c[2] != 0:
            shift = np.floor(c[:2] / c[2] / n) * n
            M = np.array([[1, 0, -shift[0]], [0, 1, -shift[1]], [0, 0, 1]]) @ M
        return cv2.warpPerspective(tex, M, self.canvas, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                   borderMode=cv2.BORDER_WRAP)

    def set_car(self, target: TargetSpec) -> None:
        """Draw a car carrying the board of ``target`` (sim/car.py) whenever :meth:`render` is given its pose."""
        tex, S = board_texture(target)
        pyr = [tex]
        while pyr[-1].shape[0] > 32:
            pyr.append(cv2.pyrDown(pyr[-1]))
        self.car = (target, pyr, S)

    def _draw_car(self, img: U8, T_world_cam: NDArray, T_world_pad: NDArray) -> None:
        """The car over the ground in the undistorted canvas: its two boxes' faces that look at the
        camera as flat-shaded polygons (body, then cabin: painter's order seen from above), then the
        board on the cabin roof (its texture through the roof's homography, mip-mapped). A face with
        a corner behind the camera is left out (the car is then mostly out of view)."""
        assert self.car is not None
        target, pyr, S = self.car
        T_cam_pad = invert_T(T_world_cam) @ T_world_pad
        R, t = T_cam_pad[:3, :3], T_cam_pad[:3, 3]
        cam_in_pad = -R.T @ t
        K = self.K_canvas
        for (lo, hi), shade in zip(car_boxes(target)[::-1], ((70, 95), (80, 110))):
            for axis in range(3):
                for side, bound in ((0, lo), (1, hi)):
                    # the face looks at the camera when the camera is beyond its plane
                    if (cam_in_pad[axis] - bound[axis]) * (1 if side else -1) <= 0:
                        continue
                    a, b = [i for i in range(3) if i != axis]
                    quad = []
                    for ua, ub in ((0, 0), (1, 0), (1, 1), (0, 1)):
                        P = np.empty(3)
                        P[axis] = bound[axis]
                        P[a] = (lo, hi)[ua][a]
                        P[b] = (lo, hi)[ub][b]
                        quad.append(P)
                    Xc = np.array(quad) @ R.T + t
                    if np.any(Xc[:, 2] < 0.05):
                        continue
                    uv = (Xc @ K.T)[:, :2] / Xc[:, 2:3]
                    if np.any(np.abs(uv) > 1e5):
                        continue
                    cv2.fillConvexPoly(img, np.round(uv * 16).astype(np.int32), shade[1] if axis == 2 else shade[0],
                                       cv2.LINE_AA, shift=4)
        if t[2] <= 0.02 or R[2, 2] > -0.05:  # the roof from below or edge-on
            return
        gsd = t[2] / max(-R[2, 2], 1e-3) / self.model.fx
        lvl = int(np.clip(np.floor(np.log2(max(gsd / (S / pyr[0].shape[0]), 1.0))), 0, len(pyr) - 1))
        tex = pyr[lvl]
        s = S / tex.shape[0]
        A = np.array([[s, 0.0, -S / 2 + 0.5 * s], [0.0, -s, S / 2 - 0.5 * s], [0.0, 0.0, 1.0]])  # texel -> pad (x, y)
        H = K @ np.column_stack([R[:, 0], R[:, 1], t]) @ A
        cv2.warpPerspective(tex, H, self.canvas, dst=img, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT)

    def render_ideal(self, T_world_body: NDArray, T_world_pad: NDArray | None = None) -> U8:
        """Undistorted canvas image of the ground (and the car, given its board's pose) for one body pose."""
        img = self._ground_ideal(T_world_body)
        if T_world_pad is not None and self.car is not None:
            img = img.copy()
            self._draw_car(img, T_world_body @ self.cam.T_parent_cam, T_world_pad)
        return img

    def _ground_ideal(self, T_world_body: NDArray) -> U8:
        T_world_cam = T_world_body @ self.cam.T_parent_cam
        R, C = T_world_cam[:3, :3], T_world_cam[:3, 3]
        w_z = R[2, 2]  # world z of the optical axis
        if w_z > -0.2 or C[2] <= 0:  # looking at the horizon or from below the ground: a flat wall
            return np.full((self.canvas[1], self.canvas[0]), 110, np.uint8)
        gsd = C[2] / -w_z / self.model.fx
        lod = np.log2(max(gsd / self.ground.metres_per_px, 1e-9))
        nlev = len(self.ground.levels)
        if lod <= 0:
            img = self._sample(T_world_cam, 0)
            # below the base texture's resolution: modulate with the fine grain, at its own level of detail
            wgt = float(np.clip(-lod / 1.5, 0.0, 1.0)) * 0.45
            if self.ground.detail and wgt > 0.02:
                s_d = self.ground.detail_size_m / self.ground.detail[0].shape[0]
                ld = int(np.clip(np.round(np.log2(max(gsd / s_d, 1.0))), 0, len(self.ground.detail) - 1))
                g = self._sample(T_world_cam, ld, detail=True).astype(np.float32) - 128.0
                img = np.clip(img * (1.0 + wgt * g / 128.0), 0, 255).astype(np.uint8)
            return img
        l0 = min(int(np.floor(lod)), nlev - 2)
        f = float(np.clip(lod - l0, 0.0, 1.0))
        img = self._sample(T_world_cam, l0)
        if f > 0.01:
            img = cv2.addWeighted(img, 1 - f, self._sample(T_world_cam, l0 + 1), f, 0)
        return img

    def render(self, poses: list[NDArray], gain: float, rng: np.random.Generator, noise_scale: float = 1.0,
               pads: list[NDArray] | None = None) -> U8:
        """``poses``: T_world_body over the exposure; ``pads``: the car's T_world_pad at the same times."""
        pads = pads if pads is not None else [None] * len(poses)
        ideal = self.render_ideal(poses[0], pads[0])
        if len(poses) > 1:
            acc = ideal.astype(np.float32)
            for T, Tp in zip(poses[1:], pads[1:]):
                acc += self.render_ideal(T, Tp)
            ideal = np.clip(acc / len(poses) + 0.5, 0, 255).astype(np.uint8)
        img = cv2.remap(ideal, self.map1, self.map2, cv2.INTER_LINEAR)
        if self.sensor is not None:
            return self.sensor.expose(self.sensor.blur(self.sensor.linear(img)), gain, rng, noise_scale)
        if gain != 1.0:
            img = cv2.convertScaleAbs(img, alpha=gain)
        return self.noise.apply(img, rng, noise_scale)
