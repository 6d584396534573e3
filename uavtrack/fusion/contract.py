"""The fusion back ends' contract: one protocol, one policy, one IMU integration rule.

Both back ends (:class:`uavtrack.fusion.ekf.PoseEkf`, filterpy; :class:`uavtrack.adapters.gtsam_backend.PoseGraph`,
gtsam) satisfy :class:`FusionBackend` and take their gating, re-anchoring and covariance
inflation from one :class:`FusionPolicy`, applied through :class:`PolicyState`. The IMU between
two times is integrated by one rule, :meth:`ImuBuffer.intervals` (midpoint of consecutive samples,
the latest sample held over a remainder).

What the contract promises, and what later inputs rely on:

- **Every measurement at its own time.** ``update_pose`` and ``update_relative`` take the stamp of
  the exposure they come from, not of a frame set; anything at or after the back end's time
  (``t_ns``) is applied after integrating the buffered IMU up to it, anything older is refused
  as ``"late"`` and counted. A measurement source that is not synchronised with the others (one
  camera's observation) is therefore one more stamped call, not a new rule.
- **Reading is free of side effects.** :meth:`FusionBackend.predict` returns the state carried to a
  time with the buffered IMU and changes nothing: asking twice, or asking and then updating,
  gives the same result as not asking.
- **Covariances in one tangent.** Pose covariances in and out are 6x6 over [dtheta, dp] (world
  axes, left perturbation; docs/frames.md), so the back ends' outputs can be scored by NEES
  against truth (tests/test_fusion_contract.py does, for both).
- **Extra states** (camera extrinsics, a moving target) extend a back end's state and add their
  own ``update_*`` calls; they report through :class:`uavtrack.model.FusedEstimate` without changing
  the calls above.
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from uavtrack.core.eskf import ImuNoise
from uavtrack.errors import UavtrackError
from uavtrack.model import FusedEstimate

Array = NDArray[np.float64]
CHI2_6_999 = 22.458  # chi-square, 6 dof, 99.9 %

# Statuses an update returns: "init" (first pose started the state), "ok", "gated" (outside the
# chi-square gate), "late" (older than the state), "invalid" (NaN or not positive definite),
# "reanchored" (restarted on a consistently disagreeing precise rig pose), "reset" (the solver
# failed and restarted from its last good state), "rig" (odometry not fused: the rig is present),
# "no_clone" (odometry without its keyframe's clone), "inflated" (an odometry motion fused with its
# covariance scaled up after a run of gated ones: FusionPolicy).


@dataclass(frozen=True)
class FusionPolicy:
    """The rules both back ends follow (one config, read by both).

    Rig errors are correlated over many frames (the background under each marker changes slowly,
    highlights and chroma subsampling bias the centroids alike from frame to frame), so a filter
    that treats them as white averages them too optimistically: each rig covariance is inflated
    before fusing, by fixed factors (``rig_cov_inflation``, the rotation block by its own; the
    default), or, with ``rig_cov_inflation = None``, by the correlation time [frames] the tracker
    measures in its residuals (``corr_frames`` of :meth:`FusionBackend.update_pose`,
    :class:`uavtrack.core.noise.ResidualCorrelation`). Measured (``python -m benchmarks.fusion
    --rig-inflation measured``): the residuals' correlation time (12-30 frames on lab.toml) is far
    shorter than the rig's attitude errors', which are biases the pose absorbs: with it the fused
    rotation NEES is 5-12 on lab.toml against 1.4-4.3 with the fixed factors, and the fused hover
    and cruise positions 5 % worse, so the fixed factors stay the default. ``rig_error_model =
    "markov"`` (both back ends: the EKF's state block, the graph's chain of Point3 variables) models
    the position's correlated part instead: a Gauss-Markov process that
    decorrelates as the views change, over the distance flown (``rig_bias_view_angle`` times the
    pose's distance to its cameras, or ``rig_bias_length_m``) and slowly with time
    (``rig_bias_tau_s``; None: the residuals' correlation time), restarted when the pose rests on
    another set of cameras (:class:`RigView`), its share of the rig's covariance estimated online
    (:class:`RigErrorSplit`, or fixed by ``rig_white_share``); one-camera PnP poses stay white with
    the fixed factors; ``rig_markov_rotation`` puts the rotation's correlated part in the state too
    (EKF only; measured worse on the realistic rig). Measured against the fixed factors in the README's known
    gaps: not the default. Successive keyframe -> frame
    odometry motions share their keyframe's tracks, hence their own factor. The odometry is fused
    only while no precise rig pose (position sigma <= ``precise_rig_sigma``) is younger than
    ``odom_gap_s``: with the rig present, the odometry's scale *is* the rig's height. After
    ``reanchor_after`` consecutive gated precise rig poses the state restarts on the rig. Outside the
    rig's view the odometry is the only aid: after ``odom_inflate_after`` consecutive gated motions
    the next ones are fused with their covariance scaled until the innovation sits at half the gate
    (status "inflated", counted), since refusing every motion leaves the state on the IMU alone and
    it diverges (seen following a car out of the rig: 30 s of gated motions, tens of metres off)."""

    imu_noise: ImuNoise = ImuNoise(accel=3e-3, gyro=3e-4, accel_walk=3e-4, gyro_walk=3e-5)
    init_velocity_sigma: float = 0.5  # [m/s]
    init_accel_bias_sigma: float = 0.1  # [m/s^2]
    init_gyro_bias_sigma: float = 0.01  # [rad/s]
    gate_chi2: float = CHI2_6_999
    rig_cov_inflation: float | None = 5.0  # None: the measured correlation time (corr_frames)
    rig_cov_inflation_rot: float | None = 100.0  # None: as the position's
    # "white": rig errors fused as white, with the inflation above; "markov": a correlated part in
    # the state (first-order Gauss-Markov over time and distance flown) plus a white part, their
    # split estimated from the rig poses' frame-to-frame scatter (:class:`RigErrorSplit`)
    rig_error_model: str = "white"
    rig_bias_tau_s: float | None = 60.0  # the time term [s] (None: the tracker's measured correlation time, corr_frames)
    rig_white_share: float | None = None  # None: estimated online
    rig_bias_length_m: float | None = None  # also decorrelating over this distance flown [m]
    # ... or over this change of view angle [rad]: the distance flown over the pose's distance to its
    # cameras (RigView.distance_m; used where given and rig_bias_length_m is None)
    rig_bias_view_angle: float = 0.17
    rig_markov_rotation: bool = False  # the rotation's correlated part in the state too (else: white, inflated)
    odom_cov_inflation: float = 10.0
    odom_gap_s: float = 0.1
    precise_rig_sigma: float = 0.005  # [m]
    reanchor_after: int = 15
    odom_inflate_after: int = 3
    sources_window_s: float = 0.1  # an input counts as a recent source this long after it corrected the state

    def __post_init__(self) -> None:
        if self.rig_error_model not in RIG_ERROR_MODELS:  # one line (UavtrackError), where the policy is made
            raise UavtrackError(f"unknown rig_error_model {self.rig_error_model!r} ({', '.join(RIG_ERROR_MODELS)})")


RIG_ERROR_MODELS = ("white", "markov")




@dataclass(frozen=True)
class RigView:
    """What a rig pose rests on, for a model of its correlated errors: the cameras used and how
    (``mode``), and the mean distance [m] from the body to those cameras. The pose's centroid biases
    belong to these views: another set of views is another bias."""

    cameras: tuple[str, ...]
    mode: str
    distance_m: float


@runtime_checkable
class FusionBackend(Protocol):
    """A fusion back end over IMU, rig poses and odometry motions (see the module docstring).

    All times are integer ns; poses ``T_world_body`` (4, 4); covariances 6x6 over [dtheta, dp]."""

    counts: Counter[str]
    t_ns: int | None  # time of the latest state (None before the first pose)

    @property
    def initialised(self) -> bool: ...

    def add_imu(self, t_ns: int, gyro: Array, accel: Array) -> None:
        """Buffer one IMU sample (body rate (3,) rad/s, specific force (3,) m/s^2); NaN and
        out-of-order samples are counted and dropped."""

    def update_pose(self, t_ns: int, T_world_body: Array, cov: Array, corr_frames: float = 1.0,
                    view: RigView | None = None) -> str:
        """A rig pose measured at ``t_ns`` (its exposure time); ``corr_frames``: the correlation time
        of its errors in frames (the tracker's ``diag["error_corr_frames"]``); ``view``: the views it
        rests on (a back end that models correlated errors uses it; others ignore it). Returns a
        status (see above)."""

    def clone_at(self, t_ns: int) -> bool:
        """Keep the pose at ``t_ns`` (an odometry keyframe's time) as the anchor of later motions."""

    def update_relative(self, t0_ns: int, t1_ns: int, T_b0_b1: Array, cov_b0: Array) -> str:
        """The body at t1 in the body frame at t0 (a keyframe cloned by :meth:`clone_at`), cov over
        [dtheta, dp] in b0 axes. Returns a status."""

    def predict(self, t_ns: int) -> FusedEstimate:
        """The state carried to ``t_ns`` with the buffered IMU, without changing the back end;
        ``valid`` is False before initialisation."""


def inflation_to_pass(r: Array, S: Array, R: Array, gate_chi2: float) -> float:
    """The factor k >= 1 on the measurement covariance ``R`` that brings the innovation ``r`` (with
    its covariance ``S``, which includes ``R``) to half the gate, r^T (S + (k - 1) R)^-1 r =
    gate / 2 (bisection on log k; the distance falls monotonically in k)."""
    target = 0.5 * gate_chi2

    def d2(k: float) -> float:
        return float(r @ np.linalg.solve(S + (k - 1.0) * R, r))

    if d2(1.0) <= target:
        return 1.0
    lo, hi = 0.0, 1.0
    while d2(10.0**hi) > target and hi < 12:
        lo, hi = hi, hi + 2.0
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if d2(10.0**mid) > target else (lo, mid)
    return float(10.0**hi)


def inflate(cov: Array, k_pos: float, k_rot: float | None = None) -> Array:
    """Scale a [dtheta, dp] covariance: rotation block by ``k_rot`` (default ``k_pos``), position by
    ``k_pos``, cross terms by their geometric mean (the correlation is kept)."""
    kr = k_pos if k_rot is None else k_rot
    d = np.sqrt(np.r_[[kr] * 3, [k_pos] * 3])
    return np.asarray(cov) * np.outer(d, d)


UNOBSERVED_REL = 1e-10  # a pose covariance's eigenvalue this far under its largest: a motion its fit did not observe
UNOBSERVED_VAR = 1.0  # the variance such a motion is fused with [its mixed units, rad^2 where it is a turn]


def unobserved_motions(cov: Array) -> Array:
    """The motions ([dtheta, dp] unit vectors, (6, k)) a pose covariance gives (numerically) zero
    variance: the rig's fit reports the pseudo-inverse of its information, which is rank 5 for a
    pose on two markers (the turn about the line through them, with the position that turn moves,
    is not observed; the tracker takes it from its prediction), so there the pseudo-inverse's zero
    means *unknown*, not exact."""
    c = 0.5 * (np.asarray(cov, float) + np.asarray(cov, float).T)
    w, V = np.linalg.eigh(c)
    return V[:, w < UNOBSERVED_REL * max(float(w.max()), 1e-300)]


def inflate_observed(cov: Array, k_pos: float, k_rot: float | None = None) -> Array:
    """:func:`inflate` for a covariance with unobserved motions (:func:`unobserved_motions`): the
    information of the observed ones inflated (scaled by the factors' inverse square roots), with
    none along the unobserved motions themselves (the projection keeps the per-block factors from
    turning them: a rotation x100 beside a position x5 turns a null vector [a, b] into [10 a,
    sqrt(5) b]), which are fused with :data:`UNOBSERVED_VAR`. Without unobserved motions, exactly
    :func:`inflate`."""
    N = unobserved_motions(cov)
    if N.shape[1] == 0:
        return inflate(cov, k_pos, k_rot)
    c = 0.5 * (np.asarray(cov, float) + np.asarray(cov, float).T)
    Q = np.eye(6) - N @ N.T
    info = np.linalg.pinv(Q @ c @ Q, rcond=UNOBSERVED_REL, hermitian=True)
    kr = k_pos if k_rot is None else k_rot
    d = 1.0 / np.sqrt(np.r_[[kr] * 3, [k_pos] * 3])
    info = Q @ (info * np.outer(d, d)) @ Q
    out = np.linalg.pinv(info, rcond=UNOBSERVED_REL, hermitian=True) + UNOBSERVED_VAR * (N @ N.T)
    return 0.5 * (out + out.T)


def valid_pose_cov(cov: Array) -> bool:
    """Finite, symmetric and positive semi-definite up to round-off, with some variance: a rig pose
    covariance the fusion can take (:func:`inflate_observed` gives its unobserved motions their
    variance)."""
    c = np.asarray(cov, float)
    if c.shape != (6, 6) or not np.all(np.isfinite(c)) or not np.allclose(c, c.T, rtol=1e-6, atol=1e-18):
        return False
    w = np.linalg.eigvalsh(0.5 * (c + c.T))
    return bool(w.max() > 0 and w.min() >= -UNOBSERVED_REL * w.max())


def valid_rig_cov(cov: Array, modelled: bool) -> bool:
    """Whether a rig pose's covariance can be fused: with the correlated-error model
    (``modelled``) only a full-rank one (:func:`valid_cov`); white, also one with unobserved
    motions (:func:`valid_pose_cov`; :func:`inflate_observed` fuses it without them)."""
    return valid_cov(cov) if modelled else valid_pose_cov(cov)


def is_precise(cov: Array, sigma_max: float) -> bool:
    """A pose covariance ([dtheta, dp]) whose worst position sigma is within ``sigma_max`` [m]."""
    return bool(np.sqrt(np.max(np.diag(cov)[3:])) <= sigma_max)


def valid_cov(cov: Array) -> bool:
    """Finite and positive definite."""
    if not np.all(np.isfinite(cov)):
        return False
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        return False
    return True


ImuInterval = tuple[Array, Array, float]  # (gyro, accel, dt [s]) held over one interval


@dataclass
class ImuBuffer:
    """IMU samples not yet integrated, and the one integration rule both back ends use.

    A sample is the rate and force at its stamp; over the interval between two samples the back
    ends integrate their mean (midpoint rule), and past the newest sample the newest value is
    held. Every part of an interval takes the same mean, however the measurements' times split
    it, so that the integral over the interval does not depend on them (holding the earlier
    sample over the part before a split, as this did, counted a touchdown's one-sample impulse
    up to twice: 1.4x measured in the closed loop, a fused height 8 mm off on the pad). ``last``
    is the latest sample at or before the integrated time."""

    samples: deque[tuple[int, Array, Array]] = field(default_factory=deque)
    last: tuple[Array, Array] | None = None

    def add(self, t_ns: int, gyro: Array, accel: Array, counts: Counter[str]) -> None:
        g, a = np.asarray(gyro, float), np.asarray(accel, float)
        if not (np.all(np.isfinite(g)) and np.all(np.isfinite(a))):
            counts["imu_nan"] += 1
            return
        if self.samples and t_ns <= self.samples[-1][0]:
            counts["imu_out_of_order"] += 1
            return
        self.samples.append((t_ns, g, a))

    def intervals(self, t_from: int, t_to: int, consume: bool) -> tuple[list[ImuInterval], int]:
        """The intervals from ``t_from`` to ``t_to`` [ns] and the time they reach (``t_to``, or the
        newest sample's time when no sample precedes the remainder). ``consume``: drop the samples
        up to ``t_to`` (the integrated time moves there); otherwise the buffer is unchanged."""
        out: list[ImuInterval] = []
        t, last, n = t_from, self.last, 0
        nxt: tuple[Array, Array] | None = None  # the first sample after t_to, when it has come
        for ts, g, a in self.samples:
            if ts > t_to:
                nxt = (g, a)
                break
            n += 1
            if ts <= t:
                last = (g, a)
                continue
            if last is not None:
                out.append((0.5 * (g + last[0]), 0.5 * (a + last[1]), (ts - t) * 1e-9))
            else:
                out.append((g, a, (ts - t) * 1e-9))
            t, last = ts, (g, a)
        if t_to > t and last is not None:
            if nxt is not None:  # part of an interval whose end has come: its mean
                out.append((0.5 * (last[0] + nxt[0]), 0.5 * (last[1] + nxt[1]), (t_to - t) * 1e-9))
            else:  # past the newest sample: held
                out.append((last[0], last[1], (t_to - t) * 1e-9))
            t = t_to
        if consume:
            for _ in range(n):
                self.samples.popleft()
            self.last = last
        return out, t

    def drop_through(self, t_ns: int) -> None:
        """Discard the samples up to ``t_ns`` (before a state exists they are of no use)."""
        while self.samples and self.samples[0][0] <= t_ns:
            self.last = self.samples.popleft()[1:]


@dataclass
class RigErrorSplit:
    """Online split of the rig's pose error covariance ``C`` (the tracker's, per frame) into a white
    part ``w C`` and a time-correlated part ``(1 - w) C``, per block (rotation, position).

    The rig's error e_k = b_k + v_k: b a first-order Gauss-Markov process (correlated over far more
    than a frame: background, highlights and chroma bias the centroids alike from frame to frame),
    v white. Over one frame interval b barely moves, so the measured motion between consecutive rig
    poses minus the motion the IMU predicts over it, d_k, has covariance
    E[d d^T] = w (C_k + C_{k-1}) + Q_m, with Q_m the predicted motion's own error (the state's
    velocity and the IMU's noise over the interval). Each sample gives
    w_k = (d^T A^-1 d - tr(A^-1 Q_m)) / 3 with A = C_k + C_{k-1} (covariance matching, Mehra 1970,
    "On the identification of variances and adaptive Kalman filtering", IEEE TAC 15(2)); the
    estimate is their running mean (window ``window`` samples, started from ``prior`` with weight
    ``prior_weight``), each sample clipped at +-``clip`` (outliers: a wrong blob, a re-anchoring);
    a sample whose predicted motion is uncertain (tr(A^-1 Q_m) / 3 above ``max_prediction_share``:
    the filter's start, a gap) is skipped.
    What it cannot see: a bias the pose absorbs in every frame alike is in neither part's scatter,
    so the split takes the tracker's total ``C`` as the truth of the sum."""

    prior: float = 0.5
    prior_weight: float = 30.0
    window: float = 300.0
    clip: float = 10.0
    max_prediction_share: float = 0.5
    lo: float = 0.02
    hi: float = 1.0
    n: float = field(init=False)  # the running mean's current weight
    w: Array = field(init=False)  # (2,) the running estimate [rotation, position]

    def __post_init__(self) -> None:
        self.w = np.full(2, self.prior)
        self.n = self.prior_weight

    def add(self, d: Array, A: Array, Q_m: Array) -> None:
        """One sample: ``d`` (6,) [dtheta, dp] measured minus predicted motion, ``A`` (6, 6) the sum
        of the two rig covariances, ``Q_m`` (6, 6) the predicted motion's covariance."""
        if not (np.all(np.isfinite(d)) and np.all(np.isfinite(A)) and np.all(np.isfinite(Q_m))):
            return
        s = np.empty(2)
        for i, b in enumerate((slice(0, 3), slice(3, 6))):
            try:
                Ai = np.linalg.inv(A[b, b])
            except np.linalg.LinAlgError:
                return
            q_m = float(np.trace(Ai @ Q_m[b, b]))
            if q_m > self.max_prediction_share * 3.0:
                return  # the predicted motion is too uncertain to tell the rig's scatter (start-up, a gap)
            s[i] = float(np.clip((float(d[b] @ Ai @ d[b]) - q_m) / 3.0, -self.clip, self.clip))
        self.n = min(self.n + 1.0, self.window)
        self.w = self.w + (s - self.w) / self.n

    def shares(self) -> Array:
        """(2,) the white shares [rotation, position], within [lo, hi]."""
        return np.clip(self.w, self.lo, self.hi)

    def split(self, cov: Array, bias_floor: float = 0.05, rot_inflation: float | None = None) -> tuple[Array, Array]:
        """(white covariance, correlated part's stationary covariance) of a rig covariance (6, 6);
        the correlated part never below ``bias_floor`` of it (a share estimated at 1 still leaves
        the pose's absorbed biases some room), block-diagonal (rotation, position). With
        ``rot_inflation`` the rotation block is all white, ``rot_inflation`` times the rig's."""
        w = self.shares()
        d_w = np.sqrt(np.r_[[w[0]] * 3, [w[1]] * 3])
        d_b = np.sqrt(np.maximum(1.0 - np.r_[[w[0]] * 3, [w[1]] * 3], bias_floor))
        if rot_inflation is not None:  # the rotation fused as white, inflated: no correlated part
            d_w[:3], d_b[:3] = np.sqrt(rot_inflation), 0.0
        cov = np.asarray(cov, float)
        Sigma_b = cov * np.outer(d_b, d_b)
        Sigma_b[:3, 3:] = Sigma_b[3:, :3] = 0.0  # blocks of their own time constants: a cross term
        # between them would make the process noise Sigma - Phi Sigma Phi indefinite
        return cov * np.outer(d_w, d_w), Sigma_b


def rig_gate_warning(counts: dict, markov: bool = False) -> str | None:
    """A back end's ``counts`` in words where it refused the rig: any re-anchoring on it, or its gate
    refusing more than 2 % (and at least 10) of the rig poses; None otherwise. The odometry (fused
    only while the rig is lost or imprecise) then carries the estimate: a degradation no error
    shows. ``markov``: the run used the "markov" rig error model (said in the line)."""
    gated, reanchored, ok = counts.get("gated", 0), counts.get("reanchored", 0), counts.get("updates", 0)
    if not reanchored and (gated < 10 or gated <= 0.02 * (gated + ok)):
        return None
    return (f"fusion: its gate refused {gated} of {gated + ok} rig poses and it re-anchored on the rig {reanchored} "
            f"times: the IMU's prediction and the rig disagreed (a contact or an unmodelled force"
            + ("; --rig-errors markov fuses the rig with the white share of its covariance only, a tighter gate)"
               if markov else ")"))


MARKOV_MODES = ("6dof",)  # the rig modes whose errors the "markov" model describes


class RigErrorState:
    """What the "markov" model (:attr:`FusionPolicy.rig_error_model`) keeps of the rig's poses,
    the same for both back ends: the white / correlated split (:class:`RigErrorSplit`), the
    tracker's correlation time [frames], the rig's frame interval [s] and the mean distance of the
    last pose's cameras [m]; from them each pose's covariance split and the correlated part's
    decay scales, over time (:meth:`time_constant`) and over the distance flown (:meth:`length`)."""

    def __init__(self, policy: FusionPolicy):
        self.policy = policy
        share = policy.rig_white_share
        self.split = RigErrorSplit(prior=0.5 if share is None else share)
        self.corr_frames = 1.0
        self.rig_dt = 1.0 / 30.0
        self.view_distance: float | None = None

    def modelled(self, view: RigView | None) -> bool:
        """Whether a pose resting on ``view`` is fused with the model (multi-view poses; a
        one-camera PnP pose is fused white with the fixed factors)."""
        return self.policy.rig_error_model == "markov" and (view is None or view.mode in MARKOV_MODES)

    def observe(self, cov: Array, corr_frames: float, view: RigView | None, interval_s: float | None
                ) -> tuple[Array, Array]:
        """A modelled pose with raw covariance ``cov``: remember its correlation time, the frame
        interval since the last one (``interval_s``, None: not a frame's) and its views' distance;
        return its (white covariance, correlated part's stationary covariance) (6, 6)."""
        if np.isfinite(corr_frames):
            self.corr_frames = float(corr_frames)
        if interval_s is not None:
            self.rig_dt += 0.02 * (interval_s - self.rig_dt)
        if view is not None and np.isfinite(view.distance_m) and view.distance_m > 0:
            self.view_distance = float(view.distance_m)
        return self.split_cov(cov)

    def split_cov(self, cov: Array) -> tuple[Array, Array]:
        """(white covariance, correlated part's stationary covariance) (6, 6) of a raw rig
        covariance, at the split's current shares."""
        c = self.policy
        if c.rig_markov_rotation:
            return self.split.split(cov)
        # the rotation white with its fixed factor (None: the position's; that None too: unscaled)
        k_rot = c.rig_cov_inflation_rot if c.rig_cov_inflation_rot is not None else (c.rig_cov_inflation or 1.0)
        return self.split.split(cov, rot_inflation=k_rot)

    def time_constant(self) -> float:
        """The correlated part's time constant [s]: the policy's, or the tracker's measured
        correlation time times the rig's frame interval."""
        tau = self.policy.rig_bias_tau_s
        return max(self.corr_frames, 1.0) * self.rig_dt if tau is None else tau

    def length(self) -> float | None:
        """The distance flown [m] over which it decorrelates: the policy's, or its view angle times
        the views' distance (None before any is known)."""
        L = self.policy.rig_bias_length_m
        if L is None and self.view_distance is not None:
            L = self.policy.rig_bias_view_angle * self.view_distance
        return L


@dataclass
class PolicyState:
    """What :class:`FusionPolicy` needs remembered, and its decisions, shared by both back ends."""

    policy: FusionPolicy
    last_rig_ns: int | None = None
    last_precise_rig_ns: int | None = None
    last_odom_ns: int | None = None
    gated_streak: int = 0
    odom_gated_streak: int = 0

    def rig_cov(self, cov: Array, corr_frames: float = 1.0) -> Array:
        """The covariance a rig pose is fused with (the first one too: with its raw covariance the
        first pose would outweigh the later ones): times the errors' correlation time, or the
        policy's fixed factors when it sets them."""
        if self.policy.rig_cov_inflation is None:
            k = float(corr_frames) if np.isfinite(corr_frames) and corr_frames > 1.0 else 1.0
            return inflate_observed(cov, k)
        return inflate_observed(cov, self.policy.rig_cov_inflation, self.policy.rig_cov_inflation_rot)

    def started(self, t_ns: int) -> None:
        """The state (re)started on a rig pose at ``t_ns``."""
        self.last_rig_ns = self.last_precise_rig_ns = t_ns

    def rig_outcome(self, t_ns: int, status: str, cov: Array) -> bool:
        """Record a rig update's status ("ok" or "gated"; raw ``cov``). True: the rig has
        disagreed, consistently and precisely, ``reanchor_after`` times: the back end must restart
        its pose on this one (keeping velocity and biases)."""
        precise = is_precise(cov, self.policy.precise_rig_sigma)
        if status == "ok":
            self.gated_streak = 0
            self.last_rig_ns = t_ns
            if precise:
                self.last_precise_rig_ns = t_ns
        elif status == "gated" and precise:
            self.gated_streak += 1
            if self.gated_streak >= self.policy.reanchor_after:
                self.gated_streak = 0
                return True
        return False

    def odom_outcome(self, status: str) -> bool:
        """Record an odometry update's status ("ok" or "gated"). True: the motions have been gated
        ``odom_inflate_after`` times in a row: the back end fuses this one inflated
        (:func:`inflation_to_pass`)."""
        if status == "gated":  # (an inflated one keeps the streak: the next gated one is inflated at once)
            self.odom_gated_streak += 1
            return self.odom_gated_streak >= self.policy.odom_inflate_after
        if status == "ok":
            self.odom_gated_streak = 0
        return False

    def odometry_redundant(self, t1_ns: int) -> bool:
        """A precise rig pose is recent: an odometry motion ending at ``t1_ns`` is not fused."""
        return self.last_precise_rig_ns is not None and \
            (t1_ns - self.last_precise_rig_ns) * 1e-9 < self.policy.odom_gap_s

    def sources(self, t_ns: int) -> tuple[str, ...]:
        """Which inputs corrected the state within the window before ``t_ns`` (the IMU always)."""
        out = ["imu"]
        for name, t in (("rig", self.last_rig_ns), ("odometry", self.last_odom_ns)):
            if t is not None and (t_ns - t) * 1e-9 <= self.policy.sources_window_s:
                out.append(name)
        return tuple(out)
