"""Onboard homography odometry stage: downward images in, relative motion and integrated pose out.

Per frame: KLT-track corners from the previous frame (forward-backward checked), starting at a
constant-velocity prediction of the image motion (a shallow pyramid then suffices; the full
pyramid from zero motion is the fallback), keeping for each track its position in the current
*keyframe*; every few frames, re-align the tracks on the keyframe image through the current warp
(so the per-step KLT errors, biased under zoom, do not pile up along the chain); undistort the
points (never the image); robust homography keyframe -> current (MAGSAC++); refuse poor fits
(too few inliers, low inlier ratio, degenerate spread); decompose H = R + (t/d) n^T
(``core.homography``, Ma et al., *An Invitation to 3-D Vision*, sec. 5.3.3) and pick the solution
by visibility, the flat-terrain prior and temporal consistency; refine the 6-DoF motion with the
plane fixed and a tight prior on its tilt from the reference attitude's vertical; metric scale from the keyframe camera's height above the ground, taken from the
pipeline's estimate (the rig or the fused pose: the caller says which, and it is reported); chain
``T_world_cam = T_world_cam_kf @ T_kf_cur``. A new keyframe is taken when the tracks thin out or
the fit degrades, so drift accrues per keyframe rather than per frame (``keyframes=False`` gives
plain frame-to-frame odometry, for comparison). With ``normal_prior="level"`` (default) each
keyframe's roll and pitch are taken from the reference attitude's vertical, as inertially aided
VO takes them from gravity (with the tilt prior, the output roll and pitch are essentially the
reference's); heading and position are the homographies' own.

The ground is the plane z = 0 of the world (flat-terrain assumption).
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from uavtrack.adapters import opencv as cvad
from uavtrack.core import homography as hg
from uavtrack.frames import invert_T, make_T, skew, so3_exp, so3_log
from uavtrack.model import PoseEstimate
from uavtrack.rig import Rig

Array = NDArray[np.float64]
REALIGN_EVERY = 3  # frames between re-alignments of the tracks on the keyframe (see _realign)
PREDICTED_LEVELS = 1  # KLT pyramid levels above full resolution when the search starts at a prediction
# tilt prior of each motion (deg): the reference attitude's vertical in the current camera. Tight,
# because the points alone leave a small rotation and a translation of d times that angle nearly
# interchangeable (`python -m benchmarks.odometry_checks --only tilt_prior`, `takeoff` with the true
# vertical: drift 1.43 % without, 0.16 % at 0.05 deg, 0.08 % at 0.01 deg); 0.05 deg balances that
# against the rig's own attitude noise (~0.1 deg). A reference propagated with a gyro (the fused
# estimate) changes by ~0.004 deg of bias per 33 ms frame: FUSED_TILT_PRIOR_SIGMA for that one
TILT_PRIOR_SIGMA = 0.05
FUSED_TILT_PRIOR_SIGMA = 0.01
MIN_GROUND_FRACTION = 0.3  # below this much static ground in view (a car filling it) the odometry stops
PRIOR_TAU_S = 2.0  # time constant of the pull of the prior's attitude toward the reference [s]


@dataclass
class RelativeMotion:
    """Motion of the body between two instants, for fusion as a between-pose measurement.

    ``T_b0_b1`` is the pose of the body at ``t1_ns`` in the body frame at ``t0_ns``; ``cov`` is
    6x6 over [dtheta, dp] in frame b0 (left perturbation, docs/frames.md).
    """

    t0_ns: int
    t1_ns: int
    T_b0_b1: Array
    cov: Array
    diag: dict = field(default_factory=dict)


@dataclass
class _Keyframe:
    t_ns: int
    T_world_cam: Array
    height: float  # camera height above the ground at the keyframe [m]
    height_source: str
    R_world_cam_prior: Array  # attitude used for the flat-terrain prior at the keyframe
    pts_kf: NDArray[np.float32]  # (N, 2) distorted px in the keyframe
    pts_prev: NDArray[np.float32]  # (N, 2) in the previous frame
    img: NDArray[np.uint8] | None = None  # the keyframe image (tracks are re-aligned on it)
    height_sigma: float = 0.0  # the reference height's standard deviation at the keyframe [m]


@dataclass(frozen=True)
class _CamMotion:
    """The keyframe camera -> current camera motion of one fit: ``T_c2_c1`` as (R21, t21), its 6x6
    covariance (camera frame c1, [dtheta, dp]), which of the given tracks are inliers (indices), and
    the fit's diagnostics."""

    R21: Array
    t21: Array
    cov: Array
    inliers: NDArray[np.intp]
    diag: dict


