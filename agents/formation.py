"""The formation controller of one agent host's period, batched, and its safe degradation.

`formation_inputs` gathers an agent's inputs for the period (`FormationInputs`: its virtual
position, its usable neighbours, every other agent as an obstacle, its gain factor, with the
bookkeeping of pauses and degradation on the `AgentRuntime`); `solve_formation` runs the
seed's controller for all of them in one `control_step` call — the cost of 7 rows is about
that of 1 — and hands each agent its command. `degrade_scale` is the gain factor that keeps
the loop's delay margin when data or the loop run late.
"""

from __future__ import annotations

import logging
import math
from dataclasses import replace
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from agents.control.consensus import (  # noqa: F401  (CARRY_MAX_S, carried: theirs)
    CARRY_MAX_S,
    carried,
    carried_beacons,
    consensus_error,
)
from agents.control.controller import control_step, latch_start, stack_states
from agents.control.freeze import freeze_safe
from agents.control.tracking import detour_weights
from agents.mission_inputs import mission_latch, mission_neighbours
from agents.wire import FLAG_DEGRADED, FLAG_FORMATION_PAUSED, Lifecycle

if TYPE_CHECKING:
    from agents.runtime import AgentRuntime

log = logging.getLogger(__name__)
SILENT_DRIFT_S = 1.0  # a silent agent's last velocity is carried on this long, then it stops
# the degraded flag's hysteresis (formation gain factor below ON sets it, above OFF clears it)
# and how often the slow-down is said in the log
DEGRADED_ON, DEGRADED_OFF, DEGRADED_LOG_S = 0.75, 0.9, 5.0

# The delay margin of the formation loop (see `degrade_scale`): the vehicle's own lag on a
# velocity command (PX4's fitted response: 10 % of a step at about 0.26 s, then a rise with
# τ ≈ 0.5 s, docs/px4-response.md; 0.3 s is the delay the live gains were tuned with) plus
# two control periods is the delay the gains were chosen for.
VEHICLE_LAG_S = 0.3


# a beacon carries its vehicle's position on to its stamp if the position is at most this many
# control periods old (the stream's own rate and jitter); older, it goes stamped as sampled
OWN_CARRY_PERIODS = 1.5


def degrade_scale(data_age_s: float, loop_dt_s: float, period_s: float) -> float:
    """The factor on the formation gain that keeps the loop's delay margin.

    The consensus loop k_f·L closes through the vehicle's lag, the age of the data it uses
    and the time between control periods; its margin is set by the gain times that total
    delay (k_f·λ_max·τ). The gains were chosen for τ_nom = VEHICLE_LAG_S + 2 periods; when
    data age and loop lateness make the delay τ larger, the gain is scaled by τ_nom/τ, so
    k·τ — the margin — stays what it was. 1 at nominal timing, less when late, never more."""
    nominal = VEHICLE_LAG_S + 2.0 * period_s
    delay = VEHICLE_LAG_S + max(data_age_s, 0.0) + max(loop_dt_s, period_s)
    return min(1.0, nominal / delay)


# Data about the other agents up to this old is what avoidance is sized for (its look-ahead and
# security distances absorb it); beyond it, `age_speed_cap` slows the agent.
NOMINAL_DATA_AGE_S = 0.1
HELD_AFTER_S = 3.0  # an agent silent this long has a vehicle that holds (`stale_excess_age`)


def avoidance_margin(cfg) -> float:
    """The room (m) between where avoidance of another agent starts (its ellipsoid's security
    boundary, along the shortest semi-axis) and contact (two bodies' radii), halved: what
    the position error of stale data may eat before avoidance acts too late."""
    e = cfg.control.agent_ellipsoid
    start = min(e.a_m, e.b_m, e.c_m) * (1.0 + e.security ** 2) ** 0.5
    contact = 2.0 * max(a.body_radius_m for a in cfg.agents)
    return max(0.05, 0.5 * (start - contact))


