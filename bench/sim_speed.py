"""Offline simulator speed: agent-steps per second, and the seed's paper run.

    python bench/sim_speed.py [--sizes 7 100 1000 10000] [--sim-seconds 1.0]
                              [--avoidance seed barrier] [--barrier-max 1000]

Prints, per avoidance scheme (`control.avoidance`: the seed's, and the barriers of
docs/barrier.md) and fleet size: agent-steps/s at dt = 10 ms with avoidance on (agents packed
so that many are inside each other's safety ellipsoid, columns among them), and the real-time
factor (simulated seconds per wall second, one core), of the steps alone and with the run's
set-up (the config's checks, the graph, the tables); then, per scheme, the wall time of the
paper run (configs/paper_predefined.yaml: 7 agents, 8 s at dt = 1 ms, 1 kHz control), best of
3, and one live agent's controller period; and the barrier's cost as a ratio to the seed's,
measured in this one run.
Targets: the paper run under 0.5 s, 1,000 agents at dt = 10 ms faster than real time (issue 2);
10,000 agents with the seed's avoidance at least real time (issue 15). The barrier scheme has no
large-fleet path: it runs up to `--barrier-max` agents (1,000 by default).
"""

from __future__ import annotations

import agents as _threads  # noqa: F401  (before numpy: its BLAS threads, agents/__init__.py)

# isort: split

import argparse
import time
from pathlib import Path

import numpy as np

from agents.config import load, parse
from gcs.sim import simulate
from gcs.simcmd import with_avoidance

ROOT = Path(__file__).resolve().parents[1]


