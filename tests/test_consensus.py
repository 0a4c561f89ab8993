"""The formation laws: (23), (27), (32) and the time base generator of Section 4.2."""

from __future__ import annotations

import numpy as np
import pytest
from _graphs import connected_graphs, run_consensus
from hypothesis import given
from hypothesis import strategies as st

from agents.control import graph as g
from agents.control.consensus import (
    consensus_error,
    finite_time_velocity,
    predefined_time_velocity,
    tbg_scalar,
    time_base_generator,
)

coords = st.lists(st.floats(-10, 10), min_size=3, max_size=3)


@pytest.mark.parametrize("n", [6, 300])  # a few rows, and a large fleet's slot-by-slot sum
def test_consensus_error_is_minus_laplacian_times_qv(n) -> None:
    rng = np.random.default_rng(0)
    edges = [(i, (i + 1) % n) for i in range(n)] + [(0, 3), (1, n // 2)]
    w = list(rng.uniform(0.25, 3.0, len(edges)))
    a = g.adjacency(n, edges, w)
    from agents.assemble import neighbour_table

    idx, wt = neighbour_table(a)
    qv = rng.normal(size=(n, 3))
    ev = consensus_error(qv, qv[idx], wt)
    np.testing.assert_allclose(ev, -(g.laplacian(a) @ qv), atol=1e-12)  # (24)
    np.testing.assert_allclose(ev.sum(axis=0), 0.0, atol=1e-12)  # Σ e_vi = 0 (undirected)


def test_tbg_boundary_conditions() -> None:
    tf = 4.0
    h, dh = time_base_generator(np.array([-1.0, 0.0, tf, 10.0]), tf)
    np.testing.assert_allclose(h, [1, 1, 0, 0])
    np.testing.assert_allclose(dh, [0, 0, 0, 0], atol=1e-15)
    # peak rate 1.5/t_f at t_f/2 (the feasibility check relies on it)
    t = np.linspace(0, tf, 4001)
    _, dh = time_base_generator(t, tf)
    assert np.max(np.abs(dh)) == pytest.approx(1.5 / tf, rel=1e-6)
    assert t[np.argmax(np.abs(dh))] == pytest.approx(tf / 2)


@given(st.floats(-5, 20), st.floats(0.1, 50))
def test_tbg_scalar_matches_vector(t: float, tf: float) -> None:
    h, dh = time_base_generator(t, tf)
    hs, dhs = tbg_scalar(t, tf)
    assert hs == pytest.approx(float(h), abs=1e-12)
    assert dhs == pytest.approx(float(dh), abs=1e-12)


def test_predefined_law_is_zero_at_start_and_after_tf() -> None:
    e0 = np.array([[1.0, -2.0, 0.5]])
    assert np.allclose(predefined_time_velocity(e0, e0, 0.0, 4.0, 20.0), 0.0)
    assert np.allclose(predefined_time_velocity(np.zeros((1, 3)), e0, 4.0, 4.0, 20.0), 0.0)


def test_finite_law_is_signed_square_root() -> None:
    e = np.array([[4.0, -9.0, 0.0]])
    np.testing.assert_allclose(finite_time_velocity(e, 0.5), [[1.0, -1.5, 0.0]])


@given(connected_graphs(), st.integers(0, 2**32 - 1))
def test_predefined_law_reaches_1e3_of_initial_error_at_tf(graph, seed) -> None:
    """Obstacle-free, ideal integrators: the formation error at t_f is ≤ 1e-3 of its start.

    (32) as written leaves a residual at t_f of order (k_f λ₂)⁻²: its tracking error obeys
    ξ̇ = −k_f L ξ + ḣ_p (L − I) e_v(0), which the feedforward does not cancel. So the gain is
    chosen against the graph, k_f λ₂ ≥ 20 (the seed's k_f = 20 on its λ₂ ≈ 1.3 graph).
    """
    n, edges = graph
    lam2 = g.algebraic_connectivity(g.adjacency(n, edges))
    k_f = max(20.0, 20.0 / lam2)
    qv0 = np.random.default_rng(seed).uniform(-5, 5, (n, 3))
    _, err, qv = run_consensus(n, edges, qv0, "predefined", k_f=k_f, tf_s=4.0, dt=1e-3)
    assert err[-1] <= 1e-3 * err[0]
    # and the law preserves the average of the virtual agents (the consensus point (36))
    np.testing.assert_allclose(qv.mean(axis=0), qv0.mean(axis=0), atol=1e-9)


def test_predefined_convergence_time_is_independent_of_the_start() -> None:
    n, edges = 7, [(0, 1), (1, 2), (2, 3), (3, 4), (4, 0), (5, 0), (5, 2), (6, 1), (6, 3)]
    rng = np.random.default_rng(3)
    for scale in (0.1, 1.0, 30.0):
        qv0 = scale * rng.uniform(-1, 1, (n, 3))
        t, err, _ = run_consensus(n, edges, qv0, "predefined", tf_s=4.0)
        assert err[-1] <= 1e-3 * err[0]
        assert err[len(t) // 2] > 0.2 * err[0]  # not done early: it follows h_p


def test_finite_time_law_converges_in_finite_time() -> None:
    """Finite time, not exponential: from 1e-3 to 1e-5 of the initial error takes a sliver of
    the time taken to reach 1e-3; for a linear (exponential) law it takes ~2/3 as long again."""
    n, edges = 7, [(0, 1), (1, 2), (2, 3), (3, 4), (4, 0), (5, 0), (5, 2), (6, 1), (6, 3)]
    qv0 = np.random.default_rng(2).uniform(-5, 5, (n, 3))

    def gap(law: str) -> float:
        t, err, _ = run_consensus(n, edges, qv0, law, k=0.5, dt=1e-3, t_end=25.0)
        t3 = t[np.argmax(err <= 1e-3 * err[0])]
        t5 = t[np.argmax(err <= 1e-5 * err[0])]
        assert err[-1] <= 1e-5 * err[0], law
        return (t5 - t3) / t3

    assert gap("finite") < 0.15
    assert gap("linear") > 0.5


def test_finite_time_law_moves_the_consensus_point() -> None:
    """(27) does not preserve the average (Σ sign·√ ≠ 0), unlike (32): a pitfall of the seed
    (docs/controller.md)."""
    n, edges = 4, [(0, 1), (0, 2), (0, 3)]  # a star: the hub's error is 3x a leaf's
    qv0 = np.array([[0.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0]])
    _, _, qv = run_consensus(n, edges, qv0, "finite", t_end=30.0)
    assert abs(qv.mean(axis=0)[0] - qv0.mean(axis=0)[0]) > 0.05
