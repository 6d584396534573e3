"""The target stage: the landing board in each onboard frame, its pose, and the target filter.

Per onboard frame (grey image): ArUco detection with sub-pixel corners (OpenCV adapter), the
corners undistorted through the camera model, IPPE + RANSAC + Levenberg-Marquardt PnP against the
board's layout (the lecture's PnP chain; uavtrack/core/target.py), the pose's covariance from the
Jacobian, the pose carried into the world through the vehicle's estimate at the frame's time, and
the constant-velocity target filter (gated). The stage also gives the odometry its ground mask:
the carrier box (the car) projected from the filter's prediction, dilated; nothing that moves with
the target is measured as the ground.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from uavtrack.adapters import opencv as cvad
from uavtrack.core.target import (TargetFilter, TargetFilterConfig, TargetState, carrier_box, layout,
                                  pad_in_world, pnp_covariance)
from uavtrack.errors import RigError
from uavtrack.frames import invert_T, make_T
from uavtrack.rig import Rig

Array = NDArray[np.float64]
TARGET_MISSIONS = ("follow", "land_car")  # the missions flown relative to the [target] board (a car's roof)
MIN_CORNERS = 4  # one marker (the small centre one is all there is below ~0.3 m): IPPE's planar pose
MASK_DILATE_PX = 12


@dataclass
class TargetObservation:
    """One onboard frame's view of the target. ``T_cam_pad`` / ``cov_cam`` (6, 6 over [dtheta, dt],
    camera axes) when detected; ``T_world_pad`` / ``cov_world`` (6, 6 over [dtheta, dp], world, with
    the vehicle's uncertainty) from the vehicle's estimate; ``xy`` (N, 2) the corners' normalised
    coordinates and ``X_pad`` (N, 3) their board points (the PnP inliers: the IBVS features);
    ``state`` the target filter after this frame."""

    t_ns: int
    detected: bool
    state: TargetState
    n_markers: int = 0
    T_cam_pad: Array | None = None
    cov_cam: Array | None = None
    T_world_pad: Array | None = None
    cov_world: Array | None = None
    rms_px: float = float("nan")
    gate: str = ""
    xy: Array = field(default_factory=lambda: np.zeros((0, 2)))
    X_pad: Array = field(default_factory=lambda: np.zeros((0, 3)))
    ms: float = 0.0


class TargetStage:
    def __init__(self, rig: Rig, cfg: TargetFilterConfig | None = None):
        if rig.target is None:
            raise RigError(f"{rig.source}: the rig has no [target] (the landing board the onboard camera tracks; "
                           "rigs/README.md)")
        self.rig = rig
        self.spec = rig.target
        self.model = rig.onboard.model
        self.T_body_cam = rig.onboard.T_parent_cam
        ids, corners = layout(self.spec)
        self.board = {int(i): c for i, c in zip(ids, corners)}
        self.filter = TargetFilter(cfg)
        self.box = carrier_box(self.spec)
        self.counts = {"frames": 0, "detected": 0, "rejected": 0}
        self.last: TargetObservation | None = None

    def step(self, t_ns: int, img: NDArray[np.uint8] | None, T_world_body: Array | None,
             cov_body: Array | None) -> TargetObservation:
        """One onboard frame (grey; None if it did not decode) with the vehicle's estimate at its
        time (``T_world_body``, ``cov_body`` 6x6 over [dtheta, dp]; None: no estimate, the pose stays
        camera-relative): :meth:`detect` then :meth:`update`."""
        t0 = time.perf_counter()
        obs = self.detect(t_ns, img)
        return self.update(t_ns, obs, T_world_body, cov_body, (time.perf_counter() - t0) * 1e3)

    def detect(self, t_ns: int, img: NDArray[np.uint8] | None) -> TargetObservation | None:
        """The image's side (no state: it runs where the image is, e.g. the replay's odometry
        worker): the board's camera-relative pose and covariance, or None (not found, or no image)."""
        return self._detect(t_ns, img)

    def update(self, t_ns: int, obs: TargetObservation | None, T_world_body: Array | None,
               cov_body: Array | None, detect_ms: float = 0.0) -> TargetObservation:
        """The filter's side: a detection of the frame at ``t_ns`` (:meth:`detect`; None: not seen)
        carried into the world through the vehicle's estimate and fed to the target filter; the
        filter's state after it in the returned observation, whose ``ms`` is ``detect_ms`` (the
        detection's time, wherever it ran) plus this update's."""
        t0 = time.perf_counter()
        self.counts["frames"] += 1
        if obs is not None and T_world_body is not None and np.all(np.isfinite(T_world_body)):
            cb = cov_body if cov_body is not None else np.zeros((6, 6))
            assert obs.T_cam_pad is not None and obs.cov_cam is not None
            T, rel, total = pad_in_world(T_world_body, cb, self.T_body_cam, obs.T_cam_pad, obs.cov_cam)
            obs.T_world_pad, obs.cov_world = T, total
            obs.gate = self.filter.update(t_ns, T, rel)
            if obs.gate == "rejected":
                self.counts["rejected"] += 1
        if obs is None:
            obs = TargetObservation(t_ns, False, TargetState(t_ns, "unseen"))
        else:
            self.counts["detected"] += 1
        obs.state = self.filter.predict(t_ns)
        obs.ms = detect_ms + (time.perf_counter() - t0) * 1e3
        self.last = obs
        return obs

    @property
    def summary(self) -> dict:
        """The stage's counters (frames, detected, rejected) and the jumps of the vehicle's
        estimate the filter followed: what a run reports of it."""
        return {**self.counts, "jumps_followed": self.filter.jumps}

    def _detect(self, t_ns: int, img: NDArray[np.uint8] | None) -> TargetObservation | None:
        if img is None or img.ndim != 2:
            return None
        ids, corners = cvad.detect_aruco(img, self.spec.dictionary)
        keep = [k for k, i in enumerate(ids) if int(i) in self.board]
        if len(keep) * 4 < MIN_CORNERS:
            return None
        X = np.concatenate([self.board[int(ids[k])] for k in keep])
        uv = np.concatenate([corners[k] for k in keep])
        xy = self.model.pixels_to_normalized(uv)
        res = cvad.pnp_planar(X, xy, 2.0 / self.model.fx)
        if res is None:
            return None
        R, t, inl = res
        if t[2] <= 0 or inl.sum() < MIN_CORNERS:
            return None
        cov, rms = pnp_covariance(R, t, X[inl], xy[inl], self.model.fx, self.spec.pixel_sigma)
        return TargetObservation(t_ns, True, TargetState(t_ns, "unseen"), len(keep), make_T(R, t), cov,
                                 rms_px=rms, xy=xy[inl], X_pad=X[inl])

    def ground_mask(self, t_ns: int, T_world_body: Array | None) -> NDArray[np.uint8] | None:
        """Where the static ground is in the onboard image at ``t_ns`` (255; the carrier 0), from the
        filter's prediction and the vehicle's pose; None while the target is not tracked."""
        return mask_from_hull(self.carrier_hull(t_ns, T_world_body), self.model.width, self.model.height)

    def carrier_hull(self, t_ns: int, T_world_body: Array | None) -> NDArray[np.int32] | None:
        """The carrier's outline in the onboard image at ``t_ns`` (K, 1, 2 pixel vertices of its
        convex hull; (0, 1, 2): tracked but not in view), from the filter's prediction and the
        vehicle's pose; None while the target is not tracked. What :func:`mask_from_hull` fills:
        a few vertices, not an image, to send to where the odometry runs."""
        st = self.filter.predict(t_ns)
        if not st.usable or T_world_body is None or not np.all(np.isfinite(T_world_body)):
            return None
        T_cam_pad = invert_T(T_world_body @ self.T_body_cam) @ st.T_world_pad()
        Xc = self.box @ T_cam_pad[:3, :3].T + T_cam_pad[:3, 3]
        none = np.zeros((0, 1, 2), np.int32)
        if np.all(Xc[:, 2] <= 0.05):
            return none
        Xc[:, 2] = np.maximum(Xc[:, 2], 0.05)  # a corner behind the camera: pushed in front (the hull grows)
        uv = self.model.project(Xc)
        if not np.all(np.isfinite(uv)):
            return none
        return cv2.convexHull(np.clip(uv, -1e4, 1e4).astype(np.float32)).astype(np.int32)


def mask_from_hull(hull: NDArray[np.int32] | None, width: int, height: int) -> NDArray[np.uint8] | None:
    """The odometry's ground mask (height, width; 255 ground, 0 the carrier dilated by
    ``MASK_DILATE_PX``) from :meth:`TargetStage.carrier_hull`; None for None (target not tracked)."""
    if hull is None:
        return None
    mask = np.full((height, width), 255, np.uint8)
    if len(hull) == 0:
        return mask
    cv2.fillConvexPoly(mask, hull, 0)
    return cv2.erode(mask, np.ones((2 * MASK_DILATE_PX + 1,) * 2, np.uint8))
