"""Avoidance beyond the seed (`control.avoidance: barrier`): a safety filter on every nearby
obstacle and agent at once, with a shared tangential escape. docs/barrier.md has the argument.

Per agent i and period, with u_c the seed's formation velocity ((27) or (32)):

1. Barriers, one per sensed obstacle and agent, each ≥ 0 where it is safe:
   - fixed obstacle k: h_k = ρ_k − R (ρ the signed distance to its nearest surface point, R
     `control.security_distance_m`), ∇h_k its outward unit normal (13)–(15);
   - agent j: h_ij = √(dᵀEd) − √(1 + R_a²), d = q_i − q_j, E of (16): zero on the seed's own
     security boundary ρ = R_a, ∇h_ij = Ed / √(dᵀEd).
2. Escape: where a barrier is near (h < H, H = R or √(1 + R_a²)) and u_c pushes into it, that
   push is turned to the tangent ẑ × n̂ (n̂ the barrier's unit normal), weighted by a smooth
   step of the nearness: u_n = u_c + Σ_k w_k(h_k) max(0, −n̂_k·u_c) ẑ × n̂_k. Every agent turns
   the same way (to its right), so two agents that meet head-on pass each other rather than
   stop, and an agent pulled straight at a column goes round it.
3. Filter: u = argmin ‖u − u_n‖² subject to ∇h_k·u ≥ −λ s_k h_k for every barrier (s = 1 for
   fixed obstacles, ½ for agents: each of two agents takes half of their closing speed). The
   quadratic programme is solved exactly (`safe_velocity`).

Bit for bit the seed's law when nothing is near: every barrier's constraint holds for u_c
and no escape weight is positive, so u = u_c (the same array). u_c = 0 at t = 0 (32) gives
u = 0 unless a start is already inside a barrier.
"""

from __future__ import annotations

from itertools import combinations
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from agents.control.obstacles import ObstacleSet

FloatArray = NDArray[np.float64]
CANDIDATES = 8  # the most binding barriers of a row the exact solve considers together
ALL_MAX = 16  # a row the candidates do not solve: all its constraints, up to this many
_TOL = 1e-9
ESCAPE_BIAS = 0.5  # the shared turn to the right, where u_c slides neither way
ESCAPE_FOLLOW = 0.25  # u_c sliding this fraction of the blocked speed sets the way round


class Constraints(NamedTuple):
    """Every agent's barriers for one period: (N, C) with C = K fixed obstacles + M agents."""

    grad: FloatArray  # (N, C, 3) ∇h
    h: FloatArray  # (N, C) barrier value, ≥ 0 safe; inf: not sensed
    share: FloatArray  # (C,) or (N, C): 1 fixed obstacle, ½ agent
    reach: FloatArray  # (C,) or (N, C): H, the nearness over which the escape fades in
    h_max: FloatArray  # (N, C): h at the edge of sensing, where the constraint fades out
    key: NDArray[np.int64]  # (N, C) obstacle key (fixed k → k, agent j → K + j), −1 none


