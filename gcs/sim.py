"""The offline simulator: the live agents' controller and the mock's vehicle dynamics wired in
one process, no network.

The loop is the composition the live system runs, per control period:
``ctrl, out = control_step(params, ctrl, t, qv, qv[nbr], w, candidates)`` and, per physics
step, ``veh = model.step(veh, u, dt)``. Control runs at ``control.rate_hz`` (zero-order hold
between periods), physics at ``simulation.dt_s``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from agents.assemble import (
    control_params,
    graph_adjacency,
    mission_plan,
    neighbour_table,
    obstacle_shapes,
    shift_and_target,
    shifted_detours,
    tracking_reference,
)
from agents.config import FleetConfig
from agents.control.barrier import sensing_for
from agents.control.consensus import consensus_error
from agents.control.controller import (
    ControllerState,
    control_step,
    latch_reference,
    latch_start,
    latch_step,
)
from agents.control.freeze import freeze_safe
from agents.control.mission import offset_change, step_latch
from agents.control.obstacles import ObstacleSet
from agents.control.tasks import Attention, Chosen
from agents.formation import (
    SILENT_DRIFT_S,
    StaleGuard,
    carried,
    degrade_scale,
    detour_share,
)
from gcs.nearby import NearbyAttention, without_self
from gcs.sim_losses import SimLosses
from gcs.starts import random_graph, random_starts
from gcs.trajectory import SimResult
from sitl_mock.dynamics import make_dynamics
from sitl_mock.noise import EstimateNoise

FloatArray = NDArray[np.float64]
__all__ = ["SimResult", "Stress", "candidates_for", "random_graph", "random_starts", "simulate"]
STRESS_MAX_AGE_S = 2.0  # the oldest neighbour datum drawn (older than bus.neighbour_timeout_s
# is silent: with the degradation on, the agent pauses its formation, as the live one does)
ALL_PAIRS_MAX_N = 48  # above this: the neighbour lists (the seed's avoidance) or a k-d tree
NEARBY_K = 8  # agents considered per agent by the barriers when using the tree
MISSION_SETTLE_S = 3.0  # a mission is simulated this long beyond its last step



@dataclass(frozen=True)
class Stress:
    """The timing faults of a loaded machine, replayed offline (what `gcs sim --late --delay
    --jitter` sets). Each control period starts late with probability `late_p`, by `late_s`
    (the last command is held meanwhile, as a vehicle holds its last setpoint), and lasts
    `jitter` times its nominal length at most (a factor drawn uniformly in [1, jitter] per
    period: a loop that a busy machine runs late, again and again); each agent sees each
    other agent's data `delay` old, drawn per pair and period: ("fixed", x), ("uniform", a, b)
    or ("exp", mean) seconds (capped at STRESS_MAX_AGE_S). With the delay, avoidance sees the
    others as the live agent does: their old position carried on by their old velocity over
    the age and the look-ahead. `degrade` puts the live agents' `degrade_scale` on the
    formation gain and pauses an agent's formation while a neighbour's data is older than
    `bus.neighbour_timeout_s` (as `agents.formation.formation_inputs` does); without it the
    gains are the seed's, fixed."""

    late_p: float = 0.0
    late_s: float = 0.0
    delay: tuple = ("fixed", 0.0)
    degrade: bool = True
    seed: int = 0
    jitter: float = 1.0

    def next_start(self, rng: np.random.Generator, t: float, period: float) -> float:
        """When the period after one that started at t starts (the draws of a run without
        jitter are those of a run before jitter existed: same seed, same faults)."""
        stretch = rng.uniform(1.0, self.jitter) if self.jitter > 1.0 else 1.0
        late = self.late_s if rng.random() < self.late_p else 0.0
        return t + period * stretch + late

    def ages(self, rng: np.random.Generator, shape: tuple[int, ...]) -> FloatArray:
        kind, *p = self.delay
        if kind == "fixed":
            a = np.full(shape, float(p[0]))
        elif kind == "uniform":
            a = rng.uniform(float(p[0]), float(p[1]), shape)
        elif kind == "exp":
            a = rng.exponential(float(p[0]), shape)
        else:
            raise ValueError(f"unknown delay distribution {kind!r} (fixed, uniform, exp)")
        return np.clip(a, 0.0, STRESS_MAX_AGE_S)

    @classmethod
    def parse(cls, late: str | None, delay: str | None, degrade: bool, seed: int,
              jitter: float | None = None) -> Stress:
        """From the CLI's `--late P:S`, `--delay fixed:X|uniform:A:B|exp:MEAN`, `--jitter F`."""
        late_p = late_s = 0.0
        if late:
            p, _, s_ = late.partition(":")
            late_p, late_s = float(p), float(s_ or 0.1)
            if not (0.0 <= late_p <= 1.0 and late_s >= 0.0):
                raise ValueError("--late P:S needs 0 <= P <= 1 and S >= 0")
        d: tuple = ("fixed", 0.0)
        if delay:
            kind, *vals = delay.split(":")
            n = {"fixed": 1, "uniform": 2, "exp": 1}.get(kind)
            if n is None or len(vals) != n or any(float(v) < 0 for v in vals):
                raise ValueError("--delay is fixed:X, uniform:A:B or exp:MEAN (seconds, >= 0)")
            d = (kind, *map(float, vals))
        j = 1.0 if jitter is None else float(jitter)
        if not (1.0 <= j <= 10.0):
            raise ValueError("--jitter F stretches periods up to F times: 1 <= F <= 10")
        return cls(late_p, late_s, d, degrade, seed, j)

    def describe(self) -> dict:
        return {"late_p": self.late_p, "late_s": self.late_s, "delay": list(self.delay),
                "jitter": self.jitter, "degrade": self.degrade, "seed": self.seed}


