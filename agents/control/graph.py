"""Communication graph: adjacency, Laplacian, connectivity (Section 2.1).

Agents are indexed 0..N-1 here; the mapping from the config's agent ids to indices is the
caller's. Edges are undirected: ``(i, j, w)`` sets ``a_ij = a_ji = w``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    import scipy.sparse as sp

# scipy.sparse is imported only by the functions that return a sparse matrix (the simulator's,
# for fleets of thousands): a live process (agent, mock, launcher, dashboard) checks its config
# and finds its neighbours with plain numpy, and starts about 0.2 s of CPU sooner.


class Csr(NamedTuple):
    """A symmetric adjacency in compressed sparse rows, numpy only: row i's neighbours are
    indices[indptr[i]:indptr[i+1]] (ascending), their weights the same slice of data."""

    indptr: NDArray[np.int64]
    indices: NDArray[np.int64]
    data: NDArray[np.float64]
    n: int

    def toarray(self) -> NDArray[np.float64]:
        out = np.zeros((self.n, self.n))
        rows = np.repeat(np.arange(self.n), np.diff(self.indptr))
        out[rows, self.indices] = self.data
        return out


def _checked(n: int, edges: Sequence[tuple[int, int]], weights: Sequence[float] | None
             ) -> tuple[list[int], list[int], list[float]]:
    if weights is None:
        weights = [1.0] * len(edges)
    if len(weights) != len(edges):
        raise ValueError("one weight per edge")
    seen: set[tuple[int, int]] = set()
    rows, cols, vals = [], [], []
    for (i, j), w in zip(edges, weights, strict=True):
        if not (0 <= i < n and 0 <= j < n):
            raise ValueError(f"edge ({i}, {j}) names an agent outside 0..{n - 1}")
        if i == j:
            raise ValueError(f"self-loop on agent {i}")
        if not (w > 0 and np.isfinite(w)):
            raise ValueError(f"edge ({i}, {j}) has weight {w}; weights must be positive")
        key = (min(i, j), max(i, j))
        if key in seen:
            raise ValueError(f"edge ({i}, {j}) given twice")
        seen.add(key)
        rows += [i, j]
        cols += [j, i]
        vals += [float(w), float(w)]
    return rows, cols, vals


def csr(n: int, edges: Sequence[tuple[int, int]], weights: Sequence[float] | None = None
        ) -> Csr:
    """`adjacency` as a numpy-only `Csr` (same checks, same rows)."""
    rows, cols, vals = _checked(n, edges, weights)
    r, c, v = np.array(rows, np.int64), np.array(cols, np.int64), np.array(vals, float)
    order = np.lexsort((c, r))
    indptr = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(r, minlength=n), out=indptr[1:])
    return Csr(indptr, c[order], v[order], n)


def adjacency(
    n: int, edges: Sequence[tuple[int, int]], weights: Sequence[float] | None = None
) -> sp.csr_matrix:
    """Symmetric weighted adjacency matrix A (N×N, sparse) of an undirected graph.

    Raises ValueError on a self-loop, an index out of range, a non-positive weight or a
    repeated edge.
    """
    import scipy.sparse as sp

    rows, cols, vals = _checked(n, edges, weights)
    return sp.csr_matrix((vals, (rows, cols)), shape=(n, n))


def _rows(a) -> tuple[NDArray, NDArray, NDArray, int]:
    """(indptr, indices, data, n) of a `Csr`, a scipy sparse matrix or a dense array."""
    if isinstance(a, Csr):
        return a.indptr, a.indices, a.data, a.n
    if isinstance(a, np.ndarray):
        n = a.shape[0]
        r, c = np.nonzero(a)
        indptr = np.zeros(n + 1, np.int64)
        np.cumsum(np.bincount(r, minlength=n), out=indptr[1:])
        return indptr, c.astype(np.int64), a[r, c].astype(float), n
    a = a.tocsr()
    return a.indptr, a.indices, a.data, a.shape[0]


def laplacian(a) -> sp.csr_matrix:
    """L = Δ − A with Δ = diag(Σ_j a_ij) (Section 2.1)."""
    import scipy.sparse as sp

    a = sp.csr_matrix(a.toarray() if isinstance(a, Csr) else a)
    deg = np.asarray(a.sum(axis=1)).ravel()
    return sp.csr_matrix(sp.diags(deg) - a)


def laplacian_dense(a) -> NDArray[np.float64]:
    """L = Δ − A as a dense array (numpy only)."""
    m = a.toarray() if isinstance(a, Csr) else (a if isinstance(a, np.ndarray)
                                                 else a.toarray())
    return np.diag(m.sum(axis=1)) - m


def components(a) -> NDArray[np.int64]:
    """Connected-component label of each agent (0, 1, ... in order of each component's first
    agent), by breadth-first search over the symmetric adjacency. Plain numpy: every process
    checks its config, and scipy.sparse.csgraph would add a tenth of a second to each start."""
    indptr, indices, _, n = _rows(a)
    labels = np.full(n, -1, np.int64)
    comp = 0
    for start in range(n):
        if labels[start] >= 0:
            continue
        labels[start] = comp
        frontier = np.array([start])
        while frontier.size:
            nb = np.concatenate([indices[indptr[i]:indptr[i + 1]] for i in frontier])
            nb = np.unique(nb[labels[nb] < 0])
            labels[nb] = comp
            frontier = nb
        comp += 1
    return labels


def is_connected(a) -> bool:
    """True when every agent can reach every other (one connected component)."""
    return bool(components(a).max(initial=0) == 0)


def laplacian_spectrum(a) -> NDArray[np.float64]:
    """Eigenvalues of L in ascending order (dense; meant for config checks, N up to ~2000)."""
    return np.linalg.eigvalsh(laplacian_dense(a))


def algebraic_connectivity(a) -> float:
    """λ₂(L), the Fiedler value: > 0 exactly when the graph is connected."""
    ev = laplacian_spectrum(a)
    return float(ev[1]) if ev.size > 1 else 0.0


def neighbour_lists(a) -> list[tuple[NDArray[np.int64], NDArray[np.float64]]]:
    """For each agent i, (indices of its neighbours, their weights a_ij)."""
    indptr, indices, data, n = _rows(a)
    return [(np.asarray(indices[indptr[i]:indptr[i + 1]], np.int64),
             np.asarray(data[indptr[i]:indptr[i + 1]], np.float64)) for i in range(n)]
