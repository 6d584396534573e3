"""A landing target seen by the onboard camera: the fiducial board's geometry, the PnP pose's
covariance, and the target filter (pure math: arrays in, arrays out).

The board (rig ``[target]``, ``rigs/README.md``): a ``grid`` x ``grid`` array of ArUco markers of
side ``marker`` on a square of side ``size``, the centre cell holding a small marker of side
``centre_marker`` instead (nested: it still fills the view below 0.5 m, where the large ones no
longer fit). Frame ``pad``: origin at the board's centre on its surface, x forward (the carrier's
heading), y left, z up (out of the board). A marker's corners in ArUco's order (its image's
top-left, top-right, bottom-right, bottom-left, the image's "up" along pad +y) are
``(cx - s/2, cy + s/2), (cx + s/2, cy + s/2), (cx + s/2, cy - s/2), (cx - s/2, cy - s/2)``.

Pose covariance: Gauss-Newton's ``sigma^2 (J^T J)^-1`` at the PnP solution (Hartley & Zisserman,
"Multiple View Geometry", 2nd ed., sec. 5.2.3), J the normalised-image Jacobian of every corner with
respect to a left perturbation [dtheta, dt] of ``T_cam_pad``, sigma from the residuals (with a
floor) and inflated for the corners' correlated errors (the four corners of one marker share its
edge fits).

Target filter: a Kalman filter (Bar-Shalom, Li & Kirubarajan, "Estimation with Applications to
Tracking and Navigation", 2001) on the pad's position, velocity and acceleration (sec. 6.3.3, the
discrete Wiener process acceleration model: a car speeds up, brakes and turns, and a follower
that only knows its velocity lags it by the acceleration times its loop's delay) and its yaw and
yaw rate (sec. 6.3.2, white-noise acceleration) in the world, updated with each PnP pose
carried into the world through the vehicle's estimate, gated (Mahalanobis), predicting through
missed detections, and reporting its status: ``unseen`` (never detected), ``tracking``
(detected within ``track_timeout_s``), ``predicting`` (coasting), ``lost`` (no detection for
``lost_after_s``: the next detection re-initialises it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from uavtrack.frames import make_T, rot_z, skew

Array = NDArray[np.float64]


@dataclass(frozen=True)
class TargetSpec:
    """A fiducial landing board (rig ``[target]``). Lengths in metres."""

    dictionary: str = "DICT_4X4_50"
    size: float = 0.9  # board side
    grid: int = 5  # markers per side
    marker: float = 0.13  # large marker side
    centre_marker: float = 0.07  # the nested small marker's side (0: none)
    # the carrier under the board (a car): a box [length, width, height below the board], for
    # the odometry's mask (what moves with the target is not the ground)
    carrier: tuple[float, float, float] = (4.2, 1.8, 1.45)
    pixel_sigma: float = 0.25  # floor of the corner noise [px]

    @property
    def cell(self) -> float:
        return self.size / self.grid


def layout(spec: TargetSpec) -> tuple[NDArray[np.int64], Array]:
    """Marker ids (N,) and their corners (N, 4, 3) in the pad frame, ArUco's corner order.
    Ids 0.. go row by row from pad +y, +x... skipping the centre cell; the small centre marker
    takes the next id."""
    ids, corners = [], []
    g = spec.grid
    c = g // 2 if g % 2 == 1 else None
    k = 0
    for r in range(g):
        for q in range(g):
            if c is not None and r == c and q == c:
                continue
            cx = -spec.size / 2 + (q + 0.5) * spec.cell
            cy = spec.size / 2 - (r + 0.5) * spec.cell
            ids.append(k)
            corners.append(_square(cx, cy, spec.marker))
            k += 1
    if spec.centre_marker > 0:
        ids.append(k)
        corners.append(_square(0.0, 0.0, spec.centre_marker))
    return np.array(ids, np.int64), np.array(corners)


def _square(cx: float, cy: float, s: float) -> Array:
    h = s / 2
    return np.array([[cx - h, cy + h, 0.0], [cx + h, cy + h, 0.0], [cx + h, cy - h, 0.0], [cx - h, cy - h, 0.0]])


def carrier_box(spec: TargetSpec) -> Array:
    """(8, 3) the carrier box's corners in the pad frame (the board on its top face)."""
    L, W, H = spec.carrier
    xs, ys, zs = (-L / 2, L / 2), (-W / 2, W / 2), (-H, 0.0)
    return np.array([[x, y, z] for x in xs for y in ys for z in zs])


