"""`gcs dashboard`: the fleet live in Rerun, fed from Zenoh, and a `run.rrd` of every run.

Subscribes to the fleet's beacons, statuses, commands and acknowledgements (it never
publishes). The Zenoh callbacks only queue the raw payloads; every `1/rate_hz` s (2.5 Hz) a tick
decodes what arrived in one numpy pass (`agents.wire.decode_states`, every check of the
single-beacon decoder) and logs it in the layout of `gcs.fleetlog`:

* each drone's positions at their own beacon stamps (one `send_columns` per drone and tick;
  in a fleet of more than DRONES_EACH_TICK, per drone and DRONE_LOG_S);
* the time series (formation error, setpoints, h, h_p, neighbour data age, missed deadlines) on
  a `row_hz` (10 Hz: a display rate) grid of the beacons' own stamps — each drone's newest
  sample at or before the grid time — kept `HOLD_BACK_S` behind the newest beacon so a late
  datagram still counts;
  one `send_columns` per quantity and tick, all drones in it;
* the 3-D scene (safety ellipsoids, edges, formation slots) every SCENE_DT_S (5 rows a
  second), one call per tick for its rows, and the trails once a second;
* lifecycle transitions seen in the beacons, every command and acknowledgement, a fault's
  reason, and a drone whose beacons stop, as text log entries.

A garbled, impersonating, stale or replayed beacon is counted or dropped, never logged; a
silent drone keeps its last value in the rows and gets a log entry; the dashboard only listens,
so nothing it does can slow the fleet's control loops (it runs in its own process). What it
hears, and how each payload is checked: `gcs.dashboard_intake`.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from agents.bus.session import undeclare_all
from agents.config import FleetConfig
from agents.wire import Lifecycle, decode_states
from gcs.dashboard_intake import Intake, operator_key_of, shown_beacons_verifier
from gcs.fleetlog import TRAIL_S, FleetLog, open_fleet_log

HOLD_BACK_S = 0.05  # fleet rows stay this far behind the newest beacon: late datagrams count
SILENT_S = 1.0  # a drone without a beacon for this long gets a log entry
SCENE_DT_S = 0.2  # the 3-D scene (ellipsoids, edges, slots): at most 5 rows a second
TRAIL_STEP_S = 0.2  # a trail point every 0.2 s ...
TRAIL_LOG_S = 1.0  # ... and the trails logged once a second
# each drone's own positions (`world/drone/<id>`, every beacon stamp) go out in one call per
# drone at most this often in a fleet of more than DRONES_EACH_TICK: Rerun costs ~0.3 ms a
# call, and 100 drones at every tick took 37 % of the dashboard's CPU. The drones' calls are
# spread over the ticks; the 3-D scene shows where every drone is at each tick all the same.
DRONE_LOG_S = 1.0
DRONES_EACH_TICK = 20


@dataclass
class DashboardStats:
    beacons: int = 0
    garbled: int = 0
    unsealed: int = 0  # beacon payloads whose seal did not hold (agents/beaconseal.py)
    ticks: int = 0
    rows: int = 0
    lags: collections.deque | None = None  # per tick: logging time minus each beacon's stamp

    def lag_quantiles_ms(self) -> tuple[float, float]:
        if not self.lags:
            return float("nan"), float("nan")
        p50, p99 = np.percentile(np.concatenate(list(self.lags)), [50, 99]) * 1e3
        return float(p50), float(p99)


def _values(r: np.ndarray) -> tuple[np.ndarray, ...]:
    """The row quantities of a drone's beacon records: pos, qv, cmd (K,3); h, age in ms,
    missed deadlines (K,)."""
    age = r["neighbour_age_s"].astype(np.float64)
    return (r["pos_enu_m"].astype(np.float64), r["qv_enu_m"].astype(np.float64),
            r["cmd_enu_m_s"].astype(np.float64), r["h"].astype(np.float64),
            np.where(age >= 0, age * 1e3, np.nan), r["missed_deadlines"].astype(np.float64))


class Dashboard(Intake):
    """The logging side: what `Intake` queued, decoded and drawn once a tick."""

    def __init__(self, cfg: FleetConfig, zs: zenoh.Session, fl: FleetLog, *,
                 rate_hz: float = 2.5, row_hz: float = 10.0):
        self.cfg, self.fl = cfg, fl
        self.ids = cfg.ids
        self.operator_key = operator_key_of(cfg)  # commands it did not sign: said, not shown
        self.verifier = shown_beacons_verifier(cfg)  # beacons their agents did not seal: dropped
        self._unsealed_said = -np.inf
        self.refused, self._refused_said = 0, -np.inf
        self.index = {aid: k for k, aid in enumerate(self.ids)}
        self.n = len(self.ids)
        self.period, self.row_dt = 1.0 / rate_hz, 1.0 / row_hz
        self.stats = DashboardStats(lags=collections.deque(maxlen=600))
        self._lock = threading.Lock()
        self._pending: list = []
        self._events: list[tuple[float, str, str]] = []
        self._seen: collections.OrderedDict[tuple, None] = collections.OrderedDict()
        n = self.n
        self.id_array = np.array(self.ids, np.int64)
        self.stamp = np.full(n, -np.inf)  # each drone's newest beacon stamp
        self.buffer: list[list] = [[] for _ in range(n)]  # beacon records not yet behind a row
        # each drone's positions not yet logged, and when they are due (`_drone`)
        self.drone_buf: list[list] = [[] for _ in range(n)]
        self.drone_due = np.full(n, -np.inf)
        self.drone_log_s = DRONE_LOG_S if n > DRONES_EACH_TICK else 0.0
        self.last_scene = -np.inf
        self.last_trails = -np.inf
        # each drone's value at the last row: pos, qv, cmd (N,3); h, age (ms), missed (N,)
        self.last = [np.full((n, 3), np.nan), np.full((n, 3), np.nan), np.full((n, 3), np.nan),
                     np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)]
        self.lifecycle: dict[int, int] = {}
        self.reason: dict[int, str] = {}
        self.silent: set[int] = set()
        self.trail = [collections.deque() for _ in range(n)]
        self.t0: float | None = None
        # a mission: followed as the launcher follows it (amendments included), its step in the
        # log and its reference point in the scene
        self.mission = None
        self._amends: list[dict] = []
        self._answers: dict[str, bool] = {}  # command id -> an agent accepted it
        self._step: int | None = None
        self.next_row: float | None = None
        self._subs = self._subscribe(zs)

    # ---- the logging tick ----------------------------------------------------------------------
    def tick(self, now: float | None = None) -> None:
        now = time.time() if now is None else now
        with self._lock:
            pending, self._pending = self._pending, []
            events, self._events = self._events, []
        self.stats.ticks += 1
        rec, bad = decode_states([p for _, p in pending], [k for k, _ in pending])
        known = np.isin(rec["agent_id"], self.id_array)
        self.stats.garbled += bad + int((~known).sum())
        rec = rec[known]
        rec = rec[np.lexsort((rec["stamp_s"], rec["agent_id"]))]
        newest = None
        cuts = np.flatnonzero(np.diff(rec["agent_id"])) + 1
        for r in np.split(rec, cuts) if rec.size else []:
            aid = int(r["agent_id"][0])
            k = self.index[aid]
            r = r[r["stamp_s"] > self.stamp[k]]  # drop stale and replayed beacons
            if r.size == 0:
                continue
            keep = np.r_[True, np.diff(r["stamp_s"]) > 0]  # one sample per stamp
            r = r[keep]
            self.stamp[k] = r["stamp_s"][-1]
            newest = self.stamp[k] if newest is None else max(newest, self.stamp[k])
            self.stats.beacons += r.size
            self.stats.lags.append(now - r["stamp_s"])
            self.drone_buf[k].append((r["stamp_s"], r["pos_enu_m"]))
            life = r["lifecycle"]
            prev = self.lifecycle.get(aid)
            first = prev is not None and life[0] != prev
            changes = np.nonzero(np.r_[first, life[1:] != life[:-1]])[0]
            for c in changes:
                before = Lifecycle(life[c - 1] if c > 0 else prev).name
                events.append((float(r["stamp_s"][c]),
                               f"agent {aid}: {before} → {Lifecycle(life[c]).name}", "INFO"))
            self.lifecycle[aid] = int(life[-1])
            tr = self.trail[k]
            for t, p in zip(r["stamp_s"][::10], r["pos_enu_m"][::10], strict=True):
                if not tr or t - tr[-1][0] >= TRAIL_STEP_S:
                    tr.append((float(t), p.astype(np.float64)))
            self.buffer[k].append(r)
        for k in range(self.n):  # a silent drone's last positions go out too, when due
            if self.drone_buf[k] and now >= self.drone_due[k]:
                self._drone(k, now)
        if newest is not None:
            for tr in self.trail:
                while tr and tr[0][0] < newest - TRAIL_S:
                    tr.popleft()
            self._rows(newest - HOLD_BACK_S, now)
        for k, aid in enumerate(self.ids):
            quiet = bool(np.isfinite(self.stamp[k])) and now - self.stamp[k] > SILENT_S
            if quiet and aid not in self.silent:
                self.silent.add(aid)
                events.append((now, f"agent {aid}: no beacon for {SILENT_S:g} s", "WARN"))
            elif not quiet and aid in self.silent:
                self.silent.discard(aid)
                events.append((now, f"agent {aid}: beacons again", "INFO"))
        self._mission_tick(now, events)
        for stamp, text, level in sorted(events):
            self.fl.event(stamp, text, level)

    def _mission_tick(self, now: float, events: list) -> None:
        """The mission's step (an event when it changes), its offsets for the scene's slots,
        and its reference point c(t) (`gcs.mission_watch.MissionAgreement`)."""
        if self.cfg.mission is None or self.t0 is None:
            return
        from gcs.mission_watch import MissionAgreement

        if self.mission is None or self.mission.t0 != self.t0:
            self.mission, self._step = MissionAgreement(self.cfg, self.t0), None
        with self._lock:
            amends, self._amends = self._amends, []
        with self._lock:
            answers = dict(self._answers)
        self.mission.follow(amends, answers.get)
        plan, t = self.mission.plan, now - self.t0
        k = plan.index_at(t)
        st = plan.steps[k]
        self.fl.offsets = st.offsets
        if t >= 0.0 and k != self._step:
            self._step = k
            events.append((now, f"mission step {st.index + 1}/{len(plan.steps)}: {st.kind} "
                                f"({st.t1_s - st.t0_s:.1f} s)", "INFO"))
        self.fl.reference(now, plan.reference(max(t, 0.0))[0])

    def _rows(self, end: float, now: float) -> None:
        """Fleet rows on the `row_hz` grid up to `end`: each drone's newest sample at or before
        the row time (its last known value when it has none in between); the 3-D scene at the
        newest row, at most every `SCENE_DT_S`, with the trails every `TRAIL_LOG_S`."""
        if self.next_row is None:
            first = min((b[0]["stamp_s"][0] for b in self.buffer if b), default=None)
            if first is None:
                return
            self.next_row = float(np.ceil(first / self.row_dt) * self.row_dt)
        grid = np.arange(self.next_row, end + 1e-9, self.row_dt)
        if grid.size == 0:
            return
        m = grid.size
        cols = [np.repeat(c[None], m, 0) for c in self.last]  # pos, qv, cmd, h, age, missed
        for k, parts in enumerate(self.buffer):
            if not parts:
                continue
            r = np.concatenate(parts) if len(parts) > 1 else parts[0]
            j = np.searchsorted(r["stamp_s"], grid, side="right") - 1
            have = j >= 0
            if not have.any():
                self.buffer[k] = [r]
                continue
            vals = _values(r)
            for c, v in zip(cols, vals, strict=True):
                c[have, k] = v[j[have]]
            used = int(j[-1]) + 1
            for c, v in zip(self.last, vals, strict=True):
                c[k] = v[used - 1]
            self.buffer[k] = [r[used:]] if used < r.size else []
        pos, qv, cmd, h, age, missed = cols
        t_form = None if self.t0 is None else grid - self.t0
        self.fl.plot_rows(grid, qv, cmd, h, t_formation=t_form, age_ms=age, missed=missed)
        # the scene's rows on its own SCENE_DT_S spacing, all of this tick's in one call
        pick = []
        for r, t in enumerate(grid):
            if t - self.last_scene >= SCENE_DT_S - 1e-9:
                self.last_scene = float(t)
                pick.append(r)
        if pick:
            self.fl.scene_rows(grid[pick], pos[pick], qv[pick], h[pick])
        if now - self.last_trails >= TRAIL_LOG_S:
            self.last_trails = now
            self.fl.trails(float(grid[-1]), [np.array([p for _, p in tr]) for tr in self.trail])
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

    def _drone(self, k: int, now: float, final: bool = False) -> None:
        """Drone `k`'s positions kept since its last call, in one call once it is due (every
        tick in a small fleet; every `drone_log_s` on its own phase in a big one)."""
        buf = self.drone_buf[k]
        if not buf or not (final or self.drone_log_s == 0.0 or now >= self.drone_due[k]):
            return
        t = np.concatenate([b[0] for b in buf]) if len(buf) > 1 else buf[0][0]
        pos = np.concatenate([b[1] for b in buf]) if len(buf) > 1 else buf[0][1]
        self.fl.drone_samples(self.ids[k], t, pos)
        buf.clear()
        due, step = self.drone_due[k], self.drone_log_s
        if due == -np.inf:  # the first: this drone's phase
            self.drone_due[k] = now + step * (k + 1) / self.n
        elif step > 0.0:  # on its phase, after a stall too (not all drones at once then)
            self.drone_due[k] = due + step * (math.floor((now - due) / step) + 1)

    def close(self) -> None:
        undeclare_all(self._subs)
        try:
            for k in range(self.n):  # what each drone has not logged yet
                self._drone(k, time.time(), final=True)
        finally:
            self.fl.rec.flush()
            self.fl.rec.disconnect()  # closes the sinks: the .rrd gets its footer


def run_dashboard(cfg: FleetConfig, endpoints: list[str], rrd: Path | None, *, web: bool = False,
                  web_port: int | None = None, grpc_port: int | None = None,
                  viewer: bool = False, duration_s: float | None = None, stop=None,
                  on_url=None) -> DashboardStats:
    from gcs.ground import free_tcp_port, ground_tls, session

    tls = ground_tls(cfg, endpoints)  # before anything starts: a missing certificate is said
    if web:
        web_port = web_port or free_tcp_port(9090)
        grpc_port = grpc_port or free_tcp_port(9876)
    fl, url = open_fleet_log(cfg, rrd, live=True, web_port=web_port if web else None,
                             grpc_port=grpc_port, viewer=viewer)
    if url and on_url:
        on_url(url)
    zs = session(mode="client", connect=endpoints, namespace=cfg.bus.namespace, tls=tls)
    d = Dashboard(cfg, zs, fl)
    try:
        d.run(stop or (lambda: False), duration_s)
    finally:
        d.close()
        zs.close()
    return d.stats
