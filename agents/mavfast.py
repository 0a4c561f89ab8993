"""MAVLink 2 frames packed and unpacked with `struct` instead of pymavlink's generic path
(about a tenth of its cost): the mock's telemetry streams and the agents' setpoints, by the
hundred a second per vehicle.

Any message packs this way, unsigned (`encode_message`; `encode` from a tuple of fields for
`FAST_IDS`, signed too). Only the messages of `FAST_IDS` unpack this way, and only whole,
CRC-checked ones: `decode` returns None for anything else in a datagram (MAVLink 1, signed, a
bad CRC, a cut frame, another message) and the caller hands the datagram to pymavlink, which
then counts and reports it as it always did. What comes out is pymavlink's own message objects,
with the header pymavlink would give them, so nothing downstream can tell the paths apart
(tests/test_mavfast.py compares the bytes and the fields with pymavlink's).
"""

from __future__ import annotations

import hashlib
import hmac
import operator
import struct
import time

from pymavlink.dialects.v20 import common as mav
from pymavlink.dialects.v20.common import mcrf4xx  # the C CRC-16/MCRF4XX pymavlink uses

STX_V2 = 0xFD
STX_V1 = 0xFE
_HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sys, comp, id (24 bit)
_CRC = struct.Struct("<H")
FAST_IDS = (mav.MAVLINK_MSG_ID_HEARTBEAT, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
            mav.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED)
_LAYOUT = {i: (mav.mavlink_map[i].unpacker, mav.mavlink_map[i].crc_extra) for i in FAST_IDS}


def encode(msg_id: int, seq: int, system: int, component: int, fields: tuple,
           signing=None) -> bytes:
    """One MAVLink 2 frame of message `msg_id` of `FAST_IDS`, `fields` in wire order
    (pymavlink's `ordered_fieldnames`); signed with `signing` (pymavlink's `MAVLinkSigning` of
    the sender: its key, link id and timestamp, which is advanced as pymavlink advances it)."""
    packer, extra = _LAYOUT[msg_id]
    return _frame(msg_id, seq, system, component, packer.pack(*fields), extra, signing)


def _frame(msg_id: int, seq: int, system: int, component: int, payload: bytes,
           extra: int, signing=None) -> bytes:
    """The frame around a packed payload: trailing zero bytes cut as MAVLink 2 does, header,
    CRC with the message's extra byte, and with `signing` the signature block (MAVLink 2
    signing: link id, 48-bit timestamp, the first 6 bytes of SHA-256 over key + frame + both)."""
    payload = payload.rstrip(b"\x00") or payload[:1]
    n = len(payload)
    header = _HEADER.pack(STX_V2, n, 1 if signing is not None else 0, 0, seq & 0xFF, system,
                          component, msg_id & 0xFFFF, msg_id >> 16)
    crc = mcrf4xx(payload + bytes((extra,)), mcrf4xx(header[1:], 0xFFFF))
    frame = header + payload + _CRC.pack(crc)
    if signing is None:
        return frame
    frame += _SIGN_HEAD.pack(signing.link_id, signing.timestamp)[:7]
    signing.timestamp += 1
    return frame + hashlib.sha256(signing.secret_key + frame).digest()[:6]


_SIGN_HEAD = struct.Struct("<BQ")  # link id, timestamp (48 of its bits go on the wire)
SIGNING_EPOCH_S = 1420070400  # MAVLink 2 signing timestamps count 10 µs since 2015-01-01
NEW_STREAM_MAX_AGE = 6_000_000  # a new signed stream may be a minute behind our clock, no more


def signing_clock() -> int:
    """Now, as a MAVLink 2 signing timestamp."""
    return int((time.time() - SIGNING_EPOCH_S) * 1e5)


def check_signature(signing, msgbuf, system: int, component: int) -> bool:
    """pymavlink's `MAVLink.check_signature`, mended: pymavlink (2.4.x) records a stream's
    timestamp before it checks the signature, so one forged frame with a far-future timestamp
    locks the real sender out for good, and forged frames from made-up (link, system,
    component) streams grow its table without bound. Here only an authentic frame touches that
    state; replays and stale new streams are refused as the MAVLink 2 signing spec says.
    `signing`: the receiver's `MAVLinkSigning`."""
    stamp = signed_stamp(bytes(msgbuf), signing.secret_key)
    if stamp is None:
        return False
    stream = (msgbuf[-13], system, component)
    last = signing.stream_timestamps.get(stream)
    if last is not None:
        if stamp <= last:
            return False  # a replay, or older than what this stream sent already
    elif stamp + NEW_STREAM_MAX_AGE < max(signing.timestamp, signing_clock()):
        return False  # a new stream, over a minute old: a replay of an old capture
    signing.stream_timestamps[stream] = stamp
    signing.timestamp = max(signing.timestamp, stamp)
    return True


def signed_stamp(frame: bytes, key: bytes) -> int | None:
    """A whole signed MAVLink 2 frame's signing timestamp if its signature is `key`'s, else
    None. (The caller checks the timestamp against the stream's last: replays.)"""
    if len(frame) < 25 or frame[0] != STX_V2 or not frame[2] & 0x01:
        return None
    if not hmac.compare_digest(hashlib.sha256(key + frame[:-6]).digest()[:6], frame[-6:]):
        return None
    return int.from_bytes(frame[-12:-6], "little")