def speed_bound_of(params) -> float:
    """The fastest any command of these controller params can be (m/s): its velocity limits
    horizontally, PX4's own 12 m/s (MPC_XY_VEL_MAX's most) if none is set."""
    along = params.limits.speed_bound(np.array([[1.0, 0.0, 0.0]]))
    return float(min(along[0], 12.0))


def age_speed_cap(excess_age_s, margin_m: float):
    """The speed (m/s) that keeps stale data safe. Another agent's data `a` old, carried on by
    its old velocity, is off by at most the change of its velocity over `a`; when both agents
    fly no faster than v that is 2·v·a, and `margin_m` of error is what avoidance can absorb:
    v = margin / (2·a), for the age beyond NOMINAL_DATA_AGE_S. No cap (inf) at nominal age.
    Unlike `degrade_scale` it holds the avoidance motion too: safety that does not rest on
    the data being fresh."""
    a = np.maximum(np.asarray(excess_age_s, float), 0.0)
    with np.errstate(divide="ignore"):
        return np.where(a > 0.0, margin_m / (2.0 * a), np.inf)


def stale_excess_age(pos: np.ndarray, others: np.ndarray, ages: np.ndarray,
                     sensing_range_m: float, speed_bound_m_s: float,
                     drift_s: float = 1.0, held_after_s: float = HELD_AFTER_S) -> np.ndarray:
    """Per agent, the age beyond NOMINAL_DATA_AGE_S of the stalest datum about another agent
    that could be within sensing range: pos (N,3), others (N,M,3) where each agent believes
    the others are, ages (N,M) s. An agent believed farther may be nearer by what two vehicles
    cover in that time (2·speed_bound·age). A silent agent counts `drift_s` old at most (its
    velocity is carried on that long, then it is taken to hold), and not at all once silent
    for `held_after_s`: its vehicle then holds (the offboard-loss failsafe the agents set,
    then braking), so what is known of it no longer ages. With the failsafe left as the
    vehicle's own (`offboard_loss: keep`: PX4's RTL climbs and flies home) it never stops
    counting."""
    if others.shape[1] == 0:
        return np.zeros(pos.shape[0])
    live = np.isfinite(ages) & (ages <= held_after_s)
    a = np.where(live, np.minimum(ages, drift_s), 0.0)
    d = np.linalg.norm(others - pos[:, None, :], axis=2)
    near = live & (d < sensing_range_m + 2.0 * speed_bound_m_s * a)
    return np.where(near, a - NOMINAL_DATA_AGE_S, 0.0).max(axis=1, initial=0.0).clip(0.0)


class StaleGuard(NamedTuple):
    """`age_speed_cap` for a fleet's config, stepped for many agents at once: the age is held
    at its peak and comes down at most 1 s per second of time, so that the cap drops as soon
    as data goes stale and comes back smoothly, not on every fresh datagram."""

    margin_m: float
    speed_bound_m_s: float
    sensing_range_m: float
    drift_s: float
    held_after_s: float

    @classmethod
    def of(cls, cfg, params, drift_s: float) -> StaleGuard:
        held = math.inf if cfg.vehicles.offboard_loss == "keep" else HELD_AFTER_S
        return cls(avoidance_margin(cfg), speed_bound_of(params), params.sensing_range_m,
                   drift_s, held)

    def step(self, pos: np.ndarray, others: np.ndarray, ages: np.ndarray, held: np.ndarray,
             dt_s) -> tuple[np.ndarray, np.ndarray]:
        """(the held excess ages (N,), the speed caps (N,)) from pos (N,3), others (N,M,3),
        ages (N,M) (inf: no agent) and the previous held ages (N,) `dt_s` ago."""
        held = held - np.maximum(dt_s, 0.0)
        # the common case, every datum about the others fresh: nothing beyond the nominal age
        stale = (ages > NOMINAL_DATA_AGE_S) & (ages <= self.held_after_s) & np.isfinite(ages)
        if stale.any():
            held = np.maximum(held, stale_excess_age(
                pos, others, ages, self.sensing_range_m, self.speed_bound_m_s, self.drift_s,
                self.held_after_s))
        else:
            held = np.maximum(held, 0.0)
        if not held.any():
            return held, np.full(held.shape, np.inf)
        return held, age_speed_cap(held, self.margin_m)


