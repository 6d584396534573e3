"""External-rig tracking stage: images of one frame set in, a pose with covariance and diagnostics out.

Per camera: blob detection (ROI around the markers predicted from the last pose, falling back
to a full-frame search when a marker is missing), undistortion of the centroids. Across cameras:
per marker, the combination of one candidate per camera (distractors give several) with the most
views and the lowest reprojection error wins, the rest are rejected. Then the pose: Kabsch on
>= 3 triangulated markers, the planar yaw fit on 2, the prediction when three or more
triangulations do not fit the body and two cameras see it, PnP on the best single view when no
marker is seen twice (four or more markers, or three with a prediction to pick the P3P branch and
gate it: an exact three-point fit with neither is not made); all followed by the multi-view
reprojection refinement (``core.rigidfit``), which drops the observations it does not explain one
at a time (never down to one camera), and gates on reprojection error, rigid-body consistency and
the vehicle's dynamics limits.
"""

from __future__ import annotations

import itertools
import time
from collections import Counter, deque
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from uavtrack.adapters import opencv as cvad
from uavtrack.adapters.jpeg import JpegImage
from uavtrack.core.camera import CameraModel, sphere_centre_normalized
from uavtrack.core.clockcal import StampErrorEstimate
from uavtrack.core.extrinsics import ExtrinsicRefiner, FrameObservation, apply_correction
from uavtrack.core.detect import (Blob, ColourSpec, Segments, detect_blobs_coarse_to_fine, refine_segments, refine_spheres,
                                  segment_blobs)
from uavtrack.core.motion import MotionState, fit_motion
from uavtrack.core.noise import CommonModeNoise, ResidualCorrelation, VarianceFactors
from uavtrack.core.rigidfit import (Observation, common_mode_terms, kabsch, redundancy_numbers,
                                     refine_pose, time_offset_information, whitening_2x2, yaw_fit)
from uavtrack.core.triangulate import triangulate, triangulate_many
from uavtrack.errors import RigError
from uavtrack.frames import R_from_rpy, invert_T, make_T, rotation_angle, rpy_from_R, so3_log, transform_points
from uavtrack.model import PoseEstimate
from uavtrack.rig import Rig

REPROJ_GATE_PX = 1.5  # a view's reprojection error above this rejects the candidate / pose
RIGID_GATE_M = 0.012  # triangulated marker farther than this from the fitted body: outlier
LOST_AFTER_S = 0.5  # drop the prediction (re-initialise) after this long without a pose
MAX_CANDIDATES = 5  # per colour and camera, nearest to the prediction first
PRED_GATE_M = 0.5  # a triangulated marker farther than this from its prediction is rejected
PNP_COV_INFLATION = 4.0  # see _solve
MISSING_FRAMES_FULL = 6  # ROI mode: full-frame search after a marker is missing this many frames
MOTION_WINDOW = 6  # poses in the motion model's fit (core.motion.fit_motion)
MOTION_SIGMA0 = (0.3, 0.5)  # the motion model's velocity [m/s] and rate [rad/s] error before it has a record
REFINE_MIN_FRAMES = 60  # frames in the extrinsic refinement before the cameras first move
REFINE_EVERY = 30  # frames between its updates
CARRY_MARGIN_S = 0.002  # a slower camera's last frame is carried while younger than its period plus this


Image = NDArray[np.uint8] | JpegImage  # a decoded BGR image, or a JPEG decoded by regions on demand


CHROMA_420_GROW = 0.5


def chroma_grow(chroma_420: bool) -> float:
    """The weak saturation floor (``grow``) of the marker colours' segmentation
    (:func:`uavtrack.core.detect.segment_blobs`) for an image whose chroma is, or is not, 4:2:0:
    subsampled chroma spreads every colour edge over its 2-pixel sampling and its upsampling."""
    return CHROMA_420_GROW if chroma_420 else 1.0


def _grow(img: Image) -> float:
    """:func:`chroma_grow` for this image (a JPEG's header says its sampling; an array is taken
    as full chroma)."""
    return chroma_grow(bool(getattr(img, "chroma_420", False)))


def _whole(img: Image) -> NDArray[np.uint8] | None:
    return img.array() if isinstance(img, JpegImage) else img


@dataclass
class _Cand:
    cam: int
    blob: Blob
    xy: NDArray  # (2,) normalised, moved to the set's time
    cov: NDArray  # (2, 2) normalised
    u: NDArray  # (2,) image velocity [normalised / s] (zero without a motion model)
    gate_px: float  # its reprojection gate: REPROJ_GATE_PX widened by the time correction's uncertainty
    cov_model: NDArray | None = None  # (2, 2) the detector's covariance (normalised), before the noise components
    cov_floor: NDArray | None = None  # (2, 2) a floor of 1 px^2 here (normalised)


@dataclass(frozen=True)
class _PoseFit:
    """A refined pose: T_world_body, its 6x6 covariance, chi2, the observations and cameras it
    rests on, and their reprojection RMS [px]."""

    T: NDArray
    cov: NDArray
    chi2: float
    n_obs: int
    cams_used: list[str]
    rms_px: float


@dataclass
class _Search:
    """One camera's search: its mode, the projected prediction (or None) and either the ROI's
    unrefined candidates (``segments``, None when the ROI is empty) or the full search's blobs."""

    mode: str  # "roi" | "full"
    uvp: NDArray | None  # (M, 2) predicted marker pixels
    depth: NDArray | None  # (M,) predicted marker depths [m]
    segments: Segments | None
    blobs: list[Blob] | None


def predict_pose(last: PoseEstimate | None, velocity: NDArray, t_ns: int) -> NDArray | None:
    """``T_world_body`` (4, 4) at ``t_ns`` from the tracker's last pose moved at its velocity (3,)
    [m/s], or None without a pose in the last ``LOST_AFTER_S`` (the tracker is then lost)."""
    if last is None:
        return None
    dt = (t_ns - last.t_ns) * 1e-9
    if dt > LOST_AFTER_S or dt < 0:
        return None
    T = last.T_world_body.copy()
    T[:3, 3] += velocity * dt
    return T


@dataclass
class RigState:
    """What the other stages need of the tracker: the last accepted pose and the motion model's
    velocity (3,) [m/s, world] at it, from which the pose at a later time is predicted (:func:`predict_pose`)."""

    last: PoseEstimate | None = None
    velocity: NDArray = field(default_factory=lambda: np.zeros(3))
    omega: NDArray = field(default_factory=lambda: np.zeros(3))  # angular velocity (3,) [rad/s, world]
    # each external camera's estimated constant stamp error and its sigma (n,) [s] (core.clockcal)
    stamp_errors_s: NDArray | None = None
    stamp_sigma_s: NDArray | None = None
    # each external camera's centroid variance factor and floor [px^2] from the residuals
    # (core.noise), and the correlation time of the rig's errors [frame sets]
    noise_factors: NDArray | None = None
    error_corr_frames: float = 1.0
    noise_floor_px2: NDArray | None = None

    def predict(self, t_ns: int) -> NDArray | None:
        return predict_pose(self.last, self.velocity, t_ns)


