"""Many PX4-like vehicles in one process: UDP sockets, MAVLink in and out, one loop.

Per vehicle (instance i, system id i + 1, component 1) two links, as PX4 SITL opens them: the
offboard/API link binds `onboard_port + i` and sends to `onboard_target + i` (instances from 10
on to `onboard_target + 9`), the GCS link binds `gcs_port + i` and sends to `gcs_target`. Once a
client has sent something, a link answers it where it came from (as PX4 does), so a GCS on
another port or host works too.

One thread: a selector for the sockets, a heap for the telemetry streams, a fixed-rate physics
tick vectorised over every vehicle (sitl_mock.dynamics). A malformed datagram is counted and
dropped; it never raises out of the loop, and never touches another vehicle.
"""

from __future__ import annotations

import heapq
import logging
import math
import selectors
import socket
import struct
import time
from dataclasses import dataclass, field, replace

import numpy as np
from pymavlink.dialects.v20 import development as mav

from agents.frames import geodetic_to_enu, ned_to_enu
from sitl_mock import streams
from sitl_mock.autopilot import (
    ACCEPTED,
    DENIED,
    UNSUPPORTED,
    Autopilot,
    Setpoint,
)
from sitl_mock.dynamics import make_dynamics
from sitl_mock.px4 import PARAM_INDEX, PARAMS, Mode, ParamType

log = logging.getLogger(__name__)

CMD_SET_MESSAGE_INTERVAL, CMD_REQUEST_MESSAGE = 511, 512
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
# POSITION_TARGET_TYPEMASK
IGNORE_POS, IGNORE_VEL, IGNORE_ACC = 0b111, 0b111000, 0b111000000
IGNORE_YAW, IGNORE_YAW_RATE = 1024, 2048
FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED = 1, 7, 8, 9
MAX_DATAGRAMS_PER_WAKE = 64


@dataclass
class Ports:
    onboard_port: int = 14580
    onboard_target: int = 14540
    gcs_port: int = 18570
    gcs_target: int = 14550
    bind_host: str = "127.0.0.1"
    target_host: str = "127.0.0.1"

    def onboard(self, i: int) -> tuple[int, int]:
        return self.onboard_port + i, self.onboard_target + min(i, 9)

    def gcs(self, i: int) -> tuple[int, int]:
        return self.gcs_port + i, self.gcs_target


@dataclass
class LinkStats:
    rx_datagrams: int = 0
    rx_messages: int = 0
    rx_bad: int = 0
    rx_rejected: int = 0  # unsigned or wrongly signed where signing is on
    tx_messages: int = 0
    tx_errors: int = 0


@dataclass
class Link:
    name: str  # "onboard" | "gcs"
    sock: socket.socket
    default_peer: tuple[str, int]
    rates_hz: dict[str, float]
    mav: mav.MAVLink
    peer: tuple[str, int] | None = None
    stats: LinkStats = field(default_factory=LinkStats)

    def send(self, msg: mav.MAVLink_message) -> None:
        try:
            buf = msg.pack(self.mav)
        except Exception:  # a builder produced a field out of its type's range
            log.exception("cannot pack %s", msg.get_type())
            self.stats.tx_errors += 1
            return
        self.mav.seq = (self.mav.seq + 1) % 256
        try:
            self.sock.sendto(buf, self.peer or self.default_peer)
            self.stats.tx_messages += 1
        except OSError:
            self.stats.tx_errors += 1


@dataclass
class MockVehicle:
    ap: Autopilot
    links: list[Link]
    index: int  # row in the physics arrays
    battery_frac: float = 1.0
    acc_enu: np.ndarray = field(default_factory=lambda: np.zeros(3))


def _bytewise_int(v: float) -> float:
    """PX4 sends INT32 parameters bytewise in PARAM_VALUE's float field."""
    return struct.unpack("<f", struct.pack("<i", int(v)))[0]


def _int_from_bytewise(f: float) -> int:
    return struct.unpack("<i", struct.pack("<f", f))[0]


