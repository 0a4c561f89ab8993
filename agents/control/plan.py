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
and the smoothness are those of the straight reference; b = 0 where nothing conflicts. With
`windows` (`agents.control.tracking.PIN_WINDOWS`, the pinned law's), the detour is a sum of
bumps on overlapping windows of s, Σ_k ψ_k(s) b_ik: a path can then swing round a column
early and come back on its other side late (one bump's excursion is largest at s = ½ and has
one direction: in 6 of 30 random starts of the live config it passed 0.03-0.78 m from a
surface). With `hard_gap`, the plan is also checked between its samples and routed round
gaps that the avoidance closes (`plan_detours`).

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
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.optimize import minimize

from agents.control.obstacles import ObstacleSet
from agents.control.tracking import ONE_WINDOW, detour_weights, septic

FloatArray = NDArray[np.float64]

SAMPLES = 33  # instants along the motion that the plan checks (twice that with `hard_gap`)
# BFGS (21 unknowns for 7 agents on one window, 63 on three: the dense update is cheap), to a
# gradient of 1e-3: about 0.2 s for the seed's scenario on one window, the same plan as to
# 1e-5 within 2 cm
OPTIONS = {"maxiter": 400, "gtol": 1e-3}
SHORTFALL_OK = 1e-4  # m² of summed shortfall: a plan this close is taken
SHORTFALL_M = 0.01  # clear_point: a slot this little inside the level counts as clear
REG = 1e-2  # weight of Σ‖b‖² against the penalty (m² against m² of shortfall)
ROUTE_DEEP_M = 0.01  # a plan this deep under a hard level is checked closer, and routed
FINE = 401  # instants the plan is checked at for a cut between its samples
REFINE_ROUNDS = 3  # times at most that those instants are added and the plan descended again


def _levels(val0: FloatArray, val1: FloatArray, level: float) -> FloatArray:
    """The level each constraint is held to: `level`, or less where its start or end is."""
    return np.minimum(level, np.minimum(val0, val1))


HARD_WEIGHT = 100.0  # the penalty's weight on a shortfall below `hard_gap` under a level


def _penalty(v: FloatArray, tgt: FloatArray, hard: FloatArray | None
             ) -> tuple[float, FloatArray | None]:
    """(Σ (tgt − v)₊² + HARD_WEIGHT Σ (hard − v)₊², its derivative in v; None where 0)."""
    short = np.maximum(tgt - v, 0.0)
    if not short.any():
        return 0.0, None
    f, df = float((short * short).sum()), -2.0 * short
    if hard is not None:
        deep = np.maximum(hard - v, 0.0)
        if deep.any():
            f += HARD_WEIGHT * float((deep * deep).sum())
            df = df - 2.0 * HARD_WEIGHT * deep
    return f, df


def _samples(profile=None) -> FloatArray:
    """The instants s in (0, 1) the plan checks: SAMPLES evenly in s (where a detour moves)
    and SAMPLES at even shares of the way (where the straight path moves: the time base
    generator's progress is slow at both ends and fast in the middle, and a path fast
    between two evenly timed samples could cross a gap neither sees)."""
    even = np.linspace(0.0, 1.0, SAMPLES)
    fine = np.linspace(0.0, 1.0, 64 * SAMPLES)
    done = septic(fine)[0] if profile is None else profile(fine)
    s = np.union1d(even, np.interp(even, done, fine))
    return s[(s > 0.0) & (s < 1.0)]


def plan_detours(q0: FloatArray, slots: FloatArray, semi_axes_m: tuple[float, float, float],
                 pair_level: float, shapes: list, obstacle_level: float,
                 z_floor_m: float | None = None, profile=None,
                 box: tuple[FloatArray, FloatArray] | None = None,
                 windows=ONE_WINDOW, hard_gap: tuple[float, float] | None = None
                 ) -> FloatArray:
    """The detours b (N,K,3), m, one row per window of `windows` (K of them), of agents
    moving from q0 (N,3) to their slots (N,3), along the septic step φ(s), or `profile(s)`
    (the share of the way done at s, 0 to 1); inside `box` (its corners (3,), and (3,): a
    geofence less a margin) where given. With `hard_gap` (the pair's and the obstacles'),
    a shortfall that deep under `pair_level` and `obstacle_level` (the avoidance's own
    boundaries: the barrier does not let an agent pass there, so a plan through a gap
    narrower than that is no plan) weighs 1 + HARD_WEIGHT times as much, so the descent
    takes the way round instead."""
    q0 = np.asarray(q0, np.float64)
    slots = np.asarray(slots, np.float64)
    n, nk = q0.shape[0], len(windows)
    at: dict[str, FloatArray] = {}

    def instants(s: FloatArray) -> dict[str, FloatArray]:
        """At the instants s: the shares of the way, the windows' weights (S, K) and the
        straight paths (S, N, 3)."""
        phi = septic(s)[0] if profile is None else profile(s)
        return {"s": s, "phi": phi, "wts": detour_weights(s, windows)[0],
                "base": q0[None] + (slots - q0)[None] * phi[:, None, None]}

    def sample(s: FloatArray) -> None:
        """Check the plan at the instants s from now on."""
        at.update(instants(s))

    # the tracking law's plan as before (evenly in s); with `hard_gap`, `_samples`
    sample(_samples(profile) if hard_gap is not None else np.linspace(0.0, 1.0, SAMPLES)[1:-1])
    emat = 1.0 / np.square(np.asarray(semi_axes_m, np.float64))
    iu, ju = np.triu_indices(n, 1)
    # (N, P): a pair's derivative goes to i as it is, to j negated (sparse: 2 of N per pair)
    to_agents = sp.csr_matrix((np.r_[np.ones(iu.size), -np.ones(iu.size)],
                               (np.r_[iu, ju], np.r_[np.arange(iu.size), np.arange(iu.size)])),
                              shape=(n, iu.size))

    def pair_val(d):
        return np.sqrt(np.einsum("...k,k,...k->...", d, emat, d))

    pair0, pair1 = pair_val(q0[iu] - q0[ju]), pair_val(slots[iu] - slots[ju])
    pair_tgt = _levels(pair0, pair1, pair_level)
    pair_hard = None if hard_gap is None else _levels(pair0, pair1, pair_level - hard_gap[0])
    obs = shapes if isinstance(shapes, ObstacleSet) else ObstacleSet(shapes)
    obs_tgt = obs_hard = None
    if obs.k:  # (N, M)
        obs0, obs1 = obs.query(q0)[0], obs.query(slots)[0]
        obs_tgt = _levels(obs0, obs1, obstacle_level)
        if hard_gap is not None:
            obs_hard = _levels(obs0, obs1, obstacle_level - hard_gap[1])
    z_tgt = None if z_floor_m is None else np.minimum(z_floor_m,
                                                      np.minimum(q0[:, 2], slots[:, 2]))

    if box is not None:  # each face held where the start and the slot are inside it
        lo = np.minimum(np.asarray(box[0], np.float64)[None], np.minimum(q0, slots))
        hi = np.maximum(np.asarray(box[1], np.float64)[None], np.maximum(q0, slots))

    def paths(x: FloatArray, wts: FloatArray, base: FloatArray) -> FloatArray:
        return base + np.einsum("sk,nkc->snc", wts, x.reshape(n, nk, 3))  # (S, N, 3)

    def cost(x: FloatArray) -> tuple[float, FloatArray]:
        b, wts = x.reshape(n, nk, 3), at["wts"]
        p = paths(x, wts, at["base"])
        f = REG * float(x @ x)
        gp = np.zeros_like(p)  # ∂f/∂p, taken to b through the weights at the end
        if iu.size:
            d = p[:, iu] - p[:, ju]  # (S, P, 3)
            v = np.maximum(pair_val(d), 1e-9)
            fp, dfdv = _penalty(v, pair_tgt[None], None if pair_hard is None else pair_hard[None])
            if dfdv is not None:
                f += fp
                dv = (dfdv / v)[..., None] * (d * emat)  # ∂/∂p_i; −that for p_j
                gp += (to_agents @ dv.transpose(1, 0, 2).reshape(iu.size, -1)).reshape(
                    n, *dv.shape[::2]).transpose(1, 0, 2)
        if obs_tgt is not None:
            signed, normal = obs.query(p.reshape(-1, 3))
            fo, dfdv = _penalty(signed.reshape(*p.shape[:2], -1), obs_tgt[None],
                                None if obs_hard is None else obs_hard[None])
            if dfdv is not None:  # (S, N, M)
                f += fo
                gp += np.einsum("sno,snoc->snc", dfdv, normal.reshape(*p.shape[:2], -1, 3))
        if z_tgt is not None:
            short = np.maximum(z_tgt[None] - p[..., 2], 0.0)
            if short.any():
                f += float((short * short).sum())
                gp[..., 2] -= 2.0 * short
        if box is not None:
            below, above = np.maximum(lo[None] - p, 0.0), np.maximum(p - hi[None], 0.0)
            if below.any() or above.any():  # (S, N, 3)
                f += float((below * below).sum() + (above * above).sum())
                gp += 2.0 * (above - below)
        g = 2.0 * REG * b + np.einsum("snc,sk->nkc", gp, wts)
        return f, g.ravel()

    f0, _ = cost(np.zeros(3 * n * nk))
    if f0 == 0.0:  # nothing conflicts: the straight references
        return np.zeros((n, nk, 3))

    def descend(x0: FloatArray):
        return minimize(cost, x0.ravel(), jac=True, method="BFGS", options=OPTIONS)

    best = descend(np.zeros(3 * n * nk))

    def cuts(x: FloatArray, wts: FloatArray, base: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(S, N): where an agent is deeper than ROUTE_DEEP_M under a hard level (an obstacle's
        or a pair's); (N,): the agents that are so under an obstacle's."""
        p = paths(x, wts, base)
        cut = np.zeros(p.shape[:2], bool)
        if obs_hard is not None:
            cut |= (obs_hard[None] - obs.query(p.reshape(-1, 3))[0].reshape(*p.shape[:2], -1)
                    ).max(axis=2) > ROUTE_DEEP_M
        routed = cut.any(axis=0)
        if iu.size:
            close = pair_hard[None] - pair_val(p[:, iu] - p[:, ju]) > ROUTE_DEEP_M  # (S, P)
            cut[:, iu] |= close
            cut[:, ju] |= close
        return cut, routed

    def short(r) -> bool:
        """Is the descent's answer r still short: of the soft levels (no `hard_gap`), or
        under a hard one at the samples?"""
        if hard_gap is None:
            return r.fun - REG * float(r.x @ r.x) > SHORTFALL_OK
        return bool(cuts(r.x, at["wts"], at["base"])[0].any())

    # still short? In a symmetric encounter (a path straight through a column's centre, two
    # agents head-on) the penalty's gradient has no sideways part at b = 0: again from a
    # centimetre to each agent's right (ẑ × D) (with `hard_gap`, then to its left), so every
    # agent breaks the tie alike
    d = slots - q0
    right = np.stack([d[:, 1], -d[:, 0], np.zeros(n)], axis=1)
    norm = np.linalg.norm(right, axis=1, keepdims=True)
    right = np.where(norm > 1e-9, 0.01 * right / np.maximum(norm, 1e-9), 0.0)
    for side in (1.0, -1.0) if hard_gap is not None else (1.0,):
        if not short(best):
            break
        other = descend(np.repeat(side * right[:, None, :], nk, axis=1))
        if other.fun < best.fun:
            best = other
    if hard_gap is None:
        return best.x.reshape(n, nk, 3)
    # between the samples, a path can still cut through a gap the avoidance closes (fast
    # there, or swung through by the detour): checked at FINE instants; where it does, those
    # instants are checked too from then on, and the agents it cuts deep are routed round
    # (`agents.control.route`) for a second descent, the better of the two kept
    fine = np.linspace(0.0, 1.0, FINE)[1:-1]
    check = instants(fine)
    wts_f, base_f = check["wts"], check["base"]
    grid = None
    cut, routed = cuts(best.x, wts_f, base_f)
    kept, kept_cut = best.x, int(cut.sum())  # the plan that cuts the fewest fine instants
    for _ in range(REFINE_ROUNDS):
        when = cut.any(axis=1)
        if not when.any() or not (routed.any() or np.setdiff1d(fine[when], at["s"]).size):
            break  # clear, or nothing new to check or to route
        sample(np.union1d(at["s"], fine[when]))
        tries = [descend(best.x)]
        if routed.any():
            from agents.control.route import Grid, fit_detour

            grid = grid or Grid(np.vstack([q0, slots]), obs, box, z_floor_m)
            x0 = best.x.reshape(n, nk, 3).copy()
            fitted = False
            for i in np.flatnonzero(routed):
                way = grid.route(q0[i], slots[i], float(obs_hard[i].min()))
                if way is not None:
                    x0[i] = fit_detour(way, q0[i], slots[i], at["phi"], at["wts"])
                    fitted = True
            if fitted:
                tries.append(descend(x0))
        best = min(tries, key=lambda r: r.fun)
        cut, routed = cuts(best.x, wts_f, base_f)
        if int(cut.sum()) < kept_cut:
            kept, kept_cut = best.x, int(cut.sum())
    return kept.reshape(n, nk, 3)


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


def planned_paths(q0: FloatArray, slots: FloatArray, b: FloatArray, s: FloatArray,
                  profile=None, windows=ONE_WINDOW) -> FloatArray:
    """The planned references (S,N,3) at s (S,) (b and the rest as in `planned_clearance`)."""
    phi = septic(s)[0] if profile is None else profile(s)
    return q0[None] + (slots - q0)[None] * phi[:, None, None] + np.einsum(
        "sk,nkc->snc", detour_weights(s, windows)[0], np.asarray(b).reshape(len(q0), -1, 3))


def planned_clearance(q0: FloatArray, slots: FloatArray, b: FloatArray,
                      semi_axes_m: tuple[float, float, float], shapes: list,
                      samples: int = 201, profile=None, windows=ONE_WINDOW
                      ) -> tuple[float, float]:
    """Along the planned references (b (N,K,3) on `windows`, or (N,3) on one; the septic
    step or `profile` as in `plan_detours`): (the smallest pair pseudo-distance √(dᵀEd), the
    smallest distance to an obstacle's surface, m; inf where there is none)."""
    n = q0.shape[0]
    p = planned_paths(q0, slots, b, np.linspace(0.0, 1.0, samples), profile, windows)
    emat = 1.0 / np.square(np.asarray(semi_axes_m, np.float64))
    iu, ju = np.triu_indices(n, 1)
    d = p[:, iu] - p[:, ju]
    pair = float(np.sqrt(np.einsum("...k,k,...k->...", d, emat, d)).min()) if iu.size \
        else np.inf
    flat = p.reshape(-1, 3)
    obs = min((float(sh.nearest(flat).signed.min()) for sh in shapes), default=np.inf)
    return pair, obs
