"""The ground station's side of the neighbour bus: fleet commands out, acknowledgements,
statuses and state beacons (the vehicles' telemetry, relayed by their agents) in."""

from __future__ import annotations

import collections
import getpass
import json
import logging
import socket
import threading
import time
import uuid
from collections.abc import Iterable
from typing import Any

import numpy as np
import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from agents.beaconseal import BeaconVerifier, endorse_key, unsealed
from agents.bus.cells import ALL
from agents.bus.session import configure, undeclare_all
from agents.signed import Unsealed, check_fresh, seal, unseal
from agents.wire import (
    STATE_DTYPE,
    StateBeacon,
    ack_key,
    batch_key,
    batch_key_ids,
    beacon_of_record,
    cmd_key,
    decode_states,
    key_agent_id,
    record_id,
    split_batch,
    state_key,
    status_key,
)
from gcs.journal import CommandJournal

log = logging.getLogger(__name__)
DEFAULT_PORT = 7447
# the beacons kept for the run's metrics: the newest this many records (about 65 MB; 24 min of
# a 7-drone fleet at 50 Hz), so that a fleet flies for hours with flat memory
TRACK_MAX_RECORDS = 500_000
MAX_ACKS = 1000  # acknowledgements kept (the newest)
FUTURE_STAMP_S = 5.0  # a beacon stamped further ahead of this clock is not believed
# a command not yet acknowledged by every agent it names is sent again, with the same id (the
# agents act on an id once and answer each copy): every RESEND_S, for at most RESEND_FOR_S
RESEND_S = 0.5
RESEND_FOR_S = 10.0
STOP_COMMANDS = ("hold", "land", "abort")  # sending or seeing one cancels every resend


def free_tcp_port(preferred: int | None = None) -> int:
    for port in ([preferred] if preferred else []) + [0]:
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return s.getsockname()[1]
    raise RuntimeError("no free TCP port")


def session(*, mode: str = "peer", listen: Iterable[str] = (),
            connect: Iterable[str] = (), namespace: str | None = None,
            tls: dict | None = None, acl: dict | None = None) -> zenoh.Session:
    """A Zenoh session; with `namespace`, every key it uses is under that prefix (a fleet's
    `bus.namespace`); with `tls` and `acl`, mTLS and access control (`agents.bus.tls`)."""
    return zenoh.open(configure(zenoh.Config(), mode=mode, listen=listen, connect=connect,
                                namespace=namespace, tls=tls, acl=acl))


def ground_endpoints(cfg, connect: str | None = None) -> list[str]:
    """Where a ground tool (`gcs status | hold | land | abort`, `gcs dashboard`) connects:
    `connect` (a launch's run directory gives it), else the fleet file's endpoints, else a
    launch's default router on this machine (TLS unless the file says otherwise)."""
    if connect:
        return [connect]
    proto = "tls" if cfg.bus.launch_tls() else "tcp"
    return list(cfg.bus.connect or cfg.bus.listen or [f"{proto}/127.0.0.1:{DEFAULT_PORT}"])


def ground_tls(cfg, endpoints: Iterable[str] = ()) -> dict | None:
    """The ground's TLS block where the fleet's bus is TLS (`bus.tls`, or an endpoint it is
    given is tls/..., as a launch's run directory names it), else None; raises
    KeyFileError."""
    if not (cfg.bus.tls or any(e.startswith("tls/") for e in endpoints)):
        return None
    from agents.bus.tls import GROUND, tls_block

    return tls_block(cfg.keys_dir(), GROUND)


def keyed_json(s) -> dict | None:
    """An agent's JSON status or acknowledgement, if it speaks for the agent its key names
    (``.../agent/<id>/status``): with `bus.tls` a host may put only its own agents' keys, so
    the id in the body is believed only where it is the key's."""
    try:
        d = json.loads(s.payload.to_bytes())
    except (ValueError, UnicodeDecodeError, RecursionError):
        return None
    key_id = key_agent_id(str(s.key_expr))
    if key_id is None or not isinstance(d, dict) or d.get("agent") != key_id or \
            isinstance(d.get("agent"), bool):
        return None
    return d


