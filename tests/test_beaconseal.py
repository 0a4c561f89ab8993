"""Signed beacons (`agents.beaconseal`): a session key endorsed by each agent's key, one
signature per payload; forged, replayed, unendorsed, unsigned and garbled payloads and
endorsements are refused and counted by cause."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import wait_for
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from agents.beaconseal import (
    ENDORSE_RATE,
    TRAILER_SIZE,
    BeaconVerifier,
    HostSigner,
    Unsealed,
)
from agents.keys import init_keys, load_agent_keys, load_agent_pubs
from agents.wire import StateBeacon, batch_key, decode_state, encode_state

FLEET = "f"


def _records(*ids: int, stamp: float = 100.0) -> bytes:
    return b"".join(encode_state(StateBeacon(a, 1, stamp, 6, np.ones(3), np.zeros(3),
                                             np.ones(3))) for a in ids)


@pytest.fixture
def fleet():
    keys = {a: Ed25519PrivateKey.generate() for a in (1, 2, 3, 4)}
    v = BeaconVerifier(FLEET, {a: k.public_key() for a, k in keys.items()})
    return keys, v


def _refused(v: BeaconVerifier, key: str, payload: bytes, ids, cause: str) -> None:
    with pytest.raises(Unsealed) as e:
        v.open(key, payload, ids)
    assert e.value.cause == cause


def test_a_sealed_batch_opens_once_its_session_is_endorsed(fleet) -> None:
    keys, v = fleet
    host = HostSigner(FLEET, {1: keys[1], 2: keys[2]})
    key = batch_key(FLEET, [1, 2], "0_0_0")
    body = _records(1, 2)
    sealed = host.seal(key, body)
    assert len(sealed) == len(body) + TRAILER_SIZE
    _refused(v, key, sealed, {1, 2}, "unknown session")  # before its endorsement is heard
    v.endorse(host.endorsement)
    v.endorse(host.endorsement)  # heard again (every second): nothing checked twice
    assert v.open(key, host.seal(key, body), {1, 2}) == body
    assert set(v.speakers()) == {1, 2}
    assert v.endorsements_refused == {}


def test_forged_replayed_moved_and_unendorsed_payloads_are_refused(fleet) -> None:
    keys, v = fleet
    host = HostSigner(FLEET, {1: keys[1], 2: keys[2]})
    v.endorse(host.endorsement)
    key = batch_key(FLEET, [1, 2], "0_0_0")
    body = _records(1, 2)
    genuine = host.seal(key, body)
    assert v.open(key, genuine, {1, 2}) == body
    _refused(v, key, genuine, {1, 2}, "replayed")  # played back as it was
    later = host.seal(key, body)
    # the same seal on another key (another cell, or agent 3's): the signature covers the key
    other = batch_key(FLEET, [1, 2], "9_9_9")
    _refused(v, other, later, {1, 2}, "bad signature")
    assert v.open(key, later, {1, 2}) == body  # the refusal did not spend its counter
    # a session that speaks for 1 and 2 cannot speak for 3
    k3 = batch_key(FLEET, [1, 3], "0_0_0")
    _refused(v, k3, host.seal(k3, _records(1, 3)), {1, 3}, "not endorsed")
    # a payload changed after sealing; one with no trailer; one cut short
    tampered = bytearray(host.seal(key, body))
    tampered[20] ^= 1
    _refused(v, key, bytes(tampered), {1, 2}, "bad signature")
    _refused(v, key, body, {1, 2}, "unsigned")
    _refused(v, key, b"FS", {1, 2}, "unsigned")
    # a rogue with a session key of its own, and a trailer that names the genuine session
    rogue = HostSigner(FLEET, {1: Ed25519PrivateKey.generate()})
    _refused(v, key, rogue.seal(key, body), {1}, "unknown session")
    forged = genuine[:-64] + bytes(64)
    forged = forged[:-TRAILER_SIZE + 11] + (2**63).to_bytes(8, "little") + forged[-64:]
    _refused(v, key, forged, {1, 2}, "bad signature")
    assert v.open(key, host.seal(key, body), {1, 2}) == body  # 2^63 was not believed
    assert v.refused == {"replayed": 1, "bad signature": 3, "not endorsed": 1,
                         "unsigned": 2, "unknown session": 1}


def test_an_endorsement_by_a_key_that_is_not_the_agents_is_refused(fleet) -> None:
    keys, v = fleet
    rogue = HostSigner(FLEET, {2: Ed25519PrivateKey.generate()})
    with pytest.raises(Unsealed, match="bad signature"):
        v.endorse(rogue.endorsement)
    # an endorsement of agent 1 by its key and of agent 2 by another: it speaks for 1 alone
    mixed = HostSigner(FLEET, {1: keys[1], 2: Ed25519PrivateKey.generate()})
    v.endorse(mixed.endorsement)
    assert set(v.speakers()) == {1}
    key = batch_key(FLEET, [1, 2], "x")
    _refused(v, key, mixed.seal(key, _records(1, 2)), {1, 2}, "not endorsed")
    # another fleet's endorsement of the same keys does not count here
    elsewhere = HostSigner("other", {3: keys[3]})
    with pytest.raises(Unsealed, match="bad signature"):
        v.endorse(elsewhere.endorsement)
    for junk in (b"", b"{", b"[1]", json.dumps({"v": 1, "session": "zz", "issued_s": 1,
                                                 "sig": {}}).encode(), b"\xff" * 70000):
        with pytest.raises(Unsealed, match="malformed"):
            v.endorse(junk)
    assert v.endorsements_refused == {"bad signature": 3, "malformed": 5}


def test_the_newest_endorsement_speaks_for_an_agent_and_an_old_one_played_back_does_not(
        fleet) -> None:
    keys, v = fleet
    first = HostSigner(FLEET, {1: keys[1]})
    v.endorse(first.endorsement)
    restarted = HostSigner(FLEET, {1: keys[1]})  # the host again, with a new session
    v.endorse(restarted.endorsement)
    key = batch_key(FLEET, [1], "x")
    _refused(v, key, first.seal(key, _records(1)), {1}, "unknown session")
    v.endorse(first.endorsement)  # the old one played back
    _refused(v, key, first.seal(key, _records(1)), {1}, "unknown session")
    assert v.open(key, restarted.seal(key, _records(1)), {1}) == _records(1)


def test_a_flood_of_forged_endorsements_is_checked_at_a_bounded_rate(fleet) -> None:
    _, v = fleet
    n = int(3 * ENDORSE_RATE)
    causes = []
    for _ in range(n):  # all at one instant: only the burst is checked
        try:
            v.endorse(HostSigner(FLEET, {1: Ed25519PrivateKey.generate()}).endorsement,
                      now_m=5.0)
        except Unsealed as e:
            causes.append(e.cause)
    assert len(causes) == n
    assert causes.count("bad signature") == 2 * ENDORSE_RATE
    assert causes.count("rate") == n - 2 * ENDORSE_RATE


def test_keys_init_makes_a_key_pair_per_agent(tmp_path) -> None:
    d = tmp_path / "k"
    made = {p.name for p in init_keys(d, [], [1, 2])}
    assert {"agent-1.key", "agent-1.pub", "agent-2.key", "agent-2.pub"} <= made
    assert (d / "agent-1.key").stat().st_mode & 0o777 == 0o600
    assert (d / "agent-1.pub").stat().st_mode & 0o777 == 0o644
    priv, pub = load_agent_keys(d, [1]), load_agent_pubs(d, [1, 2])
    host = HostSigner(FLEET, priv)
    v = BeaconVerifier(FLEET, pub)
    v.endorse(host.endorsement)
    key = batch_key(FLEET, [1], "x")
    assert v.open(key, host.seal(key, _records(1)), {1}) == _records(1)
    assert init_keys(d, [], [1, 2]) == []  # none replaced


def test_hosts_take_only_sealed_beacons_on_real_zenoh() -> None:
    """Two agent hosts and the ground, security on, and a rogue session on the same router:
    an unsigned beacon for an existing id, a genuine sealed payload played back, a beacon
    sealed by a session endorsed by a key that is not the agent's, garbage — each refused and
    counted by cause, at the hosts and at the ground; the genuine beacons keep coming."""
    import time
    import uuid

    from agents.bus.zenoh_bus import ZenohHost
    from agents.config import BusConfig
    from gcs.ground import Ground, free_tcp_port, session

    fleet = f"seal-{uuid.uuid4().hex[:6]}"
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = session(mode="router", listen=[ep])
    keys = {a: Ed25519PrivateKey.generate() for a in (1, 2, 3)}
    pubs = {a: k.public_key() for a, k in keys.items()}

    def host(ids):
        return ZenohHost(fleet, ids, BusConfig(mode="peer", connect=[ep]), fleet_ids=[1, 2, 3],
                         signer=HostSigner(fleet, {a: keys[a] for a in ids}),
                         verifier=BeaconVerifier(fleet, pubs))

    def beacon(aid, seq, pos):
        p = np.asarray(pos, float)
        return StateBeacon(aid, seq, time.time(), 6, p, np.zeros(3), p)

    wait = wait_for

    a, b = host([1, 2]), host([3])
    gz = session(mode="client", connect=[ep])
    g = Ground(fleet, gz, keep_track=False, verifier=BeaconVerifier(fleet, pubs))
    rogue = session(mode="client", connect=[ep])
    captured = []
    tap = rogue.declare_subscriber(batch_key(fleet, "*", "*"),
                                   lambda s: captured.append((str(s.key_expr),
                                                              s.payload.to_bytes())))
    try:
        time.sleep(0.5)
        seq = 0

        def fly():  # one period of host a: agents 1 and 2 where they are
            nonlocal seq
            seq += 1
            a.publish_state(beacon(1, seq, [1.0, 0.0, 2.0]))
            a.publish_state(beacon(2, seq, [2.0, 0.0, 2.0]))
            a.flush()

        assert wait(lambda: (fly(), 1 in b.latest() and 2 in b.latest())[1])
        assert wait(lambda: (fly(), set(g.beacons) >= {1, 2})[1])
        fly()
        assert wait(lambda: b.latest()[1][0].seq == seq)
        good = seq
        time.sleep(0.2)
        tap.undeclare()
        # a payload b has taken (it holds its seq), to be played back
        key, genuine = next((k, p) for k, p in reversed(captured)
                            if k.endswith("/all") and decode_state(p[:88]).seq == good)
        # the rogue: agent 1 pulled to a column at 30 m, every way it can try
        lie = encode_state(beacon(1, 2**31, [0.0, 0.0, 30.0]))
        liar = HostSigner(fleet, {1: Ed25519PrivateKey.generate()})  # not agent 1's key
        rogue.put(liar.key, liar.endorsement)
        for k in (batch_key(fleet, [1], "all"), f"fleet/{fleet}/agent/1/to-neighbours",
                  f"fleet/{fleet}/agent/1/state"):
            rogue.put(k, lie)  # unsigned
            rogue.put(k, liar.seal(k, lie))  # sealed by a session nobody endorsed
        rogue.put(key, genuine)  # played back
        rogue.put(key, b"\xff" * 200)  # garbage
        want = {"unsigned", "unknown session", "replayed"}
        assert wait(lambda: want <= set(b.stats.beacons_refused_by)), b.stats.beacons_refused_by
        assert wait(lambda: b.stats.endorsements_refused_by.get("bad signature") == 1)
        assert wait(lambda: g.verifier.refused.get("unsigned", 0) >= 3), g.verifier.refused
        refused = b.stats.beacons_refused_by
        # the batch, the single and the garbage (b hears all: the batches for observers and
        # the single beacons; each came once)
        assert refused["unsigned"] >= 3 and refused["unknown session"] >= 2, refused
        assert b.latest()[1][0].seq == good  # nothing of the rogue's was believed
        assert g.beacons[1].seq <= good and g.beacons[1].pos_enu_m[2] < 3.0
        fly()  # and the real agent is heard as before
        assert wait(lambda: b.latest()[1][0].seq == seq)
        # anchor tables (law: tracking) are sealed too: agent 2's reaches b, a rogue's not
        table = {"agent": 2, "t0": 12.5, "known": {"2": [2.0, 0.0, 2.0]}}
        a.ports[2].publish_anchor(table)
        a.flush()  # as the host's loop does every period (JSON goes with it, once it flushes)
        assert wait(lambda: b.anchors().get(2) == table)
        unsigned = b.stats.beacons_refused_by.get("unsigned", 0)
        rogue.put(f"fleet/{fleet}/agent/1/anchor",
                  json.dumps({"agent": 1, "t0": 12.5, "known": {"1": [0.0, 0.0, 30.0]}}))
        assert wait(lambda: b.stats.beacons_refused_by.get("unsigned", 0) > unsigned)
        assert 1 not in b.anchors()
    finally:
        for closable in (g, b, a):
            closable.close()
        for s in (gz, rogue, router):
            s.close()


def test_forgeries_that_copy_a_genuine_session_cost_a_bounded_number_of_checks(fleet) -> None:
    keys, v = fleet
    host = HostSigner(FLEET, {1: keys[1]})
    v.endorse(host.endorsement)
    key = batch_key(FLEET, [1], "x")
    genuine = host.seal(key, _records(1))
    rate = int(v.session_rate)  # 20 payloads a period at 50 Hz
    assert rate == 1000
    n = rate + 50
    causes = []
    for c in range(n):  # its session id, counters ahead, signatures of zeros: at one instant
        forged = genuine[:-72] + (10 + c).to_bytes(8, "little") + bytes(64)
        try:
            v.open(key, forged, {1}, now_m=7.0)
        except Unsealed as e:
            causes.append(e.cause)
    assert causes.count("bad signature") == rate and causes.count("rate") == 50
    assert len(causes) == n


def test_payloads_out_of_order_are_taken_once_each_within_the_window(fleet) -> None:
    """A host's payloads on its several keys reach a receiver's several subscribers on
    threads of their own, in any order: each is taken once, a copy never."""
    from agents.beaconseal import WINDOW

    keys, v = fleet
    host = HostSigner(FLEET, {1: keys[1]})
    v.endorse(host.endorsement)
    key = batch_key(FLEET, [1], "x")
    sealed = [host.seal(key, _records(1)) for _ in range(WINDOW + 10)]
    order = [3, 1, 2, 0, 7, 5, 6, 4]
    for k in order:
        assert v.open(key, sealed[k], {1}) == _records(1)
    for k in order:
        _refused(v, key, sealed[k], {1}, "replayed")
    assert v.open(key, sealed[WINDOW + 9], {1}) == _records(1)  # the newest
    _refused(v, key, sealed[8], {1}, "replayed")  # older than the window: never taken late
    assert v.open(key, sealed[WINDOW + 9 - (WINDOW - 1)], {1}) == _records(1)  # just inside


def test_a_payload_or_an_endorsement_of_another_run_does_not_hold(fleet) -> None:
    """Two launches of one fleet with the same keys, told apart by their bus namespace: what
    a rogue relays from one into the other is refused, and locks no agent out."""
    keys, _ = fleet
    pubs = {a: k.public_key() for a, k in keys.items()}
    a_host = HostSigner(FLEET, {1: keys[1]}, "run-a")
    b_host = HostSigner(FLEET, {1: keys[1]}, "run-b")  # newer
    v = BeaconVerifier(FLEET, pubs, "run-a")
    v.endorse(a_host.endorsement)
    with pytest.raises(Unsealed, match="bad signature"):
        v.endorse(b_host.endorsement)
    key = batch_key(FLEET, [1], "x")
    _refused(v, key, b_host.seal(key, _records(1)), {1}, "unknown session")
    assert v.open(key, a_host.seal(key, _records(1)), {1}) == _records(1)
    # b's session endorsed in b's run, its payload relayed into a's: the seal covers the run
    vb = BeaconVerifier(FLEET, pubs, "run-b")
    vb.endorse(b_host.endorsement)
    assert vb.open(key, b_host.seal(key, _records(1)), {1}) == _records(1)
    sealed_in_a = bytearray(a_host.seal(key, _records(1)))
    va = BeaconVerifier(FLEET, pubs, "run-b")
    va._sessions, va._speaker = v._sessions, v._speaker  # as if b had heard a's session
    _refused(va, key, bytes(sealed_in_a), {1}, "bad signature")


def test_endorsements_with_absurd_numbers_or_too_many_agents_for_the_budget(fleet) -> None:
    from agents.beaconseal import ENDORSE_RATE

    keys, v = fleet
    host = HostSigner(FLEET, {1: keys[1]})
    msg = json.loads(host.endorsement)
    msg["issued_s"] = int("1" + "0" * 400)
    with pytest.raises(Unsealed, match="malformed"):
        v.endorse(json.dumps(msg).encode())
    # a host of more agents than the budget's burst is endorsed whole, or not at all
    many = {a: Ed25519PrivateKey.generate() for a in range(1, int(2 * ENDORSE_RATE) + 51)}
    big = BeaconVerifier(FLEET, {a: k.public_key() for a, k in many.items()})
    big.endorse(HostSigner(FLEET, many).endorsement, now_m=1.0)
    assert len(big.speakers()) == len(many)
