"""Error-state Kalman filter kinematics for an IMU-driven rigid body (pure numpy).

Following Sola, "Quaternion kinematics for the error-state Kalman filter" (2017), sec. 5 and 7,
with the attitude error on the left in the world frame (``R = exp([dtheta]x) R_hat``) as everywhere
in uavtrack (docs/frames.md). Frames: world z up, body FLU; the accelerometer measures specific
force in the body frame, ``a_m = R^T (a - g) + b_a + n_a`` with ``g = (0, 0, -9.80665)``.

Nominal state: p (3), v (3), R (3x3), b_a (3), b_g (3). Error state (15):
``[dp, dv, dtheta, db_a, db_g]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from uavtrack.frames import skew, so3_exp, so3_log

Array = NDArray[np.float64]
GRAVITY = np.array([0.0, 0.0, -9.80665])
DIM = 15
P_, V_, TH_, BA_, BG_ = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)


@dataclass
class Nominal:
    p: Array
    v: Array
    R: Array
    b_a: Array
    b_g: Array

    def copy(self) -> "Nominal":
        return Nominal(self.p.copy(), self.v.copy(), self.R.copy(), self.b_a.copy(), self.b_g.copy())


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time densities: accel [m/s^2/sqrt(Hz)], gyro [rad/s/sqrt(Hz)], bias walks."""

    accel: float
    gyro: float
    accel_walk: float
    gyro_walk: float


def propagate(x: Nominal, gyro: Array, accel: Array, dt: float) -> Nominal:
    """Nominal-state integration over dt with body rate ``gyro`` and specific force ``accel`` (3,)."""
    a_w = x.R @ (accel - x.b_a) + GRAVITY
    p = x.p + x.v * dt + 0.5 * a_w * dt * dt
    v = x.v + a_w * dt
    R = x.R @ so3_exp((gyro - x.b_g) * dt)
    return Nominal(p, v, R, x.b_a.copy(), x.b_g.copy())


def transition(x: Nominal, accel: Array, dt: float, noise: ImuNoise) -> tuple[Array, Array]:
    """Error-state transition F (15, 15) and process noise Q (15, 15) for one IMU step (Sola eq. 269-271,
    global attitude error)."""
    F = np.eye(DIM)
    F[0, 3] = F[1, 4] = F[2, 5] = dt
    F[V_, TH_] = -skew(x.R @ (accel - x.b_a)) * dt
    F[V_, BA_] = -x.R * dt
    F[TH_, BG_] = -x.R * dt
    q = np.repeat([noise.accel**2, noise.gyro**2, noise.accel_walk**2, noise.gyro_walk**2], 3) * dt
    Q = np.zeros((DIM, DIM))
    idx = np.arange(3, 15)
    Q[idx, idx] = q
    return F, Q


def pose_residual(x: Nominal, R_meas: Array, p_meas: Array) -> tuple[Array, Array]:
    """Residual (6,) = [log(R_meas R^T), p_meas - p] and its Jacobian H (6, 15) w.r.t. the error state,
    in the order of a rig covariance over [dtheta, dp]."""
    r = np.concatenate([so3_log(R_meas @ x.R.T), p_meas - x.p])
    H = np.zeros((6, DIM))
    H[0:3, TH_] = np.eye(3)
    H[3:6, P_] = np.eye(3)
    return r, H


def inject(x: Nominal, dx: Array) -> Nominal:
    """Apply an error-state correction (15,) to the nominal state."""
    return Nominal(x.p + dx[P_], x.v + dx[V_], so3_exp(dx[TH_]) @ x.R, x.b_a + dx[BA_], x.b_g + dx[BG_])