class _History:
    """What each vehicle reported (position, velocity) at every physics step, for looking up
    data of a given age."""

    def __init__(self, keep_s: float, dt: float):
        self.n = math.ceil(keep_s / dt) + 2
        self.t: list[float] = []
        self.pos: list[FloatArray] = []
        self.vel: list[FloatArray] = []

    def add(self, t: float, pos: FloatArray, vel: FloatArray) -> None:
        self.t.append(t)
        self.pos.append(pos)
        self.vel.append(vel)
        if len(self.t) > self.n:
            del self.t[0], self.pos[0], self.vel[0]

    def at(self, t: float, ages: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """For ages (N, N): (pos (N,N,3), vel (N,N,3), true ages (N,N)) of vehicle j as
        agent i sees it: the newest sample not newer than t - age (the oldest kept, at most)."""
        ts = np.array(self.t)
        k = np.clip(np.searchsorted(ts, t - ages + 1e-9, side="right") - 1, 0, len(ts) - 1)
        pos, vel = np.stack(self.pos), np.stack(self.vel)
        j = np.broadcast_to(np.arange(ages.shape[1]), ages.shape)
        return pos[k, j], vel[k, j], t - ts[k]




def nearby_agents(pos: FloatArray, sensing_range_m: float) -> tuple[FloatArray, NDArray, NDArray]:
    """(other_pos (N,M,3), valid (N,M), index (N,M)) of the agents each agent can sense."""
    n = pos.shape[0]
    if n <= 1:
        return np.zeros((n, 0, 3)), np.zeros((n, 0), bool), np.zeros((n, 0), np.int64)
    if n <= ALL_PAIRS_MAX_N:
        idx = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.int64)
        return pos[idx], np.ones(idx.shape, bool), idx
    k = min(NEARBY_K, n - 1)
    dist, idx = cKDTree(pos).query(pos, k=k + 1, distance_upper_bound=sensing_range_m)
    dist, idx = without_self(dist, idx)
    valid = np.isfinite(dist)
    idx = np.where(valid, idx, 0)
    return pos[idx], valid, idx.astype(np.int64)


