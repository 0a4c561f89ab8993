"""Random starts and random graphs for `gcs sim`'s studies (re-exported by gcs.sim)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agents.assemble import control_params, obstacle_shapes
from agents.config import FleetConfig

FloatArray = NDArray[np.float64]


def random_graph(cfg: FleetConfig, seed: int) -> FleetConfig:
    """`cfg` with the connected graph of `simulation.random_graph_edges` edges that random
    start `seed` flies (a uniformly random spanning tree, by a random walk, then edges drawn
    uniformly from the rest); `cfg` itself where the config asks for none."""
    m = cfg.simulation.random_graph_edges
    if m is None:
        return cfg
    ids = cfg.ids
    n = len(ids)
    rng = np.random.default_rng([seed, 0x6EAF])  # not the start's own stream
    at = int(rng.integers(n))
    seen, edges = {at}, set()
    while len(seen) < n:  # Aldous-Broder: the first entry of each node is a tree edge
        nxt = int(rng.integers(n - 1))
        nxt += nxt >= at
        if nxt not in seen:
            seen.add(nxt)
            edges.add((min(at, nxt), max(at, nxt)))
        at = nxt
    rest = [(a, b) for a in range(n) for b in range(a + 1, n) if (a, b) not in edges]
    for k in rng.permutation(len(rest))[:max(0, m - len(edges))]:
        edges.add(rest[k])
    graph = cfg.graph.model_copy(update={"edges": [(ids[a], ids[b], 1.0)
                                                   for a, b in sorted(edges)]})
    return cfg.model_copy(update={"graph": graph})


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
