"""`gcs sim`: run a config in the offline simulator and write what a run reports.

One run → DIR/metrics.json, DIR/trajectory.npz, DIR/*.png. A Monte-Carlo study → one seeded
random start per run (runs in parallel processes), DIR/montecarlo.json with the rates and the
seeds of every failed run, each replayable with ``gcs sim CONFIG --random-start SEED``.
"""

from __future__ import annotations

import json
import logging
import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from agents.assemble import consensus_shift, mission_plan, obstacle_shapes
from agents.checks import blocked_slots as slots_inside_r
from agents.config import FleetConfig
from gcs.metrics import formation_error, mission_steps, run_metrics, without_lost
from gcs.sim import SimResult, Stress, random_graph, random_starts, simulate

log = logging.getLogger(__name__)


def metrics_of(cfg: FleetConfig, r: SimResult) -> dict[str, Any]:
    """A run's metrics. With estimate noise, the formation is judged as a live run judges it:
    on the positions the vehicles report, with the live tolerance of noisy vehicles
    (`VehiclesConfig.live_tolerance_m`: at least 0.4 m);
    distances, clearances and collisions stay those of the true motion."""
    law = cfg.control.law
    tol = cfg.simulation.tolerance_m
    common = dict(
        law=law, tf_s=cfg.control.tf_s,
        t=r.t, u=r.u, v=r.v, offsets=r.offsets, h=r.h, acting=r.acting,
        radii=np.array([a.body_radius_m for a in cfg.agents]), shapes=obstacle_shapes(cfg),
        ids=cfg.ids)
    m = run_metrics(q=r.q, tolerance_m=tol, **common)
    if r.q_est is not None:
        seen = run_metrics(q=r.q_est, tolerance_m=cfg.vehicles.live_tolerance_m(tol, noisy=True),
                           **common)
        for k in ("tolerance_m", "formation_error_initial_m", "formation_error_at_tf_m",
                  "formation_error_final_m", "convergence_time_s", "consensus_point_m",
                  "deadlocked"):
            m[k] = seen[k]
        m["formation_error_true_final_m"] = float(formation_error(r.q[-1:] + r.offsets)[0])
    m["dynamics"] = r.dynamics
    m["avoidance"] = cfg.control.scheme
    m["blocked_slots"] = blocked_slots(cfg, r, common["shapes"])
    shift = consensus_shift(cfg, r.q[0], common["shapes"])  # as the run's agents computed it
    m["consensus_shift_m"] = None if shift is None else [round(x, 4) for x in shift]
    plan = mission_plan(cfg, r.mission_flown)
    if plan is not None:
        m["mission"] = mission_steps(plan, r.t, r.q, r.u, common["radii"], common["shapes"],
                                     cfg.ids, r.lost_at_s, truth=True)
        if r.lost_at_s:
            m["agents_lost"] = {str(i): t for i, t in r.lost_at_s.items() if math.isfinite(t)}
            m["reserves_on_the_ground"] = [i for i, t in r.lost_at_s.items()
                                           if not math.isfinite(t)]
            m = without_lost(m, r.t, r.q if r.q_est is None else r.q_est, r.offsets, cfg.ids,
                             r.lost_at_s, m["tolerance_m"], cfg.control.tf_s, r.u, r.v)
    return m


def blocked_slots(cfg: FleetConfig, r: SimResult, shapes: list | None = None) -> int:
    """How many agents' slots, at the end of a run, lie within the security distance R of an
    obstacle (`agents.checks.blocked_slots`): there an agent can only come in by crossing R
    (the seed's scheme sometimes does, the barriers never), so such a run most often misses
    the tolerance without colliding or stalling."""
    return len(slots_inside_r(cfg, r.q_v[-1], shapes))


def write_json(obj: Any, path: Path) -> None:
    path.write_text(json.dumps(obj, indent=2, allow_nan=False) + "\n")


@dataclass(frozen=True)
class RunOutcome:
    seed: int
    metrics: dict[str, Any]

    @property
    def converged(self) -> bool:
        return self.metrics["convergence_time_s"] is not None

    @property
    def failed(self) -> bool:
        m = self.metrics
        return (not self.converged) or bool(m["collisions"]) or bool(m["deadlocked"])


def _one_random_run(args: tuple) -> RunOutcome:
    cfg, seed, dynamics, noise, keep_start, duration_s, stress = args
    if not keep_start:
        cfg = random_graph(cfg, seed)  # the config's graph unless it asks for random ones
    r = simulate(cfg, dynamics=dynamics,
                 starts_enu_m=None if keep_start else random_starts(cfg, seed),
                 noise_seed=seed if noise else None, duration_s=duration_s,
                 stress=None if stress is None else run_stress(stress, seed))
    return RunOutcome(seed, metrics_of(cfg, r))


def run_stress(stress: Stress, seed: int) -> Stress:
    """The stress of Monte-Carlo run `seed`: its own timing draws (`--stress-seed` + seed)."""
    return replace(stress, seed=stress.seed + seed)


