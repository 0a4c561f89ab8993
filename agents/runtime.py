"""The live agent: a fixed-rate loop that owns the agent's I/O and runs its lifecycle.

connect → healthy → (takeoff command) armed → takeoff → hold → (goto_start) goto start → ready
→ (start_formation at t0) formation → (hold | land | abort) hold / landing → landed.

Every period: read the vehicle (`VehicleLink.poll`), take fleet commands, advance the
lifecycle, command the vehicle, publish the beacon (and the status a few times a second). The
control law is `agents.control.controller.control_step` with N = 1, the same function the
offline simulator calls for the whole fleet.

Safety: a graph neighbour silent for longer than `bus.neighbour_timeout_s` stops the formation
motion (avoidance stays on) until it is heard again; a vehicle silent for longer than
`vehicles.vehicle_timeout_s` is no longer commanded (PX4's own offboard-loss failsafe takes
over) and the agent reports it; non-finite inputs give a zero command; the velocity limits and
the geofence of the config bound every command; on stop (SIGTERM/SIGINT) the vehicle is left
in `runtime.on_exit` (hold or land), never in OFFBOARD without setpoints.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.assemble import control_params, graph_adjacency, obstacle_shapes
from agents.config import FleetConfig
from agents.control.consensus import consensus_error
from agents.control.controller import ControllerState, control_step, latch_start
from agents.control.obstacles import ObstacleSet
from agents.control.tasks import Attention
from agents.ports import NeighbourBus, VehicleLink
from agents.wire import (
    FLAG_AVOIDING,
    FLAG_FORMATION_PAUSED,
    FLAG_VEHICLE_LOST,
    Lifecycle,
    StateBeacon,
)

log = logging.getLogger(__name__)
OFFBOARD_PRESTREAM_S = 1.2  # PX4 wants setpoints for > 1 s at > 2 Hz before OFFBOARD
LAND_CLEAR_TIMEOUT_S = 15.0  # side-step before landing for at most this long, then land anyway
LANDED_ON_GROUND = 1


@dataclass
class LoopStats:
    periods: int = 0
    missed_deadlines: int = 0
    compute_s: list[float] = field(default_factory=list)  # last 10,000 periods
    neighbour_age_s: list[float] = field(default_factory=list)


def _quantiles_ms(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    p50, p99 = np.percentile(np.asarray(values[-10_000:]) * 1e3, [50, 99])
    return {"p50": round(float(p50), 3), "p99": round(float(p99), 3)}


class AgentRuntime:
    def __init__(self, cfg: FleetConfig, agent_id: int, bus: NeighbourBus, link: VehicleLink):
        self.cfg, self.agent_id, self.bus, self.link = cfg, agent_id, bus, link
        self.index = cfg.index_of(agent_id)
        agent = cfg.agents[self.index]
        self.offset = np.array(agent.offset_enu_m, float)
        self.start = np.array(agent.start_enu_m, float)
        self.static = agent.static
        self.params = control_params(cfg)
        self.obstacles = ObstacleSet(obstacle_shapes(cfg))
        p = self.params
        self.attention = Attention(self.obstacles, p.security_m, p.semi_axes_m,
                                   p.agent_security, p.sensing_range_m)
        adj = graph_adjacency(cfg).tocsr()
        row = slice(adj.indptr[self.index], adj.indptr[self.index + 1])
        self.neighbours = [cfg.ids[j] for j in adj.indices[row]]
        self.weights = np.array(adj.data[row], float)
        self.key_of = {aid: self.obstacles.k + k for k, aid in enumerate(cfg.ids)}
        self.period = 1.0 / cfg.control.rate_hz
        self.state = Lifecycle.CONNECTING
        self.ctrl = ControllerState.initial(1)
        self.t0: float | None = None
        self.latched = False
        self.seq = 0
        self.flags = 0
        self.h = 0.0
        self.started_m = time.monotonic()
        self.entered_m = self.started_m
        self.prestream_since: float | None = None
        self.offboard_asked_m = -1e9
        self.last_status_m = 0.0
        self.reason = ""
        self.stats = LoopStats()
        self.last_u = np.zeros(3)
        self.sent_u: np.ndarray | None = None  # the setpoint sent in this period, if any
        self.nbr_age_s = -1.0  # the oldest neighbour datum used in this period
        self.was_offboard = False
        self.clearing_until: float | None = None  # landing: stepping aside until then
        # landing beside another drone: bodies apart by 0.3 m more than contact
        self.land_clearance_m = 2.0 * cfg.agents[self.index].body_radius_m + 0.3

    # ---- the loop -----------------------------------------------------------------------------
    def run(self, stop) -> int:
        """Run at control.rate_hz until `stop()`; then leave the vehicle safe. 0 ok, 1 fault."""
        nxt = time.monotonic()
        try:
            while not stop():
                t_start = time.monotonic()
                self.step()
                self._account(time.monotonic() - t_start)
                nxt += self.period
                slack = nxt - time.monotonic()
                if slack > 0:
                    time.sleep(slack)
                else:
                    self.stats.missed_deadlines += 1
                    nxt = time.monotonic()
        finally:
            self.leave_safe()
        return 1 if self.state is Lifecycle.FAULT else 0

    def _account(self, dt: float) -> None:
        self.stats.periods += 1
        for c in (self.stats.compute_s, self.stats.neighbour_age_s):
            if len(c) > 20_000:
                del c[: len(c) - 10_000]
        self.stats.compute_s.append(dt)

    def step(self) -> None:
        now_m, now_w = time.monotonic(), time.time()
        tel = self.link.poll()
        for cmd in self.bus.take_commands():
            self._on_command(cmd, now_w)
        vehicle_fresh = tel.connected and now_m - tel.last_position_s < \
            self.cfg.vehicles.vehicle_timeout_s
        if self.state not in (Lifecycle.CONNECTING, Lifecycle.LANDED, Lifecycle.FAULT) and \
                not vehicle_fresh:
            self._fault("vehicle silent: no telemetry for "
                        f"{self.cfg.vehicles.vehicle_timeout_s:g} s; no longer commanding it")
            self.flags |= FLAG_VEHICLE_LOST
        self.sent_u, self.nbr_age_s = None, -1.0
        self._lifecycle(tel, now_m, now_w)
        if tel.last_position_s > 0 and np.all(np.isfinite(tel.pos_enu_m)):
            self.seq += 1
            self.bus.publish_state(StateBeacon(
                self.agent_id, self.seq, now_w, self.state, tel.pos_enu_m, tel.vel_enu_m_s,
                tel.pos_enu_m + self.offset, self.flags,
                self.sent_u if self.sent_u is not None else np.zeros(3),
                self.h if self.state is Lifecycle.FORMATION else 0.0, self.nbr_age_s,
                self.stats.missed_deadlines))
        if now_m - self.last_status_m >= 1.0 / self.cfg.bus.status_hz:
            self.last_status_m = now_m
            self.bus.publish_status(self.status(tel, now_m))

    # ---- commands -------------------------------------------------------------------------------
    def _on_command(self, cmd: dict[str, Any], now_w: float) -> None:
        targets = cmd.get("agents")
        if targets is not None and self.agent_id not in targets:
            return
        name = cmd.get("cmd")
        ok, why = True, ""
        s = self.state
        if name == "takeoff":
            if s is Lifecycle.HEALTHY:
                self._enter(Lifecycle.ARMED)
                self.link.arm()
            elif s not in (Lifecycle.ARMED, Lifecycle.TAKEOFF, Lifecycle.HOLD):
                ok, why = False, f"cannot take off from {s.name}"
        elif name == "goto_start":
            if s in (Lifecycle.HOLD, Lifecycle.READY, Lifecycle.GOTO_START):
                if s is Lifecycle.HOLD:
                    self.was_offboard = False
                self._enter(Lifecycle.GOTO_START)
            else:
                ok, why = False, f"cannot go to start from {s.name}"
        elif name == "start_formation":
            t0 = cmd.get("t0")
            if s is not Lifecycle.READY:
                ok, why = False, f"not ready (state {s.name})"
            elif not isinstance(t0, int | float) or not math.isfinite(t0):
                ok, why = False, "start_formation needs a finite t0 (wall-clock seconds)"
            else:
                self.t0, self.latched = float(t0), False
                self.ctrl = ControllerState.initial(1)
                self._enter(Lifecycle.FORMATION)
        elif name == "hold":
            if s in (Lifecycle.FORMATION, Lifecycle.READY, Lifecycle.GOTO_START,
                     Lifecycle.TAKEOFF, Lifecycle.HOLD):
                self.link.hold()
                self.was_offboard = False
                self._enter(Lifecycle.HOLD)
            else:
                ok, why = False, f"cannot hold from {s.name}"
        elif name in ("land", "abort"):
            if s in (Lifecycle.CONNECTING, Lifecycle.HEALTHY, Lifecycle.LANDED):
                ok, why = (s is not Lifecycle.CONNECTING), "on the ground"
            elif name == "land" and s in (Lifecycle.GOTO_START, Lifecycle.READY,
                                          Lifecycle.FORMATION) and self.was_offboard:
                # still in OFFBOARD: first step aside from any drone below (see _clear_below)
                self.clearing_until = time.monotonic() + LAND_CLEAR_TIMEOUT_S
                self._enter(Lifecycle.LANDING)
            else:
                self._land_now()
        else:
            ok, why = False, f"unknown command {name!r}"
        self.bus.publish_ack({"agent": self.agent_id, "cmd": name, "id": cmd.get("id"),
                              "ok": ok, "reason": why, "state": self.state.name})
        (log.info if ok else log.warning)("command %s: %s %s", name, "ok" if ok else "refused",
                                          why)

    def _enter(self, s: Lifecycle) -> None:
        if s is not self.state:
            log.info("agent %d: %s -> %s", self.agent_id, self.state.name, s.name)
            self.state, self.entered_m = s, time.monotonic()
            if s is Lifecycle.GOTO_START:
                self.prestream_since = None

    def _fault(self, why: str) -> None:
        if self.state is not Lifecycle.FAULT:
            log.error("agent %d: %s", self.agent_id, why)
            self.reason = why
            self._enter(Lifecycle.FAULT)

    # ---- the lifecycle --------------------------------------------------------------------------
    def _lifecycle(self, tel, now_m: float, now_w: float) -> None:
        s, v = self.state, self.cfg.vehicles
        in_state = now_m - self.entered_m
        if s is Lifecycle.CONNECTING:
            if tel.connected and tel.armable and tel.home_set and tel.last_position_s > 0:
                self._enter(Lifecycle.HEALTHY)
            elif now_m - self.started_m > v.health_timeout_s:
                self._fault(f"vehicle not healthy after {v.health_timeout_s:g} s "
                            f"(connected={tel.connected}, armable={tel.armable}, "
                            f"home={tel.home_set})")
        elif s is Lifecycle.ARMED:
            if tel.armed:
                self.link.takeoff(max(1.0, float(self.start[2])))  # fleet-ENU altitude
                self._enter(Lifecycle.TAKEOFF)
            elif in_state > 5.0:
                self._fault(f"arming refused (result {self.link.results.get('arm')})")
        elif s is Lifecycle.TAKEOFF:
            up = tel.pos_enu_m[2] >= max(1.0, float(self.start[2])) - 0.35
            if up and tel.mode == "AUTO.LOITER":
                self._enter(Lifecycle.HOLD)
            elif in_state > 60.0:
                self._fault("takeoff did not complete in 60 s")
        elif s in (Lifecycle.GOTO_START, Lifecycle.READY, Lifecycle.FORMATION) and \
                self.was_offboard and tel.mode != "OFFBOARD":
            # PX4 left OFFBOARD by itself (a failsafe) or someone took over: never fight it
            self._fault(f"vehicle left OFFBOARD (now {tel.mode}); no longer commanding it")
        elif s in (Lifecycle.GOTO_START, Lifecycle.READY):
            u = self._goto(tel.pos_enu_m, self.start)
            self._stream(u, tel, now_m)
            if s is Lifecycle.GOTO_START and tel.mode == "OFFBOARD" and \
                    np.linalg.norm(self.start - tel.pos_enu_m) < self.cfg.runtime.start_tolerance_m:
                self._enter(Lifecycle.READY)
        elif s is Lifecycle.FORMATION:
            if self.t0 is not None and now_w < self.t0:
                u = self._goto(tel.pos_enu_m, self.start)  # hold the start until t0
            else:
                u = self._formation(tel, now_m, now_w)
            self._stream(u, tel, now_m)
        elif s is Lifecycle.LANDING:
            if self.clearing_until is not None:
                self._clear_below(tel, now_m)
            elif not tel.armed and tel.landed_state == LANDED_ON_GROUND:
                self._enter(Lifecycle.LANDED)

    def _land_now(self) -> None:
        self.clearing_until = None
        self.link.land()
        self.was_offboard = False
        self._enter(Lifecycle.LANDING)

    def _clear_below(self, tel, now_m: float) -> None:
        """Before landing out of a formation: PX4 lands straight down, so a drone above another
        (a stacked formation) would land on it. While any other drone, flying or landed, is
        lower and within `land_clearance_m` (bodies 0.3 m apart) horizontally, move away from
        it (horizontally, at the goto speed, in OFFBOARD) and land once clear; land anyway
        after LAND_CLEAR_TIMEOUT_S or if the vehicle leaves OFFBOARD."""
        pos = tel.pos_enu_m
        if tel.mode != "OFFBOARD" or not np.all(np.isfinite(pos)):
            self._land_now()
            return
        r = self.land_clearance_m
        push = np.zeros(2)
        for aid, (b, rx) in self.bus.latest().items():
            if aid == self.agent_id or now_m - rx > self.cfg.bus.neighbour_timeout_s:
                continue
            d = pos[:2] - b.pos_enu_m[:2]
            dist = float(np.hypot(*d))
            if b.pos_enu_m[2] < pos[2] and dist < r:
                if dist < 1e-3:  # right above: a direction of its own, by id
                    ang = 2.399963 * self.agent_id  # the golden angle
                    d, dist = np.array([math.cos(ang), math.sin(ang)]), 1.0
                push += d / dist * (r - dist)
        if not push.any():
            log.info("agent %d: clear of the drones below: landing", self.agent_id)
            self._land_now()
            return
        if time.monotonic() > self.clearing_until:
            log.warning("agent %d: could not clear the drones below in %g s: landing anyway",
                        self.agent_id, LAND_CLEAR_TIMEOUT_S)
            self._land_now()
            return
        step = push / np.hypot(*push) * max(float(np.hypot(*push)), 0.3)  # ≥ 0.3 m per second
        u = np.array([*step, 0.0])
        lim = self.cfg.runtime.goto_speed_m_s
        speed = float(np.linalg.norm(u))
        self._stream(u * (lim / speed) if speed > lim else u, tel, now_m)

    def _stream(self, u: np.ndarray, tel, now_m: float) -> None:
        """Send a setpoint; enter OFFBOARD once they have streamed long enough."""
        u = self._fence(np.where(np.isfinite(u), u, 0.0), tel.pos_enu_m)
        self.last_u = self.sent_u = u
        self.link.send_velocity_enu(u)
        if tel.mode == "OFFBOARD":
            self.was_offboard = True
        else:
            if self.prestream_since is None:
                self.prestream_since = now_m
            elif now_m - self.prestream_since > OFFBOARD_PRESTREAM_S and \
                    now_m - self.offboard_asked_m >= 1.0:
                self.offboard_asked_m = now_m  # ask, and ask again once a second
                self.link.start_offboard()

    def _goto(self, pos: np.ndarray, target: np.ndarray) -> np.ndarray:
        d = target - pos
        u = 1.0 * d
        speed = float(np.linalg.norm(u))
        lim = self.cfg.runtime.goto_speed_m_s
        return u * (lim / speed) if speed > lim else u

    def _fence(self, u: np.ndarray, pos: np.ndarray) -> np.ndarray:
        g = self.cfg.runtime.geofence
        if g is None or not np.all(np.isfinite(pos)):
            return u
        lo, hi = np.array(g.min_enu_m), np.array(g.max_enu_m)
        out = u.copy()
        out = np.where((pos <= lo) & (out < 0), 0.0, out)  # at or beyond a face: no further
        out = np.where((pos >= hi) & (out > 0), 0.0, out)
        back = np.clip(pos, lo, hi) - pos  # outside: come back in
        return np.where(np.abs(back) > 0, np.sign(back) * self.cfg.runtime.goto_speed_m_s, out)

    def _formation(self, tel, now_m: float, now_w: float) -> np.ndarray:
        t = now_w - (self.t0 or now_w)
        latest = self.bus.latest()
        timeout = self.cfg.bus.neighbour_timeout_s
        qv_n, w, silent = [], [], []
        for j, wj in zip(self.neighbours, self.weights, strict=True):
            got = latest.get(j)
            if got is None or now_m - got[1] > timeout:
                silent.append(j)
                continue
            self.stats.neighbour_age_s.append(now_m - got[1])
            self.nbr_age_s = max(self.nbr_age_s, now_m - got[1])
            qv_n.append(got[0].qv_enu_m)
            w.append(wj)
        paused = bool(silent)
        if paused and not self.flags & FLAG_FORMATION_PAUSED:
            log.warning("agent %d: neighbour(s) %s silent: formation paused", self.agent_id,
                        silent)
        elif not paused and self.flags & FLAG_FORMATION_PAUSED:
            log.info("agent %d: neighbours back: formation resumed", self.agent_id)
        self.flags = (self.flags | FLAG_FORMATION_PAUSED) if paused else \
            (self.flags & ~FLAG_FORMATION_PAUSED)
        pos = tel.pos_enu_m[None, :]
        qv = pos + self.offset
        nb = np.array(qv_n, float).reshape(1, -1, 3) if qv_n else np.zeros((1, 1, 3))
        wt = np.array(w, float).reshape(1, -1) if w else np.zeros((1, 1))
        if not self.latched and not paused:
            self.ctrl = latch_start(self.ctrl, consensus_error(qv, nb, wt))
            self.latched = True
        ahead = self.params.lookahead_s  # obstacles judged where everyone will be (0: now)
        others = [(aid, b.pos_enu_m + ahead * b.vel_enu_m_s) for aid, (b, rx) in latest.items()
                  if now_m - rx <= timeout and aid != self.agent_id]
        if others:
            op = np.array([p for _, p in others], float)[None]
            ok = np.ones((1, len(others)), bool)
            keys = np.array([[self.key_of.get(a, -2) for a, _ in others]], np.int64)
        else:
            op, ok, keys = np.zeros((1, 0, 3)), np.zeros((1, 0), bool), np.zeros((1, 0), int)
        p = self.params
        seen = pos + ahead * tel.vel_enu_m_s[None, :] if ahead > 0.0 else pos
        chosen = self.attention.attend(seen, op, ok, keys,
                                       np.array([self.key_of[self.agent_id]]))
        gate = np.array([0.0 if (paused or self.static) else 1.0])
        self.ctrl, out = control_step(p, self.ctrl, t, qv, nb, wt, chosen, gate)
        self.h = float(out.h[0])
        self.flags = (self.flags | FLAG_AVOIDING) if self.h > 0 else (self.flags & ~FLAG_AVOIDING)
        return out.u[0]

    # ---- status and exit ------------------------------------------------------------------------
    def status(self, tel, now_m: float) -> dict[str, Any]:
        latest = self.bus.latest()
        ages = {str(j): (round(now_m - latest[j][1], 3) if j in latest else None)
                for j in self.neighbours}
        return {
            "agent": self.agent_id, "state": self.state.name, "mode": tel.mode,
            "armed": tel.armed, "pos_enu_m": [float(x) for x in np.nan_to_num(tel.pos_enu_m)],
            "vel_enu_m_s": [float(x) for x in np.nan_to_num(tel.vel_enu_m_s)],
            "cmd_enu_m_s": [float(x) for x in self.last_u], "h": self.h,
            "neighbour_age_s": ages, "paused": bool(self.flags & FLAG_FORMATION_PAUSED),
            "vehicle_lost": bool(self.flags & FLAG_VEHICLE_LOST), "reason": self.reason,
            "t_s": (time.time() - self.t0) if self.t0 else None,
            "missed_deadlines": self.stats.missed_deadlines, "periods": self.stats.periods,
            "compute_ms": _quantiles_ms(self.stats.compute_s),
            "neighbour_age_ms": _quantiles_ms(self.stats.neighbour_age_s),
            "bus": vars(self.bus.stats),
        }

    def leave_safe(self) -> None:
        """Hand the vehicle back in a safe mode: never OFFBOARD without setpoints."""
        tel = self.link.poll()
        if not tel.connected or not tel.armed:
            return
        action = self.cfg.runtime.on_exit
        if self.state is Lifecycle.LANDING:
            action = "land"
        log.info("agent %d: stopping; leaving the vehicle in %s", self.agent_id, action)
        deadline = time.monotonic() + 2.0
        sent = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() - sent > 0.5:
                (self.link.land if action == "land" else self.link.hold)()
                sent = time.monotonic()
            tel = self.link.poll()
            if tel.mode != "OFFBOARD" and (action == "hold" or tel.mode == "AUTO.LAND"):
                break
            time.sleep(0.02)
