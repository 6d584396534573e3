"""The pipeline over a recorded log: rig tracking, homography odometry and (optionally) fusion, in time order.

``run_log(path)`` is the API function (tests and benchmarks call it); the replay daemon will wrap
it. Images are decoded here (timed apart from the stages). The odometry's scale comes from the
rig estimate extrapolated to the onboard exposure time with the tracker's velocity
(``RigTracker.predict``); while the rig has no pose, from the odometry's own height (reported per step as ``height_source``).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from uavtrack.adapters.mcaplog import ReadReport, read_messages
from uavtrack.adapters.opencv import decode_jpeg
from uavtrack.adapters.recording import image_from_message, load_rig_from_log
from uavtrack.errors import UavtrackError
from uavtrack.model import PoseEstimate
from uavtrack.odometry import FUSED_TILT_PRIOR_SIGMA, TILT_PRIOR_SIGMA, HomographyOdometry, RelativeMotion
from uavtrack.rig import Rig
from uavtrack.tracking import RigTracker, predict_pose

if TYPE_CHECKING:
    from uavtrack.fusion import PoseEkf


@dataclass
class PipelineOutput:
    rig: PoseEstimate | None = None
    odometry: PoseEstimate | None = None
    motion: RelativeMotion | None = None
    fused: PoseEstimate | None = None
    timing: dict[str, float] = field(default_factory=dict)


@dataclass
class RunResult:
    rig_estimates: list[PoseEstimate] = field(default_factory=list)
    odometry_estimates: list[PoseEstimate] = field(default_factory=list)
    motions: list[RelativeMotion] = field(default_factory=list)
    fused_estimates: list[PoseEstimate] = field(default_factory=list)
    decode_ms: list[float] = field(default_factory=list)
    fusion_ms: list[float] = field(default_factory=list)  # per frame set: rig update + estimate
    report: ReadReport = field(default_factory=ReadReport)
    counts: dict = field(default_factory=dict)


def make_fusion(name: str | None) -> "PoseEkf | None":
    """``ekf`` (filterpy), ``graph`` (gtsam) or None (imported here: the odometry worker, which
    imports this module, needs neither)."""
    if name is None or name == "none":
        return None
    if name == "ekf":
        from uavtrack.fusion import PoseEkf

        return PoseEkf()
    if name == "graph":
        from uavtrack.adapters.gtsam_backend import PoseGraph

        return PoseGraph()  # type: ignore[return-value]
    raise UavtrackError(f"unknown fusion back end {name!r} (ekf, graph)")


class FrameSetGrouper:
    """External images grouped into frame sets by exposure stamp, in log order. A set is complete
    when every camera is in, when a newer stamp arrives, or when an onboard image stamped at or
    after it arrives (the odometry then sees that set's rig pose). One rule for :class:`Pipeline`
    and for the replay's reader, which hands the sets to a worker process
    (``uavtrack.workers``) and must cut them where the pipeline would."""

    def __init__(self, names: set[str]):
        self.names = set(names)
        self.t_ns: int | None = None
        self.items: dict = {}

    def add(self, camera: str, t_ns: int, item) -> list[tuple[int, dict]]:
        """One external image; returns the sets it completes (in order)."""
        done = self.flush() if self.t_ns is not None and t_ns != self.t_ns else []
        self.t_ns = t_ns
        self.items[camera] = item
        if len(self.items) == len(self.names):
            done += self.flush()
        return done

    def before_onboard(self, t_ns: int) -> list[tuple[int, dict]]:
        """An onboard image at ``t_ns`` arrives: the pending set if it is not later."""
        return self.flush() if self.t_ns is not None and self.t_ns <= t_ns else []

    def flush(self) -> list[tuple[int, dict]]:
        """The pending set, if any."""
        if self.t_ns is None:
            return []
        done = [(self.t_ns, self.items)]
        self.t_ns, self.items = None, {}
        return done


class Pipeline:
    """Feeds decoded images and IMU samples to the stages; external frame sets are grouped by
    exposure time. With a fusion back end, a fused estimate is produced at every frame set, the
    odometry's motions are fused (by the back end's rules) and, while the rig has no pose, the
    fused estimate is the odometry's height reference."""

    def __init__(self, rig: Rig, roi_tracking: bool = True, keyframes: bool = True, normal_prior: str = "level",
                 fusion: str | None = None, odometry_vertical: str = "rig", fuse_odometry: bool = True):
        """``odometry_vertical``: where the odometry's tilt prior and levelling take the vertical from:
        "rig" (the rig's pose, default) or "fused" (the fusion's attitude, IMU-propagated, once it is
        initialised; the height still comes from the rig while it has a pose). ``fuse_odometry=False``
        keeps the odometry's motions out of the fusion (the odometry is then measured on its own
        with an IMU + rig attitude, as ``benchmarks/odometry.py --vertical fused`` does)."""
        if odometry_vertical not in ("rig", "fused"):
            raise ValueError("odometry_vertical must be 'rig' or 'fused'")
        if odometry_vertical == "fused" and fusion is None:
            raise ValueError("odometry_vertical='fused' needs a fusion back end")
        self.odometry_vertical = odometry_vertical
        self.fuse_odometry = fuse_odometry
        self.rig = rig
        self.tracker = RigTracker(rig, roi_tracking=roi_tracking)
        self.odometry_stage = OdometryStage(rig, keyframes, normal_prior, odometry_vertical)
        self.odometry = self.odometry_stage.odometry
        self.fusion = make_fusion(fusion)
        self.ext_names = {c.name for c in rig.cameras}
        self.sets = FrameSetGrouper(self.ext_names)
        self.initial_pose: tuple[int, np.ndarray] | None = None  # known initial pose for the odometry

    def on_imu(self, t_ns: int, gyro: np.ndarray, accel: np.ndarray) -> None:
        if self.fusion is not None:
            self.fusion.add_imu(t_ns, gyro, accel)

    def flush(self) -> PipelineOutput:
        """Track the pending frame set, if any (at the end of a log)."""
        return self._track(self.sets.flush())

    def _track(self, sets: list[tuple[int, dict]]) -> PipelineOutput:
        """Track completed frame sets in order; the output is the last one's."""
        out = PipelineOutput()
        for t, images in sets:
            out = PipelineOutput()
            t0 = time.perf_counter()
            out.rig = self.tracker.process(t, images)
            out.timing["rig_ms"] = (time.perf_counter() - t0) * 1e3
            self._fuse_rig(out)
        return out

    def on_rig_result(self, est: PoseEstimate, last: PoseEstimate | None, velocity: np.ndarray,
                      rig_ms: float) -> PipelineOutput:
        """A frame set tracked elsewhere (``uavtrack.workers``): the tracker's state is taken over
        for prediction, then the estimate goes on as from :meth:`flush`."""
        self.tracker.last, self.tracker.velocity = last, velocity
        out = PipelineOutput(rig=est, timing={"rig_ms": rig_ms})
        self._fuse_rig(out)
        return out

    def _fuse_rig(self, out: PipelineOutput) -> None:
        if self.fusion is None or out.rig is None:
            return
        t1 = time.perf_counter()
        if out.rig.valid:
            out.rig.diag["fusion"] = self.fusion.update_pose(out.rig.t_ns, out.rig.T_world_body, out.rig.cov)
        out.fused = self.fusion.estimate(out.rig.t_ns)
        out.timing["fusion_ms"] = (time.perf_counter() - t1) * 1e3

    def on_image(self, camera: str, t_ns: int, img: np.ndarray | None) -> PipelineOutput:
        out = PipelineOutput()
        if camera in self.ext_names:
            return self._track(self.sets.add(camera, t_ns, img))
        if camera == self.rig.onboard.name:
            out = self._track(self.sets.before_onboard(t_ns))
            fused = self.fusion.estimate if self.fusion is not None else None
            step = self.odometry_stage.step(t_ns, img, self.tracker.last, self.tracker.velocity, fused,
                                            out.rig, self.initial_pose)
            out.odometry, out.motion = step.odometry, step.motion
            out.timing["odometry_ms"] = step.ms
            self.fuse_odometry_step(out, step)
        return out

    def on_odometry_result(self, step: "OdometryStep") -> PipelineOutput:
        """An onboard frame's odometry step run elsewhere (``uavtrack.workers``): fused here as
        :meth:`on_image` would."""
        out = PipelineOutput(odometry=step.odometry, motion=step.motion, timing={"odometry_ms": step.ms})
        self.fuse_odometry_step(out, step)
        return out

    def needs_fused_for_odometry(self, t_ns: int) -> bool:
        """Whether the odometry of the onboard frame at ``t_ns`` reads the fused estimate (see
        :meth:`OdometryStage.needs_fused`), with the rig state as it is now."""
        return self.odometry_stage.needs_fused(t_ns, self.tracker.last, self.tracker.velocity,
                                               self.fusion is not None)

    def fuse_odometry_step(self, out: PipelineOutput, step: "OdometryStep") -> None:
        """The fusion's side of an odometry step (here or from ``uavtrack.workers``): the motion
        as a relative-pose factor, and a clone at a new keyframe."""
        if self.fusion is None or not self.fuse_odometry:
            return
        t1 = time.perf_counter()
        if out.motion is not None:
            out.motion.diag["fusion"] = self.fusion.update_relative(
                out.motion.t0_ns, out.motion.t1_ns, out.motion.T_b0_b1, out.motion.cov)
        if step.kf_now is not None and step.kf_now != step.kf_before:
            self.fusion.clone_at(step.kf_now)
        out.timing["fusion_odom_ms"] = (time.perf_counter() - t1) * 1e3