class FormationInputs(NamedTuple):
    """One agent's controller inputs for one period (fleet ENU, m, m/s)."""

    t0: float  # the formation start, wall clock s
    t_s: float  # seconds since t0
    qv: np.ndarray  # (3,) own virtual position q + v
    nbrs: np.ndarray  # (K,3) the usable neighbours' virtual positions
    weights: np.ndarray  # (K,)
    seen: np.ndarray  # (3,) own position as avoidance judges it
    snap: tuple  # the bus's `snapshot` (ids, pos, vel, sampled) of every agent heard
    now_m: float  # monotonic s: when the period read it (the others' ages are from it)
    agent_id: int
    key_of: dict  # agent id -> attention key (the host's shared map)
    lookahead_s: float
    self_key: int
    gate: float  # formation gain factor: 0 paused, else `degrade_scale`
    pos: np.ndarray  # (3,) own position, for `StaleGuard`
    loop_dt: float  # s since the agent's last period
    vel: np.ndarray  # (3,) own velocity as the vehicle reports it (the barriers' lag margin)

    def _row(self) -> tuple:
        op, ok, keys, ages, ov = others_batch(self.snap, np.array([self.now_m]),
                                              np.array([self.agent_id]), self.key_of,
                                              self.lookahead_s)
        k = ok[0]
        return op[0][k], keys[0][k], ages[0][k], ov[0][k]

    # each other agent, as `solve_formation` reads it for this row (`others_batch`)
    @property
    def others(self) -> np.ndarray:  # (M,3) every other agent, as obstacles
        return self._row()[0]

    @property
    def other_keys(self) -> np.ndarray:  # (M,)
        return self._row()[1]

    @property
    def other_ages(self) -> np.ndarray:  # (M,) s, the age of each of `others`' data
        return self._row()[2]

    @property
    def other_vel(self) -> np.ndarray:  # (M,3) their velocities as beacons carry them (0 silent)
        return self._row()[3]


_GROUP_PARAMS: dict[tuple, Any] = {}


def _group_params(group: list[AgentRuntime]):
    """The controller's parameters for one batched call: the first agent's, with each row's
    own tracking response where the agents fly different ones (identified at take-off)."""
    lead = group[0].params
    if lead.tracking is None:
        return lead
    rows = tuple(a.params.tracking.response for a in group)
    if all(r == lead.tracking.response for r in rows):
        return lead
    key = (id(lead), rows)
    got = _GROUP_PARAMS.get(key)
    if got is None or got[0] is not lead:  # (an id is only unique among live objects)
        if len(_GROUP_PARAMS) > 32:
            _GROUP_PARAMS.clear()
        got = _GROUP_PARAMS[key] = (lead, replace(lead, tracking=replace(
            lead.tracking, row_responses=rows)))
    return got[1]


