"""MAVLink boundary: frame conversions both ways, the codec's robustness, signing, the bridge."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, strategies as st

from uavtrack.adapters import mavlink as ml
from uavtrack.adapters.mavlink import MavEndpoint, SigningConfig, mav, memory_pair
from uavtrack.bridge import MavlinkBridge
from uavtrack.frames import R_from_rpy, make_T, rpy_from_R

angles = st.floats(-3.1, 3.1)


def test_ned_reference_values() -> None:
    # world x East, y North, z Up
    assert np.allclose(ml.ned_from_world([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0])  # east
    assert np.allclose(ml.ned_from_world([0.0, 1.0, 0.0]), [1.0, 0.0, 0.0])  # north
    assert np.allclose(ml.ned_from_world([0.0, 0.0, 1.0]), [0.0, 0.0, -1.0])  # up
    assert np.allclose(ml.frd_from_flu([0.0, 1.0, 1.0]), [0.0, -1.0, -1.0])
    # facing world +x (east) is NED yaw +90 deg; facing north is 0
    assert np.isclose(ml.yaw_ned_from_world(0.0), np.pi / 2)
    assert np.isclose(ml.yaw_ned_from_world(np.pi / 2), 0.0)
    # level attitude facing north: R_ned_frd is the identity
    assert np.allclose(ml.R_ned_frd_from_world_body(R_from_rpy(0, 0, np.pi / 2)), np.eye(3), atol=1e-12)


@given(angles, st.floats(-1.2, 1.2), angles)
def test_attitude_round_trip_and_yaw_agrees(roll: float, pitch: float, yaw: float) -> None:
    R = R_from_rpy(roll, pitch, yaw)
    Rn = ml.R_ned_frd_from_world_body(R)
    assert np.allclose(Rn @ Rn.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(Rn), 1.0)
    assert np.allclose(ml.R_world_body_from_ned_frd(Rn), R, atol=1e-12)
    # the Euler yaw of R_ned_frd is the converted heading; the body x axis maps consistently
    assert np.isclose(np.cos(rpy_from_R(Rn)[2] - ml.yaw_ned_from_world(yaw)), 1.0, atol=1e-9) or abs(pitch) > 1.19
    assert np.allclose(Rn @ ml.frd_from_flu([1, 0, 0]), ml.ned_from_world(R @ [1, 0, 0]), atol=1e-12)
    assert np.isclose(ml.yaw_world_from_ned(ml.yaw_ned_from_world(yaw)), yaw, atol=1e-12)


@given(st.lists(st.floats(-100, 100), min_size=3, max_size=3))
def test_vector_round_trip(v: list[float]) -> None:
    assert np.allclose(ml.world_from_ned(ml.ned_from_world(v)), v)
    assert np.allclose(ml.flu_from_frd(ml.frd_from_flu(v)), v)


def test_covariance_and_urt() -> None:
    rng = np.random.default_rng(3)
    A = rng.normal(size=(3, 3))
    C = A @ A.T
    Cn = ml.cov_ned_from_world(C)
    v = rng.normal(size=3)
    assert np.isclose(v @ C @ v, ml.ned_from_world(v) @ Cn @ ml.ned_from_world(v))
    u = ml.urt21(np.arange(36.0).reshape(6, 6))
    assert len(u) == 21 and u[:6] == [0, 1, 2, 3, 4, 5] and u[6] == 7 and u[-1] == 35


def _pair(signing_a: SigningConfig | None = None, signing_b: SigningConfig | None = None) -> tuple[MavEndpoint, MavEndpoint]:
    a, b = memory_pair()
    return MavEndpoint(a, 1, 1, signing_a), MavEndpoint(b, 255, 0, signing_b)


def test_codec_survives_garbage_and_counts_it() -> None:
    rng = np.random.default_rng(7)
    rx, tx = _pair()
    good = tx.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(tx.mav)
    n_ok = 0
    for i in range(600):
        kind = i % 4
        if kind == 0:
            data = rng.integers(0, 256, rng.integers(1, 300)).astype(np.uint8).tobytes()
        elif kind == 1:  # one flipped byte in a valid packet
            b = bytearray(good)
            b[rng.integers(1, len(b))] ^= 1 << int(rng.integers(0, 8))
            data = bytes(b)
        elif kind == 2:  # truncated
            data = good[: rng.integers(1, len(good))]
        else:
            data = good
        msgs = rx.decode(data)
        n_ok += sum(m.get_type() == "COMMAND_LONG" for m in msgs)
    assert n_ok >= 150  # every intact packet decodes (a flip may hit an ignored bit, rarely)
    dropped = sum(rx.counts[k] for k in ("bad_data", "bad_crc", "unknown_id"))
    assert dropped > 300
    assert rx.decode(good)[0].command == 400  # still in sync afterwards


def test_signing_strict_and_permissive() -> None:
    key = ml.signing_key_from_passphrase("uavtrack")
    for permissive in (False, True):
        rx, tx_unsigned = _pair(SigningConfig(key, permissive), None)
        _, tx_signed = _pair(None, SigningConfig(key))
        _, tx_wrong = _pair(None, SigningConfig(ml.signing_key_from_passphrase("other")))
        msg = lambda ep: ep.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(ep.mav)  # noqa: E731
        assert len(rx.decode(msg(tx_signed))) == 1
        assert len(rx.decode(msg(tx_wrong))) == 0
        assert rx.counts["bad_signature"] == 1
        got = rx.decode(msg(tx_unsigned))
        assert len(got) == (1 if permissive else 0)
        assert rx.counts["unsigned_accepted" if permissive else "unsigned_rejected"] == 1


def test_bridge_retries_then_times_out() -> None:
    a, b = memory_pair()
    br = MavlinkBridge(b)
    peer = MavEndpoint(a, 1, 1)
    br.tick(0.0)
    assert br.arm()
    assert not br.arm()  # pending: not sent twice
    sent = []
    for k in range(1, 40):
        br.tick(k * 0.05)
        sent += [m for m in peer.poll() if m.get_type() == "COMMAND_LONG"]
    assert [m.confirmation for m in sent] == [0, 1, 2]  # first send plus two retries
    assert br.last_result("arm") == -1 and br.counts["command_timeout"] == 1


def test_bridge_vision_covariance_in_ned() -> None:
    a, b = memory_pair()
    br = MavlinkBridge(b, vision_message="vision_position_estimate")
    peer = MavEndpoint(a, 1, 1)
    cov = np.diag([1e-4, 2e-4, 3e-4, 1e-6, 4e-6, 9e-6])  # [dtheta, dp] world
    T = make_T(R_from_rpy(0.0, 0.0, 0.0), [1.0, 2.0, 3.0])
    br.tick(0.0)
    assert br.send_vision(5_000_000_000, T, cov, force=True)
    m = [m for m in peer.poll() if m.get_type() == "VISION_POSITION_ESTIMATE"][0]
    assert (m.x, m.y, m.z) == (2.0, 1.0, -3.0) and m.usec == 5_000_000
    assert np.isclose(m.yaw, np.pi / 2)
    c = m.covariance
    assert np.allclose([c[0], c[6], c[11]], [4e-6, 1e-6, 9e-6])  # x_ned = y_world, ...
    assert np.allclose([c[15], c[18], c[20]], [2e-4, 1e-4, 3e-4], rtol=1e-6)


def test_bridge_odometry_pose_velocity_quality_and_reset_counter() -> None:
    """ODOMETRY (331) as PX4 takes it: LOCAL_NED pose with the FRD body quaternion, velocity in
    the child frame (body FRD), both covariances, quality and reset counter, stamped at exposure."""
    from uavtrack.frames import R_from_quat_xyzw

    a, b = memory_pair()
    br = MavlinkBridge(b)  # ODOMETRY is the default
    peer = MavEndpoint(a, 1, 1)
    cov = np.diag([1e-4, 2e-4, 3e-4, 1e-6, 4e-6, 9e-6])
    R = R_from_rpy(0.1, -0.2, 0.7)
    T = make_T(R, [1.0, 2.0, 3.0])
    v_world = np.array([0.5, -0.3, 0.2])
    br.tick(0.0)
    assert br.send_vision(5_000_000_000, T, cov, force=True, velocity=v_world, velocity_cov=np.diag([1e-4, 4e-4, 9e-4]),
                          quality=50, reset_counter=3)
    m = [m for m in peer.poll() if m.get_type() == "ODOMETRY"][0]
    assert m.time_usec == 5_000_000 and m.frame_id == mav.MAV_FRAME_LOCAL_NED and m.child_frame_id == mav.MAV_FRAME_BODY_FRD
    assert (m.x, m.y, m.z) == (2.0, 1.0, -3.0) and m.quality == 50 and m.reset_counter == 3
    assert m.estimator_type == mav.MAV_ESTIMATOR_TYPE_VISION
    w, x, y, z = m.q
    R_ned_frd = R_from_quat_xyzw([x, y, z, w])
    assert np.allclose(R_ned_frd, ml.R_ned_frd_from_world_body(R), atol=1e-6)
    v_ned = R_ned_frd @ np.array([m.vx, m.vy, m.vz])
    assert np.allclose(v_ned, ml.ned_from_world(v_world), atol=1e-6)
    Vb = np.diag([m.velocity_covariance[0], m.velocity_covariance[6], m.velocity_covariance[11]])
    assert np.trace(Vb) == pytest.approx(1e-4 + 4e-4 + 9e-4, rel=1e-4)  # a rotation keeps the trace
    assert np.allclose([m.pose_covariance[0], m.pose_covariance[6], m.pose_covariance[11]], [4e-6, 1e-6, 9e-6])
