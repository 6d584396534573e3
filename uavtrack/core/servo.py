"""Position-based visual servoing (PBVS) for landing, and height control (pure math, no clock).

PBVS (Chaumette & Hutchinson, "Visual servo control I", IEEE RAM 2006, sec. IV): the task error
is the pose of the body relative to the desired pose, expressed in Cartesian space,
``e = (p - p*, yaw - yaw*)``; an exponential decrease ``de/dt = -lambda e`` gives the velocity
command ``v = -lambda e``. Here it is saturated per axis, rate-limited (``accel_max``) so the
setpoint is smooth, and wrapped in the landing state machine:

    idle -> takeoff -> approach -> align -> descend -> final -> touchdown -> done
                \\________________ hold (estimate lost / too uncertain) _______/
                              align <- abort <- (descend, final: outside the cone)
                                         \\-> failed (after max_attempts aborts: hover, never descend)
    height: hold a commanded height (its own mode, entered with :meth:`PbvsController.command_height`)

Disturbance rejection (wind): a steady force leaves a proportional law with an offset, and the
autopilot's own velocity integral removes it slowly (PX4's MPC_XY_VEL_I_ACC, ~20 s for a few cm).
With an estimated velocity, a disturbance observer (:meth:`PbvsController._observe`) estimates
the force and cancels it as an acceleration feed-forward, which is also an integral action; without
one the horizontal law is PI, ``v = -lambda e - k_i int e dt``, the integral being the
controller's estimate of the velocity offset the wind needs; it integrates only within
``i_zone_xy`` of the goal and is bounded (conditional-integration anti-windup, Astrom & Hagglund,
"Advanced PID control", 2006, sec. 3.5). Latency: the pose is predicted over the estimate's age
when the command leaves (measured by the caller) plus ``latency_s`` (setpoint to actuation), with
the estimate's velocity: ``p(t + tau) = p + v tau``.

The descent stays inside a cone over the pad: the lateral error allowed at height h above
touchdown is ``r(h) = cone_r0 + cone_slope h``; the descent slows as the (low-pass filtered)
lateral error approaches r(h) and halts at it; outside it for ``cone_dwell_s``, or beyond
``cone_hard`` r(h) at once (2 r(h) in the final descent), the landing aborts, climbs back to the
approach point and retries, at most ``max_attempts`` times; below ``commit_height`` the final
descent is committed. A descent (the first or a retry)
starts only in a lull: when the disturbance observer's estimate has varied by less than
``lull_accel`` over ``lull_window_s`` (or after ``lull_wait_max_s`` aligned, said in an event).
Every decision is an event (``events``: state changes "a->b" and the reasons).

The descent speed shrinks with height, ``v_z = -clip(k_h (h - h_final), v_final, v_descent)``,
so the vehicle arrives at the final-descent height slowly; the final descent is at ``v_final``.
Inputs are in the world frame (docs/frames.md); commands are world-frame velocity [m/s] and yaw
rate about world z [rad/s]. Times are integer nanoseconds.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from uavtrack.frames import rpy_from_R

Array = NDArray[np.float64]
STATES = ("idle", "takeoff", "approach", "align", "descend", "final", "touchdown", "done", "hold", "height",
          "abort", "failed")
FLYING = ("takeoff", "approach", "align", "descend", "final", "height", "abort", "failed")


@dataclass(frozen=True)
class ServoConfig:
    # lambda for x, y [1/s], under the autopilot's velocity loop (MPC_XY_VEL_P_ACC 1.8): 1.6 over
    # it rang (damping ~0.4 with the lateral integral, a 5 m/s gust's aftermath +-20 cm for 4 s);
    # 1.0 with the observer as a feed-forward and no integral beside it: +11 / -6 cm, settled in 3 s
    gain_xy: float = 1.0
    gain_z: float = 2.0  # lambda for height [1/s]
    gain_yaw: float = 1.0  # [1/s]
    v_max_xy: float = 0.8  # [m/s]
    v_max_up: float = 1.0
    v_descent: float = 0.4  # fastest descent [m/s]
    v_final: float = 0.2  # final-descent speed [m/s] (the touchdown speed bound; ground effect slows it)
    k_height: float = 0.5  # descent speed per metre above the final height [1/s]
    yaw_rate_max: float = 0.6  # [rad/s]
    accel_max: float = 2.0  # setpoint rate limit [m/s^2]
    takeoff_height: float = 1.2  # above the pad [m]
    approach_height: float = 1.0  # above the pad [m]
    final_height: float = 0.08  # start of the final descent, above touchdown height [m]
    align_tol_xy: float = 0.015  # [m]
    align_tol_yaw: float = np.radians(2.0)
    align_speed_tol: float = 0.05  # [m/s]
    align_time_s: float = 1.0
    # k_i, the lateral integral [1/s^2]: only while the observer is off (no estimated velocity, or
    # dob_bandwidth 0); the observer's own steady state is an integral action (e = 0 under a steady
    # force whatever the plant), and the two together wound up
    gain_i_xy: float = 0.8
    i_zone_xy: float = 0.25  # integrate only within this lateral error [m]
    dist_max: float = 0.8  # bound on the disturbance estimate [m/s]
    err_filter_s: float = 0.2  # time constant of the low-pass lateral error the decisions use [s]
    cone_r0: float = 0.03  # the descent cone's radius at touchdown [m]
    cone_slope: float = 0.12  # its growth per metre of height above touchdown [m/m]
    max_attempts: int = 3  # landing attempts before giving up (hover at the approach point)
    # the descent halts at the cone's edge (it cannot come down off the pad); it aborts when the
    # error stays outside the cone for ``cone_dwell_s`` or at once beyond ``cone_hard`` times it
    # (twice, as in the final descent). A 5 m/s gust (2-3 s) pushes a halted vehicle past a cone of
    # 8-11 cm at 0.4-0.7 m, and it comes back: an immediate abort there spent every attempt in
    # landing_gusty, gusts every 6 s meeting any 4-s descent (1 of 20 landed; the abort events in
    # benchmarks/results/closed_loop_gusts_immediate_abort.json)
    cone_dwell_s: float = 1.5
    cone_hard: float = 2.0
    # wait for a lull: a descent starts only when the observer's disturbance estimate has varied by
    # less than ``lull_accel`` [m/s^2] over the last ``lull_window_s`` (a 5 m/s gust on a rotor drag
    # of 0.35 1/s changes the drag by ~1.7 m/s^2; turbulence of sigma 0.5 m/s in 3 m/s wind stayed
    # under it at every descent start of the weather table's 20 landings: none waited), or anyway
    # after ``lull_wait_max_s`` aligned (an event says so); 0: no waiting
    lull_accel: float = 0.7
    lull_window_s: float = 2.0
    lull_wait_max_s: float = 20.0
    latency_s: float = 0.0  # setpoint -> actuation, added to the estimate's measured age [s]
    inner_gain_xy: float = 1.8  # the autopilot's horizontal velocity gain (PX4 MPC_XY_VEL_P_ACC) [1/s]
    # the disturbance observer's bandwidth [rad/s] (0: off). Turbulence peaks the cascade's
    # sensitivity near 2.5 rad/s; 12 rejected it best (3 m/s wind, sigma 0.3, the four worst of 20
    # landings: 6-11 mm, 17-25 at the former 4 with a velocity offset and an integral) but
    # oscillated at ~10 rad/s on unsynchronised rolling-shutter cameras in still air (the fused
    # velocity's lag and the tilt dynamics are outside its model); 6, half that: 8-15 mm
    # (benchmarks/closed_loop.py --only-starts 1,3,4,10 --servo-param dob_bandwidth=B)
    dob_bandwidth: float = 6.0
    dob_max: float = 3.0  # bound on the observed disturbance [m/s^2]
    # cancel it as an acceleration feed-forward (PX4's offboard adds it to its velocity loop's
    # output), not rate-limited; else as a velocity offset -d / k_v inside the rate-limited command
    dob_feedforward: bool = True
    latency_max_s: float = 0.3  # predict over at most this [s]
    pos_sigma_max: float = 0.03  # hold when the estimate's position sigma exceeds this [m]
    lost_timeout_s: float = 0.15  # hold after this long without a valid estimate
    resume_time_s: float = 0.5  # good estimates needed before resuming
    touchdown_height: float = 0.015  # within this of the landed height counts as touched down [m]
    touchdown_time_s: float = 0.3
    # below this above touchdown the final descent is committed: no abort (one at -3 cm, in a gust,
    # lifted off a skid that touched, lost the vehicle from view and touched again: 2 of the 20
    # landing_gusty landings had ground contact outside the final descent; none with it, but a gust
    # in those centimetres then lands the vehicle where it pushes it: 62 and 100 mm off in 2 of 20)
    commit_height: float = 0.05


def servo_config(**values: float) -> ServoConfig:
    """A :class:`ServoConfig` from name = value settings (numbers, as a command line gives them;
    booleans as 0 / 1, counts as whole numbers). An unknown name is a ``ValueError`` naming the
    known ones."""
    from dataclasses import fields

    known = {f.name for f in fields(ServoConfig)}
    out: dict[str, float | int | bool] = {}
    for k, v in values.items():
        if k not in known:
            raise ValueError(f"unknown controller setting {k!r} (known: {', '.join(sorted(known))})")
        kind = type(getattr(ServoConfig, k))
        out[k] = bool(v) if kind is bool else int(v) if kind is int else float(v)
    return ServoConfig(**out)  # type: ignore[arg-type]


@dataclass
class ServoCommand:
    t_ns: int
    state: str
    v_world: Array  # (3,) [m/s]
    yaw_rate: float  # about world z [rad/s]
    request: str | None = None  # "fly" (armed, in offboard) or "disarm", for the companion
    error: Array = field(default_factory=lambda: np.full(4, np.nan))  # (ex, ey, ez, eyaw) [m, rad]
    disturbance: Array = field(default_factory=lambda: np.zeros(2))  # the added velocity offset (x, y): integral + observer [m/s]
    a_world: Array | None = None  # (3,) acceleration feed-forward [m/s^2, world] (None: none sent)


def pbvs_velocity(p_world: Array, yaw: float, p_goal: Array, yaw_goal: float, cfg: ServoConfig) -> tuple[Array, float, Array]:
    """``v = -lambda e`` per axis with saturation. Returns (v_world (3,), yaw_rate, e (4,))."""
    e = np.asarray(p_world, float) - np.asarray(p_goal, float)
    eyaw = (yaw - yaw_goal + np.pi) % (2 * np.pi) - np.pi
    v = np.array([-cfg.gain_xy * e[0], -cfg.gain_xy * e[1], -cfg.gain_z * e[2]])
    sxy = np.hypot(v[0], v[1])
    if sxy > cfg.v_max_xy:
        v[:2] *= cfg.v_max_xy / sxy
    v[2] = np.clip(v[2], -cfg.v_descent, cfg.v_max_up)
    w = float(np.clip(-cfg.gain_yaw * eyaw, -cfg.yaw_rate_max, cfg.yaw_rate_max))
    return v, w, np.array([*e, eyaw])


def rate_limit(v_prev: Array, v_new: Array, dt: float, accel_max: float) -> Array:
    """Move ``v_prev`` towards ``v_new`` by at most ``accel_max * dt`` (vector norm)."""
    d = np.asarray(v_new, float) - v_prev
    n = np.linalg.norm(d)
    lim = accel_max * max(dt, 0.0)
    return v_prev + (d if n <= lim or n == 0 else d * lim / n)


class PbvsController:
    """The landing state machine. Call :meth:`update` at every estimate (>= 20 Hz).

    ``pad_world`` (3,) is the pad centre, ``pad_yaw`` the desired yaw, ``landed_height`` the body
    height above the pad when resting on it (the rig's ``rest_height``).
    """

    def __init__(self, pad_world: Array, landed_height: float, pad_yaw: float = 0.0, cfg: ServoConfig | None = None):
        self.cfg = cfg or ServoConfig()
        self.pad = np.asarray(pad_world, float)
        self.pad_yaw = pad_yaw
        self.landed_height = landed_height
        self.state = "idle"
        self.resume_state: str | None = None
        self.v = np.zeros(3)
        self.t_ns: int | None = None
        self.t_valid: int | None = None
        self.good_since: int | None = None
        self.since: int | None = None  # entry time of a timed condition (align, touchdown)
        self.height_ref: float | None = None
        self.hold_xy: Array | None = None
        self.hold_p: Array | None = None
        self.events: list[tuple[int, str]] = []
        self.mission = "land"
        self.dist = np.zeros(2)  # disturbance estimate: the lateral integral's velocity offset [m/s]
        self.e_f: Array | None = None  # low-pass lateral error (x, y) [m]
        self.attempts = 0  # aborted landing attempts
        self.slowed = False  # the descent is being slowed by the cone (for the event)
        self.outside_since: int | None = None  # the descent's error outside the cone since [ns]
        self.lull_wait: int | None = None  # aligned and waiting for a lull since [ns]
        self._d_hist: deque[tuple[int, Array]] = deque()  # (t [ns], observer estimate (2,)) of the last lull_window_s
        self.d_acc = np.zeros(2)  # the disturbance observer's acceleration (x, y) [m/s^2, world]
        self.observing = False  # the observer ran at the last step (the lateral integral rests)
        self._sent: deque[tuple[int, Array]] = deque(maxlen=64)  # (sent at [ns, estimate clock], (v, a_ff) (6,))
        self._vel_prev: tuple[int, Array] | None = None

    def cone_radius(self, h_above_touchdown: float) -> float:
        """The lateral error allowed at this height above touchdown [m]."""
        return self.cfg.cone_r0 + self.cfg.cone_slope * max(h_above_touchdown, 0.0)

    def disturbance_range(self, t_ns: int) -> float:
        """How much the observer's disturbance estimate varied over the last ``lull_window_s``: the
        norm of its per-axis range (max - min) [m/s^2]; infinite while the window is not yet full
        (no lull known), 0 with no estimate at all (the observer off: nothing to wait for)."""
        h = self._d_hist
        if not h or (t_ns - h[0][0]) * 1e-9 < 0.9 * self.cfg.lull_window_s:
            return 0.0 if not h else float("inf")
        d = np.array([x for _, x in h])
        return float(np.linalg.norm(d.max(axis=0) - d.min(axis=0)))

    def note(self, t_ns: int, text: str) -> None:
        """A decision that is not a state change, as an event."""
        self.events.append((t_ns, text))

    def start_landing(self, t_ns: int, airborne: bool) -> None:
        self._go(t_ns, "approach" if airborne else "takeoff")

    def command_height(self, t_ns: int, z_world: float, xy_world: Array | None = None) -> None:
        """Enter height control: hold world height ``z_world`` (x, y held where given, else current)."""
        self.height_ref = float(z_world)
        self.hold_xy = None if xy_world is None else np.asarray(xy_world, float)[:2]
        self.mission = "height"
        self._go(t_ns, "height")

    def _go(self, t_ns: int, state: str) -> None:
        if state != self.state:
            self.events.append((t_ns, f"{self.state}->{state}"))
        self.state = state
        self.since = None
        self.slowed = False
        self.outside_since = None
        self.lull_wait = None

    def _lateral(self, v_goal: Array, err: Array, dt: float, integrate: bool) -> tuple[Array, float]:
        """Add the disturbance estimate to ``v_goal`` (x, y), integrating the lateral error when
        ``integrate`` and within ``i_zone_xy``; update the low-pass error. Returns (v_goal, |e_f|)."""
        c = self.cfg
        exy = err[:2]
        if integrate and not self.observing and np.hypot(*exy) < c.i_zone_xy and dt > 0:
            self.dist = self.dist - c.gain_i_xy * exy * dt
            n = float(np.hypot(*self.dist))
            if n > c.dist_max:
                self.dist *= c.dist_max / n
        a = dt / (c.err_filter_s + dt) if dt > 0 else 1.0
        self.e_f = exy.copy() if self.e_f is None else self.e_f + a * (exy - self.e_f)
        v = v_goal.copy()
        v[:2] += self._offset()
        sxy = np.hypot(v[0], v[1])
        if sxy > c.v_max_xy + c.dist_max:
            v[:2] *= (c.v_max_xy + c.dist_max) / sxy
        return v, float(np.hypot(*self.e_f))

    def _offset(self) -> Array:
        """The disturbance rejection's velocity offset (x, y) [m/s]: the lateral integral's, plus the
        observer's cancellation -d / k_v when it is not sent as an acceleration."""
        return self.dist if self.cfg.dob_feedforward else self.dist - self.d_acc / self.cfg.inner_gain_xy

    def _a_ff(self) -> Array | None:
        """The observer's cancellation as an acceleration feed-forward, -d (3,) [m/s^2, world], or
        None (sent as a velocity offset instead, or no observer)."""
        if not self.cfg.dob_feedforward or self.cfg.dob_bandwidth <= 0:
            return None
        return np.array([-self.d_acc[0], -self.d_acc[1], 0.0])

    def _observe(self, t_ns: int, velocity: Array | None, flying: bool) -> None:
        """The disturbance observer (Ohishi et al. 1987; Chen et al., "Disturbance-observer-based
        control and related methods", IEEE TIE 2016): the autopilot's velocity loop is modelled as
        dv/dt = k_v (v_cmd - v) + a_ff + d; the measured velocity change over the last step less
        the model's, low-passed at ``dob_bandwidth``, estimates d, which the command cancels: as an
        acceleration feed-forward a_ff = -d (``dob_feedforward``: exact whatever the autopilot's
        real velocity gain, and outside the command's rate limit, which slowed the cancellation of
        a gust's onset and end), or as a velocity offset -d / k_v. The command that acted is the
        one sent ``latency_s`` before."""
        c = self.cfg
        ok = velocity is not None and np.all(np.isfinite(velocity)) and flying and c.dob_bandwidth > 0
        self.observing = bool(ok)
        if not ok:
            self._vel_prev = None
            self._d_hist.clear()
            if not flying:
                self.d_acc = np.zeros(2)
            return
        v = np.asarray(velocity, float)
        if self._vel_prev is not None and t_ns > self._vel_prev[0]:
            t0, v0 = self._vel_prev
            h = (t_ns - t0) * 1e-9
            lag = int(c.latency_s * 1e9)
            acting = next((u for ts, u in reversed(self._sent) if ts <= t0 - lag), None)
            if acting is not None and h < 0.2:
                raw = (v[:2] - v0[:2]) / h - c.inner_gain_xy * (acting[:2] - v0[:2]) - acting[3:5]
                self.d_acc += (raw - self.d_acc) * (1.0 - np.exp(-c.dob_bandwidth * h))
                n = float(np.hypot(*self.d_acc))
                if n > c.dob_max:
                    self.d_acc *= c.dob_max / n
        self._vel_prev = (t_ns, v.copy())
        self._d_hist.append((t_ns, self.d_acc.copy()))
        while (t_ns - self._d_hist[0][0]) * 1e-9 > c.lull_window_s:
            self._d_hist.popleft()

    def _abort(self, t_ns: int, why: str) -> None:
        self.attempts += 1
        self.note(t_ns, f"abort {self.attempts}/{self.cfg.max_attempts}: {why}")
        self._go(t_ns, "abort")

    def update(self, t_ns: int, T_world_body: Array | None, cov: Array | None, valid: bool,
               landed: bool = False, external: bool = True, velocity: Array | None = None,
               age_s: float = 0.0) -> ServoCommand:
        """One control step from the current estimate (world frame; ``cov`` 6x6 over [dtheta, dp]).

        ``external``: the estimate is anchored by the external rig now; without it (odometry + IMU
        only) the controller holds position on the estimate and resumes when the rig is back.
        ``velocity`` (3,) [m/s, world]: the estimate's, if it has one (the prediction over the
        latency and the speed checks use it); ``age_s``: how old the estimate is as the command
        leaves [s], measured by the caller."""
        c = self.cfg
        dt = 0.0 if self.t_ns is None else (t_ns - self.t_ns) * 1e-9
        self.t_ns = t_ns
        age_s = max(age_s, 0.0)
        self._observe(t_ns, velocity, valid and self.state in FLYING)
        ok = bool(valid and T_world_body is not None and np.all(np.isfinite(T_world_body)))
        if ok and cov is not None:
            sig = np.sqrt(max(float(np.max(np.diag(np.asarray(cov))[3:])), 0.0))
            ok = np.isfinite(sig) and sig <= c.pos_sigma_max
        if ok and external:
            self.t_valid = t_ns
            self.good_since = self.good_since if self.good_since is not None else t_ns
        else:
            self.good_since = None
        request = None
        v_goal, w, err = np.zeros(3), 0.0, np.full(4, np.nan)
        flying = self.state in FLYING
        if flying and (self.t_valid is None or (t_ns - self.t_valid) * 1e-9 > c.lost_timeout_s):
            self.resume_state = self.state
            self._go(t_ns, "hold")
            self.hold_p = T_world_body[:3, 3].copy() if ok and T_world_body is not None else None
        if self.state == "hold":
            if self.good_since is not None and (t_ns - self.good_since) * 1e-9 >= c.resume_time_s:
                # resume from the approach point when the descent was interrupted, else where we were
                self._go(t_ns, "align" if self.resume_state in ("descend", "final") else (self.resume_state or "approach"))
            else:
                goal = np.zeros(3)
                if ok and T_world_body is not None and self.hold_p is not None:  # hold on odometry + IMU
                    goal, w, err = pbvs_velocity(T_world_body[:3, 3], 0.0, self.hold_p, 0.0, c)
                    goal, _ = self._lateral(goal, err, dt, integrate=False)
                self.v = rate_limit(self.v, goal, dt, c.accel_max)
                return self._command(t_ns, age_s, 0.0, None, err)
        if not ok or T_world_body is None:
            self.v = rate_limit(self.v, np.zeros(3), dt, c.accel_max)
            return self._command(t_ns, age_s, 0.0, None, err)
        p = T_world_body[:3, 3]
        if velocity is not None and np.all(np.isfinite(velocity)):  # where the command will act
            p = p + np.asarray(velocity, float) * min(age_s + c.latency_s, c.latency_max_s)
        yaw = float(rpy_from_R(T_world_body[:3, :3])[2])
        h = p[2] - self.pad[2]  # height of the body centre above the pad
        h_land = self.landed_height
        pad_goal = self.state in ("align", "descend", "final", "abort", "failed")
        if self.state == "idle":
            request = None
        elif self.state == "takeoff":
            goal = np.array([p[0], p[1], self.pad[2] + c.takeoff_height]) if self.hold_xy is None else \
                np.array([*self.hold_xy, self.pad[2] + c.takeoff_height])
            if self.hold_xy is None:
                self.hold_xy = p[:2].copy()
            v_goal, w, err = pbvs_velocity(p, yaw, goal, yaw, c)
            if h >= c.takeoff_height - 0.05:
                self.hold_xy = None
                self._go(t_ns, "approach")
        elif self.state == "approach":
            goal = self.pad + np.array([0.0, 0.0, c.approach_height])
            v_goal, w, err = pbvs_velocity(p, yaw, goal, self.pad_yaw, c)
            if np.hypot(*err[:2]) < 0.1 and abs(err[2]) < 0.1:
                self._go(t_ns, "align")
        elif self.state == "align":
            goal = np.array([self.pad[0], self.pad[1], max(p[2], self.pad[2] + h_land + c.final_height + 0.1)]) \
                if self.resume_state else self.pad + np.array([0.0, 0.0, c.approach_height])
            v_goal, w, err = pbvs_velocity(p, yaw, goal, self.pad_yaw, c)
        elif self.state in ("descend", "final"):
            goal = np.array([self.pad[0], self.pad[1], p[2]])
            v_goal, w, err = pbvs_velocity(p, yaw, goal, self.pad_yaw, c)
        elif self.state in ("abort", "failed"):
            goal = self.pad + np.array([0.0, 0.0, c.approach_height])
            v_goal, w, err = pbvs_velocity(p, yaw, goal, self.pad_yaw, c)
        elif self.state == "touchdown":
            v_goal = np.array([0.0, 0.0, -c.v_final])  # keep pressing down until disarmed
            request = "disarm"
            self.v = v_goal
            self.dist = np.zeros(2)
            return ServoCommand(t_ns, self.state, self.v.copy(), 0.0, request, err, self._offset())
        elif self.state == "height":
            if self.hold_xy is None:
                self.hold_xy = p[:2].copy()
            assert self.height_ref is not None
            goal = np.array([*self.hold_xy, self.height_ref])
            v_goal, w, err = pbvs_velocity(p, yaw, goal, yaw, c)
            v_goal[2] = float(np.clip(-c.gain_z * err[2], -c.v_max_up, c.v_max_up))
        elif self.state == "done":
            return ServoCommand(t_ns, self.state, np.zeros(3), 0.0, None, err, self._offset())
        if self.state in FLYING:
            v_goal, e_lat = self._lateral(v_goal, err, dt, integrate=pad_goal or self.state in ("approach", "height"))
            request = "fly"
            self._decide(t_ns, v_goal, err, e_lat, h - h_land, velocity, landed)
        self.v = rate_limit(self.v, v_goal, dt, c.accel_max)
        return self._command(t_ns, age_s, w, request, err)

    def _command(self, t_ns: int, age_s: float, w: float, request: str | None, err: Array) -> ServoCommand:
        """The command of a flying state (``self.v``, with the observer's feed-forward), remembered
        for the observer at the time it leaves."""
        a = self._a_ff() if self.state in FLYING or self.state == "hold" else None
        self._sent.append((t_ns + int(age_s * 1e9), np.concatenate([self.v, np.zeros(3) if a is None else a])))
        return ServoCommand(t_ns, self.state, self.v.copy(), w, request, err, self._offset(), a)

    def _decide(self, t_ns: int, v_goal: Array, err: Array, e_lat: float, h_td: float,
                velocity: Array | None, landed: bool) -> None:
        """The landing's decisions on the low-pass lateral error ``e_lat`` [m] at ``h_td`` [m] above
        touchdown: when to descend, how fast (``v_goal[2]`` is set here in the descent), when to
        abort, retry or give up. Mutates ``v_goal``."""
        c = self.cfg
        if self.state == "align":
            speed = float(np.linalg.norm(velocity)) if velocity is not None and np.all(np.isfinite(velocity)) \
                else float(np.linalg.norm(self.v - np.array([*self.dist, 0.0])))
            aligned = e_lat < c.align_tol_xy and abs(err[3]) < c.align_tol_yaw and \
                speed < c.align_speed_tol + c.gain_z * 0.1
            if aligned:
                self.since = self.since if self.since is not None else t_ns
                if (t_ns - self.since) * 1e-9 >= c.align_time_s:
                    varied = self.disturbance_range(t_ns)
                    waited = 0.0 if self.lull_wait is None else (t_ns - self.lull_wait) * 1e-9
                    if c.lull_accel <= 0 or varied < c.lull_accel or waited >= c.lull_wait_max_s:
                        if c.lull_accel > 0 and varied >= c.lull_accel:
                            self.note(t_ns, f"no lull after {waited:.1f} s (the disturbance varied {varied:.2f} m/s^2 "
                                            f"over {c.lull_window_s:.1f} s): descending anyway")
                        self.resume_state = None
                        self._go(t_ns, "descend")
                    elif self.lull_wait is None:
                        self.lull_wait = t_ns
                        self.note(t_ns, f"waiting for a lull: the disturbance varied {varied:.2f} m/s^2 over the "
                                        f"last {c.lull_window_s:.1f} s")
            else:
                self.since = None
        elif self.state == "descend":
            r = self.cone_radius(h_td)
            above = h_td - c.final_height
            # full speed inside half the cone, slowing to a stop at its edge
            slow = float(np.clip(2.0 * (1.0 - e_lat / r), 0.0, 1.0))
            v_goal[2] = -slow * float(np.clip(c.k_height * above, c.v_final, c.v_descent))
            if slow < 1.0 and not self.slowed:
                self.note(t_ns, f"descent slowed: lateral error {e_lat * 100:.1f} cm, cone {r * 100:.1f} cm "
                                f"at {h_td:.2f} m")
            self.slowed = slow < 1.0
            if e_lat > r:
                self.outside_since = self.outside_since if self.outside_since is not None else t_ns
            else:
                self.outside_since = None
            if e_lat > c.cone_hard * r or (self.outside_since is not None and
                                           (t_ns - self.outside_since) * 1e-9 >= c.cone_dwell_s):
                self._abort(t_ns, f"lateral error {e_lat * 100:.1f} cm outside the cone {r * 100:.1f} cm at {h_td:.2f} m")
            elif above <= 0.0:
                self._go(t_ns, "final")
        elif self.state == "final":
            r = self.cone_radius(h_td)
            v_goal[2] = -c.v_final  # the touchdown speed bound
            if e_lat > 2.0 * r and not landed and h_td > c.commit_height:
                self._abort(t_ns, f"lateral error {e_lat * 100:.1f} cm outside twice the cone {r * 100:.1f} cm "
                                  f"at {h_td:.2f} m in the final descent")
            elif landed or h_td <= c.touchdown_height:
                self.since = self.since if self.since is not None else t_ns
                if landed or (t_ns - self.since) * 1e-9 >= c.touchdown_time_s:
                    self._go(t_ns, "touchdown")
            else:
                self.since = None
        elif self.state == "abort":
            if np.hypot(*err[:2]) < 0.1 and abs(err[2]) < 0.1:
                if self.attempts >= c.max_attempts:
                    self.note(t_ns, f"landing given up after {self.attempts} aborted attempts: hovering "
                                    "at the approach point")
                    self._go(t_ns, "failed")
                else:
                    self.note(t_ns, f"retry {self.attempts + 1}/{c.max_attempts}")
                    self._go(t_ns, "align")
                    self.e_f = None

    def disarmed(self, t_ns: int) -> None:
        """The autopilot reports disarmed: the landing is done (from touchdown) or aborted."""
        if self.state == "touchdown":
            self._go(t_ns, "done")
