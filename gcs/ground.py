"""The ground station's side of the neighbour bus: fleet commands out, acknowledgements,
statuses and state beacons (the vehicles' telemetry, relayed by their agents) in."""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
import uuid
from collections.abc import Iterable
from typing import Any

import zenoh

from agents.bus.zenoh_bus import undeclare_all
from agents.wire import (
    StateBeacon,
    WireError,
    ack_key,
    batch_key,
    batch_key_ids,
    cmd_key,
    decode_state,
    split_batch,
    state_key,
    status_key,
)

log = logging.getLogger(__name__)
DEFAULT_PORT = 7447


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
            connect: Iterable[str] = (), namespace: str | None = None) -> zenoh.Session:
    """A Zenoh session; with `namespace`, every key it uses is under that prefix (a fleet's
    `bus.namespace`)."""
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if namespace:
        c.insert_json5("namespace", json.dumps(namespace))
    return zenoh.open(c)


class Ground:
    """Commands and the fleet's picture. `track` keeps every beacon: (wall s, beacon)."""

    def __init__(self, fleet: str, zsession: zenoh.Session, keep_track: bool = True):
        self.fleet, self.session = fleet, zsession
        self.lock = threading.Lock()
        self.status: dict[int, dict[str, Any]] = {}
        self.acks: list[dict[str, Any]] = []
        self.beacons: dict[int, StateBeacon] = {}
        self.beacon_rx: dict[int, float] = {}
        self.track: list[StateBeacon] = []
        self.keep_track = keep_track
        self._subs = [
            zsession.declare_subscriber(status_key(fleet, "*"), self._on_status),
            zsession.declare_subscriber(ack_key(fleet, "*"), self._on_ack),
            zsession.declare_subscriber(state_key(fleet, "*"), self._on_state),
            zsession.declare_subscriber(batch_key(fleet, "*"), self._on_batch),
        ]
        self._cmd = zsession.declare_publisher(cmd_key(fleet))

    def _on_status(self, s) -> None:
        try:
            d = json.loads(s.payload.to_bytes())
            aid = int(d["agent"])
        except (ValueError, KeyError, TypeError):
            return
        with self.lock:
            self.status[aid] = d

    def _on_ack(self, s) -> None:
        try:
            d = json.loads(s.payload.to_bytes())
        except ValueError:
            return
        with self.lock:
            self.acks.append(d)

    def _on_state(self, s) -> None:
        try:
            key_id = int(str(s.key_expr).split("/")[3])
            b = decode_state(s.payload.to_bytes(), expected_id=key_id)
        except (WireError, ValueError, IndexError):
            return
        self._keep(b)

    def _on_batch(self, s) -> None:
        ids = batch_key_ids(str(s.key_expr))
        records = split_batch(s.payload.to_bytes()) if ids else None
        for rec in records or []:
            try:
                b = decode_state(rec)
            except WireError:
                continue
            if b.agent_id in ids:
                self._keep(b)

    def _keep(self, b: StateBeacon) -> None:
        with self.lock:
            self.beacons[b.agent_id] = b
            self.beacon_rx[b.agent_id] = time.monotonic()
            if self.keep_track:
                self.track.append(b)

    def send(self, cmd: str, **kw: Any) -> str:
        cid = uuid.uuid4().hex[:8]
        self._cmd.put(json.dumps({"cmd": cmd, "id": cid, **kw}))
        log.info("command %s %s", cmd, kw or "")
        return cid

    def states(self, ids: Iterable[int]) -> dict[int, str | None]:
        with self.lock:
            return {i: self.status.get(i, {}).get("state") for i in ids}

    def acks_for(self, cid: str) -> list[dict[str, Any]]:
        with self.lock:
            return [a for a in self.acks if a.get("id") == cid]

    def close(self) -> None:
        undeclare_all(self._subs)
