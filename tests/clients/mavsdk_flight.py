"""Fly one vehicle through MAVSDK's stock flow and print what happened as JSON (one process
per vehicle: two Mavsdk instances in one process interfere)."""

from __future__ import annotations

import asyncio
import json
import sys
import time

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.offboard import VelocityNedYaw
from mavsdk.plugins.telemetry import FlightMode, LandedState


async def fly(url: str) -> dict:
    out: dict = {"url": url}
    t0 = time.monotonic()
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as sdk:
        await sdk.add_any_connection(url)
        system = await sdk.first_autopilot(timeout_s=15.0)
        out["system_id"] = await system.get_system_id()
        tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        async for h in tel.subscribe_health():
            if h.is_global_position_ok and h.is_home_position_ok and h.is_armable:
                out["healthy_s"] = time.monotonic() - t0
                break
        await act.arm()
        async for armed in tel.subscribe_armed():
            if armed:
                out["armed"] = True
                break
        await act.takeoff()
        async for p in tel.subscribe_position():
            if p.relative_altitude_m > 2.0:
                break
        out["takeoff_alt_m"] = p.relative_altitude_m
        async for mode in tel.subscribe_flight_mode():  # take-off done: PX4 holds (loiters)
            if mode == FlightMode.HOLD:
                break
        start = await tel.position()
        await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await off.start()
        await off.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0))  # 1 m/s north
        await asyncio.sleep(4.0)
        out["offboard_mode"] = FlightMode(int(await anext(aiter(tel.subscribe_flight_mode())))).name
        out["vel_north_m_s"] = (await tel.velocity_ned()).north_m_s
        here = await tel.position()
        out["moved_north_m"] = (here.latitude_deg - start.latitude_deg) * 111_130.0
        await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await asyncio.sleep(0.5)
        await off.stop()
        await act.land()
        async for armed in tel.subscribe_armed():
            if not armed:
                break
        out["landed_state"] = LandedState(int(await tel.landed_state())).name
        out["disarmed_s"] = time.monotonic() - t0
    return out


if __name__ == "__main__":
    result = asyncio.run(asyncio.wait_for(fly(sys.argv[1]), float(sys.argv[2])))
    print(json.dumps(result))
