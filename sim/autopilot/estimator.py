"""The mock autopilot's own state estimate: a Kalman filter on position, velocity and accelerometer
bias in the manner of PX4's EKF2 external-vision fusion.

The state (p, v, b) [m, m/s, m/s^2, world] is propagated at every dynamics step with the accelerometer's
acceleration (the vehicle's true one plus a white noise and a random-walk bias: an IMU-only
estimate drifts), and a zero-velocity update while the vehicle rests on the ground. An
external-vision position is fused *at its own time* (EKF2's delayed-state buffer): the
measurement time is the message's timestamp carried onto this clock (TIMESYNC) when there is one,
its arrival otherwise, less ``EKF2_EV_DELAY``; the filter goes back to the buffered state of that
time, updates it and replays the buffered accelerations to now. Every fix passes EKF2's
innovation gate (``EKF2_EVP_GATE`` standard deviations of the innovation per axis, the vision
noise at least ``EKF2_EVP_NOISE``); a position that stays rejected for ``RESET_AFTER_S`` (a jump
of the vision frame), or a new ``reset_counter`` of ODOMETRY, resets the position to vision, as
EKF2 does. Before the first fix the position's standard deviation is INIT_POS_SIGMA_M. Vision
counts as lost after 1 s without a fix. ODOMETRY's velocity, when sent, is fused too (EKF2_EV_CTRL's
velocity bit, at least EKF2_EVV_NOISE). The axes share one 3x3 (p, v, b) covariance (the model and
the vision noise are the same on each)."""

from __future__ import annotations

import math
from collections import deque

import numpy as np

# defaults of the parameters (sim/autopilot/params.py) that the autopilot passes per fix
VISION_GATE_SIGMA = 5.0  # PX4 EKF2_EVP_GATE
VISION_MIN_SIGMA_M = 0.1  # PX4 EKF2_EVP_NOISE: the least noise assumed of a vision position
VISION_MIN_VEL_SIGMA = 0.1  # PX4 EKF2_EVV_NOISE [m/s]
INIT_POS_SIGMA_M = 2.0  # the position's standard deviation before the first fix
VISION_TIMEOUT_S = 1.0
RESET_AFTER_S = 1.0  # continuous rejection for this long: reset the position to vision
BUFFER_S = 0.5  # the delayed-state buffer's length [s]
ZUPT_SIGMA = 0.01  # zero-velocity update on the ground [m/s]


