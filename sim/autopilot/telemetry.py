"""The mock autopilot's telemetry: which messages it streams at what interval, and how each is
built from its state (HEARTBEAT, SYS_STATUS, ATTITUDE, LOCAL_POSITION_NED, EXTENDED_SYS_STATE,
HIGHRES_IMU, GLOBAL_POSITION_INT, HOME_POSITION, AUTOPILOT_VERSION on request). NED/FRD
conversions at this boundary come from ``uavtrack.adapters.mavlink``."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from uavtrack.adapters import mavlink as ml
from uavtrack.adapters.mavlink import mav
from uavtrack.frames import rpy_from_R

if TYPE_CHECKING:
    from sim.autopilot.core import MockAutopilot

HOME_LAT, HOME_LON, HOME_ALT = 47.397742, 8.545594, 488.0  # PX4 SITL's default home (Zurich)


def _i32(x: float) -> int:
    """An int32 field, saturated (the state is checked where it comes in; this is the last guard)."""
    return int(min(max(x, -(2**31)), 2**31 - 1)) if math.isfinite(x) else 0


def _i16(x: float) -> int:
    return int(min(max(x, -(2**15)), 2**15 - 1)) if math.isfinite(x) else 0


class Telemetry:
    """The streams of one :class:`MockAutopilot` (default intervals as PX4 SITL's onboard link)."""

    def __init__(self, ap: "MockAutopilot"):
        self.ap = ap
        self.intervals: dict[int, float] = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0, mav.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
            mav.MAVLINK_MSG_ID_ATTITUDE: 0.05, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.05,
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.5, mav.MAVLINK_MSG_ID_HIGHRES_IMU: 0.05,
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.2, mav.MAVLINK_MSG_ID_HOME_POSITION: 2.0,
        }
        self.next_send: dict[int, float] = {k: ap.now for k in self.intervals}

    def send(self, mid: int) -> bool:
        """Send message ``mid`` now; False for one this autopilot does not produce."""
        ap = self.ap
        e, s = ap.ep.mav, ap.state
        tb = int((ap.now - ap.t0) * 1e3) & 0xFFFFFFFF
        tus = int((ap.now - ap.t0) * 1e6)
        if mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
            if ap.mode in ("offboard", "takeoff", "land", "hold", "precland"):
                base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED | mav.MAV_MODE_FLAG_AUTO_ENABLED * (ap.mode != "offboard")
            if ap.armed:
                base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
            kind = mav.MAV_AUTOPILOT_PX4 if ap.modes.flavour == "px4" else mav.MAV_AUTOPILOT_ARDUPILOTMEGA
            status = mav.MAV_STATE_ACTIVE if ap.armed else mav.MAV_STATE_STANDBY
            ap.ep.send(e.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, kind, base, ap.modes.custom_mode(ap.mode), status))
        elif mid == mav.MAVLINK_MSG_ID_SYS_STATUS:
            sensors = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL |
                       mav.MAV_SYS_STATUS_SENSOR_3D_MAG | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE |
                       mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION | mav.MAV_SYS_STATUS_AHRS | mav.MAV_SYS_STATUS_GEOFENCE)
            health = sensors if ap.est.vision_used else sensors & ~mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION
            if ap.outside_fence(ap.est.p_est):  # ground stations show the fence bit as breach / OK
                health &= ~mav.MAV_SYS_STATUS_GEOFENCE
            drop = sum(ap.ep.counts[k] for k in ("bad_data", "bad_crc", "unknown_id", "rejected_signature"))
            ap.ep.send(e.sys_status_encode(sensors, sensors, health, 200, 12600, -1, 100, min(drop, 65535), 0, 0, 0, 0, 0))
        elif mid == mav.MAVLINK_MSG_ID_ATTITUDE:
            R = ml.R_ned_frd_from_world_body(s.R_world_body())
            r, p, y = rpy_from_R(R)
            w = ml.frd_from_flu(s.w_body())
            ap.ep.send(e.attitude_encode(tb, r, p, y, *w))
        elif mid == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p = ml.ned_from_world(ap.est.p_est - ap.home)
            v = ml.ned_from_world(ap.v_est)
            ap.ep.send(e.local_position_ned_encode(tb, *p, *v))
        elif mid == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            ap.ep.send(e.extended_sys_state_encode(mav.MAV_VTOL_STATE_UNDEFINED, ap.landed_state()))
        elif mid == mav.MAVLINK_MSG_ID_HIGHRES_IMU:
            a = ml.frd_from_flu(s.specific_force_body())
            w = ml.frd_from_flu(s.w_body())
            ap.ep.send(e.highres_imu_encode(tus, *a, *w, 0.2, 0.0, 0.4, 1013.0, 0.0, 0.0, 25.0, 0x1FFF))
        elif mid == mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            ned = ml.ned_from_world(ap.est.p_est - ap.home)
            lat = HOME_LAT + math.degrees(ned[0] / 6378137.0)
            lon = HOME_LON + math.degrees(ned[1] / (6378137.0 * math.cos(math.radians(HOME_LAT))))
            v = ml.ned_from_world(ap.v_est)
            hdg = int(math.degrees(ml.yaw_ned_from_world(s.yaw)) % 360 * 100)
            ap.ep.send(e.global_position_int_encode(tb, _i32(lat * 1e7), _i32(lon * 1e7), _i32((HOME_ALT - ned[2]) * 1e3),
                                                    _i32(-ned[2] * 1e3), _i16(v[0] * 100), _i16(v[1] * 100), _i16(v[2] * 100),
                                                    hdg))
        elif mid == mav.MAVLINK_MSG_ID_HOME_POSITION:
            ap.ep.send(e.home_position_encode(int(HOME_LAT * 1e7), int(HOME_LON * 1e7), int(HOME_ALT * 1e3),
                                                0, 0, 0, [1, 0, 0, 0], 0, 0, 0))
        elif mid == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED |
                    mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT |
                    mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
            ap.ep.send(e.autopilot_version_encode(caps, 0x01100000, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 1, [0] * 18))
        else:
            return False
        return True

    def tick(self) -> None:
        """Send what is due at the autopilot's time."""
        now = self.ap.now
        for mid, iv in list(self.intervals.items()):
            if now + 1e-9 >= self.next_send.get(mid, now):
                self.send(mid)
                self.next_send[mid] = max(self.next_send.get(mid, now) + iv, now)

    def set_interval(self, mid: int, interval_us: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL: < 0 stops the stream, > 0 sets its period (0: default, kept)."""
        if interval_us < 0:
            self.intervals.pop(mid, None)
        elif interval_us > 0:
            self.intervals[mid] = interval_us * 1e-6
            self.next_send[mid] = self.ap.now

