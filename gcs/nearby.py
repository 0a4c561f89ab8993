"""What each agent of a large simulated fleet attends to, found without looking at everyone.

The live agent attends to the most urgent of everything it senses (`agents.control.tasks`):
among the fixed obstacles within sensing range, the nearest surface; among the other agents
within sensing range (‖d‖ ≤ R), the one of least ellipsoid pseudo-distance dᵀEd (16). For a
fleet of thousands the simulator cannot compare every pair every step, so it keeps a neighbour
list across steps (a Verlet list) that provably holds the answer:

- Each agent's list is its K nearest others by the ellipsoid's own metric: a k-d tree over the
  positions scaled by 1/a, 1/b, 1/c, where dᵀEd is the squared Euclidean distance, built from
  positions p₀ and kept across steps.
- Since the build a pair's scaled distance has changed by at most the two agents' motions over
  the least semi-axis. An agent not in i's list was at least r_K (the K-th listed one's scaled
  distance) from i at the build, so it is at least cut = r_K − (motion_i + the largest motion)
  / the least axis now. The most urgent listed agent that i senses, at scaled distance s, is the
  answer whenever s < cut. With none sensed, nobody can be within sensing range if its scaled
  bound is below cut. A list that found fewer than K within reach is complete to that reach.
- Rows whose lists cannot vouch for their answer are answered from every agent that can be in
  sensing range (a ball query of the build's tree, widened by the same motions). When more
  than 1 % of the rows are such, the lists are built afresh.
- The fixed obstacles: an agent that was a distance d beyond sensing range from the nearest
  surface at the build cannot sense one until it has moved d (every shape's signed distance
  is 1-Lipschitz), so only the rows that have are searched (all shapes, `ObstacleSet`).
- An agent with a non-finite position senses nothing and is sensed by nobody, as when every
  agent is compared with every other.

The answer is the one comparing every agent with every other gives (`tests/test_nearby.py`
holds the two together), up to ties: where two agents are exactly as urgent, either may be
chosen, as a live agent's choice among equally urgent beacons depends on their order. At
10,000 agents it costs a small fraction of the comparison.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from agents.control.tasks import (
    Attention,
    Chosen,
    choose,
    fixed_chosen,
    nearest_agent,
    nearest_fixed,
)

FloatArray = NDArray[np.float64]
LIST_K = 10  # others listed per agent
SKIN_M = 0.3  # the lists reach this much beyond sensing range (scaled as the ellipsoid's axes)
BALL_MAX_SHARE = 0.01  # more rows than this whose lists may miss the answer: rebuilt
FAR_M = 1e9  # where an agent without a finite position is put for the search
COLUMNS_LISTED = 4  # columns listed per agent, among columns only


class NearbyAttention:
    """`Attention.attend` for a large fleet with the seed's avoidance: `attend(pos)` gives
    what every agent of pos (N,3) attends to, with agent i keyed K_fixed + i."""

    def __init__(self, attention: Attention, k: int = LIST_K, skin_m: float = SKIN_M):
        self.att = attention
        self.k, self.skin_m = int(k), float(skin_m)
        axes = np.asarray(attention.semi_axes_m, float)
        self.scale = 1.0 / axes  # scaled: |S d|² = dᵀEd
        self.inv_min = 1.0 / float(axes.min())  # a metre of motion is at most this, scaled
        self.range_s = attention.sensing_range_m * self.inv_min  # ‖d‖ ≤ R ⇒ |Sd| ≤ this
        self.reach_s = self.range_s + self.skin_m * self.inv_min  # what a list looks for
        self.p0: FloatArray | None = None
        self.builds = 0  # how often the lists were built (for the bench)
        self.ball_rows = 0  # rows answered by a ball query

    # ---- the lists ---------------------------------------------------------------------
    def _build(self, pos: FloatArray) -> None:
        n = pos.shape[0]
        k = min(self.k, n - 1)
        self.p0 = pos.copy()
        self.tree = cKDTree(pos * self.scale, balanced_tree=False, compact_nodes=False)
        dist, idx = self.tree.query(pos * self.scale, k=k + 1, distance_upper_bound=self.reach_s)
        dist, idx = without_self(dist, idx)
        self.listed = np.isfinite(dist)
        self.idx = np.where(self.listed, idx, 0).astype(np.int64)
        # an unlisted agent was at least this far (scaled) at the build
        self.far_s = np.where(self.listed[:, -1], dist[:, -1], self.reach_s)
        obs = self.att.obstacles
        # how far each agent may move before it can sense a fixed obstacle (NaN: at once)
        self.slack_m = obs.nearest_each(pos)[1] - self.att.sensing_range_m if obs.k else \
            np.full(n, np.inf)
        # among columns only: each agent's COLUMNS_LISTED nearest, and how near any other was
        self.columns = obs.columns_nearest(pos, COLUMNS_LISTED) if obs.k else None
        self.builds += 1

    def _moved(self, pos: FloatArray) -> FloatArray | None:
        """How far each agent is from where the lists were built; None: build them."""
        if self.p0 is None or self.p0.shape != pos.shape:
            return None
        d = pos - self.p0
        moved = np.sqrt(np.einsum("ij,ij->i", d, d))
        return moved if np.isfinite(moved).all() else None

    # ---- the answer --------------------------------------------------------------------
    def attend(self, pos: FloatArray) -> Chosen:
        n = pos.shape[0]
        if n < 2:
            return self.att.attend_all(pos)
        lost = ~np.isfinite(pos).all(axis=1)
        if lost.any():  # out of everyone's reach, each far from the others; then senses nothing
            pos = pos.copy()
            pos[lost] = FAR_M * (1.0 + np.arange(n)[lost, None] * np.array([1.0, 0.0, 0.0]))
            got = self._attend(pos)
            return _scatter(got, np.flatnonzero(lost), Chosen.none(int(lost.sum())))
        return self._attend(pos)

    def _attend(self, pos: FloatArray) -> Chosen:
        n = pos.shape[0]
        moved = self._moved(pos)
        if moved is None:
            self._build(pos)
            moved = np.zeros(n)
        chosen, bad = self._agents(pos, moved)
        if bad.size > max(4.0, BALL_MAX_SHARE * n):  # many lists may miss the answer: afresh
            self._build(pos)
            moved = np.zeros(n)
            chosen, bad = self._agents(pos, moved)
        if bad.size:  # those rows by a ball query
            chosen = self._by_ball(pos, chosen, bad, moved)
        return choose(self._fixed(pos, moved), chosen)

    def _agents(self, pos: FloatArray, moved: FloatArray
                ) -> tuple[Chosen, NDArray[np.int64]]:
        """What the lists give, and the rows whose answer they cannot vouch for."""
        att, n_fixed = self.att, self.att.obstacles.k
        keys = n_fixed + np.arange(pos.shape[0], dtype=np.int64)
        cols = pos.T.copy()  # the listed others' coordinates, gathered axis by axis
        other = (cols[0].take(self.idx), cols[1].take(self.idx), cols[2].take(self.idx))
        got = nearest_agent(pos, other, self.listed, n_fixed + self.idx, keys, att.semi_axes_m,
                            att.agent_security, att.sensing_range_m)
        # a pair's scaled distance has changed by at most (its two motions) / the least axis,
        # so an unlisted agent is now at least `cut` from agent i
        cut = self.far_s - (moved + moved.max()) * self.inv_min
        # the chosen one's scaled distance √(dᵀEd) = √(s + 1); none sensed: nobody may be
        # within sensing range (scaled, range_s)
        rho = got.margin * att.agent_security + att.agent_security
        sd = np.sqrt(np.maximum(np.copysign(rho * rho, rho) + 1.0, 0.0))
        bound = np.where(got.key >= 0, sd, self.range_s)
        return got, np.flatnonzero(~(bound < cut))

    def _by_ball(self, pos: FloatArray, chosen: Chosen, rows: NDArray[np.int64],
                 moved: FloatArray) -> Chosen:
        """Rows answered from every agent that can be within sensing range: from the build's
        tree, every one within range plus both motions of where the row's agent was."""
        att, n_fixed = self.att, self.att.obstacles.k
        reach = self.range_s + (moved[rows] + moved.max()) * self.inv_min
        lists = self.tree.query_ball_point(self.p0[rows] * self.scale, reach)
        width = max(1, max(len(x) for x in lists))
        idx = np.zeros((rows.size, width), np.int64)
        ok = np.zeros((rows.size, width), bool)
        for i, (row, found) in enumerate(zip(rows, lists, strict=True)):
            found = [j for j in found if j != row]
            idx[i, :len(found)], ok[i, :len(found)] = found, True
        sub = nearest_agent(pos[rows], np.take(pos, idx, axis=0), ok, n_fixed + idx,
                            n_fixed + rows, att.semi_axes_m, att.agent_security,
                            att.sensing_range_m)
        self.ball_rows += int(rows.size)
        return _scatter(chosen, rows, sub)

    def _fixed(self, pos: FloatArray, moved: FloatArray) -> Chosen:
        """The fixed obstacles, searched only for the agents that may sense one."""
        n = pos.shape[0]
        rows = np.flatnonzero(~(self.slack_m > moved))  # NaN slack: searched
        if not rows.size:
            return Chosen.none(n)
        every = rows.size == n
        sub = self._fixed_listed(pos, rows, moved) if self.columns is not None else None
        if sub is None:
            sub = nearest_fixed(pos if every else pos[rows], self.att.obstacles,
                                self.att.security_m, self.att.sensing_range_m)
        return sub if every else _scatter(Chosen.none(n), rows, sub)

    def _fixed_listed(self, pos: FloatArray, rows: NDArray[np.int64], moved: FloatArray
                      ) -> Chosen | None:
        """The nearest column of `rows` from each one's listed columns, where the lists vouch
        for it: a radial distance changes no faster than the agent moves, so an unlisted column
        is now at least (its build distance − the motion) away. None: work them all out."""
        listed, far = self.columns
        got = self.att.obstacles.columns_among(pos[rows], listed[rows])
        if got is None:
            return None
        k, signed, normal = got
        if not (signed < far[rows] - moved[rows]).all():
            return None
        return fixed_chosen(k, signed, normal, self.att.security_m, self.att.sensing_range_m)


def without_self(dist: FloatArray, idx: NDArray) -> tuple[FloatArray, NDArray]:
    """A k-d tree's k + 1 nearest of each of its own points (N, k+1), less the point itself:
    wherever it came (points at one place come in any order), or the last if it did not come
    (more than k at one place)."""
    n, k1 = idx.shape
    own = idx == np.arange(n)[:, None]
    drop = np.where(own.any(axis=1), own.argmax(axis=1), k1 - 1)
    keep = np.ones(idx.shape, bool)
    keep[np.arange(n), drop] = False
    return dist[keep].reshape(n, k1 - 1), idx[keep].reshape(n, k1 - 1)


def _scatter(base: Chosen, rows: NDArray[np.int64], sub: Chosen) -> Chosen:
    """base with its rows `rows` replaced by sub's."""
    out = [np.array(a, copy=True) for a in base]
    for a, b in zip(out, sub, strict=True):
        a[rows] = b
    return Chosen(*out)
