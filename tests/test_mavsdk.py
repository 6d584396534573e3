"""MAVSDK (a C++ client, not our code) against the mock autopilot over UDP: connect, telemetry,
arm, take off, offboard velocity, land, landed state."""

from __future__ import annotations

import asyncio
import socket
import threading

import numpy as np
import pytest

from sim.autopilot import MockAutopilot
from uavtrack.adapters.mavlink import UdpTransport

mavsdk = pytest.importorskip("mavsdk")


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def test_mavsdk_flies_the_mock_autopilot() -> None:
    from mavsdk import ComponentType, Configuration
    from mavsdk.asyncio import Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.offboard import VelocityNedYaw
    from mavsdk.plugins.telemetry import FlightMode, LandedState

    client_port = _free_port()
    tr = UdpTransport(("127.0.0.1", 0), [("127.0.0.1", client_port)])
    ap = MockAutopilot(tr, rng=np.random.default_rng(0), params={"MIS_TAKEOFF_ALT": 1.0, "MPC_LAND_SPEED": 1.0,
                                                                 "COM_DISARM_LAND": 0.5})
    stop = threading.Event()
    th = threading.Thread(target=ap.serve, args=(stop,), kwargs={"duration": 60.0}, daemon=True)
    th.start()

    async def fly() -> dict:
        out: dict = {}
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(cfg) as m:
            await m.add_any_connection(f"udpin://127.0.0.1:{client_port}")
            system = await m.first_autopilot(timeout_s=10.0)
            assert system is not None
            action, offboard, tel = ActionAsync(system), OffboardAsync(system), TelemetryAsync(system)
            for _ in range(30):  # until EXTENDED_SYS_STATE has arrived (and the estimator is ready)
                out["landed0"] = LandedState(int(await tel.landed_state()))
                if out["landed0"] != LandedState.UNKNOWN:
                    break
                await asyncio.sleep(0.1)
            await asyncio.sleep(1.0)
            await action.arm()
            await action.takeoff()
            for _ in range(80):
                pv = await tel.position_velocity_ned()
                if pv.position.down_m < -0.9:
                    break
                await asyncio.sleep(0.1)
            out["takeoff_down"] = pv.position.down_m
            await offboard.set_velocity_ned(VelocityNedYaw(0.5, 0.0, 0.0, 0.0))
            await offboard.start()
            await asyncio.sleep(2.0)
            out["mode"] = FlightMode(int(await tel.flight_mode()))
            out["north"] = (await tel.position_velocity_ned()).position.north_m
            await offboard.stop()
            await action.land()
            for _ in range(100):
                if LandedState(int(await tel.landed_state())) == LandedState.ON_GROUND and not await tel.armed():
                    break
                await asyncio.sleep(0.1)
            out["landed1"] = LandedState(int(await tel.landed_state()))
            out["armed1"] = await tel.armed()
        return out

    from mavsdk.plugins.telemetry import FlightMode, LandedState

    try:
        out = asyncio.run(asyncio.wait_for(fly(), 50.0))
    finally:
        stop.set()
        th.join(5)
        ap.close()
    assert out["landed0"] == LandedState.ON_GROUND
    assert out["takeoff_down"] < -0.9
    assert out["mode"] == FlightMode.OFFBOARD and out["north"] > 0.5
    assert out["landed1"] == LandedState.ON_GROUND and out["armed1"] is False
