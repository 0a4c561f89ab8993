"""Signed beacons: who may speak for an agent on the neighbour bus (issue 16).

Every agent has an Ed25519 key (``agent-<id>.key``; its neighbours, the ground and the
dashboard hold ``agent-<id>.pub``: `agents.keys`). Signing each beacon with it would cost a
signature per agent per period at the sender and a verification per beacon at every receiver
(about 50 µs and 100 µs here: the ground of a 100-drone fleet would spend half a core on them).
So an agent host signs what it puts on the bus with a *session key* it makes at start and
keeps in memory only, and each of its agents' keys endorses that session key once:

    fleet/<fleet>/host/<ids>/key    {"v": 1, "session": hex(32 bytes), "issued_s": wall s,
                                     "sig": {"<id>": hex(Ed25519 of endorsement(id))}}

republished every `ENDORSE_S` (a receiver that starts later, or lost one, learns it within
that). A receiver checks an endorsement's signatures once, at most `ENDORSE_RATE` a second
(a flood of forged ones costs it that much CPU and no more), and then one signature per
payload — a batch of a host's beacons, or one agent's — sealed with a trailer:

    payload | 'FS' | version u8 | session id (first 8 bytes of SHA-256 of the session key)
            | counter u64 | Ed25519 signature (64) of the run, the key expression, the payload
              and the trailer before the signature

Both signatures cover the *run*: the fleet's name and its bus namespace (`gcs launch` gives
each launch its own), so a payload or an endorsement of another launch of the same fleet, with
the same keys, relayed into this one does not hold here.

A payload is taken only if its session is endorsed by every agent its key expression names,
its signature holds and its counter has not been taken from that session before, within a
window of the newest `WINDOW` counters (as IPsec and DTLS do: a host's payloads on its several
keys reach a receiver's several subscribers on threads of their own, in any order). Refusals
are `Unsealed` with a cause:
``unsigned``, ``unknown session`` (no endorsement heard yet: for up to `ENDORSE_S` after a
host starts), ``not endorsed`` (the key names an agent the session does not speak for),
``bad signature``, ``replayed`` (taken before, or older than the window), and ``rate``: more
payloads a second claim one session than its host could put (a control period's worth: one
per cell, one per shared agent and one anchor table per agent of its k agents, its roster and
its observers' batch, at least `PAYLOADS_PER_PERIOD`), or all sessions together more than the
whole fleet's hosts could (at least `TOTAL_PERIODS` sessions' worth): forgeries that copy a
genuine session id cost a receiver a bounded share of a core (the genuine ones among them are
lost with them, and their agents look silent to the receiver, which pauses its formation, as
for any silence).
For each agent the newest endorsement (by `issued_s`) stands: a host that restarts takes its
agents with it, and an old endorsement played back changes nothing.

Anchor tables (`law: tracking`: agents act on them) are sealed the same way. What this does
not cover: statuses and acknowledgements are not sealed yet (docs/security.md).
"""

from __future__ import annotations

import hashlib
import json
import struct
import threading
import time
from collections.abc import Iterable, Mapping

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from agents.intake import TokenBucket

MAGIC = b"FS"
VERSION = 2  # 2: the run (fleet and namespace) signed
_HEAD = struct.Struct("<2sB8sQ")
SIG_SIZE = 64
TRAILER_SIZE = _HEAD.size + SIG_SIZE  # 83
ENDORSE_S = 1.0  # a host republishes its endorsement this often
ENDORSE_RATE = 200.0  # endorsement signatures checked a second at most (burst: 2 s of them)
# payload signatures checked a second per session at most, in control periods' worth (at
# least; more for a host of many agents: `BeaconVerifier.endorse`); all sessions together at
# least TOTAL_PERIODS times that
PAYLOADS_PER_PERIOD = 20
TOTAL_PERIODS = 3
WINDOW = 1024  # counters of a session remembered as taken, back from the newest
MAX_ENDORSEMENT_BYTES = 65536
MAX_FUTURE_S = 60.0  # an endorsement issued further ahead of the receiver's clock is refused


class Unsealed(Exception):
    """A payload (or an endorsement) that is not taken; `cause` says why (counted by it)."""

    def __init__(self, cause: str):
        super().__init__(cause)
        self.cause = cause


def session_id(public: bytes) -> bytes:
    return hashlib.sha256(public).digest()[:8]


def run_of(fleet: str, namespace: str | None) -> bytes:
    """What binds signatures to one run of one fleet: its name and its bus namespace."""
    return fleet.encode() + b"\0" + (namespace or "").encode() + b"\0"


