"""`gcs dashboard`: the fleet live in Rerun, fed from Zenoh, and a `run.rrd` of every run.

Subscribes to the fleet's beacons, statuses, commands and acknowledgements (it never
publishes), and every `1/rate_hz` s logs what arrived in the layout of `gcs.fleetlog`:

* each drone's positions at their own beacon stamps (one `send_columns` per drone and tick);
* the fleet-wide rows (formation error, setpoints, h, h_p, neighbour data age, missed deadlines,
  the safety ellipsoids, edges and formation slots) on a `row_hz` grid of the beacons' own stamps,
  each drone's newest sample at or before the grid time, held `HOLD_BACK_S` behind the newest
  beacon so a late datagram is not missed; one `send_columns` per quantity and tick;
* the lifecycle transitions seen in the beacons, every command and every acknowledgement, and a
  fault's reason, as text log entries.

A garbled beacon is counted and dropped; a drone that goes silent keeps its last value in the
rows (its beacon age shows it) and gets a log entry; the dashboard never blocks the fleet.
"""

from __future__ import annotations

import collections
import json
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from agents.config import FleetConfig
from agents.wire import WireError, ack_key, cmd_key, decode_state, state_key, status_key
from gcs.fleetlog import TRAIL_S, FleetLog, open_fleet_log

log = logging.getLogger(__name__)
HOLD_BACK_S = 0.05
SILENT_S = 1.0


@dataclass
class DashboardStats:
    beacons: int = 0
    garbled: int = 0
    ticks: int = 0
    rows: int = 0
    lag_s: float = float("nan")  # wall time of the last tick minus the newest stamp logged
    lags_s: collections.deque | None = None


def _values(bs: list) -> tuple[np.ndarray, ...]:
    """The row quantities of a drone's beacons: pos, qv, cmd (K,3); h, age in ms, missed (K,)."""
    return (np.array([b.pos_enu_m for b in bs]), np.array([b.qv_enu_m for b in bs]),
            np.array([b.cmd_enu_m_s for b in bs]), np.array([b.h for b in bs]),
            np.array([b.neighbour_age_s * 1e3 if b.neighbour_age_s >= 0 else np.nan
                      for b in bs]),
            np.array([float(b.missed_deadlines) for b in bs]))