def encode_message(msg, seq: int, system: int, component: int, signing=None) -> bytes:
    """`encode` of any pymavlink message object: its payload packed from its fields in wire
    order as pymavlink's own `pack` does (arrays spread, char arrays as their raw bytes), the
    frame and CRC as `encode` makes them. Raises what `struct` raises on a field out of range."""
    cls = type(msg)
    plan = _PLANS.get(cls)
    if plan is None:
        plan = _PLANS[cls] = _plan(cls)
    packer, extra, msg_id, values, arrays = plan
    if arrays is None:  # no arrays: the fields are the packer's arguments
        payload = packer.pack(*values(msg))
    else:
        args = []
        for value, length in zip(values(msg), arrays, strict=True):
            if length:
                args.extend(value[:length])  # pymavlink reads the first `length`
            else:
                args.append(value)
        payload = packer.pack(*args)
    return _frame(msg_id, seq, system, component, payload, extra, signing)


_PLANS: dict[type, tuple] = {}


def _plan(cls) -> tuple:
    """What `encode_message` reads of a message class: its packer, CRC extra and id, a getter
    of its wire fields (pymavlink keeps a char array's bytes in `_<name>_raw`, packed whole),
    and the length of each array to spread (None if it has none)."""
    types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
    names, arrays = [], []
    for name, length in zip(cls.ordered_fieldnames, cls.array_lengths, strict=True):
        char = types[name] == "char"
        names.append(f"_{name}_raw" if char else name)
        arrays.append(0 if char else length)
    getter = operator.attrgetter(*names)
    values = getter if len(names) > 1 else (lambda m: (getter(m),))
    # not msg.id: HIGHRES_IMU, BATTERY_STATUS... have a field "id"
    return cls.unpacker, cls.crc_extra, cls.id, values, tuple(arrays) if any(arrays) else None


class Decoder:
    """`decode` for one pymavlink dialect (`common` for the agents, `development` for the
    mock): its message classes are what comes out."""

    def __init__(self, dialect=mav):
        self.mav = dialect
        self.layout = {i: (dialect.mavlink_map[i], *_LAYOUT[i]) for i in FAST_IDS}
        # messages whose wire order is their constructor's (GLOBAL_POSITION_INT): no reorder
        self.refused = 0  # signed frames that failed the check, of datagrams that held others
        self.in_order = frozenset(i for i, (cls, *_) in self.layout.items()
                                  if list(cls.orders) == list(range(len(cls.orders))))

    def decode(self, data: bytes, signed=None) -> list | None:
        """The messages of a datagram made only of whole, valid, unsigned MAVLink 2 frames of
        `FAST_IDS` types, as pymavlink message objects; None if anything else is in it. With
        `signed` (a signature check: frame, system, component → bool, as pymavlink's
        `check_signature`), only whole signed frames that pass it: the whole datagram is read
        before any signature is checked (a check records the frame's timestamp, so a frame
        checked here and read again by pymavlink would be refused as a replay); of a datagram
        whose every frame fails, None (pymavlink refuses and counts them), else the frames that
        pass (the others counted in `refused`)."""
        frames = []
        i, end = 0, len(data)
        flags, tail = (0, 0) if signed is None else (1, 13)
        while i < end:
            if end - i < 12 or data[i] != STX_V2 or data[i + 2] != flags:
                return None  # not MAVLink 2, cut, or (not) flagged signed
            n = data[i + 1]
            msg_id = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            layout = self.layout.get(msg_id)
            stop = i + 10 + n
            if layout is None or stop + 2 + tail > end:
                return None
            crc = mcrf4xx(bytes((layout[2],)), mcrf4xx(data[i + 1:stop], 0xFFFF))
            if crc != data[stop] | (data[stop + 1] << 8):
                return None  # pymavlink will count it as bad
            if n > layout[1].size:
                return None
            frames.append((i, n, msg_id, stop, crc, layout))
            i = stop + 2 + tail
        out = []
        header = self.mav.MAVLink_header
        for i, n, msg_id, stop, crc, (cls, unpacker, _) in frames:
            frame = bytearray(data[i:stop + 2 + tail])
            if signed is not None and not signed(frame, data[i + 5], data[i + 6]):
                self.refused += 1
                continue
            payload = data[i + 10:stop]
            if n < unpacker.size:
                payload = payload + bytes(unpacker.size - n)
            values = unpacker.unpack(payload)
            msg = cls(*values) if msg_id in self.in_order else \
                cls(*(values[o] for o in cls.orders))
            msg._signed = signed is not None
            msg._msgbuf = frame
            msg._payload = payload
            msg._crc = crc
            msg._header = header(msg_id, flags, 0, n, data[i + 4], data[i + 5], data[i + 6])
            out.append(msg)
        if frames and not out:
            self.refused -= len(frames)  # pymavlink counts them
            return None
        return out


decode = Decoder().decode


def frames(data: bytes) -> list[tuple[int, int, int, int, int]] | None:
    """Each MAVLink 1 or 2 frame a datagram holds, by its header alone: (message id, system,
    component, start, end). None unless the datagram is whole frames end to end. Nothing is
    checked beyond the lengths (no CRC, no signature): what a link reads this way it must still
    hand to pymavlink to trust; it only learns which frames it can leave unread."""
    out = []
    i, end = 0, len(data)
    while i < end:
        stx = data[i]
        if stx == STX_V2:
            if end - i < 12:
                return None
            stop = i + 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
            msg_id = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            system, component = data[i + 5], data[i + 6]
        elif stx == STX_V1:
            if end - i < 8:
                return None
            stop = i + 8 + data[i + 1]
            msg_id, system, component = data[i + 5], data[i + 3], data[i + 4]
        else:
            return None
        if stop > end:
            return None
        out.append((msg_id, system, component, i, stop))
        i = stop
    return out
