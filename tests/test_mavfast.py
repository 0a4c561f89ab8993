"""agents.mavfast against pymavlink: the same bytes out, the same messages in, and anything
it does not handle exactly (signed, MAVLink 1, bad CRC, cut, other messages) left to
pymavlink."""

from __future__ import annotations

import random

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav
from pymavlink.dialects.v20 import development as dev

from agents import mavfast
from sitl_mock import streams
from sitl_mock.px4 import Mode
from sitl_mock.streams import VehicleView


def _samples(rng: random.Random):
    yield mav.MAVLink_heartbeat_message(rng.randrange(40), 12, rng.randrange(256),
                                        rng.randrange(2**32), rng.randrange(9), 3)
    yield mav.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 0)  # all zero: one byte of payload
    yield mav.MAVLink_global_position_int_message(
        rng.randrange(2**32), rng.randrange(-900_000_000, 900_000_000),
        rng.randrange(-1_800_000_000, 1_800_000_000), rng.randrange(-10**6, 10**7),
        rng.randrange(-10**5, 10**5), rng.randrange(-3000, 3000), rng.randrange(-3000, 3000),
        rng.randrange(-3000, 3000), rng.choice([0, 65535, rng.randrange(36000)]))
    yield mav.MAVLink_set_position_target_local_ned_message(
        rng.randrange(2**32), rng.randrange(256), rng.randrange(256), rng.choice([1, 7, 8, 9]),
        rng.randrange(4096), *(rng.uniform(-50, 50) for _ in range(11)))
    yield mav.MAVLink_set_position_target_local_ned_message(  # trailing zeros cut
        0, 1, 1, 1, 0b110111000111, 0, 0, 0, 1.5, 0.0, -0.25, 0, 0, 0, 0, 0)


def _pymavlink_bytes(msg, seq: int, system: int, component: int) -> bytes:
    enc = mav.MAVLink(None, srcSystem=system, srcComponent=component)
    enc.seq = seq
    return bytes(msg.pack(enc))


def _fields(m) -> dict:
    return {f: getattr(m, f) for f in m.fieldnames}


@pytest.mark.parametrize("seed", range(20))
def test_frames_equal_pymavlinks_both_ways(seed: int) -> None:
    rng = random.Random(seed)
    for msg in _samples(rng):
        seq, system, component = rng.randrange(256), rng.randrange(1, 256), rng.randrange(256)
        ours = mavfast.encode_message(msg, seq, system, component)
        assert ours == _pymavlink_bytes(msg, seq, system, component), msg.get_type()
        theirs = mav.MAVLink(None).parse_buffer(ours)
        got = mavfast.decode(ours)
        assert got is not None and len(got) == len(theirs) == 1
        assert type(got[0]) is type(theirs[0])
        assert _fields(got[0]) == _fields(theirs[0])
        for h in ("get_srcSystem", "get_srcComponent", "get_seq", "get_msgId", "get_type"):
            assert getattr(got[0], h)() == getattr(theirs[0], h)()


def test_a_datagram_of_several_frames_and_the_mocks_dialect() -> None:
    rng = random.Random(7)
    msgs = list(_samples(rng))
    data = b"".join(mavfast.encode_message(m, k, 1, 1) for k, m in enumerate(msgs))
    got = mavfast.Decoder(dev).decode(data)
    assert [m.get_type() for m in got] == [m.get_type() for m in msgs]
    assert all(type(m).__module__ == dev.__name__ for m in got)
    assert [m.get_seq() for m in got] == list(range(len(msgs)))


def test_what_it_does_not_handle_is_left_to_pymavlink() -> None:
    gpi = mav.MAVLink_global_position_int_message(1, 2, 3, 4, 5, 6, 7, 8, 9)
    good = mavfast.encode_message(gpi, 0, 1, 1)
    bad_crc = good[:-1] + bytes([good[-1] ^ 0xFF])
    flipped = good[:12] + bytes([good[12] ^ 0x01]) + good[13:]
    signed = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    signed.signing.secret_key = bytes(32)
    signed.signing.sign_outgoing = True
    other = mav.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0, 0, 0).pack(
        mav.MAVLink(None, srcSystem=1, srcComponent=1))
    v1_magic = b"\xfe" + good[1:]
    for data in (bad_crc, flipped, good[:-3], good + good[:5], bytes(gpi.pack(signed)),
                 bytes(other), good + bytes(other), v1_magic, b"\xfd" * 3):
        assert mavfast.decode(data) is None, data.hex()
    assert mavfast.decode(b"") == []  # an empty datagram holds nothing (and is no error)