class PositionEstimator:
    """``p_est``, ``v_est`` (3,) world; ``drift`` the accelerometer's white noise [m/s^2/sqrt(Hz)]
    (its bias walks at a tenth of it per sqrt(s)); ``var`` the position variance per axis [m^2]."""

    def __init__(self, p0: np.ndarray, drift: float, rng: np.random.Generator, t0: float = 0.0):
        self.p_est = np.asarray(p0, float).copy()
        self.v_est = np.zeros(3)
        self.drift = drift
        self.rng = rng
        self.bias = np.zeros(3)  # the accelerometer's true bias (the simulated IMU's)
        self.b_est = np.zeros(3)  # the filter's estimate of it
        self.P = np.diag([INIT_POS_SIGMA_M**2, 0.5**2, 0.05**2])  # (p, v, b) per axis
        self.t = t0  # the autopilot's clock [s]
        # (t, p, v, b, P, a measured, dt, resting) of every step in the last BUFFER_S
        self.buf: deque[tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, bool]] = deque()
        self.vision_t: float | None = None
        self.vision_used = False
        self.vision_count = 0
        self.rejected_since: float | None = None
        self.resets = 0
        self.reset_counter: int | None = None

    @property
    def var(self) -> float:
        return float(self.P[0, 0])

    # -- prediction ------------------------------------------------------------------------------
    def _predict(self, p: np.ndarray, v: np.ndarray, b: np.ndarray, P: np.ndarray, a: np.ndarray, dt: float,
                 still: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One step of (p, v, b) and the per-axis 3x3 covariance with the measured acceleration."""
        qb = (0.1 * self.drift) ** 2 * dt + 1e-12
        if still:  # resting: zero-velocity update, the position held
            P = P + np.diag([0.0, (self.drift**2 + 1e-8) * dt, qb])
            H = np.array([0.0, 1.0, 0.0])
            S = P[1, 1] + ZUPT_SIGMA**2
            K = P[:, 1] / S
            y = -v  # the velocity is zero
            return p, v + K[1] * y, b + K[2] * y, P - np.outer(K, H @ P)
        v2 = v + (a - b) * dt  # the plant's semi-implicit Euler
        p2 = p + v2 * dt
        F = np.array([[1.0, dt, -dt * dt], [0.0, 1.0, -dt], [0.0, 0.0, 1.0]])
        Q = np.diag([0.0, (self.drift**2 + 1e-8) * dt, qb])
        return p2, v2, b, F @ P @ F.T + Q

    def propagate(self, a_world: np.ndarray, dt: float, still: bool, on_ground: bool = False) -> None:
        """One dynamics step of ``dt`` with the vehicle's acceleration ``a_world`` (3,) (the IMU
        adds its errors); ``still``: disarmed on the ground (no drift); ``on_ground``: resting
        (zero-velocity update)."""
        noise = self.rng.normal(0, self.drift / math.sqrt(dt) if dt > 0 else 0.0, 3)  # one random stream
        self.bias = self.bias + self.rng.normal(0, 0.1 * self.drift * math.sqrt(dt), 3)
        a = np.asarray(a_world, float) + (0.0 if still else 1.0) * (self.bias + noise)
        rest = still or on_ground
        self.p_est, self.v_est, self.b_est, self.P = self._predict(self.p_est, self.v_est, self.b_est, self.P, a, dt,
                                                                   rest)
        self.t += dt
        self.buf.append((self.t, self.p_est.copy(), self.v_est.copy(), self.b_est.copy(), self.P.copy(), a, dt, rest))
        while self.buf and self.buf[0][0] < self.t - BUFFER_S:
            self.buf.popleft()

    # -- vision ------------------------------------------------------------------------------------
    def vision(self, p_world: np.ndarray, now: float, sigma: float = VISION_MIN_SIGMA_M, t_meas: float | None = None,
               reset_counter: int | None = None, v_world: np.ndarray | None = None, v_sigma: float = 0.0,
               min_sigma: float = VISION_MIN_SIGMA_M, min_vel_sigma: float = VISION_MIN_VEL_SIGMA,
               gate_sigma: float = VISION_GATE_SIGMA) -> str:
        """One external-vision position (world) measured at ``t_meas`` (default ``now``) on this
        clock, its noise ``sigma`` [m] as reported (at least ``min_sigma``, EKF2_EVP_NOISE, is
        used), and optionally its velocity ``v_world`` with ``v_sigma`` [m/s] (EKF2_EV_CTRL's
        velocity bit; at least ``min_vel_sigma``, EKF2_EVV_NOISE); ``gate_sigma`` is EKF2_EVP_GATE.
        Returns "started", "fused", "reset", "late" or "rejected"."""
        if not np.all(np.isfinite(p_world)):
            return "rejected"
        z = np.asarray(p_world, float)
        r2 = max(sigma if math.isfinite(sigma) else 0.0, min_sigma) ** 2
        jumped = reset_counter is not None and self.reset_counter is not None and reset_counter != self.reset_counter
        if reset_counter is not None:
            self.reset_counter = reset_counter
        t_m = now if t_meas is None else min(t_meas, now)
        # the buffered state at the measurement's time
        k = len(self.buf) - 1
        while k >= 0 and self.buf[k][0] > t_m + 1e-9:
            k -= 1
        if self.buf and k < 0:
            return "late"  # older than the buffer
        if k >= 0:
            t_k, p_k, v_k, b_k, P_k = self.buf[k][:5]
        else:
            t_k, p_k, v_k, b_k, P_k = self.t, self.p_est, self.v_est, self.b_est, self.P
        y = z - p_k
        S = P_k[0, 0] + r2
        gated = bool(np.any(np.abs(y) > gate_sigma * math.sqrt(S)))
        if jumped or (not self.vision_used and not gated):
            p_k, P_k = z.copy(), self._reset_P(P_k, r2)  # start on vision, or restart on a new frame
            kind = "reset" if self.vision_used else "started"
            if jumped:
                self.resets += 1
        elif gated:
            if self.rejected_since is None:
                self.rejected_since = now
            if not self.vision_used or now - self.rejected_since < RESET_AFTER_S:
                return "rejected"
            p_k, P_k = z.copy(), self._reset_P(P_k, r2)  # vision jumped: follow it
            self.resets += 1
            kind = "reset"
        else:
            K = P_k[:, 0] / S  # (3,): position, velocity and bias gains
            p_k, v_k, b_k = p_k + K[0] * y, v_k + K[1] * y, b_k + K[2] * y
            P_k = P_k - np.outer(K, P_k[0, :])
            kind = "fused"
            if v_world is not None and np.all(np.isfinite(v_world)):
                rv2 = max(v_sigma if math.isfinite(v_sigma) else 0.0, min_vel_sigma) ** 2
                yv = np.asarray(v_world, float) - v_k
                Sv = P_k[1, 1] + rv2
                if not np.any(np.abs(yv) > gate_sigma * math.sqrt(Sv)):
                    Kv = P_k[:, 1] / Sv
                    p_k, v_k, b_k = p_k + Kv[0] * yv, v_k + Kv[1] * yv, b_k + Kv[2] * yv
                    P_k = P_k - np.outer(Kv, P_k[1, :])
        self.rejected_since = None
        # replay the buffered accelerations from the measurement's time to now
        p, v, b, P = p_k, v_k, b_k, P_k
        if k >= 0:
            self.buf[k] = (t_k, p.copy(), v.copy(), b.copy(), P.copy(), *self.buf[k][5:])
            for j in range(k + 1, len(self.buf)):
                t_j, _, _, _, _, a_j, dt_j, rest_j = self.buf[j]
                p, v, b, P = self._predict(p, v, b, P, a_j, dt_j, rest_j)
                self.buf[j] = (t_j, p.copy(), v.copy(), b.copy(), P.copy(), a_j, dt_j, rest_j)
        self.p_est, self.v_est, self.b_est, self.P = p, v, b, P
        self.vision_t = now
        self.vision_count += 1
        if not self.vision_used:
            self.vision_used = True
        return kind

    @staticmethod
    def _reset_P(P: np.ndarray, r2: float) -> np.ndarray:
        out = P.copy()
        out[0, :] = 0.0
        out[:, 0] = 0.0
        out[0, 0] = r2
        return out

    def timed_out(self, now: float) -> bool:
        """True once, when vision has been silent for VISION_TIMEOUT_S (fusion stops)."""
        if self.vision_used and self.vision_t is not None and now - self.vision_t > VISION_TIMEOUT_S:
            self.vision_used = False
            return True
        return False
