"""Fusion stage, filter back end: an error-state EKF over the IMU and the rig poses.

Propagation and the error-state Jacobians are ``core.eskf`` (pure numpy); the covariance
prediction and the Joseph-form update run in ``filterpy.kalman.KalmanFilter`` holding the 15-D
error state (reset to zero after each injection).

Timing: IMU samples are buffered; a measurement stamped t (the exposure time) is applied after
propagating with every buffered IMU sample up to t, so camera latency in arrival order costs
nothing as long as the IMU is buffered ahead (a replayed log interleaves them up to 1 s apart).
A measurement older than the filter's time is rejected explicitly and counted (``late``).
Gating: Mahalanobis distance of the 6-D pose residual against the chi-square 99.9 % bound.

Odometry: each relative motion ``T_b0_b1`` (keyframe b0 -> current frame b1) is a between-pose
measurement through **stochastic cloning** (Roumeliotis & Burdick, ICRA 2002): the pose error at
the keyframe time is cloned into the state (15 + 6 = 21-D) when the odometry takes a keyframe,
and each motion is a residual between the clone and the current pose. The odometry is fused only
while the rig is lost or imprecise (no accepted rig pose with position sigma <= ``precise_rig_sigma``
for ``odom_gap_s``; a one-camera PnP pose is ~5 cm): when the rig is there, the
odometry's metric scale *is* the rig's height, so fusing both would count the rig twice; during
an outage the scale comes from the fused height at the keyframe, fixed for that keyframe's
motions, so the odometry's own scale never compounds within a keyframe.
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from numpy.typing import NDArray

from uavtrack.core import eskf
from uavtrack.frames import make_T, skew, so3_exp, so3_log
from uavtrack.model import PoseEstimate

Array = NDArray[np.float64]
CHI2_6_999 = 22.458  # chi-square, 6 dof, 99.9 %
DIM_AUG = eskf.DIM + 6  # error state + cloned [dtheta, dp] at the odometry keyframe
POSE_ = np.r_[6:9, 0:3]  # [dtheta, dp] inside the error state
CL_ = slice(15, 21)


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
    # Defaults chosen on hover / cruise / landing (benchmarks/fusion.py, docs in README): the rig's
    # attitude errors stay correlated for seconds (a marker's background and blur change slowly),
    # its position errors for a few frames; these factors make the fused NEES ~3 per part.
    rig_cov_inflation: float = 5.0
    rig_cov_inflation_rot: float | None = 100.0  # the rotation block's own factor (None: as the position's)
    # successive keyframe->frame motions share their keyframe's tracks; inflation for that correlation
    odom_cov_inflation: float = 10.0
    odom_gap_s: float = 0.1  # fuse the odometry when the last precise rig update is older than this
    precise_rig_sigma: float = 0.005  # [m] a rig pose this precise (multi-view) makes the odometry redundant
    reanchor_after: int = 15  # consecutive gated precise rig poses before the pose restarts on the rig


def buffer_imu(buf: deque, counts: Counter, t_ns: int, gyro: Array, accel: Array) -> None:
    """Append an IMU sample to a back end's buffer; NaN and out-of-order samples are counted, not kept."""
    g, a = np.asarray(gyro, float), np.asarray(accel, float)
    if not (np.all(np.isfinite(g)) and np.all(np.isfinite(a))):
        counts["imu_nan"] += 1
        return
    if buf and t_ns <= buf[-1][0]:
        counts["imu_out_of_order"] += 1
        return
    buf.append((t_ns, g, a))


def recent_sources(t_ns: int, last_rig_ns: int | None, last_odom_ns: int | None, window_s: float = 0.1) -> list[str]:
    """Which inputs corrected a back end's state within ``window_s`` before ``t_ns`` (the IMU always)."""
    out = ["imu"]
    for name, t in (("rig", last_rig_ns), ("odometry", last_odom_ns)):
        if t is not None and (t_ns - t) * 1e-9 <= window_s:
            out.append(name)
    return out


def is_precise(cov: Array, sigma_max: float) -> bool:
    """A pose covariance ([dtheta, dp]) whose worst position sigma is within ``sigma_max`` [m]."""
    return bool(np.sqrt(np.max(np.diag(cov)[3:])) <= sigma_max)


def inflate(cov: Array, k_pos: float, k_rot: float | None = None) -> Array:
    """Scale a [dtheta, dp] covariance: rotation block by ``k_rot`` (default ``k_pos``), position by
    ``k_pos``, cross terms by their geometric mean (the correlation is kept)."""
    kr = k_pos if k_rot is None else k_rot
    d = np.sqrt(np.r_[[kr] * 3, [k_pos] * 3])
    return np.asarray(cov) * np.outer(d, d)


