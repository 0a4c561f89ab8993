"""The SITL mock under hostile input: fuzzing, per-vehicle isolation, MAVLink 2 signing, and
setpoints with NaN, inf or absurd values. Every test talks to a real `python -m sitl_mock`
process over loopback UDP, with raw sockets (so that the bytes on the wire are ours).

Numbers (packets, rates, RSS) are printed; run with `-s` to see them.
"""

from __future__ import annotations

import functools
import hashlib
import math
import re
import select
import socket
import struct
import subprocess
import sys
import time
from collections import Counter, defaultdict
from collections.abc import Callable

import numpy as np
import psutil
import pytest
from hypothesis import HealthCheck, Phase, given, seed, settings
from hypothesis import strategies as st
from mockfleet import running_mock
from pymavlink.dialects.v20 import development as mav

from sitl_mock.px4 import PARAMS, ParamType

pytestmark = pytest.mark.slow

GCS_SYS, GCS_COMP = 245, 190
NAN, INF = math.nan, math.inf
F32_MAX = float(np.finfo(np.float32).max)
MODE_OFFBOARD = 6 << 16
MODE_LOITER = (4 << 16) | (3 << 24)
MODE_RTL = (4 << 16) | (5 << 24)
ARMED_FLAG = 128
MAV_STATE_CRITICAL = 5
PREARM_BIT = 0x10000000
CMD_TAKEOFF, CMD_DO_SET_MODE, CMD_ARM = 22, 176, 400
CMD_SET_MESSAGE_INTERVAL, CMD_REQUEST_MESSAGE = 511, 512
ID_AUTOPILOT_VERSION = 148
VEL_ONLY, POS_ONLY, POS_VEL = 0x0DC7, 0x0DF8, 0x0DC0  # type_mask, yaw and yaw rate ignored
SIGNING_EPOCH = 1420070400  # MAVLink 2 signing timestamps: 10 µs units since 2015-01-01
KNOWN_IDS = sorted(mav.mavlink_map)
UNKNOWN_IDS = [i for i in (1, 9, 13, 15, 17, 18, 200, 1000, 4242, 60000, 0xFFFFFF)
               if i not in mav.mavlink_map]
# the message types the mock acts on: fuzzed most, so that garbage reaches the handlers
HANDLED_IDS = [76, 75, 84, 11, 21, 20, 23, 43, 4, 111, 0, 86]


# ---- a MAVLink endpoint on a raw UDP socket ------------------------------------------------------
def _signing_now() -> int:
    return int((time.time() - SIGNING_EPOCH) * 1e5)


def _codec(sysid: int, compid: int, key: bytes | None = None, link_id: int = 0) -> mav.MAVLink:
    m = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    m.robust_parsing = True
    if key is not None:
        m.signing.secret_key = key
        m.signing.link_id = link_id
        m.signing.sign_outgoing = True
        m.signing.timestamp = _signing_now()
    return m


def parse_datagram(codec: mav.MAVLink, data: bytes) -> list:
    """The messages in one datagram, parsed on their own (no state carried between datagrams)."""
    codec.buf, codec.buf_index, codec.expected_length = bytearray(), 0, mav.HEADER_LEN_V1 + 2
    msgs = codec.parse_buffer(data) or []
    codec.buf, codec.buf_index, codec.expected_length = bytearray(), 0, mav.HEADER_LEN_V1 + 2
    return [m for m in msgs if m.get_type() != "BAD_DATA" and not m.get_type().startswith(
        "UNKNOWN")]


class Endpoint:
    """One UDP socket that speaks MAVLink to one vehicle port and parses what comes back."""

    def __init__(self, port: int, target: int, *, bind_port: int = 0, key: bytes | None = None,
                 sysid: int = GCS_SYS, compid: int = GCS_COMP, link_id: int = 0):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", bind_port))
        self.sock.setblocking(False)
        self.dest = ("127.0.0.1", port)
        self.target = target  # the vehicle's system id
        self.mav = _codec(sysid, compid, key, link_id)
        self.last: dict[str, object] = {}
        self.counts: Counter[str] = Counter()
        self.history: dict[str, list[tuple[float, object]]] = defaultdict(list)
        self.record: set[str] = set()
        self.inbox: list = []
        self.hooks: list[Callable[[object], None]] = []
        self.datagrams = 0

    def close(self) -> None:
        self.sock.close()

    def pack(self, msg, v1: bool = False) -> bytes:
        buf = msg.pack(self.mav, force_mavlink1=v1)
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def send(self, msg, v1: bool = False) -> bytes:
        buf = self.pack(msg, v1)
        self.sock.sendto(buf, self.dest)
        self.last_sent = buf
        return buf

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.dest)

    def pump(self) -> None:
        now = time.monotonic()
        while True:
            try:
                data = self.sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                return
            self.datagrams += 1
            for m in parse_datagram(self.mav, data):
                t = m.get_type()
                self.last[t] = m
                self.counts[t] += 1
                if t in self.record:
                    self.history[t].append((now, m))
                if t in ("COMMAND_ACK", "PING", "PARAM_VALUE", "AUTOPILOT_VERSION"):
                    self.inbox.append(m)
                for h in self.hooks:
                    h(m)

    def take(self, pred: Callable[[object], bool]):
        for k, m in enumerate(self.inbox):
            if pred(m):
                return self.inbox.pop(k)
        return None

    def wait(self, pred: Callable[[object], bool], timeout: float, others=()):
        """The first inbox message (ACK, PING, PARAM_VALUE...) matching `pred`, or None."""
        box = []

        def done() -> bool:
            m = self.take(pred)
            if m is not None:
                box.append(m)
            return bool(box)

        run_until([self, *others], done, timeout)
        return box[0] if box else None

    def command(self, cmd: int, *params: float, timeout: float = 2.0, others=()) -> int | None:
        p = [*params, *[0.0] * (7 - len(params))]
        self.inbox = [m for m in self.inbox if not (m.get_type() == "COMMAND_ACK"
                                                   and m.command == cmd)]
        self.send(mav.MAVLink_command_long_message(self.target, 1, cmd, 0, *p))
        ack = self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, timeout,
                        others)
        return None if ack is None else ack.result

    def ping(self, seq: int, timeout: float = 2.0) -> bool:
        self.send(mav.MAVLink_ping_message(seq * 1000, seq, 0, 0))
        return self.wait(lambda m: m.get_type() == "PING" and m.seq == seq and
                         m.target_system == self.mav.srcSystem, timeout) is not None

    def setpoint_vel(self, vn: float, ve: float = 0.0, vd: float = 0.0) -> None:
        self.send(mav.MAVLink_set_position_target_local_ned_message(
            0, self.target, 1, 1, VEL_ONLY, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0))


