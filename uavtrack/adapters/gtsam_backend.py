"""Fusion, factor-graph back end (gtsam): an incremental fixed-lag smoother over IMU, rig and odometry.

Satisfies :class:`uavtrack.fusion.contract.FusionBackend` as :class:`uavtrack.fusion.ekf.PoseEkf`
does, with the same :class:`FusionPolicy` (gating, re-anchoring, inflation) and the same IMU
integration rule (``ImuBuffer.intervals``), so the pipeline takes either (``--fusion graph``).

Graph (Forster et al., "On-manifold preintegration for real-time visual-inertial odometry",
T-RO 2017; gtsam's ``CombinedImuFactor``): a node (pose X, velocity V, bias B) at every rig frame
and at every odometry keyframe/frame that is fused; consecutive nodes are joined by a
CombinedImuFactor over the IMU samples between them (bias random walk inside); a rig pose is a
``PriorFactorPose3`` with a **Huber** robust noise model built from its covariance; an odometry
motion is a ``BetweenFactorPose3`` from the keyframe's node (same robust model, same fusion rule as
the EKF: only while the rig is lost or imprecise). ``IncrementalFixedLagSmoother`` (iSAM2 inside)
marginalises everything older than ``lag_s``: memory and time per update are bounded, whatever
the length of the log.

Rig errors (``FusionPolicy.rig_error_model``), as the EKF's: "white" fuses each rig pose as a prior
with its covariance inflated by fixed factors; "markov" adds the rig's correlated position error b
(world) as a chain of ``Point3`` variables Q(j), one per fused multi-view rig pose, joined by
first-order Gauss-Markov factors b_j = phi b_{j-1} + w (phi the EKF's decay over the time and the
distance flown between them, w ~ N(0, (1 - phi^2) Sigma_b)), the chain started afresh (a prior
N(0, Sigma_b)) where the pose rests on another camera set and continued from a prior where its last
variable leaves the window; each such pose is a factor on X(k) and Q(j), z = (R, p + b) (+) v with
v white (the split's other share, :class:`uavtrack.fusion.contract.RigErrorSplit`, estimated from
the rig's frame-to-frame motion against the preintegrated IMU's). Both factors are ``CustomFactor``
(Python callbacks: ~15 ms of the graph's time per rig frame against ~3 ms white).

Gating: before a prior or between factor is added, its Mahalanobis distance against the
IMU-predicted state (covariance: the last node's marginal plus the preintegration's) is checked
against the chi-square 99.9 % bound; NaN / non-positive-definite covariances are refused. An
``IndeterminantLinearSystemException`` (or any gtsam failure) resets the smoother from the last
good state, with a diagnostic count; iSAM2 factorises by QR (Cholesky squared the condition
number of a few milliseconds' IMU factor beside a restart's priors, and failed on every node
after a restart: see ``_init``). A marginal covariance of the newest pose that has collapsed
(an eigenvalue under ``MIN_MARGINAL_VAR``: iSAM2 returned one of 4e-20 once, on the realistic
rig's ``fov_exit`` as the rig came back after 3 s out of view, which made that estimate's NEES
1e12, with Cholesky; not seen since QR) is replaced by the previous node's, the estimate kept (``graph_marginal_collapsed``;
restarting the smoother there from the IMU's prediction left the attitude 3 deg off at 0.1 deg
sigma for the rest of the run).

Covariances: ours are over [dtheta, dp] as left perturbations in the world frame; gtsam's Pose3
tangent is [omega, v] on the right, in the body frame: ``omega = R^T dtheta``, ``v = R^T dp``
(:func:`cov_gtsam_from_world`, :func:`cov_world_from_gtsam`).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, Q, V, X
from numpy.typing import NDArray

from uavtrack.frames import make_T
from uavtrack.errors import UavtrackError
from uavtrack.frames import so3_log
from uavtrack.fusion.contract import (FusionPolicy, ImuBuffer, PolicyState, RigErrorSplit, RigErrorState, RigView,
                                      inflation_to_pass, valid_cov, valid_rig_cov)
from uavtrack.model import FusedEstimate

Array = NDArray[np.float64]
# no pose of ours is known to better than a micrometre or a microradian: a marginal under this
# (its smallest eigenvalue) is a numerical collapse, not information
MIN_MARGINAL_VAR = 1e-12


def _blk3(S_pos: Array) -> Array:
    """A (6, 6) [rotation, position] covariance with only its position block ``S_pos`` (3, 3)."""
    out = np.zeros((6, 6))
    out[3:, 3:] = S_pos
    return out


def _blk(R: Array) -> Array:
    J = np.zeros((6, 6))
    J[:3, :3] = R
    J[3:, 3:] = R
    return J


def cov_gtsam_from_world(cov: Array, R_world_body: Array) -> Array:
    """6x6 [dtheta, dp] (world, left) -> gtsam Pose3 tangent [omega, v] (body, right)."""
    J = _blk(np.asarray(R_world_body).T)
    return J @ np.asarray(cov) @ J.T


def cov_world_from_gtsam(cov: Array, R_world_body: Array) -> Array:
    J = _blk(np.asarray(R_world_body))
    return J @ np.asarray(cov) @ J.T


def pose3(T: Array) -> "gtsam.Pose3":
    return gtsam.Pose3(gtsam.Rot3(np.asarray(T[:3, :3], float)), np.asarray(T[:3, 3], float))


def T_of(p: "gtsam.Pose3") -> Array:
    return make_T(p.rotation().matrix(), p.translation())


def rig_bias_factor(kx: int, kq: int, T_z: Array, noise: "gtsam.noiseModel.Base") -> "gtsam.CustomFactor":
    """A rig pose ``T_z`` measuring the pose X(kx) and the rig's correlated position error Q(kq)
    (Point3, world): z = (R, p + b) (+) v. Error [Log(R_z^T R); R_z^T (p + b - p_z)], the first-order
    form of PriorFactorPose3's Logmap in its tangent [omega, v] (``noise`` from
    :func:`cov_gtsam_from_world` at R_z); Jacobians to first order in the residual (Pose3's
    retraction R Exp(w), p + R v)."""
    R_z, p_z = np.asarray(T_z[:3, :3], float), np.asarray(T_z[:3, 3], float)

    def err(this: "gtsam.CustomFactor", v: "gtsam.Values", H: list | None) -> Array:
        pose = v.atPose3(this.keys()[0])
        b = v.atPoint3(this.keys()[1])
        R = pose.rotation().matrix()
        e = np.concatenate([so3_log(R_z.T @ R), R_z.T @ (np.asarray(pose.translation()) + b - p_z)])
        if H is not None:
            Hx = np.zeros((6, 6))
            Hx[:3, :3] = np.eye(3)
            Hx[3:, 3:] = R_z.T @ R
            Hb = np.zeros((6, 3))
            Hb[3:, :] = R_z.T
            H[0], H[1] = Hx, Hb
        return e

    return gtsam.CustomFactor(noise, [kx, kq], err)


def gauss_markov_factor(k0: int, k1: int, phi: float, Sigma: Array) -> "gtsam.CustomFactor":
    """b1 = phi b0 + w, w ~ N(0, (1 - phi^2) Sigma): a first-order Gauss-Markov step of the rig's
    correlated error (stationary covariance ``Sigma`` (3, 3)) between Q(k0) and Q(k1)."""
    noise = gtsam.noiseModel.Gaussian.Covariance(np.asarray(Sigma, float) * max(1.0 - phi * phi, 1e-9)
                                                 + np.eye(3) * 1e-14)

    def err(this: "gtsam.CustomFactor", v: "gtsam.Values", H: list | None) -> Array:
        b0, b1 = v.atPoint3(this.keys()[0]), v.atPoint3(this.keys()[1])
        if H is not None:
            H[0], H[1] = -phi * np.eye(3), np.eye(3)
        return np.asarray(b1) - phi * np.asarray(b0)

    return gtsam.CustomFactor(noise, [k0, k1], err)


@dataclass(frozen=True)
class GraphConfig:
    """The smoother's own settings; everything the EKF shares is in :class:`FusionPolicy`."""

    lag_s: float = 1.0
    huber_k: float = 1.345


