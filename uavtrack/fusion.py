"""Fusion stage, filter back end: an error-state EKF over the IMU and the rig poses.

Propagation and the error-state Jacobians are ``core.eskf`` (pure numpy); the covariance
prediction and the Joseph-form update run in ``filterpy.kalman.KalmanFilter`` holding the 15-D
error state (reset to zero after each injection).

Timing: IMU samples are buffered; a measurement stamped t (the exposure time) is applied after
propagating with every buffered IMU sample up to t, so camera latency in arrival order costs
nothing as long as the IMU is buffered ahead (a replayed log interleaves them up to 1 s apart).
A measurement older than the filter's time is rejected explicitly and counted (``late``).
Gating: Mahalanobis distance of the 6-D pose residual against the chi-square 99.9 % bound.

Not yet here (issue 5): the odometry's between-pose update, the gtsam back end.
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from numpy.typing import NDArray

from uavtrack.core import eskf
from uavtrack.frames import make_T
from uavtrack.model import PoseEstimate

Array = NDArray[np.float64]
CHI2_6_999 = 22.458  # chi-square, 6 dof, 99.9 %


@dataclass(frozen=True)
class EkfConfig:
    imu_noise: eskf.ImuNoise = eskf.ImuNoise(accel=3e-3, gyro=3e-4, accel_walk=3e-4, gyro_walk=3e-5)
    init_velocity_sigma: float = 0.5  # [m/s]
    init_accel_bias_sigma: float = 0.1  # [m/s^2]
    init_gyro_bias_sigma: float = 0.01  # [rad/s]
    gate_chi2: float = CHI2_6_999
    # Rig errors are correlated over many frames (the background under each marker changes
    # slowly), so a filter that treats them as white averages them too optimistically. Inflating
    # their covariance by the effective correlation length (in frames) restores consistency.
    rig_cov_inflation: float = 1.0


class PoseEkf:
    """Error-state EKF. Feed :meth:`add_imu` samples and :meth:`update_pose` measurements (any
    order of arrival, stamped in ns); read the state with :meth:`estimate`."""

    def __init__(self, config: EkfConfig | None = None):
        self.cfg = config or EkfConfig()
        self.kf = KalmanFilter(dim_x=eskf.DIM, dim_z=6)
        self.x: eskf.Nominal | None = None
        self.t_ns: int | None = None
        self.imu: deque[tuple[int, Array, Array]] = deque()
        self.last_imu: tuple[Array, Array] | None = None
        self.counts: Counter[str] = Counter()

    # -- inputs -----------------------------------------------------------------------------
    def add_imu(self, t_ns: int, gyro: Array, accel: Array) -> None:
        g, a = np.asarray(gyro, float), np.asarray(accel, float)
        if not (np.all(np.isfinite(g)) and np.all(np.isfinite(a))):
            self.counts["imu_nan"] += 1
            return
        if self.imu and t_ns <= self.imu[-1][0]:
            self.counts["imu_out_of_order"] += 1
            return
        self.imu.append((t_ns, g, a))

    def _propagate_to(self, t_ns: int) -> None:
        assert self.x is not None and self.t_ns is not None
        while self.imu and self.imu[0][0] <= t_ns:
            t, g, a = self.imu.popleft()
            if t <= self.t_ns:
                self.last_imu = (g, a)
                continue
            # trapezoidal: the interval's mean rate and force (a sample is the value at its stamp)
            if self.last_imu is not None:
                self._step(0.5 * (g + self.last_imu[0]), 0.5 * (a + self.last_imu[1]), (t - self.t_ns) * 1e-9)
            else:
                self._step(g, a, (t - self.t_ns) * 1e-9)
            self.t_ns = t
            self.last_imu = (g, a)
        if t_ns > self.t_ns and self.last_imu is not None:  # the remainder, with the latest sample held
            self._step(*self.last_imu, (t_ns - self.t_ns) * 1e-9)
            self.t_ns = t_ns

    def _step(self, gyro: Array, accel: Array, dt: float) -> None:
        assert self.x is not None
        F, Q = eskf.transition(self.x, accel, dt, self.cfg.imu_noise)
        self.x = eskf.propagate(self.x, gyro, accel, dt)
        self.kf.x = np.zeros((eskf.DIM, 1))
        self.kf.predict(F=F, Q=Q)

    def update_pose(self, t_ns: int, T_world_body: Array, cov: Array) -> str:
        """Apply a pose measurement (cov 6x6 over [dtheta, dp]). Returns 'init', 'ok', 'gated',
        'late' or 'invalid'."""
        if not (np.all(np.isfinite(T_world_body)) and np.all(np.isfinite(cov))):
            self.counts["invalid"] += 1
            return "invalid"
        try:
            np.linalg.cholesky(cov)
        except np.linalg.LinAlgError:
            self.counts["invalid"] += 1
            return "invalid"
        if self.x is None:
            self._init(t_ns, T_world_body, cov)
            return "init"
        if t_ns < self.t_ns:
            self.counts["late"] += 1
            return "late"
        self._propagate_to(t_ns)
        r, H = eskf.pose_residual(self.x, T_world_body[:3, :3], T_world_body[:3, 3])
        cov = cov * self.cfg.rig_cov_inflation
        S = H @ self.kf.P @ H.T + cov
        d2 = float(r @ np.linalg.solve(S, r))
        if d2 > self.cfg.gate_chi2:
            self.counts["gated"] += 1
            return "gated"
        self.kf.x = np.zeros((eskf.DIM, 1))
        self.kf.update(r.reshape(6, 1), R=cov, H=H)
        self.x = eskf.inject(self.x, self.kf.x.ravel())
        self.kf.x = np.zeros((eskf.DIM, 1))
        self.counts["updates"] += 1
        return "ok"

    def _init(self, t_ns: int, T: Array, cov: Array) -> None:
        c = self.cfg
        self.x = eskf.Nominal(T[:3, 3].copy(), np.zeros(3), T[:3, :3].copy(), np.zeros(3), np.zeros(3))
        P = np.zeros((eskf.DIM, eskf.DIM))
        P[eskf.TH_, eskf.TH_] = cov[:3, :3]
        P[eskf.P_, eskf.P_] = cov[3:, 3:]
        P[eskf.TH_, eskf.P_] = cov[:3, 3:]
        P[eskf.P_, eskf.TH_] = cov[3:, :3]
        P[eskf.V_, eskf.V_] = np.eye(3) * c.init_velocity_sigma**2
        P[eskf.BA_, eskf.BA_] = np.eye(3) * c.init_accel_bias_sigma**2
        P[eskf.BG_, eskf.BG_] = np.eye(3) * c.init_gyro_bias_sigma**2
        self.kf.P = P
        self.kf.x = np.zeros((eskf.DIM, 1))
        self.t_ns = t_ns
        # IMU samples before the first pose are of no use
        while self.imu and self.imu[0][0] <= t_ns:
            self.last_imu = self.imu.popleft()[1:]

    # -- output -----------------------------------------------------------------------------
    def estimate(self, t_ns: int) -> PoseEstimate:
        """The fused pose at t_ns (propagated with the buffered IMU); invalid before initialisation."""
        if self.x is None:
            return PoseEstimate(t_ns, "fused", False, mode="uninitialised")
        if t_ns > self.t_ns:
            self._propagate_to(t_ns)
        P = self.kf.P
        idx = np.r_[6:9, 0:3]
        cov = P[np.ix_(idx, idx)]
        return PoseEstimate(t_ns, "fused", True, make_T(self.x.R, self.x.p), cov, "ekf",
                            {"velocity": self.x.v.tolist(), "velocity_cov": P[eskf.V_, eskf.V_].tolist(),
                             "accel_bias": self.x.b_a.tolist(), "gyro_bias": self.x.b_g.tolist()})
