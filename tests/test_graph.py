from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agents.control import graph as g


def test_laplacian_of_weighted_path() -> None:
    a = g.adjacency(3, [(0, 1), (1, 2)], [2.0, 0.5])
    lap = g.laplacian(a).toarray()
    np.testing.assert_allclose(lap, [[2, -2, 0], [-2, 2.5, -0.5], [0, -0.5, 0.5]])
    assert np.allclose(lap.sum(axis=1), 0)
    assert g.is_connected(a)


def test_disconnected_graph_has_zero_fiedler_value() -> None:
    a = g.adjacency(4, [(0, 1), (2, 3)])
    assert not g.is_connected(a)
    assert g.algebraic_connectivity(a) == pytest.approx(0.0, abs=1e-12)


def test_ring_spectrum() -> None:
    # ring of n: eigenvalues 2 - 2 cos(2πk/n)
    n = 5
    a = g.adjacency(n, [(i, (i + 1) % n) for i in range(n)])
    expect = np.sort(2 - 2 * np.cos(2 * np.pi * np.arange(n) / n))
    np.testing.assert_allclose(g.laplacian_spectrum(a), expect, atol=1e-12)
    assert g.algebraic_connectivity(a) == pytest.approx(expect[1])


@pytest.mark.parametrize(("edges", "weights", "msg"), [
    ([(0, 0)], None, "self-loop"),
    ([(0, 5)], None, "outside"),
    ([(0, 1), (1, 0)], None, "twice"),
    ([(0, 1)], [0.0], "positive"),
    ([(0, 1)], [float("nan")], "positive"),
])
def test_adjacency_rejects(edges, weights, msg) -> None:
    with pytest.raises(ValueError, match=msg):
        g.adjacency(3, edges, weights)


@given(st.integers(2, 12), st.data())
def test_random_tree_is_connected_and_laplacian_psd(n: int, data) -> None:
    parents = [data.draw(st.integers(0, i - 1)) for i in range(1, n)]
    a = g.adjacency(n, [(i, p) for i, p in zip(range(1, n), parents, strict=True)])
    assert g.is_connected(a)
    ev = g.laplacian_spectrum(a)
    assert ev[0] == pytest.approx(0.0, abs=1e-9)
    assert ev[1] > 1e-9
    nbrs = g.neighbour_lists(a)
    assert sum(len(i) for i, _ in nbrs) == 2 * (n - 1)


@given(st.integers(1, 30), st.data())
def test_components_match_scipy_csgraph(n: int, data) -> None:
    """The breadth-first labels (which spare every process the csgraph import) partition the
    agents exactly as scipy's connected_components does."""
    from scipy.sparse.csgraph import connected_components

    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    edges = data.draw(st.lists(st.sampled_from(pairs), unique=True, max_size=2 * n)
                      if pairs else st.just([]))
    a = g.adjacency(n, edges)
    ours = g.components(a)
    k, theirs = connected_components(a, directed=False)
    assert ours.max(initial=-1) + 1 == k
    # the same partition: a one-to-one map between the two labellings
    assert len(set(zip(ours.tolist(), theirs.tolist(), strict=True))) == k
    assert g.is_connected(a) == (k == 1)


@given(st.integers(1, 25), st.data())
def test_the_numpy_csr_is_scipys_adjacency(n: int, data) -> None:
    """`csr` (what live processes use, no scipy) holds the rows scipy's matrix holds, in the
    same order, and gives the same components, Laplacian and spectrum."""
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    edges = data.draw(st.lists(st.sampled_from(pairs), unique=True, max_size=3 * n)
                      if pairs else st.just([]))
    w = data.draw(st.lists(st.floats(0.1, 5.0), min_size=len(edges), max_size=len(edges)))
    ours, theirs = g.csr(n, edges, w), g.adjacency(n, edges, w)
    np.testing.assert_array_equal(ours.indptr, theirs.indptr)
    np.testing.assert_array_equal(ours.indices, theirs.indices)
    np.testing.assert_array_equal(ours.data, theirs.data)
    np.testing.assert_array_equal(ours.toarray(), theirs.toarray())
    np.testing.assert_array_equal(g.components(ours), g.components(theirs))
    np.testing.assert_allclose(g.laplacian_dense(ours), g.laplacian(theirs).toarray())
    for (i1, w1), (i2, w2) in zip(g.neighbour_lists(ours), g.neighbour_lists(theirs),
                                  strict=True):
        np.testing.assert_array_equal(i1, i2)
        np.testing.assert_array_equal(w1, w2)


def test_a_live_agent_never_imports_scipy() -> None:
    """An agent (its config checked, its runtime built, one step flown), a launcher's checks
    and the dashboard's layout run without scipy: each would pay about 0.2 s of CPU at start.
    (`control.clear_slots`, on in the live config, does need it: its point and plan, computed
    once per process before take-off, cost about 1.5 s of CPU with the import.)"""
    import subprocess
    import sys

    code = """
import sys, time
sys.path.insert(0, 'tests')
from conftest import CONFIGS
from agents.config import load
from agents.checks import feasibility_report
from gcs.reach import reach_notes
import test_host as th
cfg = load(CONFIGS / 'paper_predefined_live.yaml')
cfg = cfg.model_copy(update={'control': cfg.control.model_copy(update={'clear_slots': False})})
th.CFG = cfg
feasibility_report(cfg); reach_notes(cfg, sim=False, fixes=False)
agents = th._fleet([a.start_enu_m for a in th.CFG.agents], time.time() - 1.0)
from agents.host import _period
_period(agents, None)
import gcs.dashboard, gcs.launch, sitl_mock.server
print(sorted(m for m in sys.modules if m.split('.')[0] == 'scipy'))
"""
    from pathlib import Path

    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120, cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout
