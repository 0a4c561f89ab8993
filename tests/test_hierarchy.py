"""The hierarchy (40) in closed form, and the (50) pitfall."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from agents.control.hierarchy import hierarchical_velocity

vec = arrays(np.float64, (5, 3), elements=st.floats(-10, 10))
unitish = arrays(np.float64, (5, 3), elements=st.floats(-3, 3)).filter(
    lambda j: np.all(np.linalg.norm(j, axis=1) > 1e-3))


@given(vec, unitish, arrays(np.float64, 5, elements=st.floats(-2, 2)))
def test_h_zero_gives_exactly_u_c(u_c, jac, e_o) -> None:
    u = hierarchical_velocity(u_c, jac, e_o, np.zeros(5), 5.0)
    assert np.array_equal(u, u_c)  # bit for bit


@given(vec, unitish, arrays(np.float64, 5, elements=st.floats(-2, 2)))
def test_h_one_achieves_the_avoidance_task_and_keeps_the_tangential_part(u_c, jac, e_o) -> None:
    lam = 5.0
    u = hierarchical_velocity(u_c, jac, e_o, np.ones(5), lam)
    # J u = ė_o = −λ e_o: the priority task is met exactly
    np.testing.assert_allclose((jac * u).sum(axis=1), -lam * e_o, atol=1e-8)
    # the rest is u_c projected on J's null space: N u_c
    for i in range(5):
        j = jac[i]
        n_o = np.eye(3) - np.outer(j, j) / (j @ j)
        np.testing.assert_allclose(u[i] - j * (-lam * e_o[i]) / (j @ j), n_o @ u_c[i],
                                   atol=1e-8)


@given(vec, unitish, arrays(np.float64, 5, elements=st.floats(-2, 2)),
       arrays(np.float64, 5, elements=st.floats(0, 1)))
def test_matches_the_seeds_40_term_by_term(u_c, jac, e_o, h) -> None:
    """u = J⁺ė'_o + (J_c N_o)⁺(ė_c − J_c J⁺ ė'_o), J_c = I, numpy's pinv for (J_c N_o)⁺."""
    lam = 3.0
    u = hierarchical_velocity(u_c, jac, e_o, h, lam)
    for i in range(5):
        j = jac[i][None, :]
        jp = np.linalg.pinv(j)
        n_o = np.eye(3) - jp @ j
        ed = h[i] * (-lam * e_o[i]) + (1 - h[i]) * (j @ u_c[i])[0]
        ref = (jp * ed).ravel() + np.linalg.pinv(n_o) @ (u_c[i] - (jp * ed).ravel())
        np.testing.assert_allclose(u[i], ref, atol=1e-7)


def test_equation_50_is_false() -> None:
    """(J_c N_o)⁺ = I in (50) is wrong: N_o is a rank-2 projector, N_o⁺ = N_o ≠ I, and the
    Jᵀ(JJᵀ)⁻¹ formula cannot even be evaluated on it (N_o N_oᵀ is singular)."""
    j = np.array([[0.6, 0.8, 0.0]])
    n_o = np.eye(3) - j.T @ j / (j @ j.T)
    assert np.linalg.matrix_rank(n_o) == 2
    np.testing.assert_allclose(np.linalg.pinv(n_o), n_o, atol=1e-12)
    assert not np.allclose(np.linalg.pinv(n_o), np.eye(3))
    assert abs(np.linalg.det(n_o @ n_o.T)) < 1e-12


def test_one_sided_only_adds_separation() -> None:
    jac = np.array([[1.0, 0.0, 0.0]])
    away = np.array([[2.0, 1.0, 0.0]])  # formation already moves away faster than needed
    u = hierarchical_velocity(away, jac, np.array([-0.1]), np.ones(1), 5.0, one_sided=True)
    np.testing.assert_allclose(u, away)
    u_paper = hierarchical_velocity(away, jac, np.array([-0.1]), np.ones(1), 5.0)
    assert u_paper[0, 0] == pytest.approx(0.5)  # the seed holds it to ė_o = −λ e_o
    toward = np.array([[-2.0, 1.0, 0.0]])
    u = hierarchical_velocity(toward, jac, np.array([-0.1]), np.ones(1), 5.0, one_sided=True)
    np.testing.assert_allclose(u, [[0.5, 1.0, 0.0]])