class Dashboard:
    def __init__(self, cfg: FleetConfig, zs: zenoh.Session, fl: FleetLog, *,
                 rate_hz: float = 10.0, row_hz: float = 25.0):
        self.cfg, self.fl = cfg, fl
        self.ids = cfg.ids
        self.index = {aid: k for k, aid in enumerate(self.ids)}
        self.n = len(self.ids)
        self.period, self.row_dt = 1.0 / rate_hz, 1.0 / row_hz
        self.stats = DashboardStats(lags_s=collections.deque(maxlen=100_000))
        self._lock = threading.Lock()
        self._pending: list = []
        self._events: list[tuple[float, str, str]] = []
        n = self.n
        self.stamp = np.full(n, -np.inf)  # each drone's newest beacon stamp
        self.buffer: list[list] = [[] for _ in range(n)]  # beacons not yet behind a row
        # each drone's value at the last row: pos, qv, cmd (N,3); h, age (ms), missed (N,)
        self.last = [np.full((n, 3), np.nan), np.full((n, 3), np.nan), np.full((n, 3), np.nan),
                     np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)]
        self.lifecycle: dict[int, str] = {}
        self.reason: dict[int, str] = {}
        self.silent: set[int] = set()
        self.trail = [collections.deque() for _ in range(n)]
        self.t0: float | None = None
        self.next_row: float | None = None
        fleet = cfg.fleet.name
        self._subs = [
            zs.declare_subscriber(state_key(fleet, "*"), self._on_state),
            zs.declare_subscriber(status_key(fleet, "*"), self._on_status),
            zs.declare_subscriber(ack_key(fleet, "*"), self._on_ack),
            zs.declare_subscriber(cmd_key(fleet), self._on_cmd),
        ]

    # ---- Zenoh callbacks: decode and queue, nothing more ---------------------------------------
    def _on_state(self, s) -> None:
        try:
            key_id = int(str(s.key_expr).split("/")[3])
            b = decode_state(s.payload.to_bytes(), expected_id=key_id)
        except (WireError, ValueError, IndexError):
            self.stats.garbled += 1
            return
        if b.agent_id not in self.index:
            self.stats.garbled += 1
            return
        with self._lock:
            self._pending.append(b)

    def _json(self, s) -> dict | None:
        try:
            d = json.loads(s.payload.to_bytes())
        except (ValueError, UnicodeDecodeError):
            return None
        return d if isinstance(d, dict) else None

    def _on_status(self, s) -> None:
        d = self._json(s)
        if d is None:
            return
        aid, why = d.get("agent"), d.get("reason")
        if isinstance(aid, int) and isinstance(why, str) and why and self.reason.get(aid) != why:
            self.reason[aid] = why
            self._event(time.time(), f"agent {aid}: {why}", "ERROR")

    def _on_ack(self, s) -> None:
        d = self._json(s)
        if d is None:
            return
        ok = "ok" if d.get("ok") else f"refused: {d.get('reason')}"
        self._event(time.time(), f"agent {d.get('agent')}: {d.get('cmd')} {ok} "
                                 f"(state {d.get('state')})", "INFO" if d.get("ok") else "WARN")

    def _on_cmd(self, s) -> None:
        d = self._json(s)
        if d is None:
            return
        who = d.get("agents") or "all"
        extra = ""
        if d.get("cmd") == "start_formation" and isinstance(d.get("t0"), int | float):
            self.t0 = float(d["t0"])
            extra = f" at t0 = {time.strftime('%H:%M:%S', time.localtime(self.t0))}"
        self._event(time.time(), f"command {d.get('cmd')} to {who}{extra}", "INFO")

    def _event(self, stamp: float, text: str, level: str) -> None:
        with self._lock:
            self._events.append((stamp, text, level))

    # ---- the logging tick ----------------------------------------------------------------------
    def tick(self, now: float | None = None) -> None:
        now = time.time() if now is None else now
        with self._lock:
            pending, self._pending = self._pending, []
            events, self._events = self._events, []
        self.stats.ticks += 1
        pending.sort(key=lambda b: b.stamp_s)
        fresh: dict[int, list] = collections.defaultdict(list)
        for b in pending:
            k = self.index[b.agent_id]
            if b.stamp_s > self.stamp[k]:  # drop stale and replayed beacons
                fresh[k].append(b)
                self.stamp[k] = b.stamp_s
        for k, bs in fresh.items():
            aid = self.ids[k]
            self.stats.beacons += len(bs)
            self.fl.drone_samples(aid, np.array([b.stamp_s for b in bs]),
                                  np.array([b.pos_enu_m for b in bs]))
            for b in bs:
                if self.lifecycle.get(aid) != b.lifecycle.name:
                    if aid in self.lifecycle:
                        events.append((b.stamp_s, f"agent {aid}: {self.lifecycle[aid]} → "
                                                  f"{b.lifecycle.name}", "INFO"))
                    self.lifecycle[aid] = b.lifecycle.name
                tr = self.trail[k]
                if not tr or b.stamp_s - tr[-1][0] >= 0.1:
                    tr.append((b.stamp_s, b.pos_enu_m))
            self.buffer[k].extend(bs)
        newest = max((bs[-1].stamp_s for bs in fresh.values()), default=None)
        if newest is not None:
            for tr in self.trail:
                while tr and tr[0][0] < newest - TRAIL_S:
                    tr.popleft()
            self._rows(newest - HOLD_BACK_S)
        for k, aid in enumerate(self.ids):
            quiet = bool(np.isfinite(self.stamp[k])) and now - self.stamp[k] > SILENT_S
            if quiet and aid not in self.silent:
                self.silent.add(aid)
                events.append((now, f"agent {aid}: no beacon for {SILENT_S:g} s", "WARN"))
            elif not quiet and aid in self.silent and np.isfinite(self.stamp[k]):
                self.silent.discard(aid)
                events.append((now, f"agent {aid}: beacons again", "INFO"))
        for stamp, text, level in sorted(events):
            self.fl.event(stamp, text, level)
        if newest is not None:
            self.stats.lag_s = now - newest
            self.stats.lags_s.append(self.stats.lag_s)

    def _rows(self, end: float) -> None:
        """Fleet rows on the `row_hz` grid up to `end`: each drone's newest sample at or before
        the row time (its last known value when it has none in between)."""
        if self.next_row is None:
            first = min((b[0].stamp_s for b in self.buffer if b), default=None)
            if first is None:
                return
            self.next_row = float(np.ceil(first / self.row_dt) * self.row_dt)
        grid = np.arange(self.next_row, end + 1e-9, self.row_dt)
        if grid.size == 0:
            return
        m = grid.size
        cols = [np.repeat(c[None], m, 0) for c in self.last]  # pos, qv, cmd, h, age, missed
        for k, bs in enumerate(self.buffer):
            if not bs:
                continue
            t = np.array([b.stamp_s for b in bs])
            j = np.searchsorted(t, grid, side="right") - 1
            have = j >= 0
            if have.any():
                vals = _values(bs)
                for c, v in zip(cols, vals, strict=True):
                    c[have, k] = v[j[have]]
                used = int(j[-1]) + 1
                for c, v in zip(self.last, vals, strict=True):
                    c[k] = v[used - 1]
                del bs[:used]
        pos, qv, cmd, h, age, missed = cols
        trails = [np.array([p for _, p in tr]) if tr else np.zeros((0, 3)) for tr in self.trail]
        self.fl.fleet_rows(grid, pos, qv, cmd, h,
                           t_formation=None if self.t0 is None else grid - self.t0,
                           age_ms=age, missed=missed, trails=trails)
        self.stats.rows += m
        self.next_row = float(grid[-1] + self.row_dt)

    def run(self, stop, duration_s: float | None = None) -> None:
        end = None if duration_s is None else time.monotonic() + duration_s
        nxt = time.monotonic()
        while not stop() and (end is None or time.monotonic() < end):
            self.tick()
            nxt += self.period
            time.sleep(max(0.0, nxt - time.monotonic()))
        self.tick()

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except zenoh.ZError:
                pass
        self.fl.rec.flush()
        self.fl.rec.disconnect()  # closes the sinks: the .rrd gets its footer


def run_dashboard(cfg: FleetConfig, endpoints: list[str], rrd: Path | None, *, web: bool = False,
                  web_port: int | None = None, grpc_port: int | None = None,
                  viewer: bool = False, duration_s: float | None = None, stop=None,
                  on_url=None) -> DashboardStats:
    from gcs.ground import free_tcp_port, session

    if web:
        web_port = web_port or free_tcp_port(9090)
        grpc_port = grpc_port or free_tcp_port(9876)
    fl, url = open_fleet_log(cfg, rrd, live=True, web_port=web_port if web else None,
                             grpc_port=grpc_port, viewer=viewer)
    if url and on_url:
        on_url(url)
    zs = session(mode="client", connect=endpoints)
    d = Dashboard(cfg, zs, fl)
    try:
        d.run(stop or (lambda: False), duration_s)
    finally:
        d.close()
        zs.close()
    return d.stats
