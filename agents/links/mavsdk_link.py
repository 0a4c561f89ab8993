"""The vehicle link over MAVSDK (the native 4.x API, `mavsdk.asyncio`).

MAVSDK is asyncio; the agent's loop is not. The link runs its own event loop in a thread:
subscriptions keep `telemetry` current, commands are scheduled onto that loop and their
outcomes land in `results` (0 accepted, 4 failed, as MAV_RESULT). MAVSDK re-sends the last
offboard setpoint at 20 Hz by itself; so that a stalled agent cannot keep a drone flying on a
stale command, a watchdog zeroes the setpoint when the agent has not refreshed it for
`STALE_SETPOINT_S` (the vehicle stops, still in OFFBOARD: the agent resumes where it was) and
asks PX4 to hold after `STALE_HOLD_S`, as PX4's own offboard loss would. `configure_failsafe`
sets PX4's offboard-loss action through the param plugin, as the pymavlink link does.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time

import numpy as np

from agents.frames import geodetic_to_enu
from agents.links.mavlink_common import FailsafeParams
from agents.ports import Telemetry

log = logging.getLogger(__name__)
STALE_SETPOINT_S = 0.5
STALE_HOLD_S = 1.0  # PX4's COM_OF_LOSS_T default
MODE_NAMES = {"READY": "AUTO.READY", "TAKEOFF": "AUTO.TAKEOFF", "HOLD": "AUTO.LOITER",
              "MISSION": "AUTO.MISSION", "RETURN_TO_LAUNCH": "AUTO.RTL", "LAND": "AUTO.LAND",
              "OFFBOARD": "OFFBOARD", "POSCTL": "POSCTL", "ALTCTL": "ALTCTL",
              "MANUAL": "MANUAL", "STABILIZED": "STABILIZED"}


class MavsdkLink(FailsafeParams):
    def __init__(self, url: str, datum: tuple[float, float, float], system_id: int, *,
                 position_hz: float = 50.0):
        self.url, self.datum, self.system_id = url, datum, system_id
        self.position_hz = position_hz
        self._failsafe: dict[str, int] = {}
        self.params: dict[str, int] = {}
        self._home_amsl_m: float | None = None  # the vehicle's home, AMSL m, once reported
        self.telemetry = Telemetry()
        self.results: dict[str, int] = {}
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._stop = False
        self._last_sp_s = 0.0
        self._in_offboard_cmd = False
        self._thread = threading.Thread(target=self._run, name="mavsdk-link", daemon=True)
        self._thread.start()

    # ---- the MAVSDK thread ----------------------------------------------------------------
    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main())
        except Exception:
            log.exception("MAVSDK link stopped")
        finally:
            self._loop.close()

    async def _main(self) -> None:
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.param import ParamAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
        from mavsdk.plugins.offboard import VelocityNedYaw

        self._VelocityNedYaw = VelocityNedYaw
        self._stop_event = asyncio.Event()
        if self._stop:
            return
        cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        async with Mavsdk(cfg) as sdk:
            await sdk.add_any_connection(self.url)
            system = None
            while system is None and not self._stop:
                system = await sdk.first_autopilot(timeout_s=1.0)
            if system is None:
                return
            self.telemetry.system_id = await system.get_system_id()
            self.tel = TelemetryAsync(system)
            self.action = ActionAsync(system)
            self.offboard = OffboardAsync(system)
            self.param = ParamAsync(system)
            self._ready.set()
            await self._guard("rates", self.tel.set_rate_position(self.position_hz))
            tasks = [asyncio.ensure_future(c) for c in (
                self._watch_position(), self._watch_velocity(), self._watch_armed(),
                self._watch_mode(), self._watch_landed(), self._watch_health(),
                self._watch_home(), self._watchdog(), self._set_failsafe())]
            await self._stop_event.wait()
            for t in tasks:
                t.cancel()

    def _touch(self) -> None:
        self.telemetry.last_rx_s = time.monotonic()
        self.telemetry.connected = True

    async def _watch_position(self) -> None:
        async for p in self.tel.subscribe_position():
            enu = geodetic_to_enu(p.latitude_deg, p.longitude_deg, p.absolute_altitude_m,
                                  *self.datum)
            if np.all(np.isfinite(enu)):
                self.telemetry.pos_enu_m = enu
                self.telemetry.last_position_s = time.monotonic()
            self._touch()

    async def _watch_velocity(self) -> None:
        async for v in self.tel.subscribe_velocity_ned():
            self.telemetry.vel_enu_m_s = np.array([v.east_m_s, v.north_m_s, -v.down_m_s])
            self._touch()

    async def _watch_armed(self) -> None:
        async for a in self.tel.subscribe_armed():
            self.telemetry.armed = bool(a)
            self._touch()

    async def _watch_mode(self) -> None:
        from mavsdk.plugins.telemetry import FlightMode

        async for m in self.tel.subscribe_flight_mode():
            name = FlightMode(int(m)).name
            self.telemetry.mode = MODE_NAMES.get(name, name)
            self._touch()

    async def _watch_landed(self) -> None:
        async for s in self.tel.subscribe_landed_state():
            self.telemetry.landed_state = int(s)
            self._touch()

    async def _watch_health(self) -> None:
        async for h in self.tel.subscribe_health():
            self.telemetry.armable = bool(h.is_armable and h.is_global_position_ok)
            self._touch()

    async def _watch_home(self) -> None:
        async for h in self.tel.subscribe_home():
            if math.isfinite(h.absolute_altitude_m):
                self._home_amsl_m = float(h.absolute_altitude_m)
            self.telemetry.home_set = True

    async def _set_failsafe(self) -> None:
        if not self._failsafe:  # "keep": the vehicle's own setting
            return
        while not self.failsafe_confirmed:
            for name, value in self._failsafe.items():
                try:
                    await self.param.set_param_int(name, value)
                    self.params[name] = int(await self.param.get_param_int(name))
                except Exception as exc:
                    log.warning("setting %s failed: %s", name, exc)
            await asyncio.sleep(1.0)

    async def _watchdog(self) -> None:
        zeroed = False
        while True:
            await asyncio.sleep(0.1)
            age = time.monotonic() - self._last_sp_s
            if not (self._in_offboard_cmd and self.telemetry.mode == "OFFBOARD"):
                zeroed = False
                continue
            if age > STALE_SETPOINT_S and not zeroed:
                log.warning("agent stopped refreshing setpoints: zero velocity")
                await self._guard("watchdog", self.offboard.set_velocity_ned(
                    self._VelocityNedYaw(0.0, 0.0, 0.0, math.nan)))
                zeroed = True
            elif age <= STALE_SETPOINT_S:
                zeroed = False
            if age > STALE_HOLD_S:
                log.warning("no setpoint for %.1f s: hold", age)
                await self._guard("hold", self.action.hold())
                self._in_offboard_cmd = False

    async def _guard(self, name: str, coro) -> None:
        try:
            await coro
            self.results[name] = 0
        except Exception as exc:
            log.warning("%s failed: %s", name, exc)
            self.results[name] = 4

    def _submit(self, name: str, factory) -> None:
        if not self._ready.is_set():
            self.results[name] = 1  # temporarily rejected: not connected yet
            return
        self.results.pop(name, None)
        asyncio.run_coroutine_threadsafe(self._guard(name, factory()), self._loop)

    # ---- the interface --------------------------------------------------------------------
    def poll(self) -> Telemetry:
        return self.telemetry

    def arm(self) -> None:
        self._submit("arm", lambda: self.action.arm())

    def disarm(self) -> None:
        self._submit("disarm", lambda: self.action.disarm())

    def takeoff(self, altitude_m: float | None = None) -> None:
        """To fleet-ENU altitude `altitude_m` (above the datum), as the pymavlink link does.
        MAVSDK sets MIS_TAKEOFF_ALT, metres above *home*, and PX4's home altitude is its own
        estimate, which SIH puts tens of cm off the datum: converted with the home it reports."""
        async def go() -> None:
            if altitude_m is not None:
                above_home = float(altitude_m)
                if self._home_amsl_m is not None:
                    above_home = self.datum[2] + float(altitude_m) - self._home_amsl_m
                await self.action.set_takeoff_altitude(max(above_home, 0.5))
            await self.action.takeoff()

        self._submit("takeoff", go)

    def send_velocity_enu(self, vel_enu_m_s: np.ndarray) -> None:
        e, n, u = (float(x) for x in vel_enu_m_s)
        if not all(math.isfinite(x) for x in (e, n, u)):
            e = n = u = 0.0
        if not self._ready.is_set():
            return
        self._last_sp_s = time.monotonic()
        sp = self._VelocityNedYaw(n, e, -u, 0.0)  # yaw north, as MAVSDK's own examples
        asyncio.run_coroutine_threadsafe(self.offboard.set_velocity_ned(sp), self._loop)

    def start_offboard(self) -> None:
        self._in_offboard_cmd = True
        self._submit("offboard", lambda: self.offboard.start())

    def hold(self) -> None:
        self._in_offboard_cmd = False
        self._submit("hold", lambda: self.action.hold())

    def land(self) -> None:
        self._in_offboard_cmd = False
        self._submit("land", lambda: self.action.land())

    def close(self) -> None:
        self._stop = True
        ev = getattr(self, "_stop_event", None)
        if ev is not None and not self._loop.is_closed():
            try:
                self._loop.call_soon_threadsafe(ev.set)
            except RuntimeError:  # the loop already ended
                pass
        self._thread.join(timeout=5)
