"""The offline simulator: the live agents' controller and the mock's vehicle dynamics wired in
one process, no network.

The loop is the composition the live system runs, per control period:
``ctrl, out = control_step(params, ctrl, t, qv, qv[nbr], w, candidates)`` and, per physics
step, ``veh = model.step(veh, u, dt)``. Control runs at ``control.rate_hz`` (zero-order hold
between periods), physics at ``simulation.dt_s``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from agents.assemble import control_params, graph_adjacency, neighbour_table, obstacle_shapes
from agents.config import FleetConfig
from agents.control.consensus import consensus_error
from agents.control.controller import ControllerState, control_step, latch_start
from agents.control.obstacles import ObstacleSet
from agents.control.tasks import Attention, Chosen
from sitl_mock.dynamics import make_dynamics
from sitl_mock.noise import EstimateNoise

FloatArray = NDArray[np.float64]
ALL_PAIRS_MAX_N = 48  # above this, nearby agents come from a k-d tree
NEARBY_K = 8  # agents considered per agent for avoidance when using the tree


@dataclass(frozen=True)
class SimResult:
    """A simulated run, sampled at every recorded step. Times in s from the formation start."""

    t: FloatArray  # (T,)
    q: FloatArray  # (T,N,3) true positions, ENU m
    v: FloatArray  # (T,N,3) true velocities, ENU m/s
    u: FloatArray  # (T,N,3) commanded velocities, ENU m/s
    q_v: FloatArray  # (T,N,3) virtual agents (21)
    h: FloatArray  # (T,N) transition value
    ids: NDArray[np.int64]  # (N,)
    offsets: FloatArray  # (N,3)
    dynamics: str
    q_est: FloatArray | None = None  # (T,N,3) the positions the controllers saw (with noise)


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
    dist, idx = dist[:, 1:], idx[:, 1:]  # drop self
    valid = np.isfinite(dist)
    idx = np.where(valid, idx, 0)
    return pos[idx], valid, idx.astype(np.int64)


def attention_for(shapes: ObstacleSet, params) -> Attention:
    """The candidate search of the live agents, for these obstacles and parameters."""
    return Attention(shapes, params.security_m, params.semi_axes_m, params.agent_security,
                     params.sensing_range_m)


def candidates_for(pos: FloatArray, attention: Attention, params, keys: NDArray[np.int64],
                   vel: FloatArray | None = None) -> Chosen:
    """What each agent attends to; with `params.lookahead_s` > 0 (and `vel`, the velocities
    the agents report), judged at the positions that far ahead, as the live agent does. Small
    fleets: every agent senses every other; large ones: the NEARBY_K nearest (k-d tree)."""
    if params.lookahead_s > 0.0 and vel is not None:
        pos = pos + params.lookahead_s * vel
    if pos.shape[0] <= ALL_PAIRS_MAX_N:
        return attention.attend_all(pos)
    n_fixed = attention.obstacles.k
    other, valid, idx = nearby_agents(pos, params.sensing_range_m)
    return attention.attend(pos, other, valid, n_fixed + idx, n_fixed + keys)


def simulate(
    cfg: FleetConfig,
    *,
    dynamics: str | None = None,
    starts_enu_m: FloatArray | None = None,
    duration_s: float | None = None,
    record_every: int | None = None,
    progress: Callable[[float], None] | None = None,
    noise_seed: int | None = None,
) -> SimResult:
    """Run the whole fleet of `cfg` from its start positions (or `starts_enu_m`).

    `noise_seed` turns on the mock's PX4 SIH-like estimate errors (`sitl_mock.noise`): the
    controllers see the truth plus each vehicle's position error, and each vehicle flies its
    command minus its velocity error (PX4 tracks the command in its estimate). The result holds
    the truth; `q_est` what the controllers saw."""
    params = control_params(cfg)
    shapes = ObstacleSet(obstacle_shapes(cfg))
    n = len(cfg.agents)
    dt = cfg.simulation.dt_s
    duration = duration_s if duration_s is not None else cfg.simulation.duration_s
    n_steps = round(duration / dt)
    ctrl_every = max(1, round(1.0 / (cfg.control.rate_hz * dt)))
    rec_every = record_every or ctrl_every

    model = make_dynamics(dynamics or cfg.simulation.dynamics)
    q0 = cfg.starts_enu_m() if starts_enu_m is None else np.asarray(starts_enu_m, np.float64)
    veh = model.init(q0)
    offsets = cfg.offsets_enu_m()
    static = np.array([a.static for a in cfg.agents])
    any_static = bool(static.any())
    nbr_idx, nbr_w = neighbour_table(graph_adjacency(cfg))
    keys = np.arange(n, dtype=np.int64)
    attention = attention_for(shapes, params)

    noise = EstimateNoise(n, seed=noise_seed) if noise_seed is not None else None
    ctrl = ControllerState.initial(n)
    qv = veh.pos_enu_m + offsets if noise is None else veh.pos_enu_m + noise.pos_err + offsets
    ctrl = latch_start(ctrl, consensus_error(qv, qv[nbr_idx], nbr_w))

    n_rec = n_steps // rec_every + 1
    rec_t = np.empty(n_rec)
    rec_q = np.empty((n_rec, n, 3))
    rec_v = np.empty((n_rec, n, 3))
    rec_u = np.empty((n_rec, n, 3))
    rec_h = np.empty((n_rec, n))
    rec_e = np.empty((n_rec, n, 3)) if noise is not None else None
    u = np.zeros((n, 3))
    h = np.zeros(n)
    r = 0
    report_every = max(1, n_steps // 100)
    for step in range(n_steps + 1):
        t = step * dt
        if step % ctrl_every == 0:
            pos = veh.pos_enu_m if noise is None else veh.pos_enu_m + noise.pos_err
            qv = pos + offsets
            vel = None
            if params.lookahead_s > 0.0:  # what the vehicles report: PX4's estimate
                vel = veh.vel_enu_m_s if noise is None else veh.vel_enu_m_s + noise.vel_err
            cand = candidates_for(pos, attention, params, keys, vel)
            ctrl, out = control_step(params, ctrl, t, qv, qv[nbr_idx], nbr_w, cand)
            u = np.where(static[:, None], 0.0, out.u) if any_static else out.u
            h = out.h
        if step % rec_every == 0 and r < n_rec:
            rec_t[r], rec_q[r], rec_v[r] = t, veh.pos_enu_m, veh.vel_enu_m_s
            rec_u[r], rec_h[r] = u, h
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
    return SimResult(t=rec_t, q=rec_q, v=rec_v[:r], u=rec_u[:r], q_v=rec_q + offsets[None],
                     h=rec_h[:r], ids=np.array(cfg.ids, np.int64), offsets=offsets,
                     dynamics=model.name if noise is None else f"{model.name}+noise",
                     q_est=None if rec_e is None else rec_e[:r])


def random_starts(cfg: FleetConfig, seed: int, max_draws: int = 10_000) -> FloatArray:
    """Uniform starts in simulation.start_box; draws that collide at the start are redrawn.

    A draw collides when two agents' bodies touch, an agent's body touches an obstacle, or an
    agent starts inside another's safety ellipsoid or an obstacle's security distance.
    """
    box = cfg.simulation.start_box
    if box is None:
        raise ValueError("simulation.start_box is not set: random starts need it")
    rng = np.random.default_rng(seed)
    lo, hi = np.array(box.min_enu_m), np.array(box.max_enu_m)
    n = len(cfg.agents)
    radii = np.array([a.body_radius_m for a in cfg.agents])
    shapes = obstacle_shapes(cfg)
    params = control_params(cfg)
    emat = 1.0 / np.square(params.semi_axes_m)
    for _ in range(max_draws):
        q = lo + (hi - lo) * rng.random((n, 3))
        d = q[:, None, :] - q[None, :, :]
        dist = np.linalg.norm(d, axis=2)
        ell = np.einsum("ijk,k,ijk->ij", d, emat, d)
        np.fill_diagonal(dist, np.inf)
        np.fill_diagonal(ell, np.inf)
        if np.any(dist < radii[:, None] + radii[None, :]):
            continue
        if np.any(ell < 1.0 + params.agent_security**2):
            continue
        if any(np.any(s.nearest(q).signed < np.maximum(radii, params.security_m)) for s in shapes):
            continue
        return q
    raise RuntimeError(f"no collision-free start found in {max_draws} draws; enlarge start_box")