def run_until(eps: list[Endpoint], until: Callable[[], bool], timeout: float,
              tick: Callable[[float], None] | None = None) -> bool:
    """Pump every endpoint (and call `tick(now)` each loop) until `until()` or the timeout."""
    deadline = time.monotonic() + timeout
    socks = {e.sock: e for e in eps}
    while True:
        for e in eps:
            e.pump()
        if until():
            return True
        now = time.monotonic()
        if now >= deadline:
            return False
        if tick is not None:
            tick(now)
        ready, _, _ = select.select(list(socks), [], [], min(0.005, deadline - now))
        for s in ready:
            socks[s].pump()


class Every:
    """Call `fn()` every `period_s` from a run_until tick."""

    def __init__(self, period_s: float, fn: Callable[[], None]):
        self.period, self.fn, self.next = period_s, fn, 0.0

    def __call__(self, now: float) -> None:
        if now >= self.next:
            self.fn()
            self.next = max(self.next + self.period, now - self.period)


def ticks(*fns: Callable[[float], None]) -> Callable[[float], None]:
    def tick(now: float) -> None:
        for f in fns:
            f(now)
    return tick


def rss_mb(proc: subprocess.Popen) -> float:
    return psutil.Process(proc.pid).memory_info().rss / 2**20


def udp_drops(ports: list[int]) -> int | None:
    """Datagrams the kernel dropped on these local UDP ports (receive buffer full), Linux only."""
    try:
        lines = open("/proc/net/udp").read().splitlines()[1:]
    except OSError:
        return None
    want, total = set(ports), 0
    for line in lines:
        f = line.split()
        if int(f[1].split(":")[1], 16) in want:
            total += int(f[-1])
    return total


def armable(e: Endpoint) -> bool:
    s = e.last.get("SYS_STATUS")
    return s is not None and bool(s.onboard_control_sensors_health & PREARM_BIT)


def heartbeat(e: Endpoint):
    return e.last.get("HEARTBEAT")


# ---- hypothesis: the structure of hostile messages ----------------------------------------------
NASTY = st.sampled_from([NAN, -NAN, INF, -INF, F32_MAX, -F32_MAX, 1e30, -1e30, 1e7, -1e7, 1e6,
                         -1e6, -0.0, 1e-45, 2.0**31, -(2.0**31)])
GARBAGE_F = st.one_of(NASTY, st.floats(width=32), st.just(NAN))
BAD_F = st.one_of(st.sampled_from([NAN, -NAN, INF, -INF]),
                  st.floats(min_value=1e6, max_value=F32_MAX, width=32),
                  st.floats(min_value=-F32_MAX, max_value=-1e6, width=32))
TARGET = st.one_of(st.sampled_from([0, 1, 2, 3]), st.integers(0, 255))
COMP = st.one_of(st.sampled_from([0, 1]), st.integers(0, 255))
U8, U16, U32 = st.integers(0, 255), st.integers(0, 0xFFFF), st.integers(0, 0xFFFFFFFF)
I32 = st.integers(-(2**31), 2**31 - 1)
COMMANDS = st.one_of(st.sampled_from([0, 16, 20, 21, 22, 176, 178, 179, 183, 192, 246, 400,
                                      410, 511, 512, 520, 521, 2500, 42006, 65535]), U16)
PARAM_NAMES = [p.name for p in PARAMS]


@st.composite
def param_ids(draw) -> bytes:
    kind = draw(st.integers(0, 4))
    if kind == 0:
        return draw(st.binary(max_size=16))
    if kind == 1:
        return draw(st.text(max_size=16)).encode("utf-8", "surrogatepass")[:16]
    name = draw(st.sampled_from(PARAM_NAMES)).encode()
    if kind == 2:
        return name  # a real parameter, with a garbage value
    if kind == 3:  # a near miss
        i = draw(st.integers(0, len(name) - 1))
        return name[:i] + bytes([draw(U8)]) + name[i + 1:]
    return (name + b"\x00" + draw(st.binary(max_size=16)))[:16]  # junk after the NUL


@st.composite
def bad_setpoint_fields(draw) -> tuple[int, int, list[float]]:
    """(frame, type_mask, 11 values) that no autopilot may fly: a used field is NaN, infinite or
    absurd, or nothing usable (position or velocity) is set (0x09FF: yaw only, 0x05FF: yaw rate
    only), or the frame is unknown."""
    frame = draw(st.one_of(st.sampled_from([1, 7, 8, 9]), U8))
    mask = draw(st.one_of(st.sampled_from([VEL_ONLY, POS_ONLY, POS_VEL, 0, 0x0FFF, 0x09C7,
                                           0x09FF, 0x05FF]), U16))
    vals = draw(st.lists(GARBAGE_F, min_size=11, max_size=11))  # x y z vx vy vz afx afy afz...
    if frame in (1, 7, 8, 9):
        # fields the mask uses, axis by axis (bit k clear: field k used)
        used = [k for k in range(6) if not mask & (1 << k)]
        if used:
            vals[draw(st.sampled_from(used))] = draw(BAD_F)
    return frame, mask, vals


def setpoint_msg(target: int, frame: int, mask: int, vals: list[float], comp: int = 1):
    return mav.MAVLink_set_position_target_local_ned_message(
        0, target, comp, frame, mask, *vals[:9], vals[9], vals[10])


@st.composite
def hostile_message(draw):
    kind = draw(st.integers(0, 11))
    tgt, comp = draw(TARGET), draw(COMP)
    if kind <= 2:  # SET_POSITION_TARGET_LOCAL_NED: NaN velocities and worse
        frame, mask, vals = draw(bad_setpoint_fields())
        return mav.MAVLink_set_position_target_local_ned_message(
            draw(U32), tgt, comp, frame, mask, *vals[:9], vals[9], vals[10])
    if kind <= 4:  # COMMAND_LONG: random command ids, NaN and absurd params
        return mav.MAVLink_command_long_message(tgt, comp, draw(COMMANDS), draw(U8),
                                                *draw(st.lists(GARBAGE_F, min_size=7,
                                                               max_size=7)))
    if kind == 5:
        return mav.MAVLink_command_int_message(tgt, comp, draw(U8), draw(COMMANDS), draw(U8),
                                               draw(U8), *draw(st.lists(GARBAGE_F, min_size=4,
                                                                        max_size=4)),
                                               draw(I32), draw(I32), draw(GARBAGE_F))
    if kind <= 7:
        return mav.MAVLink_param_set_message(tgt, comp, draw(param_ids()), draw(GARBAGE_F),
                                             draw(st.one_of(st.sampled_from([6, 9]), U8)))
    if kind == 8:  # SET_MODE garbage, and real PX4 modes
        custom = draw(st.one_of(U32, st.sampled_from([MODE_OFFBOARD, MODE_RTL, MODE_LOITER,
                                                      3 << 16, 4 << 16 | 2 << 24])))
        return mav.MAVLink_set_mode_message(tgt, draw(U8), custom)
    if kind == 9:
        return mav.MAVLink_param_request_read_message(tgt, comp, draw(param_ids()),
                                                      draw(st.integers(-32768, 32767)))
    if kind == 10:
        return draw(st.sampled_from([
            mav.MAVLink_ping_message(draw(st.integers(0, 2**64 - 1)), draw(U32), tgt, comp),
            mav.MAVLink_timesync_message(draw(st.integers(-(2**63), 2**63 - 1)),
                                         draw(st.integers(-(2**63), 2**63 - 1))),
            mav.MAVLink_mission_request_list_message(tgt, comp, draw(U8)),
            mav.MAVLink_param_request_list_message(tgt, comp)]))
    return mav.MAVLink_heartbeat_message(draw(U8), draw(U8), draw(U8), draw(U32), draw(U8),
                                         draw(U8))