def endorsement_bytes(run: bytes, agent_id: int, session: bytes, issued_s: float) -> bytes:
    """What an agent's key signs to let `session` speak for it in `run`."""
    return b"fleetgcs-endorse\0" + run + struct.pack("<I32sd", agent_id, session, issued_s)


def endorse_key(fleet: str, agent_ids: Iterable[int] | str) -> str:
    chunk = agent_ids if isinstance(agent_ids, str) else "-".join(str(a) for a in agent_ids)
    return f"fleet/{fleet}/host/{chunk}/key"


class HostSigner:
    """An agent host's side: the session key, its endorsement, and `seal`."""

    def __init__(self, fleet: str, agent_keys: Mapping[int, Ed25519PrivateKey],
                 namespace: str | None = None):
        self.run = run_of(fleet, namespace)
        self.ids = sorted(agent_keys)
        self._key = Ed25519PrivateKey.generate()
        public = self._key.public_key().public_bytes_raw()
        self._sid = session_id(public)
        issued = time.time()
        self.key = endorse_key(fleet, self.ids)
        self.endorsement = json.dumps({
            "v": VERSION, "session": public.hex(), "issued_s": issued,
            "sig": {str(a): agent_keys[a].sign(endorsement_bytes(self.run, a, public,
                                                                 issued)).hex()
                    for a in self.ids}}).encode()
        self._counter = 0
        self._lock = threading.Lock()

    def seal(self, key: str, payload: bytes) -> bytes:
        with self._lock:
            self._counter += 1
            head = _HEAD.pack(MAGIC, VERSION, self._sid, self._counter)
        return payload + head + self._key.sign(self.run + key.encode() + b"\0" + payload + head)


class _Session:
    __slots__ = ("budget", "high", "ids", "issued_s", "key", "seen")

    def __init__(self, key: Ed25519PublicKey, issued_s: float):
        self.key, self.ids, self.issued_s = key, set(), issued_s
        self.high, self.seen = 0, 0  # the newest counter taken; bit k: high - k taken
        self.budget = TokenBucket(0.0, 0.0)  # sized by the agents it speaks for: `endorse`

    def fresh(self, counter: int) -> bool:
        """Not taken before, and within the window."""
        if counter > self.high:
            return True
        back = self.high - counter
        return back < WINDOW and not (self.seen >> back) & 1

    def take(self, counter: int) -> None:
        if counter > self.high:
            shift = counter - self.high
            self.seen = ((self.seen << shift) | 1) & ((1 << WINDOW) - 1) if shift < WINDOW \
                else 1
            self.high = counter
        else:
            self.seen |= 1 << (self.high - counter)


