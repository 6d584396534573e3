"""The mock autopilot against a hostile and clumsy world (issue: reliability): signing on a
simulated clock, extreme field values, forged signatures, failsafes on the ground, messages for
other systems, COMMAND_INT, the mission protocol, parameter answers, PX4's disarm rules,
ArduPilot's GUIDED, unknown ids; and a fuzz of every message type it handles."""

from __future__ import annotations

import math
import os
import struct

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"

from sim.autopilot import MockAutopilot  # noqa: E402
from test_autopilot import DT, Lockstep  # noqa: E402
from uavtrack.adapters.mavlink import (MavEndpoint, SigningConfig, memory_pair, mav,  # noqa: E402
                                       signing_key_from_passphrase, signing_timestamp_now)

KEY = signing_key_from_passphrase("right")


def test_signing_works_on_a_simulated_clock_that_starts_at_zero() -> None:
    a, b = memory_pair()
    ap = MockAutopilot(a, signing=SigningConfig(KEY), now=0.0)
    cl = MavEndpoint(b, 255, 0, SigningConfig(KEY))
    for _ in range(300):
        ap.step(DT)  # sends heartbeats, signed
    msgs = cl.poll()
    assert any(m.get_type() == "HEARTBEAT" for m in msgs) and cl.counts["bad_signature"] == 0
    # the timestamp is the wall clock's (10 us since 2015), whatever the autopilot's clock
    assert abs(ap.ep.mav.signing.timestamp - signing_timestamp_now()) < 60 * 1e5


@pytest.mark.parametrize("msg", ["vision", "odometry_z", "odometry_nan", "vision_far_first"])
def test_extreme_vision_fields_never_touch_the_state(msg: str) -> None:
    s = Lockstep()
    s.run(0.5)
    p0 = s.ap.p_est.copy()
    enc = s.cl.mav
    if msg == "vision":
        m = enc.vision_position_estimate_encode(0, 1e8, 1e8, 0, 0, 0, 0, [0.0] * 21, 0)
    elif msg == "odometry_z":
        m = enc.odometry_encode(0, mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_FRD, 0, 0, -1e9, [1, 0, 0, 0],
                                0, 0, 0, 0, 0, 0, [0.0] * 21, [0.0] * 21, 0, 0, 0)
    elif msg == "odometry_nan":
        m = enc.odometry_encode(0, mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_FRD, 0, 0, 0, [math.nan, 0, 0, 0],
                                0, 0, 0, 0, 0, 0, [0.0] * 21, [0.0] * 21, 0, 0, 0)
    else:  # a first fix 50 m from where the autopilot knows it is: gated like every later one
        m = enc.vision_position_estimate_encode(0, 50.0, 0.0, -p0[2], 0, 0, 0, [0.0] * 21, 0)
    for _ in range(5):
        s.cl.send(m)
        s.run(0.3)  # GLOBAL_POSITION_INT goes out every 0.2 s: it used to overflow here
    assert np.allclose(s.ap.p_est, p0, atol=0.05) and s.ap.vision_count == 0
    assert s.ap.counts["vision_rejected"] == 5


def _forge(enc: MavEndpoint, msg, timestamp: int, key: bytes) -> bytes:
    """``msg`` packed and signed with ``key`` at ``timestamp`` (link 0), as a forger would."""
    s = enc.mav.signing
    s.secret_key, s.sign_outgoing, s.timestamp, s.link_id = key, True, timestamp, 0
    return msg.pack(enc.mav)


@pytest.mark.parametrize("permissive", [False, True])
def test_a_forged_packet_with_a_huge_timestamp_does_not_lock_the_real_client_out(permissive: bool) -> None:
    a, b = memory_pair()
    ap = MockAutopilot(a, signing=SigningConfig(KEY, permissive))
    good = MavEndpoint(b, 255, 0, SigningConfig(KEY))
    forger = MavEndpoint(memory_pair()[0], 255, 0)  # same system and component as the real client

    def heartbeats(n: int) -> int:
        before = ap.counts["rx_HEARTBEAT"]
        for _ in range(n):
            good.send(good.mav.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0))
            ap.step(DT)
        return ap.counts["rx_HEARTBEAT"] - before

    assert heartbeats(3) == 3
    hb = forger.mav.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    b.send(_forge(forger, hb, 2**47, signing_key_from_passphrase("wrong")))
    ap.step(DT)
    assert ap.ep.counts["bad_signature"] >= 1
    assert heartbeats(3) == 3  # the real client still gets in
    # a replayed (old) packet of the real client is refused
    old = good.mav.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    raw = _forge(forger, old, good.mav.signing.timestamp - 3, KEY)  # older than the stream's last stamp
    b.send(raw)
    ap.step(DT)
    assert ap.ep.counts["replayed_signature"] == 1


