"""The companion loop: fused estimate -> PBVS controller -> MAVLink bridge (arming, mode, setpoints, vision).

One :meth:`Companion.step` per estimate (each external frame set, 30 Hz): the controller's command
is streamed as a velocity setpoint (always, so the autopilot may enter offboard), the estimate is
sent as external vision, and the controller's requests become commands: ``fly`` arms and then
switches to offboard/guided, ``disarm`` disarms after touchdown, ``precland`` hands the landing to
the autopilot (MAV_CMD_NAV_LAND, precision land mode required). Driven by
:class:`uavtrack.run.CompanionRun` in ``uavtrack fly`` (closed loop) and ``uavtrack replay``
(open loop on a recorded log).
"""

from __future__ import annotations

from uavtrack.adapters.mavlink import mav
from uavtrack.bridge import MavlinkBridge
from uavtrack.core.servo import PbvsController, ServoCommand
from uavtrack.model import FusedEstimate, PoseEstimate


class Companion:
    def __init__(self, bridge: MavlinkBridge, controller: PbvsController, send_vision: bool = True):
        self.bridge = bridge
        self.ctl = controller
        self.send_vision = send_vision

    def step(self, now: float, est: PoseEstimate | None) -> ServoCommand:
        """``now`` [s] on the bridge's clock; ``est`` the current fused (or rig) estimate."""
        br, ctl = self.bridge, self.ctl
        br.tick(now)
        t_ns = est.t_ns if est is not None else int(now * 1e9)
        landed = br.ap.landed and ctl.state in ("final", "touchdown", "flare", "precland")
        if est is None:
            cmd = ctl.update(t_ns, None, None, False, landed)
        else:
            # a rig estimate is external by definition; a fused one while the rig is among its inputs
            external = est.external if isinstance(est, FusedEstimate) else True
            vel = est.velocity if isinstance(est, FusedEstimate) else None
            # the estimate's age as the setpoint leaves, on this clock (the controller predicts over it)
            cmd = ctl.update(t_ns, est.T_world_body, est.cov, est.valid, landed, external, velocity=vel,
                             age_s=max(now - est.t_ns * 1e-9, 0.0))
        br.send_velocity(cmd.v_world, cmd.yaw_rate, force=True, a_world=cmd.a_world)
        if self.send_vision and est is not None and est.valid:
            fused = isinstance(est, FusedEstimate)
            # ODOMETRY's quality: 100 anchored by the rig now, 50 on odometry + IMU alone
            quality = 100 if not fused or est.external else 50
            br.send_vision(est.t_ns, est.T_world_body, est.cov, velocity=est.velocity if fused else None,
                           velocity_cov=est.velocity_cov if fused else None, quality=quality,
                           reset_counter=est.resets if fused else 0)
        if cmd.request == "fly" and br.ap.seen:
            if not br.ap.armed:
                br.arm()
            elif not br.ap.offboard:
                br.set_offboard()
        elif cmd.request == "disarm" and br.ap.armed:
            br.disarm()
        elif cmd.request == "precland" and br.ap.armed and br.last_result("precision_land") != mav.MAV_RESULT_ACCEPTED:
            br.precision_land()
        if ctl.state in ("touchdown", "precland") and br.ap.seen and not br.ap.armed:
            ctl.disarmed(t_ns)
        return cmd
