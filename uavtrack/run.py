"""The companion's run loop, one object that ``uavtrack replay`` and ``uavtrack fly`` both drive.

:class:`CompanionRun` takes the pipeline's outputs and the time; inside it are the mission's
decisions (when the mission starts, what it commands), the choice of the estimate the controller
gets (fused, else the rig's), :meth:`Companion.step` (PBVS -> MAVLink bridge) and every run-log
write (estimates, commands, timing, controller events). The drivers keep only what is theirs:
replay reads a log and paces it, fly renders, steps the autopilot and records truth.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

from uavtrack.companion import Companion
from uavtrack.core.servo import PbvsController, ServoCommand
from uavtrack.core.target import TargetState
from uavtrack.core.target_servo import TargetServo, TargetView
from uavtrack.logformat import RunLogWriter
from uavtrack.model import PoseEstimate
from uavtrack.pipeline import PipelineOutput
from uavtrack.target_stage import TARGET_MISSIONS

START_AT_NS = 1_500_000_000  # the mission starts once the autopilot's estimator is ready [ns of log time]
MISSIONS = ("land", "height", *TARGET_MISSIONS)


@dataclass
class Mission:
    """What the run asks of the controller. ``kind`` "land": land on the pad (from the air or from the
    ground); "height": hold a height, ``steps`` of (t [s], z [m, world]) commanded at their times
    (none: hold the height the vehicle has when the mission starts)."""

    kind: str = "land"
    steps: list[tuple[float, float]] = field(default_factory=list)
    start_at_ns: int = START_AT_NS

    def __post_init__(self) -> None:
        if self.kind not in MISSIONS:
            raise ValueError(f"mission must be one of {MISSIONS}, got {self.kind!r}")

    def decide(self, ctl: PbvsController, t_ns: int, est: PoseEstimate, airborne: bool) -> None:
        """Start the mission once its time has come; command the height steps that are due."""
        if ctl.state == "idle" and t_ns >= self.start_at_ns:
            if self.kind in ("land", "follow", "land_car"):
                ctl.start_landing(t_ns, airborne=airborne)
            else:
                ctl.command_height(t_ns, self.steps[0][1] if self.steps else float(est.T_world_body[2, 3]))
        if self.kind == "height":
            t_s = t_ns * 1e-9
            for t_step, z in self.steps:
                if t_s >= t_step and ctl.height_ref != z and t_s - t_step < 0.05:
                    ctl.command_height(t_ns, z)


class CompanionRun:
    """Pipeline outputs and time in; mission, control, MAVLink (through ``companion``) and the run
    log inside. One :meth:`step` per :class:`PipelineOutput`; a frame set (an output with a rig
    estimate) is one control step."""

    def __init__(self, companion: Companion, run_log: RunLogWriter, mission: Mission):
        self.comp = companion
        self.ctl = companion.ctl
        self.log = run_log
        self.mission = mission
        self.frame_sets = 0
        self.multi_view = 0  # frame sets whose rig pose came from two or more cameras (6-DoF)
        self.carried = 0  # frame sets whose rig pose used a slower camera's last frame (tracking.RigTracker)
        self.extrinsics: dict | None = None  # the tracker's last extrinsic update (refine_extrinsics)
        self.link_alive = True
        self.events: list[tuple[int, str, str]] = []  # (t_ns, kind, text) written by this run
        self._ctl_events = 0
        # the target filter's prediction (a target-relative mission): the controller gets it at each step
        self.target_predict: Callable[[int], TargetState] | None = None
        self._view: TargetView | None = None

    def step(self, out: PipelineOutput, now_s: float, airborne: bool = True,
             timing: dict[str, float] | None = None) -> ServoCommand | None:
        """Log ``out``'s estimates; at a frame set, run the mission and the controller on the
        fused estimate (else the rig's), send through the bridge (``now_s`` on its clock), log the
        command and the stage timing (``out.timing`` plus ``timing``, e.g. decode times) and the
        controller's new events. Returns the command, or None when there was no frame set (or
        the link is down)."""
        if out.odometry is not None:
            self.log.estimate(out.odometry)
        if out.target is not None:
            self.log.target(out.target)
            tg = out.target
            if tg.detected and tg.gate != "rejected" and tg.T_cam_pad is not None:
                self._view = TargetView(tg.t_ns, tg.xy, tg.X_pad, tg.T_cam_pad)
                if tg.T_world_pad is not None and self.link_alive:  # at the camera rate, as PX4 takes it
                    self.comp.bridge.send_landing_target(tg.t_ns, tg.T_world_pad)
        if out.rig is None:
            return None
        self.frame_sets += 1
        if out.rig.valid and out.rig.mode == "6dof" and len(out.rig.diag.get("cameras_used", ())) >= 2:
            self.multi_view += 1
        if out.rig.valid and out.rig.diag.get("cameras_carried"):
            self.carried += 1
        if "extrinsics" in out.rig.diag:
            self.extrinsics = out.rig.diag["extrinsics"]
        t = out.rig.t_ns
        self.log.estimate(out.rig)
        if out.fused is not None:
            self.log.estimate(out.fused)
        est = out.fused if out.fused is not None else out.rig
        t0 = time.perf_counter()
        if self.target_predict is not None and isinstance(self.ctl, TargetServo):
            self.ctl.observe(self.target_predict(t), self._view)
        self.mission.decide(self.ctl, t, est, airborne)
        cmd = None
        if self.link_alive:
            cmd = self.comp.step(now_s, est)
            self.log.command(cmd)
        stages = dict(out.timing)
        stages["control_ms"] = (time.perf_counter() - t0) * 1e3
        stages.update(timing or {})
        self.log.timing(t, stages)
        self._log_controller_events()
        return cmd

    def kill_link(self, t_ns: int) -> None:
        """From now on nothing goes to the bridge (a companion crash, for link-loss tests)."""
        if self.link_alive:
            self.link_alive = False
            self.event(t_ns, "link", "bridge killed")

    def event(self, t_ns: int, kind: str, text: str) -> None:
        self.events.append((t_ns, kind, text))
        self.log.event(t_ns, kind, text)

    def _log_controller_events(self) -> None:
        for t_ev, text in self.ctl.events[self._ctl_events:]:
            self.event(t_ev, "controller", text)
        self._ctl_events = len(self.ctl.events)