@dataclass
class OdometryStep:
    odometry: PoseEstimate | None
    motion: RelativeMotion | None
    kf_before: int | None  # the odometry's keyframe stamp before and after the step [ns]
    kf_now: int | None
    ms: float


class OdometryStage:
    """The homography odometry with its references, as one step per onboard frame: the scale and
    the vertical from the rig's pose extrapolated to the frame (``tracking.predict_pose``), or,
    while the rig is lost, from the fused estimate. It reads the rig's state and the fusion only
    through its arguments, so it can run in another process (``uavtrack.workers``) given the
    same inputs in the same order."""

    def __init__(self, rig: Rig, keyframes: bool = True, normal_prior: str = "level", vertical: str = "rig",
                 grid: np.ndarray | None = None):
        self.odometry = HomographyOdometry(rig, keyframes=keyframes, normal_prior=normal_prior, grid=grid)
        self.vertical = vertical

    def needs_fused(self, t_ns: int, last: PoseEstimate | None, velocity: np.ndarray, has_fusion: bool) -> bool:
        """Whether :meth:`step` at ``t_ns`` calls ``fused`` (once): when there is a fusion and the
        rig's prediction is missing, or the vertical is the fusion's."""
        return has_fusion and self._reads_fused(predict_pose(last, velocity, t_ns))

    def _reads_fused(self, ref: np.ndarray | None) -> bool:
        """The one rule: the fused estimate is read with the fused vertical, or without a rig prediction."""
        return self.vertical == "fused" or ref is None

    def step(self, t_ns: int, img: np.ndarray | None, last: PoseEstimate | None, velocity: np.ndarray,
             fused: Callable[[int], PoseEstimate] | None, rig_now: PoseEstimate | None = None,
             initial_pose: tuple[int, np.ndarray] | None = None) -> OdometryStep:
        """One onboard frame (grey image, None if it did not decode). ``last``, ``velocity``: the rig
        tracker's state; ``fused(t)``: the fusion's estimate at t (None without a fusion);
        ``rig_now``: the rig pose tracked just before this frame, if any; ``initial_pose``: a known
        (t_ns, T_world_body) to start from."""
        odo = self.odometry
        if not odo.initialised:
            if initial_pose is not None:
                odo.reset(*initial_pose)
            elif rig_now is not None and rig_now.valid:
                odo.reset(rig_now.t_ns, rig_now.T_world_body)
            elif last is not None:
                odo.reset(last.t_ns, last.T_world_body)
        t0 = time.perf_counter()
        ref, src = predict_pose(last, velocity, t_ns), "rig"
        sig_z = float(np.sqrt(max(last.cov[5, 5], 0.0))) if ref is not None and last is not None else 0.0
        f = None
        if fused is not None and self._reads_fused(ref):
            f = fused(t_ns)  # once: needs_fused() says when
        if ref is None and f is not None:
            ref, src = (f.T_world_body, "fused") if f.valid else (None, "rig")
            sig_z = float(np.sqrt(max(f.cov[5, 5], 0.0))) if f.valid else 0.0
        kf_before = odo.kf.t_ns if odo.kf is not None else None
        # the vertical of a one-camera (PnP / yaw-fit) rig pose is poor: height only, then
        vertical_ok = src != "rig" or (last is not None and last.valid and last.mode == "6dof")
        tilt_sigma = TILT_PRIOR_SIGMA
        if self.vertical == "fused" and ref is not None and f is not None and f.valid:
            if src == "rig":  # the rig's height (src stays "rig"), the fusion's attitude
                ref = ref.copy()
                ref[:3, :3] = f.T_world_body[:3, :3]
            vertical_ok, tilt_sigma = True, FUSED_TILT_PRIOR_SIGMA
        est, motion = odo.process(t_ns, img, ref, src, vertical_ok, sig_z, tilt_sigma)
        return OdometryStep(est, motion, kf_before, odo.kf.t_ns if odo.kf is not None else None,
                            (time.perf_counter() - t0) * 1e3)


