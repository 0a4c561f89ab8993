"""Routes round obstacles for the planned detours (`agents.control.plan`): the way an agent
must go, found on a grid, to start the plan's descent from.

The plan's descent is local. Where a straight path runs between two columns whose security
distances overlap, the penalty's gradients from the two faces balance in the gap, and the
descent settles there, short of the level by the gap's width: a plan the barrier will not let
the agent fly (it holds every obstacle at R at once), so the agent stops in the gap for good
(the live config's random starts 0, 2, 3, 15, 17, 25 and 27, each one agent held between o1
and o5). Which side of an obstacle a path goes round is a global choice. So, for an agent
whose descended plan still cuts that deep, a shortest path through the free space (the cells
at least the agent's level from every surface, 26-connected, scipy's Dijkstra) gives the way
round, and its fit on the detour's windows is the descent's new start.

Deterministic (a grid fixed by the inputs, ties broken by scipy's order), so every agent that
holds the same inputs finds the same route. Pure numpy and scipy; no I/O.
"""

from __future__ import annotations

import itertools

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.csgraph import dijkstra

from agents.control.obstacles import ObstacleSet

FloatArray = NDArray[np.float64]

CELL_M = 0.25  # the grid's pitch
MARGIN_M = (3.0, 3.0, 1.0)  # the grid reaches this far round the starts and the slots
MAX_CELLS = 400_000  # a wider world gets a coarser grid
# the 13 of the 26 neighbour steps with a positive first non-zero index: each edge once
_STEPS = np.array([d for d in itertools.product((-1, 0, 1), repeat=3)
                   if d > (0, 0, 0)], np.int64)


class Grid:
    """The cells of the box round `points` (inside `box` and above `z_floor`, where given),
    and each cell's clearance: the least signed distance to any obstacle's surface."""

    def __init__(self, points: FloatArray, obs: ObstacleSet,
                 box: tuple[FloatArray, FloatArray] | None = None,
                 z_floor_m: float | None = None):
        lo = points.min(axis=0) - MARGIN_M
        hi = points.max(axis=0) + MARGIN_M
        if box is not None:
            lo, hi = np.maximum(lo, np.minimum(box[0], points.min(axis=0))), \
                np.minimum(hi, np.maximum(box[1], points.max(axis=0)))
        if z_floor_m is not None:
            lo[2] = max(lo[2], min(z_floor_m, float(points[:, 2].min())))
        pitch = CELL_M
        while np.prod(np.floor((hi - lo) / pitch) + 1) > MAX_CELLS:
            pitch *= 1.5
        self.lo, self.pitch = lo, pitch
        self.shape = tuple(int(k) for k in np.floor((hi - lo) / pitch) + 1)
        axes = [lo[i] + pitch * np.arange(self.shape[i]) for i in range(3)]
        self.centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        self.clearance = obs.query(self.centres)[0].min(axis=1) if obs.k else \
            np.full(len(self.centres), np.inf)
        self._graphs: dict[float, sp.csr_matrix] = {}

    def index(self, p: FloatArray) -> int:
        """The cell nearest to p (3,)."""
        ijk = np.clip(np.rint((p - self.lo) / self.pitch), 0, np.array(self.shape) - 1)
        return int(np.ravel_multi_index(tuple(ijk.astype(np.int64)), self.shape))

    def route(self, a: FloatArray, b: FloatArray, level: float) -> FloatArray | None:
        """The shortest polyline (M,3) from a to b through the cells at least `level` from
        every surface (a's and b's own cells always open); None where none connects them."""
        ia, ib = self.index(a), self.index(b)
        free = self.clearance >= level
        if not (free[ia] and free[ib]):
            free[[ia, ib]] = True
            graph = self._graph(free)
        else:  # the common case: one graph per level, kept
            graph = self._graphs.get(level)
            if graph is None:
                graph = self._graphs[level] = self._graph(free)
        dist, pred = dijkstra(graph, directed=False, indices=ia, return_predecessors=True)
        if not np.isfinite(dist[ib]):
            return None
        chain = [ib]
        while chain[-1] != ia:
            chain.append(int(pred[chain[-1]]))
        return np.vstack([a, self.centres[chain[::-1]][1:-1], b])

    def _graph(self, free: NDArray[np.bool_]) -> sp.csr_matrix:
        """The free cells' 26-neighbour graph, weighted by the steps' lengths."""
        shape = np.array(self.shape)
        ijk = np.stack(np.unravel_index(np.arange(free.size), self.shape), axis=1)
        rows, cols, wts = [], [], []
        for step in _STEPS:
            nxt = ijk + step
            ok = free & np.all((nxt >= 0) & (nxt < shape), axis=1)
            src = np.flatnonzero(ok)
            dst = np.ravel_multi_index(tuple(nxt[src].T), self.shape)
            keep = free[dst]
            rows.append(src[keep])
            cols.append(dst[keep])
            wts.append(np.full(int(keep.sum()), self.pitch * float(np.linalg.norm(step))))
        n = free.size
        return sp.csr_matrix((np.concatenate(wts), (np.concatenate(rows),
                                                     np.concatenate(cols))), shape=(n, n))


def along(route: FloatArray, share: FloatArray) -> FloatArray:
    """Points (S,3) at the shares (S,) of the route's length."""
    seg = np.linalg.norm(np.diff(route, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    at = np.asarray(share) * cum[-1]
    return np.stack([np.interp(at, cum, route[:, c]) for c in range(3)], axis=1)


def fit_detour(route: FloatArray, q0: FloatArray, slot: FloatArray, phi: FloatArray,
               wts: FloatArray) -> FloatArray:
    """The detour rows b (K,3) on the windows whose weights at the samples are wts (S,K) that
    come nearest (least squares) to flying the route at the straight path's pace: at the
    sample where the straight path has done φ of the way, the route's point at φ of its
    length."""
    target = along(route, phi) - (q0[None] + (slot - q0)[None] * phi[:, None])
    return np.linalg.lstsq(wts, target, rcond=None)[0]
