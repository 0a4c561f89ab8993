"""The avoidance task functions: (14)–(17), and the ellipsoid's inside (where (16) is imaginary)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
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