class Barriers:
    """Builds `Constraints` from what an agent senses: the same calls as `tasks.Attention`
    (`attend_all`, `attend`), so the simulator and the live agent feed either scheme alike."""

    def __init__(self, obstacles: ObstacleSet, security_m: float,
                 semi_axes_m: tuple[float, float, float], agent_security: float,
                 sensing_range_m: float, lag_s: float = 0.0):
        self.obstacles = obstacles
        self.lag_s = float(lag_s)
        self.security_m = float(security_m)
        a, b, c = semi_axes_m
        self._e = np.array([1.0 / a**2, 1.0 / b**2, 1.0 / c**2])
        self._agent_edge = float(np.sqrt(1.0 + agent_security**2))
        self.sensing_range_m = float(sensing_range_m)

    def attend_all(self, pos_enu_m: FloatArray, vel: FloatArray | None = None) -> Constraints:
        """Every agent of pos (N,3) senses every other (agent i has key K + i); `vel` (N,3),
        the velocities the vehicles report, for the lag margin (`lag_s`)."""
        n = pos_enu_m.shape[0]
        keys = np.broadcast_to(self.obstacles.k + np.arange(n, dtype=np.int64), (n, n))
        return self._build(pos_enu_m, pos_enu_m[None], ~np.eye(n, dtype=bool), keys,
                           self.obstacles.k + np.arange(n, dtype=np.int64),
                           vel, None if vel is None else vel[None])

    def attend(self, pos_enu_m: FloatArray, other_pos_enu_m: FloatArray,
               other_valid: NDArray[np.bool_], other_key: NDArray[np.int64],
               self_key: NDArray[np.int64], vel: FloatArray | None = None,
               other_vel: FloatArray | None = None) -> Constraints:
        """pos (N,3), other (N,M,3) or (1,M,3) with valid (N,M) and keys (N,M); vel (N,3) and
        other_vel like other: the reported velocities, for the lag margin (`lag_s`)."""
        return self._build(pos_enu_m, other_pos_enu_m, other_valid, other_key, self_key,
                           vel, other_vel)

    def _build(self, pos, other, valid, other_key, self_key, vel=None, other_vel=None
               ) -> Constraints:
        n, k = pos.shape[0], self.obstacles.k
        m = other.shape[1]
        rng = self.sensing_range_m
        if k:
            signed, normal = self.obstacles.query(pos)
            h_f = np.where(signed <= rng, signed - self.security_m, np.inf)
            top_f = np.full((n, k), rng - self.security_m)
        else:
            h_f, normal, top_f = np.zeros((n, 0)), np.zeros((n, 0, 3)), np.zeros((n, 0))
        d = pos[:, None, :] - other  # (N, M, 3)
        dist2 = (d * d).sum(axis=2)
        coincident = dist2 < 1e-18
        if coincident.any():  # d = 0: apart along ±x by the order of the keys
            sign = np.where(np.asarray(self_key)[:, None] > other_key, 1.0, -1.0)
            d = np.where(coincident[..., None], sign[..., None] * np.array([1e-9, 0, 0]), d)
        ed = d * self._e
        r_e = np.sqrt(np.maximum((d * ed).sum(axis=2), 1e-300))
        sensed = valid & (dist2 <= rng * rng)
        h_a = np.where(sensed, r_e - self._agent_edge, np.inf)
        # h where the line to the other agent leaves the sensing sphere: r_e grows as |d|
        top_a = rng * r_e / np.sqrt(np.maximum(dist2, 1e-300)) - self._agent_edge
        grad = np.concatenate([normal, ed / r_e[..., None]], axis=1)
        h = np.concatenate([h_f, h_a], axis=1)
        if self.lag_s > 0.0 and vel is not None:
            # a vehicle that follows its command with a lag τ runs on at the velocity it has
            # for about τ: each barrier is judged nearer by τ times the rate at which that
            # velocity closes it (nothing for one it opens). h only shrinks, so every
            # constraint is at least as strict as without; continuous in the velocities. A
            # velocity that is not finite (bad telemetry) adds no margin, and no NaN
            with np.errstate(invalid="ignore"):
                rel = np.concatenate([np.broadcast_to(vel[:, None, :], (n, k, 3)),
                                      vel[:, None, :] - (other_vel if other_vel is not None
                                                         else np.zeros_like(other))], axis=1)
                closing = np.maximum(0.0, -(grad * rel).sum(axis=2))
            h = h - self.lag_s * np.where(np.isfinite(closing), closing, 0.0)
        share = np.concatenate([np.ones(k), np.full(m, 0.5)])
        reach = np.concatenate([np.full(k, self.security_m), np.full(m, self._agent_edge)])
        keys = np.concatenate([np.broadcast_to(np.arange(k, dtype=np.int64), (n, k)),
                               np.where(sensed, other_key, -1)], axis=1)
        return Constraints(grad, h, share, reach, np.concatenate([top_f, top_a], axis=1), keys)


def _smoothstep(x: FloatArray) -> FloatArray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def escape_velocity(u_c: FloatArray, cons: Constraints, bound: FloatArray, lam: float
                    ) -> tuple[FloatArray, FloatArray]:
    """(u_n (N,3), nearness (N,) in [0, 1]): u_c plus, for every near barrier that blocks it,
    the speed it blocks (what the filter would take from u_c along n̂; at most λsH/‖∇h‖, the
    barrier's own speed scale) along its tangent ẑ × n̂. A barrier u_c approaches slowly
    enough (its constraint holds) adds nothing: an agent settling into a slot beside another
    is not turned. u_n is u_c itself where nothing is near or nothing blocks."""
    # (N, C): 0 for h ≥ H (and for h = inf), and gone by the edge of sensing
    near = _smoothstep(1.0 - cons.h / np.where(cons.h_max > 0.0,
                                               np.minimum(cons.reach, cons.h_max), cons.reach))
    nearness = near.max(axis=1, initial=0.0)
    if not np.count_nonzero(nearness):
        return u_c, nearness
    g = cons.grad
    gn = np.maximum(np.linalg.norm(g, axis=2), 1e-300)
    blocked = np.maximum(0.0, bound - (g * u_c[:, None, :]).sum(axis=2)) / gn  # m/s along n̂
    if not np.count_nonzero(blocked * near):
        return u_c, nearness
    n_hat = g / gn[..., None]
    push = np.minimum(blocked, lam * cons.share * cons.reach / gn) * near  # (N, C), m/s
    tangent = np.stack([-n_hat[..., 1], n_hat[..., 0], np.zeros_like(push)], axis=2)
    # which way round: the way u_c already slides, once that is a quarter of what is
    # blocked; to the right (the shared rule) when it slides less. Continuous, and where the
    # two cancel (u_c sliding left at an eighth of the blocked speed) u_c itself still slides
    along = (tangent * u_c[:, None, :]).sum(axis=2)
    way = np.clip(ESCAPE_BIAS + along / np.maximum(ESCAPE_FOLLOW * blocked, 1e-12), -1.0, 1.0)
    return u_c + ((way * push)[..., None] * tangent).sum(axis=1), nearness