def imu_from_message(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    """(gyro, accel) from a ``/imu`` JSON message (body FLU, rad/s and m/s^2)."""
    j = json.loads(data)
    w, a = j["angular_velocity"], j["linear_acceleration"]
    return np.array([w["x"], w["y"], w["z"]], float), np.array([a["x"], a["y"], a["z"]], float)


def run_log(path: str | Path, roi_tracking: bool = True, keyframes: bool = True,
            initial_pose: tuple[int, np.ndarray] | None = None, normal_prior: str = "level",
            fusion: bool | str | None = False, odometry_vertical: str = "rig", fuse_odometry: bool = True) -> RunResult:
    """Run rig tracking and odometry (and, with ``fusion`` = "ekf"/"graph" or True for the EKF,
    the fusion back end over IMU, rig and odometry) over a recording and collect every estimate.
    ``odometry_vertical``, ``fuse_odometry``: as for :class:`Pipeline`."""
    rig = load_rig_from_log(path)
    fusion_name = "ekf" if fusion is True else (fusion or None)
    pipe = Pipeline(rig, roi_tracking, keyframes, normal_prior, fusion=fusion_name,
                    odometry_vertical=odometry_vertical, fuse_odometry=fuse_odometry)
    pipe.initial_pose = initial_pose
    res = RunResult()
    topics = None if fusion_name else {f"/cam/{c.name}/image" for c in (*rig.cameras, rig.onboard)}
    for m in read_messages(path, topics, res.report):
        if m.topic == "/imu":
            pipe.on_imu(m.log_time_ns, *imu_from_message(m.data))
            continue
        im = image_from_message(m)
        if im is None:
            continue
        t0 = time.perf_counter()
        img = decode_jpeg(im.jpeg, grey=(im.camera == rig.onboard.name))
        res.decode_ms.append((time.perf_counter() - t0) * 1e3)
        _collect(res, pipe.on_image(im.camera, im.t_ns, img))
    _collect(res, pipe.flush())
    res.counts = {"rig": dict(pipe.tracker.counts), "odometry": dict(pipe.odometry.counts)}
    if pipe.fusion is not None:
        res.counts["fusion"] = dict(pipe.fusion.counts)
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
