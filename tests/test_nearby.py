"""The simulator's neighbour lists for large fleets (gcs.nearby) give what comparing every
agent with every other gives, step after step as the fleet moves, fast agents and crowds
included."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_tasks import _same_choice

from agents.control.obstacles import box, column
from agents.control.tasks import Attention, Chosen
from gcs.nearby import NearbyAttention

_same = _same_choice


def _reference(att: Attention, pos: np.ndarray) -> Chosen:
    """Every agent against every other (what a live agent that hears everyone attends to)."""
    n = pos.shape[0]
    valid = ~np.eye(n, dtype=bool)
    keys = np.broadcast_to(att.obstacles.k + np.arange(n), (n, n))
    return att._general(pos, pos[None], valid, keys, att.obstacles.k + np.arange(n))


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31), st.integers(60, 240), st.sampled_from([0.5, 0.8, 2.0]),
       st.booleans(), st.sampled_from([(0.3, 0.3, 0.6), (0.5, 0.4, 0.3)]),
       st.sampled_from([4, 9]))
def test_the_lists_give_what_everyone_against_everyone_gives(seed, n, spacing, with_box, axes,
                                                             n_columns):
    """A fleet on a jittered grid (spacing apart: packed inside each other's ellipsoids, or
    spread), among columns (and a box; without it, more columns than each agent lists), flown
    60 steps of 10 ms at random velocities of which a few are fast (up to 8 m/s), some agents
    teleporting now and then: at every step the lists' answer is the reference's."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    g = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n]
    pos = np.column_stack([g * spacing + rng.uniform(-0.2, 0.2, (n, 2)),
                           2.0 + rng.uniform(-0.4, 0.4, n)])
    span = side * spacing
    shapes = [column((float(x), float(y)), 0.2 + 0.1 * (k % 3))
              for k, (x, y) in enumerate(rng.uniform(0, span, (n_columns, 2)))]
    if with_box:
        shapes.append(box((span / 2, span / 2, 0.0), (span / 2 + 0.5, span / 2 + 0.3, 2.5)))
    att = Attention(shapes, 0.4, axes, 2.0, 3.0)
    nb = NearbyAttention(att)
    vel = rng.normal(0.0, 0.3, (n, 3))
    fast = rng.choice(n, size=3, replace=False)
    vel[fast] = rng.uniform(-8.0, 8.0, (3, 3))
    for step in range(60):
        _same(nb.attend(pos), _reference(att, pos))
        pos = pos + 0.01 * vel
        if step % 20 == 19:  # one agent jumps (a reset vehicle, a glitch)
            pos[rng.integers(n)] += rng.uniform(-3.0, 3.0, 3)


def test_a_calm_fleet_keeps_its_lists() -> None:
    """The point of the lists: 2,000 agents packed 0.8 m apart, flown 100 steps of 10 ms at
    up to 1 m/s, are answered as the reference answers and listed afresh only a few times."""
    rng = np.random.default_rng(7)
    g = np.stack(np.meshgrid(np.arange(45), np.arange(45)), -1).reshape(-1, 2)[:2000]
    pos = np.column_stack([g * 0.8 + rng.uniform(-0.2, 0.2, (2000, 2)),
                           2.0 + rng.uniform(-0.3, 0.3, 2000)])
    att = Attention([column((10.0, 10.0), 0.2), column((25.0, 30.0), 0.2)], 0.4,
                    (0.3, 0.3, 0.6), 2.0, 3.0)
    nb = NearbyAttention(att)
    vel = rng.uniform(-1.0, 1.0, (2000, 3)) / np.sqrt(3.0)
    sub = rng.choice(2000, 200, replace=False)  # the reference for a share of the rows
    for step in range(100):
        got = nb.attend(pos)
        if step % 25 == 0:
            ref = _reference(att, pos)
            _same(Chosen(*(a[sub] for a in got)), Chosen(*(a[sub] for a in ref)))
        pos = pos + 0.01 * vel
    assert nb.builds <= 10, nb.builds


def test_a_crowd_is_answered_by_a_ball_query_not_missed() -> None:
    """Forty agents in a cube of 1 m among spread ones: more within reach of each than a list
    holds, so some rows cannot be vouched for by their lists; those come from a ball query and
    the answer is still the reference's."""
    rng = np.random.default_rng(3)
    crowd = rng.uniform(0.0, 1.0, (40, 3)) + np.array([10.0, 10.0, 2.0])
    spread = np.column_stack([rng.uniform(0, 30, (80, 2)), np.full(80, 2.0)])
    pos = np.vstack([crowd, spread])
    att = Attention([column((5.0, 5.0), 0.3)], 0.4, (0.3, 0.3, 0.6), 2.0, 3.0)
    nb = NearbyAttention(att, k=4)
    _same(nb.attend(pos), _reference(att, pos))
    shifted = pos + rng.normal(0.0, 0.02, pos.shape)
    _same(nb.attend(shifted), _reference(att, shifted))