class RigTracker:
    """Stateful tracker over frame sets. ``process`` never raises on bad frames."""

    def __init__(self, rig: Rig, roi_tracking: bool = True, roi_margin_px: float = 18.0,
                 grids: list[NDArray[np.float32]] | None = None, motion_compensation: bool = True,
                 apply_stamp_errors: bool | None = None, refine_extrinsics: bool = False):
        """``grids``: the cameras' undistortion grids (``CameraModel.normalized_grid``) when already
        computed (another tracker's ``grids``). ``motion_compensation``: move every observation to
        its frame set's time (camera stamps, rolling-shutter rows); off only to measure its effect.
        The cameras' constant stamp errors are always estimated (``stamp_errors``);
        ``apply_stamp_errors`` also takes them off the stamps as they are learnt (None: as the rig
        file's ``stamp_errors`` says). ``refine_extrinsics``: refine the cameras' extrinsics from
        the tracked body's own observations as it flies (:class:`~uavtrack.core.extrinsics.ExtrinsicRefiner`,
        the world held at the start rig's on average) and track with them (``extrinsics``)."""
        self.rig = rig
        self.cams = list(rig.cameras)
        self.T_cam_world = np.array([c.T_cam_parent for c in self.cams])
        self.X_body = rig.vehicle.marker_positions_body
        self.markers = rig.vehicle.markers
        cols = [m.colour for m in self.markers]
        if len(set(cols)) != len(cols):
            raise RigError(f"{rig.source}: vehicle.markers: the tracker needs one colour per marker")
        self.colours = [ColourSpec(m.colour, rig.colours[m.colour].rgb[::-1].astype(float),
                                   rig.colours[m.colour].hsv_min, rig.colours[m.colour].hsv_max)
                        for m in self.markers]
        self.colour_index = {c.name: i for i, c in enumerate(self.colours)}
        self._colour_by_name = {c.name: c for c in self.colours}
        self.f_xy = np.array([[c.model.fx, c.model.fy] for c in self.cams])
        self.linear = [c.linear_lut for c in self.cams]  # the cameras' transfer curves inverted (gamma)
        self.roi_tracking = roi_tracking
        self.roi_margin = roi_margin_px
        self.max_speed = rig.vehicle.max_speed
        self.max_rate = rig.vehicle.max_rate
        # undistortion lookup per camera
        self.grids = list(grids) if grids is not None else [c.model.normalized_grid() for c in self.cams]
        if len(self.grids) != len(self.cams) or any(g.shape != (c.model.height, c.model.width, 2)
                                                     for g, c in zip(self.grids, self.cams)):
            raise RigError(f"{rig.source}: undistortion grids do not match the cameras")
        self.disabled: set[str] = set()  # cameras whose current calibration is unusable
        self.miss_streak = [0] * len(self.cams)  # frames in a row with an expected marker missing
        self.last: PoseEstimate | None = None
        self.velocity = np.zeros(3)
        self.omega = np.zeros(3)
        self.motion_compensation = motion_compensation
        self.line_delay = np.array([c.line_delay_s for c in self.cams])  # (n,) rolling shutter [s/row]
        self._history: deque[tuple[int, NDArray]] = deque(maxlen=MOTION_WINDOW)  # (t_ns, T_world_body)
        # mean square of the motion model's velocity [m2/s2] and rate [rad2/s2] error per axis, from
        # its prediction errors (see _accept): the uncertainty of moving an observation in time
        self.motion_ms = np.square(MOTION_SIGMA0)
        self._set_dt: dict[int, float] = {}  # camera index -> its stamp minus the set's time [s]
        # each camera's last frame: (its stamp [ns], its refined blobs), carried into the sets of
        # faster cameras between its frames (see process)
        self._recent: dict[int, tuple[int, list[Blob]]] = {}
        self._carried: set[int] = set()  # the cameras carried into the set being tracked
        self._stamp_ns: dict[int, int] = {}  # the set's cameras with an image: their stamps [ns]
        self._motion: MotionState | None = None  # the motion model at the set being tracked
        # each camera's constant stamp error, estimated online from the residuals (core.clockcal)
        self.stamp_errors = StampErrorEstimate(len(self.cams))
        # each camera's centroid variance factor, from the fits' residuals (core/noise.py)
        self.noise = VarianceFactors(len(self.cams))
        self.residual_corr = ResidualCorrelation()  # their correlation over frames (the fusion's weight)
        self.common_mode = CommonModeNoise(len(self.cams))  # errors shared by a camera's markers
        self._applied = np.zeros(len(self.cams))  # the stamp errors taken off the set being tracked
        self.apply_stamp_errors = rig.stamp_errors == "correct" if apply_stamp_errors is None else apply_stamp_errors
        self.counts: Counter[str] = Counter()
        self.T_world_cam_start = np.array([invert_T(T) for T in self.T_cam_world])
        self.refiner = ExtrinsicRefiner(self.T_world_cam_start) if refine_extrinsics else None
        self._refine_since = 0  # frames added since the last solve
        self._x_used = np.zeros((len(self.cams), 6))  # the corrections T_cam_world has (refiner.x once significant)

    # -- calibration updates ------------------------------------------------------------------
    def set_calibration(self, camera: str, model: CameraModel) -> bool:
        """Replace one external camera's intrinsics (e.g. from a log's calibration topic).

        A calibration with NaN/inf or non-positive focal lengths disables the camera (its frames
        are skipped and counted as ``bad_calibration``) until a valid one arrives. Returns whether
        the new calibration was accepted.
        """
        ci = next((i for i, c in enumerate(self.cams) if c.name == camera), None)
        if ci is None:
            return False
        ok = (np.all(np.isfinite(model.K)) and np.all(np.isfinite(model.dist)) and model.fx > 0 and model.fy > 0
              and (model.width, model.height) == (self.cams[ci].model.width, self.cams[ci].model.height))
        if not ok:
            self.disabled.add(camera)
            self.counts["bad_calibration_message"] += 1
            return False
        self.disabled.discard(camera)
        if not (np.array_equal(model.K, self.cams[ci].model.K) and np.array_equal(model.dist, self.cams[ci].model.dist)):
            self.cams[ci] = replace(self.cams[ci], model=model)
            self.grids[ci] = model.normalized_grid()
            self.f_xy[ci] = (model.fx, model.fy)
        return True

    # -- prediction -------------------------------------------------------------------------
    @property
    def state(self) -> RigState:
        """A copy of the state the odometry and the fusion read."""
        return RigState(self.last, self.velocity.copy(), self.omega.copy(), self.stamp_errors.e.copy(),
                        self.stamp_errors.sigma, self.noise.factor.copy(), self.residual_corr.tau,
                        self.noise.floor_px2.copy())

    def predict(self, t_ns: int) -> NDArray | None:
        """``T_world_body`` (4, 4) at ``t_ns`` by the motion model, or None while lost."""
        m = self.motion_at(t_ns)
        return None if m is None else m.T_world_body

    def motion_at(self, t_ns: int) -> MotionState | None:
        """The motion model (:func:`uavtrack.core.motion.fit_motion` over the last ``MOTION_WINDOW``
        poses) at ``t_ns``, or None without a pose in the last ``LOST_AFTER_S``."""
        if self.last is None or not self._history:
            return None
        dt = (t_ns - self.last.t_ns) * 1e-9
        if dt > LOST_AFTER_S or dt < 0:
            return None
        t0 = self._history[-1][0]
        ts = np.array([(t - t0) * 1e-9 for t, _ in self._history])
        Ts = np.array([T for _, T in self._history])
        return fit_motion(ts, Ts[:, :3, 3], Ts[:, :3, :3], (t_ns - t0) * 1e-9)

    def _moved_to_set_time(self, ci: int, uv: NDArray, xy: NDArray, cov: NDArray, marker: NDArray
                           ) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """Observations of camera ``ci`` (pixels uv (n, 2), normalised xy (n, 2) with covariances
        (n, 2, 2), of markers ``marker`` (n,)) moved to the frame set's time: each was exposed at
        the camera's stamp, less its estimated stamp error, plus its row's rolling-shutter delay, dt
        from the set's time; the motion model (:meth:`motion_at`) says where the marker was then and
        where at the set's time, and the observation moves by the difference of their projections.
        Its covariance grows by the motion model's error over dt (velocity and rate, isotropic,
        projected); its gate also by the stamp error's uncertainty along the image velocity.
        Returns (xy, cov, image velocities (n, 2) [1/s], the gate's added variance (n,) [px^2]);
        unchanged, with zero velocities, without a motion model or with compensation off."""
        ms = self._motion
        n = len(xy)
        if ms is None or not self.motion_compensation:
            return xy, cov, np.zeros((n, 2)), np.zeros(n)
        dt = (self._set_dt.get(ci, 0.0) - self._applied[ci]) + uv[:, 1] * self.line_delay[ci]
        X_set = transform_points(ms.T_world_body, self.X_body[marker])  # (n, 3)
        T = self.T_cam_world[ci]
        X_obs, V_obs = ms.move_points(X_set, dt)
        pc_obs = X_obs @ T[:3, :3].T + T[:3, 3]
        vc = V_obs @ T[:3, :3].T  # the points' velocities in the camera
        # image velocity: d/dt (x / z, y / z) = (v_xy - xy v_z) / z
        u = (vc[:, :2] - pc_obs[:, :2] / pc_obs[:, 2:3] * vc[:, 2:3]) / pc_obs[:, 2:3]
        pc_set = X_set @ T[:3, :3].T + T[:3, 3]
        xy_out = xy + pc_set[:, :2] / pc_set[:, 2:3] - pc_obs[:, :2] / pc_obs[:, 2:3] if np.any(dt) else xy
        # d xy / d X_world = [I2 | -xy] R_cw / z; the world displacement's variance per axis
        z = pc_set[:, 2]
        x_n = pc_set[:, :2] / z[:, None]
        J = np.concatenate([np.broadcast_to(np.eye(2), (n, 2, 2)), -x_n[:, :, None]], axis=2) / z[:, None, None]
        J = J @ T[:3, :3]
        lever2 = np.sum(np.square(X_set - ms.p), axis=1)
        var = dt * dt * (self.motion_ms[0] + self.motion_ms[1] * lever2)
        add = var[:, None, None] * np.einsum("nai,nbi->nab", J, J)
        # the stamp error's uncertainty widens the gates (an offset not yet learnt must not reject
        # its camera) but not the weights: it is common to all of a camera's observations, and
        # falls within seconds (core.clockcal)
        gate_add = add + (self.stamp_errors.sigma[ci] ** 2 * np.einsum("na,nb->nab", u, u)
                          if self.apply_stamp_errors else 0.0)
        f2 = self.f_xy[ci] ** 2
        add_px = 0.5 * (gate_add[:, 0, 0] * f2[0] + gate_add[:, 1, 1] * f2[1])
        return xy_out, cov + add, u, add_px

    # -- per camera ---------------------------------------------------------------------------
    def _search(self, ci: int, img: Image, T_pred: NDArray | None) -> _Search:
        """Where to look in camera ci: the ROI's candidate blobs (unrefined), or the full-frame
        search's blobs when there is no prediction."""
        cam = self.cams[ci]
        m = cam.model
        uvp, depth = self._projected(ci, T_pred)
        if self.roi_tracking and uvp is not None:
            ok = np.all(np.isfinite(uvp), axis=1)
            if ok.any():
                mg = self.roi_margin + 2 * m.fx * self.rig.vehicle.marker_radius / depth.min()
                roi = (int(uvp[ok, 0].min() - mg), int(uvp[ok, 1].min() - mg),
                       int(uvp[ok, 0].max() + mg) + 1, int(uvp[ok, 1].max() + mg) + 1)
                # the predicted marker size sets the smallest blob worth refining (a quarter of the disc)
                area_min = int(max(3, 0.25 * np.pi * (m.fx * self.rig.vehicle.marker_radius / depth.max()) ** 2))
                x0, y0 = max(roi[0], 0), max(roi[1], 0)
                x1, y1 = min(roi[2], m.width), min(roi[3], m.height)
                seg = None
                if x1 - x0 >= 3 and y1 - y0 >= 3:
                    # only the region's rows are decoded when the image is a row-decodable JPEG
                    sub = img.crop(x0, y0, x1, y1) if isinstance(img, JpegImage) else img[y0:y1, x0:x1]
                    if sub is None:
                        self.counts["corrupt_region"] += 1
                    else:
                        seg = segment_blobs(sub, self.colours, noise_sigma=cam.noise_sigma, min_area=area_min,
                                            offset=(x0, y0), linear=self.linear[ci], grow=_grow(img))
                return _Search("roi", uvp, depth, seg, None)
        return _Search("full", uvp, depth, None, self._full_search(ci, img))

    def _sphere_centroids(self, searches: dict, refined: dict[int, list[Blob]]) -> None:
        """The centroids of the cameras whose rig entry says ``centroid = "sphere"`` from the sphere
        model (:func:`uavtrack.core.detect.refine_spheres`), all such cameras in one batch; in place."""
        todo = [ci for ci in refined if self.cams[ci].centroid == "sphere" and refined[ci]]
        if not todo:
            return
        regions, lin, c420, keep = [], [], [], []
        for ci in todo:
            img, sr = searches[ci]
            if sr.mode == "roi":
                region, off = sr.segments.sub, sr.segments.offset
            else:
                region, off = _whole(img), (0, 0)
            if region is None:
                continue
            regions.append((region, off, refined[ci]))
            lin.append(self.linear[ci])
            c420.append(bool(getattr(img, "chroma_420", False)))
            keep.append(ci)
        for ci, blobs in zip(keep, refine_spheres(regions, self._colour_by_name, lin, c420)):
            refined[ci] = blobs

    def _projected(self, ci: int, T_pred: NDArray | None) -> tuple[NDArray | None, NDArray | None]:
        """The predicted markers in camera ci: pixels (M, 2) and depths (M,) [m, at least 0.3], or
        (None, None) without a prediction."""
        if T_pred is None:
            return None, None
        pc = transform_points(self.T_cam_world[ci] @ T_pred, self.X_body)
        return self.cams[ci].model.project(pc), np.maximum(pc[:, 2], 0.3)

    def _carries(self, ci: int, t_ns: int, fresh_rate: float) -> bool:
        """Whether camera ci, which has no image in this set, takes part with its last frame: when it
        runs slower than a camera that has (two at 30 Hz and one at 60 Hz: the 60 Hz camera's
        frames between the others'), its last frame is younger than its frame period (plus
        ``CARRY_MARGIN_S``) and the motion model can move that frame's observations to the set's
        time (:meth:`_moved_to_set_time`, with the model's error over the gap in their covariance).
        A camera at the set's own rate that misses a frame (a drop) is not carried: the others
        are as fresh. A carried frame adds nothing to the noise, stamp-error and common-mode
        estimates (its residuals were counted in its own set)."""
        rec = self._recent.get(ci)
        cam = self.cams[ci]
        if rec is None or self._motion is None or not self.motion_compensation or cam.rate_hz >= fresh_rate:
            return False
        age_s = (t_ns - rec[0]) * 1e-9
        if not 0.0 < age_s <= 1.0 / cam.rate_hz + CARRY_MARGIN_S:
            return False
        self._set_dt[ci] = -age_s
        return True

    def _full_search(self, ci: int, img: Image) -> list[Blob]:
        whole = _whole(img)
        if whole is None:
            self.counts["corrupt_image"] += 1
            return []
        return detect_blobs_coarse_to_fine(whole, self.colours, noise_sigma=self.cams[ci].noise_sigma,
                                           linear=self.linear[ci], grow=_grow(img))

    def _candidates(self, ci: int, img: Image | None, sr: _Search, blobs: list[Blob]) -> tuple[list[list[_Cand]], str]:
        """Candidates per marker in camera ci from its refined blobs, and the search mode used
        ("carried": ``blobs`` are its last frame's, ``img`` None)."""
        cam = self.cams[ci]
        m = cam.model
        uvp, depth, mode = sr.uvp, sr.depth, sr.mode
        if mode == "roi" and img is not None:
            found = {b.colour for b in blobs}
            in_view = m.in_image(uvp, 2.0) if len(found) < len(self.colours) else None
            if in_view is not None and any(c.name not in found for c, v in zip(self.colours, in_view) if v):
                # a marker expected in view is missing from the ROI. Briefly hidden markers (behind the
                # airframe or another marker) are the usual reason and a full search would not find
                # them; once one stays missing for MISSING_FRAMES_FULL frames, search the whole frame
                self.miss_streak[ci] += 1
                if self.miss_streak[ci] >= MISSING_FRAMES_FULL:
                    blobs = self._full_search(ci, img)
                    mode = "full"
                    self.miss_streak[ci] = 0
            else:
                self.miss_streak[ci] = 0
        if mode != "carried" and ci in self._stamp_ns:
            self._recent[ci] = (self._stamp_ns[ci], blobs)
        per_marker: list[list[_Cand]] = [[] for _ in self.markers]
        if not blobs:
            return per_marker, mode
        uv = np.array([b.uv for b in blobs])
        xy = m.lookup_normalized(self.grids[ci], uv)
        cov_px = np.array([b.cov for b in blobs])
        col_idx = np.array([self.colour_index[b.colour] for b in blobs])
        if depth is not None:
            # a sphere's outline is centred off its centre's projection by 1 / (1 - r^2 / Z^2)
            # (core/camera.sphere_centre_normalized): hover / cruise / landing 1-3 % better (the true rig's
            # RMSE in benchmarks/calibration.py --tracking)
            xy = sphere_centre_normalized(xy, depth[col_idx], self.rig.vehicle.marker_radius)
            # a blob smaller than the marker's expected disc is partly hidden (by the airframe or
            # another marker) and its centroid is pulled away from the centre: trust it less
            area_exp = np.pi * (m.fx * self.rig.vehicle.marker_radius / depth[col_idx]) ** 2
            ratio = np.array([b.area for b in blobs]) / area_exp
            cov_px = cov_px * (1.0 + (np.clip(1.0 - ratio, 0.0, None) / 0.08) ** 2)[:, None, None]
        cov = m.normalized_cov(xy, cov_px)
        xy, cov, u, add_px = self._moved_to_set_time(ci, uv, xy, cov, col_idx)
        # the residuals' variance components (a factor on the detector's model and a floor in
        # pixels): the covariances as the data show them, the gates with them
        f, floor = float(self.noise.factor[ci]), float(self.noise.floor_px2[ci])
        cov_floor = m.normalized_cov(xy, np.broadcast_to(np.eye(2), (len(xy), 2, 2)))
        cov_model, cov = cov, cov * f + floor * cov_floor
        gate = np.sqrt(REPROJ_GATE_PX**2 * max(f, 1.0) + 9.0 * (add_px + floor))
        for k, b in enumerate(blobs):
            per_marker[col_idx[k]].append(_Cand(ci, b, xy[k], cov[k], u[k], float(gate[k]), cov_model[k],
                                                cov_floor[k]))
        for mi, lst in enumerate(per_marker):
            if len(lst) > 1:
                if uvp is not None and np.all(np.isfinite(uvp[mi])):
                    lst.sort(key=lambda c: float(np.linalg.norm(c.blob.uv - uvp[mi])))
                per_marker[mi] = lst[:MAX_CANDIDATES]
        return per_marker, mode

    # -- correspondence -------------------------------------------------------------------------
    def _best_marker(self, cands_per_cam: list[list[_Cand]], p_pred: NDArray | None
                     ) -> tuple[list[_Cand], NDArray | None]:
        """Best consistent set of views of one marker: (views, p_world) or ([], None)."""
        # more views always win: try the combinations with the most views first and stop at the
        # first view count that has a consistent one (usually the first combination tried)
        avail = [ci for ci, c in enumerate(cands_per_cam) if c]
        best: tuple[float, list[_Cand], NDArray | None] = (np.inf, [], None)
        for n_views in range(len(avail), 1, -1):
            for cams in itertools.combinations(avail, n_views):
                for views in itertools.product(*(cands_per_cam[ci] for ci in cams)):
                    err, p = self._check_views(list(views), p_pred)
                    if err < best[0]:
                        best = (err, list(views), p)
            if best[2] is not None:
                break
        return best[1], best[2]

    def _triangulate_unambiguous(self, cands: list[list[list[_Cand]]], p_pred: NDArray | None
                                 ) -> dict[int, tuple[list[_Cand], NDArray]]:
        """Batched triangulation of the markers that have at most one candidate per camera (the usual
        case); markers that fail the gates here go through the full hypothesis search."""
        n_m, n_c = len(cands), len(self.cams)
        idx = [mi for mi in range(n_m) if all(len(c) <= 1 for c in cands[mi]) and sum(len(c) for c in cands[mi]) >= 2]
        if not idx:
            return {}
        xy = np.zeros((len(idx), n_c, 2))
        cov = np.tile(np.eye(2), (len(idx), n_c, 1, 1))
        gate = np.full((len(idx), n_c), REPROJ_GATE_PX)
        present = np.zeros((len(idx), n_c), bool)
        for r, mi in enumerate(idx):
            for ci in range(n_c):
                if cands[mi][ci]:
                    c = cands[mi][ci][0]
                    xy[r, ci], cov[r, ci], gate[r, ci], present[r, ci] = c.xy, c.cov, c.gate_px, True
        try:
            P, _, res = triangulate_many(self.T_cam_world, xy, cov, present)
        except np.linalg.LinAlgError:
            return {}
        # each view's error against its own gate, in units of REPROJ_GATE_PX
        err_px = np.linalg.norm(res * self.f_xy[None], axis=2) / gate * REPROJ_GATE_PX  # (M, V)
        out = {}
        for r, mi in enumerate(idx):
            if not self._passes_gates(float(err_px[r].max()), P[r], None if p_pred is None else p_pred[mi]):
                continue
            out[mi] = ([cands[mi][ci][0] for ci in range(n_c) if present[r, ci]], P[r])
        return out

    def _check_views(self, views: list[_Cand], p_pred: NDArray | None) -> tuple[float, NDArray | None]:
        """Triangulate one marker from these views: (max reprojection error px, point), or (inf, None)."""
        T = self.T_cam_world[[v.cam for v in views]]
        try:
            p, _, res = triangulate(T, np.array([v.xy for v in views]), np.array([v.cov for v in views]))
        except np.linalg.LinAlgError:
            return np.inf, None
        f = self.f_xy[[v.cam for v in views]]
        gate = np.array([v.gate_px for v in views])
        err = float((np.sqrt(((res * f) ** 2).sum(1)) / gate).max() * REPROJ_GATE_PX)
        return (err, p) if self._passes_gates(err, p, p_pred) else (np.inf, None)

    @staticmethod
    def _passes_gates(err_px: float, p: NDArray, p_pred: NDArray | None) -> bool:
        """Reprojection gate, and the prediction gate when there is a prediction."""
        if err_px > REPROJ_GATE_PX or not np.all(np.isfinite(p)):
            return False
        return p_pred is None or float(np.linalg.norm(p - p_pred)) <= PRED_GATE_M

    # -- the stage --------------------------------------------------------------------------------
    def process(self, t_ns: int, images: dict[str, Image | None], stamps: dict[str, int] | None = None) -> PoseEstimate:
        """Estimate the body pose at ``t_ns`` from one frame set (by camera name: decoded BGR images,
        or :class:`~uavtrack.adapters.jpeg.JpegImage` to decode only the searched rows).
        ``stamps``: each image's exposure time (of its first row) when the cameras are not
        synchronised. Every observation is moved to ``t_ns`` by the motion model from its own
        exposure time, the image's stamp plus its row's rolling-shutter delay
        (:meth:`_moved_to_set_time`)."""
        t0 = time.perf_counter()
        self._motion = self.motion_at(t_ns)
        # the stamp errors taken off this set's observations (fixed for the set)
        self._applied = self.stamp_errors.e.copy() if self.apply_stamp_errors else np.zeros(len(self.cams))
        T_pred = None if self._motion is None else self._motion.T_world_body
        self._set_dt = {ci: (stamps[c.name] - t_ns) * 1e-9 for ci, c in enumerate(self.cams)
                        if stamps and c.name in stamps}
        self._stamp_ns = {ci: stamps[c.name] if stamps and c.name in stamps else t_ns
                          for ci, c in enumerate(self.cams) if c.name in images}
        n_m = len(self.markers)
        cands: list[list[list[_Cand]]] = [[[] for _ in self.cams] for _ in range(n_m)]
        diag: dict = {"search": {}, "missing_images": []}
        searches: dict[int, tuple[Image, _Search]] = {}
        self._carried = set()
        fresh_rate = max((c.rate_hz for c in self.cams if c.name in images), default=0.0)
        for ci, cam in enumerate(self.cams):
            if cam.name in self.disabled:
                diag["missing_images"].append(cam.name)
                self.counts["bad_calibration"] += 1
                continue
            if cam.name not in images and self._carries(ci, t_ns, fresh_rate):
                self._carried.add(ci)
                continue
            img = images.get(cam.name)
            if img is None or img.ndim != 3 or img.shape[:2] != (cam.model.height, cam.model.width):
                diag["missing_images"].append(cam.name)
                self.counts["missing_or_corrupt_image"] += 1
                continue
            searches[ci] = (img, self._search(ci, img, T_pred))
        # the ROI candidates of all cameras refined in one batch
        roi_ci = [ci for ci, (_, sr) in searches.items() if sr.segments is not None]
        refined = dict(zip(roi_ci, refine_segments([searches[ci][1].segments for ci in roi_ci])))
        refined.update({ci: sr.blobs for ci, (_, sr) in searches.items() if sr.mode != "roi"})
        self._sphere_centroids(searches, refined)
        for ci, (img, sr) in searches.items():
            blobs = refined.get(ci, [])
            per_marker, mode = self._candidates(ci, img, sr, blobs)
            diag["search"][self.cams[ci].name] = mode
            for mi in range(n_m):
                cands[mi][ci] = per_marker[mi]
        for ci in sorted(self._carried):
            uvp, depth = self._projected(ci, T_pred)
            per_marker, _ = self._candidates(ci, None, _Search("carried", uvp, depth, None, None),
                                             self._recent[ci][1])
            diag["search"][self.cams[ci].name] = "carried"
            self.counts["carried_frames"] += 1
            for mi in range(n_m):
                cands[mi][ci] = per_marker[mi]
        # correspondence and triangulation, marker by marker
        p_pred = transform_points(T_pred, self.X_body) if T_pred is not None else None
        tri_idx, tri_p, used = [], [], {}
        fast = self._triangulate_unambiguous(cands, p_pred)
        for mi in range(n_m):
            if mi in fast:
                views, p = fast[mi]
            else:
                views, p = self._best_marker(cands[mi], None if p_pred is None else p_pred[mi])
            if p is not None:
                tri_idx.append(mi)
                tri_p.append(p)
                used[mi] = views
        # single-view observations: nearest candidate to the prediction (or the only one)
        for mi in range(n_m):
            if mi in used:
                continue
            singles = [c[0] for c in cands[mi] if len(c) == 1 or (c and T_pred is not None)]
            if singles:
                used[mi] = singles[:1] if len(tri_idx) >= 3 else singles
        self._learned = False
        est = self._solve(t_ns, tri_idx, np.array(tri_p) if tri_p else np.zeros((0, 3)), used, T_pred)
        if not self._learned:
            self.residual_corr.skip()
        est.diag.update(diag)
        est.diag["error_corr_frames"] = self.residual_corr.tau
        est.diag["ms"] = (time.perf_counter() - t0) * 1e3
        self._accept(est)
        return est

    def _solve(self, t_ns: int, tri_idx: list[int], tri_p: NDArray, used: dict[int, list[_Cand]],
               T_pred: NDArray | None) -> PoseEstimate:
        """The pose from the markers' triangulations and views: an initial pose
        (:meth:`_initial_pose`), the multi-view refinement (:meth:`_refine`), then the gates on
        reprojection error and dynamics. ``used`` (marker -> views) is pruned in place."""
        T0, mode, idx = self._initial_pose(tri_idx, tri_p, used, T_pred)
        if T0 is None:
            self.counts["lost"] += 1
            return PoseEstimate(t_ns, "rig", False, mode="lost", diag={"markers": 0})
        fit = self._refine(T0, used)
        if fit is None:
            self.counts["singular_refinement"] += 1
            return PoseEstimate(t_ns, "rig", False, mode="rejected", diag={"reason": "singular"})
        # a carried frame's residuals were learnt from in its own set
        fresh = not any(c.cam in self._carried for v in used.values() for c in v)
        cov = self._with_common_mode(fit, used, learn=mode == "6dof" and len(fit.cams_used) >= 2 and fresh)
        if mode == "yaw" and len(fit.cams_used) < 2:
            cov = cov + np.diag([1.0, 1.0, 0, 0, 0, 0])  # roll/pitch unobservable from 2 markers
        if mode in ("6dof", "yaw") and len(idx) < 3 and len(fit.cams_used) == 1:
            mode = "pnp"
        if mode == "pnp":
            # single-view depth is dominated by centroid bias that the white-noise model misses: the
            # variance is scaled so that one-camera poses' errors fall inside their sigma (the PnP-only
            # frames of benchmarks/rig_tracking.py's occlusion run)
            cov = cov * PNP_COV_INFLATION
        T = fit.T
        diag = {"markers": len(used), "triangulated": len(idx), "cameras_used": fit.cams_used,
                "cameras_carried": sorted(self.cams[ci].name for ci in self._carried if self.cams[ci].name in fit.cams_used),
                "observations": fit.n_obs, "reproj_rms_px": fit.rms_px, "chi2": fit.chi2}
        gate = REPROJ_GATE_PX * float(np.sqrt(max(np.mean(self.noise.factor), 1.0)))
        if not np.all(np.isfinite(T)) or not np.all(np.isfinite(cov)) or fit.rms_px > gate:
            self.counts["rejected_reprojection"] += 1
            return PoseEstimate(t_ns, "rig", False, T, cov, "rejected", dict(diag, reason="reprojection"))
        too_fast = self._dynamics_violation(t_ns, T)
        if too_fast:
            self.counts["rejected_dynamics"] += 1
            return PoseEstimate(t_ns, "rig", False, T, cov, "rejected", dict(diag, reason=too_fast))
        if mode == "6dof" and len(fit.cams_used) >= 2 and fresh:
            self._learn_stamp_errors(T, used, fit.rms_px)
            self._learn_noise(T, used)
            if self.refiner is not None:
                upd = self._refine_extrinsics(T, used)
                if upd is not None:
                    diag["extrinsics"] = upd
        return PoseEstimate(t_ns, "rig", True, T, cov, mode, diag)

    def _refine_extrinsics(self, T: NDArray, used: dict[int, list[_Cand]]) -> dict | None:
        """This fit's observations into the extrinsic refinement; every ``REFINE_EVERY`` frames
        used (after ``REFINE_MIN_FRAMES``) the cameras move to the new estimate. Returns the update
        ({camera: {"correction": [dtheta rad, dp m] (6,), "sigma": (6,)}, "frames": n}, world
        frame, relative to the start rig) when there was one."""
        assert self.refiner is not None
        obs = [FrameObservation(ci, np.array([mi for mi, _ in lst]), np.array([c.xy for _, c in lst]),
                                np.array([c.cov for _, c in lst]))
               for ci, lst in sorted(self._by_camera(used).items())]
        if not self.refiner.add_frame(T, self.X_body, obs, self._x_used):
            self.counts["extrinsic_frames_skipped"] += 1
            return None
        self._refine_since += 1
        if self.refiner.frames < REFINE_MIN_FRAMES or self._refine_since < REFINE_EVERY:
            return None
        self._refine_since = 0
        try:
            x = self.refiner.solve()
            sd = self.refiner.sigma
            use = self.refiner.significant() | np.any(self._x_used != 0, axis=1)  # once used, always
        except np.linalg.LinAlgError:
            return None
        self._x_used[use] = x[use]
        self.T_cam_world = np.array([invert_T(apply_correction(Tw, e)) for Tw, e in zip(self.T_world_cam_start, self._x_used)])
        self.counts["extrinsic_updates"] += 1
        return {"frames": self.refiner.frames,
                **{c.name: {"correction": x[ci].tolist(), "sigma": sd[ci].tolist(), "used": bool(use[ci])}
                   for ci, c in enumerate(self.cams)}}

    @property
    def extrinsics(self) -> NDArray:
        """The cameras' ``T_world_cam`` (C, 4, 4) the tracker uses (refined, with ``refine_extrinsics``)."""
        return np.array([invert_T(T) for T in self.T_cam_world])

    def _with_common_mode(self, fit: "_PoseFit", used: dict[int, list[_Cand]], learn: bool) -> NDArray:
        """The fit's covariance with the errors its cameras share across their markers
        (:class:`~uavtrack.core.noise.CommonModeNoise`): + sum_c s_c B_c B_c^T. ``learn``: this
        fit's mean residuals also update s (multi-camera 6-DoF fits only)."""
        cams = np.array(sorted(self._by_camera(used)))
        if not learn and not np.any(self.common_mode.variance[cams]):
            return fit.cov  # nothing learnt to add, nothing to learn
        obs = self._observations(used)
        try:
            B, Q, W = common_mode_terms(fit.T, self.X_body, obs, fit.cov)
        except np.linalg.LinAlgError:
            return fit.cov
        if learn:
            pw = transform_points(fit.T, self.X_body)
            rbar = []
            for o in obs:
                pc = pw[o.marker_idx] @ o.T_cam_world[:3, :3].T + o.T_cam_world[:3, 3]
                rbar.append(np.mean(pc[:, :2] / pc[:, 2:3] - o.xy, axis=0))
            self.common_mode.update(cams, rbar, Q, W)
        s = self.common_mode.variance[cams]
        return fit.cov + sum(sc * Bc @ Bc.T for sc, Bc in zip(s, B))

    def _learn_noise(self, T: NDArray, used: dict[int, list[_Cand]]) -> None:
        """The set's residuals into each camera's variance components
        (:class:`~uavtrack.core.noise.VarianceFactors`): per observation, the chi2 of its residual
        under the covariance it was fitted with, its redundancy number from the fit's hat matrix,
        and how much of that covariance is the detector's model and how much the floor."""
        by_cam = self._by_camera(used)
        if len(by_cam) < 2:
            return
        cams = np.array(sorted(by_cam))
        pw = transform_points(T, self.X_body)
        keys, white, cam_k, cmod, cflo, cfit = [], [], [], [], [], []  # cfit: each whitening L^T
        for ci in cams:
            lst = by_cam[ci]
            Tc = self.T_cam_world[ci]
            pc = pw[[mi for mi, _ in lst]] @ Tc[:3, :3].T + Tc[:3, 3]
            if np.any(pc[:, 2] <= 0):
                return
            r = pc[:, :2] / pc[:, 2:3] - np.array([c.xy for _, c in lst])
            try:
                Lt = whitening_2x2(np.array([c.cov for _, c in lst]))
            except np.linalg.LinAlgError:
                return
            white.append(np.einsum("nab,nb->na", Lt, r))  # (n, 2), unit covariance
            cfit.append(Lt)
            cmod += [c.cov_model if c.cov_model is not None else c.cov for _, c in lst]
            cflo += [c.cov_floor if c.cov_floor is not None else np.zeros((2, 2)) for _, c in lst]
            cam_k += [int(ci)] * len(lst)
            keys += [(int(ci), mi) for mi, _ in lst]
        obs = self._observations(used)
        try:
            red = redundancy_numbers(T, self.X_body, obs)
        except np.linalg.LinAlgError:
            return
        W = np.concatenate(white)
        Lt = np.concatenate(cfit)
        Cinv = np.einsum("nba,nbc->nac", Lt, Lt)  # inv(C) = L L^T
        alpha = 0.5 * np.einsum("nab,nba->n", Cinv, np.array(cmod))
        beta = 0.5 * np.einsum("nab,nba->n", Cinv, np.array(cflo))
        self.noise.update_observations(np.array(cam_k), np.sum(W * W, axis=1), red, alpha, beta)
        self.residual_corr.update(keys, W)
        self._learned = True

    def _learn_stamp_errors(self, T: NDArray, used: dict[int, list[_Cand]], rms_px: float) -> None:
        """The set's information about the cameras' stamp errors into ``stamp_errors``
        (:func:`uavtrack.core.rigidfit.time_offset_information`), from the observations' own
        covariances; skipped without a motion model, with fewer than two cameras of two markers
        each, or when the fit's residuals are not those of noise (chi2 above 3 per degree of freedom)."""
        if self._motion is None or not self.motion_compensation or rms_px > 1.0:
            return
        per_cam = {ci: lst for ci, lst in sorted(self._by_camera(used).items()) if len(lst) >= 2}
        if len(per_cam) < 2:
            return
        cams = list(per_cam)
        obs = self._observations(used, min_per_camera=2)
        u = [np.array([c.u for _, c in per_cam[ci]]) for ci in cams]
        try:
            H, g, chi2 = time_offset_information(T, self.X_body, obs, u)
        except np.linalg.LinAlgError:
            return
        dof = 2 * sum(len(v) for v in per_cam.values()) - 6
        if not np.all(np.isfinite(H)) or not np.isfinite(chi2) or chi2 > 3.0 * max(dof, 1) + 10.0:
            self.counts["stamp_error_sets_skipped"] += 1
            return
        self.stamp_errors.update(cams, H, g, self._applied[cams])

    def _initial_pose(self, tri_idx: list[int], tri_p: NDArray, used: dict[int, list[_Cand]],
                      T_pred: NDArray | None) -> tuple[NDArray | None, str, list[int]]:
        """(T0, mode, triangulated markers kept): Kabsch on >= 3 triangulated markers (the farthest
        from the rigid fit dropped while over RIGID_GATE_M), the planar yaw fit on 2 (tilt from the
        prediction), else PnP on the best single view; when three or more do not fit the body and a
        prediction exists, the prediction (the views of two or more cameras kept for the refinement)."""
        idx, P = list(tri_idx), tri_p
        if len(idx) >= 3:
            R, p = kabsch(self.X_body[idx], P)
            res = np.linalg.norm(self.X_body[idx] @ R.T + p - P, axis=1)
            while res.max() > RIGID_GATE_M and len(idx) > 3:
                k = int(np.argmax(res))
                used.pop(idx[k], None)
                idx.pop(k)
                P = np.delete(P, k, axis=0)
                R, p = kabsch(self.X_body[idx], P)
                res = np.linalg.norm(self.X_body[idx] @ R.T + p - P, axis=1)
            if res.max() <= RIGID_GATE_M:
                return make_T(R, p), "6dof", idx
            if T_pred is not None and len(self._by_camera(used)) >= 2:
                # three triangulations that do not fit the body (one of them wrong): the prediction
                # starts the multi-view refinement, which drops what it does not explain; PnP on one
                # camera would throw the other cameras away (exact P3P poses 0.15 m off on
                # lab_realistic's cruise)
                self.counts["rigid_misfit_from_prediction"] += 1
                return T_pred.copy(), "6dof", []
        if len(idx) == 2:
            tilt = np.eye(3)
            if T_pred is not None:
                r, pch, _ = rpy_from_R(T_pred[:3, :3])
                tilt = R_from_rpy(r, pch, 0.0)
            psi, p = yaw_fit(self.X_body[idx], P, tilt)
            return make_T(R_from_rpy(0, 0, psi) @ tilt, p), "yaw", idx
        T0, mode = self._pnp(used, T_pred)
        return T0, mode, idx

    def _refine(self, T0: NDArray, used: dict[int, list[_Cand]]) -> "_PoseFit | None":
        """Multi-view reprojection refinement from ``T0``; observations the refined pose does not
        explain (distractors seen once) are dropped from ``used`` and the pose refitted. None when
        the refinement is singular."""
        try:
            T, cov, chi2 = refine_pose(T0, self.X_body, self._observations(used))
        except np.linalg.LinAlgError:
            return None
        errs = self._obs_errors_px(T, used)
        # the worst observation over its gate dropped and the pose refitted, one at a time: a wrong
        # view spreads its error over the others in the first fit (notably one started from the
        # prediction, see _initial_pose), so dropping every view over its gate at once can take good
        # ones with it, down to a single camera
        n_cams = len({c.cam for _, c, _ in errs})
        for _ in range(len(errs)):
            bad = [(e / c.gate_px, mi, c) for mi, c, e in errs if e > c.gate_px]
            if not bad:
                break
            _, mi, c = max(bad, key=lambda b: b[0])
            rest = [x for _, x, _ in errs if x is not c]
            if len(rest) < 3 or len({x.cam for x in rest}) < min(n_cams, 2):
                break  # the pose keeps them; the reprojection gate judges it
            used[mi] = [x for x in used[mi] if x is not c]
            if not used[mi]:
                used.pop(mi)
            self.counts["dropped_observations"] += 1
            try:
                T, cov, chi2 = refine_pose(T, self.X_body, self._observations(used))
            except np.linalg.LinAlgError:
                return None
            errs = self._obs_errors_px(T, used)
        cams_used = sorted({self.cams[c.cam].name for v in used.values() for c in v})
        rms_px = float(np.sqrt(np.mean([e * e for _, _, e in errs]))) if errs else float("nan")
        return _PoseFit(T, cov, chi2, len(errs), cams_used, rms_px)

    def _dynamics_violation(self, t_ns: int, T: NDArray) -> str:
        """Why ``T`` at ``t_ns`` is faster than the vehicle can move from the last pose ("" if not)."""
        if self.last is None or not self.last.valid:
            return ""
        dt = (t_ns - self.last.t_ns) * 1e-9
        if not 0 < dt <= LOST_AFTER_S:
            return ""
        speed = np.linalg.norm(T[:3, 3] - self.last.T_world_body[:3, 3]) / dt
        rate = rotation_angle(T[:3, :3] @ self.last.T_world_body[:3, :3].T) / dt
        if speed > self.max_speed * 1.5 or rate > self.max_rate * 1.5:
            return f"dynamics: {speed:.1f} m/s, {rate:.1f} rad/s"
        return ""

    @staticmethod
    def _by_camera(used: dict[int, list[_Cand]]) -> dict[int, list[tuple[int, _Cand]]]:
        """The used views (marker -> views) regrouped by camera: camera -> [(marker, view)]."""
        by_cam: dict[int, list[tuple[int, _Cand]]] = {}
        for mi, views in used.items():
            for c in views:
                by_cam.setdefault(c.cam, []).append((mi, c))
        return by_cam

    def _pnp(self, used: dict[int, list[_Cand]], T_pred: NDArray | None) -> tuple[NDArray | None, str]:
        by_cam = self._by_camera(used)
        best = None
        for ci, lst in by_cam.items():
            if len(lst) >= 3 and (best is None or len(lst) > len(by_cam[best])):
                best = ci
        if best is None:
            return None, "lost"
        lst = by_cam[best]
        X = self.X_body[[mi for mi, _ in lst]]
        xy = np.array([c.xy for _, c in lst])
        T_world_cam = invert_T(self.T_cam_world[best])
        sols = []
        if len(lst) >= 4:
            r = cvad.pnp_ransac(X, xy)
            if r is not None:
                sols = [r]
        elif T_pred is None:
            # three markers in one view fit up to four poses exactly: nothing checks the blobs' labels
            # or picks the branch, and with no prediction nothing gates it (lab_realistic's fov_exit,
            # re-acquiring after 0.5 s out of view: a pose 7.6 m off at 8 cm sigma); wait for a 4th
            # marker or a second camera
            self.counts["p3p_without_prediction"] += 1
            return None, "lost"
        else:
            sols = cvad.p3p(X, xy)
        if not sols:
            return None, "lost"
        Ts = [T_world_cam @ make_T(R, t) for R, t in sols]
        if T_pred is not None and len(Ts) > 1:
            Ts.sort(key=lambda T: np.linalg.norm(T[:3, 3] - T_pred[:3, 3]) + rotation_angle(T[:3, :3] @ T_pred[:3, :3].T))
        # keep only the best camera's observations for a single-view fit
        for mi in list(used):
            used[mi] = [c for c in used[mi] if c.cam == best]
            if not used[mi]:
                used.pop(mi)
        return Ts[0], "pnp"

    def _observations(self, used: dict[int, list[_Cand]], min_per_camera: int = 1) -> list[Observation]:
        """The used views as refinement observations, one per camera with ``min_per_camera`` or more,
        in camera order."""
        return [Observation(self.T_cam_world[ci], np.array([mi for mi, _ in lst]), np.array([c.xy for _, c in lst]),
                            np.array([c.cov for _, c in lst]))
                for ci, lst in sorted(self._by_camera(used).items()) if len(lst) >= min_per_camera]

    def _obs_errors_px(self, T: NDArray, used: dict[int, list[_Cand]]) -> list[tuple[int, _Cand, float]]:
        """Reprojection error [px] of every used observation under pose T: in normalised
        coordinates, where the observations were moved to the set's time, scaled by the focal lengths."""
        flat = [(mi, c) for mi, v in used.items() for c in v]
        if not flat:
            return []
        pw = transform_points(T, self.X_body)
        cam_of = np.array([c.cam for _, c in flat])
        mi_of = np.array([mi for mi, _ in flat])
        Tc = self.T_cam_world[cam_of]  # (n, 4, 4)
        pc = np.einsum("nij,nj->ni", Tc[:, :3, :3], pw[mi_of]) + Tc[:, :3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            d = (pc[:, :2] / pc[:, 2:3] - np.array([c.xy for _, c in flat])) * self.f_xy[cam_of]
        e = np.where(pc[:, 2] > 0, np.linalg.norm(d, axis=1), np.inf)
        return [(mi, c, float(x)) for (mi, c), x in zip(flat, e)]

    def _accept(self, est: PoseEstimate) -> None:
        """Take a valid pose into the motion model: its prediction error over the gap from the last
        pose updates the model's velocity and rate error (a running mean square of error / gap,
        per axis); the velocity and rate the other stages read are the refit's at the new pose.
        A pose with carried frames is the last pose but stays out of the model."""
        if not est.valid:
            return
        T = est.T_world_body
        if est.diag.get("cameras_carried"):
            # its carried observations were moved by the motion model itself: fed back into the
            # model's fit, their errors would grow from set to set (an oscillating velocity, 10 mm
            # poses on cruise). The model and its error record stay the fresh sets'
            self.last = est
            return
        if self.last is not None and self.last.valid and self._history:
            dt = (est.t_ns - self._history[-1][0]) * 1e-9  # from the model's last pose
            if 0 < dt <= LOST_AFTER_S:
                pred = self._motion  # the model this set was tracked with: its prediction at est.t_ns
                if pred is not None and len(self._history) >= 3:
                    ev = float(np.sum(np.square(T[:3, 3] - pred.p))) / (3 * dt * dt)
                    ew = float(np.sum(np.square(so3_log(T[:3, :3] @ pred.R.T)))) / (3 * dt * dt)
                    self.motion_ms = 0.9 * self.motion_ms + 0.1 * np.array([ev, ew])
            else:
                self._history.clear()
        else:
            self._history.clear()
        self._history.append((est.t_ns, T))
        self.last = est
        m = self.motion_at(est.t_ns)
        if m is not None:
            self.velocity, self.omega = m.v, m.w