def _changes_state(m) -> bool:
    """Well-formed orders that would legitimately change the vehicle's state: not garbage, so
    left out of the fuzz (a real ARM would arm; a real SET_MESSAGE_INTERVAL would change the
    rates measured afterwards)."""
    if m.get_type() in ("COMMAND_LONG", "COMMAND_INT"):
        if m.command == CMD_ARM and m.param1 == 1.0:
            return True
        if m.command == CMD_SET_MESSAGE_INTERVAL and math.isfinite(m.param1) and \
                math.isfinite(m.param2):
            return True
    return False


def hypothesis_pool(n: int) -> list[bytes]:
    """`n` hostile messages drawn by hypothesis, packed as MAVLink 2 or 1 from random senders."""
    pool: list[bytes] = []
    codec = _codec(1, 1)

    @settings(max_examples=n, database=None, deadline=None,
              phases=[Phase.generate], suppress_health_check=list(HealthCheck))
    @seed(20240611)
    @given(hostile_message(), st.booleans(), U8, U8)
    def collect(msg, v1: bool, src: int, comp: int) -> None:
        if _changes_state(msg):
            return
        codec.srcSystem, codec.srcComponent = src, comp
        pool.append(msg.pack(codec, force_mavlink1=v1))
        codec.seq = (codec.seq + 1) % 256

    collect()
    return pool


@functools.cache
def bad_setpoint_pool(n: int) -> list[tuple[int, int, list[float]]]:
    pool: list[tuple[int, int, list[float]]] = []

    @settings(max_examples=n, database=None, deadline=None,
              phases=[Phase.generate], suppress_health_check=list(HealthCheck))
    @seed(4)
    @given(bad_setpoint_fields())
    def collect(fields) -> None:
        pool.append(fields)

    collect()
    return pool


# ---- bulk: a seeded numpy Generator for volume ---------------------------------------------------
def _crc(data: bytes, extra: int) -> int:
    c = mav.x25crc(data)
    c.accumulate(bytes([extra]))
    return c.crc


def frame_v2(msgid: int, payload: bytes, src: int, comp: int, seq: int, extra: int, *,
             incompat: int = 0, compat: int = 0, length: int | None = None) -> bytes:
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload) if length is None else length, incompat,
                      compat, seq, src, comp, msgid & 0xFFFF, msgid >> 16)
    return hdr + payload + struct.pack("<H", _crc(hdr[1:] + payload, extra))


def frame_v1(msgid: int, payload: bytes, src: int, comp: int, seq: int, extra: int) -> bytes:
    hdr = struct.pack("<BBBBBB", 0xFE, len(payload), seq, src, comp, msgid)
    return hdr + payload + struct.pack("<H", _crc(hdr[1:] + payload, extra))


_FMT = re.compile(r"(\d*)([bBhHiIqQfds])")
_INT_RANGE = {"b": (-128, 128), "B": (0, 256), "h": (-(2**15), 2**15), "H": (0, 2**16),
              "i": (-(2**31), 2**31), "I": (0, 2**32), "q": (-(2**63), 2**63), "Q": (0, 2**64)}
_NASTY = [NAN, -NAN, INF, -INF, F32_MAX, -F32_MAX, 1e30, -1e30, 1e7, -1e7, 1e6, -1e6, 0.0, -0.0,
          1e-45, 0.5, -3.0, 255.0, 65535.0]
_F32 = struct.Struct("<f")
_NAN_BITS = [struct.unpack("<f", struct.pack("<I", b))[0]
             for b in (0x7FC00000, 0xFFC00000, 0x7F800001, 0x7FBFFFFF, 0xFFFFFFFF)]


@functools.cache
def _layout(mid: int) -> list[tuple[str, int, str]]:
    """(field, count, struct code) in wire order for message id `mid`."""
    cls = mav.mavlink_map[mid]
    codes = _FMT.findall(cls.unpacker.format)
    assert len(codes) == len(cls.ordered_fieldnames), cls
    return [(name, int(n or 1), c) for name, (n, c) in zip(cls.ordered_fieldnames, codes,
                                                            strict=True)]


def nasty_payload(rng: np.random.Generator, mid: int) -> bytes:
    """A payload for message `mid` whose floats are NaN (several bit patterns), infinite, huge,
    negative or random, whose integers span their types, and whose targets often match."""
    lay = _layout(mid)
    nv = sum(1 if c == "s" else n for _, n, c in lay)
    u, w, g = rng.random((3, nv)).tolist()
    bits = rng.integers(0, 2**63, size=nv, dtype=np.int64).tolist()
    vals: list = []
    j = 0
    for name, count, code in lay:
        if code == "s":
            vals.append(bits[j].to_bytes(8, "little") * 2 if u[j] < 0.5 else
                        PARAM_NAMES[bits[j] % len(PARAM_NAMES)].encode())
            j += 1
            continue
        for _ in range(count):
            r = u[j]
            if code in "fd":
                vals.append(_NASTY[bits[j] % len(_NASTY)] if r < 0.45 else
                            _NAN_BITS[bits[j] % len(_NAN_BITS)] if r < 0.6 else
                            _F32.unpack(_F32.pack(g[j] * 10 ** (w[j] * 10 - 3)))[0])
            elif name == "target_system":
                vals.append(bits[j] % 4 if r < 0.8 else bits[j] % 256)
            elif name == "target_component":
                vals.append(bits[j] % 2 if r < 0.8 else bits[j] % 256)
            else:
                lo, hi = _INT_RANGE[code]
                vals.append(lo + (bits[j] * 0x9E3779B97F4A7C15 + int(r * 2**53)) % (hi - lo))
            j += 1
    return mav.mavlink_map[mid].unpacker.pack(*vals)


