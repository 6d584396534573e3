"""The pipeline: rig tracking, homography odometry and (optionally) fusion, in time order.

:class:`Pipeline` takes decoded images and IMU samples (or the results of stages run in worker
processes, ``uavtrack.workers``) and gives one :class:`PipelineOutput` per input. ``run_log(path)``
runs it over a recording and collects every estimate (tests and benchmarks call it; the replay
daemon, ``uavtrack.replay``, drives the same class). The odometry's scale comes from the rig
estimate extrapolated to the onboard exposure time with the tracker's velocity
(:class:`uavtrack.tracking.RigState`); while the rig has no pose, from the fused estimate or the
odometry's own height (reported per step as ``height_source``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from uavtrack.adapters.mcaplog import ReadReport, read_messages, read_metadata
from uavtrack.adapters.jpeg import decoded_jpeg
from uavtrack.adapters.opencv import decode_jpeg
from uavtrack.framesets import FrameSet, FrameSetGrouper, grouper_for
from uavtrack.fusion import FusionBackend, FusionPolicy, RigView, make_fusion
from uavtrack.fusion.timeshift import CameraImuTimeshift, GyroTimeshift
from uavtrack.logformat import image_from_message, image_topics, imu_from_message, in_stamp_order, is_imu, load_rig_from_log
from uavtrack.logformat import topics as tp
from uavtrack.model import FusedEstimate, PoseEstimate
from uavtrack.odometry import RelativeMotion
from uavtrack.odometry_stage import OdometryStage, OdometryStep, needs_fused
from uavtrack.rig import Rig
from uavtrack.target_stage import TARGET_MISSIONS, TargetObservation, TargetStage

MAX_DEFERRED = 3  # odometry steps held for the fusion while no rig pose comes
TIMESHIFT_USE_SIGMA_S = 0.5e-3  # the camera-IMU offset re-times the rig's poses once known this well
from uavtrack.tracking import RigState, RigTracker


@dataclass
class PipelineOutput:
    rig: PoseEstimate | None = None
    odometry: PoseEstimate | None = None
    motion: RelativeMotion | None = None
    fused: FusedEstimate | None = None
    target: TargetObservation | None = None
    timing: dict[str, float] = field(default_factory=dict)


@dataclass
class RunResult:
    rig_estimates: list[PoseEstimate] = field(default_factory=list)
    odometry_estimates: list[PoseEstimate] = field(default_factory=list)
    motions: list[RelativeMotion] = field(default_factory=list)
    fused_estimates: list[FusedEstimate] = field(default_factory=list)
    decode_ms: list[float] = field(default_factory=list)
    fusion_ms: list[float] = field(default_factory=list)  # per frame set: rig update + estimate
    report: ReadReport = field(default_factory=ReadReport)
    counts: dict = field(default_factory=dict)


class Pipeline:
    """Feeds decoded images and IMU samples to the stages; external frame sets are grouped by
    exposure time (:class:`FrameSetGrouper`). With a fusion back end, a fused estimate is produced
    at every frame set, the odometry's motions are fused (by the back end's rules) and, while the
    rig has no pose, the fused estimate is the odometry's height reference.

    ``stages_here=False``: the rig tracker and the odometry run elsewhere (worker processes); the
    pipeline then only keeps the rig's state from their results and does the fusion."""

    def __init__(self, rig: Rig, roi_tracking: bool = True, keyframes: bool = True, normal_prior: str = "level",
                 fusion: str | None = None, odometry_vertical: str = "rig", fuse_odometry: bool = True,
                 stages_here: bool = True, policy: FusionPolicy | None = None, target: bool = False,
                 refine_extrinsics: bool = False):
        """``odometry_vertical``: where the odometry's tilt prior and levelling take the vertical from:
        "rig" (the rig's pose, default) or "fused" (the fusion's attitude, IMU-propagated, once it is
        initialised; the height still comes from the rig while it has a pose). ``fuse_odometry=False``
        keeps the odometry's motions out of the fusion (the odometry is then measured on its own
        with an IMU + rig attitude, as ``benchmarks/odometry.py --vertical fused`` does). ``policy``:
        the fusion's rules (default :class:`~uavtrack.fusion.contract.FusionPolicy`). ``target``:
        track the rig's ``[target]`` board in the onboard frames (:mod:`uavtrack.target_stage`;
        its carrier is masked out of the odometry). ``refine_extrinsics``: the tracker refines the
        cameras' extrinsics as it tracks (``RigTracker``)."""
        if odometry_vertical not in ("rig", "fused"):
            raise ValueError("odometry_vertical must be 'rig' or 'fused'")
        if odometry_vertical == "fused" and fusion is None:
            raise ValueError("odometry_vertical='fused' needs a fusion back end")
        self.odometry_vertical = odometry_vertical
        self.fuse_odometry = fuse_odometry
        self.rig = rig
        self._cam_centres = {c.name: np.asarray(c.T_parent_cam, float)[:3, 3] for c in rig.cameras}
        self.fusion: FusionBackend | None = make_fusion(fusion, policy)
        self.tracker = RigTracker(rig, roi_tracking=roi_tracking, refine_extrinsics=refine_extrinsics) if stages_here else None
        self.odometry_stage = (OdometryStage(rig, keyframes, normal_prior, odometry_vertical) if stages_here
                               else None)
        self._rig_state = RigState()  # with the stages elsewhere: taken from their results
        self.ext_names = {c.name for c in rig.cameras}
        self.sets: FrameSetGrouper[np.ndarray | None] = grouper_for(rig.cameras)
        self.initial_pose: tuple[int, np.ndarray] | None = None  # known initial pose for the odometry
        # the cameras' clock against the IMU's, estimated beside the fusion (fusion/timeshift.py);
        # with the rig's stamp_errors = "correct" the rig's poses are re-timed by it once known
        self.timeshift = CameraImuTimeshift()
        # the onboard camera's clock against the IMU's, from the gyro and the odometry's rotations;
        # with the rig's onboard_imu_offset = "correct" (default) the odometry's motions and the
        # fused poses the onboard stages read are re-timed by it once it is shown to exist
        self.onboard_timeshift = GyroTimeshift()
        self.correct_onboard = rig.onboard_imu_offset == "correct"
        self._kf_imu_ns: dict[int, int] = {}  # an odometry keyframe's stamp -> the IMU time it was cloned at
        # odometry steps held for the fusion until the next rig pose (see fuse_odometry_step), with
        # their times on the IMU's clock: (t, out, step, (t0, t1) of the motion, the new keyframe's)
        self._deferred: list[tuple[int, PipelineOutput, OdometryStep, tuple[int, int] | None, int | None]] = []
        self.correct_timeshift = rig.stamp_errors == "correct"
        self.target_stage = TargetStage(rig) if target else None

    @property
    def rig_state(self) -> RigState:
        return self.tracker.state if self.tracker is not None else self._rig_state

    def on_imu(self, t_ns: int, gyro: np.ndarray, accel: np.ndarray) -> None:
        self.timeshift.add_imu(t_ns * 1e-9, gyro, accel)
        self.onboard_timeshift.add_imu(t_ns * 1e-9, gyro)
        if self.fusion is not None:
            self.fusion.add_imu(t_ns, gyro, accel)

    def flush(self) -> PipelineOutput:
        """Track the pending frame set, if any, and fuse the held odometry steps (at the end of a log)."""
        out = self._track(self.sets.flush())
        self.flush_fusion()
        return out

    def flush_fusion(self) -> None:
        """Fuse the odometry steps held for a rig pose (the end of a log)."""
        if self.fusion is not None:
            self._apply_deferred()

    def _track(self, sets: list[FrameSet]) -> PipelineOutput:
        """Track completed frame sets in order; the output is the last one's."""
        assert self.tracker is not None, "stages_here=False: frame sets are tracked by the workers"
        out = PipelineOutput()
        for fs in sets:
            out = PipelineOutput()
            t0 = time.perf_counter()
            out.rig = self.tracker.process(fs.t_ns, fs.items, fs.stamps)
            out.timing["rig_ms"] = (time.perf_counter() - t0) * 1e3
            self._fuse_rig(out)
        return out

    def on_rig_result(self, est: PoseEstimate, state: RigState, rig_ms: float) -> PipelineOutput:
        """A frame set tracked elsewhere (``uavtrack.workers``): the tracker's state after it is
        kept for the odometry's rule, then the estimate goes on as from :meth:`flush`."""
        self._rig_state = state
        out = PipelineOutput(rig=est, timing={"rig_ms": rig_ms})
        self._fuse_rig(out)
        return out

    def _fuse_rig(self, out: PipelineOutput) -> None:
        if out.rig is not None and out.rig.valid:
            # with its errors' correlation time, as the fusion takes it: correlated rig errors (an
            # attitude bias against the IMU's gravity) must not pass for a clock offset
            tau = float(out.rig.diag.get("error_corr_frames", 1.0))
            if not out.rig.diag.get("cameras_carried"):
                # a pose with a slower camera's carried frame is timed by the tracker's motion model,
                # not by its images alone: it says nothing of the cameras' clock
                self.timeshift.add_pose(out.rig.t_ns * 1e-9, out.rig.T_world_body, out.rig.cov * max(tau, 1.0))
            if self.correct_timeshift and self.timeshift.sigma < TIMESHIFT_USE_SIGMA_S:
                # the pose shows the body at IMU time t - td: logged and fused there
                out.rig = replace(out.rig, t_ns=out.rig.t_ns - int(round(self.timeshift.td * 1e9)))
        if self.fusion is None or out.rig is None:
            return
        self._apply_deferred(out.rig.t_ns)  # the held odometry steps older than the pose first
        t1 = time.perf_counter()
        if out.rig.valid:
            out.rig.diag["fusion"] = self.fusion.update_pose(out.rig.t_ns, out.rig.T_world_body, out.rig.cov,
                                                             out.rig.diag.get("error_corr_frames", 1.0),
                                                             self._view_of(out.rig))
        out.fused = self.fusion.predict(out.rig.t_ns)
        out.timing["fusion_ms"] = (time.perf_counter() - t1) * 1e3
        self._apply_deferred()

    def _view_of(self, est: PoseEstimate) -> RigView:
        """The views a rig pose rests on (cameras, mode) and their mean distance to the body [m]."""
        used = tuple(sorted(est.diag.get("cameras_used", ())))
        p = est.T_world_body[:3, 3]
        d = [float(np.linalg.norm(self._cam_centres[c] - p)) for c in used if c in self._cam_centres]
        return RigView(used, est.mode, float(np.mean(d)) if d else float("nan"))

    def on_image(self, camera: str, t_ns: int, img: np.ndarray | None) -> PipelineOutput:
        out = PipelineOutput()
        if camera in self.ext_names:
            return self._track(self.sets.add(camera, t_ns, img))
        if camera == self.rig.onboard.name:
            assert self.odometry_stage is not None, "stages_here=False: onboard frames go to the workers"
            out = self._track(self.sets.before_onboard(t_ns))
            mask, vehicle = None, None
            if self.target_stage is not None:
                vehicle = self._vehicle_at(t_ns)
                mask = self.target_stage.ground_mask(t_ns, vehicle[0] if vehicle else None)
            fused = self.fused_for_onboard if self.fusion is not None else None
            step = self.odometry_stage.step(t_ns, img, self.rig_state, fused, out.rig, self.initial_pose, mask)
            out.odometry, out.motion = step.odometry, step.motion
            if self.target_stage is not None:
                out.target = self.target_stage.step(t_ns, img, *(vehicle or (None, None)))
                out.timing["target_ms"] = out.target.ms
            out.timing["odometry_ms"] = step.ms
            self.fuse_odometry_step(out, step)
        return out

    def _vehicle_at(self, t_ns: int) -> tuple[np.ndarray, np.ndarray] | None:
        """The vehicle's pose and covariance at ``t_ns`` for the target stage: the fusion's, else the
        rig's extrapolated."""
        if self.fusion is not None and self.fusion.initialised:
            f = self.fused_for_onboard(t_ns)
            if f.valid:
                return f.T_world_body, f.cov
        T = self.rig_state.predict(t_ns)
        last = self.rig_state.last
        if T is not None and last is not None:
            return T, last.cov
        return None

    @property
    def onboard_shift_ns(self) -> int:
        """What the onboard camera's stamps are moved by onto the IMU's clock [ns] (IMU time =
        stamp - this): the gyro-estimated offset once shown to exist, with ``correct_onboard``."""
        return int(round(self.onboard_timeshift.correction * 1e9)) if self.correct_onboard else 0

    def fused_for_onboard(self, t_ns: int) -> FusedEstimate:
        """The fused estimate at the onboard frame stamped ``t_ns``, taken at the IMU time the frame
        shows (stamped ``t_ns``): the odometry's vertical and the target's vehicle pose."""
        assert self.fusion is not None
        s = self.onboard_shift_ns
        est = self.fusion.predict(t_ns - s)
        return replace(est, t_ns=t_ns) if s else est

    def onboard_inputs(self, t_ns: int) -> tuple[tuple[np.ndarray, np.ndarray] | None, np.ndarray | None]:
        """With a target, what the onboard frame at ``t_ns`` needs from here when its stages run
        elsewhere (``uavtrack.workers``), taken when the run reaches it as :meth:`on_image` takes
        them: the vehicle's pose and covariance (for :meth:`on_odometry_result`) and the carrier's
        outline in the image (``TargetStage.carrier_hull``, the odometry's mask)."""
        assert self.target_stage is not None
        vehicle = self._vehicle_at(t_ns)
        return vehicle, self.target_stage.carrier_hull(t_ns, vehicle[0] if vehicle else None)

    def on_odometry_result(self, step: OdometryStep, t_ns: int | None = None, target: TargetObservation | None = None,
                           vehicle: tuple[np.ndarray, np.ndarray] | None = None,
                           target_ms: float = 0.0) -> PipelineOutput:
        """An onboard frame's odometry step run elsewhere (``uavtrack.workers``): fused here as
        :meth:`on_image` would. With a target: the board's detection in the frame stamped ``t_ns``
        there (None: not found) goes to the target filter with ``vehicle`` (from
        :meth:`onboard_inputs`)."""
        out = PipelineOutput(odometry=step.odometry, motion=step.motion, timing={"odometry_ms": step.ms})
        if self.target_stage is not None:
            assert t_ns is not None, "a target run needs the onboard frame's stamp"
            out.target = self.target_stage.update(t_ns, target, *(vehicle or (None, None)), target_ms)
            out.timing["target_ms"] = out.target.ms
        self.fuse_odometry_step(out, step)
        return out

    def needs_fused_for_odometry(self, t_ns: int) -> bool:
        """Whether the odometry of the onboard frame at ``t_ns`` reads the fused estimate
        (:func:`uavtrack.odometry_stage.needs_fused`), with the rig state as it is now."""
        return needs_fused(self.odometry_vertical, t_ns, self.rig_state, self.fusion is not None)

    def fuse_odometry_step(self, out: PipelineOutput, step: OdometryStep) -> None:
        """The fusion's side of an odometry step (here or from ``uavtrack.workers``): the motion
        as a relative-pose measurement, and a clone at a new keyframe.

        The fusion takes measurements in time order, and a frame set's pose can reach it after a
        later onboard frame (a camera exposing after that frame, the set's time their mean): so a
        step is held until the next rig pose, then fused before or after it by time (at most
        ``MAX_DEFERRED`` are held, for when the rig has no poses)."""
        m = step.motion
        if m is not None and m.diag.get("vertical_source") != "rig":
            # not a motion levelled on the rig's attitude: that tilt prior carries the rig's own
            # timing (its cameras' offset from the IMU) into the rotation, which the gyro then reads
            # as the onboard camera's (+2.2 ms found and taken off, truth 0, on benchmarks.clocks'
            # unknown-stamp-error aggressive flight: fused 26 -> 60 mm)
            self.onboard_timeshift.add_motion(m.t0_ns * 1e-9, m.t1_ns * 1e-9, m.T_b0_b1[:3, :3], m.cov[:3, :3])
        if self.fusion is None or not self.fuse_odometry:
            return
        s = self.onboard_shift_ns
        times = None if m is None else (self._kf_imu_ns.get(m.t0_ns, m.t0_ns - s), m.t1_ns - s)
        kf = step.new_keyframe
        kf_imu = None
        if kf is not None:
            kf_imu = kf - s
            self._kf_imu_ns[kf] = kf_imu
            while len(self._kf_imu_ns) > 16:
                self._kf_imu_ns.pop(next(iter(self._kf_imu_ns)))
        t = times[1] if times is not None else (kf_imu or 0)
        self._deferred.append((t, out, step, times, kf_imu))
        while len(self._deferred) > MAX_DEFERRED:
            self._apply_odometry(*self._deferred.pop(0))

    def _apply_odometry(self, t: int, out: PipelineOutput, step: OdometryStep, times: tuple[int, int] | None,
                        kf_imu: int | None) -> None:
        assert self.fusion is not None
        t1 = time.perf_counter()
        if out.motion is not None and times is not None:
            out.motion.diag["fusion"] = self.fusion.update_relative(times[0], times[1], out.motion.T_b0_b1,
                                                                    out.motion.cov)
        if kf_imu is not None:
            self.fusion.clone_at(kf_imu)
        out.timing["fusion_odom_ms"] = (time.perf_counter() - t1) * 1e3

    def _apply_deferred(self, up_to_ns: int | None = None) -> None:
        """The held odometry steps up to ``up_to_ns`` (all: None), in order."""
        while self._deferred and (up_to_ns is None or self._deferred[0][0] <= up_to_ns):
            self._apply_odometry(*self._deferred.pop(0))


