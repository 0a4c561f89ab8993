"""Planned detours for `law: tracking`: references that keep clear of each other and of the
obstacles, so that avoidance has nothing to do on the way and the formation is there at t_f.

Straight references cross. In the seed's Section 4.2 scenario two agents' straight paths to
their slots pass 0.29 m apart (centres), a contact; avoidance then pushes them off their
references and the formation is late. Once the fleet has agreed on the starts and the consensus
point (`agents.control.tracking`), every agent knows every agent's reference, so each can
compute the same plan and fly its own row of it (a replicated computation: no leader, nothing
more on the bus).

Each agent's reference becomes p_i(s) = q_i0 + D_i φ(s) + b_i ψ(s), s = t/t_f: the septic
step φ of the displacement plus a detour b_i along the bump ψ(s) = 256 (s(1 − s))⁴, which is
zero with its first three derivatives at both ends. The start, the slot, the time of arrival
and the smoothness are those of the straight reference; b = 0 where nothing conflicts.

b minimises Σ‖b_i‖² plus a penalty on every sampled instant where
- two agents are nearer than `pair_level` on the pseudo-distance √(dᵀEd) of the agents'
  ellipsoid (16) (the avoidance boundary √(1 + R_a²) plus a margin);
- an agent is nearer than `obstacle_level` to an obstacle's surface (R plus a margin);
- an agent is below `z_floor`.
Each level is lowered to what the start and the slot themselves allow (a slot inside R can only
be reached by coming that near). scipy's BFGS from b = 0 (and, if that stays short, from 1 cm
to each agent's right), with the exact gradient:
deterministic, so every agent holding the same inputs computes the same b. The plan is not what
keeps the fleet safe: the avoidance task (`control.avoidance`) still runs on top of it.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from agents.control.obstacles import ObstacleSet
from agents.control.tracking import bump, septic

FloatArray = NDArray[np.float64]

SAMPLES = 33  # instants along the motion that the plan checks
# BFGS (21 unknowns for 7 agents: the dense update is cheap), to a gradient of 1e-3: about
# 0.2 s for the seed's scenario, the same plan as to 1e-5 within 2 cm
OPTIONS = {"maxiter": 400, "gtol": 1e-3}
SHORTFALL_OK = 1e-4  # m² of summed shortfall: a plan this close is taken
SHORTFALL_M = 0.01  # clear_point: a slot this little inside the level counts as clear
REG = 1e-2  # weight of Σ‖b‖² against the penalty (m² against m² of shortfall)


def _levels(val0: FloatArray, val1: FloatArray, level: float) -> FloatArray:
    """The level each constraint is held to: `level`, or less where its start or end is."""
    return np.minimum(level, np.minimum(val0, val1))


def plan_detours(q0: FloatArray, slots: FloatArray, semi_axes_m: tuple[float, float, float],
                 pair_level: float, shapes: list, obstacle_level: float,
                 z_floor_m: float | None = None, profile=None,
                 box: tuple[FloatArray, FloatArray] | None = None) -> FloatArray:
    """The detours b (N,3), m, of agents moving from q0 (N,3) to their slots (N,3), along
    the septic step φ(s), or `profile(s)` (the share of the way done at s, 0 to 1); inside
    `box` (its corners (3,), and (3,): a geofence less a margin) where given."""
    q0 = np.asarray(q0, np.float64)
    slots = np.asarray(slots, np.float64)
    n = q0.shape[0]
    s = np.linspace(0.0, 1.0, SAMPLES)[1:-1]
    phi, psi = (septic(s)[0] if profile is None else profile(s)), bump(s)[0]
    base = q0[None] + (slots - q0)[None] * phi[:, None, None]  # (K, N, 3)
    emat = 1.0 / np.square(np.asarray(semi_axes_m, np.float64))
    iu, ju = np.triu_indices(n, 1)

    def pair_val(d):
        return np.sqrt(np.einsum("...k,k,...k->...", d, emat, d))

    pair_tgt = _levels(pair_val(q0[iu] - q0[ju]), pair_val(slots[iu] - slots[ju]), pair_level)
    obs = shapes if isinstance(shapes, ObstacleSet) else ObstacleSet(shapes)
    obs_tgt = _levels(obs.query(q0)[0], obs.query(slots)[0], obstacle_level) if obs.k \
        else None  # (N, K)
    z_tgt = None if z_floor_m is None else np.minimum(z_floor_m,
                                                      np.minimum(q0[:, 2], slots[:, 2]))

    if box is not None:  # each face held where the start and the slot are inside it
        lo = np.minimum(np.asarray(box[0], np.float64)[None], np.minimum(q0, slots))
        hi = np.maximum(np.asarray(box[1], np.float64)[None], np.maximum(q0, slots))

    def cost(x: FloatArray) -> tuple[float, FloatArray]:
        b = x.reshape(n, 3)
        p = base + psi[:, None, None] * b[None]  # (K, N, 3)
        f = REG * float(x @ x)
        g = 2.0 * REG * b
        if iu.size:
            d = p[:, iu] - p[:, ju]  # (K, P, 3)
            v = np.maximum(pair_val(d), 1e-9)
            short = np.maximum(pair_tgt[None] - v, 0.0)
            if short.any():
                f += float((short * short).sum())
                dv = (-2.0 * short / v)[..., None] * (d * emat) * psi[:, None, None]
                gp = dv.sum(axis=0)  # (P, 3): ∂/∂b_i; −that for b_j
                np.add.at(g, iu, gp)
                np.add.at(g, ju, -gp)
        if obs_tgt is not None:
            signed, normal = obs.query(p.reshape(-1, 3))
            short = np.maximum(obs_tgt[None] - signed.reshape(*p.shape[:2], -1), 0.0)
            if short.any():  # (K, N, M)
                f += float((short * short).sum())
                g -= np.einsum("kno,knoc,k->nc", 2.0 * short,
                               normal.reshape(*p.shape[:2], -1, 3), psi)
        if z_tgt is not None:
            short = np.maximum(z_tgt[None] - p[..., 2], 0.0)
            if short.any():
                f += float((short * short).sum())
                g[:, 2] -= (2.0 * short * psi[:, None]).sum(axis=0)
        if box is not None:
            below, above = np.maximum(lo[None] - p, 0.0), np.maximum(p - hi[None], 0.0)
            if below.any() or above.any():  # (K, N, 3)
                f += float((below * below).sum() + (above * above).sum())
                g += np.einsum("knc,k->nc", 2.0 * (above - below), psi)
        return f, g.ravel()

    f0, _ = cost(np.zeros(3 * n))
    if f0 == 0.0:  # nothing conflicts: the straight references
        return np.zeros((n, 3))
    best = minimize(cost, np.zeros(3 * n), jac=True, method="BFGS", options=OPTIONS)
    if best.fun - REG * float(best.x @ best.x) > SHORTFALL_OK:
        # still short. In a symmetric encounter (a path straight through a column's centre,
        # two agents head-on) the penalty's gradient has no sideways part at b = 0: again from
        # a centimetre to each agent's right (ẑ × D), so every agent breaks the tie alike
        d = slots - q0
        right = np.stack([d[:, 1], -d[:, 0], np.zeros(n)], axis=1)
        norm = np.linalg.norm(right, axis=1, keepdims=True)
        start = np.where(norm > 1e-9, 0.01 * right / np.maximum(norm, 1e-9), 0.0)
        other = minimize(cost, start.ravel(), jac=True, method="BFGS", options=OPTIONS)
        if other.fun < best.fun:
            best = other
    return best.x.reshape(n, 3)


# clear_point's search where the descent from c stays short: shifts on a grid this fine
# horizontally and vertically, this far from c (m); the nearest that clears every slot is
# refined by the descent (0.2 s for the live config's 7 agents and 5 columns)
SEARCH_STEP_M = 0.25
SEARCH_Z_STEP_M = 0.5
SEARCH_XY_M = 6.0
SEARCH_Z_M = 1.5


def clear_point(c: FloatArray, offsets: FloatArray, shapes: list, level: float,
                z_floor_m: float | None = None) -> FloatArray:
    """The consensus point moved off obstacles: the point nearest to c (3,) at which every
    slot c − v_i (offsets (N,3)) is at least `level` from every obstacle's surface (and above
    `z_floor_m`); c itself, to the bit, where no slot is nearer. Found by BFGS on a penalty
    from c; where that stays short (a local minimum between obstacles: in the live config's
    world, in 196 of 200 random starts), from the nearest clear shift of a grid around c
    (`SEARCH_*`). Deterministic, so every agent moves it alike. A formation that fits nowhere
    in the grid comes as close as the penalty's balance leaves it from the grid's least short
    shift (the avoidance task still holds each agent off)."""
    c = np.asarray(c, np.float64)
    offsets = np.asarray(offsets, np.float64)
    obs = ObstacleSet(shapes)

    def shortfall(x: FloatArray) -> FloatArray:
        """(K,) the largest shortfall of any slot, for shifts x (K,3)."""
        slots = (c[None] + x)[:, None, :] - offsets[None]  # (K, N, 3)
        worst = np.zeros(x.shape[0])
        if obs.k:
            signed = obs.query(slots.reshape(-1, 3))[0].reshape(x.shape[0], -1)
            worst = np.maximum(worst, (level - signed).max(axis=1))
        if z_floor_m is not None:
            worst = np.maximum(worst, (z_floor_m - slots[..., 2]).max(axis=1))
        return np.maximum(worst, 0.0)

    def cost(x: FloatArray) -> tuple[float, FloatArray]:
        slots = (c + x)[None] - offsets
        f = REG * float(x @ x)
        g = 2.0 * REG * x
        for sh in shapes:
            near = sh.nearest(slots)
            short = np.maximum(level - near.signed, 0.0)
            if short.any():
                f += float((short * short).sum())
                g = g - (2.0 * short[:, None] * near.normal).sum(axis=0)
        if z_floor_m is not None:
            short = np.maximum(z_floor_m - slots[:, 2], 0.0)
            if short.any():
                f += float((short * short).sum())
                g[2] -= 2.0 * short.sum()
        return f, g

    f0, _ = cost(np.zeros(3))
    if f0 == 0.0:
        return c.copy()
    res = minimize(cost, np.zeros(3), jac=True, method="BFGS", options=OPTIONS)
    if shortfall(res.x[None])[0] <= SHORTFALL_M:
        return c + res.x
    pick, least = _search(shortfall)
    other = minimize(cost, pick, jac=True, method="BFGS", options=OPTIONS)
    found = shortfall(np.stack([other.x, res.x]))
    if found[0] <= SHORTFALL_M:
        return c + other.x  # the grid's nearest clear shift, brought in to the level
    if least == 0.0:
        return c + pick  # the descent left the clear region: the grid's own shift
    return c + (other.x if found[0] <= found[1] else res.x)


def _search(shortfall) -> tuple[FloatArray, float]:
    """The grid's nearest shift whose shortfall is 0, or its least short (nearest first among
    equals), and that shortfall. Horizontal slices in order of height, so that the search
    stops at the first slice no nearer than a clear shift already found."""
    xy = np.arange(-SEARCH_XY_M, SEARCH_XY_M + 1e-9, SEARCH_STEP_M)
    zs = np.arange(-SEARCH_Z_M, SEARCH_Z_M + 1e-9, SEARCH_Z_STEP_M)
    zs = zs[np.argsort(np.abs(zs), kind="stable")]
    gx, gy = (a.ravel() for a in np.meshgrid(xy, xy, indexing="ij"))
    best, best_d, least, least_x = None, np.inf, np.inf, None
    for z in zs:
        if abs(z) >= best_d:
            break
        grid = np.stack([gx, gy, np.full(gx.size, z)], axis=1)
        short = shortfall(grid)
        dist = np.linalg.norm(grid, axis=1)
        clear = short == 0.0
        if clear.any():
            k = int(np.argmin(np.where(clear, dist, np.inf)))
            if dist[k] < best_d:
                best, best_d = grid[k], dist[k]
        elif best is None:
            k = int(np.lexsort((dist, short))[0])
            if short[k] < least:
                least, least_x = float(short[k]), grid[k]
    return (best, 0.0) if best is not None else (least_x, least)


def planned_clearance(q0: FloatArray, slots: FloatArray, b: FloatArray,
                      semi_axes_m: tuple[float, float, float], shapes: list,
                      samples: int = 201) -> tuple[float, float]:
    """Along the planned references: (the smallest pair pseudo-distance √(dᵀEd), the smallest
    distance to an obstacle's surface, m; inf where there is none)."""
    s = np.linspace(0.0, 1.0, samples)
    p = q0[None] + (slots - q0)[None] * septic(s)[0][:, None, None] + \
        b[None] * bump(s)[0][:, None, None]
    emat = 1.0 / np.square(np.asarray(semi_axes_m, np.float64))
    n = q0.shape[0]
    iu, ju = np.triu_indices(n, 1)
    d = p[:, iu] - p[:, ju]
    pair = float(np.sqrt(np.einsum("...k,k,...k->...", d, emat, d)).min()) if iu.size \
        else np.inf
    flat = p.reshape(-1, 3)
    obs = min((float(sh.nearest(flat).signed.min()) for sh in shapes), default=np.inf)
    return pair, obs