def bulk_packets(rng: np.random.Generator, n: int, pool: list[bytes]) -> list[bytes]:
    """`n` datagrams: random bytes, valid frames with random or nasty payloads (MAVLink 2 and 1),
    the same with a wrong CRC, truncated, or a lying length, unknown ids, bad flags, random
    signature blocks, bit-flipped, as drawn by hypothesis, and several things in one datagram."""
    out: list[bytes] = []
    p = {0: .12, 1: .05, 2: .10, 3: .05, 4: .07, 5: .07, 6: .05, 7: .05, 8: .04, 9: .08, 10: .08,
         11: .06, 12: .18}
    kinds = rng.choice(len(p), size=n, p=list(p.values()))
    lens = rng.integers(0, 301, size=n)
    blob = rng.integers(0, 256, size=n * 300 + 600, dtype=np.uint8).tobytes()
    ids = rng.choice(np.array(KNOWN_IDS + HANDLED_IDS * 8), size=n)
    ids[kinds == 12] = rng.choice(np.array(HANDLED_IDS), size=int((kinds == 12).sum()))
    for k in range(n):
        kind, size, off = kinds[k], int(lens[k]), k * 300
        raw = blob[off:off + size]
        if kind == 0:  # random bytes, random length 0..300
            out.append(raw)
            continue
        if kind == 1:  # random bytes behind a MAVLink magic
            out.append(bytes([0xFD if size & 1 else 0xFE]) + raw[1:])
            continue
        if kind == 10:  # a hostile message, as drawn by hypothesis
            out.append(pool[k % len(pool)])
            continue
        if kind == 11:  # several things in one datagram
            parts = [pool[(k * 7 + j) % len(pool)] for j in range(1 + size % 3)]
            parts.insert(size % 2, raw[:size % 40])
            out.append(b"".join(parts))
            continue
        mid = int(ids[k])
        cls = mav.mavlink_map[mid]
        src, comp, seq = blob[off], blob[off + 1], blob[off + 2]
        if (kind == 12 or (kind in (4, 5, 7, 9) and size & 1)) and mid in HANDLED_IDS:
            payload = nasty_payload(rng, mid)
            if size & 2:
                payload = payload.rstrip(b"\0")  # MAVLink 2 zero truncation
        else:
            payload = raw[:min(size, cls.unpacker.size)]
        if kind == 3 or (kind == 12 and size & 4 and mid < 256):  # MAVLink 1 (ids < 256)
            if mid < 256:
                out.append(frame_v1(mid, payload.ljust(cls.unpacker.size, b"\0"), src, comp,
                                    seq, cls.crc_extra))
                continue
        f = frame_v2(mid, payload, src, comp, seq, cls.crc_extra)
        if kind == 4:  # wrong CRC
            f = f[:-2] + bytes([f[-2] ^ (1 + blob[off + 3] % 255), f[-1]])
        elif kind == 5:  # truncated
            f = f[:size % max(1, len(f))]
        elif kind == 7:  # a length byte that lies
            f = f[:1] + bytes([(f[1] + 1 + blob[off + 4] % 254) % 256]) + f[2:]
        elif kind == 6:  # unknown message id
            unknown = UNKNOWN_IDS[size % len(UNKNOWN_IDS)]
            f = frame_v2(unknown, raw[:255], src, comp, seq, blob[off + 5])
        elif kind == 8:  # bad incompat flags, or the signed flag and a random signature block
            flags = blob[off + 6] | 1
            f = frame_v2(mid, payload, src, comp, seq, cls.crc_extra, incompat=flags)
            f = f + raw[:13] if flags == 1 else f
        elif kind == 9:  # bit flips, here or in a hostile message
            b = bytearray(f if size & 4 else pool[(k * 13) % len(pool)])
            for j in range(1 + size % 3):
                b[(size * (j + 1)) % len(b)] ^= 1 << (j + size) % 8
            f = bytes(b)
        out.append(f)
    return out


def sanitize(packets: list[bytes]) -> tuple[list[bytes], int]:
    """Drop the datagrams that would decode to a state-changing order (see `_changes_state`)."""
    codec = _codec(1, 1)
    kept = [p for p in packets if not any(_changes_state(m) for m in parse_datagram(codec, p))]
    return kept, len(packets) - len(kept)


# ---- flight -------------------------------------------------------------------------------------
def params_of(e: Endpoint, others=()) -> dict[str, float]:
    """All parameters, read with PARAM_REQUEST_LIST (INT32 decoded from PX4's bytewise form)."""
    e.inbox = [m for m in e.inbox if m.get_type() != "PARAM_VALUE"]
    e.send(mav.MAVLink_param_request_list_message(e.target, 1))
    got: dict[str, object] = {}

    def done() -> bool:
        for m in e.inbox:
            if m.get_type() == "PARAM_VALUE":
                got[m.param_id] = m
        e.inbox = [m for m in e.inbox if m.get_type() != "PARAM_VALUE"]
        return len(got) >= len(PARAMS)

    run_until([e, *others], done, 3.0)
    out = {}
    for name, m in got.items():
        if m.param_type == ParamType.INT32:
            out[name] = float(struct.unpack("<i", struct.pack("<f", m.param_value))[0])
        else:
            out[name] = float(np.float32(m.param_value))
    return out


def set_param(e: Endpoint, name: str, value: float) -> float | None:
    pd = next(p for p in PARAMS if p.name == name)
    wire = (struct.unpack("<f", struct.pack("<i", int(value)))[0]
            if pd.type is ParamType.INT32 else value)
    e.send(mav.MAVLink_param_set_message(e.target, 1, name.encode(), wire, int(pd.type)))
    m = e.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, 2.0)
    return None if m is None else m.param_value


def take_off(eps: list[Endpoint]) -> None:
    """Arm every vehicle and take off with NAV_TAKEOFF (MIS_TAKEOFF_ALT, 2.5 m); wait > 2 m."""
    assert run_until(eps, lambda: all(armable(e) for e in eps), 10), "never armable"
    for e in eps:
        assert e.command(CMD_ARM, 1.0, others=[x for x in eps if x is not e]) == 0
    for e in eps:
        assert e.command(CMD_TAKEOFF, *[NAN] * 7, others=[x for x in eps if x is not e]) == 0
    assert run_until(eps, lambda: all(
        (g := e.last.get("GLOBAL_POSITION_INT")) is not None and g.relative_alt > 2200
        for e in eps), 15), "did not climb above 2.2 m"


def enter_offboard(eps: list[Endpoint], vel=(0.0, 0.0, 0.0)) -> None:
    """Stream velocity setpoints (PX4 wants them before OFFBOARD) and switch to OFFBOARD."""
    stream = Every(0.05, lambda: [e.setpoint_vel(*vel) for e in eps])
    run_until(eps, lambda: False, 0.4, stream)
    for e in eps:
        e.setpoint_vel(*vel)
        assert e.command(CMD_DO_SET_MODE, 1, 6, others=[x for x in eps if x is not e]) == 0
    assert run_until(eps, lambda: all(heartbeat(e).custom_mode == MODE_OFFBOARD for e in eps),
                     2.5, stream)


def story(e: Endpoint) -> str:
    """What a vehicle said and which modes it was in (for assertion messages)."""
    modes, last = [], None
    for t, m in e.history["HEARTBEAT"]:
        if (m.custom_mode, m.base_mode) != last:
            last = (m.custom_mode, m.base_mode)
            modes.append(f"{t % 1000:.2f}: {m.custom_mode:#x}/{m.base_mode}")
    texts = [f"{t % 1000:.2f}: {m.text}" for t, m in e.history["STATUSTEXT"]]
    return f"modes {modes}; texts {texts}"