def run_log(path: str | Path, roi_tracking: bool = True, keyframes: bool = True,
            initial_pose: tuple[int, np.ndarray] | None = None, normal_prior: str = "level",
            fusion: bool | str | None = False, odometry_vertical: str = "rig", fuse_odometry: bool = True,
            observe: Callable[[Pipeline, int | None], None] | None = None,
            policy: FusionPolicy | None = None, target: bool | None = None) -> RunResult:
    """Run rig tracking and odometry (and, with ``fusion`` = "ekf"/"graph" or True for the EKF,
    the fusion back end over IMU, rig and odometry) over a recording and collect every estimate.
    ``odometry_vertical``, ``fuse_odometry``: as for :class:`Pipeline`. ``observe``: called with
    the pipeline before each image (with its stamp) and once at the end (with None), to read its
    state as the log goes. ``target``: run the target stage (the car masked out of the odometry);
    None: when the log's metadata says a car mission was flown (as ``uavtrack replay`` does)."""
    rig = load_rig_from_log(path)
    fusion_name = "ekf" if fusion is True else (fusion or None)
    if target is None:
        target = read_metadata(path).get(tp.META, {}).get("mission") in TARGET_MISSIONS and rig.target is not None
    pipe = Pipeline(rig, roi_tracking, keyframes, normal_prior, fusion=fusion_name,
                    odometry_vertical=odometry_vertical, fuse_odometry=fuse_odometry, policy=policy, target=target)
    pipe.initial_pose = initial_pose
    res = RunResult()
    for m in in_stamp_order(read_messages(path, None if fusion_name else image_topics(rig), res.report), res.counts):
        if is_imu(m):
            s = imu_from_message(m)
            pipe.on_imu(s.t_ns, s.gyro, s.accel)
            continue
        im = image_from_message(m)
        if im is None:
            continue
        if observe is not None:
            observe(pipe, im.t_ns)
        t0 = time.perf_counter()
        img = decode_jpeg(im.jpeg, grey=True) if im.camera == rig.onboard.name else decoded_jpeg(im.jpeg)
        res.decode_ms.append((time.perf_counter() - t0) * 1e3)
        _collect(res, pipe.on_image(im.camera, im.t_ns, img))
    _collect(res, pipe.flush())
    if observe is not None:
        observe(pipe, None)
    assert pipe.tracker is not None and pipe.odometry_stage is not None
    res.counts.update({"rig": dict(pipe.tracker.counts), "odometry": dict(pipe.odometry_stage.odometry.counts)})
    if pipe.fusion is not None:
        res.counts["fusion"] = dict(pipe.fusion.counts)
    if pipe.target_stage is not None:
        res.counts["target"] = pipe.target_stage.summary
    return res


def _collect(res: RunResult, out: PipelineOutput) -> None:
    if out.rig is not None:
        res.rig_estimates.append(out.rig)
    if out.fused is not None:
        res.fused_estimates.append(out.fused)
        if "fusion_ms" in out.timing:
            res.fusion_ms.append(out.timing["fusion_ms"])
    if out.odometry is not None:
        res.odometry_estimates.append(out.odometry)
    if out.motion is not None:
        res.motions.append(out.motion)
