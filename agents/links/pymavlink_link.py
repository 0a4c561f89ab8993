"""The vehicle link over pymavlink: a `udpin` socket, non-blocking, PX4 conventions."""

from __future__ import annotations

import logging
import math
import time

import numpy as np
from pymavlink import mavutil

from agents.frames import geodetic_to_enu
from agents.links.mavlink_common import (
    CMD,
    MAV_FRAME_LOCAL_NED,
    MODE_HOLD,
    MODE_OFFBOARD,
    PREARM_CHECK,
    SENSOR_GPS,
    VELOCITY_ONLY_MASK,
    px4_mode_name,
)
from agents.ports import Telemetry

log = logging.getLogger(__name__)
OUR_SYSTEM, OUR_COMPONENT = 245, 191  # an onboard computer talking to the autopilot


def pymavlink_url(url: str) -> str:
    """`udpin://host:port` (MAVSDK style, the config's) → `udpin:host:port` (pymavlink's)."""
    for scheme in ("udpin", "udpout", "udp", "tcp", "tcpin"):
        if url.startswith(scheme + "://"):
            return f"{scheme}:{url[len(scheme) + 3:]}"
    return url


class PymavlinkLink:
    def __init__(self, url: str, datum: tuple[float, float, float], system_id: int):
        self.url, self.datum, self.system_id = url, datum, system_id
        self.telemetry = Telemetry()
        self.results: dict[str, int] = {}
        self.conn = mavutil.mavlink_connection(pymavlink_url(url), source_system=OUR_SYSTEM,
                                               source_component=OUR_COMPONENT,
                                               dialect="common", autoreconnect=True)
        self._last_hb_sent = 0.0
        self._pending: dict[int, str] = {}

    # ---- input -------------------------------------------------------------------------------
    def poll(self) -> Telemetry:
        now = time.monotonic()
        if now - self._last_hb_sent >= 1.0:
            self._last_hb_sent = now
            self.conn.mav.heartbeat_send(18, 8, 0, 0, 4)  # ONBOARD_CONTROLLER, INVALID, ACTIVE
        for _ in range(500):
            try:
                m = self.conn.recv_msg()
            except (OSError, ValueError) as exc:  # a garbled datagram must not stop us
                log.debug("link read error: %s", exc)
                continue
            if m is None:
                break
            if m.get_srcSystem() != self.system_id or m.get_srcComponent() != 1:
                continue
            self._handle(m, now)
        return self.telemetry

    def _handle(self, m, now: float) -> None:
        t, tel = m.get_type(), self.telemetry
        tel.last_rx_s, tel.connected, tel.system_id = now, True, m.get_srcSystem()
        if t == "HEARTBEAT":
            tel.armed = bool(m.base_mode & 128)
            tel.custom_mode = m.custom_mode
            tel.mode = px4_mode_name(m.custom_mode)
        elif t == "GLOBAL_POSITION_INT":
            enu = geodetic_to_enu(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3, *self.datum)
            vel = np.array([m.vy, m.vx, -m.vz], float) * 0.01
            if np.all(np.isfinite(enu)) and np.all(np.isfinite(vel)):
                tel.pos_enu_m, tel.vel_enu_m_s, tel.last_position_s = enu, vel, now
        elif t == "SYS_STATUS":
            h = m.onboard_control_sensors_health
            tel.armable = bool(h & PREARM_CHECK) and bool(h & SENSOR_GPS)
        elif t == "HOME_POSITION":
            tel.home_set = True
        elif t == "EXTENDED_SYS_STATE":
            tel.landed_state = m.landed_state
        elif t == "COMMAND_ACK":
            name = self._pending.pop(m.command, None)
            if name is not None:
                self.results[name] = m.result
        elif t == "STATUSTEXT":
            tel.texts = ([*tel.texts, m.text])[-20:]

    # ---- commands ----------------------------------------------------------------------------
    def _command(self, name: str, cmd: int, *params: float) -> None:
        p = list(params) + [math.nan] * (7 - len(params))
        self._pending[cmd] = name
        self.results.pop(name, None)
        self.conn.mav.command_long_send(self.system_id, 1, cmd, 0, *p)

    def arm(self) -> None:
        self._command("arm", CMD["arm"], 1.0, 0.0)

    def disarm(self) -> None:
        self._command("disarm", CMD["disarm"], 0.0, 0.0)

    def takeoff(self, altitude_m: float | None = None) -> None:
        amsl = math.nan if altitude_m is None else self.datum[2] + altitude_m
        self._command("takeoff", CMD["takeoff"], math.nan, math.nan, math.nan, math.nan,
                      math.nan, math.nan, amsl)

    def send_velocity_enu(self, vel_enu_m_s: np.ndarray) -> None:
        e, n, u = (float(x) for x in vel_enu_m_s)
        if not all(math.isfinite(x) for x in (e, n, u)):
            e = n = u = 0.0  # never forward a non-finite command
        self.conn.mav.set_position_target_local_ned_send(
            0, self.system_id, 1, MAV_FRAME_LOCAL_NED, VELOCITY_ONLY_MASK, 0, 0, 0, n, e, -u,
            0, 0, 0, 0, 0)

    def start_offboard(self) -> None:
        self._command("offboard", CMD["set_mode"], *MODE_OFFBOARD)

    def hold(self) -> None:
        self._command("hold", CMD["set_mode"], *MODE_HOLD)

    def land(self) -> None:
        self._command("land", CMD["land"])

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass
