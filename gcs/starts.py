"""Random starts and random graphs for `gcs sim`'s studies (re-exported by gcs.sim), the
same starts for `gcs launch --random-start`, and whether the mock's vehicles can take off for
a config's starts."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from agents.assemble import control_params, obstacle_shapes
from agents.config import ConfigError, FleetConfig, parse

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


def random_start_config(cfg: FleetConfig, data: dict[str, Any], seed: int, source: str
                        ) -> tuple[FleetConfig, dict[str, Any]]:
    """The fleet file `data` (of `cfg`) with the starts and graph of random start `seed`,
    those `gcs sim --random-start seed` flies, validated as a file is; and that file's data."""
    starts = random_starts(cfg, seed)
    data = copy.deepcopy(data)
    by_id = {a.id: k for k, a in enumerate(cfg.agents)}
    for a in data["agents"]:
        a["start_enu_m"] = [float(x) for x in starts[by_id[a["id"]]]]
    if cfg.simulation.random_graph_edges is not None:
        data["graph"]["edges"] = [[a, b, w] for a, b, w in random_graph(cfg, seed).graph.edges]
    return parse(data, f"{source} (random start {seed})"), data


def random_start_of_file(cfg: FleetConfig, path: str | Path, seed: int) -> FleetConfig:
    """The config of file `path` (`cfg`) with random start `seed` for `gcs launch|check
    --random-start`; ValueError says why it cannot be had: no start box, no start found, or
    vehicles a launch cannot put there (PX4 SITL stands under the file's own starts, real
    vehicles where they were put, and the flight to a start is not avoided)."""
    if cfg.vehicles.backend != "mock":
        raise ValueError(f"--random-start flies the mock only (its vehicles stand below the "
                         f"drawn starts); vehicles.backend is {cfg.vehicles.backend!r}")
    try:
        return random_start_config(cfg, yaml.safe_load(Path(path).read_text()), seed,
                                   str(path))[0]
    except (RuntimeError, ConfigError) as exc:
        raise ValueError(str(exc)) from None


def touching_columns(cfg: FleetConfig) -> str | None:
    """The pairs of agents whose starts are closer across than the sum of their bodies, as
    "1 and 6 (0.30 m)", or None. Vehicles that stand below their starts (the mock always;
    PX4 SITL started with `gcs px4-sitl start --config`) and climb straight up to them (the
    first leg of `agents.runtime`'s take-off, not avoided) are then in contact on the ground
    and in the climb, however far apart in height the starts are."""
    starts = cfg.starts_enu_m()
    radii = np.array([a.body_radius_m for a in cfg.agents])
    across = np.linalg.norm(starts[:, None, :2] - starts[None, :, :2], axis=2)
    touch = np.triu(across < radii[:, None] + radii[None, :], 1)
    if not touch.any():
        return None
    ids = cfg.ids
    return ", ".join(f"{ids[i]} and {ids[j]} ({across[i, j]:.2f} m)"
                     for i, j in zip(*np.nonzero(touch), strict=True))


def takeoff_refusal(cfg: FleetConfig, random_start: int | None = None) -> str | None:
    """Why `gcs launch` cannot fly these starts on vehicles that stand below them, or None
    (`touching_columns`; real vehicles, `mavlink`, stand where they were put)."""
    if cfg.vehicles.backend == "mavlink":
        return None
    pairs = touching_columns(cfg)
    if pairs is None:
        return None
    fix = (f"draw another --random-start than {random_start}" if random_start is not None
           else "put them at least the sum of their body radii apart across")
    return (f"agents {pairs}: starts closer across than their bodies; the vehicles stand "
            f"below their starts (the mock; PX4 SITL from `gcs px4-sitl start --config`) and "
            f"climb straight up, so they would touch on the ground and in the climb ({fix})")
