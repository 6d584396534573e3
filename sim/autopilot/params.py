"""The mock autopilot's parameters and the MAVLink parameter protocol over them
(PARAM_REQUEST_LIST, PARAM_REQUEST_READ, PARAM_SET -> PARAM_VALUE)."""

from __future__ import annotations

import math
from collections import Counter
from typing import Any, Callable

from uavtrack.adapters.mavlink import mav

DEFAULT_PARAMS: dict[str, float] = {
    "COM_OF_LOSS_T": 1.0,  # offboard loss timeout [s] (PX4 default)
    "UT_FS_LAND_T": 3.0,  # hold this long after offboard loss, then land [s]
    "COM_DISARM_LAND": 2.0,  # disarm after landing [s]
    "COM_DISARM_PRFLT": 10.0,  # disarm when armed on the ground without taking off [s] (PX4 default)
    "GF_MAX_HOR_DIST": 6.0,  # geofence radius from home [m]
    "GF_MAX_VER_DIST": 4.0,  # geofence height [m]
    "MIS_TAKEOFF_ALT": 1.5,  # default take-off height [m]
    "MPC_LAND_SPEED": 0.5,  # [m/s]
    "MPC_XY_P": 1.0,  # position gain [1/s]
    "MPC_XY_VEL_I_ACC": 0.4,  # horizontal velocity loop's integral gain [1/s^2] (PX4 default): takes out wind
    "MPC_Z_VEL_I_ACC": 2.0,  # vertical velocity loop's integral gain [1/s^2] (PX4 default): takes out ground effect
    "EKF2_EV_DELAY": 0.0,
    "EKF2_EV_CTRL": 15.0,
    "EKF2_EVP_NOISE": 0.1,  # the least noise assumed of a vision position [m] (PX4 default; a floor on the reported)
    "EKF2_EVV_NOISE": 0.1,  # the same for a vision velocity [m/s]
    "EKF2_EVP_GATE": 5.0,  # the vision innovation gate [standard deviations]
    "SYSID_THISMAV": 1.0,
    # the simulated accelerometer's white noise (vibration included) [m/s^2/sqrt(Hz)]; its bias walks
    # at a tenth of it per sqrt(s) (as PX4 SITL's SIM_* parameters: the simulator's, not the EKF's;
    # 0 flies on a perfect IMU, which shows what the autopilot's velocity estimate costs)
    "SIM_ACC_NOISE": 0.02,
    # precision landing (sim/autopilot/precland.py; PX4's defaults)
    "PLD_BTOUT": 5.0,  # landing target timeout [s]
    "PLD_HACC_RAD": 0.2,  # horizontal acceptance radius before the descent [m]
    "PLD_FAPPR_ALT": 0.1,  # final approach height: a target lost below it lands straight down [m]
    "PLD_SRCH_ALT": 10.0,  # search height above home [m]
    "PLD_SRCH_TOUT": 10.0,  # search timeout [s]
    "PLD_MAX_SRCH": 3.0,  # searches before the normal landing
    "LTEST_MODE": 0.0,  # landing target: 0 moving, 1 stationary
    "LTEST_ACC_UNC": 10.0,  # the target's acceleration noise [(m/s^2)^2/Hz]
    "LTEST_MEAS_UNC": 0.005,  # measurement variance at 1 m over it [m^2]
}
# the values each parameter may take (PX4's ranges where it has them); a PARAM_SET outside is refused
PARAM_RANGES: dict[str, tuple[float, float]] = {
    "COM_OF_LOSS_T": (0.0, 60.0), "UT_FS_LAND_T": (0.0, 300.0), "COM_DISARM_LAND": (-1.0, 20.0),
    "COM_DISARM_PRFLT": (-1.0, 20.0), "GF_MAX_HOR_DIST": (0.0, 10000.0), "GF_MAX_VER_DIST": (0.0, 10000.0),
    "MIS_TAKEOFF_ALT": (0.0, 100.0), "MPC_LAND_SPEED": (0.1, 10.0), "MPC_XY_P": (0.0, 10.0),
    "MPC_XY_VEL_I_ACC": (0.0, 60.0), "MPC_Z_VEL_I_ACC": (0.0, 60.0),
    "EKF2_EV_DELAY": (0.0, 300.0), "EKF2_EV_CTRL": (0.0, 15.0),
    "EKF2_EVP_NOISE": (0.01, 10.0), "EKF2_EVV_NOISE": (0.01, 10.0), "EKF2_EVP_GATE": (1.0, 10.0), "SYSID_THISMAV": (1.0, 250.0),
    "SIM_ACC_NOISE": (0.0, 1.0),
    "PLD_BTOUT": (0.0, 50.0), "PLD_HACC_RAD": (0.0, 10.0), "PLD_FAPPR_ALT": (0.0, 10.0),
    "PLD_SRCH_ALT": (0.0, 100.0), "PLD_SRCH_TOUT": (0.0, 100.0), "PLD_MAX_SRCH": (0.0, 100.0),
    "LTEST_MODE": (0.0, 1.0), "LTEST_ACC_UNC": (0.0, 100.0), "LTEST_MEAS_UNC": (0.0, 10.0),
}