def candidates_for(pos: FloatArray, attention: Attention, params, keys: NDArray[np.int64],
                   vel: FloatArray | None = None, nearby: NearbyAttention | None = None) -> Chosen:
    """What each agent attends to; with `params.lookahead_s` > 0 (and `vel`, the velocities
    the agents report), judged at the positions that far ahead, as the live agent does. Small
    fleets: every agent senses every other; large ones with the seed's avoidance: `nearby`'s
    lists, which give the same answer (gcs.nearby); large ones with the barriers: the NEARBY_K
    nearest (k-d tree)."""
    if params.lookahead_s > 0.0 and vel is not None:
        pos = pos + params.lookahead_s * vel
    lag = params.barrier_lag_s > 0.0 and vel is not None  # the barriers' lag margin
    if pos.shape[0] <= ALL_PAIRS_MAX_N:
        return attention.attend_all(pos, vel) if lag else attention.attend_all(pos)
    if nearby is not None and not lag:
        return nearby.attend(pos)
    n_fixed = attention.obstacles.k
    other, valid, idx = nearby_agents(pos, params.sensing_range_m)
    if lag:
        return attention.attend(pos, other, valid, n_fixed + idx, n_fixed + keys, vel, vel[idx])
    return attention.attend(pos, other, valid, n_fixed + idx, n_fixed + keys)


def sim_duration(cfg: FleetConfig, plan=None, losses: dict[int, float] | None = None
                 ) -> float:
    """How long a run of `cfg` is simulated by default: `simulation.duration_s`, and for a
    mission at least the whole mission and MISSION_SETTLE_S beyond it — as amended by
    `reassign_slots` after `losses`, if any."""
    plan = plan if plan is not None else mission_plan(cfg)
    if plan is not None and losses and cfg.reassign_slots:  # (an estimate: the vehicles'
        lose = SimLosses(cfg, losses)  # landing moves the amendment by ~ 10 s at most)
        for t in sorted(set(losses.values())):
            plan = lose.replan(t + SimLosses.HOLD_S + 10.0) or plan
    if plan is None:
        return cfg.simulation.duration_s
    return max(cfg.simulation.duration_s, plan.end_s + MISSION_SETTLE_S)


