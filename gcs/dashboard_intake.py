"""What `gcs dashboard` hears (a mixin of `gcs.dashboard.Dashboard`): the fleet's beacons,
statuses, commands and answers, checked on Zenoh's threads and queued for the logging tick.
Nothing here draws: a callback decodes, checks and queues, and says what is wrong once a
second at most (a flood must not flood the log)."""

from __future__ import annotations

import json
import logging
import time

import zenoh

from agents.beaconseal import BeaconVerifier, endorse_key
from agents.beaconseal import Unsealed as BeaconUnsealed
from agents.bus.cells import ALL
from agents.config import FleetConfig
from agents.keys import KeyFileError, load_agent_pubs, load_public
from agents.signed import Unsealed, check_fresh, unseal
from agents.wire import (
    ack_key,
    batch_key,
    batch_key_ids,
    cmd_key,
    key_agent_id,
    record_id,
    split_batch,
    state_key,
    status_key,
)
from gcs.ground import keyed_json

log = logging.getLogger("gcs.dashboard")


class Intake:
    """Mixed into Dashboard: uses its config, lock, queues, stats, verifier and keys."""

    def _subscribe(self, zs: zenoh.Session) -> list:
        fleet = self.cfg.fleet.name
        return [
            zs.declare_subscriber(state_key(fleet, "*"), self._on_state),
            zs.declare_subscriber(batch_key(fleet, "*", ALL), self._on_batch),
            zs.declare_subscriber(status_key(fleet, "*"), self._on_status),
            zs.declare_subscriber(ack_key(fleet, "*"), self._on_ack),
            zs.declare_subscriber(cmd_key(fleet), self._on_cmd),
            *([zs.declare_subscriber(endorse_key(fleet, "*"),
                                     lambda s: self.verifier.heard(s.payload.to_bytes()))]
              if self.verifier is not None else []),
        ]

    def _unseal(self, key: str, payload: bytes, ids) -> bytes | None:
        """The payload as its host sealed it, or None (counted, and said once a second in
        the log: not every beacon of a flood)."""
        if self.verifier is None:
            return payload
        try:
            return self.verifier.open(key, payload, ids)
        except BeaconUnsealed as exc:
            with self._lock:
                self.stats.unsealed += 1
                now = time.monotonic()
                say = exc.cause != "unknown session" and now - self._unsealed_said >= 1.0
                if say:
                    self._unsealed_said = now
            if say:
                self._event(time.time(), f"beacon on {key} refused ({exc.cause}); "
                                         f"{self.stats.unsealed} so far", "WARN")
            return None

    def _on_state(self, s) -> None:
        key = str(s.key_expr)
        key_id = key_agent_id(key)
        if key_id is None:
            self.stats.garbled += 1
            return
        payload = self._unseal(key, s.payload.to_bytes(), (key_id,))
        if payload is None:
            return
        with self._lock:  # decoded in bulk by the tick
            self._pending.append((key_id, payload))

    def _on_batch(self, s) -> None:
        key = str(s.key_expr)
        ids = batch_key_ids(key)
        payload = self._unseal(key, s.payload.to_bytes(), ids) if ids is not None else None
        if payload is None and ids is not None:
            return  # counted by _unseal
        records = split_batch(payload) if payload is not None else None
        if ids is None or records is None:
            self.stats.garbled += 1
            return
        # each record is held to the ids the key names (-1: none, rejected in the tick)
        got = [(aid if aid in ids else -1, r) for aid, r in
               ((record_id(r), r) for r in records)]
        with self._lock:
            self._pending.extend(got)

    def _json(self, s) -> dict | None:
        try:
            d = json.loads(s.payload.to_bytes())
        except (ValueError, UnicodeDecodeError):
            return None
        return d if isinstance(d, dict) else None

    def _on_status(self, s) -> None:
        d = keyed_json(s)  # the agent its key names, only
        if d is None:
            return
        aid, why = d.get("agent"), d.get("reason")
        if isinstance(aid, int) and isinstance(why, str) and why and self.reason.get(aid) != why:
            self.reason[aid] = why
            self._event(time.time(), f"agent {aid}: {why}", "ERROR")

    def _on_ack(self, s) -> None:
        d = keyed_json(s)
        if d is None:
            return
        if self._repeat(("ack", d.get("id"), d.get("agent"))):
            return  # the answer to a resent copy
        if d.get("cmd") == "mission" and isinstance(d.get("id"), str):
            with self._lock:
                self._answers[d["id"]] = self._answers.get(d["id"], False) or bool(d.get("ok"))
                while len(self._answers) > 256:
                    self._answers.pop(next(iter(self._answers)))
        ok = "ok" if d.get("ok") else f"refused: {d.get('reason')}"
        self._event(time.time(), f"agent {d.get('agent')}: {d.get('cmd')} {ok} "
                                 f"(state {d.get('state')})", "INFO" if d.get("ok") else "WARN")

    def _on_cmd(self, s) -> None:
        try:
            d = unseal(self._json(s), self.operator_key)
            if not isinstance(d, dict):
                return
            if self.operator_key is not None:
                sent = d.get("sent_s")
                check_fresh(float(sent) if isinstance(sent, int | float) else None, time.time())
        except Unsealed as exc:  # at most one line a second: a flood must not flood the log
            self.refused += 1
            now = time.time()
            if now - self._refused_said >= 1.0:
                self._refused_said = now
                self._event(now, f"a command not believed ({exc.cause}: {exc.reason}); "
                                 f"{self.refused} so far", "WARN")
            return
        who = d.get("agents") or "all"
        if self._repeat(("cmd", d.get("id"))):
            if not self._repeat(("resent", d.get("id"))):  # said once per command
                self._event(time.time(), f"command {d.get('cmd')} sent again to {who} (no "
                                         "answer yet)", "WARN")
            return
        extra = ""
        if d.get("cmd") == "mission":
            with self._lock:
                self._amends.append(d)
        if d.get("cmd") == "start_formation" and isinstance(d.get("t0"), int | float):
            self.t0 = float(d["t0"])
            extra = f" at t0 = {time.strftime('%H:%M:%S', time.localtime(self.t0))}"
        self._event(time.time(), f"command {d.get('cmd')} to {who}{extra}, by "
                                 f"{d.get('origin', 'unknown')}", "INFO")

    def _repeat(self, key: tuple) -> bool:
        """Whether `key` was seen before (a command's id, an agent's answer to it)."""
        if key[1] is None:
            return False
        with self._lock:
            if key in self._seen:
                return True
            self._seen[key] = None
            if len(self._seen) > 1000:
                self._seen.popitem(last=False)
        return False

    def _event(self, stamp: float, text: str, level: str) -> None:
        with self._lock:
            self._events.append((stamp, text, level))


def shown_beacons_verifier(cfg: FleetConfig) -> BeaconVerifier | None:
    """The agents' public keys, to believe only beacons they sealed; None with security off.
    Fails closed: the beacons of an agent whose key this machine lacks are not shown (its
    host's payloads are refused as not endorsed), and the log says whose."""
    if cfg.bus.insecure:
        return None
    pubs, missing = {}, []
    for aid in cfg.ids:
        try:
            pubs.update(load_agent_pubs(cfg.keys_dir(), [aid]))
        except KeyFileError as exc:
            missing.append((aid, exc))
    if missing:
        log.warning("dashboard: beacons of agents %s not shown (their keys: %s)",
                    [a for a, _ in missing], missing[0][1])
    return BeaconVerifier(cfg.fleet.name, pubs, cfg.bus.namespace, cfg.control.rate_hz)


def operator_key_of(cfg: FleetConfig):
    """The operator's public key, to tell its commands from others'; None with security off
    or where this machine has no key (then every command is shown as it came)."""
    if cfg.bus.insecure:
        return None
    try:
        return load_public(cfg.keys_dir() / "operator.pub")
    except KeyFileError as exc:
        log.warning("dashboard: commands shown unchecked: %s", exc)
        return None
