"""The cameras' clock against the IMU's: an error-state Kalman filter with the time offset in its
state (Li and Mourikis, "Online temporal calibration for camera-assisted inertial navigation",
IJRR 2014; the same idea as Kalibr's ``timeshift_cam_imu``, estimated online).

The offset ``td`` [s]: a rig pose stamped t shows the body at IMU time t - td (the cameras' common
stamp error; the per-camera part relative to each other is :mod:`uavtrack.core.clockcal`'s). The
filter runs beside the fusion, on the same inputs, so the fusion's contract is untouched: state
= the 15-dim error state of :mod:`uavtrack.core.eskf` plus td. A rig pose is applied at IMU time
t - td_hat; its residual's Jacobian with respect to td is -[w_world; v] (rotation and position
move with the body's angular and linear velocity). The IMU is integrated with the midpoint rule in
time and with the attitude at the middle of each step for the specific force: a zero-order hold
delays the integrated trajectory by half a sample (2.5 ms at 200 Hz), which would show up whole
in td.

What informs td is the body's motion changing (acceleration, rotation rate): on a gentle flight
its sigma stays near a millisecond, and says so.

A pose whose time t - td_hat is past the newest IMU sample waits (up to ``MAX_PENDING``) until a
sample reaches it: integrated past the newest sample with that sample held, a change of the
acceleration (a take-off) reads as a clock offset, and a negative estimate then moves the poses
further past the IMU (replays of closed-loop logs, which read a pose before the IMU samples after
its stamp, said -19 to -29 +- 0.6 ms for a true 0).

Pure math: arrays in, arrays out.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from numpy.typing import NDArray

from uavtrack.core import eskf
from uavtrack.frames import so3_exp

Array = NDArray[np.float64]

DIM = eskf.DIM + 1
TD_ = 15  # index of td in the error state
PRIOR_SIGMA_S = 0.01  # prior std of td [s]
GATE_CHI2 = 30.0  # a rig pose whose innovation exceeds this (6 dof) is not used
MAX_PENDING = 64  # poses waiting for the IMU to reach them (the oldest dropped beyond)


def _propagate_mid(x: eskf.Nominal, gyro: Array, accel: Array, dt: float) -> eskf.Nominal:
    """Nominal-state step with the specific force rotated by the attitude at mid-step."""
    w = (gyro - x.b_g) * dt
    a_w = x.R @ so3_exp(0.5 * w) @ (accel - x.b_a) + eskf.GRAVITY
    return eskf.Nominal(x.p + x.v * dt + 0.5 * a_w * dt * dt, x.v + a_w * dt, x.R @ so3_exp(w),
                        x.b_a.copy(), x.b_g.copy())


class CameraImuTimeshift:
    """Online estimate of ``td`` (see the module docstring) with its ``sigma`` [s]."""

    def __init__(self, noise: eskf.ImuNoise | None = None, prior_sigma_s: float = PRIOR_SIGMA_S):
        self.noise = noise or eskf.ImuNoise(accel=3e-3, gyro=3e-4, accel_walk=3e-4, gyro_walk=3e-5)
        self.prior_sigma = prior_sigma_s
        self.td = 0.0
        self.x: eskf.Nominal | None = None
        self.P = np.zeros((DIM, DIM))
        self.t: float | None = None  # the filter's IMU time [s]
        self._imu: list[tuple[float, Array, Array]] = []  # samples not yet integrated past
        self._held: tuple[float, Array, Array] | None = None  # the newest sample at or before self.t
        self._newest: float | None = None  # the newest IMU sample's time [s]
        self._pending: deque[tuple[float, Array, Array]] = deque()  # poses the IMU has not reached
        self.updates = 0
        self.gated = 0
        self.dropped = 0  # poses dropped from a full queue

    @property
    def sigma(self) -> float:
        """Standard deviation of ``td`` [s] (the prior's until a pose has been used)."""
        return float(np.sqrt(self.P[TD_, TD_])) if self.x is not None else self.prior_sigma

    def add_imu(self, t_s: float, gyro: Array, accel: Array) -> None:
        """One IMU sample (body rate [rad/s], specific force [m/s^2]) at IMU time ``t_s``, in time order."""
        if self._newest is not None and t_s <= self._newest:
            return
        self._imu.append((float(t_s), np.asarray(gyro, float), np.asarray(accel, float)))
        self._newest = float(t_s)
        while self._pending and self._pending[0][0] - self.td <= self._newest:
            self._update(*self._pending.popleft())

    def _advance(self, t: float) -> None:
        assert self.x is not None and self.t is not None
        while self._imu and self._imu[0][0] <= self.t:
            self._held = self._imu.pop(0)
        while self.t < t and self._held is not None:
            t_end = min(self._imu[0][0], t) if self._imu else t
            dt = t_end - self.t
            if dt > 0:
                t0, g0, a0 = self._held
                if self._imu:  # the samples interpolated at the step's middle
                    t1, g1, a1 = self._imu[0]
                    f = ((self.t + t_end) / 2 - t0) / (t1 - t0)
                    g, a = g0 + f * (g1 - g0), a0 + f * (a1 - a0)
                else:
                    g, a = g0, a0
                F15, Q15 = eskf.transition(self.x, a, dt, self.noise)
                F = np.eye(DIM)
                F[:15, :15] = F15
                self.x = _propagate_mid(self.x, g, a, dt)
                self.P = F @ self.P @ F.T
                self.P[:15, :15] += Q15
            self.t = t_end
            while self._imu and self._imu[0][0] <= self.t:
                self._held = self._imu.pop(0)
            if not self._imu:
                break

    def add_pose(self, t_s: float, T_world_body: Array, cov: Array) -> str:
        """A rig pose stamped ``t_s`` [s] with its covariance (6, 6) over [dtheta, dp]: "init",
        "ok", "gated", "skipped" (before the filter's time, or no IMU yet) or "pending" (past the
        newest IMU sample: used when a sample reaches it, in order)."""
        if not (np.all(np.isfinite(T_world_body)) and np.all(np.isfinite(cov))):
            return "skipped"
        if self.x is not None and (self._pending or self._newest is None or t_s - self.td > self._newest):
            self._pending.append((float(t_s), np.asarray(T_world_body, float), np.asarray(cov, float)))
            if len(self._pending) > MAX_PENDING:
                self._pending.popleft()
                self.dropped += 1
            return "pending"
        return self._update(t_s, T_world_body, cov)

    def _update(self, t_s: float, T_world_body: Array, cov: Array) -> str:
        tau = t_s - self.td
        if self.x is None:
            while self._imu and self._imu[0][0] <= tau:
                self._held = self._imu.pop(0)
            if self._held is None:
                return "skipped"
            self.x = eskf.Nominal(T_world_body[:3, 3].copy(), np.zeros(3), T_world_body[:3, :3].copy(),
                                  np.zeros(3), np.zeros(3))
            self.P = np.zeros((DIM, DIM))
            self.P[eskf.TH_, eskf.TH_] = cov[:3, :3]
            self.P[eskf.P_, eskf.P_] = cov[3:, 3:]
            self.P[eskf.V_, eskf.V_] = np.eye(3)
            self.P[eskf.BA_, eskf.BA_] = np.eye(3) * 0.1**2
            self.P[eskf.BG_, eskf.BG_] = np.eye(3) * 0.01**2
            self.P[TD_, TD_] = self.prior_sigma**2
            self.t = tau
            return "init"
        assert self.t is not None
        if tau <= self.t or self._held is None:
            return "skipped"
        self._advance(tau)
        r, H15 = eskf.pose_residual(self.x, T_world_body[:3, :3], T_world_body[:3, 3])
        H = np.zeros((6, DIM))
        H[:, :15] = H15
        g = self._held[1]
        H[0:3, TD_] = -(self.x.R @ (g - self.x.b_g))
        H[3:6, TD_] = -self.x.v
        S = H @ self.P @ H.T + cov
        try:
            d2 = float(r @ np.linalg.solve(S, r))
            K = np.linalg.solve(S, H @ self.P).T
        except np.linalg.LinAlgError:
            return "skipped"
        if not np.isfinite(d2) or d2 > GATE_CHI2:
            self.gated += 1
            return "gated"
        dx = K @ r
        IKH = np.eye(DIM) - K @ H
        self.P = IKH @ self.P @ IKH.T + K @ cov @ K.T  # Joseph form
        self.x = eskf.inject(self.x, dx[:15])
        self.td += float(dx[TD_])
        self.updates += 1
        return "ok"
