"""The odometry stage: the homography odometry with its references, one step per onboard frame.

The scale and the vertical come from the rig's pose extrapolated to the frame
(:meth:`uavtrack.tracking.RigState.predict`) or, while the rig is lost, from the fused estimate.
The stage reads the rig's state and the fusion only through its arguments, so it runs the same
in the pipeline and in the odometry worker process (``uavtrack.workers``) given the same inputs in
the same order.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from uavtrack.model import PoseEstimate
from uavtrack.odometry import FUSED_TILT_PRIOR_SIGMA, TILT_PRIOR_SIGMA, HomographyOdometry, RelativeMotion
from uavtrack.rig import Rig
from uavtrack.tracking import RigState

VERTICALS = ("rig", "fused")


def reads_fused(vertical: str, ref: np.ndarray | None) -> bool:
    """The one rule: the odometry reads the fused estimate with the fused vertical, or without a
    rig prediction ``ref``."""
    return vertical == "fused" or ref is None


def needs_fused(vertical: str, t_ns: int, rig: RigState, has_fusion: bool) -> bool:
    """Whether the odometry step at ``t_ns`` calls its ``fused`` argument (once), with the rig's
    state as it is then: the rule the main process and the odometry worker must share (a mismatch
    would leave the worker waiting)."""
    return has_fusion and reads_fused(vertical, rig.predict(t_ns))


@dataclass
class OdometryStep:
    odometry: PoseEstimate | None
    motion: RelativeMotion | None
    kf_before: int | None  # the odometry's keyframe stamp before and after the step [ns]
    kf_now: int | None
    ms: float

    @property
    def new_keyframe(self) -> int | None:
        """The stamp of a keyframe this step started (the fusion clones its pose), else None."""
        return self.kf_now if self.kf_now is not None and self.kf_now != self.kf_before else None


class OdometryStage:
    """One :class:`HomographyOdometry` and the rule for its references (module docstring).
    ``vertical``: where the tilt prior and levelling take the vertical from, "rig" or "fused"."""

    def __init__(self, rig: Rig, keyframes: bool = True, normal_prior: str = "level", vertical: str = "rig",
                 grid: np.ndarray | None = None):
        if vertical not in VERTICALS:
            raise ValueError(f"vertical must be one of {VERTICALS}")
        self.odometry = HomographyOdometry(rig, keyframes=keyframes, normal_prior=normal_prior, grid=grid)
        self.vertical = vertical

    def step(self, t_ns: int, img: np.ndarray | None, rig: RigState,
             fused: Callable[[int], PoseEstimate] | None, rig_now: PoseEstimate | None = None,
             initial_pose: tuple[int, np.ndarray] | None = None, mask: np.ndarray | None = None) -> OdometryStep:
        """One onboard frame (grey image, None if it did not decode). ``rig``: the rig tracker's
        state; ``fused(t)``: the fusion's estimate at t (None without a fusion); ``rig_now``: the
        rig pose tracked just before this frame, if any; ``initial_pose``: a known (t_ns,
        T_world_body) to start from."""
        odo = self.odometry
        last = rig.last
        if not odo.initialised:
            if initial_pose is not None:
                odo.reset(*initial_pose)
            elif rig_now is not None and rig_now.valid:
                odo.reset(rig_now.t_ns, rig_now.T_world_body)
            elif last is not None:
                odo.reset(last.t_ns, last.T_world_body)
        t0 = time.perf_counter()
        ref, src = rig.predict(t_ns), "rig"
        sig_z = float(np.sqrt(max(last.cov[5, 5], 0.0))) if ref is not None and last is not None else 0.0
        f = None
        if fused is not None and reads_fused(self.vertical, ref):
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
        est, motion = odo.process(t_ns, img, ref, src, vertical_ok, sig_z, tilt_sigma, mask)
        if motion is not None:
            # where the motion's tilt prior came from: the rig's attitude ("rig", which carries the
            # rig's own timing), the fusion's, or none (the homography alone)
            motion.diag["vertical_source"] = ("fused" if self.vertical == "fused" and f is not None and f.valid
                                              else (src if vertical_ok else "none"))
        return OdometryStep(est, motion, kf_before, odo.kf.t_ns if odo.kf is not None else None,
                            (time.perf_counter() - t0) * 1e3)
