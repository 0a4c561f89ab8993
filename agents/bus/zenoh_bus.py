"""The neighbour bus over Zenoh: one session per process, latest-value state, JSON commands.

Beacons are decoded in Zenoh's callback and only the newest per agent is kept (a dict
overwrite: never a growing queue). Garbled, wrong-version or impersonating payloads are
counted and dropped. A fault injector (`inbound_drop`) can drop a share of the incoming beacons
at this seam, for tests of a lossy network.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from agents.config import BusConfig
from agents.ports import BusStats
from agents.wire import (
    StateBeacon,
    WireError,
    ack_key,
    cmd_key,
    decode_state,
    encode_state,
    state_key,
    status_key,
)

log = logging.getLogger(__name__)


def zenoh_config(bus: BusConfig) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(bus.mode))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bus.multicast_scouting))
    if bus.listen:
        c.insert_json5("listen/endpoints", json.dumps(bus.listen))
    if bus.connect:
        c.insert_json5("connect/endpoints", json.dumps(bus.connect))
    return c


def undeclare_all(entities) -> None:
    """Undeclare Zenoh subscribers or publishers; one already gone with its session is fine."""
    for e in entities:
        try:
            e.undeclare()
        except zenoh.ZError:
            pass


class ZenohBus:
    def __init__(self, fleet: str, agent_id: int, bus: BusConfig, *,
                 session: zenoh.Session | None = None,
                 inbound_drop: Callable[[], bool] | None = None):
        self.fleet, self.agent_id = fleet, agent_id
        self.stats = BusStats()
        self._lock = threading.Lock()
        self._latest: dict[int, tuple[StateBeacon, float]] = {}
        self._commands: list[dict[str, Any]] = []
        self._drop = inbound_drop
        self._own_session = session is None
        self.session = session or zenoh.open(zenoh_config(bus))
        self._pub_state = self.session.declare_publisher(state_key(fleet, agent_id))
        self._pub_status = self.session.declare_publisher(status_key(fleet, agent_id))
        self._pub_ack = self.session.declare_publisher(ack_key(fleet, agent_id))
        self._subs = [
            self.session.declare_subscriber(state_key(fleet, "*"), self._on_state),
            self.session.declare_subscriber(cmd_key(fleet), self._on_cmd),
        ]

    def _on_state(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            key_id = int(key.split("/")[3])
        except (IndexError, ValueError):
            self.stats.dropped_garbled += 1
            return
        if key_id == self.agent_id:
            return
        if self._drop is not None and self._drop():
            self.stats.dropped_injected += 1
            return
        payload = sample.payload.to_bytes()
        try:
            b = decode_state(payload)
        except WireError:
            self.stats.dropped_garbled += 1
            return
        if b.agent_id != key_id:
            self.stats.dropped_impersonating += 1
            return
        now = time.monotonic()
        with self._lock:
            old = self._latest.get(key_id)
            if old is not None and b.seq <= old[0].seq and b.stamp_s <= old[0].stamp_s:
                return  # stale or replayed
            self._latest[key_id] = (b, now)
        self.stats.received += 1

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        try:
            cmd = json.loads(sample.payload.to_bytes())
            if not isinstance(cmd, dict) or not isinstance(cmd.get("cmd"), str):
                raise ValueError("not a command")
        except (ValueError, UnicodeDecodeError):
            self.stats.commands_rejected += 1
            return
        with self._lock:
            self._commands.append(cmd)
        self.stats.commands += 1

    def publish_state(self, beacon: StateBeacon) -> None:
        self._pub_state.put(encode_state(beacon))

    def publish_status(self, status: dict[str, Any]) -> None:
        self._pub_status.put(json.dumps(status))

    def publish_ack(self, ack: dict[str, Any]) -> None:
        self._pub_ack.put(json.dumps(ack))

    def latest(self) -> dict[int, tuple[StateBeacon, float]]:
        with self._lock:
            return dict(self._latest)

    def take_commands(self) -> list[dict[str, Any]]:
        with self._lock:
            out, self._commands = self._commands, []
        return out

    def close(self) -> None:
        undeclare_all(self._subs)
        if self._own_session:
            self.session.close()
