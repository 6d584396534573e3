"""The mock autopilot's own position estimate: propagated with the vehicle's motion plus a random
walk (an IMU-only estimate drifts), and pulled back by external vision through a fixed-gain
complementary filter. Every fix, the first one too, passes an innovation gate in the manner of
PX4's EKF2 (``EKF2_EVP_GATE`` sigmas of the innovation's standard deviation, the vision noise at
least ``EKF2_EVP_NOISE``); the estimate's own variance starts at INIT_POS_SIGMA_M (no position is
known before vision) and grows with the drift. Vision counts as lost after 1 s without a fix."""

from __future__ import annotations

import math

import numpy as np

VISION_GAIN = 0.2  # blend per measurement (~30 Hz: 0.15 s time constant)
VISION_GATE_SIGMA = 5.0  # PX4 EKF2_EVP_GATE
VISION_MIN_SIGMA_M = 0.1  # PX4 EKF2_EVP_NOISE: the least noise assumed of a vision position
INIT_POS_SIGMA_M = 2.0  # the position's standard deviation before the first fix
VISION_TIMEOUT_S = 1.0


class PositionEstimator:
    """``p_est`` (3,) world [m]; ``drift`` the random walk without vision [m/sqrt(s)]; ``var`` the
    position variance per axis [m^2]."""

    def __init__(self, p0: np.ndarray, drift: float, rng: np.random.Generator):
        self.p_est = np.asarray(p0, float).copy()
        self.drift = drift
        self.rng = rng
        self.var = INIT_POS_SIGMA_M**2
        self.vision_t: float | None = None
        self.vision_used = False
        self.vision_count = 0

    def propagate(self, dp_world: np.ndarray, dt: float, still: bool) -> None:
        """The vehicle moved by ``dp_world`` over ``dt``; ``still``: disarmed on the ground (no drift)."""
        walk = self.rng.normal(0, self.drift * math.sqrt(dt), 3)  # drawn either way: one random stream
        self.p_est = self.p_est + dp_world + (0.0 if still else 1.0) * walk
        if not still:
            self.var += self.drift**2 * dt

    def vision(self, p_world: np.ndarray, now: float, sigma: float = VISION_MIN_SIGMA_M) -> str:
        """One external-vision position (world), its noise ``sigma`` [m] as reported (at least
        VISION_MIN_SIGMA_M is used). Returns "started", "fused" or "rejected"."""
        if not np.all(np.isfinite(p_world)):
            return "rejected"
        s2 = max(sigma if math.isfinite(sigma) else 0.0, VISION_MIN_SIGMA_M) ** 2
        if np.linalg.norm(p_world - self.p_est) > VISION_GATE_SIGMA * math.sqrt(self.var + s2):
            return "rejected"
        k = VISION_GAIN if self.vision_used else 1.0
        self.p_est = self.p_est + k * (p_world - self.p_est)
        self.var = (1 - k) ** 2 * self.var + k**2 * s2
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