def big_fleet(n: int, seed: int = 0) -> dict:
    """n agents on a jittered grid 0.8 m apart (many start inside each other's safety
    ellipsoid), a ring-plus-chords graph, a grid formation 2 m apart, a few columns."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    gx, gy = np.meshgrid(np.arange(side), np.arange(side))
    grid = np.column_stack([gx.ravel(), gy.ravel()])[:n].astype(float)
    starts = np.column_stack([grid * 0.8 + rng.uniform(-0.2, 0.2, (n, 2)),
                              2.0 + rng.uniform(-0.3, 0.3, n)])
    slots = np.column_stack([grid * 2.0, np.full(n, 2.0)])
    offsets = -(slots - slots.mean(axis=0))
    edges = [[i, (i + 1) % n] for i in range(n)] if n > 2 else [[0, 1]]
    edges += [[i, (i + side) % n] for i in range(0, n, 3) if (i + side) % n not in (i, (i + 1) % n,
                                                                                   (i - 1) % n)]
    seen, uniq = set(), []
    for a, b in edges:
        key = (min(a, b), max(a, b))
        if a != b and key not in seen:
            seen.add(key)
            uniq.append([a, b])
    span = side * 0.8
    cols = [{"type": "column", "center_xy_m": [float(x), float(y)], "radius_m": 0.2}
            for x, y in rng.uniform(0, span, (max(1, n // 200), 2))]
    agents = [{"id": i, "start_enu_m": [float(v) for v in starts[i]],
               "offset_enu_m": [float(v) for v in offsets[i]], "body_radius_m": 0.1}
              for i in range(n)]
    # keep starts out of the columns
    ok = []
    for a in agents:
        x, y, _ = a["start_enu_m"]
        if all(np.hypot(x - c["center_xy_m"][0], y - c["center_xy_m"][1]) > 0.35 for c in cols):
            ok.append(a)
    keep = {a["id"] for a in ok}
    remap = {old: new for new, old in enumerate(sorted(keep))}
    for a in ok:
        a["id"] = remap[a["id"]]
    edges = [[remap[a], remap[b]] for a, b in uniq if a in keep and b in keep]
    m = len(ok)
    edges += [[k, k + 1] for k in range(m - 1)]  # a path keeps it connected
    seen, final = set(), []
    for a, b in edges:
        key = (min(a, b), max(a, b))
        if a != b and key not in seen:
            seen.add(key)
            final.append([a, b])
    return {
        "version": 1, "fleet": {"name": f"bench-{n}"}, "agents": ok, "graph": {"edges": final},
        "control": {"law": "predefined", "predefined": {"k_f": 1.0, "tf_s": 20.0},
                    "agent_ellipsoid": {"a_m": 0.3, "b_m": 0.3, "c_m": 0.6, "security": 2.0},
                    "rate_hz": 100},
        "obstacles": cols,
        "simulation": {"dt_s": 0.01, "duration_s": 1.0},
    }


BARRIER_MAX = 1000


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[7, 100, 1000, 10000])
    ap.add_argument("--sim-seconds", type=float, default=1.0)
    ap.add_argument("--avoidance", nargs="+", choices=["seed", "barrier"],
                    default=["seed", "barrier"])
    ap.add_argument("--barrier-max", type=int, default=BARRIER_MAX, metavar="N",
                    help="largest fleet the barrier scheme runs (default %(default)s: it has no "
                    "large-fleet path, and 10,000 agents took it 464 s a simulated second)")
    args = ap.parse_args()
    print(f"{'avoidance':>9} {'agents':>8} {'steps':>6} {'wall s':>8} {'agent-steps/s':>14}"
          f" {'x real time':>12} {'(with set-up)':>12} {'activations':>12}")
    rates: dict[tuple[str, int], float] = {}
    for scheme in args.avoidance:
        for n in args.sizes:
            if scheme == "barrier" and n > args.barrier_max:
                print(f"{scheme:>9} {n:>8}  skipped (above --barrier-max {args.barrier_max})")
                continue
            cfg = parse(big_fleet(n)) if n != 7 else load(ROOT / "configs/paper_predefined.yaml")
            if n == 7:  # the seed's world at dt = 10 ms, for a like-for-like row
                cfg = cfg.model_copy(update={
                    "simulation": cfg.simulation.model_copy(update={"dt_s": 0.01}),
                    "control": cfg.control.model_copy(update={"rate_hz": 100.0})})
            cfg = with_avoidance(cfg, scheme)
            duration = args.sim_seconds if n >= 1000 else 4 * args.sim_seconds
            first: list[float] = []  # when the first step ended (after the set-up)

            def mark(_t: float, first: list[float] = first) -> None:
                if not first:
                    first.append(time.perf_counter())

            t0 = time.perf_counter()
            r = simulate(cfg, duration_s=duration, record_every=10, progress=mark)
            end = time.perf_counter()
            wall, stepping = end - t0, end - first[0]
            steps = round(duration / cfg.simulation.dt_s)
            act = int(np.count_nonzero(r.acting.any(axis=0)))
            rate = rates[scheme, n] = len(cfg.agents) * (steps - 1) / stepping
            print(f"{scheme:>9} {len(cfg.agents):>8} {steps:>6} {wall:>8.3f} {rate:>14,.0f}"
                  f" {(steps - 1) * cfg.simulation.dt_s / stepping:>12.2f}"
                  f" {duration / wall:>12.2f} {act:>12}")
    paper, live = {}, {}
    for scheme in args.avoidance:
        cfg = with_avoidance(load(ROOT / "configs/paper_predefined.yaml"), scheme)
        paper[scheme] = min(_timed(lambda cfg=cfg: simulate(cfg)) for _ in range(3))
        # the live agents fly the live config (its lag margin, for the barriers, included)
        live[scheme] = _live_period_us(
            with_avoidance(load(ROOT / "configs/paper_predefined_live.yaml"), scheme))
        print(f"{scheme}: paper run (7 agents, 8 s, dt 1 ms, 1 kHz control): "
              f"{paper[scheme]:.3f} s wall (best of 3; target < 0.5 s); one live agent's "
              f"controller (N = 1, 6 beacons, 5 columns): {live[scheme]:.1f} µs per period "
              f"(median of 5 x 2,000)")
    if {"seed", "barrier"} <= set(args.avoidance):
        per_size = ", ".join(f"{n} agents x{rates['seed', n] / rates['barrier', n]:.2f}"
                             for n in args.sizes if ("barrier", n) in rates)
        print(f"barrier / seed cost, this run: paper run x{paper['barrier'] / paper['seed']:.2f}"
              f", live period x{live['barrier'] / live['seed']:.2f}, per agent-step: {per_size}")


def _live_period_us(cfg) -> float:
    """What agents.runtime calls per period for one agent: the candidate search over its
    beacons and the columns, then control_step, at the seed's start."""
    from agents.assemble import control_params, graph_adjacency, neighbour_table, obstacle_shapes
    from agents.control.barrier import sensing_for
    from agents.control.consensus import consensus_error
    from agents.control.controller import ControllerState, control_step, latch_start
    from agents.control.obstacles import ObstacleSet

    p = control_params(cfg)
    shapes = ObstacleSet(obstacle_shapes(cfg))
    att = sensing_for(shapes, p)  # the seed's Attention or the Barriers, as the agents use
    q = cfg.starts_enu_m()
    qv = q + cfg.offsets_enu_m()
    nbr, w = neighbour_table(graph_adjacency(cfg))
    me, nb, wt = qv[:1], qv[nbr[:1]], w[:1]
    other = q[None, 1:]
    ok = np.ones((1, other.shape[1]), bool)
    keys = shapes.k + np.arange(1, q.shape[0])[None]
    ctrl = latch_start(ControllerState.initial(1), consensus_error(me, nb, wt), me)

    # the velocities the beacons carry, for the barriers' lag margin (`lookahead_s`)
    lag = (np.full((1, 3), 0.5), np.full(other.shape, -0.3)) if p.barrier_lag_s > 0.0 else ()

    def period(t: float) -> None:
        nonlocal ctrl
        chosen = att.attend(q[:1], other, ok, keys, np.array([shapes.k]), *lag)
        ctrl, _ = control_step(p, ctrl, t, me, nb, wt, chosen)

    runs = []
    for _ in range(5):
        t0 = time.perf_counter()
        for k in range(2000):
            period(k * 0.02)
        runs.append((time.perf_counter() - t0) / 2000 * 1e6)
    return float(np.median(runs))


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


if __name__ == "__main__":
    main()