class BeaconVerifier:
    """A receiver's side: the agents' public keys, the sessions they endorse, `open`.
    Thread-safe (Zenoh calls back on several threads). `rate_hz`: the fleet's control rate,
    which sizes what a session may claim a second (`PAYLOADS_PER_PERIOD`)."""

    def __init__(self, fleet: str, agent_keys: Mapping[int, Ed25519PublicKey],
                 namespace: str | None = None, rate_hz: float = 50.0):
        self.run = run_of(fleet, namespace)
        self.agent_keys = dict(agent_keys)
        self._sessions: dict[bytes, _Session] = {}
        self._speaker: dict[int, bytes] = {}  # agent id -> the session that speaks for it
        self.rate_hz = rate_hz
        self.session_rate = PAYLOADS_PER_PERIOD * rate_hz
        total = max(TOTAL_PERIODS * PAYLOADS_PER_PERIOD, 3 * len(self.agent_keys) + 3) * rate_hz
        self._total = TokenBucket(total, total)
        self._budget = TokenBucket(ENDORSE_RATE, max(2 * ENDORSE_RATE, len(self.agent_keys)))
        self._lock = threading.Lock()
        self.refused: dict[str, int] = {}
        self.endorsements_refused: dict[str, int] = {}

    def _count(self, table: dict[str, int], cause: str) -> Unsealed:
        table[cause] = table.get(cause, 0) + 1
        return Unsealed(cause)

    def endorse(self, payload: bytes, now_m: float | None = None) -> None:
        """Take a host's endorsement (raises `Unsealed`, counted in `endorsements_refused`)."""
        try:
            if len(payload) > MAX_ENDORSEMENT_BYTES:
                raise ValueError("too long")
            msg = json.loads(payload)
            public = bytes.fromhex(msg["session"])
            issued = float(msg["issued_s"])
            sigs = {int(a): bytes.fromhex(s) for a, s in dict(msg["sig"]).items()}
            if len(public) != 32 or issued != issued or msg.get("v") != VERSION:
                raise ValueError("bad fields")
            key = Ed25519PublicKey.from_public_bytes(public)
        except (ValueError, KeyError, TypeError, AttributeError, OverflowError, RecursionError):
            with self._lock:
                raise self._count(self.endorsements_refused, "malformed") from None
        if issued > time.time() + MAX_FUTURE_S:
            with self._lock:
                raise self._count(self.endorsements_refused, "from the future")
        sid = session_id(public)
        now_m = time.monotonic() if now_m is None else now_m
        with self._lock:
            s = self._sessions.get(sid)
            todo = [a for a in sorted(sigs) if a in self.agent_keys and
                    (s is None or a not in s.ids) and self._newer(a, issued)]
            if not todo:
                return  # heard before (every 1 s from each host), or nothing we could use
            # the CPU a flood of forged endorsements may take, bounded: all its checks or none
            if not self._budget.take(now_m, len(todo)):
                raise self._count(self.endorsements_refused, "rate")
        good = []
        for a in todo:
            try:
                self.agent_keys[a].verify(sigs[a], endorsement_bytes(self.run, a, public,
                                                                     issued))
                good.append(a)
            except InvalidSignature:
                pass
        with self._lock:
            if len(good) < len(todo):
                self._count(self.endorsements_refused, "bad signature")
            if not good:
                raise Unsealed("bad signature")
            s = self._sessions.get(sid) or _Session(key, issued)
            for a in good:
                if not self._newer(a, issued):
                    continue
                old = self._speaker.get(a)
                if old is not None and old != sid and old in self._sessions:
                    o = self._sessions[old]
                    o.ids.discard(a)
                    if not o.ids:
                        del self._sessions[old]
                self._speaker[a] = sid
                s.ids.add(a)
            if s.ids:
                self._sessions[sid] = s
                # a host of k agents puts at most a payload per cell (k), one per agent shared
                # by id (k), an anchor table per agent (k, `law: tracking`), its roster and
                # its observers' batch a period
                rate = max(self.session_rate, (3 * len(s.ids) + 3) * self.rate_hz)
                if s.budget.rate != rate:
                    s.budget = TokenBucket(rate, rate)

    def heard(self, payload: bytes) -> None:
        """`endorse`, for a subscriber's callback: a refusal is counted, not raised."""
        try:
            self.endorse(payload)
        except Unsealed:
            pass

    def _newer(self, agent_id: int, issued: float) -> bool:
        """Whether an endorsement issued at `issued` would replace the one that stands."""
        cur = self._sessions.get(self._speaker.get(agent_id, b""))
        return cur is None or issued > cur.issued_s

    def open(self, key: str, payload: bytes, ids: Iterable[int],
             now_m: float | None = None) -> bytes:
        """The payload without its trailer, if the session that sealed it speaks for every
        agent of `ids` (those its key names), its signature holds and its counter is new;
        else raises `Unsealed` (counted in `refused`)."""
        if len(payload) < TRAILER_SIZE:
            with self._lock:
                raise self._count(self.refused, "unsigned")
        cut = len(payload) - TRAILER_SIZE
        magic, version, sid, counter = _HEAD.unpack_from(payload, cut)
        if magic != MAGIC or version != VERSION:
            with self._lock:
                raise self._count(self.refused, "unsigned")
        now_m = time.monotonic() if now_m is None else now_m
        with self._lock:
            s = self._sessions.get(sid)
            if s is None:
                raise self._count(self.refused, "unknown session")
            if not s.ids.issuperset(ids):
                raise self._count(self.refused, "not endorsed")
            if not s.fresh(counter):  # before the signature: a replay costs no check
                raise self._count(self.refused, "replayed")
            if not (s.budget.take(now_m) and self._total.take(now_m)):
                raise self._count(self.refused, "rate")
            key_obj = s.key
        body = payload[:cut + _HEAD.size]
        try:
            key_obj.verify(payload[cut + _HEAD.size:], self.run + key.encode() + b"\0" + body)
        except InvalidSignature:
            with self._lock:
                raise self._count(self.refused, "bad signature") from None
        with self._lock:
            if not s.fresh(counter):  # taken meanwhile on another thread
                raise self._count(self.refused, "replayed")
            s.take(counter)
        return payload[:cut]

    def speakers(self) -> dict[int, str]:
        """Agent id -> the session id (hex) that speaks for it: for status and tests."""
        with self._lock:
            return {a: sid.hex() for a, sid in self._speaker.items() if sid in self._sessions}


def unsealed(verifier: BeaconVerifier | None, key: str, payload: bytes,
             ids: Iterable[int]) -> bytes | None:
    """The payload as its host put it: as it came with security off (`verifier` None), else
    opened, or None when refused (counted by cause in `verifier.refused`)."""
    if verifier is None:
        return payload
    try:
        return verifier.open(key, payload, ids)
    except Unsealed:
        return None
