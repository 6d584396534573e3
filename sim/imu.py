"""IMU from the truth: gyro and accelerometer in the body frame (FLU), with white noise and
random-walk biases, as an autopilot's IMU reports them (specific force: +g up at rest)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from sim.scenarios import Noise
from sim.trajectory import GRAVITY, TruthSample


class ImuModel:
    """Stateful: biases walk from one block of samples to the next. ``rng`` is owned by the caller."""

    def __init__(self, noise: Noise, rng: np.random.Generator):
        self.noise = noise
        self.rng = rng
        self.gyro_bias = rng.normal(0, noise.gyro_bias_sigma, 3)
        self.accel_bias = rng.normal(0, noise.accel_bias_sigma, 3)

    def measure(self, truth: TruthSample, dt: float) -> tuple[NDArray, NDArray]:
        """Gyro [rad/s] and accel [m/s^2], each (N, 3), for consecutive samples ``dt`` apart."""
        n = len(truth.t)
        nz = self.noise
        f_world = truth.a_world + np.array([0.0, 0.0, GRAVITY])
        f_body = np.einsum("nji,nj->ni", truth.R_world_body, f_world)  # R^T f
        gw = np.cumsum(self.rng.normal(0, nz.gyro_bias_walk * np.sqrt(dt), (n, 3)), axis=0) + self.gyro_bias
        aw = np.cumsum(self.rng.normal(0, nz.accel_bias_walk * np.sqrt(dt), (n, 3)), axis=0) + self.accel_bias
        self.gyro_bias, self.accel_bias = gw[-1].copy(), aw[-1].copy()
        gyro = truth.w_body + gw + self.rng.normal(0, nz.gyro_sigma, (n, 3))
        accel = f_body + aw + self.rng.normal(0, nz.accel_sigma, (n, 3))
        return gyro, accel