def test_frames_are_split_by_their_headers_as_pymavlink_reads_them() -> None:
    """`frames` finds each frame of a datagram (MAVLink 2 plain and signed, MAVLink 1) with
    its id and source, the same ones pymavlink parses out of it; anything cut or foreign is
    None (the datagram then goes to pymavlink whole)."""
    enc = mav.MAVLink(None, srcSystem=7, srcComponent=1)
    att = bytes(mav.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0, 0, 0).pack(enc))
    hb = bytes(mav.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(enc))
    signer = mav.MAVLink(None, srcSystem=9, srcComponent=2)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.sign_outgoing = True
    signed = bytes(mav.MAVLink_param_value_message(b"NAV_RCL_ACT", 1.0, 6, 1, 0).pack(signer))
    from pymavlink.dialects.v10 import common as mav1

    v1 = bytes(mav1.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(
        mav1.MAVLink(None, srcSystem=3, srcComponent=1)))
    data = att + signed + hb + v1
    got = mavfast.frames(data)
    assert [(m, s, c) for m, s, c, _, _ in got] == [(30, 7, 1), (22, 9, 2), (0, 7, 1), (0, 3, 1)]
    assert b"".join(data[a:b] for *_, a, b in got) == data
    parser = mav.MAVLink(None)
    parser.signing.secret_key = bytes(range(32))
    parser.signing.allow_unsigned_callback = lambda *_: True
    parsed = [m.get_type() for m in (parser.parse_buffer(data) or [])]
    assert parsed == ["ATTITUDE", "PARAM_VALUE", "HEARTBEAT", "HEARTBEAT"]
    for bad in (att[:-1], att + b"\x00", b"\x55" + att, hb[:5]):
        assert mavfast.frames(bad) is None, bad.hex()
    assert mavfast.frames(b"") == []


def _views(rng: random.Random):
    """Vehicle views in every mode and state, with odd values (negative, huge, zero)."""
    for mode in Mode:
        for armed in (False, True):
            yield VehicleView(
                system_id=rng.randrange(1, 256), mode=mode, armed=armed,
                system_status=rng.randrange(9), landed_state=rng.randrange(5),
                armable=rng.random() < 0.5, boot_s=rng.choice([0.0, rng.uniform(0, 4e6)]),
                pos_enu_m=np.array([rng.uniform(-3e3, 3e3) for _ in range(3)]),
                vel_enu_m_s=np.array([rng.uniform(-20, 20) for _ in range(3)]),
                acc_enu_m_s2=np.array([rng.uniform(-9, 9) for _ in range(3)]),
                yaw_enu_rad=rng.uniform(-7, 7), home_enu_m=np.zeros(3),
                datum=(47.3, 8.5, rng.uniform(-100, 3000)), battery_frac=rng.random(),
                target_enu_m=rng.choice([None, np.array([1.0, -2.0, 3.0])]),
                intended_mode=rng.choice([None, mode, Mode.OFFBOARD]))


@pytest.mark.parametrize("seed", range(3))
def test_every_message_the_mock_sends_packs_to_pymavlinks_bytes(seed: int) -> None:
    """The mock's telemetry goes out through `encode_message`: every builder's message, in
    every mode, and texts (char arrays), byte for byte what pymavlink's `pack` gives."""
    rng = random.Random(seed)
    seen = set()
    for view in _views(rng):
        msgs = [b(view) for b in streams.BUILDERS.values()]
        msgs.append(dev.MAVLink_statustext_message(rng.randrange(8), b"Takeoff detected",
                                                   0, 0))
        msgs.append(dev.MAVLink_statustext_message(6, b"x" * 50, 0, 0))  # full, no NUL
        msgs.append(dev.MAVLink_param_value_message(b"MIS_TAKEOFF_ALT", 2.5, 9, 900, 17))
        for msg in msgs:
            if msg is None:
                continue
            seq, system = rng.randrange(256), view.system_id
            theirs = dev.MAVLink(None, srcSystem=system, srcComponent=1)
            theirs.seq = seq
            assert mavfast.encode_message(msg, seq, system, 1) == bytes(msg.pack(theirs)), \
                msg.get_type()
            seen.add(msg.get_type())
    assert seen >= set(streams.BUILDERS) - {"POSITION_TARGET_GLOBAL_INT"} | {"STATUSTEXT"}


_INT_RANGE = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-2**15, 2**15 - 1),
              "uint16_t": (0, 2**16 - 1), "int32_t": (-2**31, 2**31 - 1),
              "uint32_t": (0, 2**32 - 1), "int64_t": (-2**63, 2**63 - 1),
              "uint64_t": (0, 2**64 - 1)}


def _value(rng: random.Random, kind: str, zero: bool):
    if kind in ("float", "double"):
        return 0.0 if zero else rng.uniform(-1e6, 1e6)
    if kind == "char":
        return b""
    lo, hi = _INT_RANGE[kind]
    return 0 if zero else rng.randint(lo, hi)


def test_every_message_of_the_dialect_packs_to_pymavlinks_bytes() -> None:
    """Not only what the mock sends today: every message of its dialect, all zero (one byte
    of payload kept) and random (arrays full, char arrays full or short)."""
    rng = random.Random(3)
    for cls in set(dev.mavlink_map.values()):
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        kinds = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
        for zero in (True, False):
            args = []
            for name in cls.fieldnames:
                n, kind = lengths[name], kinds[name]
                if kind == "char":
                    args.append(b"" if zero else bytes(rng.choice(b"ABCxyz_")
                                                       for _ in range(rng.randint(1, n or 1))))
                elif n:
                    args.append([_value(rng, kind, zero) for _ in range(n)])
                else:
                    args.append(_value(rng, kind, zero))
            msg = cls(*args)
            theirs = dev.MAVLink(None, srcSystem=7, srcComponent=3)
            theirs.seq = 200
            assert mavfast.encode_message(msg, 200, 7, 3) == bytes(msg.pack(theirs)), cls.msgname
