"""MAVLink 2 signing on the pymavlink link and the mock's fast paths (`agents.mavfast`): signed
frames byte for byte as pymavlink signs them; a signed link takes its vehicle's signed
positions by the short path, as pymavlink's parser would, and refuses unsigned, wrongly signed
and replayed ones; its setpoints go out signed."""

from __future__ import annotations

import hashlib
import random
import socket
import time

import numpy as np
from mockfleet import free_port_block
from pymavlink.dialects.v20 import common as mav
from test_link_position import DATUM

from agents import mavfast
from agents.links.pymavlink_link import MISMATCH_AFTER, PymavlinkLink
from sitl_mock.link import Codec, signing_clock

KEY = hashlib.sha256(b"vehicle 1").digest()
WRONG = hashlib.sha256(b"someone else").digest()


class _Signing:  # what pymavlink's MAVLinkSigning holds for a sender
    def __init__(self, key: bytes, stamp: int, link_id: int = 0):
        self.secret_key, self.timestamp, self.link_id = key, stamp, link_id


def _gpi(rng: random.Random, signing=None, system: int = 1) -> bytes:
    msg = mav.MAVLink_global_position_int_message(
        rng.randrange(2**32), rng.randrange(473_900_000, 474_000_000),
        rng.randrange(85_400_000, 85_500_000), rng.randrange(480_000, 520_000),
        rng.randrange(-5_000, 30_000), rng.randrange(-900, 900), rng.randrange(-900, 900),
        rng.randrange(-300, 300), rng.randrange(36_000))
    return mavfast.encode_message(msg, rng.randrange(256), system, 1, signing)


def test_signed_frames_are_pymavlinks_bytes_and_check_as_its_parser_checks() -> None:
    rng = random.Random(2)
    now = signing_clock()  # a new stream is taken only if at most a minute behind the clock
    for k in range(50):
        tx = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        tx.signing.secret_key, tx.signing.sign_outgoing = KEY, True
        tx.signing.timestamp, tx.signing.link_id = now + k, k % 3
        tx.seq = k
        msg = mav.MAVLink_set_position_target_local_ned_message(
            k, 1, 1, 1, 0x0DC7, 0, 0, 0, rng.uniform(-5, 5), rng.uniform(-5, 5), 0.5, 0, 0, 0,
            0, 0)
        sg = _Signing(KEY, now + k, k % 3)
        ours = mavfast.encode_message(msg, k, 1, 1, sg)
        assert ours == msg.pack(tx) and sg.timestamp == tx.signing.timestamp
        assert mavfast.signed_stamp(ours, KEY) == now + k
        assert mavfast.signed_stamp(ours, WRONG) is None
        # the mock's decoder takes it only through the signature check, once (no replay)
        rx = Codec(None, srcSystem=1, srcComponent=1)
        rx.signing.secret_key, rx.signing.timestamp = KEY, now
        dec = mavfast.Decoder(mav)
        got = dec.decode(ours, rx.check_signature)
        assert got is not None and got[0].vx == np.float32(msg.vx) and got[0]._signed
        assert dec.decode(ours, rx.check_signature) is None  # a replay: pymavlink refuses it
        assert dec.decode(mavfast.encode_message(msg, k, 1, 1), rx.check_signature) is None


def _link_fed(datagrams: list[bytes], short_path: bool, key: bytes | None = KEY
              ) -> tuple[list, PymavlinkLink]:
    port = free_port_block(1)
    link = PymavlinkLink(f"udpin:127.0.0.1:{port}", DATUM, 1, signing_key=key)
    if not short_path:
        link._position_frame = lambda data, now: False
    link._streams_checked_m = link._last_hb_sent = float("inf")
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    seen = []
    try:
        for d in datagrams:
            tx.sendto(d, ("127.0.0.1", port))
            before = link.telemetry.last_rx_s
            deadline = time.monotonic() + 0.3
            while time.monotonic() < deadline and link.poll().last_rx_s == before:
                pass
            t = link.telemetry
            seen.append((tuple(t.pos_enu_m.round(9)), tuple(t.vel_enu_m_s), t.position_boot_ms))
    finally:
        tx.close()
    return seen, link


def test_a_signed_link_takes_its_vehicles_signed_positions_alone() -> None:
    rng = random.Random(9)
    vehicle = _Signing(KEY, signing_clock())
    good = [_gpi(rng, vehicle) for _ in range(20)]
    replay = good[5]
    bad = [_gpi(rng), _gpi(rng, _Signing(WRONG, signing_clock() + 50)), replay]
    feed = good[:10] + bad + good[10:]
    fast, link = _link_fed(feed, True)
    slow, link2 = _link_fed(feed, False)
    try:
        assert not np.isnan(fast[0][0]).any()
        assert fast == slow  # the short path takes what pymavlink's parser takes
        for k in range(10, 13):  # each bad one left the telemetry where the last good put it
            assert fast[k] == fast[9], k
        assert fast[13] != fast[9]
        # the setpoints go out signed, with the link's key, and pymavlink's parser takes them
        vsock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        vsock.bind(("127.0.0.1", 0))
        link.vehicle_addr = vsock.getsockname()
        link.conn.clients = {vsock.getsockname()}
        link.send_velocity_enu(np.array([1.0, 2.0, 0.5]))
        vsock.settimeout(2.0)
        data = vsock.recv(4096)
        vsock.close()
        assert mavfast.signed_stamp(data, KEY) is not None
        rx = mav.MAVLink(None)
        rx.signing.secret_key = KEY
        m = rx.parse_buffer(data)[0]
        assert m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and (m.vx, m.vy) == (2.0, 1.0)
    finally:
        link.close()
        link2.close()


def test_a_vehicle_that_signs_otherwise_than_its_link_is_named() -> None:
    """Review of issue 16: a link that signs beside a vehicle that does not (or the other way
    round) failed 30 s later as "vehicle not healthy", with nothing to say why. Ten frames of
    our vehicle signed otherwise than the link say so (fewer could be anyone's); frames signed
    as the link signs never do."""
    rng = random.Random(4)
    cases = [([_gpi(rng) for _ in range(12)], KEY, "sends unsigned"),
             ([_gpi(rng, _Signing(KEY, signing_clock())) for _ in range(12)], None,
              "the vehicle signs MAVLink"),
             ([_gpi(rng, _Signing(KEY, signing_clock() + 99)) for _ in range(12)], KEY, None),
             ([_gpi(rng) for _ in range(MISMATCH_AFTER - 1)], KEY, None)]
    for feed, key, said in cases:
        _, link = _link_fed(feed, True, key)
        try:
            got = link.signing_mismatch
            assert (got is None) if said is None else (said in got), (key, said, got)
        finally:
            link.close()
