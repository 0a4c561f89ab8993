"""The neighbour bus over Zenoh: one session per process, for one agent or a host of several.

An agent host (`ZenohHost`) runs the agents of the drones that share a machine: one Zenoh
session, one `AgentPort` per agent (the `NeighbourBus` seam each `AgentRuntime` talks to).
- Local agents see each other's beacons in memory, at once: the neighbour exchange between
  them never leaves the process, so no other process (the ground, a router) can delay it.
- Every control period the host publishes its agents' beacons, a batch per spatial cell, on
  ``fleet/<fleet>/host/<ids>/states/<cell>`` (those with a graph neighbour elsewhere on
  ``agent/<id>/to-neighbours`` too), and statuses and acknowledgements as JSON, from a
  publisher thread (DROP, express): a stalled or dead subscriber never delays a setpoint.
- It hears what its `BusScope` says (`agents.bus.cells`): its agents' graph neighbours by id
  and the cells near its agents, kept subscribed by the publisher thread as they fly; with
  none, or `bus.hear_all`, every beacon of the fleet.
- With security on, every beacon payload it puts is sealed by the host's session key
  (`agents.beaconseal`: endorsed by each of its agents' keys, the endorsement republished
  every second), and a remote one is taken only if the session that sealed it speaks for every
  agent its key names; the rest are counted by cause (`beacons_refused_by`) and dropped.
- Fleet commands are checked, signed by the operator unless security is off, and
  rate-limited before any agent sees them (`agents.intake`, `agents.signed`).
- Remote beacons (other hosts', or single `agent/<id>/state` publishers to a host that hears
  all) are decoded in Zenoh's callback and only the newest per agent is kept (a dict overwrite:
  never a growing queue). Garbled, wrong-version, out-of-range, impersonating (an id that the
  key does not name), unknown (not in the fleet) and future-stamped payloads are counted and
  dropped; a beacon stamped more than `MAX_FUTURE_S` ahead of this host's clock is refused, so
  no message can claim freshness for longer than that.
- Ages are by the sender's stamp (wall clock at sampling, hosts NTP-synced), not by arrival:
  `latest()` returns (beacon, the monotonic time it was sampled), so a beacon that waited in a
  queue is seen as old as it is.

A fault injector (`inbound_drop`) can drop a share of the incoming remote beacons, for tests of
a lossy network.
"""

from __future__ import annotations

import collections
import json
import logging
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from types import MappingProxyType
from typing import Any

import numpy as np
import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from agents.beaconseal import ENDORSE_S, BeaconVerifier, HostSigner, endorse_key, unsealed
from agents.bus.cells import ALL, ROSTER, BusScope, CellBook, cell_chunk
from agents.bus.port import AgentPort
from agents.bus.session import undeclare_all, zenoh_config
from agents.config import BusConfig
from agents.intake import CommandIntake, FleetCommand
from agents.ports import BusStats, snapshot_of
from agents.wire import (
    StateBeacon,
    WireError,
    anchor_key,
    batch_key,
    batch_key_ids,
    cmd_key,
    decode_state,
    encode_state,
    key_agent_id,
    neighbour_key,
    split_batch,
    state_key,
)

log = logging.getLogger(__name__)
MAX_FUTURE_S = 1.0  # a stamp further ahead of this host's clock is refused
MAX_POS_M = 1e5  # beyond this from the datum a reported position is garbage
MAX_SPEED_M_S = 200.0
MAX_ANCHOR_BYTES = 65536  # an anchor table is ~60 bytes per agent
MAX_PENDING_COMMANDS = 64  # per agent; more are dropped (counted) until it catches up


def plausible(b: StateBeacon) -> bool:
    return bool(np.all(np.abs(b.pos_enu_m) < MAX_POS_M) and
                np.all(np.abs(b.qv_enu_m) < MAX_POS_M) and
                np.all(np.abs(b.vel_enu_m_s) < MAX_SPEED_M_S))