def solve_formation(agents: list[AgentRuntime]) -> None:
    """The formation command of every agent with `pending` inputs, in one batched
    `control_step` per common t0 (an agent host steps all its agents at once: the controller
    costs about as much for 7 rows as for 1). Each agent's `complete` sends its command."""
    groups: dict[float, list[AgentRuntime]] = {}
    for a in agents:
        if a.pending is not None:
            # (one batched call per mission flown: a host's agents apply an amendment in the
            # same period but for a command copy that reached one later)
            groups.setdefault((a.pending.t0, a.mission_digest), []).append(a)
    for group in groups.values():
        ins = [a.pending for a in group]
        n = len(group)
        k = max(1, max(len(i.weights) for i in ins))
        nb, wt = np.zeros((n, k, 3)), np.zeros((n, k))
        for r, i in enumerate(ins):
            nb[r, :len(i.weights)], wt[r, :len(i.weights)] = i.nbrs, i.weights
        op, ok, keys, ages, ov = _others_of(ins)
        qv = np.array([i.qv for i in ins])
        seen = np.array([i.seen for i in ins])
        lead = group[0]
        lag = (np.array([i.vel for i in ins]), ov) if lead.params.barrier_lag_s > 0.0 else ()
        chosen = lead.attention.attend(seen, op, ok, keys,
                                       np.array([i.self_key for i in ins], np.int64), *lag)
        gate = np.array([i.gate for i in ins])
        # stale data about others caps the speed (StaleGuard)
        held, cap = lead.stale_guard.step(
            np.array([i.pos for i in ins]), op, ages, np.array([a.age_held for a in group]),
            np.array([i.loop_dt for i in ins]))
        for a, hr, cr in zip(group, held.tolist(), cap.tolist(), strict=True):
            a.age_held, a.speed_cap = hr, cr
        if not np.isfinite(cap).any():
            cap = None
        t = ins[0].t_s  # the period's time (the group's agents read it within a period)
        # the batched state of the last period as it is, while every agent's state is still
        # its row of it, in order (no stacking and splitting of 7 one-row states per period)
        rows = [a._ctrl_row for a in group]
        last = rows[0][0] if rows[0] is not None else None
        if n > 1 and last is not None and last.e_v0.shape[0] == n and all(
                r is not None and r[0] is last and r[1] == k for k, r in enumerate(rows)):
            state0 = last
        else:
            state0 = stack_states([a.ctrl for a in group])
        state, out = control_step(_group_params(group), state0, t, qv, nb, wt, chosen, gate,
                                  speed_cap=cap)
        u_all = out.u
        hold = lead.cfg.runtime.freeze_safe_s
        if hold > 0.0:  # safe to be frozen with (agents.control.freeze)
            pos = np.array([i.pos for i in ins])
            radii = np.array([a.body_radius for a in group])
            u_all = freeze_safe(u_all, pos, hold, radii, lead.obstacles,
                                np.where(ok[..., None], op, np.nan), lead.max_body_radius)
        for k, (a, u, h) in enumerate(zip(group, u_all, out.h, strict=True)):
            if n > 1:
                a.set_ctrl_row(state, k)
            else:
                a.ctrl = state
            a.complete(u, float(h))


def detour_share(t_s: float, tf_s: float) -> np.ndarray:
    """ψ_k(t/t_f) (K,): how much of each window's row of its planned detour b (K,3) an agent
    of the pinned law is off its straight path at t (the live agents and `gcs sim` alike)."""
    return detour_weights(t_s / tf_s)[0]


def detour_at(detours: dict[int, np.ndarray] | None, agent_id: int, t_s: float,
              tf_s: float) -> np.ndarray | float:
    """Σ_k ψ_k(t/t_f) b_k of an agent's planned detour (`agents.assemble.pinned_detours`),
    which the pinned law takes its virtual position less (`ControlParams.pin_m`); 0 without
    one."""
    if detours is None:
        return 0.0
    return detour_share(t_s, tf_s) @ detours[agent_id]


