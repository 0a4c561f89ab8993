"""The avoidance task: task error e_o and Jacobian J of the obstacle an agent attends to.

Fixed obstacles (13)–(15): ρ = signed distance to the nearest surface point, J = the outward
unit normal (= (q − q_o)ᵀ/ρ outside), e_o = ρ − R.

Other agents (16)–(17), a prolate safety ellipsoid E = diag(1/a², 1/b², 1/c²) about the other
agent: s = dᵀ E d − 1, ρ = √s, J = (E d)ᵀ / ρ, e_o = ρ − R_a. (16) is imaginary inside the
ellipsoid (s < 0, already in collision) and its push-out speed −λ e_o / ‖J‖ = λ(R_a − ρ)ρ/‖Ed‖
fades to 0 at its surface. We clamp ρ from below at R_a/2, where the factor (R_a − ρ)ρ peaks:
closer than that (and inside the ellipsoid) the push-out is λR_a²/(4‖Ed‖), continuous at the
clamp and growing as the agents get closer (the velocity limits cap it), and nothing is NaN.
Coincident agents (d = 0) are separated along ±x by the order of their keys.

The seed attends to one obstacle at a time, "the nearest". Metric distance and the ellipsoid's
pseudo-distance are not comparable, so obstacles of both kinds are ranked by `margin` = e_o/R
(0 at the security boundary, −1 at contact): the most urgent is "nearest". `key` identifies the
obstacle (fixed obstacle k → k, agent j → n_fixed + j) so the controller can tell when it
changes identity.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from agents.control.obstacles import ObstacleSet

FloatArray = NDArray[np.float64]
_X_AXIS = np.array([1.0, 0.0, 0.0])
_X_AXIS.setflags(write=False)


class Chosen(NamedTuple):
    """The one obstacle each agent attends to. (A NamedTuple: immutable, and built every
    control period at a fraction of a frozen dataclass's cost.)"""

    key: NDArray[np.int64]  # (N,) −1 when nothing is sensed
    e_o: FloatArray  # (N,) task error (inf when nothing is sensed)
    jac: FloatArray  # (N,3) Jacobian row
    margin: FloatArray  # (N,) e_o / R for ranking, inf when nothing is sensed

    @staticmethod
    def none(n: int) -> Chosen:
        return Chosen(np.full(n, -1, np.int64), np.full(n, np.inf),
                      np.tile([1.0, 0.0, 0.0], (n, 1)), np.full(n, np.inf))


def nearest_fixed(
    pos_enu_m: FloatArray, obstacles: ObstacleSet | Sequence, security_m: float,
    sensing_range_m: float,
) -> Chosen:
    """The nearest fixed obstacle within sensing range (13)–(15). pos (N,3)."""
    n = pos_enu_m.shape[0]
    if not isinstance(obstacles, ObstacleSet):
        obstacles = ObstacleSet(list(obstacles))
    if obstacles.k == 0:
        return Chosen.none(n)
    return fixed_chosen(*obstacles.nearest_each(pos_enu_m), security_m, sensing_range_m)


def fixed_chosen(k: NDArray[np.int64], signed: FloatArray, normal: FloatArray,
                 security_m: float, sensing_range_m: float) -> Chosen:
    """`nearest_fixed`'s answer from each point's nearest obstacle (index, signed distance,
    normal), however that was found."""
    e_o = signed - security_m
    if signed.max() <= sensing_range_m:  # every one sensed (False with a NaN)
        return Chosen(key=k, e_o=e_o, jac=normal, margin=e_o / security_m)
    sensed = signed <= sensing_range_m
    return Chosen(
        key=np.where(sensed, k, -1),
        e_o=np.where(sensed, e_o, np.inf),
        jac=normal,
        margin=np.where(sensed, e_o / security_m, np.inf),
    )


def nearest_agent(
    pos_enu_m: FloatArray,
    other_pos_enu_m: FloatArray,
    other_valid: NDArray[np.bool_],
    other_key: NDArray[np.int64],
    self_key: NDArray[np.int64],
    semi_axes_m: tuple[float, float, float],
    security: float,
    sensing_range_m: float,
) -> Chosen:
    """The most urgent other agent through the safety ellipsoid (16)–(17).

    pos_enu_m (N,3); other_pos_enu_m (N,M,3) with other_valid (N,M) marking real slots (a live
    agent's fresh beacons, or the simulator's nearby agents; (1,M,3) when every agent sees the
    same set), or as a tuple of its three coordinates (N,M) each (a large fleet's gathered
    lists); other_key (N,M) and self_key (N,) the agents' keys.
    """
    n = pos_enu_m.shape[0]
    axes = other_pos_enu_m if isinstance(other_pos_enu_m, tuple) else None
    m = (axes[0] if axes is not None else other_pos_enu_m).shape[1]
    if m == 0:
        return Chosen.none(n)
    metric = _metric(semi_axes_m)
    if axes is not None and n * m <= SMALL_PAIRS:
        other_pos_enu_m = np.stack(axes, axis=-1)
    if n * m <= SMALL_PAIRS:  # a live agent's beacons: the fewest numpy calls
        d = pos_enu_m[:, None, :] - other_pos_enu_m  # (N,M,3); other may be (1,M,3), shared
        both = (d * d) @ metric  # (N,M,2): dᵀEd and ‖d‖²
        sensed = other_valid & (both[..., 1] <= sensing_range_m**2)
        s = np.where(sensed, both[..., 0] - 1.0, np.inf)  # inf: not sensed (never NaN)
        j = s.argmin(axis=1)
        rows = _rows(n)
        s_j, d_j, key = s[rows, j], d[rows, j], other_key[rows, j]
    else:  # a large fleet: per axis, (N,M) each (other may be (1,M,3), shared)
        if axes is None:
            axes = (other_pos_enu_m[..., 0], other_pos_enu_m[..., 1], other_pos_enu_m[..., 2])
        s_j, d_j, key = _nearest_per_axis(pos_enu_m, *axes, other_valid, other_key, metric,
                                          sensing_range_m)
    if s_j.min() <= 1e-12 - 1.0:  # coincident agents: s = −1 at d = 0
        coincident = (d_j * d_j).sum(axis=1) < 1e-18
        sign = np.where(self_key > key, 1.0, -1.0)
        d_j = np.where(coincident[:, None], np.stack(
            [sign * 1e-9, np.zeros(n), np.zeros(n)], axis=1), d_j)
    rho_raw = np.copysign(np.sqrt(np.abs(s_j)), s_j)  # inf where nothing is sensed
    rho = np.maximum(rho_raw, 0.5 * security)
    jac = d_j * metric[:, 0] / rho[:, None]
    e_o, margin = rho - security, (rho_raw - security) / security  # inf where none sensed
    if s_j.max() < np.inf:
        return Chosen(key=key, e_o=e_o, jac=jac, margin=margin)
    sensed_j = s_j < np.inf
    return Chosen(key=np.where(sensed_j, key, -1), e_o=e_o,
                  jac=np.where(sensed_j[:, None], jac, _X_AXIS), margin=margin)


def _nearest_per_axis(pos: FloatArray, ox: FloatArray, oy: FloatArray, oz: FloatArray,
                      valid: NDArray[np.bool_], other_key: NDArray[np.int64], metric: FloatArray,
                      sensing_range_m: float) -> tuple[FloatArray, FloatArray, NDArray]:
    """`nearest_agent`'s large-fleet arithmetic, given the others' coordinates per axis
    (N,M) each (or (1,M), shared): (s_j = dᵀEd − 1 of the chosen, inf for none; d_j (N,3);
    its key). In place where it can be: at 10,000 × 10 each (N,M) temporary costs about as
    much to allocate as to compute."""
    n, m = pos.shape[0], ox.shape[1]
    dx = np.subtract(pos[:, 0, None], ox)
    dy = np.subtract(pos[:, 1, None], oy)
    dz = np.subtract(pos[:, 2, None], oz)
    if dx.shape != (n, m):  # shared others: one table per row
        dx, dy, dz = (np.broadcast_to(a, (n, m)).copy() for a in (dx, dy, dz))
    dist2 = dx * dx
    s = dist2 * metric[0, 0]  # dᵀEd (16), summed axis by axis
    t = dy * dy
    dist2 += t
    t *= metric[1, 0]
    s += t
    np.multiply(dz, dz, out=t)
    dist2 += t
    t *= metric[2, 0]
    s += t
    s -= 1.0
    far = dist2 <= sensing_range_m**2
    np.logical_not(far, out=far)  # not sensed (NaN included): inf, never NaN
    if not valid.all():
        far |= ~valid
    np.copyto(s, np.inf, where=far)
    j = s.argmin(axis=1)
    flat = _row_starts(n, m) + j  # (row, j) in the flattened (N, M) tables
    d_j = np.stack([dx.ravel()[flat], dy.ravel()[flat], dz.ravel()[flat]], axis=1)
    return s.ravel()[flat], d_j, np.broadcast_to(other_key, (n, m)).ravel()[flat]


SMALL_PAIRS = 4096  # up to this many (agent, other) pairs `nearest_agent` takes the few-call
# path, above it the per-axis one. Measured on this 2-core machine: 1 × 6 pairs, 105 against
# 160 µs per call; 10,000 × 10, the (N,M,3) @ (3,2) product alone took 4.7 ms against 0.4 ms
# for the per-axis sums
_COINCIDENT = -np.sqrt(1.0 - 1e-12)  # ρ of dᵀEd = 1e-12: agents at one point


def _within(z: FloatArray, lo: float, hi: float) -> bool:
    """Every z finite and lo < z < hi; through a list when short (cheaper than numpy there)."""
    if z.shape[0] <= 32:
        v = z.tolist()
        return math.isfinite(sum(v)) and (not v or (min(v) > lo and max(v) < hi))
    return bool(np.isfinite(z).all() and (z.size == 0 or (z.min() > lo and z.max() < hi)))


def _min_max(a: FloatArray) -> tuple[float, float]:
    """(min, max) of a 1-D array without NaN; through a list when it is short (two numpy
    reductions cost more than the list)."""
    if a.shape[0] <= 32:
        v = a.tolist()
        return min(v), max(v)
    return float(a.min()), float(a.max())


@lru_cache(maxsize=64)
def _row_starts(n: int, m: int) -> NDArray[np.int64]:
    """Where each row starts in a flattened (n, m) array."""
    r = np.arange(n) * m
    r.setflags(write=False)
    return r


@lru_cache(maxsize=16)
def _rows(n: int) -> NDArray[np.int64]:
    r = np.arange(n)
    r.setflags(write=False)
    return r


@lru_cache(maxsize=64)
def _metric(semi_axes_m: tuple[float, float, float]) -> FloatArray:
    """(3,2): d² @ it gives dᵀEd (16) and ‖d‖² in one product."""
    a, b, c = semi_axes_m
    e = np.array([[1.0 / a**2, 1.0], [1.0 / b**2, 1.0], [1.0 / c**2, 1.0]])
    e.setflags(write=False)
    return e


def choose(*options: Chosen) -> Chosen:
    """Per agent, the most urgent of several (fixed obstacles, agents)."""
    best = options[0]
    for other in options[1:]:
        take = other.margin < best.margin
        if not np.count_nonzero(take):
            continue
        best = Chosen(
            key=np.where(take, other.key, best.key),
            e_o=np.where(take, other.e_o, best.e_o),
            jac=np.where(take[:, None], other.jac, best.jac),
            margin=np.where(take, other.margin, best.margin),
        )
    return best


FUSED_MAX_ROWS = 64  # above this the per-call overhead no longer dominates: the general path,
# whose (N, K) column pass and (N, M) agent pass do less work per element, is faster


class Attention:
    """What each agent attends to: `choose(nearest_fixed(...), nearest_agent(...))`, fixed
    obstacles and other agents together.

    When every fixed obstacle is a column or a sphere (the seed's worlds and the common case)
    both kinds are ranked in one pass over one (N, K+M) table: a column or sphere k is the
    point q_o,k with the weights (1, 1, 0) or (1, 1, 1) on d², an agent the same with the
    ellipsoid's E (16), and the margins of both are (copysign(√|dᵀWd + α|) − β)/γ with α = 0,
    β = r + R, γ = R for obstacles (ρ − R, (13)–(15)) and α = −1, β = γ = R_a for agents (16).
    The simulator's hot path for small fleets (at most FUSED_MAX_ROWS rows); the live agent
    calls the same. Anything the one pass does not cover (a polygon prism, a box, a point inside
    a column or sphere, or level with a bounded column's end) and large fleets go through the
    general functions; a test holds the two to the same answers.
    """

    def __init__(self, obstacles: ObstacleSet | Sequence, security_m: float,
                 semi_axes_m: tuple[float, float, float], agent_security: float,
                 sensing_range_m: float):
        self.obstacles = obstacles if isinstance(obstacles, ObstacleSet) \
            else ObstacleSet(list(obstacles))
        self.security_m, self.semi_axes_m = float(security_m), tuple(semi_axes_m)
        self.agent_security, self.sensing_range_m = float(agent_security), float(sensing_range_m)
        obs = self.obstacles
        k = obs.k
        self.fused = not obs._other  # only columns and spheres
        centre = np.zeros((k, 3))
        weight = np.zeros((k, 3))
        radius = np.zeros(k)
        for i, c, r in zip(obs._circ_idx, obs._circ_c, obs._circ_r, strict=True):
            centre[i, :2], weight[i] = c, (1.0, 1.0, 0.0)
            radius[i] = r
        for i, c, r in zip(obs._sph_idx, obs._sph_c, obs._sph_r, strict=True):
            centre[i], weight[i], radius[i] = c, (1.0, 1.0, 1.0), r
        self._z_lo, self._z_hi = obs._z_lo, obs._z_hi
        self._k = k
        self._fixed_pts = centre
        a, b, c = self.semi_axes_m
        e = np.array([1.0 / a**2, 1.0 / b**2, 1.0 / c**2])
        rs, ra = self.security_m, self.agent_security
        # per candidate: metric weights, range weights, α, β, 1/γ, floor of ρ, range² threshold
        self._fixed = (weight, weight, np.zeros(k), radius + rs, np.full(k, 1.0 / rs),
                       np.full(k, -np.inf), np.square(sensing_range_m + radius))
        self._agent = (e, np.ones(3), -1.0, ra, 1.0 / ra, 0.5 * ra, sensing_range_m**2)
        self._tables: dict[int, tuple] = {}
        self._all_pairs: dict[int, tuple] = {}

    def _table(self, m: int) -> tuple:
        """Per-candidate constants for K fixed obstacles then m agent slots."""
        got = self._tables.get(m)
        if got is None:
            fw, fr, fa, fb, fg, flo, fthr = self._fixed
            aw, ar, aa, ab, ag, alo, athr = self._agent
            wstack = np.stack([np.vstack([fw, np.tile(aw, (m, 1))]),
                               np.vstack([fr, np.tile(ar, (m, 1))])])[:, None]  # (2,1,K+m,3)
            alpha = np.concatenate([fa, np.full(m, aa)])
            # gathered per chosen candidate: metric weights (3), β, floor of ρ
            row = np.column_stack([wstack[0, 0], np.concatenate([fb, np.full(m, ab)]),
                                   np.concatenate([flo, np.full(m, alo)])])
            got = (wstack, alpha, np.concatenate([fb, np.full(m, ab)]),
                   np.concatenate([fg, np.full(m, ag)]), np.concatenate([fthr, np.full(m, athr)]),
                   row)
            for arr in got:
                arr.setflags(write=False)
            self._tables[m] = got
        return got

    def attend_all(self, pos_enu_m: FloatArray) -> Chosen:
        """Every agent of pos (N,3) senses every other (agent i has key K + i)."""
        n = pos_enu_m.shape[0]
        got = self._all_pairs.get(n)
        if got is None:
            alpha = self._table(n)[1]
            pen = np.where(np.eye(n, dtype=bool), np.inf, alpha[self._k:])
            pen = np.concatenate([np.broadcast_to(alpha[:self._k], (n, self._k)), pen], axis=1)
            valid = ~np.eye(n, dtype=bool)
            keys = np.broadcast_to(self._k + np.arange(n, dtype=np.int64), (n, n))
            for arr in (pen, valid):
                arr.setflags(write=False)
            pts = np.concatenate([self._fixed_pts, np.zeros((n, 3))])[None]  # agents: per call
            got = self._all_pairs[n] = (pen, valid, keys, self._k + _rows(n), pts)
        pen, valid, keys, self_key, pts = got
        if not self.fused or n > FUSED_MAX_ROWS:
            return self._general(pos_enu_m, pos_enu_m[None], valid, keys, self_key)
        pts[0, self._k:] = pos_enu_m  # read at once, never handed out
        return self._fused(pos_enu_m, pts, pen, None, n, self_key, valid, keys)

    def attend(self, pos_enu_m: FloatArray, other_pos_enu_m: FloatArray,
               other_valid: NDArray[np.bool_], other_key: NDArray[np.int64],
               self_key: NDArray[np.int64]) -> Chosen:
        """As `nearest_agent` takes them: pos (N,3), other (N,M,3) or (1,M,3) with valid (N,M)
        and keys (N,M), self_key (N,)."""
        n, m = pos_enu_m.shape[0], other_pos_enu_m.shape[1]
        if not self.fused or n > FUSED_MAX_ROWS:
            return self._general(pos_enu_m, other_pos_enu_m, other_valid, other_key, self_key)
        rows_other = other_pos_enu_m.shape[0]
        fixed = np.broadcast_to(self._fixed_pts, (rows_other, self._k, 3))
        pts = np.concatenate([fixed, other_pos_enu_m], axis=1)
        alpha = self._table(m)[1]
        pen = np.where(np.concatenate([np.ones((n, self._k), bool), other_valid], axis=1),
                       alpha, np.inf)
        keys = np.concatenate([np.broadcast_to(_rows(self._k), (n, self._k)), other_key], axis=1)
        return self._fused(pos_enu_m, pts, pen, keys, m, self_key, other_valid, other_key)

    def _general(self, pos, other, valid, other_key, self_key) -> Chosen:
        return choose(
            nearest_fixed(pos, self.obstacles, self.security_m, self.sensing_range_m),
            nearest_agent(pos, other, valid, other_key, self_key, self.semi_axes_m,
                          self.agent_security, self.sensing_range_m))

    def _fused(self, pos, pts, pen, keys, m, self_key, valid, other_key) -> Chosen:
        k = self._k
        if pts.shape[1] == 0:  # no obstacles and no other agent
            return Chosen.none(pos.shape[0])
        # every z finite (a NaN or ±inf z, weighted 0 for a column, would hide it) and strictly
        # between every bounded column's ends; a NaN x or y leaves its row unsensed either way
        if not _within(pos[:, 2], self._z_lo, self._z_hi):
            return self._general(pos, pts[:, k:], valid, other_key, self_key)
        wstack, _, beta, inv_g, thr, row = self._table(m)
        d = pos[:, None, :] - pts  # (N, K+m, 3)
        both = np.vecdot((d * d)[None], wstack)  # (2, N, K+m): dᵀWd, and the range metric
        x = np.where(both[1] <= thr, both[0] + pen, np.inf)  # inf: not sensed (never NaN)
        raw = np.copysign(np.sqrt(np.abs(x)), x)
        margin = (raw - beta) * inv_g
        j = margin.argmin(axis=1)
        n = pos.shape[0]
        flat = _row_starts(n, d.shape[1]) + j  # (row, j) in the flattened (N, K+m) tables
        m_j = margin.ravel()[flat]
        lo_j, hi_j = _min_max(m_j)  # m_j has no NaN: unsensed candidates are inf
        # a margin of −1 or less is contact: on or inside a column or sphere → the general path
        if lo_j <= -1.0 and k and margin[:, :k].min() <= -1.0:
            return self._general(pos, pts[:, k:], valid, other_key, self_key)
        raw_j, d_j, c = raw.ravel()[flat], d.reshape(-1, 3)[flat], row[j]
        key = j if keys is None else keys.ravel()[flat]
        if lo_j <= -1.0 and raw_j.min() <= _COINCIDENT:  # dᵀEd − 1 = −1 at d = 0
            coincident = (d_j * d_j).sum(axis=1) < 1e-18
            sign = np.where(self_key > key, 1.0, -1.0)
            d_j = np.where(coincident[:, None], np.stack(
                [sign * 1e-9, np.zeros(n), np.zeros(n)], axis=1), d_j)
        den = np.maximum(raw_j, c[:, 4])
        jac = d_j * c[:, :3] / den[:, None]
        e_o = den - c[:, 3]
        if hi_j < np.inf:
            return Chosen(key, e_o, jac, m_j)
        sensed = m_j < np.inf
        return Chosen(key=np.where(sensed, key, -1), e_o=e_o,
                      jac=np.where(sensed[:, None], jac, _X_AXIS), margin=m_j)