def simulate(
    cfg: FleetConfig,
    *,
    dynamics: str | None = None,
    starts_enu_m: FloatArray | None = None,
    duration_s: float | None = None,
    record_every: int | None = None,
    progress: Callable[[float], None] | None = None,
    noise_seed: int | None = None,
    stress: Stress | None = None,
    plan_from_file: bool = False,
    losses: dict[int, float] | None = None,
) -> SimResult:
    """Run the whole fleet of `cfg` from its start positions (or `starts_enu_m`).

    `control.clear_slots`' point and plan come from the starts flown, as the agents of a fleet
    file with those starts would compute them, or with `plan_from_file` from the file's own
    starts, as live agents that began a little off them do (`bench/live_vs_sim.py`).

    `noise_seed` turns on the mock's PX4 SIH-like estimate errors (`sitl_mock.noise`): the
    controllers see the truth plus each vehicle's position error, and each vehicle flies its
    command minus its velocity error (PX4 tracks the command in its estimate). The result holds
    the truth; `q_est` what the controllers saw. `stress` replays a loaded machine's timing
    (late periods, old neighbour data: `Stress`). `losses` (agent id -> seconds since t0, a
    mission with `on_agent_loss: continue` only): each agent's controller stops then, as a
    killed agent's does (`SimLosses`)."""
    params = control_params(cfg)
    shapes = ObstacleSet(obstacle_shapes(cfg))
    plan_q0 = None if plan_from_file else starts_enu_m
    if plan_q0 is not None and cfg.control.clear_slots:  # the shift from these starts
        params = replace(params, pin_m=shift_and_target(cfg, starts_enu_m, shapes.shapes)[1])

    n = len(cfg.agents)
    dt = cfg.simulation.dt_s
    plan = params.mission
    if plan is not None and stress is not None:
        raise ValueError("a mission is not simulated under --late/--delay/--jitter yet")
    # a mission's reserves (`agents[i].reserve`) wait on the ground all through: the others
    # fly without them from the start, as live before a `gcs join` (a join is not simulated)
    grounded = [a.id for a in cfg.agents if a.reserve]
    lose = SimLosses(cfg, losses or {}, grounded) if (losses or grounded) else None
    duration = duration_s if duration_s is not None else sim_duration(cfg, plan, losses)
    n_steps = round(duration / dt)
    ctrl_every = max(1, round(1.0 / (cfg.control.rate_hz * dt)))
    rec_every = record_every or ctrl_every

    model = make_dynamics(dynamics or cfg.simulation.dynamics)
    q0 = cfg.starts_enu_m() if starts_enu_m is None else np.asarray(starts_enu_m, np.float64)
    if grounded:
        q0 = q0.copy()
        q0[[cfg.index_of(i) for i in grounded], 2] = 0.0  # under its start, on the ground
    veh = model.init(q0)
    # clear_slots: the pinned paths' planned detours (N,K,3); the controllers take every
    # virtual position less its agent's Σ_k ψ_k(t/t_f) b_k (`ControlParams.pin_m`)
    detours = None if params.pin_m is None else shifted_detours(cfg, params.pin_m, plan_q0,
                                                                shapes.shapes)
    offsets = cfg.offsets_enu_m()
    static = np.array([a.static for a in cfg.agents])
    any_static = bool(static.any())
    nbr_idx, nbr_w = neighbour_table(graph_adjacency(cfg))
    keys = np.arange(n, dtype=np.int64)
    attention = sensing_for(shapes, params)  # the live agents' own: the seed's or barriers
    nearby = NearbyAttention(attention) \
        if n > ALL_PAIRS_MAX_N and isinstance(attention, Attention) else None

    freeze_s = cfg.runtime.freeze_safe_s
    radii = np.array([a.body_radius_m for a in cfg.agents])
    noise = EstimateNoise(n, seed=noise_seed) if noise_seed is not None else None
    ctrl = ControllerState.initial(n)
    qv = veh.pos_enu_m + offsets if noise is None else veh.pos_enu_m + noise.pos_err + offsets
    ctrl = latch_start(ctrl, consensus_error(qv, qv[nbr_idx], nbr_w), qv, detours)
    if params.law == "tracking":  # what the live agents agree on before they move
        c, b = tracking_reference(cfg, qv, shapes.shapes)
        ctrl = latch_reference(ctrl, qv, c, 0.0, b)

    n_rec = n_steps // rec_every + 1
    rec_t = np.empty(n_rec)
    rec_q = np.empty((n_rec, n, 3))
    rec_v = np.empty((n_rec, n, 3))
    rec_u = np.empty((n_rec, n, 3))
    rec_h = np.empty((n_rec, n))
    rec_a = np.zeros((n_rec, n), bool)
    rec_e = np.empty((n_rec, n, 3)) if noise is not None else None
    rec_qv = np.empty((n_rec, n, 3))
    u = np.zeros((n, 3))
    h = np.zeros(n)
    acting = np.zeros(n, bool)
    r = 0
    report_every = max(1, n_steps // 100)
    period = ctrl_every * dt
    rng = np.random.default_rng(stress.seed) if stress is not None else None
    hist = _History(STRESS_MAX_AGE_S + 0.1, dt) if stress is not None else None
    guard = _Guard(StaleGuard.of(cfg, params, SILENT_DRIFT_S), np.zeros(n)) \
        if stress is not None and stress.degrade else None
    next_ctrl, last_ctrl = 0.0, -period
    for step in range(n_steps + 1):
        t = step * dt
        if stress is not None:
            pos = veh.pos_enu_m if noise is None else veh.pos_enu_m + noise.pos_err
            vel = veh.vel_enu_m_s if noise is None else veh.vel_enu_m_s + noise.vel_err
            hist.add(t, pos, vel)
            if t + 1e-9 >= next_ctrl:
                ctrl, u, h, acting = _stressed_period(
                    params, ctrl, t, t - last_ctrl, period, pos, vel, offsets, hist, rng,
                    stress, attention, nbr_idx, nbr_w, keys, cfg.bus.neighbour_timeout_s, guard,
                    detours)
                if any_static:
                    u = np.where(static[:, None], 0.0, u)
                if freeze_s > 0.0:
                    u = freeze_safe(u, pos, freeze_s, radii, shapes, *_all_others(pos))
                last_ctrl = t
                next_ctrl = stress.next_start(rng, t, period)
        elif step % ctrl_every == 0:
            pos = veh.pos_enu_m if noise is None else veh.pos_enu_m + noise.pos_err
            if plan is not None:  # the step's offsets; a new step latches its start
                if lose is not None and (got := lose.replan(t, veh.pos_enu_m)) is not None:
                    plan = got  # the slots reassigned among those left (reassign_slots)
                    params = replace(params, mission=plan)
                k = plan.index_at(t)
                offsets = plan.steps[k].offsets
                qv = pos + offsets
                if lose is not None:  # the graph repaired around the agents lost by now
                    nbr_idx, nbr_w, ctrl = lose.graph(t, plan, k, ctrl, qv)
                if ctrl.step_k[0] != k:
                    dv = offset_change(plan, k)
                    ctrl = latch_step(ctrl, np.ones(n, bool), k, *step_latch(
                        plan, k, np.arange(n), qv, consensus_error(qv, qv[nbr_idx], nbr_w),
                        consensus_error(dv, dv[nbr_idx], nbr_w)))
            else:
                qv = pos + offsets if detours is None else \
                    pos + offsets - detour_share(t, params.tf_s) @ detours
            vel = None
            if params.lookahead_s > 0.0 or params.barrier_lag_s > 0.0:  # as vehicles report
                vel = veh.vel_enu_m_s if noise is None else veh.vel_enu_m_s + noise.vel_err
            cand = candidates_for(pos, attention, params, keys, vel, nearby)
            ctrl, out = control_step(params, ctrl, t, qv, np.take(qv, nbr_idx, axis=0), nbr_w, cand)
            u = np.where(static[:, None], 0.0, out.u) if any_static else out.u
            if freeze_s > 0.0:  # safe to be frozen with, as the live agents command it
                u = freeze_safe(u, pos, freeze_s, radii, shapes, *_all_others(pos))
            if lose is not None:
                u = lose.vehicles(t, u, veh.pos_enu_m)
            h, acting = out.h, out.acting
        if step % rec_every == 0 and r < n_rec:
            rec_t[r], rec_q[r], rec_v[r] = t, veh.pos_enu_m, veh.vel_enu_m_s
            rec_u[r], rec_h[r], rec_a[r] = u, h, acting
            rec_qv[r] = veh.pos_enu_m + (offsets if plan is None else
                                         plan.steps[plan.index_at(t)].offsets)
            if rec_e is not None:
                rec_e[r] = veh.pos_enu_m + noise.pos_err
            r += 1
        if step == n_steps:
            break
        if noise is None:
            veh = model.step(veh, u, dt)
        else:  # PX4 flies the command in its estimate: the truth is off by the velocity error
            veh = model.step(veh, u - noise.vel_err, dt)
            noise.step(dt)
        if progress is not None and step % report_every == 0:
            progress(t)
    rec_q, rec_t = rec_q[:r], rec_t[:r]
    return SimResult(t=rec_t, q=rec_q, v=rec_v[:r], u=rec_u[:r], q_v=rec_qv[:r],
                     h=rec_h[:r], ids=np.array(cfg.ids, np.int64), offsets=offsets,
                     dynamics=model.name if noise is None else f"{model.name}+noise",
                     q_est=None if rec_e is None else rec_e[:r], acting=rec_a[:r],
                     lost_at_s=lose.lost_at_s if lose is not None else None,
                     mission_flown=lose.flown if lose is not None else None)


def _all_others(pos: FloatArray) -> tuple:
    """For `freeze_safe`: every other agent's position per agent (N, N−1, 3); nothing for a
    large fleet (there the cut keeps to the fixed obstacles)."""
    n = pos.shape[0]
    if n < 2 or n > ALL_PAIRS_MAX_N:
        return ()
    off = ~np.eye(n, dtype=bool)
    return (np.broadcast_to(pos[None], (n, n, 3))[off].reshape(n, n - 1, 3),)


@dataclass
class _Guard:
    stale: StaleGuard
    held: FloatArray  # (N,) each agent's held excess age


def _stressed_period(params, ctrl, t, loop_dt, period, pos, vel, offsets, hist, rng, stress,
                     attention, nbr_idx, nbr_w, keys, timeout_s, guard=None, detours=None):
    """One control period of every agent on old data, as the live agents compute it
    (`agents.formation.formation_inputs`, `_others`, `solve_formation`)."""
    n = pos.shape[0]
    ages = stress.ages(rng, (n, n))
    np.fill_diagonal(ages, 0.0)  # an agent's own position: fresh
    p_seen, v_seen, age = hist.at(t, ages)
    qv_self = pos + offsets
    rows = np.arange(n)[:, None]
    nbr_age = age[rows, nbr_idx]
    # carried on over their age, as the live agents' consensus reads them
    qv_nbrs = carried(p_seen[rows, nbr_idx], v_seen[rows, nbr_idx], nbr_age) + \
        offsets[nbr_idx]  # (N, K, 3)
    if detours is not None:  # less the planned detours, as the agents take them
        b = detour_share(t, params.tf_s) @ detours  # (N, 3)
        qv_self, qv_nbrs = qv_self - b, qv_nbrs - b[nbr_idx]
    ahead = params.lookahead_s
    seen_self = pos + ahead * vel
    others = p_seen + (ahead + np.minimum(age, SILENT_DRIFT_S))[..., None] * v_seen
    off = ~np.eye(n, dtype=bool)
    other = others[off].reshape(n, n - 1, 3)
    okeys = (attention.obstacles.k + np.broadcast_to(keys, (n, n)))[off].reshape(n, n - 1)
    lag = ()
    if params.barrier_lag_s > 0.0:  # a silent agent's vehicle holds: no closing speed
        v_lag = np.where((age > SILENT_DRIFT_S)[..., None], 0.0, v_seen)
        lag = (vel, v_lag[off].reshape(n, n - 1, 3))
    chosen = attention.attend(seen_self, other, np.ones((n, n - 1), bool), okeys,
                              attention.obstacles.k + keys, *lag)
    gate = None
    if stress.degrade:
        oldest = np.where(nbr_w > 0, nbr_age, 0.0).max(axis=1)
        gate = np.array([0.0 if a > timeout_s else degrade_scale(float(a), loop_dt, period)
                         for a in oldest])
    cap = None
    if guard is not None:  # the live agents' speed cap on stale data (`formation_inputs`)
        guard.held, cap = guard.stale.step(pos, other, age[off].reshape(n, n - 1), guard.held,
                                           loop_dt)
    ctrl, out = control_step(params, ctrl, t, qv_self, qv_nbrs, nbr_w, chosen, gate,
                             speed_cap=cap)
    return ctrl, out.u, out.h, out.acting
