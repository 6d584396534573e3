"""Fusion, filter back end: an error-state EKF over the IMU, the rig poses and the odometry.

Propagation and the error-state Jacobians are ``core.eskf`` (pure numpy; Sola 2017, sec. 5 and 7);
the Joseph-form measurement update runs in ``filterpy.kalman.KalmanFilter`` holding the 21-D error
state (15 + a 6-D clone, reset to zero after each injection). The covariance prediction
``P = F P F^T + Q`` is the same formula as filterpy's ``predict`` and is done by
:func:`_propagate` so that :meth:`PoseEkf.predict` can carry a copy of the state without moving
the filter.

Timing: IMU samples are buffered; a measurement stamped t (the exposure time) is applied after
propagating with every buffered IMU sample up to t (``ImuBuffer.intervals``), so camera latency
in arrival order costs nothing as long as the IMU is buffered ahead (a replayed log interleaves
them up to 1 s apart). A measurement older than the filter's time is rejected and counted
(``late``). Gating: Mahalanobis distance of the 6-D residual against the policy's chi-square
bound. Policy (inflation, when the odometry is fused, re-anchoring): :class:`FusionPolicy`.

Odometry: each relative motion ``T_b0_b1`` (keyframe b0 -> current frame b1) is a between-pose
measurement through **stochastic cloning** (Roumeliotis & Burdick, ICRA 2002): the pose error at
the keyframe time is cloned into the state when the odometry takes a keyframe, and each motion is
a residual between the clone and the current pose.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
from filterpy.kalman import KalmanFilter
from numpy.typing import NDArray

from uavtrack.core import eskf
from uavtrack.frames import make_T, skew, so3_exp, so3_log
from uavtrack.fusion.contract import FusionPolicy, ImuBuffer, ImuInterval, PolicyState, inflation_to_pass, valid_cov
from uavtrack.model import FusedEstimate

Array = NDArray[np.float64]
DIM_AUG = eskf.DIM + 6  # error state + cloned [dtheta, dp] at the odometry keyframe
POSE_ = np.r_[6:9, 0:3]  # [dtheta, dp] inside the error state
CL_ = slice(15, 21)


def _propagate(x: eskf.Nominal, P: Array, steps: list[ImuInterval], noise: eskf.ImuNoise
               ) -> tuple[eskf.Nominal, Array]:
    """Nominal state and error covariance (21, 21) after the IMU ``steps``; the clone block is carried
    unchanged (its transition is identity, no noise)."""
    F, Q = np.eye(DIM_AUG), np.zeros((DIM_AUG, DIM_AUG))
    for gyro, accel, dt in steps:
        F15, Q15 = eskf.transition(x, accel, dt, noise)
        F[:15, :15], Q[:15, :15] = F15, Q15
        x = eskf.propagate(x, gyro, accel, dt)
        P = np.dot(np.dot(F, P), F.T) + Q
    return x, P


class PoseEkf:
    """Error-state EKF satisfying :class:`uavtrack.fusion.contract.FusionBackend`."""

    def __init__(self, policy: FusionPolicy | None = None):
        self.policy = policy or FusionPolicy()
        self.pol = PolicyState(self.policy)
        self.kf = KalmanFilter(dim_x=DIM_AUG, dim_z=6)
        self.kf.P = np.zeros((DIM_AUG, DIM_AUG))
        self.clone: tuple[int, Array, Array] | None = None  # (t_ns, R_world_body, p_world) at the keyframe
        self.x: eskf.Nominal | None = None
        self.t_ns: int | None = None
        self.imu = ImuBuffer()
        self.counts: Counter[str] = Counter()

    @property
    def initialised(self) -> bool:
        return self.x is not None

    # -- inputs -----------------------------------------------------------------------------
    def add_imu(self, t_ns: int, gyro: Array, accel: Array) -> None:
        self.imu.add(t_ns, gyro, accel, self.counts)

    def _propagate_to(self, t_ns: int) -> None:
        """Move the filter to ``t_ns`` (consumes the IMU samples up to it)."""
        assert self.x is not None and self.t_ns is not None
        steps, self.t_ns = self.imu.intervals(self.t_ns, t_ns, consume=True)
        self.x, self.kf.P = _propagate(self.x, self.kf.P, steps, self.policy.imu_noise)

    def update_pose(self, t_ns: int, T_world_body: Array, cov: Array, corr_frames: float = 1.0) -> str:
        if not (np.all(np.isfinite(T_world_body)) and valid_cov(cov)):
            self.counts["invalid"] += 1
            return "invalid"
        cov_in = self.pol.rig_cov(cov, corr_frames)
        if self.x is None:
            self._init(t_ns, T_world_body, cov_in)
            return "init"
        assert self.t_ns is not None
        if t_ns < self.t_ns:
            self.counts["late"] += 1
            return "late"
        self._propagate_to(t_ns)
        r, H15 = eskf.pose_residual(self.x, T_world_body[:3, :3], T_world_body[:3, 3])
        H = np.zeros((6, DIM_AUG))
        H[:, :15] = H15
        res = self._update(r, H, cov_in, "")
        if self.pol.rig_outcome(t_ns, res, cov):
            self._reanchor(t_ns, T_world_body, cov_in)
            return "reanchored"
        return res

    def _reanchor(self, t_ns: int, T_world_body: Array, cov_in: Array) -> None:
        """Restart the pose on the rig, keep the velocity (its uncertainty inflated) and biases."""
        assert self.x is not None
        self.counts["reanchored"] += 1
        v, b_a, b_g = self.x.v, self.x.b_a, self.x.b_g
        Pv, Pb = self.kf.P[3:6, 3:6].copy(), self.kf.P[9:15, 9:15].copy()
        self._init(t_ns, T_world_body, cov_in)
        assert self.x is not None
        self.x.v, self.x.b_a, self.x.b_g = v, b_a, b_g
        self.kf.P[3:6, 3:6] = Pv + np.eye(3) * 0.1**2
        self.kf.P[9:15, 9:15] = Pb
        self.clone = None

    def _update(self, r: Array, H: Array, R: Array, prefix: str) -> str:
        assert self.x is not None
        S = H @ self.kf.P @ H.T + R
        try:
            d2 = float(r @ np.linalg.solve(S, r))
        except np.linalg.LinAlgError:
            self.counts[prefix + "singular"] += 1
            return "invalid"
        if not np.isfinite(d2) or d2 > self.policy.gate_chi2:
            self.counts[prefix + "gated"] += 1
            return "gated"
        self.kf.x = np.zeros((DIM_AUG, 1))
        self.kf.update(r.reshape(6, 1), R=R, H=H)
        dx = self.kf.x.ravel()
        self.x = eskf.inject(self.x, dx[:15])
        if self.clone is not None:
            t_c, R_c, p_c = self.clone
            self.clone = (t_c, so3_exp(dx[15:18]) @ R_c, p_c + dx[18:21])
        self.kf.x = np.zeros((DIM_AUG, 1))
        self.counts[prefix + "updates"] += 1
        return "ok"

    # -- odometry (stochastic cloning) ----------------------------------------------------------
    def clone_at(self, t_ns: int) -> bool:
        """Clone the pose at ``t_ns``: propagate there and copy the pose error block and its
        cross-covariances into the clone slot."""
        if self.x is None or self.t_ns is None or t_ns < self.t_ns:
            self.counts["clone_late"] += 1
            self.clone = None
            return False
        self._propagate_to(t_ns)
        P = self.kf.P
        P[CL_, :] = 0.0
        P[:, CL_] = 0.0
        P[CL_, :15] = P[POSE_, :15]
        P[:15, CL_] = P[:15, POSE_]
        P[CL_, CL_] = P[np.ix_(POSE_, POSE_)]
        self.kf.P = P
        self.clone = (t_ns, self.x.R.copy(), self.x.p.copy())
        return True

    def update_relative(self, t0_ns: int, t1_ns: int, T_b0_b1: Array, cov_b0: Array) -> str:
        if not (np.all(np.isfinite(T_b0_b1)) and np.all(np.isfinite(cov_b0))):
            self.counts["odom_invalid"] += 1
            return "invalid"
        if self.x is None or self.t_ns is None or self.clone is None or self.clone[0] != t0_ns:
            self.counts["odom_no_clone"] += 1
            return "no_clone"
        if t1_ns < self.t_ns:
            self.counts["odom_late"] += 1
            return "late"
        self._propagate_to(t1_ns)
        if self.pol.odometry_redundant(t1_ns):
            self.counts["odom_rig_present"] += 1
            return "rig"
        _, R_c, p_c = self.clone
        Rct = R_c.T
        R_rel = Rct @ self.x.R
        p_rel = Rct @ (self.x.p - p_c)
        r = np.concatenate([so3_log(T_b0_b1[:3, :3] @ R_rel.T), T_b0_b1[:3, 3] - p_rel])
        H = np.zeros((6, DIM_AUG))
        H[0:3, eskf.TH_] = Rct
        H[0:3, 15:18] = -Rct
        H[3:6, eskf.P_] = Rct
        H[3:6, 18:21] = -Rct
        H[3:6, 15:18] = Rct @ skew(self.x.p - p_c)
        R = np.asarray(cov_b0, float) * self.policy.odom_cov_inflation
        res = self._update(r, H, R, "odom_")
        if res in ("ok", "gated") and self.pol.odom_outcome(res):
            k = inflation_to_pass(r, H @ self.kf.P @ H.T + R, R, self.policy.gate_chi2)
            if self._update(r, H, R * k, "odom_inflated_") == "ok":
                res = "inflated"
                self.pol.odom_outcome(res)
        if res in ("ok", "inflated"):
            self.pol.last_odom_ns = t1_ns
        return res

    def _init(self, t_ns: int, T: Array, cov: Array) -> None:
        c = self.policy
        self.x = eskf.Nominal(T[:3, 3].copy(), np.zeros(3), T[:3, :3].copy(), np.zeros(3), np.zeros(3))
        P = np.zeros((DIM_AUG, DIM_AUG))
        P[eskf.TH_, eskf.TH_] = cov[:3, :3]
        P[eskf.P_, eskf.P_] = cov[3:, 3:]
        P[eskf.TH_, eskf.P_] = cov[:3, 3:]
        P[eskf.P_, eskf.TH_] = cov[3:, :3]
        P[eskf.V_, eskf.V_] = np.eye(3) * c.init_velocity_sigma**2
        P[eskf.BA_, eskf.BA_] = np.eye(3) * c.init_accel_bias_sigma**2
        P[eskf.BG_, eskf.BG_] = np.eye(3) * c.init_gyro_bias_sigma**2
        self.kf.P = P
        self.kf.x = np.zeros((DIM_AUG, 1))
        self.t_ns = t_ns
        self.pol.started(t_ns)
        self.imu.drop_through(t_ns)

    # -- output -----------------------------------------------------------------------------
    def predict(self, t_ns: int) -> FusedEstimate:
        """The fused state at ``t_ns`` carried with the buffered IMU (the filter is not moved); a
        time before the filter's gives the filter's state. Invalid before initialisation."""
        if self.x is None or self.t_ns is None:
            return FusedEstimate(t_ns, "fused", False, mode="uninitialised")
        x, P = self.x, self.kf.P
        if t_ns > self.t_ns:
            steps, _ = self.imu.intervals(self.t_ns, t_ns, consume=False)
            x, P = _propagate(x, P, steps, self.policy.imu_noise)
        return FusedEstimate(t_ns, "fused", True, make_T(x.R, x.p), P[np.ix_(POSE_, POSE_)], "ekf",
                             velocity=x.v.copy(), velocity_cov=P[eskf.V_, eskf.V_].copy(),
                             accel_bias=x.b_a.copy(), gyro_bias=x.b_g.copy(), sources=self.pol.sources(t_ns),
                             resets=self.counts["reanchored"])
