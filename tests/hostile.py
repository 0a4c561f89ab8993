"""Hostile MAVLink for the SITL mock's robustness tests (tests/test_mock_robustness.py): a raw
UDP endpoint that speaks MAVLink with our own bytes, hypothesis strategies for hostile messages,
seeded bulk generators of malformed frames, and the flight helpers (arm, take off, OFFBOARD)
those tests drive the mock with."""

from __future__ import annotations

import functools
import math
import re
import select
import socket
import struct
import subprocess
import time
from collections import Counter, defaultdict
from collections.abc import Callable

import numpy as np
import psutil
from hypothesis import HealthCheck, Phase, given, seed, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import development as mav

from sitl_mock.px4 import PARAMS, ParamType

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
def signing_now() -> int:
    return int((time.time() - SIGNING_EPOCH) * 1e5)


def make_codec(sysid: int, compid: int, key: bytes | None = None, link_id: int = 0) -> mav.MAVLink:
    m = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    m.robust_parsing = True
    if key is not None:
        m.signing.secret_key = key
        m.signing.link_id = link_id
        m.signing.sign_outgoing = True
        m.signing.timestamp = signing_now()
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
        self.mav = make_codec(sysid, compid, key, link_id)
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
    codec = make_codec(1, 1)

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
    codec = make_codec(1, 1)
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