def ned(e: Endpoint) -> np.ndarray:
    m = e.last["LOCAL_POSITION_NED"]
    return np.array([m.x, m.y, m.z, m.vx, m.vy, m.vz])


# ---- 1. fuzz ------------------------------------------------------------------------------------
N_FUZZ = 120_000
BATCH = 64  # datagrams in flight per port: fits any socket's receive buffer (212 kB default)


def test_fuzz_leaves_every_vehicle_alive_sane_and_flyable() -> None:
    rng = np.random.default_rng(20240611)
    t0 = time.monotonic()
    pool = hypothesis_pool(600)
    t_hyp = time.monotonic() - t0
    packets, dropped = sanitize(bulk_packets(rng, N_FUZZ + 2000, pool))
    packets = packets[:N_FUZZ]
    assert len(packets) == N_FUZZ
    t_gen = time.monotonic() - t0
    kinds = Counter("empty" if not p else "no magic" if p[0] not in (0xFD, 0xFE) else
                    "0xFD (v2)" if p[0] == 0xFD else "0xFE (v1)" for p in packets)
    codec = _codec(1, 1)
    decodable = sum(1 for p in packets if parse_datagram(codec, p))
    n = 3
    with running_mock(n) as (ports, proc):
        vport = [ports.onboard_port + i for i in range(n)] + [ports.gcs_port + i
                                                              for i in range(n)]
        fuzzers = [Endpoint(p, (k % n) + 1, sysid=246, compid=1) for k, p in enumerate(vport)]
        seen_armed, non_finite, moved, faults = [], [], [], []

        def watch(k: int) -> Callable[[object], None]:
            def hook(m) -> None:
                t = m.get_type()
                if t == "HEARTBEAT" and m.base_mode & ARMED_FLAG:
                    seen_armed.append(k)
                elif t == "LOCAL_POSITION_NED":
                    v = [m.x, m.y, m.z, m.vx, m.vy, m.vz]
                    if not all(math.isfinite(x) for x in v):
                        non_finite.append((k, v))
                    elif max(abs(x) for x in v) > 0.01:
                        moved.append((k, v))
                elif t == "ATTITUDE" and not all(math.isfinite(x) for x in (m.roll, m.pitch,
                                                                              m.yaw)):
                    non_finite.append((k, t))
                elif t == "STATUSTEXT" and m.text.startswith("mock fault"):
                    faults.append((k, m.text))  # the mock caught an exception of its own
            return hook

        for k, f in enumerate(fuzzers):
            f.hooks.append(watch(k))
        time.sleep(1.5)  # boot
        assert proc.poll() is None
        drops0 = udp_drops(vport)
        per_port = [packets[k::len(vport)] for k in range(len(vport))]
        nbatch = math.ceil(len(per_port[0]) / BATCH)
        rss: list[tuple[int, float]] = []
        missing_pongs = 0
        t_start = time.monotonic()
        sent = 0
        for b in range(nbatch):
            for k, f in enumerate(fuzzers):
                f.inbox.clear()
                for p in per_port[k][b * BATCH:(b + 1) * BATCH]:
                    f.send_raw(p)
                    sent += 1
                f.send(mav.MAVLink_ping_message(b, 100000 + b, 0, 0))
            pending = set(range(len(fuzzers)))

            def pongs(b=b, pending=pending) -> bool:
                for k in list(pending):
                    if fuzzers[k].take(lambda m, b=b: m.get_type() == "PING" and
                                       m.seq == 100000 + b and m.target_system == 246):
                        pending.discard(k)
                return not pending

            ok = run_until(fuzzers, pongs, 1.0)
            missing_pongs += 0 if ok else 1
            assert missing_pongs <= 3, (
                f"batch {b}: valid PINGs sent after garbage went unanswered {missing_pongs} times")
            if b % max(1, nbatch // 10) == 0 or b == nbatch - 1:
                rss.append((sent, rss_mb(proc)))
        elapsed = time.monotonic() - t_start
        drops = None if drops0 is None else udp_drops(vport) - drops0
        alive = proc.poll() is None
        telemetry = sum(f.datagrams for f in fuzzers)
        hb = [f.counts["HEARTBEAT"] for f in fuzzers]
        print(f"\nfuzz: hypothesis pool {len(pool)} msgs in {t_hyp:.1f} s, {N_FUZZ} packets "
              f"generated in {t_gen:.1f} s ({dropped} state-changing orders left out); first "
              f"byte {dict(kinds)}; {decodable} hold at least one valid message")
        print(f"fuzz: sent {sent} datagrams to {len(vport)} ports in {elapsed:.1f} s = "
              f"{sent / elapsed:.0f}/s, kernel drops {drops}, missing pongs {missing_pongs}, "
              f"telemetry received meanwhile {telemetry} (heartbeats per link {hb})")
        print("fuzz: RSS (packets sent, MiB): " + ", ".join(f"{s}: {r:.1f}" for s, r in rss))
        assert alive, proc.stdout.read() if proc.stdout else ""
        assert sent >= 100_000
        if drops is not None:
            assert drops == 0, "the mock's sockets overflowed: packets were not all processed"
        assert missing_pongs == 0, "a valid PING after garbage went unanswered"
        # RSS: the first tenth is warm-up (interned strings, pymavlink's caches, the allocator's
        # arenas). Beyond it the mock holds no per-packet state, so growth over the remaining
        # ~108,000 packets must stay under 2 MiB: a leak of 20 bytes a packet (less than one
        # Python object) would exceed it. Measured: flat to within ~0.3 MiB.
        growth = rss[-1][1] - rss[1][1]
        assert growth < 2.0, f"RSS grew {growth:.1f} MiB from {rss[1]} to {rss[-1]}"
        assert not seen_armed, f"garbage armed vehicle(s) {set(seen_armed)}"
        assert not non_finite, non_finite[:5]
        assert not moved, f"a vehicle moved on the ground under garbage: {moved[:3]}"
        assert not faults, faults
        assert min(hb) >= int(elapsed) - 1, "telemetry stalled during the fuzz"

        # every vehicle answers on both links
        eps = [Endpoint(ports.onboard_port + i, i + 1, bind_port=ports.onboard_target + i)
               for i in range(n)]
        for i in range(n):
            for e in (eps[i], fuzzers[n + i]):
                assert e.ping(7000 + i), f"vehicle {i} does not answer PING on {e.dest}"
                assert e.command(CMD_REQUEST_MESSAGE, ID_AUTOPILOT_VERSION) == 0
                assert e.wait(lambda m: m.get_type() == "AUTOPILOT_VERSION", 1.0) is not None
        # parameters: whatever garbage arrived, every value is finite and within its range;
        # PARAM_SETs with real names and absurd finite values are clamped, so reset them
        changed = 0
        for e in eps:
            got = params_of(e, others=[x for x in eps if x is not e])
            assert set(got) == set(PARAM_NAMES)
            for pd in PARAMS:
                v = got[pd.name]
                assert math.isfinite(v), (pd.name, v)
                assert (pd.minimum is None or v >= pd.minimum - 1e-3) and (
                    pd.maximum is None or v <= pd.maximum + 1e-3), (pd.name, v)
                if not math.isclose(v, pd.default, rel_tol=1e-6, abs_tol=1e-6):
                    changed += 1
                    assert set_param(e, pd.name, pd.default) is not None
        print(f"fuzz: {changed} parameter values clamped by the fuzz, reset to defaults")

        # fly: arm, take off, OFFBOARD; under a barrage of NaN/inf/absurd setpoints, hover then
        # fly north at 1 m/s, both unperturbed
        for e in eps:
            e.record |= {"LOCAL_POSITION_NED", "HEARTBEAT", "STATUSTEXT"}
        bad = bad_setpoint_pool(300)  # before OFFBOARD: drawing them takes a while
        packed = [[e.pack(setpoint_msg(e.target, *f)) for f in bad] for e in eps]
        take_off(eps)
        enter_offboard(eps)
        count = [0]

        def barrage(now: float) -> None:
            for e, pk in zip(eps, packed, strict=True):
                e.send_raw(pk[count[0] % len(pk)])
            count[0] += 1

        run_until(eps, lambda: False, 0.8, Every(0.05, lambda: [e.setpoint_vel(0) for e in eps]))
        start = [ned(e) for e in eps]
        run_until(eps, lambda: False, 2.0, ticks(
            Every(0.05, lambda: [e.setpoint_vel(0) for e in eps]), barrage))
        for e, s in zip(eps, start, strict=True):
            d = ned(e) - s
            assert np.linalg.norm(d[:3]) < 0.25, f"moved under NaN setpoints: {d}; " + story(e)
            assert heartbeat(e).custom_mode == MODE_OFFBOARD
        start = [ned(e) for e in eps]
        t_fly = time.monotonic()
        run_until(eps, lambda: False, 3.0, ticks(
            Every(0.05, lambda: [e.setpoint_vel(1.0) for e in eps]), barrage))
        dt = time.monotonic() - t_fly
        for e, s in zip(eps, start, strict=True):
            d = ned(e) - s
            hist = [m for t, m in e.history["LOCAL_POSITION_NED"] if t >= t_fly]
            assert all(all(math.isfinite(x) for x in (m.x, m.y, m.z, m.vx, m.vy, m.vz))
                       for m in hist)
            assert 1.5 < d[0] < 3.3, f"flew {d[0]:.2f} m north in {dt:.1f} s at 1 m/s"
            assert abs(d[1]) < 0.25 and abs(d[2]) < 0.25, f"drifted {d[:3]}"
            assert 0.6 < ned(e)[3] < 1.1, f"vx {ned(e)[3]:.2f} after {dt:.1f} s at 1 m/s"
            assert heartbeat(e).custom_mode == MODE_OFFBOARD
        legs = [round(float(ned(e)[0] - s[0]), 2) for e, s in zip(eps, start, strict=True)]
        print(f"fuzz: after it, 3 vehicles flew OFFBOARD under {count[0] * n} bad setpoints; "
              f"north legs {legs} m")
        assert not [m.text for e in eps for _, m in e.history["STATUSTEXT"]
                    if m.text.startswith("mock fault")]
        assert proc.poll() is None
        for e in eps + fuzzers:
            e.close()


# ---- 2. isolation -------------------------------------------------------------------------------
FLOOD = r"""
import socket, sys, time
import numpy as np
from pymavlink.dialects.v20 import development as mav
ports = [int(p) for p in sys.argv[1].split(",")]
duration, rate = float(sys.argv[2]), float(sys.argv[3])
rng = np.random.default_rng(5)
c = mav.MAVLink(None, 250, 1)
nan, inf = float("nan"), float("inf")
pool = [rng.integers(0, 256, int(rng.integers(0, 301)), dtype=np.uint8).tobytes()
        for _ in range(600)]
for k in range(200):  # a third of it asks for replies: parameter lists, messages, acks
    for m in (mav.MAVLink_param_request_list_message(1, 1),
              mav.MAVLink_param_request_list_message(1, 1),
              mav.MAVLink_command_long_message(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0),
              mav.MAVLink_set_position_target_local_ned_message(
                  0, 1, 1, 1, 0x0DC7, 0, 0, 0, nan, 1e30, inf, 0, 0, 0, 0, 0),
              mav.MAVLink_command_long_message(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0),
              mav.MAVLink_command_long_message(1, 1, int(rng.integers(0, 65536)), 0,
                                               *[nan] * 7),
              mav.MAVLink_param_set_message(1, 1, b"MIS_TAKEOFF_ALT", nan, 9)):
        b = m.pack(c)
        c.seq = (c.seq + 1) % 256
        pool += [b, b[:len(b) // 2], b]
prl = mav.MAVLink_param_request_list_message(1, 1).pack(c)
pool += [prl * 60] * 200  # 60 frames in a datagram (720 bytes), each asking for 25 replies
dests = [("127.0.0.1", p) for p in ports]
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
print("ready", flush=True)
n, t0 = 0, time.monotonic()
while (now := time.monotonic()) < t0 + duration:
    while n < (now - t0) * rate:
        s.sendto(pool[n % len(pool)], dests[n & 1])
        n += 1
    time.sleep(0.0005)
print(n, flush=True)
"""


def test_flooding_one_vehicle_does_not_disturb_another() -> None:
    flood_s, rate = 13.0, 40_000.0
    with running_mock(2) as (ports, proc):
        e1 = Endpoint(ports.onboard_port + 1, 2, bind_port=ports.onboard_target + 1)
        e1.record |= {"HEARTBEAT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"}
        assert run_until([e1], lambda: armable(e1), 10)
        v0 = [ports.onboard_port, ports.gcs_port]
        drops0 = udp_drops(v0)
        flood = subprocess.Popen([sys.executable, "-c", FLOOD, ",".join(map(str, v0)),
                                  str(flood_s), str(rate)], stdout=subprocess.PIPE, text=True)
        try:
            assert flood.stdout.readline().strip() == "ready"
            t0 = time.monotonic()
            mock_ps = psutil.Process(proc.pid)
            mock_ps.cpu_percent()
            run_until([e1], lambda: False, 1.0)  # the flood is on
            take_off([e1])
            t_up = time.monotonic() - t0 - 1.0
            enter_offboard([e1], vel=(1.0, 0.0, 0.0))
            start, t_fly = ned(e1), time.monotonic()
            run_until([e1], lambda: False, 3.0, Every(0.05, lambda: e1.setpoint_vel(1.0)))
            moved, dt = ned(e1) - start, time.monotonic() - t_fly
            run_until([e1], lambda: time.monotonic() - t0 > flood_s - 0.5, flood_s,
                      Every(0.05, lambda: e1.setpoint_vel(0.0)))
            t1 = time.monotonic()
            cpu = mock_ps.cpu_percent()
            sent = int(flood.communicate(timeout=10)[0].split()[-1])
        finally:
            if flood.poll() is None:
                flood.kill()
                flood.wait()
        drops = None if drops0 is None else udp_drops(v0) - drops0
        a, b = t0 + 0.5, t1

        def window(t: str) -> list[float]:
            return [ts for ts, _ in e1.history[t] if a <= ts <= b]

        hb, gpi = window("HEARTBEAT"), window("GLOBAL_POSITION_INT")
        span = b - a
        hb_gap = max(np.diff(hb))
        gpi_hz = (len(gpi) - 1) / (gpi[-1] - gpi[0])
        gpi_gap = max(np.diff(gpi))
        print(f"\nisolation: flood of {sent} datagrams to vehicle 0 in {flood_s:.0f} s "
              f"({sent / flood_s:.0f}/s, kernel dropped {drops}), mock CPU {cpu:.0f} %; "
              f"vehicle 1 over {span:.1f} s: {len(hb)} heartbeats (max gap {hb_gap:.2f} s), "
              f"GLOBAL_POSITION_INT {gpi_hz:.1f} Hz (max gap {gpi_gap * 1e3:.0f} ms), "
              f"took off in {t_up:.1f} s, flew {moved[0]:.2f} m north in {dt:.1f} s at 1 m/s")
        assert proc.poll() is None
        assert sent > 0.8 * rate * flood_s
        assert abs(len(hb) - span) <= 1.5 and hb_gap < 1.5, hb
        assert 45.0 < gpi_hz < 55.0 and gpi_gap < 0.25
        assert t_up < 8.0, "the takeoff was slowed down"
        assert 1.5 < moved[0] < 3.3 and abs(moved[1]) < 0.3, moved
        # vehicle 0 itself survived it
        e0 = Endpoint(ports.onboard_port, 1, bind_port=ports.onboard_target)
        assert e0.ping(1) and e0.command(CMD_REQUEST_MESSAGE, ID_AUTOPILOT_VERSION) == 0
        e0.close()
        e1.close()


# ---- 3. MAVLink 2 signing -----------------------------------------------------------------------
KEY = hashlib.sha256(b"fleetgcs: the key of vehicle 0").digest()
WRONG_KEY = hashlib.sha256(b"not the key").digest()


def _no_ack(e: Endpoint, cmd: int, *params: float, timeout: float = 0.8, v1: bool = False,
            others=()) -> bool:
    p = [*params, *[0.0] * (7 - len(params))]
    e.send(mav.MAVLink_command_long_message(e.target, 1, cmd, 0, *p), v1=v1)
    return e.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, timeout,
                  others) is None