class PoseGraph:
    """Fixed-lag smoother over IMU + rig priors + odometry betweens (see module docstring);
    satisfies :class:`uavtrack.fusion.contract.FusionBackend`."""

    def __init__(self, config: GraphConfig | None = None, policy: FusionPolicy | None = None):
        self.cfg = config or GraphConfig()
        self.policy = pol = policy or FusionPolicy()
        if pol.rig_error_model == "markov" and pol.rig_markov_rotation:
            raise UavtrackError("the graph's markov model is of the position's correlated errors only "
                                "(rig_markov_rotation is the EKF's)")
        self.pol = PolicyState(pol)
        # "markov": the rig's correlated position error, a chain of Point3 variables Q(j) joined by
        # Gauss-Markov factors (the EKF's state block B_, as a graph)
        self.markov = pol.rig_error_model == "markov"
        self.rig_errors = RigErrorState(pol)  # the split, correlation time, frame interval, views' distance
        self.q: int | None = None  # the chain's latest variable Q(q)
        self.q_t: int | None = None  # its time
        self.n_q = 0  # variables made so far (keys)
        self.b_est = np.zeros(3)  # its estimate [m, world] and marginal covariance
        self.P_b = np.zeros((3, 3))
        self.Sigma_b: Array | None = None  # the correlated part's stationary covariance (3, 3)
        self._view_key: tuple | None = None
        # (t_ns, the state's pose after the last modelled rig pose, that pose and its raw covariance)
        self._motion_from: tuple[int, Array, Array, Array] | None = None
        n = pol.imu_noise  # continuous-time densities, as the EKF's
        p = gtsam.PreintegrationCombinedParams.MakeSharedU(9.80665)
        p.setAccelerometerCovariance(np.eye(3) * n.accel**2)
        p.setGyroscopeCovariance(np.eye(3) * n.gyro**2)
        p.setIntegrationCovariance(np.eye(3) * 1e-10)
        p.setBiasAccCovariance(np.eye(3) * n.accel_walk**2)
        p.setBiasOmegaCovariance(np.eye(3) * n.gyro_walk**2)
        self.params = p
        self.imu = ImuBuffer()
        self.counts: Counter[str] = Counter()
        self.smoother: gtsam.IncrementalFixedLagSmoother | None = None
        self.k = -1  # latest node index
        self.node_t: dict[int, int] = {}  # node -> t_ns
        self.t_ns: int | None = None  # time of the latest node
        self.nav: gtsam.NavState | None = None
        self.bias = gtsam.imuBias.ConstantBias()
        self.P_pose: Array = np.eye(6)  # marginal of the latest pose, gtsam tangent
        self.P_vel: Array = np.eye(3)
        self.clone_k: int | None = None
        # nodes of the current keyframe's span with their measured T_kf_node (and its covariance):
        # a motion is tied to the most recent of them still inside the smoother's window
        self.kf_meas: dict[int, tuple[Array, Array]] = {}
        self.clone_t: int | None = None

    @property
    def initialised(self) -> bool:
        return self.smoother is not None and self.nav is not None

    # -- inputs ---------------------------------------------------------------------------------
    def add_imu(self, t_ns: int, gyro: Array, accel: Array) -> None:
        self.imu.add(t_ns, gyro, accel, self.counts)

    def _preintegrated(self, t_ns: int, consume: bool) -> "gtsam.PreintegratedCombinedMeasurements":
        """IMU from the latest node's time to ``t_ns`` (``consume``: the samples leave the buffer)."""
        assert self.t_ns is not None
        pim = gtsam.PreintegratedCombinedMeasurements(self.params, self.bias)
        steps, _ = self.imu.intervals(self.t_ns, t_ns, consume)
        for gyro, accel, dt in steps:
            pim.integrateMeasurement(accel, gyro, dt)
        return pim

    def _robust(self, cov_g: Array) -> "gtsam.noiseModel.Base":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(self.cfg.huber_k),
                                              gtsam.noiseModel.Gaussian.Covariance(cov_g))

    def _init(self, t_ns: int, T: Array, cov: Array, v: Array | None = None, P_v: Array | None = None,
              Sigma_p: Array | None = None) -> None:
        """Start (again) on the pose ``T`` with covariance ``cov``; with ``Sigma_p`` (3, 3) ("markov":
        ``cov`` the pose's white part) the pose is X = z - b - v with the chain's first variable b
        ~ N(0, Sigma_p): the start's error correlated with the next poses' as theirs are."""
        c = self.policy
        v0 = np.zeros(3) if v is None else np.asarray(v, float)
        v_noise = (gtsam.noiseModel.Isotropic.Sigma(3, c.init_velocity_sigma) if P_v is None
                   else gtsam.noiseModel.Gaussian.Covariance(np.asarray(P_v) + np.eye(3) * 1e-8))
        params = gtsam.ISAM2Params()
        # QR, not the default Cholesky: the IMU factors over a few milliseconds (unsynchronised
        # cameras' frame sets 5 ms apart) carry information ~1e11 beside priors of ~1e4, and
        # Cholesky on the normal equations (the condition number squared) declared such systems
        # indeterminate: a restarted smoother failed at every node after (219 resets, fused 542 mm
        # RMSE on the unsynchronised rig's fov_exit; 4.9 mm with QR, lab.toml's figures unchanged
        # to the micrometre, the median update 0.9 -> 1.1 ms on fov_exit)
        params.setFactorization("QR")
        self.smoother = gtsam.IncrementalFixedLagSmoother(self.cfg.lag_s, params)
        self.k = 0
        self.t_ns = t_ns
        self.node_t = {0: t_ns}
        self.clone_k = self.clone_t = None
        self.kf_meas = {}
        self.q = self.q_t = None  # the rig's correlated error starts afresh at the next modelled pose
        self._motion_from = None
        P = cov_gtsam_from_world(cov, T[:3, :3])
        graph = gtsam.NonlinearFactorGraph()
        vals = gtsam.Values()
        stamps = {X(0): t_ns, V(0): t_ns, B(0): t_ns}
        if Sigma_p is None:
            graph.add(gtsam.PriorFactorPose3(X(0), pose3(T), gtsam.noiseModel.Gaussian.Covariance(P)))
        else:
            j = self.n_q
            self.n_q += 1
            graph.add(rig_bias_factor(X(0), Q(j), T, gtsam.noiseModel.Gaussian.Covariance(P)))
            graph.add(gtsam.PriorFactorPoint3(Q(j), np.zeros(3), gtsam.noiseModel.Gaussian.Covariance(
                Sigma_p + np.eye(3) * 1e-14)))
            vals.insert(Q(j), np.zeros(3))
            stamps[Q(j)] = t_ns
            self.q, self.q_t, self.Sigma_b = j, t_ns, Sigma_p
            self.counts["rig_views_changed"] += 1
        graph.add(gtsam.PriorFactorVector(V(0), v0, v_noise))
        graph.add(gtsam.PriorFactorConstantBias(B(0), self.bias, gtsam.noiseModel.Diagonal.Sigmas(
            np.r_[[c.init_accel_bias_sigma] * 3, [c.init_gyro_bias_sigma] * 3])))
        vals.insert(X(0), pose3(T))
        vals.insert(V(0), v0)
        vals.insert(B(0), self.bias)
        if not self._update(graph, vals, stamps):
            self.smoother = self.nav = None  # start again at the next rig pose
            return
        self.imu.drop_through(t_ns)

    def _update(self, graph, vals, stamps: dict[int, int]) -> bool:
        assert self.smoother is not None
        ts = gtsam.FixedLagSmootherKeyTimestampMap()
        for key, t in stamps.items():
            ts.insert((key, t * 1e-9))
        try:
            self.smoother.update(graph, vals, ts)
            est = self.smoother.calculateEstimate()
            pose = est.atPose3(X(self.k))
            vel = est.atVector(V(self.k))
            self.bias = est.atConstantBias(B(self.k))
            self.nav = gtsam.NavState(pose, vel)
            P_pose = np.asarray(self.smoother.marginalCovariance(X(self.k)), float)
            if np.all(np.isfinite(P_pose)) and np.linalg.eigvalsh(0.5 * (P_pose + P_pose.T)).min() >= MIN_MARGINAL_VAR:
                self.P_pose = P_pose
            else:  # the estimate stands; the previous node's marginal stands in for the collapsed one
                self.counts["graph_marginal_collapsed"] += 1
            self.P_vel = self.smoother.marginalCovariance(V(self.k))
            if self.q is not None and Q(self.q) in stamps:  # the rig's correlated error just added
                self.b_est = np.asarray(est.atPoint3(Q(self.q)), float)
                self.P_b = np.asarray(self.smoother.marginalCovariance(Q(self.q)), float)
        except RuntimeError as e:  # IndeterminantLinearSystemException and friends
            self.counts["graph_reset"] += 1
            self.counts[f"graph_error:{type(e).__name__}"] += 1
            return False
        return True

    def _reset(self, nav: "gtsam.NavState", t_ns: int, P_pose: Array) -> None:
        """Restart the smoother from the last good state carried to ``t_ns`` (pose with its
        marginal, velocity, bias)."""
        T = T_of(nav.pose())
        cov = cov_world_from_gtsam(P_pose + np.eye(6) * 1e-10, T[:3, :3])
        v = np.asarray(nav.velocity())
        self._init(t_ns, T, cov, v, np.asarray(self.P_vel) + np.eye(3) * 1e-4)

    def _new_node(self, t_ns: int) -> tuple[int, "gtsam.PreintegratedCombinedMeasurements", gtsam.NavState]:
        pim = self._preintegrated(t_ns, consume=True)
        assert self.nav is not None
        pred = pim.predict(self.nav, self.bias)
        return self.k + 1, pim, pred

    def _add_node(self, t_ns: int, pim, pred: gtsam.NavState, extra: list,
                  extra_points: dict[int, Array] | None = None) -> bool:
        k = self.k + 1
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), pim))
        for f in extra:
            graph.add(f)
        vals = gtsam.Values()
        vals.insert(X(k), pred.pose())
        vals.insert(V(k), pred.velocity())
        vals.insert(B(k), self.bias)
        stamps = {X(k): t_ns, V(k): t_ns, B(k): t_ns}
        for key, val in (extra_points or {}).items():
            vals.insert(key, np.asarray(val, float))
            stamps[key] = t_ns
        P_prev = self.P_pose + pim.preintMeasCov()[:6, :6]
        self.k = k
        self.t_ns = t_ns
        self.node_t[k] = t_ns
        ok = self._update(graph, vals, stamps)
        if not ok:
            self._reset(pred, t_ns, P_prev)
        for old in [n for n in self.node_t if self.node_t[n] < t_ns - self.cfg.lag_s * 1e9 * 0.9]:
            del self.node_t[old]
        return ok

    def _gate(self, r: Array, S: Array, prefix: str) -> bool:
        try:
            d2 = float(r @ np.linalg.solve(S, r))
        except np.linalg.LinAlgError:
            self.counts[prefix + "singular"] += 1
            return False
        if not np.isfinite(d2) or d2 > self.policy.gate_chi2:
            self.counts[prefix + "gated"] += 1
            return False
        return True

    def update_pose(self, t_ns: int, T_world_body: Array, cov: Array, corr_frames: float = 1.0,
                    view: RigView | None = None) -> str:
        T, cov = np.asarray(T_world_body, float), np.asarray(cov, float)
        modelled = self.rig_errors.modelled(view)
        if not (np.all(np.isfinite(T)) and valid_rig_cov(cov, modelled)):
            self.counts["invalid"] += 1
            return "invalid"
        Sigma_p: Array | None = None
        if modelled:
            m = self._motion_from
            interval = (t_ns - m[0]) * 1e-9 if m is not None and 0 < t_ns - m[0] < 2e8 else None
            cov_in, Sigma_b6 = self.rig_errors.observe(cov, corr_frames, view, interval)
            Sigma_p = Sigma_b6[3:, 3:]
        else:
            cov_in = self.pol.rig_cov(cov, corr_frames)
        if self.smoother is None:
            self._init(t_ns, T, cov_in, Sigma_p=Sigma_p)
            self.pol.started(t_ns)
            self._view_key = None if view is None else (view.cameras, view.mode)
            if Sigma_p is not None and self.smoother is not None:
                self._motion_from = (t_ns, T_of(self.nav.pose()), T, np.asarray(cov, float))
            return "init"
        assert self.t_ns is not None
        if t_ns <= self.t_ns:
            self.counts["late"] += 1
            return "late"
        k, pim, pred = self._new_node(t_ns)
        cov_g = cov_gtsam_from_world(cov_in, T[:3, :3])
        # innovation in the predicted pose's tangent
        r = gtsam.Pose3.Logmap(pred.pose().between(pose3(T)))
        S = self.P_pose + pim.preintMeasCov()[:6, :6] + cov_g
        chain: tuple | None = None  # ("new" | "step", phi, the bias predicted, its covariance)
        if modelled and Sigma_p is not None:
            chain = self._chain_step(t_ns, view, Sigma_p, np.asarray(pred.velocity(), float))
            _, _, b_pred, P_bpred = chain
            R_p = pred.pose().rotation().matrix()
            r = r - np.r_[np.zeros(3), R_p.T @ b_pred]
            S = S + _blk3(R_p.T @ P_bpred @ R_p)
            if chain[0] == "step":
                self._motion_sample(t_ns, T, cov, pim, pred, chain[1])
        status = "ok" if self._gate(r, S, "") else "gated"
        if status == "gated" and self.pol.rig_outcome(t_ns, status, cov):
            # we are the one that is wrong: restart on the rig pose, keeping velocity and biases
            self.counts["reanchored"] += 1
            self.t_ns = t_ns
            P_v = np.asarray(self.P_vel) + np.eye(3) * 0.1**2
            self._init(t_ns, T, cov_in, np.asarray(pred.velocity()), P_v, Sigma_p)
            self.pol.started(t_ns)
            return "reanchored"
        points: dict[int, Array] = {}
        if status == "ok" and chain is not None:
            kind, phi, b_pred, _ = chain
            j = self.n_q
            self.n_q += 1
            extra = [rig_bias_factor(X(k), Q(j), T, self._robust(cov_g))]
            if kind == "new":  # another bias, independent of the last: its stationary prior
                extra.append(gtsam.PriorFactorPoint3(Q(j), np.zeros(3), gtsam.noiseModel.Gaussian.Covariance(
                    Sigma_p + np.eye(3) * 1e-14)))
                self.counts["rig_views_changed"] += 1
            elif self.q is not None:
                extra.append(gauss_markov_factor(Q(self.q), Q(j), phi, Sigma_p))
            else:  # the chain's last variable left the window: its estimate carried as a prior
                extra.append(gtsam.PriorFactorPoint3(Q(j), b_pred, gtsam.noiseModel.Gaussian.Covariance(
                    chain[3] + np.eye(3) * 1e-14)))
            points[Q(j)] = b_pred
            self.q, self.q_t, self.Sigma_b = j, t_ns, Sigma_p
        elif status == "ok":
            extra = [gtsam.PriorFactorPose3(X(k), pose3(T), self._robust(cov_g))]
        else:
            extra = []
        if not self._add_node(t_ns, pim, pred, extra, points):
            return "reset"
        if self.markov:  # a PnP pose's views too: the next multi-view pose starts a new chain (as the EKF)
            self._view_key = None if view is None else (view.cameras, view.mode)
        if status == "ok":
            self.counts["updates"] += 1
            self.pol.rig_outcome(t_ns, status, cov)
            self._motion_from = ((t_ns, T_of(self.nav.pose()), T, np.asarray(cov, float)) if modelled and self.nav
                                 is not None else None)
        return status

    @property
    def split(self) -> RigErrorSplit:
        return self.rig_errors.split

    def _chain_step(self, t_ns: int, view: RigView | None, Sigma_p: Array, v: Array) -> tuple:
        """The rig's correlated error at ``t_ns``: ("new", 0, zero, Sigma_p) where the pose rests on
        other views than the last (or no chain yet), else ("step", phi, phi b, phi^2 P_b + (1 - phi^2)
        Sigma_p) with phi the decay since the chain's last variable: exp(-(dt / tau + |v| dt / L))
        (the EKF's rates: ``tau`` the policy's rig_bias_tau_s or the tracker's correlation time,
        ``L`` its view angle times the pose's distance to its cameras)."""
        key = None if view is None else (view.cameras, view.mode)
        if self.q_t is None or (key is not None and self._view_key is not None and key != self._view_key):
            self.q = self.q_t = None
            return ("new", 0.0, np.zeros(3), Sigma_p)
        dt = (t_ns - self.q_t) * 1e-9
        L = self.rig_errors.length()
        rate = dt / self.rig_errors.time_constant() + (float(np.linalg.norm(v)) * dt / L if L else 0.0)
        phi = float(np.exp(-rate))
        if self.q is not None and self.q_t < t_ns - self.cfg.lag_s * 1e9 * 0.9:
            self.q = None  # its variable is leaving the smoother's window: continue from a prior
        return ("step", phi, phi * self.b_est, phi * phi * self.P_b + (1.0 - phi * phi) * Sigma_p)

    def _motion_sample(self, t_ns: int, T_z: Array, cov: Array, pim, pred: "gtsam.NavState", phi: float) -> None:
        """Feed :class:`RigErrorSplit` the rig's motion since its previous pose minus the motion the
        IMU predicts over it (as the EKF does), the prediction's covariance from the
        preintegration's and the velocity's."""
        m = self._motion_from
        if m is None or self.policy.rig_white_share is not None:
            return
        t0, T_x0, T_z0, C0 = m
        dt = (t_ns - t0) * 1e-9
        if not 0.0 < dt <= 0.1:
            return
        T_p = T_of(pred.pose())
        d = np.concatenate([so3_log(T_z[:3, :3] @ T_z0[:3, :3].T) - so3_log(T_p[:3, :3] @ T_x0[:3, :3].T),
                            (T_z[:3, 3] - T_z0[:3, 3]) - (T_p[:3, 3] - T_x0[:3, 3])])
        C_pim = cov_world_from_gtsam(np.asarray(pim.preintMeasCov())[:6, :6], T_x0[:3, :3])
        Q_m = C_pim.copy()
        Q_m[3:, 3:] += np.asarray(self.P_vel) * dt * dt
        if self.Sigma_b is not None:  # the correlated part's own change over dt
            Q_m[3:, 3:] += 2.0 * (1.0 - phi) * self.Sigma_b
        self.split.add(d, C0 + cov, Q_m)

    def clone_at(self, t_ns: int) -> bool:
        """Make a node at an odometry keyframe time (the anchor of its between factors)."""
        if self.smoother is None or self.t_ns is None or t_ns < self.t_ns:
            self.counts["clone_late"] += 1
            self.clone_k = None
            return False
        if t_ns > self.t_ns:
            _, pim, pred = self._new_node(t_ns)
            if not self._add_node(t_ns, pim, pred, []):
                return False
        self.clone_k, self.clone_t = self.k, t_ns
        self.kf_meas = {self.k: (np.eye(4), np.zeros((6, 6)))}
        return True

    def update_relative(self, t0_ns: int, t1_ns: int, T_b0_b1: Array, cov_b0: Array) -> str:
        T_rel, cov = np.asarray(T_b0_b1, float), np.asarray(cov_b0, float)
        if not (np.all(np.isfinite(T_rel)) and valid_cov(cov)):
            self.counts["odom_invalid"] += 1
            return "invalid"
        anchors = [n for n in self.kf_meas if n in self.node_t]
        if self.smoother is None or self.clone_k is None or self.clone_t != t0_ns or not anchors:
            self.counts["odom_no_clone"] += 1
            return "no_clone"
        assert self.t_ns is not None
        if t1_ns <= self.t_ns:
            self.counts["odom_late"] += 1
            return "late"
        if self.pol.odometry_redundant(t1_ns):
            self.counts["odom_rig_present"] += 1
            return "rig"
        a = max(anchors)  # the keyframe's own node while it is in the window, else the latest fused one
        T_kf_a, _ = self.kf_meas[a]
        T_a_1 = np.linalg.inv(T_kf_a) @ T_rel  # motion from the anchor to now
        R_a = T_kf_a[:3, :3].T  # our covariance is in b0 axes: rotate it into the anchor's
        cov_a = _blk(R_a) @ cov @ _blk(R_a).T
        k, pim, pred = self._new_node(t1_ns)
        cov_g = cov_gtsam_from_world(cov_a * self.policy.odom_cov_inflation, T_a_1[:3, :3])
        est = self.smoother.calculateEstimate()
        T0 = est.atPose3(X(a))
        r = gtsam.Pose3.Logmap(T0.between(pred.pose()).between(pose3(T_a_1)))
        S = self.P_pose + self.smoother.marginalCovariance(X(a)) + pim.preintMeasCov()[:6, :6] + cov_g
        extra = []
        status = "gated"
        if self._gate(r, S, "odom_"):
            extra.append(gtsam.BetweenFactorPose3(X(a), X(k), pose3(T_a_1), self._robust(cov_g)))
            status = "ok"
        elif self.pol.odom_outcome("gated"):  # the only aid, gated again and again: fused inflated
            kk = inflation_to_pass(r, S, cov_g, self.policy.gate_chi2)
            # Gaussian: the inflation already is the outlier model (a Huber kernel would discount it again)
            extra.append(gtsam.BetweenFactorPose3(X(a), X(k), pose3(T_a_1), gtsam.noiseModel.Gaussian.Covariance(cov_g * kk)))
            status = "inflated"
            self.counts["odom_inflated_updates"] += 1
        if not self._add_node(t1_ns, pim, pred, extra):
            return "reset"
        if status in ("ok", "inflated"):
            self.pol.odom_outcome(status)
            if status == "ok":  # an inflated motion is no anchor: the next one re-asserts the keyframe's
                self.kf_meas[k] = (T_rel, cov)
            self.counts["odom_updates"] += 1
            self.pol.last_odom_ns = t1_ns
        return status

    # -- output ---------------------------------------------------------------------------------
    def predict(self, t_ns: int) -> FusedEstimate:
        """The smoothed state at the latest node, carried with the buffered IMU to ``t_ns`` (the
        smoother is not changed); invalid before initialisation."""
        if self.smoother is None or self.nav is None or self.t_ns is None:
            return FusedEstimate(t_ns, "fused", False, mode="uninitialised")
        nav, P = self.nav, self.P_pose
        if t_ns > self.t_ns:
            pim = self._preintegrated(t_ns, consume=False)
            nav = pim.predict(nav, self.bias)
            P = P + pim.preintMeasCov()[:6, :6]
        T = T_of(nav.pose())
        return FusedEstimate(t_ns, "fused", True, T, cov_world_from_gtsam(P, T[:3, :3]), "graph",
                             velocity=np.asarray(nav.velocity(), float).copy(),
                             velocity_cov=np.asarray(self.P_vel, float).copy(),
                             accel_bias=np.asarray(self.bias.accelerometer(), float).copy(),
                             gyro_bias=np.asarray(self.bias.gyroscope(), float).copy(),
                             sources=self.pol.sources(t_ns), resets=self.counts["reanchored"] + self.counts["graph_reset"])
