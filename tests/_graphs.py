"""Random connected graphs and a tiny ideal-integrator consensus loop, for the law tests."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

from agents.assemble import neighbour_table
from agents.control import graph as g
from agents.control.consensus import (
    consensus_error,
    finite_time_velocity,
    predefined_time_velocity,
)


@st.composite
def connected_graphs(draw, min_n: int = 3, max_n: int = 8):
    """(n, edges): a random spanning tree plus random extra edges."""
    n = draw(st.integers(min_n, max_n))
    edges = [(i, draw(st.integers(0, i - 1))) for i in range(1, n)]
    have = {frozenset(e) for e in edges}
    for _ in range(draw(st.integers(0, n))):
        i, j = draw(st.integers(0, n - 1)), draw(st.integers(0, n - 1))
        if i != j and frozenset((i, j)) not in have:
            have.add(frozenset((i, j)))
            edges.append((i, j))
    return n, edges


def formation_error(qv: np.ndarray) -> float:
    return float(np.linalg.norm(qv - qv.mean(axis=0), axis=1).max())


def run_consensus(n, edges, qv0, law, *, k=0.5, k_f=20.0, tf_s=4.0, dt=1e-3, t_end=None):
    """Euler-integrate the virtual agents under one law; returns (t, error per step, qv)."""
    a = g.adjacency(n, edges)
    idx, w = neighbour_table(a)
    qv = np.array(qv0, dtype=np.float64)
    e0 = consensus_error(qv, qv[idx], w)
    steps = round((t_end if t_end is not None else tf_s) / dt)
    errs = np.empty(steps + 1)
    errs[0] = formation_error(qv)
    for s in range(steps):
        ev = consensus_error(qv, qv[idx], w)
        if law == "predefined":
            u = predefined_time_velocity(ev, e0, s * dt, tf_s, k_f)
        elif law == "finite":
            u = finite_time_velocity(ev, k)
        else:  # linear consensus, for contrast
            u = k * ev
        qv = qv + dt * u
        errs[s + 1] = formation_error(qv)
    return np.arange(steps + 1) * dt, errs, qv