def test_signing_refuses_unsigned_and_forged_and_signs_telemetry() -> None:
    with running_mock(2, "--signing-key", f"0:{KEY.hex()}") as (ports, proc):
        # the owner: signs with the key, listens where the vehicle sends, verifies telemetry
        owner = Endpoint(ports.onboard_port, 1, bind_port=ports.onboard_target, key=KEY)
        owner.record.add("HEARTBEAT")
        assert run_until([owner], lambda: armable(owner), 10), "no verified telemetry"
        assert all(m.get_signed() and m.get_link_id() == 0 for _, m in owner.history["HEARTBEAT"])
        plain = Endpoint(ports.onboard_port, 1)  # no key
        forger = Endpoint(ports.onboard_port, 1, key=WRONG_KEY)
        others = [owner]

        assert owner.command(CMD_SET_MESSAGE_INTERVAL, 0, 100_000) == 0  # HEARTBEAT 10 Hz

        def armed() -> bool:  # from a heartbeat sent after what came before
            n = owner.counts["HEARTBEAT"] + 1
            assert run_until([owner], lambda: owner.counts["HEARTBEAT"] > n, 1.0)
            return bool(heartbeat(owner).base_mode & ARMED_FLAG)

        n_hb = owner.counts["HEARTBEAT"]
        assert _no_ack(plain, CMD_ARM, 1.0, others=others), "unsigned ARM acknowledged"
        assert _no_ack(plain, CMD_ARM, 1.0, v1=True, others=others), "MAVLink 1 ARM acked"
        assert not plain.ping(1, timeout=0.5)
        assert _no_ack(forger, CMD_ARM, 1.0, others=others), "ARM signed with a wrong key acked"
        assert not forger.ping(2, timeout=0.5)
        # unsigned frames of an unknown message id must not redirect the vehicle's telemetry
        plain.send_raw(frame_v2(4242, b"\x01\x02", GCS_SYS, GCS_COMP, 0, 0))
        run_until([owner, plain], lambda: False, 1.2)
        assert not armed()
        assert owner.counts["HEARTBEAT"] > n_hb, "telemetry went elsewhere"
        assert plain.datagrams == 0 and forger.datagrams == 0, "telemetry went to a stranger"
        # a forged frame claiming the owner's stream with a far-future timestamp must not lock
        # the owner out (pymavlink records the timestamp before it checks the signature)
        bad = _codec(GCS_SYS, GCS_COMP, WRONG_KEY, link_id=0)
        bad.signing.timestamp = 2**48 - 16
        forger.send_raw(mav.MAVLink_ping_message(0, 0, 0, 0).pack(bad))
        assert owner.command(CMD_ARM, 1.0) == 0, "a correctly signed ARM was refused"
        arm_frame = owner.last_sent
        assert armed()
        assert owner.command(CMD_ARM, 0.0) == 0
        assert not armed()
        owner.send_raw(arm_frame)  # a replay of a signed frame: refused
        forger.send_raw(arm_frame)
        assert owner.wait(lambda m: m.get_type() == "COMMAND_ACK", 0.8) is None
        assert not armed(), "a replayed ARM armed the vehicle"
        # the GCS link is signed too, with its own link id
        gcs = Endpoint(ports.gcs_port, 1, key=KEY, link_id=1)
        assert gcs.ping(3)
        assert run_until([gcs], lambda: "HEARTBEAT" in gcs.last, 2.0)
        assert gcs.last["HEARTBEAT"].get_signed() and gcs.last["HEARTBEAT"].get_link_id() == 1
        assert not Endpoint(ports.gcs_port, 1).ping(4, timeout=0.5)
        # forged frames from many made-up streams: nothing is remembered of them
        rng = np.random.default_rng(3)
        rss0 = rss_mb(proc)
        for k in range(40_000):
            link, sysid, comp = (int(x) for x in rng.integers(0, 256, 3))
            bad.srcSystem, bad.srcComponent, bad.signing.link_id = sysid, comp, link
            bad.signing.timestamp = _signing_now() + int(rng.integers(0, 10**6))
            forger.send_raw(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(bad))
            if k % 100 == 99:
                assert owner.ping(10 + k, timeout=2.0)
        growth = rss_mb(proc) - rss0
        print(f"\nsigning: 40000 forged frames from distinct streams: RSS {rss0:.1f} MiB, "
              f"+{growth:.2f} MiB")
        # a table entry per forged stream would cost ~130 bytes each, 5 MiB in all
        assert growth < 1.5
        assert owner.command(CMD_ARM, 1.0) == 0 and armed()
        # vehicle 1 has no key: plain MAVLink as usual, unsigned telemetry
        v1 = Endpoint(ports.onboard_port + 1, 2, bind_port=ports.onboard_target + 1)
        v1.record.add("HEARTBEAT")
        assert run_until([v1], lambda: armable(v1), 5)
        assert v1.command(CMD_ARM, 1.0) == 0
        assert v1.command(CMD_ARM, 0.0) == 0
        assert all(not m.get_header().incompat_flags & 1 for _, m in v1.history["HEARTBEAT"])
        assert proc.poll() is None
        for e in (owner, plain, forger, gcs, v1):
            e.close()