def safe_velocity(u_n: FloatArray, grad: FloatArray, bound: FloatArray) -> FloatArray:
    """argmin ‖u − u_n‖² subject to grad_k·u ≥ bound_k for every k, per row: u_n (N,3),
    grad (N,C,3), bound (N,C) (−inf: no constraint). Exact: the feasible projection onto one,
    two or three constraints with non-negative multipliers (the KKT conditions: such a point
    is the optimum, which is unique), searched among the row's CANDIDATES most binding
    constraints, then, for a row whose optimum needs another, among all of its constraints
    (up to ALL_MAX; beyond, by constraint generation: the optimum over a working set of at
    most CANDIDATES, grown by what it violates until it violates nothing). A row
    with no feasible velocity at all (the barriers leave no room) gets the least violating
    one found. Rows that need nothing are u_n itself."""
    slack = (grad * u_n[:, None, :]).sum(axis=2) - bound  # (N, C)
    need = (slack < -_TOL).any(axis=1)
    if not need.any():
        return u_n
    rows = np.flatnonzero(need)
    g, b, u0 = grad[rows], bound[rows], u_n[rows]
    gn = np.maximum(np.linalg.norm(g, axis=2), 1e-300)
    order = np.argsort(slack[rows] / gn, axis=1)  # the most binding first
    x, solved, viol = _enumerate(u0, g, b, order[:, :CANDIDATES])
    left = np.flatnonzero(~solved)
    if left.size and g.shape[1] > CANDIDATES:
        if g.shape[1] <= ALL_MAX:
            x2, ok2, v2 = _enumerate(u0[left], g[left], b[left], order[left])
        else:
            x2, ok2, v2 = x[left].copy(), solved[left].copy(), viol[left].copy()
            for k, r in enumerate(left):
                got = _generate(u0[r], g[r], b[r])
                if got is not None:
                    x2[k], ok2[k], v2[k] = got, True, 0.0
        use = ok2 | (v2 < viol[left])
        x[left[use]], solved[left[use]], viol[left[use]] = x2[use], ok2[use], v2[use]
    out = u_n.copy()
    out[rows] = x
    return out


def _violation(x: FloatArray, g: FloatArray, b: FloatArray) -> FloatArray:
    """The worst violated constraint of each row (0 when all hold): x (..., 3) against
    g (R, C, 3), b (R, C), with x (R, 3) or (R, S, 3)."""
    if x.ndim == 2:
        return np.maximum(b - (g * x[:, None, :]).sum(axis=2), 0.0).max(axis=1, initial=0.0)
    return np.maximum(b[:, None, :] - (g[:, None, :, :] * x[:, :, None, :]).sum(axis=3),
                      0.0).max(axis=2, initial=0.0)


def _enumerate(u0: FloatArray, g: FloatArray, b: FloatArray, order: NDArray[np.int64]
               ) -> tuple[FloatArray, NDArray[np.bool_], FloatArray]:
    """The KKT projection over the active sets of one to three of the constraints `order`
    (R, P) names: (x (R,3), solved (R,), the violation of x). An unsolved row's x is its
    least violating projection."""
    n, p = u0.shape[0], order.shape[1]
    r_idx = np.arange(n)[:, None, None]
    best = u0.copy()
    best_cost = np.full(n, np.inf)
    least_viol = np.full(n, np.inf)
    rows = np.arange(n)
    for size in range(1, min(3, p) + 1):
        subsets = np.array(list(combinations(range(p), size)))  # (S, size)
        pick = order[:, subsets]  # (R, S, size)
        a = g[r_idx, pick]  # (R, S, size, 3)
        bb = b[r_idx, pick]  # (R, S, size)
        real = np.isfinite(bb).all(axis=2)  # a subset with an absent constraint: never
        bb = np.where(np.isfinite(bb), bb, 0.0)
        gram = a @ np.swapaxes(a, 2, 3) + 1e-12 * np.eye(size)
        rhs = bb - (a * u0[:, None, None, :]).sum(axis=3)
        lam = np.linalg.solve(gram, rhs[..., None])[..., 0]  # (R, S, size)
        x = u0[:, None, :] + (lam[..., None] * a).sum(axis=2)  # (R, S, 3)
        viol = np.where(real, _violation(x, g, b), np.inf)  # (R, S), over all C
        ok = (lam >= -_TOL).all(axis=2) & (viol <= 1e-7)
        cost = np.where(ok, ((x - u0[:, None, :]) ** 2).sum(axis=2), np.inf)
        j = cost.argmin(axis=1)
        c = cost[rows, j]
        better = c < best_cost
        best[better], best_cost[better] = x[better, j[better]], c[better]
        least_viol[better] = viol[better, j[better]]
        unsolved = ~np.isfinite(best_cost)
        jv = viol.argmin(axis=1)
        v = viol[rows, jv]
        worse = unsolved & (v < least_viol)
        best[worse], least_viol[worse] = x[worse, jv[worse]], v[worse]
        if not unsolved.any():  # a KKT point is the optimum (unique): no larger set can beat it
            break
    return best, np.isfinite(best_cost), least_viol