@pytest.mark.parametrize("n", [1, 2])
def test_tiny_fleets(n) -> None:
    att = Attention([column((0.0, 0.0), 0.2)], 0.4, (0.3, 0.3, 0.6), 2.0, 3.0)
    pos = np.array([[1.0, 0.0, 2.0], [1.5, 0.1, 2.0]])[:n]
    _same(NearbyAttention(att).attend(pos), _reference(att, pos))


def test_agents_at_one_point_never_attend_to_themselves() -> None:
    """Fifty pairs of agents at one point each (a k-d tree returns either of a pair first):
    every row attends to its twin, pushed apart along ±x by the order of their keys, as the
    reference does."""
    rng = np.random.default_rng(5)
    base = np.column_stack([rng.uniform(0, 40, (50, 2)), np.full(50, 2.0)])
    pos = np.repeat(base, 2, axis=0)
    att = Attention([column((-5.0, -5.0), 0.2)], 0.4, (0.3, 0.3, 0.6), 2.0, 3.0)
    got = NearbyAttention(att).attend(pos)
    keys = att.obstacles.k + np.arange(100)
    assert (got.key != keys).all()
    _same(got, _reference(att, pos))


def test_an_agent_without_a_position_senses_nothing_and_is_sensed_by_nobody() -> None:
    rng = np.random.default_rng(6)
    g = np.stack(np.meshgrid(np.arange(10), np.arange(10)), -1).reshape(-1, 2)
    pos = np.column_stack([g * 0.8 + rng.uniform(-0.1, 0.1, (100, 2)), np.full(100, 2.0)])
    pos[[3, 57]] = np.nan
    pos[80, 2] = np.inf
    att = Attention([column((3.0, 3.0), 0.2)], 0.4, (0.3, 0.3, 0.6), 2.0, 3.0)
    nb = NearbyAttention(att)
    for _ in range(2):  # and again, the lists kept
        got = nb.attend(pos)
        _same(got, _reference(att, pos))
        assert (got.key[[3, 57, 80]] == -1).all()
        assert not np.isin(att.obstacles.k + np.array([3, 57, 80]), got.key).any()
        pos = pos + 0.01


def test_on_an_exact_grid_ties_are_as_urgent_as_the_references_choice() -> None:
    """Agents exactly 1 m apart: each has four equally urgent neighbours, and the lists may
    choose another of them than the reference (the lowest index) does. What it attends to is
    as urgent: the same margin and task error."""
    g = np.stack(np.meshgrid(np.arange(10), np.arange(10)), -1).reshape(-1, 2)
    pos = np.column_stack([g * 1.0, np.full(100, 2.0)])
    att = Attention([], 0.4, (0.5, 0.5, 1.0), 2.0, 3.0)
    got, ref = NearbyAttention(att).attend(pos), _reference(att, pos)
    np.testing.assert_allclose(got.margin, ref.margin, rtol=1e-12)
    np.testing.assert_allclose(got.e_o, ref.e_o, rtol=1e-12)


def test_agents_flying_through_a_forest_of_columns_are_told_the_nearest_at_every_step() -> None:
    """More columns than each agent lists (`COLUMNS_LISTED`): 6 agents, out of each other's
    sensing range, fly at 3 m/s through a grid of 25 columns for 4 s, so the nearest column
    of each changes many times while its list is kept; every step's answer is the
    reference's."""
    from gcs.nearby import COLUMNS_LISTED

    cols = [column((float(x), float(y)), 0.15 + 0.05 * (i % 3))
            for i, (x, y) in enumerate((x, y) for x in range(1, 11, 2) for y in range(0, 10, 2))]
    assert len(cols) > COLUMNS_LISTED
    att = Attention(cols, 0.4, (0.3, 0.3, 0.6), 2.0, 3.0)
    nb = NearbyAttention(att)
    pos = np.column_stack([np.full(6, -2.0), 0.37 + 3.1 * np.arange(6) - 4.0, np.full(6, 2.0)])
    vel = np.column_stack([np.full(6, 3.0), np.linspace(-0.8, 0.8, 6), np.zeros(6)])
    changes, last = 0, None
    for _ in range(400):
        got = nb.attend(pos)
        _same(got, _reference(att, pos))
        changes += 0 if last is None else int((got.key != last).sum())
        last = got.key.copy()
        pos = pos + 0.01 * vel
    assert changes > 10, changes  # the nearest column changed, and was told every time
