"""Fly a config live (mock vehicles, one agent process each, real Zenoh and UDP) and compare
its formation error, judged from vehicle telemetry, with `gcs sim` from the same positions.

    python bench/live_vs_sim.py configs/paper_predefined_live.yaml [--link pymavlink|mavsdk]

Prints the live metrics (the same definitions as `gcs sim`, from the vehicles' GLOBAL_POSITION_INT
on the mock's GCS link), the simulator's for the same start (the live positions at t0, the
config's `simulation.dynamics`), and the largest gap between the two formation-error curves.
"""

from __future__ import annotations

import agents as _threads  # noqa: F401  (before numpy: its BLAS threads, agents/__init__.py)

# isort: split

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from fleet_harness import fly_to_formation, live_fleet  # noqa: E402

from agents.assemble import obstacle_shapes  # noqa: E402
from agents.config import load  # noqa: E402
from agents.tracking_start import START_LEAD_S  # noqa: E402
from gcs.metrics import formation_error, run_metrics  # noqa: E402
from gcs.sim import simulate  # noqa: E402
from gcs.simrun import metrics_of  # noqa: E402


def fly(config: Path, link: str = "pymavlink") -> dict:
    """Fly `config` live; returns telemetry-based metrics, the curves, and the t0 positions."""
    cfg = load(config)
    ids = cfg.ids
    offsets = cfg.offsets_enu_m()
    law = cfg.control.law
    tf = cfg.control.tf_s if law in ("predefined", "tracking") else None
    # predefined time (and tracking): t_f and 4 s past it; finite time: the config's simulated
    # duration
    window = tf + 4.0 if tf is not None else cfg.simulation.duration_s
    # one agent host for the fleet, as `gcs launch` flies it (MAVSDK: a process per vehicle)
    with live_fleet(config, link=link, one_host=link == "pymavlink") as f:
        g, w = f["ground"], f["watcher"]
        t0 = fly_to_formation(g, ids, START_LEAD_S if law == "tracking" else 1.0)
        time.sleep(max(0.0, t0 - time.time()))
        with g.lock:  # the loop's counters at t0: the health below is of the formation alone
            before = {i: dict(g.status.get(i, {})) for i in ids}
        start = np.array([w.pos[i + 1] for i in range(len(ids))])  # system id = index + 1
        time.sleep(window)
        track = list(w.track)
        with g.lock:  # the loop's health as the agents reported it, over the formation
            health = {i: {k: (g.status.get(i, {}).get(k) or 0) - (before[i].get(k) or 0)
                          for k in ("degraded", "missed_deadlines", "periods")} for i in ids}
        g.send("land")
        g.wait_states(ids, "LANDED", 60)
    # resample the telemetry on a 20 ms grid from t0 (latest sample of each vehicle)
    grid = np.arange(0.0, window, 0.02)
    q = np.full((grid.size, len(ids), 3), np.nan)
    last = [None] * len(ids)
    k = 0
    for t_w, sysid, p in sorted(track, key=lambda r: r[0]):
        while k < grid.size and t_w - t0 > grid[k]:
            for i in range(len(ids)):
                if last[i] is not None:
                    q[k, i] = last[i]
            k += 1
        if 1 <= sysid <= len(ids):
            last[sysid - 1] = p
    q = q[:k]
    grid = grid[:k]
    good = ~np.isnan(q).any(axis=(1, 2))
    q, grid = q[good], grid[good]
    v = np.gradient(q, grid, axis=0)
    m = run_metrics(law=law, tf_s=tf, t=grid, q=q, u=v, v=v, offsets=offsets, h=None,
                    radii=np.array([a.body_radius_m for a in cfg.agents]),
                    shapes=obstacle_shapes(cfg), ids=ids,
                    tolerance_m=cfg.simulation.tolerance_m)
    return {"metrics": m, "t": grid, "q": q, "err": formation_error(q + offsets[None]),
            "start": start,
            "cfg": cfg, "window": window, "health": health,
            "degraded": sum(int(h["degraded"] or 0) for h in health.values()),
            "late_share": late_share(health)}


def late_share(health: dict) -> float:
    """The share of the agents' control periods over the formation that missed their
    deadline (0 to 1)."""
    missed = sum(int(h["missed_deadlines"] or 0) for h in health.values())
    periods = sum(int(h["periods"] or 0) for h in health.values())
    return missed / periods if periods else 0.0


def compare(live: dict) -> dict:
    cfg = live["cfg"]
    # the live agents computed clear_slots' point and plan from the file's starts
    r = simulate(cfg, starts_enu_m=live["start"], duration_s=live["window"],
                 plan_from_file=True)
    sim_m = metrics_of(cfg, r)
    sim_err = formation_error(r.q_v)
    gap = np.abs(np.interp(live["t"], r.t, sim_err) - live["err"])
    # where each vehicle is, live and simulated, at every instant (the telemetry's grid)
    q_sim = np.stack([np.stack([np.interp(live["t"], r.t, r.q[:, i, k]) for k in range(3)],
                               axis=1) for i in range(r.q.shape[1])], axis=1)
    apart = np.linalg.norm(live["q"] - q_sim, axis=2)  # (T, N)
    k, i = np.unravel_index(int(apart.argmax()), apart.shape)
    return {"sim": sim_m, "max_gap_m": float(gap.max()),
            "gap_at_s": float(live["t"][int(gap.argmax())]),
            "max_apart_m": float(apart.max()), "apart_at_s": float(live["t"][k]),
            "apart_agent": int(cfg.ids[i]), "apart_p95_m": float(np.percentile(apart, 95))}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("config", type=Path)
    ap.add_argument("--link", default="pymavlink", choices=["pymavlink", "mavsdk"])
    args = ap.parse_args()
    live = fly(args.config, args.link)
    cmp_ = compare(live)
    keys = ("convergence_time_s", "formation_error_initial_m", "formation_error_at_tf_m",
            "formation_error_final_m", "min_agent_distance_m", "min_obstacle_clearance_m",
            "max_speed_m_s")
    print(f"{'metric':<28} {'live':>10} {'sim':>10}")
    for k in keys:
        a, b = live["metrics"][k], cmp_["sim"][k]
        fa = f"{a:10.3f}" if isinstance(a, float) else f"{a!s:>10}"
        fb = f"{b:10.3f}" if isinstance(b, float) else f"{b!s:>10}"
        print(f"{k:<28} {fa} {fb}")
    print(f"collisions: live {len(live['metrics']['collisions'])}, "
          f"sim {len(cmp_['sim']['collisions'])}")
    print(f"largest gap between the formation-error curves: {cmp_['max_gap_m']:.3f} m "
          f"at t = {cmp_['gap_at_s']:.2f} s")
    print(f"largest distance between a vehicle live and simulated: {cmp_['max_apart_m']:.3f} m "
          f"(agent {cmp_['apart_agent']}, t = {cmp_['apart_at_s']:.2f} s); p95 over every "
          f"vehicle and instant {cmp_['apart_p95_m']:.3f} m")
    print(json.dumps({"live": live["metrics"]["convergence_time_s"],
                      "sim": cmp_["sim"]["convergence_time_s"]}))


if __name__ == "__main__":
    main()
