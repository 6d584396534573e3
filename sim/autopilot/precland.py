"""The mock autopilot's precision landing on LANDING_TARGET (PX4's navigator ``precland`` with its
landing-target estimator), a moving target included.

Input: LANDING_TARGET (149) with ``position_valid = 1`` in ``MAV_FRAME_LOCAL_NED``, the target's
position in the autopilot's local frame (the frame its external vision is in), stamped with the
companion's ``time_usec`` carried onto the autopilot's clock through TIMESYNC, as PX4's mavlink
receiver accepts it. Other frames are refused with a STATUSTEXT (PX4: "landing target: coordinate
frame N unsupported"); angle-only reports (IR-LOCK style, ``position_valid = 0``) are counted and
ignored: the mock has no range finder to scale them.

Estimator (PX4's ``landing_target_estimator`` with ``LTEST_MODE`` 0, "moving": the target may move
while in view, so its observations do not aid the vehicle's own velocity): per axis a Kalman
filter on the target's position and velocity, white-noise acceleration of density
``LTEST_ACC_UNC`` [(m/s^2)^2 / Hz], measurement variance ``LTEST_MEAS_UNC`` [m^2] times the squared
height above the target (a camera's error grows with range); a report a little older than the
state (reordered on the link) is fused at the state's time, one older than 0.5 s dropped.
``LTEST_MODE`` 1 ("stationary") keeps the velocity at zero.

State machine (PX4's ``PrecLandState`` and parameters, PX4 user guide "Precision Landing"):

- ``start``: a usable target (seen within ``PLD_BTOUT`` s) -> ``horizontal_approach``; none: the
  opportunistic mode falls back to a normal landing, the required mode searches;
- ``horizontal_approach``: hold the entry height, fly over the target (position gain ``MPC_XY_P``
  on the estimate predicted to now, the target's velocity fed forward); within
  ``PLD_HACC_RAD`` of it -> ``descend_above_target``;
- ``descend_above_target``: stay over the target, descend at ``MPC_LAND_SPEED`` relative to it;
  target lost: below ``PLD_FAPPR_ALT`` over it -> ``final_approach``, else back to ``start``;
- ``final_approach``: land straight down (PX4 holds the position; on a moving target the mock
  holds the target's last velocity instead, or it would be left behind in the last centimetres);
- ``search``: climb to ``PLD_SRCH_ALT`` above home and wait ``PLD_SRCH_TOUT`` s for the target;
  at most ``PLD_MAX_SRCH`` searches, then ``fallback``: a normal landing where it is;
- ``done`` once landed.

Where this differs from PX4: PX4's receiver publishes a ``position_valid`` report straight to the
precision landing (its estimator runs on angle reports), and PX4 (1.14) feeds no target velocity
forward; the mock runs the moving-target estimator on positions too and flies its velocity, which
is what lets a precision landing follow a car at all. Times are seconds on the autopilot's clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
OPPORTUNISTIC, REQUIRED = 1, 2  # MAV_CMD_NAV_LAND param2, PX4's precision land mode


@dataclass
class LandingTargetEstimator:
    """Per-axis constant-velocity Kalman filter on the target's position (world, 3 axes). ``moving``:
    LTEST_MODE 0 (the velocity estimated) or 1 (stationary: zero)."""

    acc_unc: float = 10.0  # LTEST_ACC_UNC [(m/s^2)^2/Hz]
    meas_unc: float = 0.005  # LTEST_MEAS_UNC [m^2 at 1 m]
    moving: bool = True
    t: float | None = None
    x: Array = field(default_factory=lambda: np.zeros((3, 2)))  # per axis [p, v]
    P: Array = field(default_factory=lambda: np.tile(np.eye(2), (3, 1, 1)))
    t_meas: float | None = None  # the newest measurement's time

    def _predict(self, dt: float) -> tuple[Array, Array]:
        F = np.array([[1.0, dt], [0.0, 1.0]])
        q = self.acc_unc * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        if not self.moving:
            F[0, 1] = 0.0
            q = np.zeros((2, 2))
        x = self.x @ F.T
        P = F @ self.P @ F.T + q
        return x, P

    def update(self, t_meas: float, p_world: Array, height: float) -> None:
        """A target position measured at ``t_meas`` [s]; ``height`` above it [m] scales the noise."""
        p = np.asarray(p_world, float)
        r = self.meas_unc * max(height, 1.0) ** 2
        if self.t is None or (self.t_meas is not None and t_meas - self.t_meas > 5.0):
            self.x = np.stack([p, np.zeros(3)], axis=1)
            self.P = np.tile(np.diag([r, 1.0 if self.moving else 0.0]), (3, 1, 1))
            self.t = self.t_meas = t_meas
            return
        if t_meas < self.t - 0.5:  # far older than the state: a stale report
            return
        x, P = self._predict(max(t_meas - self.t, 0.0))  # (a negative step would make Q indefinite)
        for i in range(3):
            S = P[i, 0, 0] + r
            K = P[i, :, 0] / S
            x[i] = x[i] + K * (p[i] - x[i, 0])
            P[i] = P[i] - np.outer(K, P[i, 0, :])
        if not self.moving:
            x[:, 1] = 0.0
        self.x, self.P, self.t = x, P, max(self.t, t_meas)
        self.t_meas = t_meas if self.t_meas is None else max(self.t_meas, t_meas)

    def at(self, t: float) -> tuple[Array, Array]:
        """Position (3,) and velocity (3,) predicted to ``t``."""
        assert self.t is not None
        x, _ = self._predict(max(t - self.t, 0.0))
        return x[:, 0].copy(), x[:, 1].copy()


@dataclass
class PrecLand:
    """The state machine (module docstring). ``params``: the autopilot's parameters (read each step,
    as PX4 reads its own); ``mode``: OPPORTUNISTIC or REQUIRED."""

    params: object
    mode: int = REQUIRED
    state: str = "start"
    since: float = 0.0
    searches: int = 0
    hold_z: float | None = None
    last_v_target: Array = field(default_factory=lambda: np.zeros(3))
    events: list[str] = field(default_factory=list)

    def _p(self, name: str) -> float:
        return float(self.params[name])  # type: ignore[index]

    def _go(self, now: float, state: str, why: str = "") -> None:
        if state != self.state:
            self.events.append(f"precland: {self.state} -> {state}{': ' + why if why else ''}")
        self.state, self.since = state, now

    def start(self, now: float, p_est: Array) -> None:
        self.state, self.since, self.searches = "start", now, 0
        self.hold_z = float(p_est[2])
        self.events.append("precland: start")

    def step(self, now: float, p_est: Array, est: LandingTargetEstimator | None, home: Array,
             landed: bool) -> Array:
        """The velocity setpoint (world, 3,) for this step."""
        kp = self._p("MPC_XY_P")
        v_land = self._p("MPC_LAND_SPEED")
        usable = est is not None and est.t_meas is not None and now - est.t_meas <= self._p("PLD_BTOUT")
        pt = vt = None
        if usable:
            assert est is not None
            pt, vt = est.at(now)
            self.last_v_target = vt.copy()
        if landed and self.state not in ("start", "search"):
            self._go(now, "done", "landed")
        if self.hold_z is None:
            self.hold_z = float(p_est[2])
        st = self.state
        if st == "start":
            if usable:
                self.hold_z = float(p_est[2])
                self._go(now, "horizontal_approach", "target in view")
            elif self.mode == OPPORTUNISTIC:
                self._go(now, "fallback", "no target (opportunistic): normal landing")
            elif self.searches >= int(self._p("PLD_MAX_SRCH")):
                self._go(now, "fallback", f"target not found in {self.searches} searches: normal landing")
            else:
                self.searches += 1
                self._go(now, "search", f"search {self.searches}/{int(self._p('PLD_MAX_SRCH'))}: climbing")
        elif st == "horizontal_approach":
            if not usable:
                self._go(now, "start", "target lost")
            else:
                assert pt is not None
                if float(np.hypot(*(p_est[:2] - pt[:2]))) < self._p("PLD_HACC_RAD"):
                    self._go(now, "descend_above_target", "over the target")
        elif st == "descend_above_target":
            if not usable:
                h = p_est[2] - (est.x[2, 0] if est is not None and est.t is not None else home[2])
                if h < self._p("PLD_FAPPR_ALT"):
                    self._go(now, "final_approach", "target lost close above it")
                else:
                    self._go(now, "start", "target lost")
        elif st == "search":
            if usable:
                self.hold_z = float(p_est[2])
                self._go(now, "horizontal_approach", "target found")
            elif now - self.since > self._p("PLD_SRCH_TOUT"):
                self._go(now, "start", "search timed out")
        # the setpoint of the state we are in now
        st = self.state
        v = np.zeros(3)
        if st in ("horizontal_approach", "descend_above_target") and pt is not None and vt is not None:
            v[:2] = kp * (pt[:2] - p_est[:2]) + vt[:2]
            if st == "horizontal_approach":
                assert self.hold_z is not None
                v[2] = float(np.clip(1.5 * (self.hold_z - p_est[2]), -1.0, 1.0))
            else:
                v[2] = vt[2] - v_land
        elif st == "final_approach":
            v[:2] = self.last_v_target[:2]
            v[2] = self.last_v_target[2] - v_land
        elif st == "search":
            z = float(home[2]) + self._p("PLD_SRCH_ALT")
            v[2] = float(np.clip(1.5 * (z - p_est[2]), -1.0, 1.0))
        elif st in ("fallback", "done"):  # down, and kept down until the disarm
            v[2] = -v_land
        elif st == "start":
            assert self.hold_z is not None
            v[2] = float(np.clip(1.5 * (self.hold_z - p_est[2]), -1.0, 1.0))
        return v