class PoseEkf:
    """Error-state EKF. Feed :meth:`add_imu` samples and :meth:`update_pose` measurements (any
    order of arrival, stamped in ns); read the state with :meth:`estimate`."""

    def __init__(self, config: EkfConfig | None = None):
        self.cfg = config or EkfConfig()
        self.kf = KalmanFilter(dim_x=DIM_AUG, dim_z=6)
        self.kf.P = np.zeros((DIM_AUG, DIM_AUG))
        self._F, self._Q = np.eye(DIM_AUG), np.zeros((DIM_AUG, DIM_AUG))
        self.clone: tuple[int, Array, Array] | None = None  # (t_ns, R_world_body, p_world) at the keyframe
        self.last_rig_ns: int | None = None
        self.last_odom_ns: int | None = None
        self.last_precise_rig_ns: int | None = None
        self.gated_streak = 0
        self.x: eskf.Nominal | None = None
        self.t_ns: int | None = None
        self.imu: deque[tuple[int, Array, Array]] = deque()
        self.last_imu: tuple[Array, Array] | None = None
        self.counts: Counter[str] = Counter()

    # -- inputs -----------------------------------------------------------------------------
    def add_imu(self, t_ns: int, gyro: Array, accel: Array) -> None:
        buffer_imu(self.imu, self.counts, t_ns, gyro, accel)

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
        F15, Q15 = eskf.transition(self.x, accel, dt, self.cfg.imu_noise)
        F, Q = self._F, self._Q  # the clone block stays identity / zero
        F[:15, :15], Q[:15, :15] = F15, Q15
        self.x = eskf.propagate(self.x, gyro, accel, dt)
        self.kf.x = np.zeros((DIM_AUG, 1))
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
        # a rig pose starts (or restarts) the filter with the weight any rig pose gets (inflated
        # covariance): with its raw covariance the first pose would outweigh ~100 later ones
        cov_in = inflate(cov, self.cfg.rig_cov_inflation, self.cfg.rig_cov_inflation_rot)
        if self.x is None:
            self._init(t_ns, T_world_body, cov_in)
            return "init"
        if t_ns < self.t_ns:
            self.counts["late"] += 1
            return "late"
        self._propagate_to(t_ns)
        r, H15 = eskf.pose_residual(self.x, T_world_body[:3, :3], T_world_body[:3, 3])
        H = np.zeros((6, DIM_AUG))
        H[:, :15] = H15
        res = self._update(r, H, cov_in, "")
        precise = is_precise(cov, self.cfg.precise_rig_sigma)
        if res == "gated" and precise:
            self.gated_streak += 1
            if self.gated_streak >= self.cfg.reanchor_after:
                # the rig has disagreed, consistently and precisely: restart the pose on it, keep the
                # velocity and biases (velocity uncertainty inflated)
                self.counts["reanchored"] += 1
                self.gated_streak = 0
                v, b_a, b_g, Pv, Pb = self.x.v, self.x.b_a, self.x.b_g, self.kf.P[3:6, 3:6].copy(), self.kf.P[9:15, 9:15].copy()
                self._init(t_ns, T_world_body, cov_in)
                self.x.v, self.x.b_a, self.x.b_g = v, b_a, b_g
                self.kf.P[3:6, 3:6] = Pv + np.eye(3) * 0.1**2
                self.kf.P[9:15, 9:15] = Pb
                self.clone = None
                return "reanchored"
        elif res == "ok":
            self.gated_streak = 0
        if res == "ok":
            self.last_rig_ns = t_ns
            if is_precise(cov, self.cfg.precise_rig_sigma):
                self.last_precise_rig_ns = t_ns
        return res

    def _update(self, r: Array, H: Array, R: Array, prefix: str) -> str:
        S = H @ self.kf.P @ H.T + R
        try:
            d2 = float(r @ np.linalg.solve(S, r))
        except np.linalg.LinAlgError:
            self.counts[prefix + "singular"] += 1
            return "invalid"
        if not np.isfinite(d2) or d2 > self.cfg.gate_chi2:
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
        if prefix == "odom_":
            self.last_odom_ns = self.t_ns
        return "ok"

    # -- odometry (stochastic cloning) ----------------------------------------------------------
    def clone_at(self, t_ns: int) -> bool:
        """Clone the pose at ``t_ns`` (an odometry keyframe's time): propagate there and copy the
        pose error block and its cross-covariances into the clone slot."""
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
        """Between-pose measurement of the body at t1 in the body frame at t0 (cov over [dtheta, dp]
        in b0). Needs a clone at t0 (:meth:`clone_at`). Returns 'ok', 'rig' (rig present: not fused),
        'no_clone', 'late', 'gated' or 'invalid'."""
        if not (np.all(np.isfinite(T_b0_b1)) and np.all(np.isfinite(cov_b0))):
            self.counts["odom_invalid"] += 1
            return "invalid"
        if self.x is None or self.clone is None or self.clone[0] != t0_ns:
            self.counts["odom_no_clone"] += 1
            return "no_clone"
        if t1_ns < self.t_ns:
            self.counts["odom_late"] += 1
            return "late"
        self._propagate_to(t1_ns)
        if self.last_precise_rig_ns is not None and (t1_ns - self.last_precise_rig_ns) * 1e-9 < self.cfg.odom_gap_s:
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
        return self._update(r, H, np.asarray(cov_b0, float) * self.cfg.odom_cov_inflation, "odom_")

    def _init(self, t_ns: int, T: Array, cov: Array) -> None:
        c = self.cfg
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
        self.last_rig_ns = self.last_precise_rig_ns = t_ns
        # IMU samples before the first pose are of no use
        while self.imu and self.imu[0][0] <= t_ns:
            self.last_imu = self.imu.popleft()[1:]

    # -- output -----------------------------------------------------------------------------
    def sources(self, t_ns: int, window_s: float = 0.1) -> list[str]:
        return recent_sources(t_ns, self.last_rig_ns, self.last_odom_ns, window_s)

    def estimate(self, t_ns: int) -> PoseEstimate:
        """The fused pose at t_ns (propagated with the buffered IMU); invalid before initialisation."""
        if self.x is None:
            return PoseEstimate(t_ns, "fused", False, mode="uninitialised")
        if t_ns > self.t_ns:
            self._propagate_to(t_ns)
        P = self.kf.P
        cov = P[np.ix_(POSE_, POSE_)]
        return PoseEstimate(t_ns, "fused", True, make_T(self.x.R, self.x.p), cov, "ekf",
                            {"sources": self.sources(t_ns), "velocity": self.x.v.tolist(), "velocity_cov": P[eskf.V_, eskf.V_].tolist(),
                             "accel_bias": self.x.b_a.tolist(), "gyro_bias": self.x.b_g.tolist()})
