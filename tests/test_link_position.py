"""The pymavlink link takes its vehicle's GLOBAL_POSITION_INT by a short path (one frame, one
datagram, CRC checked, no message object): exactly what the general path makes of the same
datagrams, and nothing from another system or with a bad CRC."""

from __future__ import annotations

import random
import socket
import time

import numpy as np
from mockfleet import free_port_block
from pymavlink.dialects.v20 import common as mav

from agents import mavfast
from agents.links.pymavlink_link import PymavlinkLink

DATUM = (47.397742, 8.545594, 488.0)


def _gpi(rng: random.Random, system: int = 1) -> bytes:
    zero = rng.random() < 0.3  # trailing fields zero: MAVLink 2 cuts them off the payload
    msg = mav.MAVLink_global_position_int_message(
        rng.randrange(2**32), rng.randrange(473_900_000, 474_000_000),
        rng.randrange(85_400_000, 85_500_000), rng.randrange(480_000, 520_000),
        rng.randrange(-5_000, 30_000), rng.randrange(-900, 900), rng.randrange(-900, 900),
        0 if zero else rng.randrange(-300, 300), 0 if zero else rng.randrange(36_000))
    return mavfast.encode_message(msg, rng.randrange(256), system, 1)


def _feed(short_path: bool, datagrams: list[bytes], ignored: set[int]) -> list[tuple]:
    port = free_port_block(1)
    link = PymavlinkLink(f"udpin:127.0.0.1:{port}", DATUM, 1)
    if not short_path:
        link._position_frame = lambda data, now: False
    link._streams_checked_m = link._last_hb_sent = float("inf")  # nothing sent back
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    seen = []
    try:
        for k, d in enumerate(datagrams):
            tx.sendto(d, ("127.0.0.1", port))
            # a datagram that changes nothing is given 0.2 s to (wrongly) change something
            deadline = time.monotonic() + (0.2 if k in ignored else 2.0)
            before = link.telemetry.last_rx_s
            while time.monotonic() < deadline:
                if link.poll().last_rx_s != before:
                    break
            tel = link.telemetry
            seen.append((tuple(tel.pos_enu_m.round(9)), tuple(tel.vel_enu_m_s),
                         tel.position_boot_ms, tel.connected, tel.system_id,
                         link._count.get("GLOBAL_POSITION_INT", 0)))
    finally:
        tx.close()
        link.close()
    return seen


def test_the_short_path_gives_what_the_general_path_gives() -> None:
    rng = random.Random(5)
    datagrams = [_gpi(rng) for _ in range(40)]
    datagrams.insert(10, _gpi(rng, system=2))  # another vehicle's: ignored by both
    bad = bytearray(_gpi(rng))
    bad[-1] ^= 0xA5  # a corrupted CRC: ignored by both
    datagrams.insert(20, bytes(bad))
    datagrams[30:30] = [b"", b"\xfd", b"\xfd\x1c"]  # stray bytes: no frame, nothing raised
    ignored = {10, 20, 30, 31, 32}
    fast, general = _feed(True, datagrams, ignored), _feed(False, datagrams, ignored)
    assert fast == general
    assert len({s[0] for s in fast}) > 30  # the positions did move
    assert fast[10] == fast[9] and fast[20] == fast[19]  # nothing taken from those two
    assert fast[30] == fast[31] == fast[32] == fast[29]
    assert np.isfinite(np.array([s[0] for s in fast])).all()
