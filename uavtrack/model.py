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