def test_signed_telemetry_timestamps_follow_the_clock(monkeypatch) -> None:
    """A client that connects after the mock has run for a while (here, its clock says an hour)
    must accept the telemetry: a new stream is accepted only within a minute of its own clock,
    so the vehicle's signing timestamp must follow the wall clock, not count messages."""
    from mockfleet import free_port_block

    from sitl_mock.server import MockServer, Ports

    base = free_port_block(4)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", base + 1))
    rx.setblocking(False)
    server = MockServer(np.zeros((1, 3)), (47.397742, 8.545594, 488.0), boot_time_s=0.1,
                        ports=Ports(base, base + 1, base + 2, base + 3), signing_keys={0: KEY})
    real = time.time
    try:
        monkeypatch.setattr(time, "time", lambda: real() + 3600.0)
        server.run(0.3)
    finally:
        server.close()
    client = _codec(GCS_SYS, GCS_COMP, KEY)  # its timestamp: now (an hour on)
    accepted = rejected = 0
    while True:
        try:
            data = rx.recv(65535)
        except BlockingIOError:
            break
        ok = parse_datagram(client, data)
        accepted += len(ok)
        rejected += not ok
    rx.close()
    assert accepted > 50 and rejected == 0, (accepted, rejected)


# ---- 4. NaN / inf / absurd setpoints ------------------------------------------------------------
def test_non_finite_setpoints_are_ignored_and_do_not_keep_offboard_alive() -> None:
    with running_mock(1) as (ports, proc):
        e = Endpoint(ports.onboard_port, 1, bind_port=ports.onboard_target)
        e.record |= {"LOCAL_POSITION_NED", "HEARTBEAT"}
        bad = [e.pack(setpoint_msg(tgt, *f)) for f in bad_setpoint_pool(300) for tgt in (0, 1)]
        k = [0]

        def barrage(now: float) -> None:  # several bad setpoints per loop, ~1 kHz in all
            for _ in range(5):
                e.send_raw(bad[k[0] % len(bad)])
                k[0] += 1

        take_off([e])
        loss_t = params_of(e)["COM_OF_LOSS_T"]
        assert e.command(CMD_SET_MESSAGE_INTERVAL, 0, 50_000) == 0  # HEARTBEAT at 20 Hz
        # only bad setpoints: OFFBOARD is not available
        run_until([e], lambda: False, 0.6, barrage)
        assert e.command(CMD_DO_SET_MODE, 1, 6) == 1  # MAV_RESULT_TEMPORARILY_REJECTED
        run_until([e], lambda: False, 0.2)
        assert heartbeat(e).custom_mode != MODE_OFFBOARD
        # valid setpoints at 20 Hz: north at 1 m/s
        enter_offboard([e], vel=(1.0, 0.0, 0.0))
        valid = Every(0.05, lambda: e.setpoint_vel(1.0))
        run_until([e], lambda: False, 2.0, valid)
        v_before = ned(e)[3:]
        t_b = time.monotonic()
        run_until([e], lambda: False, 2.5, ticks(valid, barrage))  # and bad ones, 50 for 1
        sent_bad = k[0]
        samples = np.array([[m.vx, m.vy, m.vz] for t, m in e.history["LOCAL_POSITION_NED"]
                            if t >= t_b])
        print(f"\nsetpoints: {sent_bad} bad setpoints among 50 valid; vx {v_before[0]:.2f} -> "
              f"{samples[:, 0].min():.2f}..{samples[:, 0].max():.2f} m/s")
        assert np.isfinite(samples).all()
        assert samples[:, 0].min() > v_before[0] - 0.1 and samples[:, 0].max() < 1.05
        assert np.abs(samples[:, 1:]).max() < 0.1
        assert heartbeat(e).custom_mode == MODE_OFFBOARD
        # now only bad setpoints: they count as none, offboard is lost after COM_OF_LOSS_T
        run_until([e], lambda: False, 0.3, ticks(valid, barrage))
        t_last = time.monotonic()
        e.setpoint_vel(1.0)
        assert run_until([e], lambda: heartbeat(e).custom_mode != MODE_OFFBOARD, loss_t + 2.0,
                         barrage)
        t_lost = time.monotonic() - t_last
        hb = heartbeat(e)
        print(f"setpoints: offboard lost {t_lost:.2f} s after the last valid setpoint "
              f"(COM_OF_LOSS_T {loss_t:.1f} s) under {k[0] - sent_bad} bad ones; "
              f"mode {hb.custom_mode:#x}")
        assert loss_t - 0.05 < t_lost < loss_t + 0.4
        assert hb.custom_mode == MODE_RTL and hb.system_status == MAV_STATE_CRITICAL
        assert proc.poll() is None
        e.close()


def test_message_interval_churn_does_not_multiply_streams() -> None:
    with running_mock(1) as (ports, proc):
        e = Endpoint(ports.onboard_port, 1, bind_port=ports.onboard_target)
        e.record.add("HEARTBEAT")
        assert run_until([e], lambda: "HEARTBEAT" in e.last, 5)
        rss0 = rss_mb(proc)
        for _ in range(300):  # stop HEARTBEAT, start it again at 1 Hz
            assert e.command(CMD_SET_MESSAGE_INTERVAL, 0, -1) == 0
            assert e.command(CMD_SET_MESSAGE_INTERVAL, 0, 1_000_000) == 0
        t0 = time.monotonic()
        run_until([e], lambda: False, 3.0)
        n = sum(1 for t, _ in e.history["HEARTBEAT"] if t >= t0)
        print(f"\ninterval churn: {n} heartbeats in 3 s after 300 stop/start cycles; RSS "
              f"{rss0:.1f} -> {rss_mb(proc):.1f} MiB")
        assert 2 <= n <= 4, f"{n} heartbeats in 3 s at 1 Hz"
        assert proc.poll() is None
        e.close()