def formation_inputs(a: AgentRuntime, tel, now_m: float, now_w: float
                     ) -> FormationInputs:
    """This period's controller inputs (the bookkeeping of neighbours, pause and
    degradation done here; the controller itself runs in `solve_formation`)."""
    t = now_w - (a.t0 or now_w)
    latest = a.bus.latest()
    timeout = a.cfg.bus.neighbour_timeout_s
    oldest = max(0.0, now_m - tel.last_position_s)  # our own position's age counts too
    plan = a.params.mission
    if plan is not None:  # the mission's offsets; lost neighbours repaired around
        step = plan.index_at(t)
        qv_n, w, held, oldest_n, paused = mission_neighbours(a, plan, step, latest, now_m,
                                                             timeout)
        oldest = max(oldest, oldest_n)
    else:
        used, w, held = [], [], []
        for j, wj in zip(a.neighbours, a.weights, strict=True):
            got = latest.get(j)
            if got is None or now_m - got[1] > timeout or \
                    got[0].lifecycle is not Lifecycle.FORMATION:
                held.append(j)  # silent, or not flying the formation (fault, hold, landing)
                continue
            age = now_m - got[1]
            a.stats.neighbour_age_s.append(age)
            a.nbr_age_s = max(a.nbr_age_s, age)
            oldest = max(oldest, age)
            used.append((j, got[0], age))
            w.append(wj)
        qv_n = carried_beacons(used, "qv_enu_m")
        if used and a.detours is not None:
            qv_n -= np.array([detour_at(a.detours, j, t, a.params.tf_s) for j, _, _ in used])
        paused = bool(held)
    if paused and held != a.paused_by:
        log.warning("agent %d: neighbour(s) %s silent or not in formation: formation "
                    "paused", a.agent_id, held)
    elif not paused and a.flags & FLAG_FORMATION_PAUSED:
        log.info("agent %d: neighbours back: formation resumed", a.agent_id)
    a.paused_by = held
    a.flags = (a.flags | FLAG_FORMATION_PAUSED) if paused else \
        (a.flags & ~FLAG_FORMATION_PAUSED)
    a.scale = degrade_scale(oldest, a.loop_dt, a.period)
    pos = tel.pos_enu_m[None, :]
    capped = a.speed_cap < a.stale_guard.speed_bound_m_s  # as of the last period
    # the flag (overload seen) with hysteresis: set below DEGRADED_ON, cleared above
    # DEGRADED_OFF; said in the log at most every DEGRADED_LOG_S
    if (a.scale < DEGRADED_ON or capped) and not a.flags & FLAG_DEGRADED:
        a.flags |= FLAG_DEGRADED
        a.degraded_count += 1
        if now_m - a.degraded_logged_m >= DEGRADED_LOG_S:
            a.degraded_logged_m = now_m
            log.warning("agent %d: data %.0f ms old, loop period %.0f ms: formation slowed "
                        "to %.0f %%, speed cap %s (%d times so far)",
                        a.agent_id, oldest * 1e3, a.loop_dt * 1e3, a.scale * 100,
                        f"{a.speed_cap:.2f} m/s" if capped else "none",
                        a.degraded_count)
    elif a.scale > DEGRADED_OFF and not capped:
        a.flags &= ~FLAG_DEGRADED
    qv = carried(pos, tel.vel_enu_m_s, now_m - tel.last_position_s) + a.offset - \
        detour_at(a.detours, a.agent_id, t, a.params.tf_s)
    nb = qv_n.reshape(1, -1, 3) if len(qv_n) else np.zeros((1, 1, 3))
    wt = np.array(w, float).reshape(1, -1) if w else np.zeros((1, 1))
    if plan is not None:
        mission_latch(a, plan, step, t, qv, nb, wt, paused)
    elif a.tracking is not None:
        a.tracking.latch(t)  # its reference, once agreed (it holds until then)
    elif not a.latched and not paused:
        a.ctrl = latch_start(a.ctrl, consensus_error(qv, nb, wt), qv, None if
                                a.detours is None else a.detours[a.agent_id])
        a.latched = True
    return FormationInputs(a.t0 or now_w, t, qv[0], nb[0], wt[0],
                           _seen_self(a, tel, now_m), a.bus.snapshot(), now_m, a.agent_id,
                           a.key_of, a.params.lookahead_s, a.key_of[a.agent_id],
                           0.0 if (paused or a.static) else a.scale,
                           tel.pos_enu_m, a.loop_dt, tel.vel_enu_m_s)


