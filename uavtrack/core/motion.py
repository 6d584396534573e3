"""A rigid body's motion from its recent poses: local polynomial fits in time.

Positions are fitted with a quadratic in time by least squares over the last few poses (a
constant-acceleration model, Bar-Shalom et al., *Estimation with Applications to Tracking and
Navigation*, 2001, sec. 6.3.3, as a sliding-window fit instead of a filter); rotations likewise in
the rotation vector relative to the newest pose, phi_k = log(R_k R_last^T) (world frame, left
perturbation), which is accurate while the window's rotation stays small. The fit's derivatives at
a time give the velocity, acceleration and angular velocity with which observations made at
slightly different times are moved to one common time.

Pure math: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from uavtrack.frames import so3_exp, so3_log

Array = NDArray[np.float64]


@dataclass(frozen=True)
class MotionState:
    """The fitted motion at one time: position p (3,) [m, world], velocity v (3,) [m/s], acceleration
    a (3,) [m/s^2], orientation R_world_body (3, 3) and angular velocity w (3,) [rad/s, world]."""

    p: Array
    v: Array
    a: Array
    R: Array
    w: Array

    @property
    def T_world_body(self) -> Array:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.p
        return T

    def move_points(self, X_world: Array, dt_s: Array) -> tuple[Array, Array]:
        """Where the body-fixed points ``X_world`` (n, 3) [m, at this state's time] are ``dt_s`` (n,)
        [s] later, X' = p + v dt + a dt^2 / 2 + exp(w dt) (X - p), and their velocities then
        (n, 3) [m/s], v + a dt + w x (X' - p - v dt - a dt^2 / 2)."""
        dt = np.asarray(dt_s, float)[:, None]
        rel = X_world - self.p
        # exp(w dt) applied to each point: Rodrigues with a per-point angle, the cross products by hand
        th = self.w[None, :] * dt  # (n, 3)
        ang = np.sqrt(np.sum(th * th, axis=1, keepdims=True))
        small = ang < 1e-9
        k = th / np.where(small, 1.0, ang)
        kxr = np.stack([k[:, 1] * rel[:, 2] - k[:, 2] * rel[:, 1], k[:, 2] * rel[:, 0] - k[:, 0] * rel[:, 2],
                        k[:, 0] * rel[:, 1] - k[:, 1] * rel[:, 0]], axis=1)
        c, s_ = np.cos(ang), np.sin(ang)
        rot = rel * c + kxr * s_ + k * np.sum(k * rel, axis=1, keepdims=True) * (1 - c)
        rot = np.where(small, rel, rot)
        w = self.w
        wxr = np.stack([w[1] * rot[:, 2] - w[2] * rot[:, 1], w[2] * rot[:, 0] - w[0] * rot[:, 2],
                        w[0] * rot[:, 1] - w[1] * rot[:, 0]], axis=1)
        return self.p + self.v * dt + 0.5 * self.a * dt * dt + rot, self.v + self.a * dt + wxr


def fit_motion(t_s: Array, p: Array, R: Array, t_eval: float) -> MotionState:
    """The motion at ``t_eval`` [s] from poses at times ``t_s`` (n,) [s, increasing], positions
    ``p`` (n, 3) and orientations ``R`` (n, 3, 3): a least-squares quadratic in time for n >= 3,
    a line for n == 2 (acceleration 0), the last pose at rest for n == 1."""
    n = len(t_s)
    if n == 0:
        raise ValueError("fit_motion needs at least one pose")
    tau = np.asarray(t_s, float) - t_s[-1]
    te = t_eval - t_s[-1]
    R_last = R[-1]
    phi = np.array([so3_log(Rk @ R_last.T) for Rk in R])  # (n, 3), phi[-1] = 0
    deg = min(n - 1, 2)
    if deg == 0:
        return MotionState(p[-1].copy(), np.zeros(3), np.zeros(3), R_last.copy(), np.zeros(3))
    # scale time for conditioning; columns 1, tau, tau^2 / 2
    A = np.stack([tau**k / (1.0 if k < 2 else 2.0) for k in range(deg + 1)], axis=1)
    cp, *_ = np.linalg.lstsq(A, p, rcond=None)  # (deg+1, 3)
    cr, *_ = np.linalg.lstsq(A, phi, rcond=None)
    row = np.array([te**k / (1.0 if k < 2 else 2.0) for k in range(deg + 1)])
    drow = np.array([0.0, 1.0, te][: deg + 1])
    acc = cp[2] if deg == 2 else np.zeros(3)
    return MotionState(row @ cp, drow @ cp, acc, so3_exp(row @ cr) @ R_last, drow @ cr)