def pose_jacobian(R_cam_pad: Array, t_cam_pad: Array, X_pad: Array) -> tuple[Array, Array]:
    """Normalised projections (N, 2) of ``X_pad`` (N, 3) and their Jacobian (2N, 6) with respect
    to a left perturbation [dtheta, dt] of ``T_cam_pad`` (R -> exp(dtheta) R, t -> t + dt, camera
    axes)."""
    Y = X_pad @ R_cam_pad.T  # R X
    Xc = Y + t_cam_pad
    z = Xc[:, 2]
    uv = Xc[:, :2] / z[:, None]
    J = np.zeros((2 * len(X_pad), 6))
    for i, (x, y, zi) in enumerate(Xc):
        dproj = np.array([[1 / zi, 0.0, -x / zi**2], [0.0, 1 / zi, -y / zi**2]])
        J[2 * i:2 * i + 2, :3] = dproj @ -skew(Y[i])
        J[2 * i:2 * i + 2, 3:] = dproj
    return uv, J


# what the corners' shared errors leave in every pose (the sub-pixel refinement's bias on small,
# blurred markers, the lens model's residual): a floor on the relative position per metre of range
# and on the angles; measured against truth by benchmarks/follow.py (target NEES)
SYSTEMATIC_POS_PER_M = 0.0012  # [m/m]
SYSTEMATIC_ANGLE_RAD = float(np.radians(0.15))


def pnp_covariance(R_cam_pad: Array, t_cam_pad: Array, X_pad: Array, uv_obs: Array, f_px: float,
                   sigma_floor_px: float, corr_inflation: float = 3.0) -> tuple[Array, float]:
    """Covariance (6, 6) over [dtheta, dt] (camera axes) of a PnP pose from normalised
    observations ``uv_obs`` (N, 2), and the reprojection RMS [px]. ``f_px``: the focal length that
    turns normalised units into pixels; ``corr_inflation``: variance factor for the corners'
    correlated errors (the four of a marker share its edges); plus the systematic floor
    (``SYSTEMATIC_*``)."""
    uv, J = pose_jacobian(R_cam_pad, t_cam_pad, X_pad)
    r = (uv_obs - uv).ravel() * f_px
    dof = max(len(r) - 6, 1)
    rms = float(np.sqrt(np.sum(r**2) / dof))
    sigma = max(rms, sigma_floor_px) / f_px
    JtJ = J.T @ J
    cov = np.linalg.pinv(JtJ) * sigma**2 * corr_inflation
    rng_m = float(np.linalg.norm(t_cam_pad))
    cov[:3, :3] += np.eye(3) * SYSTEMATIC_ANGLE_RAD**2
    cov[3:, 3:] += np.eye(3) * (SYSTEMATIC_POS_PER_M * rng_m) ** 2
    return 0.5 * (cov + cov.T), float(np.sqrt(np.mean(r**2)))


def pad_in_world(T_world_body: Array, cov_body: Array, T_body_cam: Array, T_cam_pad: Array,
                 cov_cam: Array) -> tuple[Array, Array, Array]:
    """``T_world_pad`` and two covariances (6, 6) over [dtheta, dp] (world axes): the relative
    part (the camera's PnP covariance and the vehicle's attitude through the lever arm), what the
    target filter takes, and the total with the vehicle's position uncertainty added (what the
    world estimate is worth). ``cov_body``: the vehicle's 6x6 over [dtheta, dp] (world)."""
    T_world_cam = T_world_body @ T_body_cam
    T = T_world_cam @ T_cam_pad
    Rw = T_world_cam[:3, :3]
    A = np.zeros((6, 6))
    A[:3, :3] = Rw
    A[3:, 3:] = Rw
    rel = A @ cov_cam @ A.T
    r_w = T[:3, 3] - T_world_body[:3, 3]  # the lever arm, body origin -> pad (world)
    Jv = np.eye(6)
    Jv[3:, :3] = -skew(r_w)
    cb = np.asarray(cov_body, float)
    att = np.zeros((6, 6))
    att[:3, :3] = cb[:3, :3]
    rel = rel + Jv @ att @ Jv.T
    total = rel + Jv @ cb @ Jv.T - Jv @ att @ Jv.T
    return T, 0.5 * (rel + rel.T), 0.5 * (total + total.T)


def wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


@dataclass
class TargetFilterConfig:
    jerk_sigma: float = 10.0  # the target's white-noise jerk [m/s^3] (a car braking, turning)
    yaw_accel_sigma: float = 1.0  # [rad/s^2]
    vertical_jerk_sigma: float = 0.3  # [m/s^3] (a car on level ground)
    gate_chi2: float = 18.5  # 4 dof, 99.9 %
    # consecutive gated-out detections after which the filter takes the detection's position (its
    # velocity kept): the vehicle's own estimate jumped (re-anchored on the rig), and the target,
    # measured through it, must jump with it rather than be lost
    reinit_after: int = 2
    track_timeout_s: float = 0.2
    lost_after_s: float = 1.5
    init_velocity_sigma: float = 3.0  # [m/s]
    init_accel_sigma: float = 1.5  # [m/s^2]


# the state's layout: position, velocity, acceleration (world), yaw, yaw rate
P_, V_, A_, YAW, YAW_RATE = slice(0, 3), slice(3, 6), slice(6, 9), 9, 10
DIM = 11
PUBLIC = [0, 1, 2, 3, 4, 5, YAW, YAW_RATE]  # the logged 8x8 block: [p, v, yaw, yaw rate]


@dataclass
class TargetState:
    """The filter's output at ``t_ns``: pad position (3,), velocity (3,), yaw, yaw rate (world),
    the 8x8 covariance over [p, v, yaw, yaw_rate], its status, how long since a detection, and the
    acceleration (3,) [m/s^2, world]."""

    t_ns: int
    status: str
    p_world: Array = field(default_factory=lambda: np.full(3, np.nan))
    v_world: Array = field(default_factory=lambda: np.full(3, np.nan))
    yaw: float = float("nan")
    yaw_rate: float = float("nan")
    cov: Array = field(default_factory=lambda: np.full((8, 8), np.nan))
    since_detection_s: float = float("inf")
    a_world: Array = field(default_factory=lambda: np.zeros(3))

    @property
    def usable(self) -> bool:
        return self.status in ("tracking", "predicting")

    def T_world_pad(self) -> Array:
        return make_T(rot_z(self.yaw), self.p_world)