def _generate(u0: FloatArray, g: FloatArray, b: FloatArray) -> FloatArray | None:
    """The optimum of one row (u0 (3,), g (C,3), b (C,)) by constraint generation, or None if
    its constraints leave no room. The optimum over a working set is a lower bound of the full
    one; feasible for all, it is the full optimum. Otherwise the working set keeps its tight
    constraints and takes the most violated ones: the optimum's cost grows at every round, so
    the rounds end."""
    live = np.flatnonzero(np.isfinite(b))
    g, b = g[live], b[live]
    gn = np.maximum(np.linalg.norm(g, axis=1), 1e-300)
    work = np.argsort((g @ u0 - b) / gn)[:CANDIDATES]
    for _ in range(4 * len(b) + 4):
        x, ok, _ = _enumerate(u0[None], g[None, work], b[None, work],
                              np.arange(work.size)[None])
        if not ok[0]:
            return None  # even the working set has no feasible point
        x = x[0]
        slack = g @ x - b
        if slack.min() >= -1e-7:
            return x
        tight = work[np.abs(slack[work]) <= 1e-7]
        worst = [int(k) for k in np.argsort(slack) if slack[k] < -1e-7 and k not in tight]
        work = np.concatenate([tight, worst[:max(1, CANDIDATES - tight.size)]]).astype(int)
    return None


def barrier_bound(cons: Constraints, lam: float) -> FloatArray:
    """The least ∇h·u each barrier allows: −λ s h / (1 − h/h_max), the seed's ė = −λe near
    the barrier and no bound at all (−inf) from the edge of sensing on, so that a barrier
    comes into sensing without a jump of the command."""
    room = 1.0 - cons.h / np.where(cons.h_max > 0.0, cons.h_max, np.inf)
    live = np.isfinite(cons.h) & (room > 0.0)
    return np.where(live, -lam * cons.share * cons.h / np.where(live, room, 1.0), -np.inf)


def barrier_velocity(u_c: FloatArray, cons: Constraints, lam: float
                     ) -> tuple[FloatArray, FloatArray]:
    """(u (N,3), nearness (N,)) of the scheme: escape, then the filter."""
    bound = barrier_bound(cons, lam)
    u_n, nearness = escape_velocity(u_c, cons, bound, lam)
    u = safe_velocity(u_n, cons.grad, bound)
    if u is u_n:
        return u, nearness
    # never faster than u_n (or than the slowest safe velocity u*, on a crossed barrier):
    # between two barriers at a small angle the optimum runs far along their intersection.
    # u is pulled toward u* (0 where no barrier is crossed): a mix of two feasible velocities
    # is feasible, and the pull is continuous
    speed, cap = np.linalg.norm(u, axis=1), np.linalg.norm(u_n, axis=1)
    over = speed > cap
    if over.any():
        least = safe_velocity(np.zeros_like(u), cons.grad, bound)
        floor = np.linalg.norm(least, axis=1)
        gap = np.linalg.norm(u - least, axis=1)
        theta = np.clip((np.maximum(cap, floor) - floor) / np.maximum(gap, 1e-300), 0.0, 1.0)
        theta = np.where(over, theta, 1.0)
        u = least + theta[:, None] * (u - least)
    return u, nearness


def sensing_for(obstacles: ObstacleSet, params):
    """What an agent computes from what it senses, for `params.avoidance`: the seed's one
    attended obstacle (`tasks.Attention`) or every barrier (`Barriers`)."""
    from agents.control.tasks import Attention

    if params.avoidance == "barrier":
        return Barriers(obstacles, params.security_m, params.semi_axes_m, params.agent_security,
                        params.sensing_range_m, params.lag_s)
    return Attention(obstacles, params.security_m, params.semi_axes_m, params.agent_security,
                     params.sensing_range_m)
