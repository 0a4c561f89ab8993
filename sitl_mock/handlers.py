"""What a mock vehicle does with each MAVLink message it receives (a mixin of MockServer).

Commands are acknowledged exactly once (UNSUPPORTED where the mock does not do it); setpoints,
the parameter protocol, missions, PING and TIMESYNC are answered as PX4 answers them. Only
messages for this system (or broadcast) are handled.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import development as mav

from sitl_mock import streams
from sitl_mock.autopilot import ACCEPTED, DENIED, UNSUPPORTED
from sitl_mock.link import Link, bytewise_int, int_from_bytewise
from sitl_mock.px4 import PARAM_INDEX, PARAMS, Mode, ParamType
from sitl_mock.setpoints import parse_setpoint

if TYPE_CHECKING:
    from sitl_mock.server import MockVehicle

CMD_SET_MESSAGE_INTERVAL, CMD_REQUEST_MESSAGE = 511, 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520


class MessageHandling:
    """Mixed into MockServer: uses its state, clock, scheduler and views."""

    def _handle(self, v: MockVehicle, link: Link, msg, arrived: float | None = None) -> None:
        """One message for vehicle `v`; `arrived`: when its datagram came (the mock's clock,
        the kernel's stamp), which a setpoint's age counts from."""
        t = msg.get_type()
        sysid = v.ap.system_id
        target = getattr(msg, "target_system", 0)
        if target not in (0, sysid):
            return
        now = self.now()
        pos = self.state.pos_enu_m[v.index]
        if t == "SET_POSITION_TARGET_LOCAL_NED":
            sp = parse_setpoint(msg, now if arrived is None else arrived, v.ap.yaw_enu_rad,
                                pos, v.ap.home_enu_m)
            if sp is not None:
                v.ap.on_setpoint(sp)
        elif t in ("COMMAND_LONG", "COMMAND_INT"):
            if getattr(msg, "target_component", 1) not in (0, 1):
                return
            if t == "COMMAND_LONG":
                p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                     msg.param7]
            else:
                p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7,
                     msg.y * 1e-7, msg.z]
            result = self._command(v, link, msg.command, p, pos, now)
            link.send(mav.MAVLink_command_ack_message(
                msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
            self._flush_texts(v)
        elif t == "SET_MODE":
            mode = Mode.from_main_sub((msg.custom_mode >> 16) & 0xFF, msg.custom_mode >> 24)
            if mode is not None:
                v.ap.set_mode(mode, pos, now)
        elif t == "PARAM_REQUEST_LIST":  # queued (a repeat restarts it), so no amplification
            self._param_lists[v.index, v.links.index(link)] = 0
        elif t == "PARAM_REQUEST_READ":
            i = msg.param_index
            if i < 0:
                i = PARAM_INDEX.get(msg.param_id.rstrip("\x00"), -1)
            if 0 <= i < len(PARAMS):
                link.send(self._param_value(v, i))
        elif t == "PARAM_SET":
            i = PARAM_INDEX.get(msg.param_id.rstrip("\x00"), -1)
            if i >= 0:
                pd = PARAMS[i]
                value = (float(int_from_bytewise(msg.param_value))
                         if pd.type is ParamType.INT32 and msg.param_type == ParamType.INT32
                         else float(msg.param_value))
                if pd.type is ParamType.INT32 and math.isfinite(value):
                    value = float(round(value))  # (round() raises on NaN and inf)
                if math.isfinite(value):
                    lo = -math.inf if pd.minimum is None else pd.minimum
                    hi = math.inf if pd.maximum is None else pd.maximum
                    if pd.type is ParamType.INT32:  # an INT32 holds what int32 can
                        lo, hi = max(lo, -(2**31)), min(hi, 2**31 - 1)
                    v.ap.params[pd.name] = min(max(value, lo), hi)
                link.send(self._param_value(v, i))
        elif t == "MISSION_REQUEST_LIST":
            link.send(mav.MAVLink_mission_count_message(
                msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type))
        elif t == "PING":
            if msg.target_system == 0:
                link.send(mav.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                                   msg.get_srcComponent()))
        elif t == "TIMESYNC":
            if msg.tc1 == 0:
                link.send(mav.MAVLink_timesync_message(int(now * 1e9), msg.ts1))

    def _param_value(self, v: MockVehicle, i: int):
        pd = PARAMS[i]
        val = v.ap.params[pd.name]
        f = bytewise_int(val) if pd.type is ParamType.INT32 else float(val)
        return mav.MAVLink_param_value_message(pd.name.encode(), f, int(pd.type), len(PARAMS), i)

    def _command(self, v: MockVehicle, link: Link, cmd: int, p: list[float], pos: np.ndarray,
                 now: float) -> int:
        if cmd == CMD_SET_MESSAGE_INTERVAL:
            if not (math.isfinite(p[0]) and math.isfinite(p[1])):
                return DENIED
            name = streams.NAME_BY_ID.get(int(p[0]))
            if name is None or name not in streams.BUILDERS:
                return UNSUPPORTED
            interval = p[1]
            default = (streams.ONBOARD_RATES_HZ if link.name == "onboard"
                       else streams.GCS_RATES_HZ).get(name, 0.0)
            hz = 0.0 if interval < 0 else default if interval == 0 else 1e6 / max(interval, 1e3)
            link.rates_hz[name] = hz
            # one live heap entry per stream, whatever the order of stops and starts
            li = v.links.index(link)
            self._unschedule(v.index, li, name)
            if hz > 0:
                self._schedule(now, v.index, li, name)
            return ACCEPTED
        if cmd in (CMD_REQUEST_MESSAGE, CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            mid = 148 if cmd == CMD_REQUEST_AUTOPILOT_CAPABILITIES else p[0]
            name = streams.NAME_BY_ID.get(int(mid)) if math.isfinite(mid) else None
            if name is None:
                return UNSUPPORTED
            msg = streams.BUILDERS[name](self.view(v.index))
            if msg is None:
                return DENIED
            link.send(msg)
            return ACCEPTED
        return v.ap.command(cmd, p, pos, now)
