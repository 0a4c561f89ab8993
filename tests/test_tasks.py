"""The avoidance task functions: (14)–(17), and the ellipsoid's inside (where (16) is imaginary)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from agents.control.obstacles import column
from agents.control.tasks import choose, nearest_agent, nearest_fixed

AXES = (0.5, 0.5, 1.0)


def _pair(d: np.ndarray, security: float = 1.0):
    """Agent 0 at d, agent 1 at the origin, each seeing the other."""
    pos = np.array([d, [0.0, 0.0, 0.0]])
    other = pos[::-1][:, None, :]
    return nearest_agent(pos, other, np.ones((2, 1), bool), np.array([[1], [0]]),
                         np.array([0, 1]), AXES, security, 10.0)


def test_ellipsoid_outside_matches_16_17() -> None:
    d = np.array([0.9, 0.3, 0.8])
    c = _pair(d)
    e = np.array([1 / 0.25, 1 / 0.25, 1.0])
    rho = np.sqrt(d @ (e * d) - 1)
    assert c.e_o[0] == pytest.approx(rho - 1.0)
    np.testing.assert_allclose(c.jac[0], e * d / rho)
    np.testing.assert_allclose(c.jac[1], -e * d / rho)  # symmetric for the other agent


def test_ellipsoid_is_prolate_vertically() -> None:
    side = _pair(np.array([0.8, 0.0, 0.0])).margin[0]
    above = _pair(np.array([0.0, 0.0, 0.8])).margin[0]
    assert above < side  # 0.8 m above is more urgent than 0.8 m beside


@given(arrays(np.float64, 3, elements=st.floats(-0.6, 0.6)))
def test_inside_the_ellipsoid_never_nan_and_pushes_out(d) -> None:
    c = _pair(d)
    assert np.all(np.isfinite(c.e_o)) and np.all(np.isfinite(c.jac))
    e = np.array([4.0, 4.0, 1.0])
    s = d @ (e * d) - 1.0
    if s < 0.25:  # inside ρ = R_a/2 (and inside the ellipsoid, s < 0): clamped, full push-out
        assert c.e_o[0] == pytest.approx(-0.5)
    else:
        assert c.e_o[0] == pytest.approx(np.sqrt(s) - 1.0)
    # the push-out direction J⁺ė_o = −λ e_o Jᵀ/‖J‖² points away from the other agent
    if np.linalg.norm(d) > 1e-6:
        assert c.jac[0] @ d > 0


def test_coincident_agents_are_separated_deterministically() -> None:
    c = _pair(np.zeros(3))
    assert np.all(np.isfinite(c.jac))
    assert c.jac[0, 0] < 0 < c.jac[1, 0]  # opposite directions, by key order


def test_clamp_is_continuous_at_half_security() -> None:
    """Push-out speed λ(R − ρ)ρ/‖Ed‖ is continuous through the clamp at ρ = R/2."""
    def push_speed(x: float) -> float:
        c = _pair(np.array([x, 0.0, 0.0]))
        return float(-5.0 * c.e_o[0] / np.linalg.norm(c.jac[0]))

    x_clamp = 0.5 * np.sqrt(1 + 0.25)  # s = ρ² = 0.25 at x = a·√1.25
    assert push_speed(x_clamp - 1e-7) == pytest.approx(push_speed(x_clamp + 1e-7), rel=1e-5)
    # inside the clamp the push grows as the agents get closer (λR²/(4‖Ed‖)), never fading
    assert push_speed(0.3) > push_speed(0.45) > push_speed(x_clamp) > 0


def test_nearest_fixed_respects_sensing_range_and_picks_nearest() -> None:
    cols = [column((0, 0), 0.2), column((3, 0), 0.2)]
    pos = np.array([[1.0, 0, 1], [2.5, 0, 1], [10, 10, 1]])
    c = nearest_fixed(pos, cols, 0.5, 3.0)
    np.testing.assert_array_equal(c.key, [0, 1, -1])
    np.testing.assert_allclose(c.e_o[:2], [0.8 - 0.5, 0.3 - 0.5])
    assert np.isinf(c.e_o[2])


def test_choose_ranks_kinds_by_margin() -> None:
    pos = np.array([[1.0, 0, 1]])
    fixed = nearest_fixed(pos, [column((0, 0), 0.2)], 0.5, 3.0)  # margin (0.8−0.5)/0.5 = 0.6
    other = np.array([[[1.0, 0.6, 1.0]]])  # 0.6 m beside: ρ=√(1.44−1)=0.66, margin −0.34
    ag = nearest_agent(pos, other, np.ones((1, 1), bool), np.array([[7]]), np.array([3]),
                       AXES, 1.0, 3.0)
    best = choose(fixed, ag)
    assert best.key[0] == 7
    assert choose(fixed).key[0] == 0


# ----- the one-pass search (Attention) against the general functions -----------------------
def _world(draw_kinds: list[int], rng: np.random.Generator) -> list:
    """Columns (some bounded in z) and spheres, plus a box when kind 2 is drawn (no one pass)."""
    from agents.control.obstacles import Sphere, box

    shapes = []
    for kind in draw_kinds:
        c = rng.uniform(-3, 3, 2)
        if kind == 0:
            shapes.append(column(tuple(c), rng.uniform(0.1, 0.5)))
        elif kind == 1:
            shapes.append(column(tuple(c), rng.uniform(0.1, 0.5), 0.0, rng.uniform(2.0, 5.0)))
        elif kind == 3:
            shapes.append(Sphere((*c, rng.uniform(0, 3)), rng.uniform(0.1, 0.6)))
        else:
            shapes.append(box((*c, 0.0), (*(c + 0.5), 2.0)))
    return shapes


def _same_choice(a, b) -> None:
    np.testing.assert_array_equal(a.key, b.key)
    np.testing.assert_allclose(a.margin, b.margin, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(a.e_o, b.e_o, rtol=1e-9, atol=1e-12)
    sensed = a.key >= 0
    np.testing.assert_allclose(a.jac[sensed], b.jac[sensed], rtol=1e-7, atol=1e-12)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.sampled_from([0, 1, 3]), max_size=5), st.booleans(), st.integers(1, 9),
       st.integers(0, 2**31),
       st.sampled_from(["spread", "packed", "coincident", "nan", "nan_z", "inf_z", "nan_x"]))
def test_one_pass_search_matches_the_general_functions(kinds, with_box, n, seed,
                                                       layout) -> None:
    """`Attention` gives what choose(nearest_fixed, nearest_agent) gives, for every agent seeing
    every other (the simulator) and for per-agent beacon sets (the live agent): points inside
    columns and spheres, beyond a bounded column's end, coincident agents, out of range, NaN."""
    from agents.control.tasks import Attention

    rng = np.random.default_rng(seed)
    shapes = _world([*kinds, 2] if with_box else kinds, rng)  # a box: no one pass
    span = {"packed": 0.6, "coincident": 0.0}.get(layout, 4.0)
    pos = rng.uniform(-span, span, (n, 3)) + np.array([0.0, 0.0, 1.5])
    if layout == "coincident" and n > 1:
        pos[1] = pos[0]
    if layout == "nan":
        pos[rng.integers(n)] = np.nan
    if layout in ("nan_z", "inf_z", "nan_x"):  # one coordinate only, anywhere in the fleet
        pos[rng.integers(n), 0 if layout == "nan_x" else 2] = \
            np.inf if layout == "inf_z" else np.nan
    att = Attention(shapes, 0.4, AXES, 0.8, 3.0)
    k = len(shapes)
    keys = k + np.arange(n)
    ref = att._general(pos, pos[None], ~np.eye(n, dtype=bool),
                       np.broadcast_to(keys, (n, n)), keys)
    _same_choice(att.attend_all(pos), ref)
    # the live agent's form: own slots per agent, some empty
    m = max(n - 1, 1)
    other = pos[rng.integers(0, n, (n, m))]
    valid = rng.random((n, m)) < 0.7
    okey = k + rng.integers(0, n, (n, m))
    _same_choice(att.attend(pos, other, valid, okey, keys),
                 att._general(pos, other, valid, okey, keys))
    # no beacon at all
    none = np.zeros((n, 0, 3)), np.zeros((n, 0), bool), np.zeros((n, 0), np.int64)
    _same_choice(att.attend(pos, *none, keys), att._general(pos, *none, keys))


def test_one_pass_search_is_taken_in_the_seed_world() -> None:
    """The paper's columns go through the one pass (not the general fallback)."""
    from agents.control.tasks import Attention

    att = Attention([column((4, 6), 0.2), column((6, 2), 0.2)], 0.5, AXES, 1.0, 3.0)
    assert att.fused
    assert not Attention([column((0, 0), 0.2), *_world([2], np.random.default_rng(0))],
                         0.5, AXES, 1.0, 3.0).fused