def test_offboard_loss_on_the_ground_disarms_once_and_is_quiet() -> None:
    s = Lockstep(params={"COM_DISARM_PRFLT": 2.0})
    s.run(1.0)
    s.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    s.run(0.3, lambda: s.velocity(vz_ned=0.0))
    assert s.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_ACCEPTED
    s.msgs = []
    s.run(20.0)  # the offboard client is gone, the vehicle never left the ground
    texts = [m.text for m in s.msgs if m.get_type() == "STATUSTEXT"]
    assert not s.ap.armed and s.ap.failsafe_t is None
    assert len(texts) < 10, texts
    assert "failsafe: landing" not in texts


def test_messages_for_another_system_are_ignored() -> None:
    s = Lockstep()
    s.run(1.0)
    mode0, p0 = s.ap.mode, s.ap.params["COM_OF_LOSS_T"]
    s.cl.send(s.cl.mav.set_mode_encode(2, 1, (6 << 16)))
    s.cl.send(s.cl.mav.param_set_encode(2, 1, b"COM_OF_LOSS_T", 5.0, mav.MAV_PARAM_TYPE_REAL32))
    s.cl.send(s.cl.mav.param_set_encode(1, 42, b"COM_OF_LOSS_T", 5.0, mav.MAV_PARAM_TYPE_REAL32))
    s.cl.send(s.cl.mav.command_int_encode(2, 1, 0, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 1, 0, 0, 0, 0, 0, 0))
    s.msgs = []
    s.run(0.05)
    assert s.ap.mode == mode0 and s.ap.params["COM_OF_LOSS_T"] == p0 and not s.ap.armed
    assert not [m for m in s.msgs if m.get_type() in ("COMMAND_ACK", "PARAM_VALUE")]
    assert s.ap.counts["not_for_us"] == 4


def test_command_int_does_what_command_long_does() -> None:
    s = Lockstep()
    s.run(1.0)
    s.cl.send(s.cl.mav.command_int_encode(1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                          mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 1, 0, 0, 0, 0, 0, 0))
    s.msgs = []
    s.run(0.02)
    ack = [m for m in s.msgs if m.get_type() == "COMMAND_ACK"]
    assert ack and ack[0].result == mav.MAV_RESULT_ACCEPTED and s.ap.armed
    s.cl.send(s.cl.mav.command_int_encode(1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav.MAV_CMD_NAV_TAKEOFF,
                                          0, 0, 0, 0, 0, math.nan, 0, 0, 1.0))
    s.run(4.0)
    assert s.ap.state.p_world[2] > 0.9


