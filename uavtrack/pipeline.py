"""The pipeline over a recorded log: rig tracking, homography odometry and (optionally) the EKF, in time order.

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

import numpy as np

from uavtrack.adapters.mcaplog import ReadReport, read_messages
from uavtrack.adapters.opencv import decode_jpeg
from uavtrack.adapters.recording import image_from_message, load_rig_from_log
from uavtrack.fusion import PoseEkf
from uavtrack.model import PoseEstimate
from uavtrack.odometry import HomographyOdometry, RelativeMotion
from uavtrack.rig import Rig
from uavtrack.tracking import RigTracker


@dataclass
class PipelineOutput:
    rig: PoseEstimate | None = None
    odometry: PoseEstimate | None = None
    motion: RelativeMotion | None = None


@dataclass
class RunResult:
    rig_estimates: list[PoseEstimate] = field(default_factory=list)
    odometry_estimates: list[PoseEstimate] = field(default_factory=list)
    motions: list[RelativeMotion] = field(default_factory=list)
    fused_estimates: list[PoseEstimate] = field(default_factory=list)
    decode_ms: list[float] = field(default_factory=list)
    report: ReadReport = field(default_factory=ReadReport)
    counts: dict = field(default_factory=dict)


class Pipeline:
    """Feeds decoded images to the stages; external frame sets are grouped by exposure time."""

    def __init__(self, rig: Rig, roi_tracking: bool = True, keyframes: bool = True, normal_prior: str = "reference"):
        self.rig = rig
        self.tracker = RigTracker(rig, roi_tracking=roi_tracking)
        self.odometry = HomographyOdometry(rig, keyframes=keyframes, normal_prior=normal_prior)
        self.ext_names = {c.name for c in rig.cameras}
        self._pending_t: int | None = None
        self._pending: dict = {}
        self.initial_pose: tuple[int, np.ndarray] | None = None  # known initial pose for the odometry

    def flush(self) -> PipelineOutput:
        out = PipelineOutput()
        if self._pending_t is not None:
            out.rig = self.tracker.process(self._pending_t, self._pending)
            self._pending_t, self._pending = None, {}
        return out

    def on_image(self, camera: str, t_ns: int, img: np.ndarray | None) -> PipelineOutput:
        out = PipelineOutput()
        if camera in self.ext_names:
            if self._pending_t is not None and t_ns != self._pending_t:
                out = self.flush()
            self._pending_t = t_ns
            self._pending[camera] = img
            if len(self._pending) == len(self.ext_names):
                out = self.flush()
            return out
        if camera == self.rig.onboard.name:
            if self._pending_t is not None and self._pending_t <= t_ns:
                out = self.flush()
            if not self.odometry.initialised:
                if self.initial_pose is not None:
                    self.odometry.reset(*self.initial_pose)
                elif out.rig is not None and out.rig.valid:
                    self.odometry.reset(out.rig.t_ns, out.rig.T_world_body)
                elif self.tracker.last is not None:
                    self.odometry.reset(self.tracker.last.t_ns, self.tracker.last.T_world_body)
            out.odometry, out.motion = self.odometry.process(t_ns, img, self.tracker.predict(t_ns), "rig")
        return out


def run_log(path: str | Path, roi_tracking: bool = True, keyframes: bool = True,
            initial_pose: tuple[int, np.ndarray] | None = None, normal_prior: str = "reference",
            fusion: bool = False) -> RunResult:
    """Run rig tracking and odometry (and, with ``fusion``, the EKF over IMU + rig) over a
    recording and collect every estimate."""
    rig = load_rig_from_log(path)
    pipe = Pipeline(rig, roi_tracking, keyframes, normal_prior)
    pipe.initial_pose = initial_pose
    ekf = PoseEkf() if fusion else None
    res = RunResult()
    topics = None if fusion else {f"/cam/{c.name}/image" for c in (*rig.cameras, rig.onboard)}
    for m in read_messages(path, topics, res.report):
        if m.topic == "/imu":
            if ekf is not None:
                j = json.loads(m.data)
                w, a = j["angular_velocity"], j["linear_acceleration"]
                ekf.add_imu(m.log_time_ns, [w["x"], w["y"], w["z"]], [a["x"], a["y"], a["z"]])
            continue
        im = image_from_message(m)
        if im is None:
            continue
        t0 = time.perf_counter()
        img = decode_jpeg(im.jpeg, grey=(im.camera == rig.onboard.name))
        res.decode_ms.append((time.perf_counter() - t0) * 1e3)
        _collect(res, pipe.on_image(im.camera, im.t_ns, img), ekf)
    _collect(res, pipe.flush(), ekf)
    res.counts = {"rig": dict(pipe.tracker.counts), "odometry": dict(pipe.odometry.counts)}
    if ekf is not None:
        res.counts["fusion"] = dict(ekf.counts)
    return res


def _collect(res: RunResult, out: PipelineOutput, ekf: PoseEkf | None = None) -> None:
    if out.rig is not None:
        res.rig_estimates.append(out.rig)
        if ekf is not None:
            if out.rig.valid:
                ekf.update_pose(out.rig.t_ns, out.rig.T_world_body, out.rig.cov)
            res.fused_estimates.append(ekf.estimate(out.rig.t_ns))
    if out.odometry is not None:
        res.odometry_estimates.append(out.odometry)
    if out.motion is not None:
        res.motions.append(out.motion)