@dataclass(frozen=True)
class _Fit:
    """One attempt at the current frame: the motion (None when it failed), the number of tracks,
    the tracked points (N, 2) and which tracked (N,)."""

    motion: _CamMotion | None
    n_tracks: int
    p1: NDArray[np.float32]
    ok: NDArray[np.bool_]


@dataclass(frozen=True)
class _Chain:
    """The state a trial re-anchoring may change, kept to put back when the trial fails."""

    kf: "_Keyframe | None"
    prev_img: NDArray[np.uint8] | None
    T_world_cam: Array | None
    R_corr: Array
    t_prev_over_d: Array | None
    kf_in_past: bool


class HomographyOdometry:
    """Stateful odometry; :meth:`reset` sets the known initial pose. Never raises on bad frames."""

    def __init__(self, rig: Rig, keyframes: bool = True, max_features: int = 180, min_tracks: int = 60,
                 min_inliers: int = 40, min_inlier_ratio: float = 0.6, min_spread: float = 0.15,
                 normal_prior: str = "level", grid: NDArray[np.float32] | None = None):
        """``grid``: the onboard camera's undistortion grid if already computed (another instance's
        ``grid``)."""
        self.cam = rig.onboard
        self.model = rig.onboard.model
        self.T_body_cam = rig.onboard.T_parent_cam
        self.T_cam_body = invert_T(self.T_body_cam)
        self.keyframes = keyframes
        # the flat-terrain prior's vertical: from the pipeline's attitude estimate ("reference", as the
        # height is) or from the odometry's own integrated attitude ("self"). With "self", an attitude
        # error tilts the assumed plane, and translation along the normal turns that tilt into more
        # rotation error (positive feedback: the roll error grows with the height climbed).
        # "level" (default) also takes each keyframe's roll and pitch from that vertical, as inertial
        # VO takes them from gravity: heading and position stay the homographies' own, but a tilt error
        # no longer persists and turns every later translation.
        if normal_prior not in ("level", "reference", "self"):
            raise ValueError("normal_prior must be 'level', 'reference' or 'self'")
        self.normal_prior = normal_prior
        self.R_ref: Array | None = None
        self.ref_height_sigma = 0.0
        self.ref_tilt_sigma = TILT_PRIOR_SIGMA
        self.R_corr = np.eye(3)  # correction of our attitude toward the reference (flat-terrain prior)
        self.last_cov = np.zeros((6, 6))  # covariance reported with the pose (see _pose_cov)
        self.max_features = max_features
        self.min_tracks = min_tracks
        self.min_inliers = min_inliers
        self.min_inlier_ratio = min_inlier_ratio
        self.min_spread = min_spread  # inlier spread (std of normalised coords) below this: degenerate
        self.kf: _Keyframe | None = None
        self.prev_img: NDArray[np.uint8] | None = None
        self.grid = grid if grid is not None else self.model.normalized_grid()
        if self.grid.shape != (self.model.height, self.model.width, 2):
            raise ValueError("undistortion grid does not match the onboard camera")
        self.T_world_cam: Array | None = None
        self.t_last: int | None = None
        self.t_prev_over_d: Array | None = None
        self.t_prev_good = 0
        self.h_prev_good: tuple[float, str] = (0.0, "odometry")
        self.fail_streak = 0
        self.last_reject = ""
        self.kf_in_past = False  # the keyframe was re-anchored on an earlier frame (see process)
        self.lost = False  # the chain broke without a reference to restart from: no position
        # constant-velocity prediction of the image motion (pixels, previous -> current frame), the
        # KLT search's starting point: large motions then need no coarse pyramid levels
        self.H_step: Array | None = None
        self.frames_since_good = 1
        self.frames_since_realign = 0
        self.counts: Counter[str] = Counter()
        # where the ground is (255) in this frame: a moving target (a car) masked out by the caller
        self.mask: NDArray[np.uint8] | None = None

    def reset(self, t_ns: int, T_world_body: Array) -> None:
        """Start from a known pose (the keyframe is taken at the next frame)."""
        self.T_world_cam = T_world_body @ self.T_body_cam
        self.last_cov = np.zeros((6, 6))  # the initial pose is given as known
        self.kf = None
        self.prev_img = None
        self.H_step = None
        self.t_last = t_ns
        self.lost = False

    @property
    def initialised(self) -> bool:
        return self.T_world_cam is not None

    def _new_keyframe(self, t_ns: int, img: NDArray[np.uint8], height: float, source: str) -> None:
        assert self.T_world_cam is not None
        pts = cvad.detect_corners(img, self.max_features, min_distance=max(8.0, self.model.width / 45), mask=self.mask)
        R_prior = self.T_world_cam[:3, :3]
        if self.normal_prior != "self":
            R_prior = self.R_corr @ R_prior
            if self.normal_prior == "level" and self.R_ref is not None:
                # keyframe tilt from the prior's vertical, heading kept: the smallest rotation (in the
                # camera frame) taking our world-up direction onto the prior's
                up_mine, up_prior = self.T_world_cam[2, :3], R_prior[2, :]
                axis = np.cross(up_mine, up_prior)
                ang = np.arctan2(np.linalg.norm(axis), float(up_mine @ up_prior))
                Q = so3_exp(axis / max(np.linalg.norm(axis), 1e-15) * ang)
                self.T_world_cam = self.T_world_cam.copy()
                self.T_world_cam[:3, :3] = self.T_world_cam[:3, :3] @ Q.T
                self.R_corr = R_prior @ self.T_world_cam[:3, :3].T
        self.kf = _Keyframe(t_ns, self.T_world_cam.copy(), height, source, R_prior.copy(), pts.copy(), pts.copy(), img, self.ref_height_sigma)
        self.prev_img = img
        self.h_prev_good = (height, source)
        self.t_prev_good = t_ns
        self.t_prev_over_d = None
        self.counts["keyframes"] += 1

    def process(self, t_ns: int, img: NDArray[np.uint8] | None, T_world_body_ref: Array | None,
                ref_source: str = "rig", ref_vertical_ok: bool = True, ref_height_sigma: float = 0.0,
                ref_tilt_sigma_deg: float | None = None, mask: NDArray[np.uint8] | None = None
                ) -> tuple[PoseEstimate, RelativeMotion | None]:
        """One onboard frame. ``T_world_body_ref``: the pipeline's current pose estimate (for the
        height that scales the motion, and the vertical); None when there is none (the odometry's own
        height is used, reported as ``height_source = odometry``). ``ref_vertical_ok=False``: the
        reference's attitude is poor (a one-camera PnP pose): then neither the tilt prior nor the
        levelling uses it, and the odometry's tilt is its own until the reference is good.
        ``ref_height_sigma`` [m]: the reference height's standard deviation (scales the motions'
        translation covariance; at least 1 cm is assumed). ``ref_tilt_sigma_deg``: the tilt prior's
        standard deviation for this reference (default ``TILT_PRIOR_SIGMA``, set for the rig).
        ``mask`` (H, W) uint8: where the static ground is (255); what moves (a car under the
        vehicle) is 0, and no corner is taken or tracked there. When less than
        ``MIN_GROUND_FRACTION`` of the image is ground, the frame gives no motion and the chain
        restarts from the reference when the ground is back (``mode`` "target_fills_view")."""
        t0 = time.perf_counter()
        self.mask = mask
        if self.T_world_cam is None:
            return PoseEstimate(t_ns, "odometry", False, mode="uninitialised"), None
        if img is None or img.ndim != 2 or img.shape != (self.model.height, self.model.width):
            self.counts["bad_frame"] += 1
            return self._pose(t_ns, False, "bad_frame", t0), None
        height, source = self._take_reference(T_world_body_ref, ref_source, ref_vertical_ok, ref_height_sigma,
                                              ref_tilt_sigma_deg)
        if mask is not None and float(np.count_nonzero(mask)) < MIN_GROUND_FRACTION * mask.size:
            # the moving target fills the view: no ground to measure; never the target's motion
            self.counts["target_fills_view"] += 1
            self.lost = True
            self.kf = None
            return self._pose(t_ns, False, "target_fills_view", t0), None
        if self.lost:
            # the chain broke with no reference to restart from: no position until one comes, then
            # a fresh chain from it (never the stale pose)
            if T_world_body_ref is None or not np.all(np.isfinite(T_world_body_ref)):
                self.counts["lost_frames"] += 1
                return self._pose(t_ns, False, "lost", t0), None
            self._anchor(T_world_body_ref)
            self._new_keyframe(t_ns, img, height, source)
            return self._pose(t_ns, True, "keyframe", t0, {"reanchored": ref_source}), None
        if self.kf is None or self.prev_img is None:
            self._new_keyframe(t_ns, img, height, source)
            return self._pose(t_ns, True, "keyframe", t0), None
        fit = self._fit_frame(img)
        if fit.motion is None:
            return self._no_motion(t_ns, img, height, source, fit, t0, T_world_body_ref, ref_source), None
        return self._accept(t_ns, img, height, source, fit, t0)

    def _take_reference(self, T_world_body_ref: Array | None, ref_source: str, ref_vertical_ok: bool,
                        ref_height_sigma: float, ref_tilt_sigma_deg: float | None) -> tuple[float, str]:
        """Take the reference's height and vertical (see :meth:`process`); returns the height that
        scales this frame's motion and where it came from."""
        if T_world_body_ref is None or not np.all(np.isfinite(T_world_body_ref)):
            self.R_ref = None
            return float(self.T_world_cam[2, 3]), "odometry"
        T_ref_cam = T_world_body_ref @ self.T_body_cam
        self.R_ref = T_ref_cam[:3, :3] if ref_vertical_ok else None
        self.ref_height_sigma = float(ref_height_sigma) if np.isfinite(ref_height_sigma) else 1.0
        self.ref_tilt_sigma = TILT_PRIOR_SIGMA if ref_tilt_sigma_deg is None else float(ref_tilt_sigma_deg)
        if self.normal_prior != "self" and ref_vertical_ok:
            # complementary filter: our own attitude, pulled toward the reference with time
            # constant PRIOR_TAU_S (averages the reference's per-frame noise, removes our drift)
            dt = 1.0 / self.cam.rate_hz
            R_mine = self.R_corr @ self.T_world_cam[:3, :3]
            err = so3_log(self.R_ref @ R_mine.T)
            self.R_corr = so3_exp(min(dt / PRIOR_TAU_S, 1.0) * err) @ self.R_corr
        return float(T_ref_cam[2, 3]), ref_source

    def _fit_frame(self, img: NDArray[np.uint8]) -> _Fit:
        """The keyframe -> this frame motion, with the fallbacks: re-anchor at the last good frame
        when the keyframe's tracks gave out; measure from the last good frame instead when the
        keyframe's fit is degrading (kept only if that works)."""
        fit = self._fit_with_retry(img)
        if fit.motion is None and self.kf.t_ns != self.t_prev_good:
            # the keyframe's tracks gave out: re-anchor at the last good frame (its pose is known)
            # and try once more from there, so no motion is lost
            fit = self._reanchor_and_fit(img, compensate=True)
        if fit.motion is not None and self.keyframes and self.kf.t_ns != self.t_prev_good and \
                self._degraded(fit.n_tracks, fit.motion.diag):
            # the keyframe's tracks are thinning or the fit is degrading: measure this frame from
            # the last good frame instead (a fresh keyframe there, one step away) rather than keep
            # a degraded fit and hand it on to the next keyframe
            saved = self._save_chain()
            retry = self._reanchor_and_fit(img, compensate=False)
            if retry.motion is not None:
                fit = retry
                self.counts["early_keyframes"] += 1
            else:
                self._restore_chain(saved)
        return fit

    def _save_chain(self) -> _Chain:
        return _Chain(self.kf, self.prev_img, self.T_world_cam, self.R_corr, self.t_prev_over_d, self.kf_in_past)

    def _restore_chain(self, c: _Chain) -> None:
        self.kf, self.prev_img, self.T_world_cam, self.R_corr = c.kf, c.prev_img, c.T_world_cam, c.R_corr
        self.t_prev_over_d, self.kf_in_past = c.t_prev_over_d, c.kf_in_past

    def _no_motion(self, t_ns: int, img: NDArray[np.uint8], height: float, source: str, fit: _Fit,
                   t0: float, T_world_body_ref: Array | None = None, ref_source: str = "rig") -> PoseEstimate:
        """No motion for this frame: skip it (the next frame is tracked from the last good one).
        After 5 frames in a row the chain is broken: it restarts here, anchored on the reference
        pose when there is one; without one the odometry is lost (no position) until a reference
        comes (:meth:`process`). A chain never carries on from the stale pose."""
        self.counts["no_motion"] += 1
        self.fail_streak += 1
        self.frames_since_good += 1
        if self.fail_streak > 5:
            self.counts["chain_restarts"] += 1
            self.fail_streak = 0
            self.frames_since_good = 1
            if T_world_body_ref is not None and np.all(np.isfinite(T_world_body_ref)):
                self._anchor(T_world_body_ref)
                self.counts["reanchored"] += 1
                self._new_keyframe(t_ns, img, height, source)
                return self._pose(t_ns, False, "no_motion", t0, {"tracks": fit.n_tracks, "reason": self.last_reject,
                                                                  "reanchored": ref_source})
            self.lost = True
            self.kf = None
            return self._pose(t_ns, False, "lost", t0, {"tracks": fit.n_tracks, "reason": self.last_reject})
        return self._pose(t_ns, False, "no_motion", t0, {"tracks": fit.n_tracks, "reason": self.last_reject})

    def _anchor(self, T_world_body: Array) -> None:
        """Take the reference pose as the chain's pose (its covariance is the reference's, not ours:
        the integrated pose restarts as known)."""
        self.T_world_cam = T_world_body @ self.T_body_cam
        self.R_corr = np.eye(3)
        self.last_cov = np.zeros((6, 6))
        self.H_step = None
        self.lost = False

    def _accept(self, t_ns: int, img: NDArray[np.uint8], height: float, source: str, fit: _Fit,
                t0: float) -> tuple[PoseEstimate, RelativeMotion]:
        """A fitted frame: the chain moves on, the motion goes out, a keyframe is taken when due."""
        kf, m = self.kf, fit.motion
        assert kf is not None and m is not None
        prev_pts = kf.pts_prev
        kf.pts_kf, kf.pts_prev = kf.pts_kf[fit.ok], fit.p1[fit.ok]
        self.prev_img = img
        self.t_prev_good = t_ns
        self.h_prev_good = (height, source)
        self.fail_streak = 0
        inl = np.flatnonzero(fit.ok)[m.inliers]
        if self.frames_since_good == 1:  # the step's image motion, from the homography's inliers
            self.H_step = cvad.fit_homography_lsq(prev_pts[inl], fit.p1[inl])
        self.frames_since_good = 1
        T_kf_cur = invert_T(make_T(m.R21, m.t21))
        self.T_world_cam = kf.T_world_cam @ T_kf_cur
        rel = RelativeMotion(kf.t_ns, t_ns, self.T_body_cam @ T_kf_cur @ self.T_cam_body,
                             self._cov_to_body(T_kf_cur, m.cov),
                             dict(m.diag, height_source=kf.height_source, normal_prior=self.normal_prior
                                  if self.R_ref is not None else "self"))
        # keyframe management
        if not self.keyframes or self.kf_in_past or self._degraded(fit.n_tracks, m.diag):
            self._new_keyframe(t_ns, img, height, source)
            self.kf_in_past = False
        self.last_cov = self._pose_cov(rel)
        est = self._pose(t_ns, True, "homography", t0, dict(m.diag, height=kf.height, height_source=kf.height_source))
        return est, rel

    def _degraded(self, n_tracks: int, diag: dict) -> bool:
        """The keyframe's tracks are thinning out or the fit is degrading: time for a new keyframe."""
        return (n_tracks < self.min_tracks or diag["inlier_ratio"] < self.min_inlier_ratio + 0.1
                or diag["spread"] < 1.5 * self.min_spread)

    def _fit_with_retry(self, img: NDArray[np.uint8]) -> _Fit:
        """:meth:`_track_and_fit`, and once more on an exposure-compensated copy if that fails.

        Compensation (KLT assumes brightness constancy) is only a retry: the mean level also
        changes with the scenery under fast motion, and the raw frame stays the next "previous"
        (chained compensated copies drift until they saturate)."""
        res = self._track_and_fit(img)
        return res if res.motion is not None else (self._retry_compensated(img) or res)

    def _reanchor_and_fit(self, img: NDArray[np.uint8], compensate: bool) -> _Fit:
        """A new keyframe at the last good frame, then this frame measured from it. The keyframe
        is then in the past: the frame measured from it becomes the next keyframe (see process),
        so that the fusion, which clones the pose when a keyframe is taken and cannot clone an
        instant older than the filter, never sees a keyframe in the past."""
        self._new_keyframe(self.t_prev_good, self.prev_img, *self.h_prev_good)
        self.kf_in_past = True
        return self._fit_with_retry(img) if compensate else self._track_and_fit(img)

    def _retry_compensated(self, img: NDArray[np.uint8]) -> _Fit | None:
        assert self.prev_img is not None
        m_prev, m_cur = float(cv2.mean(self.prev_img)[0]), float(cv2.mean(img)[0])
        if m_cur <= 1.0 or abs(m_prev / m_cur - 1.0) < 0.03:
            return None
        self.counts["exposure_compensated"] += 1
        return self._track_and_fit(cv2.convertScaleAbs(img, alpha=m_prev / m_cur))

    def _track_and_fit(self, img: NDArray[np.uint8]) -> _Fit:
        """KLT from the last good frame to img, then the keyframe -> img motion (or None).

        First from the constant-velocity prediction on a shallow pyramid; if that gives too few
        tracks or no motion, again from zero motion on the full pyramid."""
        kf = self.kf
        assert kf is not None and self.prev_img is not None
        if self.H_step is not None:
            H = np.linalg.matrix_power(self.H_step, self.frames_since_good)
            p1, ok = cvad.track_klt(self.prev_img, img, kf.pts_prev, guess=cvad.apply_homography(H, kf.pts_prev),
                                    levels=PREDICTED_LEVELS)
            ok = self._on_ground(p1, ok)
            n = int(ok.sum())
            self.counts["predicted_tracking"] += 1
            if n >= self.min_tracks:
                p1 = self._realign(img, p1, ok)
                motion = self._motion(kf, kf.pts_kf[ok], p1[ok], n)
                if motion is not None:
                    return _Fit(motion, n, p1, ok)
        p1, ok = cvad.track_klt(self.prev_img, img, kf.pts_prev)
        ok = self._on_ground(p1, ok)
        n = int(ok.sum())
        self.counts["full_search"] += 1
        p1 = self._realign(img, p1, ok)
        return _Fit(self._motion(kf, kf.pts_kf[ok], p1[ok], n), n, p1, ok)

    def _on_ground(self, p1: NDArray[np.float32], ok: NDArray[np.bool_]) -> NDArray[np.bool_]:
        """Tracks that end on the masked-out target are dropped (``mask``, :meth:`process`)."""
        if self.mask is None:
            return ok
        h, w = self.mask.shape
        j = np.clip(np.round(p1[:, 1]).astype(int), 0, h - 1)
        i = np.clip(np.round(p1[:, 0]).astype(int), 0, w - 1)
        dropped = ok & (self.mask[j, i] == 0)
        if dropped.any():
            self.counts["tracks_on_target"] += int(dropped.sum())
        return ok & ~dropped

    def _realign(self, img: NDArray[np.uint8], p1: NDArray[np.float32], ok: NDArray[np.bool_]) -> NDArray[np.float32]:
        """Re-align the chained tracks on the keyframe image through the current warp.

        A chain of translational KLT steps adds each step's error, and under a zoom (climb,
        descent) that error is a bias, so it grows linearly. Here this frame is warped into the
        keyframe by the tracks' homography (pixels, least squares), each keyframe point is
        aligned on it at full resolution from its own position, and the result mapped back: the
        patches then match in scale and rotation, and the error no longer accumulates."""
        kf = self.kf
        self.frames_since_realign += 1
        if (kf.img is None or kf.img is self.prev_img or ok.sum() < self.min_inliers
                or self.frames_since_realign < REALIGN_EVERY):
            return p1
        self.frames_since_realign = 0
        idx = np.flatnonzero(ok)
        H = cvad.fit_homography_lsq(kf.pts_kf[idx], p1[idx])
        if H is None:
            return p1
        q, st = cvad.align_through_warp(kf.img, img, kf.pts_kf[idx], H)
        good = st & (np.linalg.norm(q - p1[idx], axis=1) < 1.5)
        out = p1.copy()
        out[idx[good]] = q[good]
        self.counts["realigned_tracks"] += int(good.sum())
        return out

    def _motion(self, kf: _Keyframe, pts_kf: NDArray, pts_cur: NDArray, n_tracks: int) -> _CamMotion | None:
        """The keyframe -> current camera motion from matched points (distorted px), or None (the
        reason counted and kept in ``last_reject``): robust homography, decomposition with the
        flat-terrain prior, 6-DoF refinement with the plane fixed, covariance from the information."""
        if n_tracks < self.min_inliers:
            return self._reject("few_tracks")
        x1 = self.model.lookup_normalized(self.grid, pts_kf)
        x2 = self.model.lookup_normalized(self.grid, pts_cur)
        thr = 1.0 / self.model.fx  # 1 px
        H, inl = cvad.find_homography(x1, x2, thr)
        n_in = int(inl.sum())
        if H is None or n_in < self.min_inliers or n_in / n_tracks < self.min_inlier_ratio:
            return self._reject("few_inliers")
        spread = float(np.sqrt(np.mean(np.var(x1[inl], axis=0))))
        if spread < self.min_spread:
            return self._reject("degenerate_spread")
        Hn = hg.normalize(H, x1[inl])
        n_prior = kf.R_world_cam_prior.T @ np.array([0.0, 0.0, -1.0])  # world down, seen from the keyframe camera
        sol = hg.select(hg.decompose(Hn), x1[inl], n_prior, self.t_prev_over_d)
        if sol is None:
            return self._reject("no_valid_decomposition")
        # a near-zero translation leaves the normal undetermined: then only the rotation matters
        if sol.n @ n_prior < np.cos(np.radians(25)) and np.linalg.norm(sol.t_over_d) > 0.01:
            return self._reject("normal_off_prior")
        d = max(kf.height, 0.02)
        # refine over 6 DoF with the plane fixed by the flat-terrain prior (n_prior, d)
        n_fit = n_prior
        n2_prior, sig_t = None, np.inf
        if self.R_ref is not None and self.normal_prior != "self" and self.ref_tilt_sigma > 0:
            n2_prior = self.R_ref.T @ np.array([0.0, 0.0, -1.0])  # world down in this camera, from the reference
            sig_t = np.radians(self.ref_tilt_sigma)
        R21, t21, rms = hg.refine_planar_pose(x1[inl], x2[inl], sol.R, sol.t_over_d * d, n_fit, d,
                                              n2_prior=n2_prior, sigma_px=0.15 / self.model.fx, sigma_tilt=sig_t)
        if not (np.all(np.isfinite(R21)) and np.all(np.isfinite(t21))):
            return self._reject("non_finite")
        self.t_prev_over_d = t21 / d
        sigma = max(rms, 0.05 / self.model.fx)
        info = hg.relative_pose_information(x1[inl], x2[inl], R21, t21, n_fit, d, sigma)
        try:
            cov = np.linalg.inv(info + np.eye(6) * 1e-12)
        except np.linalg.LinAlgError:
            return self._reject("singular_information")
        # the keyframe height's uncertainty scales the translation: 1 cm, or the reference's own
        # (a one-camera PnP height is good to a few cm only)
        s_rel = max(0.01, kf.height_sigma) / max(d, 0.05)
        p12 = -R21.T @ t21
        cov[3:, 3:] += np.outer(p12, p12) * s_rel**2
        diag = {"tracks": n_tracks, "inliers": n_in, "inlier_ratio": n_in / n_tracks, "spread": spread,
                "residual_px": sigma * self.model.fx, "normal_angle_deg": float(np.degrees(np.arccos(
                    np.clip(sol.n @ n_prior, -1, 1)))), "h_residual_px": float(self._h_residual(Hn, x1[inl], x2[inl]))}
        return _CamMotion(R21, t21, cov, np.flatnonzero(inl), diag)

    def _reject(self, why: str) -> None:
        self.counts[f"reject_{why}"] += 1
        self.last_reject = why
        return None

    def _h_residual(self, Hn: Array, x1: Array, x2: Array) -> float:
        pr = np.column_stack([x1, np.ones(len(x1))]) @ Hn.T
        return float(np.sqrt(np.mean((pr[:, :2] / pr[:, 2:3] - x2) ** 2)) * self.model.fx)

    def _cov_to_body(self, T_kf_cur: Array, cov_c: Array) -> Array:
        """Covariance of T_b0_b1 = A T_c0_c1 A^-1 (A = T_body_cam) from that of T_c0_c1.

        With R_c <- exp(dth) R_c, p_c <- p_c + dp: dth_b = R_bc dth and
        dp_b = [R_b t_bc]x R_bc dth + R_bc dp (R_b = R_b0_b1, t_bc the camera's lever arm).
        """
        R_bc, t_bc = self.T_body_cam[:3, :3], self.T_body_cam[:3, 3]
        R_b = R_bc @ T_kf_cur[:3, :3] @ R_bc.T
        J = np.zeros((6, 6))
        J[:3, :3] = R_bc
        J[3:, :3] = skew(R_b @ t_bc) @ R_bc
        J[3:, 3:] = R_bc
        return J @ cov_c @ J.T

    def _pose_cov(self, rel: RelativeMotion) -> Array:
        """World-frame covariance of the integrated pose: the keyframe's is not tracked (it grows
        without bound); report the latest step's, rotated into the world, as a lower bound. Frames
        without a motion step repeat the last one."""
        R = (self.T_world_cam @ self.T_cam_body)[:3, :3]
        Rk = R @ rel.T_b0_b1[:3, :3].T
        G = np.zeros((6, 6))
        G[:3, :3] = Rk
        G[3:, 3:] = Rk
        return G @ rel.cov @ G.T

    def _pose(self, t_ns: int, valid: bool, mode: str, t0: float, diag: dict | None = None) -> PoseEstimate:
        assert self.T_world_cam is not None
        T = self.T_world_cam @ self.T_cam_body
        d = dict(diag or {})
        d["ms"] = (time.perf_counter() - t0) * 1e3
        return PoseEstimate(t_ns, "odometry", valid and bool(np.all(np.isfinite(T))), T, self.last_cov.copy(), mode, d)