class Ground:
    """Commands and the fleet's picture: each agent's newest beacon (`beacons`), its status,
    the acknowledgements, and the beacons of the run as records (`track_records`, the newest
    TRACK_MAX_RECORDS). Beacons are decoded in bulk, with every check of the wire format; one
    stamped more than FUTURE_STAMP_S ahead of this machine's clock is dropped.

    A command is delivered at least once and acted on once: until every agent it is for
    (`agents=`, else `ids`) has acknowledged it, a thread sends it again to those still
    silent, with the same id (a datagram dropped by a congested transport, an agent whose
    subscriber was not there yet). A stop (hold, land, abort), ours or an operator's, ends
    every resend: no takeoff reaches an agent after the fleet was told to stop."""

    def __init__(self, fleet: str, zsession: zenoh.Session, keep_track: bool = True,
                 ids: Iterable[int] | None = None, signer: Ed25519PrivateKey | None = None,
                 journal: CommandJournal | None = None, origin: str = "gcs",
                 verifier: BeaconVerifier | None = None):
        self.fleet, self.session = fleet, zsession
        # beacons are believed only if sealed by a session their agents endorse
        # (agents/beaconseal.py); None: security off
        self.verifier = verifier
        # commands go out signed with `signer` (the operator's key: agents/signed.py), and
        # others' are believed only if it signed them; None: security off
        self.signer = signer
        self.operator_key = signer.public_key() if signer is not None else None
        self.origin = f"{getpass.getuser()}@{socket.gethostname()} ({origin})"[:64]
        self.journal = journal
        self.refused = 0  # others' commands not signed by the operator, or stale
        self.ids = sorted(int(i) for i in ids) if ids is not None else None
        self.lock = threading.Lock()
        self.status: dict[int, dict[str, Any]] = {}
        self.acks: collections.deque[dict[str, Any]] = collections.deque(maxlen=MAX_ACKS)
        self.ack_count = 0  # acknowledgements ever received (the view's events follow it)
        self._latest: dict[int, np.void] = {}  # each agent's newest record
        self._converted: dict[int, tuple[np.void, StateBeacon]] = {}
        self.beacon_rx: dict[int, float] = {}
        self._track: collections.deque[np.ndarray] = collections.deque()
        self._track_n = 0
        self.dropped = 0  # beacons that failed a check
        self.keep_track = keep_track
        self._subs = [
            zsession.declare_subscriber(status_key(fleet, "*"), self._on_status),
            zsession.declare_subscriber(ack_key(fleet, "*"), self._on_ack),
            zsession.declare_subscriber(state_key(fleet, "*"), self._on_state),
            zsession.declare_subscriber(batch_key(fleet, "*", ALL), self._on_batch),
            zsession.declare_subscriber(cmd_key(fleet), self._on_cmd),
            *([zsession.declare_subscriber(endorse_key(fleet, "*"),
                                     lambda s: self.verifier.heard(s.payload.to_bytes()))]
              if verifier is not None else []),
        ]
        self._cmd = zsession.declare_publisher(cmd_key(fleet))
        self._sent: set[str] = set()  # ids of our own commands
        # (command id, agent) of every answer kept: one answer per agent and command
        self._answers: collections.OrderedDict[tuple, None] = collections.OrderedDict()
        # our command id -> [its message, the agents that have not answered, sent at, next
        # resend at]
        self._pending: dict[str, list] = {}
        self._seen_ops: collections.OrderedDict[str, None] = collections.OrderedDict()
        self.operator: list[dict[str, Any]] = []  # commands from anyone else (`gcs hold` ...)
        self._stop = threading.Event()
        self._resender: threading.Thread | None = None

    def _on_status(self, s) -> None:
        d = keyed_json(s)
        if d is None:
            return
        with self.lock:
            self.status[d["agent"]] = d

    def _on_ack(self, s) -> None:
        d = keyed_json(s)
        if d is None:
            return
        key = (d.get("id"), d.get("agent"))
        with self.lock:
            if key in self._answers:
                return  # an agent's answer to a resent copy: its first answer stands
            if self.journal is not None:
                self.journal.answer(d)
            if key[0] is not None:  # null: a refusal of a payload that failed authentication
                self._answers[key] = None
                if len(self._answers) > MAX_ACKS:
                    self._answers.popitem(last=False)
            self.acks.append(d)
            self.ack_count += 1
            pending = self._pending.get(d.get("id"))  # type: ignore[arg-type]
            if pending is not None:
                pending[1].discard(d.get("agent"))

    def _on_cmd(self, s) -> None:
        """A command on the bus: ours, or someone else's (`gcs hold` from a terminal) — which
        counts only if the operator signed it, fresh, as the agents check it."""
        try:
            d = unseal(json.loads(s.payload.to_bytes()), self.operator_key)
            if not isinstance(d, dict) or not isinstance(d.get("cmd"), str):
                raise Unsealed("malformed", "not a command")
            if self.operator_key is not None:
                sent = d.get("sent_s")
                check_fresh(float(sent) if isinstance(sent, int | float) else None, time.time())
        except (ValueError, RecursionError, Unsealed) as exc:
            with self.lock:
                self.refused += 1
                if self.journal is not None:
                    self.journal.refused(getattr(exc, "cause", "malformed"), str(exc))
            return
        cid = d.get("id")
        with self.lock:
            if cid in self._sent:
                return
            if d.get("cmd") in STOP_COMMANDS:  # an operator's stop: nothing of ours sent again
                self._stop_resends(d.get("agents"))
            if isinstance(cid, str):  # a resent copy of one already seen is the same command
                if cid in self._seen_ops:
                    return
                self._seen_ops[cid] = None
                if len(self._seen_ops) > MAX_ACKS:
                    self._seen_ops.popitem(last=False)
            if len(self.operator) < MAX_ACKS:
                self.operator.append(d)
            if self.journal is not None:
                self.journal.command(d, ours=False)

    def _on_state(self, s) -> None:
        key = str(s.key_expr)
        key_id = key_agent_id(key)
        if key_id is None:
            self._drop()
            return
        payload = unsealed(self.verifier, key, s.payload.to_bytes(), (key_id,))
        if payload is not None:
            self._keep([payload], [key_id])

    def _on_batch(self, s) -> None:
        key = str(s.key_expr)
        ids = batch_key_ids(key)
        if not ids:
            self._drop()
            return
        payload = unsealed(self.verifier, key, s.payload.to_bytes(), ids)
        if payload is None:
            return
        records = split_batch(payload)
        if not records:
            self._drop()
            return
        # each record is held to the ids its key names (-1: none, rejected by decode_states)
        self._keep(records, [a if a in ids else -1 for a in map(record_id, records)])

    def _drop(self) -> None:
        with self.lock:
            self.dropped += 1

    def _keep(self, payloads: list[bytes], key_ids: list[int]) -> None:
        rec, bad = decode_states(payloads, key_ids)
        ahead = rec["stamp_s"] > time.time() + FUTURE_STAMP_S
        if ahead.any():
            bad += int(ahead.sum())
            rec = rec[~ahead]
        now = time.monotonic()
        with self.lock:
            self.dropped += bad
            latest = self._latest
            new = np.zeros(rec.size, bool)
            for k, r in enumerate(rec):  # records, not beacons: `beacons` converts when read
                aid = int(r["agent_id"])
                old = latest.get(aid)
                # (a beacon comes twice where its agent is shared by id, or has just left a
                # cell: agents/bus/cells.py; the track keeps it once)
                if old is None or r["stamp_s"] > old["stamp_s"]:
                    latest[aid] = r
                    self.beacon_rx[aid] = now
                    new[k] = True
            rec = rec[new] if not new.all() else rec
            if self.keep_track and rec.size:
                self._track.append(rec)
                self._track_n += rec.size
                while self._track_n - self._track[0].size >= TRACK_MAX_RECORDS:
                    self._track_n -= self._track.popleft().size

    @property
    def beacons(self) -> dict[int, StateBeacon]:
        """Each agent's newest beacon (converted from its record when it changed)."""
        with self.lock:
            out = {}
            for aid, r in self._latest.items():
                got = self._converted.get(aid)
                if got is None or got[0] is not r:
                    got = self._converted[aid] = (r, beacon_of_record(r))
                out[aid] = got[1]
            return out

    def latest_positions(self, ids: Iterable[int]) -> np.ndarray | None:
        """(N,3) the newest reported positions of `ids`, or None while one has none."""
        with self.lock:
            rows = [self._latest.get(i) for i in ids]
        if any(r is None for r in rows):
            return None
        return np.array([r["pos_enu_m"] for r in rows], float)

    def take_operator_commands(self) -> list[dict[str, Any]]:
        """The commands others sent since the last call (`gcs hold` ... from a terminal)."""
        with self.lock:
            out, self.operator = self.operator, []
        return out

    def track_records(self) -> np.ndarray:
        """The kept beacons, records of `agents.wire.STATE_DTYPE` in arrival order."""
        with self.lock:
            parts = list(self._track)
        return np.concatenate(parts) if parts else np.zeros(0, STATE_DTYPE)

    def _stop_resends(self, targets) -> None:
        """A stop (hold, land, abort): no command sent again — an agent that missed a takeoff
        must not take off while the fleet lands, even where the land names only those that
        fly — but for a mission amendment after a stop of some agents only (the launcher
        landing a lost agent's vehicle): it goes on to the others, who fly the mission on.
        Called with the lock held."""
        stopped = {t for t in targets if isinstance(t, int)} if isinstance(targets, list) \
            else None
        for cid in list(self._pending):
            if stopped is not None and self._pending[cid][0].get("cmd") == "mission":
                self._pending[cid][1] -= stopped
                if self._pending[cid][1]:
                    continue
            del self._pending[cid]

    def send(self, cmd: str, **kw: Any) -> str:
        """Send `cmd` to the fleet (or to `agents=[...]`); returns its id. Sent again to the
        agents that have not answered (see the class)."""
        cid = uuid.uuid4().hex[:8]
        # sent_s: when it first went out, the same on every copy (an agent refuses a motion
        # command older than a stop it has acted on)
        msg = {"cmd": cmd, "id": cid, "sent_s": time.time(), "origin": self.origin, **kw}
        targets = kw["agents"] if "agents" in kw else self.ids
        now = time.monotonic()
        with self.lock:
            if cmd in STOP_COMMANDS:  # no takeoff or goto_start sent again after a stop
                self._stop_resends(kw.get("agents"))
            self._sent.add(cid)
            if targets:
                self._pending[cid] = [msg, {int(t) for t in targets}, now, now + RESEND_S]
                if self._resender is None:
                    self._resender = threading.Thread(target=self._resend_loop,
                                                      name="ground-resend", daemon=True)
                    self._resender.start()
        self._cmd.put(self._wire(msg))
        log.info("command %s %s", cmd, kw or "")
        if self.journal is not None:
            with self.lock:
                self.journal.command(msg, ours=True)
        return cid

    def _wire(self, msg: dict[str, Any]) -> bytes:
        return seal(msg, self.signer) if self.signer is not None else json.dumps(msg).encode()

    def _resend_loop(self) -> None:
        while not self._stop.wait(0.1):
            now, out = time.monotonic(), []
            with self.lock:
                for cid, (msg, missing, sent, nxt) in list(self._pending.items()):
                    if not missing or now - sent > RESEND_FOR_S:
                        del self._pending[cid]
                    elif now >= nxt:
                        self._pending[cid][3] = now + RESEND_S
                        # (a mission amendment goes to the whole fleet, copies too: an agent
                        # refuses one with an agents list, and one that acted answers a copy)
                        out.append(msg if msg["cmd"] == "mission" else
                                   {**msg, "agents": sorted(missing)})
            for msg in out:
                log.debug("command %s %s: no answer yet from agents %s, sent again",
                          msg["cmd"], msg["id"], msg.get("agents", "(all)"))
                try:
                    self._cmd.put(self._wire(msg))
                except zenoh.ZError:  # the session is closing
                    return

    def unanswered(self, cid: str) -> bool:
        """Whether `cid` is still being sent again (some agent it is for has not answered)."""
        with self.lock:
            return cid in self._pending

    def states(self, ids: Iterable[int]) -> dict[int, str | None]:
        with self.lock:
            return {i: self.status.get(i, {}).get("state") for i in ids}

    def acks_for(self, cid: str) -> list[dict[str, Any]]:
        with self.lock:
            return [a for a in self.acks if a.get("id") == cid]

    def close(self) -> None:
        """Stops the resends and the subscriptions, and closes the journal."""
        self._stop.set()
        if self._resender is not None:
            self._resender.join(timeout=1.0)
        undeclare_all(self._subs)
        if self.journal is not None:
            with self.lock:
                self.journal.close()