def _pct(values: list[float], p: float) -> float | None:
    return float(np.percentile(values, p)) if values else None


def monte_carlo(cfg: FleetConfig, runs: int, seed: int, dynamics: str | None = None,
                jobs: int = 1, progress=None, *, noise: bool = False,
                keep_start: bool = False, duration_s: float | None = None,
                stress: Stress | None = None) -> dict[str, Any]:
    """`runs` runs with seeds seed, seed+1, …; returns the montecarlo.json content. Each run
    starts from a random draw of its seed (or, with `keep_start`, from the config's starts),
    with `noise` flies with estimate noise of that seed, and with `stress` replays a loaded
    machine's timing, drawn from `stress.seed` + its seed (`run_stress`)."""
    if keep_start and not noise and stress is None:
        raise ValueError("keep_start without noise or stress would repeat one run")
    seeds = [seed + i for i in range(runs)]
    tasks = [(cfg, s, dynamics, noise, keep_start, duration_s, stress) for s in seeds]
    outcomes: list[RunOutcome] = []
    if jobs > 1:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            for o in pool.map(_one_random_run, tasks, chunksize=1):
                outcomes.append(o)
                if progress:
                    progress(len(outcomes))
    else:
        for t in tasks:
            outcomes.append(_one_random_run(t))
            if progress:
                progress(len(outcomes))
    conv = [o.metrics["convergence_time_s"] for o in outcomes if o.converged]
    min_d = [o.metrics["min_agent_distance_m"] for o in outcomes
             if o.metrics["min_agent_distance_m"] is not None]
    min_c = [o.metrics["min_obstacle_clearance_m"] for o in outcomes
             if o.metrics["min_obstacle_clearance_m"] is not None]
    acc = [o.metrics["max_accel_m_s2"] for o in outcomes]
    sw = [o.metrics["avoidance_switches_per_encounter"] for o in outcomes
          if o.metrics["avoidance_switches_per_encounter"] is not None]
    return {
        "config": cfg.fleet.name,
        "law": cfg.control.law,
        "dynamics": dynamics or cfg.simulation.dynamics,
        "avoidance": cfg.control.scheme,
        "clear_slots": cfg.control.clear_slots,
        "runs_shifted": sum(1 for o in outcomes if any(o.metrics["consensus_shift_m"] or ())),
        "runs_pinned": sum(1 for o in outcomes if o.metrics["consensus_shift_m"] is not None),
        "noise": noise,
        "stress": None if stress is None else stress.describe(),
        "duration_s": duration_s if duration_s is not None else cfg.simulation.duration_s,
        "starts": "config" if keep_start else "random",
        "runs": runs,
        "first_seed": seed,
        "converged": len(conv),
        "convergence_rate": len(conv) / runs if runs else None,
        "collisions": sum(1 for o in outcomes if o.metrics["collisions"]),
        "deadlocks": sum(1 for o in outcomes if o.metrics["deadlocked"]),
        "convergence_time_p50_s": _pct(conv, 50),
        "convergence_time_p95_s": _pct(conv, 95),
        "convergence_time_max_s": max(conv) if conv else None,
        "min_agent_distance_m": min(min_d) if min_d else None,
        "min_obstacle_clearance_m": min(min_c) if min_c else None,
        "max_accel_m_s2": max(acc) if acc else None,  # of the command, over every run
        "max_accel_p99_m_s2": _pct(acc, 99),
        "switches_per_encounter_p50": _pct(sw, 50),  # chatter: 1 when it does not
        "switches_per_encounter_max": max(sw) if sw else None,
        # runs that ended with some slot inside an obstacle's security distance, and of them
        # those that did not converge
        "runs_with_blocked_slots": sum(1 for o in outcomes if o.metrics["blocked_slots"]),
        "failed_with_blocked_slots": sum(1 for o in outcomes
                                         if o.metrics["blocked_slots"] and o.failed),
        "failed_seeds": [o.seed for o in outcomes if o.failed],
        "per_run": [
            {"seed": o.seed, "convergence_time_s": o.metrics["convergence_time_s"],
             "formation_error_final_m": o.metrics["formation_error_final_m"],
             "collisions": len(o.metrics["collisions"]), "deadlocked": o.metrics["deadlocked"],
             "min_agent_distance_m": o.metrics["min_agent_distance_m"],
             "min_obstacle_clearance_m": o.metrics["min_obstacle_clearance_m"],
             "max_speed_m_s": o.metrics["max_speed_m_s"],
             "max_accel_m_s2": o.metrics["max_accel_m_s2"],
             "avoidance_activations": o.metrics["avoidance_activations"],
             "avoidance_encounters": o.metrics["avoidance_encounters"],
             "avoidance_switches_per_encounter":
                 o.metrics["avoidance_switches_per_encounter"],
             "blocked_slots": o.metrics["blocked_slots"]}
            for o in outcomes
        ],
    }