class MockServer:
    """Hosts `len(spawns)` vehicles; call `run()` (blocking) or `step()` from your own loop."""

    def __init__(self, spawns_enu_m: np.ndarray, datum: tuple[float, float, float], *,
                 first_instance: int = 0, ports: Ports | None = None, dynamics: str = "px4",
                 boot_time_s: float = 4.0, physics_hz: float = 100.0,
                 signing_keys: dict[int, bytes] | None = None, params: dict | None = None):
        self.datum = datum
        self.ports = ports or Ports()
        self.physics_dt = 1.0 / physics_hz
        self.model = make_dynamics(dynamics)
        spawns = np.array(spawns_enu_m, dtype=float).reshape(-1, 3)
        spawns[:, 2] = 0.0  # vehicles start on the ground
        self.state = self.model.init(spawns)
        self.selector = selectors.DefaultSelector()
        self.vehicles: list[MockVehicle] = []
        self.t0 = time.monotonic()
        self._heap: list[tuple[float, int, int, int, str]] = []
        self._seq = 0
        for row, spawn in enumerate(spawns):
            inst = first_instance + row
            ap = Autopilot(instance=inst, home_enu_m=spawn.copy(), boot_time_s=boot_time_s)
            ap._alt0_amsl = datum[2]
            ap.home_ground_z = float(spawn[2])
            if params:
                ap.params.update(params)
            links = []
            for name, (bind, target), rates in (
                ("onboard", self.ports.onboard(inst), streams.ONBOARD_RATES_HZ),
                ("gcs", self.ports.gcs(inst), streams.GCS_RATES_HZ),
            ):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sock.setblocking(False)
                sock.bind((self.ports.bind_host, bind))
                m = mav.MAVLink(None, srcSystem=ap.system_id, srcComponent=1)
                m.robust_parsing = True
                key = (signing_keys or {}).get(inst)
                if key is not None:
                    m.signing.secret_key = key
                    m.signing.link_id = 0 if name == "onboard" else 1
                    m.signing.sign_outgoing = True
                    m.signing.timestamp = int((time.time() - 1420070400) * 1e5)
                link = Link(name, sock, (self.ports.target_host, target), dict(rates), m)
                links.append(link)
                self.selector.register(sock, selectors.EVENT_READ, (row, len(links) - 1))
            self.vehicles.append(MockVehicle(ap, links, row))
        for row, v in enumerate(self.vehicles):
            for li, link in enumerate(v.links):
                for name, hz in link.rates_hz.items():
                    if hz > 0:
                        self._schedule(0.0, row, li, name)
        self._next_tick = 0.0
        self._last_vel = np.zeros_like(spawns)

    # ---- time and scheduling ----------------------------------------------------------------
    def now(self) -> float:
        return time.monotonic() - self.t0

    def _schedule(self, when: float, row: int, li: int, name: str) -> None:
        self._seq += 1
        heapq.heappush(self._heap, (when, self._seq, row, li, name))

    def close(self) -> None:
        for v in self.vehicles:
            for link in v.links:
                self.selector.unregister(link.sock)
                link.sock.close()
        self.selector.close()

    def run(self, duration_s: float | None = None, stop=None) -> None:
        """Serve until `duration_s` has passed or `stop()` returns True."""
        end = None if duration_s is None else self.now() + duration_s
        while (end is None or self.now() < end) and not (stop and stop()):
            self.step()

    def step(self, max_wait_s: float = 0.01) -> None:
        """One wake-up: receive, tick physics if due, send due telemetry."""
        now = self.now()
        due = min(self._next_tick, self._heap[0][0] if self._heap else now + max_wait_s)
        timeout = max(0.0, min(due - now, max_wait_s))
        for key, _ in self.selector.select(timeout):
            self._receive(*key.data)
        now = self.now()
        if now >= self._next_tick:
            self._tick(now)
            self._next_tick = max(self._next_tick + self.physics_dt, now - self.physics_dt)
        while self._heap and self._heap[0][0] <= now:
            when, _, row, li, name = heapq.heappop(self._heap)
            link = self.vehicles[row].links[li]
            hz = link.rates_hz.get(name, 0.0)
            if hz <= 0:
                continue  # stopped by SET_MESSAGE_INTERVAL
            self._send_stream(row, link, name, now)
            # keep the rate exact on average; after a stall, restart from now (no burst)
            nxt = when + 1.0 / hz
            self._schedule(nxt if nxt > now - 0.1 else now + 1.0 / hz, row, li, name)

    # ---- physics ----------------------------------------------------------------------------
    def _tick(self, now: float) -> None:
        pos, vel = self.state.pos_enu_m, self.state.vel_enu_m_s
        u = np.zeros_like(pos)
        dt = self.physics_dt
        for v in self.vehicles:
            i = v.index
            v.ap.tick(pos[i], vel[i], now)
            u[i] = v.ap.velocity_command(pos[i], vel[i], now, dt)
            v.battery_frac = max(0.0, v.battery_frac - dt * (1.5e-4 if v.ap.armed else 1e-6))
            self._flush_texts(v)
        st = self.model.step(self.state, u, dt)
        p, vv = st.pos_enu_m, st.vel_enu_m_s
        ground = np.array([v.ap.home_ground_z for v in self.vehicles])
        below = p[:, 2] < ground
        if below.any():
            p = p.copy()
            vv = vv.copy()
            p[below, 2] = ground[below]
            vv[below, 2] = np.maximum(vv[below, 2], 0.0)
            p.flags.writeable = False
            vv.flags.writeable = False
            st = replace(st, pos_enu_m=p, vel_enu_m_s=vv)
        acc = (vv - self._last_vel) / dt
        self._last_vel = vv.copy()
        for v in self.vehicles:
            v.acc_enu = 0.8 * v.acc_enu + 0.2 * acc[v.index]
        self.state = st

    def _flush_texts(self, v: MockVehicle) -> None:
        while v.ap.texts:
            sev, text = v.ap.texts.pop(0)
            for link in v.links:
                link.send(mav.MAVLink_statustext_message(sev, text.encode()[:50], 0, 0))

    def view(self, row: int) -> streams.VehicleView:
        v = self.vehicles[row]
        ap = v.ap
        target = None
        if ap.mode is Mode.AUTO_TAKEOFF:
            target = np.array([*ap.hold_enu_m[:2], ap.home_ground_z + ap.takeoff_alt_m])
        elif ap.hold_enu_m is not None and ap.mode is not Mode.OFFBOARD:
            target = ap.hold_enu_m
        return streams.VehicleView(
            system_id=ap.system_id, mode=ap.mode, armed=ap.armed,
            system_status=ap.system_status(), landed_state=ap.landed_state,
            armable=ap.armable(self.now()), boot_s=self.now(),
            pos_enu_m=self.state.pos_enu_m[row], vel_enu_m_s=self.state.vel_enu_m_s[row],
            acc_enu_m_s2=v.acc_enu, yaw_enu_rad=ap.yaw_enu_rad, home_enu_m=ap.home_enu_m,
            datum=self.datum, battery_frac=v.battery_frac, target_enu_m=target)

    def _send_stream(self, row: int, link: Link, name: str, now: float) -> None:
        builder = streams.BUILDERS.get(name)
        if builder is None:
            return
        msg = builder(self.view(row))
        if msg is not None:
            link.send(msg)

    # ---- input ------------------------------------------------------------------------------
    def _receive(self, row: int, li: int) -> None:
        v = self.vehicles[row]
        link = v.links[li]
        for _ in range(MAX_DATAGRAMS_PER_WAKE):
            try:
                data, addr = link.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # e.g. ICMP port unreachable reported on a UDP socket
                continue
            link.stats.rx_datagrams += 1
            try:
                msgs = link.mav.parse_buffer(data) or []
            except Exception:  # the parser must never take the loop down
                link.stats.rx_bad += 1
                link.mav.buf = bytearray()
                link.mav.buf_index = 0
                continue
            for msg in msgs:
                if msg.get_type() == "BAD_DATA":
                    if "signature" in str(getattr(msg, "reason", "")):
                        link.stats.rx_rejected += 1
                    else:
                        link.stats.rx_bad += 1
                    continue
                link.peer = addr
                link.stats.rx_messages += 1
                try:
                    self._handle(v, link, msg)
                except Exception:
                    link.stats.rx_bad += 1
                    log.debug("message %s from %s rejected", msg.get_type(), addr,
                              exc_info=True)

    def _handle(self, v: MockVehicle, link: Link, msg) -> None:
        t = msg.get_type()
        sysid = v.ap.system_id
        target = getattr(msg, "target_system", 0)
        if target not in (0, sysid):
            return
        now = self.now()
        pos = self.state.pos_enu_m[v.index]
        if t == "SET_POSITION_TARGET_LOCAL_NED":
            sp = self._setpoint(v, msg, now)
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
        elif t == "PARAM_REQUEST_LIST":
            for i in range(len(PARAMS)):
                link.send(self._param_value(v, i))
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
                value = (float(_int_from_bytewise(msg.param_value))
                         if pd.type is ParamType.INT32 and msg.param_type == ParamType.INT32
                         else float(msg.param_value))
                if pd.type is ParamType.INT32 and msg.param_type != ParamType.INT32:
                    value = float(round(value))
                if math.isfinite(value):
                    lo = -math.inf if pd.minimum is None else pd.minimum
                    hi = math.inf if pd.maximum is None else pd.maximum
                    v.ap.params[pd.name] = min(max(value, lo), hi)
                link.send(self._param_value(v, i))
        elif t == "MISSION_REQUEST_LIST":
            link.send(mav.MAVLink_mission_count_message(
                msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type, 0))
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
        f = _bytewise_int(val) if pd.type is ParamType.INT32 else float(val)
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
            was = link.rates_hz.get(name, 0.0)
            hz = 0.0 if interval < 0 else default if interval == 0 else 1e6 / max(interval, 1e3)
            link.rates_hz[name] = hz
            if hz > 0 and was <= 0:
                self._schedule(now, v.index, v.links.index(link), name)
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

    def _setpoint(self, v: MockVehicle, msg, now: float) -> Setpoint | None:
        """SET_POSITION_TARGET_LOCAL_NED → a Setpoint in fleet ENU, or None if unusable."""
        mask = msg.type_mask
        frame = msg.coordinate_frame
        if frame not in (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED,
                         FRAME_BODY_OFFSET_NED):
            return None
        use_pos = (mask & IGNORE_POS) != IGNORE_POS
        use_vel = (mask & IGNORE_VEL) != IGNORE_VEL
        use_yaw = not mask & IGNORE_YAW
        use_rate = not mask & IGNORE_YAW_RATE
        vals = []
        if use_pos:
            vals += [msg.x, msg.y, msg.z]
        if use_vel:
            vals += [msg.vx, msg.vy, msg.vz]
        if use_yaw:
            vals.append(msg.yaw)
        if use_rate:
            vals.append(msg.yaw_rate)
        if not vals or not all(math.isfinite(x) and abs(x) < 1e6 for x in vals):
            return None  # nothing usable, or NaN/inf/absurd: ignored, never flown
        ap = v.ap
        psi = math.pi / 2 - ap.yaw_enu_rad  # NED yaw
        body = frame in (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED)

        def to_ned(x: float, y: float, z: float) -> np.ndarray:
            if body:
                return np.array([math.cos(psi) * x - math.sin(psi) * y,
                                 math.sin(psi) * x + math.cos(psi) * y, z])
            return np.array([x, y, z])

        here = self.state.pos_enu_m[v.index]
        pos = None
        if use_pos:
            ned = to_ned(msg.x, msg.y, msg.z)
            relative = frame in (FRAME_LOCAL_OFFSET_NED, FRAME_BODY_OFFSET_NED, FRAME_BODY_NED)
            base = here if relative else ap.home_enu_m
            pos = base + ned_to_enu(ned)
        vel = ned_to_enu(to_ned(msg.vx, msg.vy, msg.vz)) if use_vel else None
        yaw = (math.pi / 2 - msg.yaw) if use_yaw else None
        rate = -msg.yaw_rate if use_rate else None
        return Setpoint(now, vel, pos, yaw, rate)


def spawns_from_home(homes_geodetic: list[tuple[float, float, float]],
                     datum: tuple[float, float, float]) -> np.ndarray:
    """Spawn points (N,3) fleet ENU from per-vehicle geodetic homes."""
    lat, lon, alt = np.array(homes_geodetic, float).T
    return geodetic_to_enu(lat, lon, alt, *datum)
