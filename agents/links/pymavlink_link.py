"""The vehicle link over pymavlink: a `udpin` socket, non-blocking, PX4 conventions.

The link asks the autopilot for what the agent reads, at the rates it reads it, with
MAV_CMD_SET_MESSAGE_INTERVAL (PX4 honours it per link): GLOBAL_POSITION_INT at the control
rate, SYS_STATUS and EXTENDED_SYS_STATE at 2 Hz; any other stream that arrives is switched off
(interval −1, asked again at most every 2 s per message), so the agent parses a few tens of
messages a second instead of PX4's default onboard mix of about 550. HEARTBEAT, HOME_POSITION,
COMMAND_ACK, STATUSTEXT and PARAM_VALUE are kept as PX4 sends them.

With `signing_key` (`vehicles.mavlink_signing`), MAVLink 2 signing: every message out is
signed, and what comes in unsigned or with a wrong signature is dropped by pymavlink's parser.

The link is bound to its vehicle: the first address a message from the vehicle's system
(component 1) comes from. Datagrams from any other address are dropped unread and counted
(`foreign_datagrams`), and nothing is written to them: pymavlink's `udpin` would answer every
address it has heard from, so that one stray datagram took a copy of every setpoint. Another
address takes the vehicle's place only after the bound one has been silent REBIND_AFTER_S (a
restarted SITL may send from a new port).

`configure_failsafe(action)` (`mavlink_common.FailsafeParams`) sets what PX4 does when
setpoints stop (offboard loss): NAV_RCL_ACT and COM_OBL_RC_ACT, by PARAM_SET until the vehicle
has echoed both values (PARAM_VALUE); `failsafe_confirmed` then turns true.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import struct
import sys
import time

import numpy as np

# pymavlink parses with its MAVLink 1 dialect unless told otherwise; that one lacks every
# message id above 255 (ODOMETRY, OPEN_DRONE_ID_*, ...), which then arrive as UNKNOWN, cannot
# be named, and so were never switched off (PX4 kept sending ODOMETRY at 30 Hz)
os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from agents import mavfast
from agents.frames import TangentPlane
from agents.links.mavlink_common import (
    CMD,
    MAV_FRAME_LOCAL_NED,
    MODE_HOLD,
    MODE_OFFBOARD,
    PREARM_CHECK,
    SENSOR_GPS,
    VELOCITY_ONLY_MASK,
    FailsafeParams,
    px4_mode_name,
)
from agents.ports import Telemetry

log = logging.getLogger(__name__)
OUR_SYSTEM, OUR_COMPONENT = 245, 191  # an onboard computer talking to the autopilot
CMD_SET_MESSAGE_INTERVAL = 511
SET_POSITION_TARGET_LOCAL_NED = mavfast.mav.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
MSG_ID = {"GLOBAL_POSITION_INT": 33, "SYS_STATUS": 1, "EXTENDED_SYS_STATE": 245}
KEEP = {"HEARTBEAT", "HOME_POSITION", "COMMAND_ACK", "STATUSTEXT", "PARAM_VALUE",
        "GLOBAL_POSITION_INT", "SYS_STATUS", "EXTENDED_SYS_STATE", "BAD_DATA"}
# the ids of KEEP's messages: a frame of any other id is not decoded (`_wanted_only`)
WANTED_IDS = frozenset(getattr(mavutil.mavlink, f"MAVLINK_MSG_ID_{n}") for n in KEEP
                       if n != "BAD_DATA")
STREAM_RETRY_S = 2.0
REBIND_AFTER_S = 2.0  # the vehicle's address silent this long: another may take its place
FOREIGN_LOG_EVERY_S = 10.0
MISMATCH_AFTER = 10  # frames signed otherwise than this link before it says so
_GPI_MSG = mavfast.mav.MAVLink_global_position_int_message
_GPI = _GPI_MSG.unpacker  # wire order: time_boot_ms, lat, lon, alt, relative_alt, vx, vy, vz, hdg
_GPI_EXTRA = bytes((_GPI_MSG.crc_extra,))
_GPI_FRAME_MAX = 12 + _GPI.size
MAV_PARAM_TYPE_INT32 = 6


def _bytewise(value: int) -> float:
    """An INT32 parameter as PARAM_SET carries it: the int's bytes read as a float."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def _from_bytewise(value: float) -> int:
    return struct.unpack("<i", struct.pack("<f", value))[0]