class ZenohHost:
    def __init__(self, fleet: str, agent_ids: Iterable[int], bus: BusConfig, *,
                 fleet_ids: Iterable[int] | None = None,
                 session: zenoh.Session | None = None,
                 inbound_drop: Callable[[], bool] | None = None,
                 scope: BusScope | None = None, operator: Ed25519PublicKey | None = None,
                 signer: HostSigner | None = None, verifier: BeaconVerifier | None = None,
                 tls: dict | None = None):
        self.fleet = fleet
        self.signer, self.verifier = signer, verifier
        self._endorse_due = -1.0
        self.ids = [int(a) for a in agent_ids]
        self.cells = CellBook(fleet, scope or BusScope(), self.ids)
        self.fleet_ids = set(fleet_ids) if fleet_ids is not None else None
        self.stats = BusStats()
        self.lock = threading.Lock()
        self._latest: dict[int, tuple[StateBeacon, float]] = {}
        self._anchors: dict[int, Any] = {}  # agent id → its newest anchor table
        self._version = 0  # bumped at every change of _latest
        self._latest_copy: tuple[int, Mapping] = (-1, MappingProxyType({}))
        self._snap: tuple[int, tuple] | None = None
        self._drop = inbound_drop
        self.intake, self._queue_full = CommandIntake(operator), 0
        self.ports = {a: AgentPort(self, a) for a in self.ids}
        self._open = set(self.ids)
        self._own_session = session is None
        self.session = session or zenoh.open(zenoh_config(bus, tls))
        # the outbox: the latest batch of beacons (latest-value) and a bounded JSON queue
        self._batch: dict[int, bytes] = {}
        self._json: collections.deque[tuple[str, bytes]] = collections.deque(maxlen=512)
        self._wake = threading.Condition(self.lock)
        self._flushed = False  # a loop calls `flush` every period: JSON waits for it
        self._closing = False
        self._pubs: dict[str, zenoh.Publisher] = {}
        scope = self.cells.scope
        if scope.hear_all:
            heard = [self._remote(batch_key(fleet, "*", ALL), self._on_batch),
                     self._remote(state_key(fleet, "*"), self._on_single)]
        elif scope.alone:  # nobody else flies
            heard = []
        else:  # the roster; the cells, the neighbours' ids as they come and go: below
            heard = [self._remote(batch_key(fleet, "*", ROSTER),
                                  lambda s: self._on_batch(s, by_cell=False))]
            self.cells.by_id = {j: self._subscribe_id(j) for j in sorted(scope.neighbours)}
        if heard and verifier is not None:
            heard.append(self._remote(endorse_key(fleet, "*"), self._on_endorse))
        self._subs = [
            *heard,
            self.session.declare_subscriber(cmd_key(fleet), self._on_cmd),
            self._remote(anchor_key(fleet, "*"), self._on_anchor),
        ]
        self._thread = threading.Thread(target=self._publish_loop, name="bus-publisher",
                                        daemon=True)
        self._thread.start()

    # ---- inbound ------------------------------------------------------------------------------
    def _accept(self, payload: bytes, allowed: set[int] | None, now_m: float,
                now_w: float, by_cell: bool = False) -> None:
        try:
            b = decode_state(payload)
        except WireError:
            self.stats.dropped_garbled += 1
            return
        if b.agent_id in self.ports:
            return  # our own agent's id from elsewhere: ours is the truth
        if allowed is not None and b.agent_id not in allowed:
            self.stats.dropped_impersonating += 1
            return
        if self.fleet_ids is not None and b.agent_id not in self.fleet_ids:
            self.stats.dropped_unknown += 1
            return
        if not plausible(b):
            self.stats.dropped_garbled += 1
            return
        age = now_w - b.stamp_s
        if age < -MAX_FUTURE_S:
            self.stats.dropped_clock += 1
            return
        if self._drop is not None and self._drop():
            self.stats.dropped_injected += 1
            return
        sampled_m = now_m - max(0.0, age)
        with self.lock:
            old = self._latest.get(b.agent_id)
            if old is not None and b.stamp_s <= old[0].stamp_s:
                if by_cell and b.stamp_s == old[0].stamp_s:  # heard by its id first
                    self.cells.by_cell_m[b.agent_id] = now_m
                return  # stale, replayed, or heard twice (by its cell and by its id)
            if by_cell:
                self.cells.by_cell_m[b.agent_id] = now_m
            self._latest[b.agent_id] = (b, sampled_m)
            self._version += 1
        self.stats.received += 1

    def _unseal(self, key: str, payload: bytes, ids) -> bytes | None:
        """The payload as its sender put it, if security is off or its seal holds."""
        out = unsealed(self.verifier, key, payload, ids)
        if out is None:
            self.stats.beacons_refused_by = dict(self.verifier.refused)
        return out

    def _on_endorse(self, sample: zenoh.Sample) -> None:
        self.verifier.heard(sample.payload.to_bytes())
        if self.verifier.endorsements_refused != self.stats.endorsements_refused_by:
            self.stats.endorsements_refused_by = dict(self.verifier.endorsements_refused)

    def _on_batch(self, sample: zenoh.Sample, by_cell: bool = True) -> None:
        key = str(sample.key_expr)
        ids = batch_key_ids(key)
        if ids is None:
            self.stats.dropped_garbled += 1
            return
        payload = self._unseal(key, sample.payload.to_bytes(), ids)
        if payload is None:
            return
        records = split_batch(payload)
        if records is None:
            self.stats.dropped_garbled += 1
            return
        now_m, now_w = time.monotonic(), time.time()
        for rec in records:
            self._accept(rec, ids, now_m, now_w, by_cell)

    def _on_single(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        key_id = key_agent_id(key)
        if key_id is None:
            self.stats.dropped_garbled += 1
            return
        payload = self._unseal(key, sample.payload.to_bytes(), (key_id,))
        if payload is not None:
            self._accept(payload, {key_id}, time.monotonic(), time.time())

    def _on_anchor(self, sample: zenoh.Sample) -> None:
        """A remote agent's anchor table: kept newest per agent, by the id in its key (the
        content is checked by `agents.anchor.Agreement.merge`); with security on, only one
        its agent's host sealed (as its beacons: `agents.beaconseal`)."""
        key = str(sample.key_expr)
        try:
            key_id = key_agent_id(key)
            if key_id is None:
                raise ValueError("no agent id")
            payload = sample.payload.to_bytes()
            if len(payload) > MAX_ANCHOR_BYTES:
                raise ValueError("too long")
            payload = self._unseal(key, payload, (key_id,))
            if payload is None:
                return
            msg = json.loads(payload)
        except (IndexError, ValueError, UnicodeDecodeError, RecursionError):
            self.stats.dropped_garbled += 1
            return
        if key_id in self.ports:
            return  # our own agent's id from elsewhere: ours is the truth
        if self.fleet_ids is not None and key_id not in self.fleet_ids:
            self.stats.dropped_unknown += 1
            return
        with self.lock:
            self._anchors[key_id] = msg

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        """A fleet command, checked and rate-limited by `agents.intake` (here, on Zenoh's
        thread): queued for the agents it is for, copies of one waiting command coalesced."""
        with self.lock:
            item = self.intake.take(sample.payload.to_bytes(), time.monotonic())
            self.stats.commands_rejected = self.intake.refused
            self.stats.commands_refused_by = dict(self.intake.causes)
            self.stats.commands_dropped = self.intake.dropped + self._queue_full
            if item is None:
                return
            if isinstance(item, FleetCommand):
                self.stats.commands += 1
            for a, port in self.ports.items():
                if not item.for_agent(a) or any(type(c) is type(item) and c.id == item.id
                                                for c in port.commands):
                    continue
                if len(port.commands) >= MAX_PENDING_COMMANDS:
                    self._queue_full += 1
                    self.stats.commands_dropped += 1
                    continue
                port.commands.append(item)

    # ---- outbound -----------------------------------------------------------------------------
    def publish_state(self, beacon: StateBeacon) -> None:
        """Seen by the local agents at once; out on Zenoh with the next `flush()`."""
        now_m = time.monotonic()
        sampled_m = now_m - max(0.0, time.time() - beacon.stamp_s)
        data = encode_state(beacon)
        with self.lock:
            self._latest[beacon.agent_id] = (beacon, sampled_m)
            self._version += 1
            self._batch[beacon.agent_id] = data
            self.cells.moved(beacon.agent_id, beacon.pos_enu_m)

    def publish_json(self, key: str, obj: dict[str, Any]) -> None:
        data = json.dumps(obj).encode()
        with self.lock:
            if len(self._json) == self._json.maxlen:
                self.stats.outbox_dropped += 1
            self._json.append((key, data))
            if not self._flushed:
                self._wake.notify()

    def publish_anchor(self, agent_id: int, msg: dict[str, Any]) -> None:
        """Seen by the local agents at once; out on Zenoh with the JSON queue."""
        with self.lock:
            self._anchors[agent_id] = msg
        self.publish_json(anchor_key(self.fleet, agent_id), msg)

    def anchors(self) -> dict[int, Any]:
        with self.lock:
            return dict(self._anchors)

    def flush(self) -> None:
        """Hand this period's beacons, statuses and answers to the publisher thread (never
        blocks on the network). Once a loop flushes, JSON waits for its flush too: the thread
        then runs while the loop sleeps, not in the middle of its period, where it took the GIL
        from the loop's every socket call (a 100-agent host's statuses woke it mid-period)."""
        with self.lock:
            self._flushed = True
            self._wake.notify()

    def _publisher(self, key: str) -> zenoh.Publisher:
        """Statuses and acknowledgements are batched by Zenoh (beacons go express), so that a
        period's burst of them takes one slot of the transmit queue instead of one each (with
        express, a burst beyond the queue's few slots is dropped when its thread is late, as on
        a loaded machine)."""
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.DROP,
                allowed_destination=zenoh.Locality.REMOTE)
        return pub

    def _subscribe_id(self, agent_id: int) -> zenoh.Subscriber:
        return self._remote(neighbour_key(self.fleet, agent_id), self._on_single)

    def _subscribe_cell(self, cell) -> zenoh.Subscriber:
        return self._remote(batch_key(self.fleet, "*", cell_chunk(cell, self.cells.scope.cell_m)),
                            self._on_batch)

    def _update_cells(self, positions, heard, now_m: float) -> None:
        """The subscriptions for where our drones are; a failure is logged and tried again
        at the next update, never the end of this thread (the host would fall silent)."""
        try:
            self.cells.update(positions, self._subscribe_cell, now_m)
            self.cells.update_ids(positions, heard, self._subscribe_id, now_m)
        except zenoh.ZError:
            raise
        except Exception:
            log.exception("cell subscriptions not updated")
        self.stats.cell_subscriptions = self.cells.subscribed

    def _remote(self, key: str, callback) -> zenoh.Subscriber:
        return self.session.declare_subscriber(key, callback, allowed_origin=zenoh.Locality.REMOTE)

    def _publish_loop(self) -> None:
        while True:
            with self.lock:
                while not (self._batch or self._json or self._closing):
                    self._wake.wait()
                if self._closing and not (self._batch or self._json):
                    break
                now_m = time.monotonic()
                puts = self.cells.puts(self._batch, now_m) if self._batch else []
                if due := bool(puts) and self.cells.due(now_m):
                    positions, heard = list(self.cells.pos.values()), {
                        j: self._latest[j][0].pos_enu_m for j in self.cells.scope.neighbours
                        if j in self._latest}
                self._batch = {}
                out = list(self._json)
                self._json.clear()
                endorse = puts and self.signer is not None and now_m >= self._endorse_due
                if endorse:
                    self._endorse_due = now_m + ENDORSE_S
            try:
                if endorse:  # before the beacons it vouches for, and as fast
                    self.session.put(self.signer.key, self.signer.endorsement,
                                     congestion_control=zenoh.CongestionControl.DROP,
                                     express=True, allowed_destination=zenoh.Locality.REMOTE)
                for key, data in puts:  # beacons go express (each at once, latency first)
                    if self.signer is not None:
                        data = self.signer.seal(key, data)
                    self.session.put(key, data, congestion_control=zenoh.CongestionControl.DROP,
                                     express=True, allowed_destination=zenoh.Locality.REMOTE)
                for key, data in out:  # anchor tables sealed as beacons are: agents act on them
                    if self.signer is not None and key.endswith("/anchor"):
                        data = self.signer.seal(key, data)
                    self._publisher(key).put(data)
                if due:
                    self._update_cells(positions, heard, now_m)
                self.stats.published += 1
            except zenoh.ZError as exc:  # a closing session: nothing more to say
                log.debug("publish failed: %s", exc)
                self.stats.outbox_dropped += 1
        self.cells.close()  # here: `update` runs on this thread

    # ---- shared -------------------------------------------------------------------------------
    def latest(self) -> Mapping[int, tuple[StateBeacon, float]]:
        """The newest beacon of each agent and when it was sampled: a read-only copy, made
        once per change (a host's agents all read it in one period)."""
        with self.lock:
            if self._latest_copy[0] != self._version:
                self._latest_copy = (self._version, MappingProxyType(dict(self._latest)))
            return self._latest_copy[1]

    def snapshot(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`agents.ports.snapshot_of` the newest beacons, built once per change of what is
        known (the host's agents all read it in one period)."""
        with self.lock:
            if self._snap is not None and self._snap[0] == self._version:
                return self._snap[1]
            version, latest = self._version, dict(self._latest)
        snap = snapshot_of(latest)
        with self.lock:
            self._snap = (version, snap)
        return snap

    def release(self, agent_id: int) -> None:
        self._open.discard(agent_id)
        if not self._open:
            self.close()

    def close(self) -> None:
        with self.lock:
            if self._closing:
                return
            self._closing = True
            self._wake.notify()
        self._thread.join(timeout=2.0)
        undeclare_all(self._subs)
        undeclare_all(self._pubs.values())
        if self._own_session:
            self.session.close()