class TargetFilter:
    """The pad's filter (module docstring). State x = [p (3), v (3), a (3), yaw, yaw_rate]."""

    def __init__(self, cfg: TargetFilterConfig | None = None):
        self.cfg = cfg or TargetFilterConfig()
        self.x = np.zeros(DIM)
        self.P = np.eye(DIM)
        self.t_ns: int | None = None
        self.t_det: int | None = None
        self.ever = False
        self.rejected = 0
        self.acquisitions = 0
        self.streak = 0  # consecutive gated-out detections
        self.jumps = 0

    def _F_Q(self, dt: float) -> tuple[Array, Array]:
        c = self.cfg
        F = np.eye(DIM)
        F[P_, V_] = np.eye(3) * dt
        F[P_, A_] = np.eye(3) * dt**2 / 2
        F[V_, A_] = np.eye(3) * dt
        F[YAW, YAW_RATE] = dt
        Q = np.zeros((DIM, DIM))
        g3 = np.array([dt**3 / 6, dt**2 / 2, dt])
        for i, s in enumerate((c.jerk_sigma, c.jerk_sigma, c.vertical_jerk_sigma)):
            idx = np.ix_([i, 3 + i, 6 + i], [i, 3 + i, 6 + i])
            Q[idx] = np.outer(g3, g3) * s**2
        g2 = np.array([dt**2 / 2, dt])
        Q[np.ix_([YAW, YAW_RATE], [YAW, YAW_RATE])] = np.outer(g2, g2) * c.yaw_accel_sigma**2
        return F, Q

    def _predict_to(self, t_ns: int) -> tuple[Array, Array]:
        if self.t_ns is None:
            return self.x.copy(), self.P.copy()
        dt = max((t_ns - self.t_ns) * 1e-9, 0.0)
        F, Q = self._F_Q(dt)
        x = F @ self.x
        x[YAW] = wrap(x[YAW])
        return x, F @ self.P @ F.T + Q

    def update(self, t_ns: int, T_world_pad: Array, cov: Array) -> str:
        """A detection: ``T_world_pad`` (4, 4) with its covariance (6, 6) over [dtheta, dp] (world).
        Returns "init", "ok", "rejected" (the gate) or "jump" (``reinit_after`` rejections in a row:
        the position taken as measured)."""
        yaw = float(np.arctan2(T_world_pad[1, 0], T_world_pad[0, 0]))
        z = np.array([*T_world_pad[:3, 3], yaw])
        R = np.zeros((4, 4))
        R[:3, :3] = cov[3:, 3:]
        R[3, 3] = cov[2, 2]  # yaw ~ rotation about world z
        R[:3, 3] = R[3, :3] = cov[3:, 2]
        meas = [0, 1, 2, YAW]
        rest = [3, 4, 5, 6, 7, 8, YAW_RATE]
        st = self.status(t_ns)
        if st in ("unseen", "lost") or self.t_ns is None:
            self.x = np.zeros(DIM)
            self.x[P_], self.x[YAW] = z[:3], yaw
            self.P = np.zeros((DIM, DIM))
            self.P[np.ix_(meas, meas)] = R
            self.P[V_, V_] = np.eye(3) * self.cfg.init_velocity_sigma**2
            self.P[A_, A_] = np.eye(3) * self.cfg.init_accel_sigma**2
            self.P[YAW_RATE, YAW_RATE] = 1.0
            self.t_ns = self.t_det = t_ns
            self.ever = True
            self.acquisitions += 1
            return "init"
        x, P = self._predict_to(t_ns)
        H = np.zeros((4, DIM))
        H[0:3, P_] = np.eye(3)
        H[3, YAW] = 1.0
        y = z - H @ x
        y[3] = wrap(y[3])
        S = H @ P @ H.T + R
        d2 = float(y @ np.linalg.solve(S, y))
        if d2 > self.cfg.gate_chi2:
            self.rejected += 1
            self.streak += 1
            if self.streak <= self.cfg.reinit_after:
                return "rejected"
            # a jump of the frame we measure in: take the position and yaw, keep the velocity
            self.x = x.copy()
            self.x[P_], self.x[YAW] = z[:3], yaw
            self.P = P.copy()
            self.P[np.ix_(meas, meas)] = R
            self.P[np.ix_(meas, rest)] = 0.0
            self.P[np.ix_(rest, meas)] = 0.0
            self.t_ns = self.t_det = t_ns
            self.streak = 0
            self.jumps += 1
            return "jump"
        self.streak = 0
        K = P @ H.T @ np.linalg.inv(S)
        self.x = x + K @ y
        self.x[YAW] = wrap(self.x[YAW])
        I_KH = np.eye(DIM) - K @ H
        self.P = I_KH @ P @ I_KH.T + K @ R @ K.T  # Joseph form
        self.t_ns = self.t_det = t_ns
        return "ok"

    def status(self, t_ns: int) -> str:
        if not self.ever or self.t_det is None:
            return "unseen"
        age = (t_ns - self.t_det) * 1e-9
        if age > self.cfg.lost_after_s:
            return "lost"
        return "tracking" if age <= self.cfg.track_timeout_s else "predicting"

    def predict(self, t_ns: int) -> TargetState:
        st = self.status(t_ns)
        if st == "unseen":
            return TargetState(t_ns, st)
        x, P = self._predict_to(t_ns)
        age = (t_ns - self.t_det) * 1e-9 if self.t_det is not None else float("inf")
        return TargetState(t_ns, st, x[P_].copy(), x[V_].copy(), float(x[YAW]), float(x[YAW_RATE]),
                           P[np.ix_(PUBLIC, PUBLIC)], age, x[A_].copy())