def test_set_mode_is_answered_and_bad_param_set_gets_the_current_value() -> None:
    s = Lockstep()
    s.run(1.0)
    s.cl.send(s.cl.mav.set_mode_encode(1, 1, (6 << 16)))  # offboard, no setpoints: refused, and said so
    s.msgs = []
    s.run(0.02)
    ack = [m for m in s.msgs if m.get_type() == "COMMAND_ACK" and m.command == mav.MAV_CMD_DO_SET_MODE]
    assert ack and ack[0].result == mav.MAV_RESULT_TEMPORARILY_REJECTED
    for bad in (-5.0, math.nan, 1e9):
        s.cl.send(s.cl.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", bad, mav.MAV_PARAM_TYPE_REAL32))
        s.msgs = []
        s.run(0.02)
        pv = [m for m in s.msgs if m.get_type() == "PARAM_VALUE"]
        assert pv and pv[0].param_value == pytest.approx(1.0) and s.ap.params["COM_OF_LOSS_T"] == 1.0
    s.cl.send(s.cl.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", 2.5, mav.MAV_PARAM_TYPE_REAL32))
    s.msgs = []
    s.run(0.02)
    assert [m.param_value for m in s.msgs if m.get_type() == "PARAM_VALUE"] == [2.5]


def test_preflight_auto_disarm_waits_com_disarm_prflt() -> None:
    s = Lockstep()
    s.run(1.0)
    s.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    s.run(5.0)
    assert s.ap.armed  # PX4 waits 10 s (COM_DISARM_PRFLT), not COM_DISARM_LAND's 2 s
    s.run(6.0)
    assert not s.ap.armed


def _mission_round_trip(s: Lockstep, n: int) -> list:
    enc = s.cl.mav
    s.cl.send(enc.mission_count_encode(1, 1, n, 0))
    s.msgs = []
    for _ in range(n + 2):
        s.run(0.01)
        reqs = [m for m in s.msgs if m.get_type() == "MISSION_REQUEST_INT"]
        if reqs:
            q = reqs[-1].seq
            s.msgs = []
            s.cl.send(enc.mission_item_int_encode(1, 1, q, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav.MAV_CMD_NAV_WAYPOINT,
                                                  0, 1, 0, 0, 0, 0, 473977000 + q, 85455000, 10.0 + q, 0))
    s.run(0.02)
    return s.msgs


def test_mission_protocol_list_upload_download_clear() -> None:
    s = Lockstep()
    s.cl.send(s.cl.mav.mission_request_list_encode(1, 1, 0))
    s.run(0.02)
    assert [m.count for m in s.msgs if m.get_type() == "MISSION_COUNT"] == [0]
    msgs = _mission_round_trip(s, 3)
    assert [m.type for m in msgs if m.get_type() == "MISSION_ACK"] == [mav.MAV_MISSION_ACCEPTED]
    s.msgs = []
    s.cl.send(s.cl.mav.mission_request_list_encode(1, 1, 0))
    s.run(0.02)
    assert [m.count for m in s.msgs if m.get_type() == "MISSION_COUNT"] == [3]
    got = []
    for q in range(3):
        s.msgs = []
        s.cl.send(s.cl.mav.mission_request_int_encode(1, 1, q, 0))
        s.run(0.02)
        got += [(m.seq, m.x, m.z) for m in s.msgs if m.get_type() == "MISSION_ITEM_INT"]
    assert got == [(q, 473977000 + q, 10.0 + q) for q in range(3)]
    s.msgs = []
    s.cl.send(s.cl.mav.mission_request_int_encode(1, 1, 7, 0))
    s.run(0.02)
    assert [m.type for m in s.msgs if m.get_type() == "MISSION_ACK"] == [mav.MAV_MISSION_INVALID_SEQUENCE]
    s.msgs = []
    s.cl.send(s.cl.mav.mission_clear_all_encode(1, 1, 0))
    s.run(0.02)
    assert [m.type for m in s.msgs if m.get_type() == "MISSION_ACK"] == [mav.MAV_MISSION_ACCEPTED]
    assert s.ap.mission.lists[0] == []
    s.msgs = []
    s.cl.send(s.cl.mav.mission_request_list_encode(1, 1, 1))  # the geofence list: empty, answered
    s.run(0.02)
    assert [m.count for m in s.msgs if m.get_type() == "MISSION_COUNT"] == [0]


def test_ardupilot_guided_arm_takeoff_as_mavproxy_does() -> None:
    """MAVProxy's ``mode guided; arm throttle; takeoff 1.5`` (no setpoint stream)."""
    s = Lockstep(flavour="ardupilot")
    s.run(1.0)
    s.cl.send(s.cl.mav.set_mode_encode(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4))  # GUIDED
    s.msgs = []
    s.run(0.02)
    assert [m.result for m in s.msgs if m.get_type() == "COMMAND_ACK"] == [mav.MAV_RESULT_ACCEPTED]
    assert s.ap.mode == "offboard"
    assert s.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert s.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.5) == mav.MAV_RESULT_ACCEPTED
    s.run(5.0)
    assert abs(s.ap.state.p_world[2] - (0.1 + 1.5)) < 0.1 and s.ap.armed
    assert s.ap.custom_mode() == 4  # still GUIDED, holding


def test_unknown_message_ids_count_as_unknown() -> None:
    s = Lockstep()
    hb = s.cl.mav.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(s.cl.mav)
    raw = bytearray(hb)
    raw[7:10] = (60000).to_bytes(3, "little")  # an id no dialect here knows (CRC cannot be checked)
    s.cl.transport.send(bytes(raw))
    s.run(0.01)
    assert s.ap.ep.counts["unknown_id"] == 1 and s.ap.ep.counts["received"] == 0


# -- fuzz: semantically valid messages with extreme values, every type handled --------------------------
HANDLED = ["COMMAND_LONG", "COMMAND_INT", "SET_MODE", "SET_POSITION_TARGET_LOCAL_NED", "VISION_POSITION_ESTIMATE",
           "ODOMETRY", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET", "MISSION_REQUEST_LIST",
           "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM",
           "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT", "MISSION_ACK", "HEARTBEAT", "SYSTEM_TIME", "TIMESYNC", "PING"]
_INT_RANGES = {"B": (0, 255), "b": (-128, 127), "H": (0, 65535), "h": (-32768, 32767), "I": (0, 2**32 - 1),
               "i": (-(2**31), 2**31 - 1), "Q": (0, 2**64 - 1), "q": (-(2**63), 2**63 - 1)}
_FLOATS = [0.0, -0.0, 1.0, -1.0, 1e38, -1e38, 3.4e38, math.nan, math.inf, -math.inf, 1e-45, 1e9, -1e9]


def _extreme(rng: np.random.Generator, fmt: str, n: int):
    """A value for a field of struct type ``fmt`` (n > 1: an array): the type's extremes mostly."""
    def one():
        if fmt in "fd":
            return float(rng.choice(_FLOATS))
        if fmt == "c" or fmt == "s":
            return bytes(rng.integers(0, 256, int(rng.integers(0, max(n, 1) + 1))).astype(np.uint8))
        lo, hi = _INT_RANGES[fmt]
        return int(rng.choice([lo, hi, 0, 1, lo + 1, hi - 1, (lo + hi) // 2]))
    if fmt in "cs":
        return one()
    return [one() for _ in range(n)] if n > 1 else one()


def _fuzz_message(enc, name: str, rng: np.random.Generator, sysid: int):
    cls = getattr(mav, f"MAVLink_{name.lower()}_message")
    fmts = bytes(cls.native_format[1:]).decode()  # wire order, after the byte-order mark
    spec = {n: (fmts[j], cls.array_lengths[j]) for j, n in enumerate(cls.ordered_fieldnames)}
    args = []
    for field in cls.fieldnames:
        f, alen = spec[field]
        if field in ("target_system",):
            args.append(int(rng.choice([sysid, 0, sysid + 1])))
        elif field == "target_component":
            args.append(int(rng.choice([1, 0, 190])))
        else:
            args.append(_extreme(rng, f, alen))
    return cls(*args)


def test_fuzz_every_handled_message_type_with_extreme_values() -> None:
    rng = np.random.default_rng(1234)
    s = Lockstep()
    s.run(1.0)
    sent, types = 0, set()
    for i in range(4000):
        name = HANDLED[i % len(HANDLED)]
        try:
            m = _fuzz_message(s.cl.mav, name, rng, 1)
            data = m.pack(s.cl.mav)
        except (struct.error, OverflowError, TypeError, ValueError):
            continue  # a value pymavlink itself cannot encode never reaches the wire
        s.cl.transport.send(data)
        sent += 1
        types.add(name)
        if i % 7 == 0:
            s.ap.step(DT)
            assert np.all(np.isfinite(s.ap.state.p_world)) and np.all(np.isfinite(s.ap.p_est))
    s.run(0.5)
    assert sent > 3500 and types == set(HANDLED)
    assert np.all(np.abs(s.ap.state.p_world) < 1e4) and np.all(np.isfinite(s.ap.state.v_world))
    # still answering, with its parameters in range
    s.ap.arm(False, force=True)
    s.msgs = []
    s.cl.send(s.cl.mav.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1))
    s.run(0.05)
    assert [m for m in s.msgs if m.get_type() == "PARAM_VALUE"]
    assert all(s.ap.params.valid(k, v) for k, v in s.ap.params.values.items())


def test_bridge_ignores_answers_for_another_client_and_bad_positions() -> None:
    from uavtrack.bridge import MavlinkBridge

    a, b = memory_pair()
    br = MavlinkBridge(a)
    ap = MavEndpoint(b, 1, 1)  # plays the autopilot
    br.tick(0.0)
    assert br.arm()
    ap.send(ap.mav.command_ack_encode(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 7, 0))  # for system 7
    ap.send(ap.mav.local_position_ned_encode(0, math.nan, 0, 0, 0, 0, 0))
    br.tick(0.01)
    assert mav.MAV_CMD_COMPONENT_ARM_DISARM in br.pending and br.counts["ack_for_another"] == 1
    assert br.counts["bad_position"] == 1 and br.ap.p_world is None
    ap.send(ap.mav.command_ack_encode(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, br.ep.mav.srcSystem,
                                      br.ep.mav.srcComponent))
    br.tick(0.02)
    assert mav.MAV_CMD_COMPONENT_ARM_DISARM not in br.pending and br.last_result("arm") == 0
