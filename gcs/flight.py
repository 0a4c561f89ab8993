"""A live flight as `gcs launch` judges it: the agents' beacons, as the ground kept them,
resampled into the trajectory `gcs sim` records (`gcs.trajectory.SimResult`), and the run's
metrics of it, the same as `gcs sim`'s (`gcs.metrics`)."""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from agents.assemble import obstacle_shapes
from agents.config import FleetConfig
from gcs.ground import Ground
from gcs.metrics import run_metrics
from gcs.supervise import MissionFailed
from gcs.trajectory import SimResult


def live_trajectory(cfg: FleetConfig, ground: Ground, t0: float, backend: str) -> SimResult:
    """The flight from t0 to now as `gcs sim` records one (a
    `SimResult`, so that the same metrics and figures apply): the agents' beacons resampled on
    a 20 ms grid (each agent's latest beacon at each grid time), kept from the first time every
    agent has one. Positions and velocities are what the vehicles report; `u` is the commanded
    velocity the agents sent."""
    ids = cfg.ids
    rec = ground.track_records()
    # from t0 to now: a stamp ahead of this clock (Ground drops those far ahead) never
    # stretches the grid
    rec = rec[(rec["stamp_s"] >= t0 - 0.05) & (rec["stamp_s"] <= time.time() + 1.0)]
    if rec.size == 0:
        raise MissionFailed("no vehicle telemetry recorded after t0")
    t_end = float(rec["stamp_s"].max()) - t0
    grid = np.arange(0.0, max(t_end, 0.02), 0.02)
    n = len(ids)
    q, vel, cmd = (np.full((grid.size, n, 3), np.nan) for _ in range(3))
    h = np.full((grid.size, n), np.nan)
    for i, a in enumerate(ids):
        mine = rec[rec["agent_id"] == a]
        if mine.size == 0:
            continue
        mine = mine[np.argsort(mine["stamp_s"], kind="stable")]
        at = np.searchsorted(mine["stamp_s"] - t0, grid, side="right") - 1
        ok = at >= 0  # a beacon at or before this grid time
        q[ok, i] = mine["pos_enu_m"][at[ok]]
        vel[ok, i] = mine["vel_enu_m_s"][at[ok]]
        cmd[ok, i] = mine["cmd_enu_m_s"][at[ok]]
        h[ok, i] = mine["h"][at[ok]]
    good = ~np.isnan(q).any(axis=(1, 2))
    if np.count_nonzero(good) < 2:
        raise MissionFailed("too little vehicle telemetry to judge the formation")
    offsets = cfg.offsets_enu_m()
    q = q[good]
    return SimResult(t=grid[good], q=q, v=vel[good], u=cmd[good], q_v=q + offsets[None],
                     h=h[good], ids=np.array(ids, np.int64), offsets=offsets,
                     dynamics=f"live ({backend})")


def live_metrics(cfg: FleetConfig, ground: Ground, t0: float) -> dict:
    """`flight_metrics` of the flight from t0 to now (`live_trajectory`)."""
    return flight_metrics(cfg, live_trajectory(cfg, ground, t0, cfg.vehicles.backend))


def with_mission_offsets(r: SimResult, plan) -> SimResult:
    """A flight of a mission with each sample's virtual positions by the offsets of the step
    it was in, and the last step's offsets as the run's (what its final formation is judged
    by), as `gcs sim` records a mission."""
    k = np.array([plan.index_at(float(t)) for t in r.t])
    offs = np.stack([st.offsets for st in plan.steps])[k]
    return replace(r, q_v=r.q + offs, offsets=plan.steps[plan.index_at(plan.end_s)].offsets)


def flight_metrics(cfg: FleetConfig, r: SimResult) -> dict:
    """Run metrics of a flight, as `gcs sim` computes them: `max_speed_m_s` / `max_accel_m_s2`
    are of the commanded velocity the agents sent (not the derivative of reported positions,
    which estimate jumps inflate), and `avoidance_activations` counts h(t) leaving 0."""
    law = cfg.control.law
    # the seed's avoidance acts while h > 0; a barrier flight's beacons carry the nearness of
    # a barrier, not whether the filter acted, so its switching is not seen from the ground
    acting = None if cfg.control.scheme == "barrier" else r.h > 0.0
    return run_metrics(
        law=law, tf_s=cfg.control.tf_s,
        t=r.t, q=r.q, u=r.u, v=r.v, offsets=r.offsets, h=r.h, acting=acting,
        radii=np.array([a.body_radius_m for a in cfg.agents]),
        shapes=obstacle_shapes(cfg), ids=cfg.ids,
        tolerance_m=cfg.vehicles.live_tolerance_m(cfg.simulation.tolerance_m))


def missed_deadlines(ground: Ground, ids: list[int]) -> dict[str, int]:
    """Per agent, its count of missed control deadlines as last reported (overload seen)."""
    beacons = ground.beacons
    return {str(i): int(beacons[i].missed_deadlines) for i in ids if i in beacons}
