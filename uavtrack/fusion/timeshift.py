"""The cameras' clock against the IMU's: an error-state Kalman filter with the time offset in its
state (Li and Mourikis, "Online temporal calibration for camera-assisted inertial navigation",
IJRR 2014; the same idea as Kalibr's ``timeshift_cam_imu``, estimated online).

The offset ``td`` [s]: a rig pose stamped t shows the body at IMU time t - td (the cameras' common
stamp error; the per-camera part relative to each other is :mod:`uavtrack.core.clockcal`'s). The
filter runs beside the fusion, on the same inputs, so the fusion's contract is untouched: state
= the 15-dim error state of :mod:`uavtrack.core.eskf` plus td. A rig pose is applied at IMU time
t - td_hat; its residual's Jacobian with respect to td is -[w_world; v] (rotation and position
move with the body's angular and linear velocity). The IMU is integrated by the fusion's one rule
(:class:`~uavtrack.fusion.contract.ImuBuffer`: each interval's mean, held past the newest sample),
with the attitude at the middle of each step for the specific force: a zero-order hold delays
the integrated trajectory by half a sample (2.5 ms at 200 Hz), which would show up whole in td.
(Until session 25 this filter had a rule of its own, the samples interpolated at each step's
middle.)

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

from collections import Counter, deque

import numpy as np
from numpy.typing import NDArray

from uavtrack.core import eskf
from uavtrack.frames import so3_exp, so3_log
from uavtrack.fusion.contract import ImuBuffer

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
        # the samples not yet integrated, and the one integration rule (the fusion's: each interval's mean)
        self._buf = ImuBuffer()
        self._counts: Counter[str] = Counter()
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
        self._buf.add(int(round(t_s * 1e9)), gyro, accel, self._counts)
        self._newest = float(t_s)
        while self._pending and self._pending[0][0] - self.td <= self._newest:
            self._update(*self._pending.popleft())

    def _advance(self, t: float) -> None:
        """Propagate the state and covariance to IMU time ``t`` [s] over the buffer's intervals
        (:meth:`ImuBuffer.intervals`, the fusion's rule), each step's specific force rotated by the
        attitude at its middle."""
        assert self.x is not None and self.t is not None
        steps, reached = self._buf.intervals(int(round(self.t * 1e9)), int(round(t * 1e9)), consume=True)
        for g, a, dt in steps:
            if dt <= 0:
                continue
            F15, Q15 = eskf.transition(self.x, a, dt, self.noise)
            F = np.eye(DIM)
            F[:15, :15] = F15
            self.x = _propagate_mid(self.x, g, a, dt)
            self.P = F @ self.P @ F.T
            self.P[:15, :15] += Q15
        self.t = max(self.t, reached * 1e-9)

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
            self._buf.drop_through(int(round(tau * 1e9)))
            if self._buf.last is None:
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
        if tau <= self.t or self._buf.last is None:
            return "skipped"
        self._advance(tau)
        r, H15 = eskf.pose_residual(self.x, T_world_body[:3, :3], T_world_body[:3, 3])
        H = np.zeros((6, DIM))
        H[:, :15] = H15
        g = self._buf.last[0]  # the rate at the pose: the latest sample at or before it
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


# -- a body-fixed camera's clock against the IMU, from the gyro ---------------------------------------
GYRO_PRIOR_SIGMA_S = 0.01  # prior std of the onboard camera's offset [s]
GYRO_BIAS_SIGMA = 0.01  # prior std of the gyro bias [rad/s]
GYRO_BIAS_WALK = 3e-5  # [rad/s/sqrt(s)]
GYRO_TD_WALK = 1e-5  # the offset's random walk [s/sqrt(s)]: a clock that may drift slowly
GYRO_NOISE = 3e-4  # gyro white noise [rad/s/sqrt(Hz)]
GYRO_GATE_CHI2 = 30.0  # an increment whose innovation exceeds this (3 dof) is not used
GYRO_MAX_SPAN_S = 0.5  # longer increments (the odometry lost in between) are not used
GYRO_KEEP_S = 2.0  # IMU history kept [s]
GYRO_RATE_SAMPLES = 6  # samples in the line each end's rate is extrapolated from
GYRO_WAIT_S = 0.05  # an increment waits for this much IMU past its end (the rate's samples after it)
GYRO_NIS_ALPHA = 0.02  # the measurement noise's scale follows the innovations' mean NIS over ~50 increments
GYRO_USE_SIGMA_S = 0.5e-3  # the offset is taken off once known this well, ...
GYRO_USE_SIGNIFICANCE = 4.0  # ... this many sigmas from zero ...
GYRO_USE_MIN_S = 1e-3  # ... and at least this large (held while over half of both): closed-loop flights
# with no offset read 0.3-0.5 ms at 3.2-3.4 sigma in a car landing's descent and 1.6 ms at 3.4 sigma in
# a following flight's first seconds (benchmarks/follow.py, seed 9): model error, not a clock


class GyroTimeshift:
    """The offset ``td`` [s] of a body-fixed camera (the onboard camera) against the IMU, from the
    camera's frame-to-frame rotations (the odometry's) and the integrated gyro: a frame stamped t
    shows the body at IMU time t - td (the convention of :class:`CameraImuTimeshift`).

    Over an increment between frames stamped t0 and t1 the gyro, integrated over IMU time
    [t0 - td, t1 - td] with the bias taken off (the :class:`~uavtrack.fusion.contract.ImuBuffer`'s
    rule: each interval's mean rate), gives R_g; the camera gives R_c (body frame b0). The residual
    r = log(R_g^T R_c) (3,) [rad] moves with td as w1 - R_g^T w0 (the body rates at the ends: a
    shift of the window adds the rotation at one end and removes it at the other) and with the
    bias as -dt: a Kalman filter on [td, b_g (3)] (Li and Mourikis, IJRR 2014, and VINS-Mono's
    online td, reduced to the rotation, which the gyro measures without gravity or velocity).
    What informs td is the body's rate changing between frames; on a still vehicle sigma stays
    near its prior and says so. The measurement noise is the camera's rotation covariance scaled per
    axis by the innovations' running normalised square (at least 1), so ``sigma`` follows the
    residuals.

    The rates at the ends are extrapolated from samples outside the increment's integral (see
    :meth:`_rate`), so an increment waits until ``GYRO_WAIT_S`` of IMU past its end has come, and
    their noise is taken off J by regression calibration (see :meth:`_update`). Pure math: arrays
    in, arrays out."""

    def __init__(self, prior_sigma_s: float = GYRO_PRIOR_SIGMA_S):
        self.x = np.zeros(4)  # [td, b_g]
        self.P = np.diag([prior_sigma_s**2] + [GYRO_BIAS_SIGMA**2] * 3)
        self.prior_sigma = prior_sigma_s
        self.t: float | None = None  # the last update's time [s]
        self.scale = np.ones(3)  # the measurement noise's scale per axis (running normalised innovation, >= 1)
        self.gyro_var: Array | None = None  # the gyro's sample variance per axis [(rad/s)^2], from the rate fits
        self.j2: Array | None = None  # the running mean square of J per axis [(rad/s)^2]
        self._n_fits = 0
        self._n_j = 0
        # the last GYRO_KEEP_S of gyro samples [ns], integrated by the fusion's one rule (the
        # accelerometer's slot unused)
        self._buf = ImuBuffer()
        self._counts: Counter[str] = Counter()
        self._pending: deque[tuple[float, float, Array, Array]] = deque()
        self._prev: tuple[float, float, Array, Array] | None = None  # the last motion (t0, t1, R, cov)
        self.updates = 0
        self.gated = 0
        # td shown to exist (after the last update): known within GYRO_USE_SIGMA_S, GYRO_USE_SIGNIFICANCE
        # sigmas and GYRO_USE_MIN_S from zero (held while over half of both)
        self.shown = False

    @property
    def td(self) -> float:
        return float(self.x[0])

    @property
    def sigma(self) -> float:
        """Standard deviation of ``td`` [s]."""
        return float(np.sqrt(self.P[0, 0]))

    @property
    def correction(self) -> float:
        """The offset to take off the camera's stamps [s]: ``td`` once shown to exist (``shown``),
        else 0."""
        return self.td if self.shown else 0.0

    def add_imu(self, t_s: float, gyro: Array) -> None:
        """One gyro sample [rad/s, body] at IMU time ``t_s``, in time order."""
        t_ns = int(round(t_s * 1e9))
        self._buf.add(t_ns, gyro, np.zeros(3), self._counts)
        self._buf.drop_through(t_ns - int(GYRO_KEEP_S * 1e9))
        while self._pending and self._pending[0][1] - self.td + GYRO_WAIT_S < t_s:
            self._update(*self._pending.popleft())

    def add_motion(self, t0_s: float, t1_s: float, R_b0_b1: Array, cov_rot_b0: Array) -> None:
        """The camera's body rotation from ``t0_s`` to ``t1_s`` (its stamps) with its covariance (3, 3)
        [rad^2, left perturbation in b0]; successive motions from one keyframe are differenced into
        frame-to-frame increments."""
        R = np.asarray(R_b0_b1, float)
        C = np.asarray(cov_rot_b0, float)
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(C))) or t1_s <= t0_s:
            return
        prev, self._prev = self._prev, (t0_s, t1_s, R, C)
        if prev is not None and prev[0] == t0_s and prev[1] < t1_s:
            # between the two motions' ends, b1 of the previous to b1 of this; their keyframe's error cancels
            inc = (prev[1], t1_s, prev[2].T @ R, prev[2].T @ (C + prev[3]) @ prev[2])
        else:
            inc = (t0_s, t1_s, R, C)
        if inc[1] - inc[0] > GYRO_MAX_SPAN_S:
            return
        self._pending.append(inc)
        if len(self._pending) > MAX_PENDING:
            self._pending.popleft()
        while (self._pending and self._buf.samples
               and self._pending[0][1] - self.td + GYRO_WAIT_S < self._buf.samples[-1][0] * 1e-9):
            self._update(*self._pending.popleft())

    def _rate(self, ts: Array, gs: Array, tau: float, side: int) -> tuple[Array, float] | None:
        """The body rate at IMU time ``tau`` [rad/s], a line fitted to ``GYRO_RATE_SAMPLES`` samples
        before (``side`` -1) or after (+1) the two that bracket ``tau``, extrapolated to it: none of
        the samples the increment's integral weighs at that end, whose noise would otherwise be in
        both the residual and its Jacobian (a bias of about minus half a sample period where the
        rate hardly changes: -4 ms on a hover). With the extrapolation's variance per unit sample
        variance; the fit's residuals update the gyro's sample variance ``gyro_var``. ``ts`` (n,) [s],
        ``gs`` (n, 3): the samples. None without the samples."""
        i = int(np.searchsorted(ts, tau, side="right"))  # ts[i-1] <= tau < ts[i]
        lo, hi = (i - 1 - GYRO_RATE_SAMPLES, i - 1) if side < 0 else (i + 1, i + 1 + GYRO_RATE_SAMPLES)
        if lo < 0 or hi > len(ts):
            return None
        t = ts[lo:hi] - tau
        g = gs[lo:hi]
        A = np.stack([np.ones_like(t), t], axis=1)
        coef, *_ = np.linalg.lstsq(A, g, rcond=None)
        res = g - A @ coef
        var = (res**2).sum(axis=0) / (len(t) - 2)
        self._n_fits += 1
        w = max(GYRO_NIS_ALPHA, 1.0 / self._n_fits)  # a running mean until it has ~1 / alpha fits, then forgetting
        self.gyro_var = var if self.gyro_var is None else (1 - w) * self.gyro_var + w * var
        return coef[0], float(np.linalg.inv(A.T @ A)[0, 0])

    def _integrate(self, ts: Array, a: float, b: float, bias: Array) -> Array | None:
        """The gyro's rotation over IMU time [a, b] [s] by :meth:`ImuBuffer.intervals`' rule (each
        interval's mean rate), or None when the samples (times ``ts`` [s]) do not cover it."""
        if not len(ts) or ts[0] > a or ts[-1] < b:
            return None
        R = np.eye(3)
        for g, _, dt in self._buf.intervals(int(round(a * 1e9)), int(round(b * 1e9)), consume=False)[0]:
            R = R @ so3_exp((g - bias) * dt)
        return R

    def _update(self, t0: float, t1: float, R_c: Array, C: Array) -> None:
        td, bias = self.x[0], self.x[1:]
        a, b = t0 - td, t1 - td
        ts = np.array([t for t, _, _ in self._buf.samples]) * 1e-9
        gs = np.array([g for _, g, _ in self._buf.samples])
        R_g = self._integrate(ts, a, b, bias)
        if R_g is None:
            return
        if self.t is not None and t1 > self.t:
            dt = t1 - self.t
            self.P[0, 0] += GYRO_TD_WALK**2 * dt
            self.P[1:, 1:] += np.eye(3) * GYRO_BIAS_WALK**2 * dt
        self.t = t1 if self.t is None else max(self.t, t1)
        span = b - a
        e0, e1 = self._rate(ts, gs, a, -1), self._rate(ts, gs, b, +1)
        if e0 is None or e1 is None or self.gyro_var is None:
            return
        r = so3_log(R_g.T @ R_c)
        J = (e1[0] - bias) - R_g.T @ (e0[0] - bias)  # r moves with td as this
        # the rates' own noise is in J: regression calibration (Carroll et al., "Measurement Error
        # in Nonlinear Models", ch. 4) takes E[J | J measured] = lambda J, lambda its signal's share
        # of its variance per axis (the running mean square less the noise), so that gyro noise
        # between the frames of a smooth flight is not taken for information on td
        n2 = self.gyro_var * (e0[1] + e1[1])
        self._n_j += 1
        w = max(GYRO_NIS_ALPHA, 1.0 / self._n_j)
        self.j2 = J**2 if self.j2 is None else (1 - w) * self.j2 + w * J**2
        signal = np.maximum(self.j2 - n2, 0.0)
        J = J * signal / (signal + n2 + 1e-30)
        H = np.zeros((3, 4))
        H[:, 0] = -J  # the error e = td_true - td_hat: r = H e + v
        H[:, 1:] = -span * np.eye(3)
        sq = np.sqrt(self.scale)
        Rn = sq[:, None] * (R_c.T @ C @ R_c) * sq[None, :] + np.eye(3) * GYRO_NOISE**2 * span
        S = H @ self.P @ H.T + Rn
        try:
            d2 = float(r @ np.linalg.solve(S, r))
            K = np.linalg.solve(S, H @ self.P).T
        except np.linalg.LinAlgError:
            return
        if not np.isfinite(d2):
            return
        # each axis's scale follows its normalised squared innovation (an outlier's capped at the
        # gate), so a camera covariance too small for its residuals is scaled until they pass
        d_ax = np.minimum(r**2 / np.diag(S), GYRO_GATE_CHI2 / 3.0)
        self.scale = np.maximum(1.0, self.scale * (1 + GYRO_NIS_ALPHA * (d_ax - 1)))
        if d2 > GYRO_GATE_CHI2:
            self.gated += 1
            return
        self.x = self.x + K @ r
        IKH = np.eye(4) - K @ H
        self.P = IKH @ self.P @ IKH.T + K @ Rn @ K.T
        self.updates += 1
        h = 0.5 if self.shown else 1.0
        self.shown = self.sigma < GYRO_USE_SIGMA_S and abs(self.td) > h * max(GYRO_USE_SIGNIFICANCE * self.sigma,
                                                                              GYRO_USE_MIN_S)
