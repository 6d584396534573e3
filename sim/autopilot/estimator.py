"""The mock autopilot's own position estimate: propagated with the vehicle's motion plus a random
walk (an IMU-only estimate drifts), and pulled back by external vision through a fixed-gain
complementary filter with an innovation gate; vision counts as lost after 1 s without a fix."""

from __future__ import annotations

import math

import numpy as np

VISION_GAIN = 0.2  # blend per measurement (~30 Hz: 0.15 s time constant)
VISION_GATE_M = 1.0  # innovation gate once fusing
VISION_TIMEOUT_S = 1.0


class PositionEstimator:
    """``p_est`` (3,) world [m]; ``drift`` the random walk without vision [m/sqrt(s)]."""

    def __init__(self, p0: np.ndarray, drift: float, rng: np.random.Generator):
        self.p_est = np.asarray(p0, float).copy()
        self.drift = drift
        self.rng = rng
        self.vision_t: float | None = None
        self.vision_used = False
        self.vision_count = 0

    def propagate(self, dp_world: np.ndarray, dt: float, still: bool) -> None:
        """The vehicle moved by ``dp_world`` over ``dt``; ``still``: disarmed on the ground (no drift)."""
        self.p_est = self.p_est + dp_world + self.rng.normal(0, self.drift * math.sqrt(dt), 3) * (0.0 if still else 1.0)

    def vision(self, p_world: np.ndarray, now: float) -> str:
        """One external-vision position (world). Returns "started", "fused" or "rejected"."""
        if not np.all(np.isfinite(p_world)):
            return "rejected"
        if self.vision_used and np.linalg.norm(p_world - self.p_est) > VISION_GATE_M:
            return "rejected"
        self.p_est = self.p_est + VISION_GAIN * (p_world - self.p_est) if self.vision_used else p_world.copy()
        self.vision_t = now
        self.vision_count += 1
        if not self.vision_used:
            self.vision_used = True
            return "started"
        return "fused"

    def timed_out(self, now: float) -> bool:
        """True once, when vision has been silent for VISION_TIMEOUT_S (fusion stops)."""
        if self.vision_used and self.vision_t is not None and now - self.vision_t > VISION_TIMEOUT_S:
            self.vision_used = False
            return True
        return False
