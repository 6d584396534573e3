"""Fusion, filter back end: an error-state EKF over the IMU, the rig poses and the odometry.

Propagation and the error-state Jacobians are ``core.eskf`` (pure numpy; Sola 2017, sec. 5 and 7);
the Joseph-form measurement update runs in ``filterpy.kalman.KalmanFilter`` holding the 27-D error
state (15 + the rig's correlated error + a 6-D clone, reset to zero after each injection). The covariance prediction
``P = F P F^T + Q`` is the same formula as filterpy's ``predict`` and is done by
:func:`_propagate` so that :meth:`PoseEkf.predict` can carry a copy of the state without moving
the filter.

Timing: IMU samples are buffered; a measurement stamped t (the exposure time) is applied after
propagating with every buffered IMU sample up to t (``ImuBuffer.intervals``), so camera latency
in arrival order costs nothing as long as the IMU is buffered ahead (a replayed log interleaves
them up to 1 s apart). A measurement older than the filter's time is rejected and counted
(``late``). Gating: Mahalanobis distance of the 6-D residual against the policy's chi-square
bound. Policy (inflation, when the odometry is fused, re-anchoring): :class:`FusionPolicy`.

Rig errors (``FusionPolicy.rig_error_model``): "white" fuses each rig pose with its covariance
inflated by fixed factors; "markov" carries the rig's correlated error b (6-D, [dtheta, dp]
world; the position block unless ``rig_markov_rotation``) in the state as a first-order
Gauss-Markov process, stationary covariance the correlated share of the tracker's covariance,
decorrelating at the rate 1 / tau + |v| / L (the centroid biases belong to the views, which change
as the vehicle moves: L = view angle x the pose's distance to its cameras), restarted when the
pose rests on another camera set, and fuses each multi-view pose as z = pose (+) b (+) v with v
white (the other share): the classic augmentation for coloured measurement noise (Gelb, *Applied
Optimal Estimation*, 1974, sec. 4.5; Bryson and Henrikson 1968). The split is estimated from the
data (:class:`uavtrack.fusion.contract.RigErrorSplit`). A pose bias that persists is then not
averaged away: the fused covariance keeps it.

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
from uavtrack.fusion.contract import (FusionPolicy, ImuBuffer, ImuInterval, PolicyState, RigErrorSplit, RigErrorState,
                                     RigView,
                                     inflation_to_pass, valid_rig_cov)
from uavtrack.model import FusedEstimate

Array = NDArray[np.float64]
DIM_AUG = eskf.DIM + 12  # error state + the rig's correlated error + cloned [dtheta, dp] at the odometry keyframe
POSE_ = np.r_[6:9, 0:3]  # [dtheta, dp] inside the error state
B_ = slice(15, 21)  # the rig's correlated error b, [dtheta, dp] world ("markov" model; else zero)
CL_ = slice(21, 27)


def _propagate(x: eskf.Nominal, P: Array, steps: list[ImuInterval], noise: eskf.ImuNoise,
               tau_s: Array | None = None, Sigma_b: Array | None = None, length_m: float | None = None
               ) -> tuple[eskf.Nominal, Array, Array]:
    """Nominal state and error covariance (27, 27) after the IMU ``steps``; the clone block is carried
    unchanged (its transition is identity, no noise). With ``tau_s`` (6,) (per component of
    [dtheta, dp]) and ``Sigma_b`` (6, 6) the rig error block is a Gauss-Markov process:
    Phi = diag(exp(-dt / tau)), Q = Sigma_b - Phi Sigma_b Phi (stationary at Sigma_b); with
    ``length_m`` it also decorrelates with the distance flown, exp(-|v| dt / length). Returns the
    state, the covariance and the rig error's total decay factor (6,) over the steps."""
    F, Q = np.eye(DIM_AUG), np.zeros((DIM_AUG, DIM_AUG))
    decay = np.ones(6)
    for gyro, accel, dt in steps:
        F15, Q15 = eskf.transition(x, accel, dt, noise)
        F[:15, :15], Q[:15, :15] = F15, Q15
        if tau_s is not None and Sigma_b is not None:
            rate = dt / tau_s
            if length_m is not None:
                rate = rate + float(np.linalg.norm(x.v)) * dt / length_m
            phi = np.exp(-rate)
            decay = decay * phi
            F[B_, B_] = np.diag(phi)
            Q[B_, B_] = Sigma_b - np.outer(phi, phi) * Sigma_b
        x = eskf.propagate(x, gyro, accel, dt)
        P = np.dot(np.dot(F, P), F.T) + Q
    return x, P, decay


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
        self.markov = self.policy.rig_error_model == "markov"
        self.rig_errors = RigErrorState(self.policy)  # the split, correlation time, frame interval, views' distance
        self.b_rig = np.zeros(6)  # the rig's correlated error, nominal ("markov")
        self._decay = np.ones(6)  # the rig error's decay since the last rig pose
        self._view_key: tuple | None = None  # the views the last rig pose rested on
        self.Sigma_b: Array | None = None  # its stationary covariance, from the latest rig pose
        # (t_ns, R, p of the state after the last rig pose, that pose's R, p and raw covariance): the
        # start of the next frame-to-frame motion sample; None after any other correction
        self._motion_from: tuple[int, Array, Array, Array, Array, Array] | None = None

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
        self.x, self.kf.P, decay = _propagate(self.x, self.kf.P, steps, self.policy.imu_noise, *self._gm())
        if self.markov:
            self.b_rig = self.b_rig * decay
            self._decay = self._decay * decay

    @property
    def split(self) -> RigErrorSplit:
        return self.rig_errors.split

    @property
    def tau_b(self) -> Array:
        """(6,) the correlated part's time constants [s], rotation then position
        (:meth:`RigErrorState.time_constant`)."""
        return np.full(6, self.rig_errors.time_constant())

    def _gm(self) -> tuple[Array | None, Array | None, float | None]:
        if not self.markov:
            return None, None, None
        return self.tau_b, self.Sigma_b, self.rig_errors.length()

    def _new_bias(self, Sigma_b: Array | None) -> None:
        """The correlated error starts afresh (the pose rests on other views): its estimate zero,
        its covariance the stationary one, uncorrelated with the rest of the state."""
        P = self.kf.P
        P[B_, :] = 0.0
        P[:, B_] = 0.0
        if Sigma_b is not None:
            P[B_, B_] = Sigma_b
        self.kf.P = P
        self.b_rig = np.zeros(6)
        self.counts["rig_views_changed"] += 1

    def _motion_start(self, t_ns: int, T_z: Array, cov: Array) -> tuple[int, Array, Array, Array, Array, Array]:
        """The start of the next frame-to-frame motion sample: the state after the rig pose ``T_z``
        at ``t_ns``, the pose and its raw covariance."""
        assert self.x is not None
        return (t_ns, self.x.R.copy(), self.x.p.copy(), T_z[:3, :3].copy(), T_z[:3, 3].copy(), np.asarray(cov, float))

    def _motion_sample(self, t_ns: int, T_z: Array, cov: Array) -> None:
        """Feed :class:`RigErrorSplit` the rig's motion since its previous pose minus the motion the
        state predicts over it (the state already propagated to ``t_ns``)."""
        m, x = self._motion_from, self.x
        if m is None or x is None or self.policy.rig_white_share is not None:
            return
        t0, R0, p0, Rz0, pz0, C0 = m
        dt = (t_ns - t0) * 1e-9
        if not 0.0 < dt <= 0.1:
            return
        d = np.concatenate([so3_log(T_z[:3, :3] @ Rz0.T) - so3_log(x.R @ R0.T),
                            (T_z[:3, 3] - pz0) - (x.p - p0)])
        P, n = self.kf.P, self.policy.imu_noise
        Q_m = np.zeros((6, 6))
        Q_m[:3, :3] = P[eskf.BG_, eskf.BG_] * dt * dt + np.eye(3) * n.gyro**2 * dt
        Q_m[3:, 3:] = P[eskf.V_, eskf.V_] * dt * dt + np.eye(3) * n.accel**2 * dt**3 / 3.0
        if self.Sigma_b is not None:  # the correlated part's own change over dt
            g = np.sqrt(2.0 * (1.0 - self._decay))
            Q_m += np.outer(g, g) * self.Sigma_b
        self.split.add(d, C0 + cov, Q_m)

    def update_pose(self, t_ns: int, T_world_body: Array, cov: Array, corr_frames: float = 1.0,
                    view: RigView | None = None) -> str:
        # the model is of multi-view poses' errors; a one-camera PnP pose (an outage's) is fused as
        # white with the fixed factors, and the next multi-view pose starts a new correlated error
        modelled = self.rig_errors.modelled(view)
        if not (np.all(np.isfinite(T_world_body)) and valid_rig_cov(cov, modelled)):
            self.counts["invalid"] += 1
            return "invalid"
        if modelled:
            frame = self.t_ns is not None and 0 < t_ns - self.t_ns < 2e8 and self._motion_from is not None
            interval = (t_ns - self._motion_from[0]) * 1e-9 if frame and self._motion_from is not None else None
            cov_in, Sigma_b = self.rig_errors.observe(cov, corr_frames, view, interval)
        else:
            cov_in, Sigma_b = self.pol.rig_cov(cov, corr_frames), None
        if self.x is None:
            self._init(t_ns, T_world_body, cov_in, Sigma_b)
            self._view_key = None if view is None else (view.cameras, view.mode)
            self._motion_from = self._motion_start(t_ns, T_world_body, cov)
            return "init"
        assert self.t_ns is not None
        if t_ns < self.t_ns:
            self.counts["late"] += 1
            return "late"
        self._propagate_to(t_ns)
        r, H15 = eskf.pose_residual(self.x, T_world_body[:3, :3], T_world_body[:3, 3])
        H = np.zeros((6, DIM_AUG))
        H[:, :15] = H15
        key = None if view is None else (view.cameras, view.mode)
        if modelled:
            if key is not None and self._view_key is not None and key != self._view_key:
                self._new_bias(Sigma_b)  # other views: another bias, independent of the last
            else:
                self._motion_sample(t_ns, T_world_body, np.asarray(cov, float))
            self.Sigma_b = Sigma_b
            r = r - self.b_rig
            H[:, B_] = np.eye(6)
        self._view_key = key
        res = self._update(r, H, cov_in, "")
        if self.pol.rig_outcome(t_ns, res, cov):
            self._reanchor(t_ns, T_world_body, cov_in, Sigma_b)
            return "reanchored"
        assert self.x is not None
        self._motion_from = None if self.markov and not modelled else self._motion_start(t_ns, T_world_body, cov)
        self._decay = np.ones(6)
        return res

    def _reanchor(self, t_ns: int, T_world_body: Array, cov_in: Array, Sigma_b: Array | None = None) -> None:
        """Restart the pose on the rig, keep the velocity (its uncertainty inflated) and biases."""
        assert self.x is not None
        self.counts["reanchored"] += 1
        v, b_a, b_g = self.x.v, self.x.b_a, self.x.b_g
        Pv, Pb = self.kf.P[3:6, 3:6].copy(), self.kf.P[9:15, 9:15].copy()
        self._init(t_ns, T_world_body, cov_in, Sigma_b)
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
        self.b_rig = self.b_rig + dx[B_]
        if self.clone is not None:
            t_c, R_c, p_c = self.clone
            self.clone = (t_c, so3_exp(dx[21:24]) @ R_c, p_c + dx[24:27])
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
        P[CL_, :21] = P[POSE_, :21]
        P[:21, CL_] = P[:21, POSE_]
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
        H[0:3, 21:24] = -Rct
        H[3:6, eskf.P_] = Rct
        H[3:6, 24:27] = -Rct
        H[3:6, 21:24] = Rct @ skew(self.x.p - p_c)
        R = np.asarray(cov_b0, float) * self.policy.odom_cov_inflation
        res = self._update(r, H, R, "odom_")
        if res in ("ok", "gated") and self.pol.odom_outcome(res):
            k = inflation_to_pass(r, H @ self.kf.P @ H.T + R, R, self.policy.gate_chi2)
            if self._update(r, H, R * k, "odom_inflated_") == "ok":
                res = "inflated"
                self.pol.odom_outcome(res)
        if res in ("ok", "inflated"):
            self.pol.last_odom_ns = t1_ns
            self._motion_from = None  # the next rig motion sample would see this correction
        return res

    def _init(self, t_ns: int, T: Array, cov: Array, Sigma_b: Array | None = None) -> None:
        """Start on a rig pose: ``cov`` its white covariance, ``Sigma_b`` its correlated part's
        ("markov"; the pose error is then -(b + v), correlated with b by -Sigma_b)."""
        c = self.policy
        self.x = eskf.Nominal(T[:3, 3].copy(), np.zeros(3), T[:3, :3].copy(), np.zeros(3), np.zeros(3))
        P = np.zeros((DIM_AUG, DIM_AUG))
        if Sigma_b is not None:
            cov = cov + Sigma_b
            P[B_, B_] = Sigma_b
            P[POSE_, B_] = -Sigma_b
            P[B_, POSE_] = -Sigma_b
        self.b_rig = np.zeros(6)
        self.Sigma_b = Sigma_b
        self._motion_from = None
        self._decay = np.ones(6)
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
            x, P, _ = _propagate(x, P, steps, self.policy.imu_noise, *self._gm())
        return FusedEstimate(t_ns, "fused", True, make_T(x.R, x.p), P[np.ix_(POSE_, POSE_)], "ekf",
                             velocity=x.v.copy(), velocity_cov=P[eskf.V_, eskf.V_].copy(),
                             accel_bias=x.b_a.copy(), gyro_bias=x.b_g.copy(), sources=self.pol.sources(t_ns),
                             resets=self.counts["reanchored"])
