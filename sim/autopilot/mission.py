"""The MAVLink mission protocol, as a ground station runs it against PX4: list, download, upload,
clear, set current (https://mavlink.io/en/services/mission.html), for the mission, geofence and
rally lists. Items are stored, not flown: the mock flies offboard, and the protocol is what
QGroundControl's connection sequence and mission editors need answered."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable

from uavtrack.adapters.mavlink import mav

MAX_ITEMS = 500


@dataclass(frozen=True)
class MissionItem:
    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    params: tuple[float, float, float, float]
    x: int  # latitude * 1e7 (or local x * 1e4)
    y: int
    z: float
    mission_type: int


@dataclass
class _Upload:
    count: int
    mission_type: int
    peer: tuple[int, int]
    items: list[MissionItem] = field(default_factory=list)


class MissionServer:
    """Answers the mission messages addressed to this autopilot. ``send(msg)`` sends an encoded
    message, ``enc`` is the encoder (``MavEndpoint.mav``)."""

    def __init__(self, enc: Any, send: Callable[[Any], None], counts: Counter[str]):
        self.enc, self.send, self.counts = enc, send, counts
        self.lists: dict[int, list[MissionItem]] = {mav.MAV_MISSION_TYPE_MISSION: [], mav.MAV_MISSION_TYPE_FENCE: [],
                                                    mav.MAV_MISSION_TYPE_RALLY: []}
        self.upload: _Upload | None = None
        self.current = 0

    def _ack(self, peer: tuple[int, int], result: int, mission_type: int) -> None:
        self.send(self.enc.mission_ack_encode(peer[0], peer[1], result, mission_type))

    def _type(self, m: Any) -> int | None:
        t = int(getattr(m, "mission_type", 0))
        return t if t in self.lists else None

    def handle(self, m: Any) -> bool:
        """One message of the protocol (already checked to be for us); False if it is not one."""
        t = m.get_type()
        peer = (m.get_srcSystem(), m.get_srcComponent())
        if t not in ("MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_COUNT",
                     "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT", "MISSION_ACK"):
            return False
        self.counts[f"mission_{t.lower()}"] += 1
        if t == "MISSION_ACK":  # the end of a download: nothing to answer
            return True
        if t == "MISSION_SET_CURRENT":
            items = self.lists[mav.MAV_MISSION_TYPE_MISSION]
            if 0 <= m.seq < max(len(items), 1):
                self.current = int(m.seq)
            self.send(self.enc.mission_current_encode(self.current))
            return True
        mtype = self._type(m)
        if mtype is None:
            self._ack(peer, mav.MAV_MISSION_UNSUPPORTED, int(getattr(m, "mission_type", 0)) & 0xFF)
            return True
        if t == "MISSION_REQUEST_LIST":
            self.send(self.enc.mission_count_encode(peer[0], peer[1], len(self.lists[mtype]), mtype))
        elif t in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            items = self.lists[mtype]
            if not 0 <= m.seq < len(items):
                self._ack(peer, mav.MAV_MISSION_INVALID_SEQUENCE, mtype)
            else:
                it = items[m.seq]
                self.send(self.enc.mission_item_int_encode(peer[0], peer[1], it.seq, it.frame, it.command,
                                                           int(it.seq == self.current), it.autocontinue, *it.params,
                                                           it.x, it.y, it.z, mtype))
        elif t == "MISSION_COUNT":
            if not 0 <= m.count <= MAX_ITEMS:
                self._ack(peer, mav.MAV_MISSION_NO_SPACE, mtype)
            elif m.count == 0:
                self.lists[mtype] = []
                self.upload = None
                self._ack(peer, mav.MAV_MISSION_ACCEPTED, mtype)
            else:
                self.upload = _Upload(int(m.count), mtype, peer)
                self.send(self.enc.mission_request_int_encode(peer[0], peer[1], 0, mtype))
        elif t in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            self._item(m, mtype, peer)
        elif t == "MISSION_CLEAR_ALL":
            self.lists[mtype] = []
            self.upload = None
            self._ack(peer, mav.MAV_MISSION_ACCEPTED, mtype)
        return True

    def _item(self, m: Any, mtype: int, peer: tuple[int, int]) -> None:
        up = self.upload
        if up is None or up.mission_type != mtype or up.peer != peer:
            self.counts["mission_item_unexpected"] += 1
            self._ack(peer, mav.MAV_MISSION_DENIED, mtype)
            return
        if m.seq != len(up.items):  # out of order or repeated: ask again for the one we need
            self.send(self.enc.mission_request_int_encode(peer[0], peer[1], len(up.items), mtype))
            return
        vals = [m.param1, m.param2, m.param3, m.param4, m.z]
        if m.get_type() == "MISSION_ITEM":  # float x, y: lat/lon in degrees (or local metres)
            vals += [m.x, m.y]
        if not all(math.isfinite(v) for v in vals):
            self.upload = None
            self._ack(peer, mav.MAV_MISSION_INVALID, mtype)
            return
        if m.get_type() == "MISSION_ITEM":
            scale = 1e7 if m.frame in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT) else 1e4
            if abs(m.x) * scale > 2**31 - 1 or abs(m.y) * scale > 2**31 - 1:
                self.upload = None
                self._ack(peer, mav.MAV_MISSION_INVALID, mtype)
                return
            x, y = int(round(m.x * scale)), int(round(m.y * scale))
        else:
            x, y = int(m.x), int(m.y)
        up.items.append(MissionItem(int(m.seq), int(m.frame), int(m.command), int(m.current), int(m.autocontinue),
                                    (float(m.param1), float(m.param2), float(m.param3), float(m.param4)), x, y,
                                    float(m.z), mtype))
        if len(up.items) < up.count:
            self.send(self.enc.mission_request_int_encode(peer[0], peer[1], len(up.items), mtype))
        else:
            self.lists[mtype] = up.items
            self.upload = None
            if mtype == mav.MAV_MISSION_TYPE_MISSION:
                self.current = 0
            self._ack(peer, mav.MAV_MISSION_ACCEPTED, mtype)
