"""Mode encodings of the mock autopilot: PX4's (main << 16 | sub << 24 in ``custom_mode``) and
ArduCopter's (the mode number), with the decoding of SET_MODE and MAV_CMD_DO_SET_MODE."""

from __future__ import annotations

import math

from uavtrack.errors import UavtrackError

PX4_MODES = {"manual": (1, 0), "hold": (4, 3), "takeoff": (4, 2), "land": (4, 6), "offboard": (6, 0),
             "position": (3, 0), "altitude": (2, 0), "precland": (4, 9)}
# ArduCopter lands precisely in LAND itself (PLND_ENABLED): "precland" reports as LAND
APM_MODES = {"manual": 0, "hold": 5, "takeoff": 4, "land": 9, "offboard": 4, "position": 16, "altitude": 2,
             "precland": 9}
FLAVOURS = ("px4", "ardupilot")


class ModeCodec:
    """Our mode names <-> one flavour's numbers."""

    def __init__(self, flavour: str):
        if flavour not in FLAVOURS:
            raise UavtrackError(f"unknown autopilot flavour {flavour!r} ({', '.join(FLAVOURS)})")
        self.flavour = flavour

    @property
    def initial(self) -> str:
        """The mode on the ground after boot (PX4 holds; ArduCopter starts in STABILIZE)."""
        return "hold" if self.flavour == "px4" else "manual"

    @property
    def after_landing(self) -> str:
        """The mode once a landing has disarmed the vehicle."""
        return "hold" if self.flavour == "px4" else "land"

    def custom_mode(self, mode: str) -> int:
        """HEARTBEAT.custom_mode of ``mode``."""
        if self.flavour == "px4":
            main, sub = PX4_MODES[mode]
            return (main << 16) | (sub << 24)
        return APM_MODES[mode]

    def from_command(self, base: float, custom: float, sub: float) -> str | None:
        """The mode MAV_CMD_DO_SET_MODE's params (base mode, custom main mode, custom sub mode) ask for."""
        if self.flavour == "px4":
            key = (int(custom) if math.isfinite(custom) else -1, int(sub) if math.isfinite(sub) else 0)
            for name, mm in PX4_MODES.items():
                if mm == key or (key[0] == mm[0] and mm[0] != 4 and key[1] == 0):
                    return name
            return None
        for name, num in APM_MODES.items():
            if math.isfinite(custom) and int(custom) == num:
                return "offboard" if num == 4 else name
        return None

    def from_set_mode(self, base_mode: int, custom_mode: int) -> str | None:
        """The mode a SET_MODE message asks for."""
        if self.flavour == "px4":
            return self.from_command(base_mode, float((custom_mode >> 16) & 0xFF), float((custom_mode >> 24) & 0xFF))
        return self.from_command(base_mode, float(custom_mode), 0.0)