def pymavlink_url(url: str) -> str:
    """`udpin://host:port` (MAVSDK style, the config's) → `udpin:host:port` (pymavlink's)."""
    for scheme in ("udpin", "udpout", "udp", "tcp", "tcpin"):
        if url.startswith(scheme + "://"):
            return f"{scheme}:{url[len(scheme) + 3:]}"
    return url


class PymavlinkLink(FailsafeParams):
    def __init__(self, url: str, datum: tuple[float, float, float], system_id: int, *,
                 position_hz: float = 50.0, signing_key: bytes | None = None):
        self.url, self.datum, self.system_id = url, datum, system_id
        self.position_hz = position_hz
        self._asked: dict[str, float] = {}  # stream -> when its interval was last asked for
        self._failsafe: dict[str, int] = {}  # parameter -> the value we want
        self.params: dict[str, int] = {}  # INT32 parameters as the vehicle echoed them
        self.telemetry = Telemetry()
        self.results: dict[str, int] = {}
        self.conn = mavutil.mavlink_connection(pymavlink_url(url), source_system=OUR_SYSTEM,
                                               source_component=OUR_COMPONENT,
                                               dialect="common", autoreconnect=True)
        self._last_hb_sent = 0.0
        self._pending: dict[int, str] = {}
        self._count: dict[str, int] = {}  # messages of the streams we want, this window
        self._window_m = time.monotonic()
        self._streams_asked = False
        self._streams_checked_m = -math.inf
        if signing_key is not None:  # everything out signed; unsigned or wrongly signed in:
            # refused by pymavlink's parser (BAD_DATA), replays by the signing timestamps, with
            # a check that lets no forged frame move them (`mavfast.check_signature`)
            self.conn.setup_signing(signing_key, sign_outgoing=True, link_id=0)
            self.conn.mav.check_signature = functools.partial(mavfast.check_signature,
                                                              self.conn.mav.signing)
        self._plane = TangentPlane(*datum)
        self._fast = mavfast.Decoder(sys.modules[type(self.conn.mav).__module__])
        self.vehicle_addr: tuple | None = None  # where the vehicle sends from (UDP)
        self._vehicle_heard_m = -math.inf
        self._rx_addr: tuple | None = None  # the address of the datagram being read
        self.foreign_datagrams = 0
        self._foreign_logged_m = -math.inf
        # where one end signs and the other does not: what is wrong, in words (else None);
        # the agent's fault names it (the vehicle refuses every command, or the link every
        # frame, with nothing else to say why)
        self.signing_mismatch: str | None = None
        self._mismatched = 0  # frames that said so (MISMATCH_AFTER: one could be anyone's)

    # ---- input -------------------------------------------------------------------------------
    def poll(self) -> Telemetry:
        now = time.monotonic()
        if now - self._last_hb_sent >= 1.0:
            self._last_hb_sent = now
            self.conn.mav.heartbeat_send(18, 8, 0, 0, 4)  # ONBOARD_CONTROLLER, INVALID, ACTIVE
        for _ in range(500):
            try:
                msgs = self._read(now)
            except (OSError, ValueError) as exc:  # a garbled datagram must not stop us
                log.debug("link read error: %s", exc)
                continue
            if msgs is None:
                break
            for m in msgs:
                name = m.get_type()
                if name.startswith("UNKNOWN_"):  # not in our dialect: switch it off, no more
                    self._switch_off_unknown(m, now)
                    continue
                if m.get_srcSystem() != self.system_id or m.get_srcComponent() != 1:
                    continue
                self._bind(now)
                self._handle(m, now)
                if name not in KEEP:  # a stream we do not read: switch it off
                    self._switch_off(m.get_msgId(), now)
        if self.telemetry.connected and now - self._streams_checked_m >= 0.25:
            self._streams_checked_m = now
            self._ask_streams(now)
        return self.telemetry

    def _read(self, now: float) -> list | None:
        """The messages of the next datagram ([] if none came whole), None once drained. The
        hot ones (GLOBAL_POSITION_INT, HEARTBEAT) by `mavfast`; anything else, or anything
        odd, through pymavlink's parser as before."""
        conn = self.conn
        if not isinstance(conn, mavutil.mavudp):  # TCP, serial: a byte stream, pymavlink's
            m = conn.recv_msg()
            return None if m is None else [m]
        try:
            data, addr = conn.port.recvfrom(mavutil.UDP_MAX_PACKET_LEN)
        except (BlockingIOError, InterruptedError):
            return None
        if addr != self.vehicle_addr and self.vehicle_addr is not None and \
                now - self._vehicle_heard_m < REBIND_AFTER_S:
            self._foreign(addr, now)
            return []
        self._rx_addr = addr
        if self.signing_mismatch is None and len(data) >= 10:
            self._check_signing(data)
        if len(data) <= _GPI_FRAME_MAX + 13 and self._position_frame(data, now):
            return []  # our vehicle's position, taken in without a message object
        # signed where the link signs: checked as pymavlink's parser checks (its own check)
        fast = self._fast.decode(data, conn.mav.check_signature if conn.mav.signing.secret_key
                                 else None)
        if fast is not None:
            return fast
        parts = mavfast.frames(data)
        if parts is not None:  # frames left unread are dropped, not trusted
            data = self._wanted_only(data, parts, now)
            if not data:
                return []
        out = []
        mv = conn.mav  # each datagram on its own: a cut frame is dropped, never glued on
        mv.buf, mv.buf_index, mv.expected_length = bytearray(), 0, mavutil.mavlink.HEADER_LEN_V1 + 2
        m = conn.mav.parse_char(data)
        while m is not None:
            out.append(m)
            m = conn.mav.parse_char(b"")
        return out

    def _bind(self, now: float) -> None:
        """A message from our vehicle came in the datagram being read: its address is the
        vehicle's, the only one written to (`mavudp.write` sends to `clients`)."""
        silent_s, self._vehicle_heard_m = now - self._vehicle_heard_m, now
        addr = self._rx_addr
        if addr is None or addr == self.vehicle_addr:
            return
        if self.vehicle_addr is not None:
            log.warning("vehicle %d: now at %s:%d (silent at %s:%d for %.1f s)", self.system_id,
                        *addr[:2], *self.vehicle_addr[:2], silent_s)
        self.vehicle_addr = addr
        self.conn.clients = {addr}
        self.conn.clients_last_alive = {addr: time.time()}

    def _check_signing(self, data: bytes) -> None:
        """Whether our vehicle's frames (the datagram's first) are signed as this link is."""
        v2 = data[0] == mavfast.STX_V2
        system = data[5] if v2 else data[3] if data[0] == 0xFE else None
        if system != self.system_id:
            return
        signed, signs = v2 and bool(data[2] & 0x01), self.conn.mav.signing.secret_key is not None
        if signs and not signed and not self.telemetry.connected:  # never an authentic frame
            why = ("the vehicle sends unsigned MAVLink, this link signs: its frames are refused "
                   "(provision its key, docs/security.md, or vehicles.mavlink_signing: off)")
        elif signed and not signs:
            why = ("the vehicle signs MAVLink, this link does not: it refuses every command "
                   "(vehicles.mavlink_signing: on, with its key)")
        else:
            return
        self._mismatched += 1
        if self._mismatched >= MISMATCH_AFTER:
            self.signing_mismatch = why
            log.error("vehicle %d: %s", self.system_id, why)

    def _foreign(self, addr: tuple, now: float) -> None:
        self.foreign_datagrams += 1
        if now - self._foreign_logged_m >= FOREIGN_LOG_EVERY_S:
            self._foreign_logged_m = now
            log.warning("vehicle %d: datagrams from %s:%d dropped (the vehicle is at %s:%d); "
                        "%d so far", self.system_id, *addr[:2], *self.vehicle_addr[:2],
                        self.foreign_datagrams)

    def _wanted_only(self, data: bytes, parts: list, now: float) -> bytes:
        """`data` less the frames nothing here reads, left undecoded: another system's or
        component's, and the streams this link does not keep (switched off, as when pymavlink
        has decoded one). At connect PX4 streams some 400 such messages a second per vehicle,
        which pymavlink decodes one by one: a host of 60 agents spent 0.85 s a period on them,
        and 14 of its vehicles never confirmed their failsafe in 30 s (bench/fleet_scale.py)."""
        keep, key = [], self.conn.mav.signing.secret_key
        for msg_id, system, component, start, stop in parts:
            if (system, component) != (self.system_id, 1):
                continue  # (`poll` would drop it once decoded)
            if msg_id in WANTED_IDS:
                keep.append(data[start:stop])
            elif key is None or mavfast.signed_stamp(data[start:stop], key) is not None:
                self._switch_off(msg_id, now)  # where the link signs: asked of the vehicle
                # only on a frame it signed (a replay at most asks again what it streams)
        return b"".join(keep)

    def _switch_off(self, msg_id: int, now: float) -> None:
        """Stop the vehicle's stream of `msg_id` (asked again after STREAM_RETRY_S if it goes
        on: a datagram can be lost)."""
        key = f"#{msg_id}"
        if now - self._asked.get(key, -1e9) > STREAM_RETRY_S:
            self._asked[key] = now
            self._interval(msg_id, -1.0)

    def _switch_off_unknown(self, m, now: float) -> None:
        """A message our dialect does not know (pymavlink gives it no header: id and source
        are read from the frame itself)."""
        buf = bytes(m.get_msgbuf() or b"")
        if len(buf) < 10 or buf[0] != mavfast.STX_V2 or (buf[5], buf[6]) != (self.system_id, 1):
            return
        key = self.conn.mav.signing.secret_key  # pymavlink returns these before it checks
        if key is not None and mavfast.signed_stamp(buf, key) is None:  # their signature
            return
        self._switch_off(buf[7] | (buf[8] << 8) | (buf[9] << 16), now)

    def _interval(self, msg_id: int, interval_us: float) -> None:
        self.conn.mav.command_long_send(self.system_id, 1, CMD_SET_MESSAGE_INTERVAL, 0,
                                        float(msg_id), interval_us, 0, 0, 0, 0, 0)

    def _ask_streams(self, now: float) -> None:
        """The streams the agent reads, at its rates; asked again every STREAM_RETRY_S until
        they come at about that rate (a datagram can be lost; a rebooted vehicle forgets)."""
        want = {"GLOBAL_POSITION_INT": self.position_hz, "SYS_STATUS": 2.0,
                "EXTENDED_SYS_STATE": 2.0}
        window = now - self._window_m
        if window >= STREAM_RETRY_S or not self._streams_asked:
            for name, hz in want.items():
                seen = self._count.get(name, 0) / max(window, 1e-3)
                if not self._streams_asked or seen < 0.6 * hz or seen > 1.5 * hz:
                    self._interval(MSG_ID[name], 1e6 / hz)
            self._streams_asked = True
            self._count, self._window_m = {}, now
        if self._failsafe and not self.failsafe_confirmed and \
                now - self._asked.get("failsafe", -1e9) >= 1.0:
            self._asked["failsafe"] = now
            for name, value in self._failsafe.items():
                if self.params.get(name) != value:
                    self.conn.mav.param_set_send(self.system_id, 1, name.encode(),
                                                 _bytewise(value), MAV_PARAM_TYPE_INT32)

    def _position_frame(self, data: bytes, now: float) -> bool:
        """A datagram that is exactly one whole GLOBAL_POSITION_INT frame from our vehicle
        (system, component 1), CRC checked, signed and checked where the link signs (unsigned
        where it does not): taken in as `_handle` takes the message
        (the same fields, the same telemetry), at a third of the cost. False for anything
        else, which then goes the general way."""
        if len(data) < 12:
            return False  # not a whole frame (an empty or stray datagram): the general way
        n, sg = data[1], self.conn.mav.signing
        signed = 1 if sg.secret_key else 0  # where we sign, our vehicle's frames are signed
        if data[0] != mavfast.STX_V2 or len(data) != n + 12 + 13 * signed or \
                data[2] != signed or data[7] != _GPI_MSG.id or data[8] or data[9] or \
                data[5] != self.system_id or data[6] != 1:
            return False
        if mavfast.mcrf4xx(_GPI_EXTRA, mavfast.mcrf4xx(data[1:n + 10], 0xFFFF)) != \
                data[n + 10] | (data[n + 11] << 8):
            return False
        if signed and not self._signature_ok(data):
            return False  # the general way: pymavlink refuses it (BAD_DATA)
        boot_ms, lat, lon, alt, _rel, vx, vy, vz, _hdg = _GPI.unpack(
            data[10:n + 10].ljust(_GPI.size, b"\0"))
        self._bind(now)
        tel = self.telemetry
        tel.last_rx_s, tel.connected, tel.system_id = now, True, data[5]
        self._count["GLOBAL_POSITION_INT"] = self._count.get("GLOBAL_POSITION_INT", 0) + 1
        self._position(boot_ms, lat, lon, alt, vx, vy, vz, now)
        return True

    def _signature_ok(self, frame: bytes) -> bool:
        """A signed frame from our vehicle checked as the parser checks it (above)."""
        return mavfast.check_signature(self.conn.mav.signing, frame, frame[5], frame[6])

    def _position(self, boot_ms: int, lat: int, lon: int, alt: int, vx: int, vy: int, vz: int,
                  now: float) -> None:
        tel = self.telemetry
        # integers on the wire: always finite
        tel.pos_enu_m = np.array(self._plane.to_enu(lat * 1e-7, lon * 1e-7, alt * 1e-3))
        tel.vel_enu_m_s = np.array((_cm_s(vy), _cm_s(vx), -_cm_s(vz)))
        tel.last_position_s, tel.position_boot_ms = now, boot_ms

    def _handle(self, m, now: float) -> None:
        t, tel = m.get_type(), self.telemetry
        tel.last_rx_s, tel.connected, tel.system_id = now, True, m.get_srcSystem()
        if t in MSG_ID:
            self._count[t] = self._count.get(t, 0) + 1
        if t == "HEARTBEAT":
            tel.armed = bool(m.base_mode & 128)
            tel.custom_mode = m.custom_mode
            tel.mode = px4_mode_name(m.custom_mode)
        elif t == "GLOBAL_POSITION_INT":
            self._position(m.time_boot_ms, m.lat, m.lon, m.alt, m.vx, m.vy, m.vz, now)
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
        elif t == "PARAM_VALUE":
            name = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else ""
            if name in self._failsafe:
                self.params[name] = _from_bytewise(m.param_value) \
                    if m.param_type == MAV_PARAM_TYPE_INT32 else round(m.param_value)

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
        if not (math.isfinite(e) and math.isfinite(n) and math.isfinite(u)):
            e = n = u = 0.0  # never forward a non-finite command
        mav = self.conn.mav
        # wire order: time_boot_ms, x y z, vx vy vz, afx afy afz, yaw, yaw_rate, type_mask,
        # target system, component, frame; signed as pymavlink signs (its timestamp counter)
        self.conn.write(mavfast.encode(
            SET_POSITION_TARGET_LOCAL_NED, mav.seq, mav.srcSystem, mav.srcComponent,
            (0, 0.0, 0.0, 0.0, n, e, -u, 0.0, 0.0, 0.0, 0.0, 0.0, VELOCITY_ONLY_MASK,
             self.system_id, 1, MAV_FRAME_LOCAL_NED),
            mav.signing if mav.signing.sign_outgoing else None))
        mav.seq = (mav.seq + 1) % 256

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


def _cm_s(n: int) -> float:
    """A GLOBAL_POSITION_INT velocity (cm/s, an integer) in m/s, unbiased. PX4 packs it by a C
    cast, which truncates toward zero: a reading n ≠ 0 stands for [n, n ± 1) cm/s, whose centre
    is half a count further out (a bias of 5 mm/s otherwise: 5 % of a slow manoeuvre's speed,
    enough to skew a fit of the vehicle's response, agents/identify.py)."""
    return 0.01 * (n + 0.5 * ((n > 0) - (n < 0)))

