"""Communication graph: adjacency, Laplacian, connectivity (Section 2.1).

Agents are indexed 0..N-1 here; the mapping from the config's agent ids to indices is the
caller's. Edges are undirected: ``(i, j, w)`` sets ``a_ij = a_ji = w``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray


def adjacency(
    n: int, edges: Sequence[tuple[int, int]], weights: Sequence[float] | None = None
) -> sp.csr_matrix:
    """Symmetric weighted adjacency matrix A (N×N, sparse) of an undirected graph.

    Raises ValueError on a self-loop, an index out of range, a non-positive weight or a
    repeated edge.
    """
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
    return sp.csr_matrix((vals, (rows, cols)), shape=(n, n))


def laplacian(a: sp.spmatrix | NDArray[np.float64]) -> sp.csr_matrix:
    """L = Δ − A with Δ = diag(Σ_j a_ij) (Section 2.1)."""
    a = sp.csr_matrix(a)
    deg = np.asarray(a.sum(axis=1)).ravel()
    return sp.csr_matrix(sp.diags(deg) - a)


def components(a: sp.spmatrix | NDArray[np.float64]) -> NDArray[np.int64]:
    """Connected-component label of each agent (0, 1, ... in order of each component's first
    agent), by breadth-first search over the symmetric adjacency. Plain numpy: every process
    checks its config, and scipy.sparse.csgraph would add a tenth of a second to each start."""
    a = sp.csr_matrix(a)
    n = a.shape[0]
    labels = np.full(n, -1, np.int64)
    indptr, indices = a.indptr, a.indices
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


def is_connected(a: sp.spmatrix | NDArray[np.float64]) -> bool:
    """True when every agent can reach every other (one connected component)."""
    return bool(components(a).max(initial=0) == 0)


def laplacian_spectrum(a: sp.spmatrix | NDArray[np.float64]) -> NDArray[np.float64]:
    """Eigenvalues of L in ascending order (dense; meant for config checks, N up to ~2000)."""
    lap = laplacian(a).toarray()
    return np.linalg.eigvalsh(lap)


def algebraic_connectivity(a: sp.spmatrix | NDArray[np.float64]) -> float:
    """λ₂(L), the Fiedler value: > 0 exactly when the graph is connected."""
    ev = laplacian_spectrum(a)
    return float(ev[1]) if ev.size > 1 else 0.0


def neighbour_lists(a: sp.spmatrix) -> list[tuple[NDArray[np.int64], NDArray[np.float64]]]:
    """For each agent i, (indices of its neighbours, their weights a_ij)."""
    a = sp.csr_matrix(a)
    return [
        (a.indices[a.indptr[i] : a.indptr[i + 1]].astype(np.int64),
         a.data[a.indptr[i] : a.indptr[i + 1]].astype(np.float64))
        for i in range(a.shape[0])
    ]
