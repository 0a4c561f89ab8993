"""MAVLink 2 frames packed and unpacked with `struct` instead of pymavlink's generic path
(about a tenth of its cost): the mock's telemetry streams and the agents' setpoints, by the
hundred a second per vehicle.

Any message packs this way, unsigned (`encode_message`; `encode` from a tuple of fields for
`FAST_IDS`). Only the messages of `FAST_IDS` unpack this way, and only whole,
CRC-checked ones: `decode` returns None for anything else in a datagram (MAVLink 1, signed, a
bad CRC, a cut frame, another message) and the caller hands the datagram to pymavlink, which
then counts and reports it as it always did. What comes out is pymavlink's own message objects,
with the header pymavlink would give them, so nothing downstream can tell the paths apart
(tests/test_mavfast.py compares the bytes and the fields with pymavlink's).
"""

from __future__ import annotations

import operator
import struct

from pymavlink.dialects.v20 import common as mav
from pymavlink.dialects.v20.common import mcrf4xx  # the C CRC-16/MCRF4XX pymavlink uses

STX_V2 = 0xFD
STX_V1 = 0xFE
_HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sys, comp, id (24 bit)
_CRC = struct.Struct("<H")
FAST_IDS = (mav.MAVLINK_MSG_ID_HEARTBEAT, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
            mav.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED)
_LAYOUT = {i: (mav.mavlink_map[i].unpacker, mav.mavlink_map[i].crc_extra) for i in FAST_IDS}


def encode(msg_id: int, seq: int, system: int, component: int, fields: tuple) -> bytes:
    """One MAVLink 2 frame (unsigned) of message `msg_id` of `FAST_IDS`, `fields` in wire order
    (pymavlink's `ordered_fieldnames`)."""
    packer, extra = _LAYOUT[msg_id]
    return _frame(msg_id, seq, system, component, packer.pack(*fields), extra)


def _frame(msg_id: int, seq: int, system: int, component: int, payload: bytes,
           extra: int) -> bytes:
    """The frame around a packed payload: trailing zero bytes cut as MAVLink 2 does, header,
    CRC with the message's extra byte."""
    payload = payload.rstrip(b"\x00") or payload[:1]
    n = len(payload)
    header = _HEADER.pack(STX_V2, n, 0, 0, seq & 0xFF, system, component, msg_id & 0xFFFF,
                          msg_id >> 16)
    crc = mcrf4xx(payload + bytes((extra,)), mcrf4xx(header[1:], 0xFFFF))
    return header + payload + _CRC.pack(crc)


def encode_message(msg, seq: int, system: int, component: int) -> bytes:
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
    return _frame(msg_id, seq, system, component, payload, extra)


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
        self.in_order = frozenset(i for i, (cls, *_) in self.layout.items()
                                  if list(cls.orders) == list(range(len(cls.orders))))

    def decode(self, data: bytes) -> list | None:
        """The messages of a datagram made only of whole, valid, unsigned MAVLink 2 frames of
        `FAST_IDS` types, as pymavlink message objects; None if anything else is in it."""
        out = []
        i, end = 0, len(data)
        header = self.mav.MAVLink_header
        while i < end:
            if end - i < 12 or data[i] != STX_V2 or data[i + 2] != 0:
                return None  # not MAVLink 2, cut, or flagged (signed)
            n = data[i + 1]
            msg_id = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            layout = self.layout.get(msg_id)
            stop = i + 10 + n
            if layout is None or stop + 2 > end:
                return None
            cls, unpacker, extra = layout
            crc = mcrf4xx(bytes((extra,)), mcrf4xx(data[i + 1:stop], 0xFFFF))
            if crc != data[stop] | (data[stop + 1] << 8):
                return None  # pymavlink will count it as bad
            if n > unpacker.size:
                return None
            payload = data[i + 10:stop]
            if n < unpacker.size:
                payload = payload + bytes(unpacker.size - n)
            values = unpacker.unpack(payload)
            msg = cls(*values) if msg_id in self.in_order else \
                cls(*(values[o] for o in cls.orders))
            msg._signed = False
            msg._msgbuf = bytearray(data[i:stop + 2])
            msg._payload = payload
            msg._crc = crc
            msg._header = header(msg_id, 0, 0, n, data[i + 4], data[i + 5], data[i + 6])
            out.append(msg)
            i = stop + 2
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