def param_name(raw: Any) -> str:
    """A param_id field as text (pymavlink gives str or bytes, NUL-padded)."""
    return (raw if isinstance(raw, str) else bytes(raw).decode(errors="replace")).rstrip("\x00")


class Parameters:
    """Named float parameters in a fixed order (their index), and the protocol's answers.

    ``send(msg)`` sends an encoded message; ``mav`` is the encoder (``MavEndpoint.mav``)."""

    def __init__(self, overrides: dict[str, float] | None, sysid: int, counts: Counter[str]):
        self.values = dict(DEFAULT_PARAMS)
        self.values.update(overrides or {})
        self.values["SYSID_THISMAV"] = float(sysid)
        self.counts = counts

    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def __setitem__(self, name: str, value: float) -> None:
        self.values[name] = float(value)

    def __contains__(self, name: object) -> bool:
        return name in self.values

    def __iter__(self):
        return iter(self.values)

    def __len__(self) -> int:
        return len(self.values)

    def names(self) -> list[str]:
        return list(self.values)

    def _value(self, enc: Any, name: str) -> Any:
        return enc.param_value_encode(name.encode(), self.values[name], mav.MAV_PARAM_TYPE_REAL32, len(self.values),
                                      self.names().index(name))

    def request_list(self, enc: Any, send: Callable[[Any], None]) -> None:
        for name in self.values:
            send(self._value(enc, name))

    def request_read(self, m: Any, enc: Any, send: Callable[[Any], None]) -> None:
        names = self.names()
        pid = param_name(m.param_id)
        if 0 <= m.param_index < len(names):
            send(self._value(enc, names[m.param_index]))
        elif pid in self.values:
            send(self._value(enc, pid))
        else:
            self.counts["param_unknown"] += 1

    def valid(self, name: str, value: float) -> bool:
        lo, hi = PARAM_RANGES.get(name, (-math.inf, math.inf))
        return math.isfinite(value) and lo <= value <= hi

    def set(self, m: Any, enc: Any, send: Callable[[Any], None]) -> str:
        """PARAM_SET: a known name with a value in range is taken; every answer is the PARAM_VALUE
        with the value now in force (PX4's rule: a refused value is answered with the current one).
        Returns "ok", "rejected" or "unknown" (no answer possible: there is no such index)."""
        pid = param_name(m.param_id)
        if pid not in self.values:
            self.counts["param_unknown"] += 1
            return "unknown"
        value = float(m.param_value)
        ok = self.valid(pid, value)
        if ok:
            self.values[pid] = value
        else:
            self.counts["param_rejected"] += 1
        send(self._value(enc, pid))
        return "ok" if ok else "rejected"