def _seen_self(a: AgentRuntime, tel, now_m: float) -> np.ndarray:
    """Our position as avoidance judges it: where our velocity takes us over the age of
    the position and the look-ahead."""
    ahead = a.params.lookahead_s + min(max(0.0, now_m - tel.last_position_s),
                                          SILENT_DRIFT_S)
    return tel.pos_enu_m + ahead * tel.vel_enu_m_s


def others_batch(snap: tuple, now_m: np.ndarray, self_ids: np.ndarray, key_of: dict,
                 lookahead_s: float) -> tuple:
    """Every agent of the bus's snapshot `snap` as an obstacle to each of n agents (`self_ids`,
    their periods' times `now_m`, (n,)): fresh or silent, in any lifecycle state, each carried
    on by its velocity over its data's age (at most SILENT_DRIFT_S: a silent agent's vehicle
    holds) and the look-ahead. Returns (n,S) arrays over the snapshot's S agents: positions
    (n,S,3), valid (not the row's own agent), attention keys, ages and velocities for the
    barriers' lag margin (n,S,3; 0 for one silent longer than SILENT_DRIFT_S); where not
    valid, as an empty column: position and velocity 0, key -2, age inf. A host's agents
    share one snapshot a period: one call for all."""
    ids, pos, vel, sampled = snap
    age = now_m[:, None] - sampled[None, :]
    ok = ids[None, :] != self_ids[:, None]
    lead = np.minimum(age, SILENT_DRIFT_S)
    lead += lookahead_s
    op = pos[None] + lead[..., None] * vel[None]
    ov = np.where((age > SILENT_DRIFT_S)[..., None], 0.0, vel[None])
    op[~ok] = 0.0  # a row's own column as an empty one (never read: not valid)
    ov[~ok] = 0.0
    keys = np.where(ok, _keys_of(ids, key_of)[None, :], -2)
    return op, ok, keys, np.where(ok, age, np.inf), ov


def _others_of(ins: list[FormationInputs]) -> tuple:
    """`others_batch` for a batch's rows: one call per snapshot they read (one, unless a
    beacon came in between two agents' reads), padded to the largest."""
    by_snap: dict[int, list[int]] = {}
    for r, i in enumerate(ins):
        by_snap.setdefault(id(i.snap), []).append(r)

    def of(rows: list[int]) -> tuple:
        i = ins[rows[0]]
        return others_batch(i.snap, np.array([ins[r].now_m for r in rows]),
                            np.array([ins[r].agent_id for r in rows]), i.key_of, i.lookahead_s)

    if len(by_snap) == 1:
        return of(list(range(len(ins))))
    n, m = len(ins), max(len(i.snap[0]) for i in ins)
    op, ok, ov = np.zeros((n, m, 3)), np.zeros((n, m), bool), np.zeros((n, m, 3))
    keys, ages = np.full((n, m), -2, np.int64), np.full((n, m), np.inf)  # inf: no agent
    for rows in by_snap.values():
        got = of(rows)
        s = got[0].shape[1]
        for whole, part in zip((op, ok, keys, ages, ov), got, strict=True):
            whole[rows, :s] = part
    return op, ok, keys, ages, ov


_KEYS: tuple = (None, None, None)  # the last snapshot's ids, the key map, their keys


def _keys_of(ids: np.ndarray, key_of: dict[int, int]) -> np.ndarray:
    """The attention key of each id of a snapshot (-2 for an id outside the fleet), worked
    out once per snapshot for all of a host's agents (they share one map: `runtime._key_map`).
    The cache is one tuple, replaced whole: a reader never sees one snapshot's ids with
    another's keys."""
    global _KEYS
    got_ids, got_map, keys = _KEYS
    if got_ids is not ids or got_map is not key_of:
        keys = np.array([key_of.get(j, -2) for j in ids.tolist()], np.int64)
        _KEYS = (ids, key_of, keys)
    return keys
