"""The pinned law's planned detours (agents/control/plan.py with `PIN_WINDOWS` and `hard_gap`,
agents/control/route.py): three windows, a plan checked between its samples, and the way round
a gap the barrier closes."""

from __future__ import annotations

import numpy as np
from conftest import CONFIGS

from agents.assemble import obstacle_shapes, pinned_progress, shift_and_target, shifted_detours
from agents.config import load
from agents.control.obstacles import ObstacleSet, column
from agents.control.plan import ROUTE_DEEP_M, plan_detours, planned_clearance, planned_paths
from agents.control.route import Grid, fit_detour
from agents.control.tracking import ONE_WINDOW, PIN_WINDOWS, bump, detour_weights

AXES = (0.5, 0.5, 1.0)
# two columns whose security distances (R = 1 m) overlap: the gap between their surfaces is
# 1.8 m, the middle of it 0.9 m from each, so an agent held at R from both cannot pass
GATE = [column((3.0, -1.1), 0.2), column((3.0, 1.1), 0.2)]
Q0, SLOT = np.array([[0.0, 0.0, 2.0]]), np.array([[6.0, 0.0, 2.0]])


def test_the_windows_vanish_at_both_ends_and_one_window_is_the_single_bump() -> None:
    s = np.linspace(-0.2, 1.2, 141)
    w, dw = detour_weights(s, PIN_WINDOWS)
    ends = (s <= 0.0) | (s >= 1.0)
    assert np.all(w[ends] == 0.0) and np.all(dw[ends] == 0.0)
    assert np.allclose(w.max(axis=0), 1.0, atol=1e-3)  # each peaks at its window's middle
    one, _ = detour_weights(s, ONE_WINDOW)
    assert np.array_equal(one[:, 0], bump(s)[0])


def test_a_plan_through_a_gap_the_barrier_closes_goes_round_instead() -> None:
    """Without the hard level the descent settles in the gap, 0.9 m from both surfaces (the
    penalty's two gradients balance there); with it, the plan goes round one column and keeps
    R (checked at 801 instants, not the plan's own samples)."""
    args = (Q0, SLOT, AXES, 1.66, GATE, 1.2, 0.5, pinned_progress, None, PIN_WINDOWS)
    soft = plan_detours(*args)
    assert planned_clearance(Q0, SLOT, soft, AXES, GATE, 801, pinned_progress,
                             PIN_WINDOWS)[1] < 0.91
    hard = plan_detours(*args, hard_gap=(0.25, 0.2))
    clear = planned_clearance(Q0, SLOT, hard, AXES, GATE, 801, pinned_progress, PIN_WINDOWS)[1]
    assert clear >= 1.0, clear
    y = planned_paths(Q0, SLOT, hard, np.linspace(0.0, 1.0, 801), pinned_progress,
                      PIN_WINDOWS)[:, 0, 1]
    assert np.abs(y).max() > 1.1 + 0.2 + 1.0 - 0.01  # beyond a column's far side, at R


def test_the_grid_route_keeps_its_level_and_a_straight_route_needs_no_detour() -> None:
    obs = ObstacleSet(GATE)
    grid = Grid(np.vstack([Q0, SLOT]), obs)
    way = grid.route(Q0[0], SLOT[0], 1.0)
    assert way is not None and np.allclose(way[0], Q0[0]) and np.allclose(way[-1], SLOT[0])
    assert obs.query(way[1:-1])[0].min() >= 1.0
    assert np.abs(way[:, 1]).max() > 1.1 + 0.2 + 1.0 - grid.pitch
    assert grid.route(Q0[0], SLOT[0], 5.0) is None  # nothing that far from both columns
    s = np.linspace(0.0, 1.0, 33)[1:-1]
    phi = pinned_progress(s)
    b = fit_detour(np.vstack([Q0, SLOT]), Q0[0], SLOT[0], phi, detour_weights(s)[0])
    assert np.allclose(b, 0.0, atol=1e-12)


def test_the_live_configs_random_starts_that_one_bump_left_in_a_gap_are_planned_round() -> None:
    """Random starts 0 and 17 of the live config: one bump per agent (and the windows before
    they were checked between samples) took agent 6 between o1 and o5, 2.24 m apart, where it
    was held for good; the plan now keeps 1.0 m (R) from every surface that its start and
    slot are that far from."""
    from gcs.simcmd import with_avoidance
    from gcs.starts import random_graph, random_starts

    cfg0 = with_avoidance(load(CONFIGS / "paper_predefined_live.yaml"), "barrier", True)
    obs = ObstacleSet(obstacle_shapes(cfg0))
    e = cfg0.control.agent_ellipsoid
    for seed in (0, 17):
        q0, cfg = random_starts(cfg0, seed), random_graph(cfg0, seed)
        target = shift_and_target(cfg, q0)[1]
        slots = np.asarray(target)[None] - cfg.offsets_enu_m()
        b = shifted_detours(cfg, target, q0)
        assert b.shape == (7, len(PIN_WINDOWS), 3)
        p = planned_paths(q0, slots, b, np.linspace(0.0, 1.0, 801), pinned_progress,
                          PIN_WINDOWS)
        clear = obs.query(p.reshape(-1, 3))[0].reshape(801, 7, -1).min(axis=(0, 2))
        own = np.minimum(obs.query(q0)[0].min(axis=1), obs.query(slots)[0].min(axis=1))
        assert np.all(clear >= np.minimum(own, 1.0) - ROUTE_DEEP_M), (seed, clear, own)
        assert planned_clearance(q0, slots, b, (e.a_m, e.b_m, e.c_m), [], 801,
                                 pinned_progress, PIN_WINDOWS)[0] >= \
            np.sqrt(1 + e.security**2) - ROUTE_DEEP_M  # the avoidance's pair boundary
