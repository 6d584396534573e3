"""Typed records shared by the pipeline stages (all times integer nanoseconds, frames in names)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass
class PoseEstimate:
    """A pose estimate of the body in the world.

    ``cov`` is 6x6 over [dtheta, dp] in the world frame (left perturbation, docs/frames.md);
    ``mode`` says how it was obtained (``6dof``, ``pnp``, ``yaw``, ``lost``, ``rejected``, ...).
    """

    t_ns: int
    source: str
    valid: bool
    T_world_body: NDArray[np.float64] = field(default_factory=lambda: np.eye(4))
    cov: NDArray[np.float64] = field(default_factory=lambda: np.eye(6))
    mode: str = "lost"
    diag: dict = field(default_factory=dict)


@dataclass
class FusedEstimate(PoseEstimate):
    """A fusion back end's estimate (``uavtrack.fusion.contract.FusionBackend.predict``): the pose
    with its 6x6 covariance as :class:`PoseEstimate`, plus the velocity (3,) [m/s, world] with its
    3x3 covariance, the IMU biases (3,) each (accelerometer [m/s^2], gyro [rad/s], body), and
    which inputs corrected the state recently (``sources``: "imu", "rig", "odometry"), and how
    many times the state has been restarted on the rig (``resets``: re-anchorings, solver resets;
    ODOMETRY's ``reset_counter``)."""

    resets: int = 0
    velocity: NDArray[np.float64] | None = None
    velocity_cov: NDArray[np.float64] | None = None
    accel_bias: NDArray[np.float64] | None = None
    gyro_bias: NDArray[np.float64] | None = None
    sources: tuple[str, ...] = ()

    @property
    def external(self) -> bool:
        """Whether an external (rig) measurement is among the recent inputs."""
        return "rig" in self.sources
