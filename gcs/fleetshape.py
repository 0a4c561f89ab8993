"""The shapes, pads, assignments and graphs `gcs new-fleet` (gcs/newfleet.py) builds a fleet
from: slot positions centred on the origin, start pads, the assignment of starts to slots of
least total squared distance, and connected graphs over the slots. (scipy is imported where it
is used: every `gcs` command builds new-fleet's parser from this package.)"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from agents.control import graph as g
from agents.control.shapes import slots

FloatArray = NDArray[np.float64]
FORMATIONS = ("ring", "grid", "sphere", "file")


class FleetSpecError(ValueError):
    """A request `new-fleet` cannot turn into a fleet (said as the option to change)."""


# ---- shapes -------------------------------------------------------------------------------
def shape(formation: str, n: int, spacing_m: float, shape_file: Path | None = None) -> FloatArray:
    """n slot positions (N,3), centred on the origin, neighbouring slots `spacing_m` apart."""
    if formation in ("ring", "grid", "sphere"):
        return slots(formation, n, spacing_m)
    if formation == "file":
        pts = read_shape(shape_file)
        if pts.shape[0] != n:
            raise FleetSpecError(f"--shape {shape_file}: {pts.shape[0]} points, but --count "
                                 f"is {n}")
    else:
        raise FleetSpecError(f"--formation {formation!r}: one of {', '.join(FORMATIONS)}")
    return pts - pts.mean(axis=0)


def read_shape(path: Path | None) -> FloatArray:
    """Slot positions from a file: one `x y z` (or `x, y, z`) per line, metres ENU; `#`
    comments. (A YAML or JSON list of [x, y, z] works too.)"""
    if path is None:
        raise FleetSpecError("--formation file needs --shape FILE")
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise FleetSpecError(f"--shape {path}: {exc.strerror or exc}") from None
    rows = []
    stripped = text.strip()
    if stripped.startswith(("[", "-")):  # a YAML (or JSON) list, flow or block style
        import yaml

        try:
            rows = [list(map(float, r)) for r in yaml.safe_load(stripped)]
        except (yaml.YAMLError, TypeError, ValueError) as exc:
            raise FleetSpecError(f"--shape {path}: not a list of [x, y, z]: {exc}") from None
    else:
        for k, line in enumerate(text.splitlines(), 1):
            line = line.split("#", 1)[0].replace(",", " ").strip()
            if not line:
                continue
            try:
                rows.append([float(x) for x in line.split()])
            except ValueError:
                raise FleetSpecError(f"--shape {path}, line {k}: not three numbers: "
                                     f"{line!r}") from None
    if not rows or any(len(r) != 3 for r in rows):
        raise FleetSpecError(f"--shape {path}: every point needs x, y and z")
    pts = np.asarray(rows, float)
    if not np.isfinite(pts).all():
        raise FleetSpecError(f"--shape {path}: a coordinate is not finite")
    return pts


def start_layout(kind: str, n: int, spacing_m: float) -> FloatArray:
    """Where the drones begin (their hover points after take-off), centred on the origin at
    altitude 0 (the caller lifts them): a square pad or a line."""
    k = np.arange(n)
    if kind == "grid":
        side = math.ceil(math.sqrt(n))
        pts = np.column_stack([(k % side) * spacing_m, (k // side) * spacing_m, np.zeros(n)])
    elif kind == "line":
        pts = np.column_stack([k * spacing_m, np.zeros(n), np.zeros(n)])
    else:
        raise FleetSpecError(f"--starts {kind!r}: grid or line")
    pts = pts.astype(float)
    return pts - pts.mean(axis=0)


def scaled_separation(points: FloatArray, axes: tuple[float, float, float]) -> float:
    """The least pairwise distance in the safety ellipsoid's metric, √(dᵀEd)."""
    from scipy.spatial import cKDTree

    if points.shape[0] < 2:
        return math.inf
    d, _ = cKDTree(points / np.asarray(axes)).query(points / np.asarray(axes), k=2)
    return float(d[:, 1].min())


def assign(starts: FloatArray, slots: FloatArray) -> NDArray[np.int64]:
    """slot of each start: least sum of squared distances."""
    from scipy.optimize import linear_sum_assignment

    cost = ((starts[:, None, :] - slots[None, :, :]) ** 2).sum(axis=2)
    rows, cols = linear_sum_assignment(cost)
    out = np.empty(starts.shape[0], np.int64)
    out[rows] = cols
    return out


# ---- graphs -------------------------------------------------------------------------------
def graph_edges(spec: str, slots: FloatArray, seed: int = 0) -> list[tuple[int, int]]:
    """Edges between slot indices for `spec` (a kind, or kinds joined by +): connected, no
    duplicates."""
    n = slots.shape[0]
    if n < 2:
        return []
    edges: set[tuple[int, int]] = set()
    rng = np.random.default_rng(seed)
    for kind in spec.split("+"):
        edges |= _kind_edges(kind.strip(), slots, rng)
    return sorted(_joined(slots, edges))


def _count(kind: str, low: int) -> int:
    try:
        k = int(kind.split(":", 1)[1])
    except (IndexError, ValueError):
        raise FleetSpecError(f"--graph {kind!r}: {kind.split(':')[0]}:K with K a whole "
                             "number") from None
    if k < low:
        raise FleetSpecError(f"--graph {kind!r}: K must be at least {low}")
    return k


def _kind_edges(kind: str, slots: FloatArray, rng: np.random.Generator) -> set[tuple[int, int]]:
    from scipy.spatial import cKDTree

    n = slots.shape[0]
    edges: set[tuple[int, int]] = set()

    def add(a: int, b: int) -> None:
        if a != b:
            edges.add((min(a, b), max(a, b)))

    if kind.startswith("random:"):
        # K/2 random Hamiltonian cycles (K odd: one more; K ≥ 3, since one cycle is a ring):
        # an expander with high probability,
        # whose λ₂/λ_max does not shrink with N as a neighbourhood graph's does
        for _ in range((_count(kind, 3) + 1) // 2):
            order = rng.permutation(n)
            for i in range(n):
                add(int(order[i]), int(order[(i + 1) % n]))
    elif kind == "ring":
        for i in range(n):
            add(i, (i + 1) % n)
    elif kind.startswith("knn:"):
        k = min(_count(kind, 1), n - 1)
        _, idx = cKDTree(slots).query(slots, k=k + 1)
        for i in range(n):
            for j in idx[i, 1:]:
                add(i, int(j))
    elif kind == "delaunay":
        for a, b in _delaunay_pairs(slots):
            add(a, b)
    else:
        raise FleetSpecError(f"--graph {kind!r}: ring, knn:K, delaunay or random:K (or "
                             "several joined by +)")
    return edges


def _delaunay_pairs(slots: FloatArray) -> set[tuple[int, int]]:
    from scipy.spatial import ConvexHull, Delaunay

    n = slots.shape[0]
    if n == 2:
        return {(0, 1)}
    span = slots.max(axis=0) - slots.min(axis=0)
    flat = span[2] <= 1e-9 * max(1.0, float(span.max()))
    pairs: set[tuple[int, int]] = set()
    try:
        if flat:
            simplices = Delaunay(slots[:, :2], qhull_options="QJ").simplices
        else:
            hull = ConvexHull(slots)
            on_hull = np.unique(hull.simplices).size == n  # a shell (a sphere): its surface
            simplices = hull.simplices if on_hull else \
                Delaunay(slots, qhull_options="QJ").simplices
    except Exception:  # qhull: too few or degenerate points (a line): the slots in order
        return {(i, i + 1) for i in range(n - 1)}
    for s in simplices:
        for a in range(len(s)):
            for b in range(a + 1, len(s)):
                pairs.add((int(min(s[a], s[b])), int(max(s[a], s[b]))))
    return pairs


def _joined(slots: FloatArray, edges: set[tuple[int, int]]) -> set[tuple[int, int]]:
    """edges plus, while the graph falls apart, an edge from the smallest part to the nearest
    slot outside it."""
    from scipy.spatial import cKDTree

    n = slots.shape[0]
    while True:
        comp = g.components(g.csr(n, sorted(edges)))
        labels, counts = np.unique(comp, return_counts=True)
        if labels.size <= 1:
            return edges
        small = labels[counts.argmin()]
        inside = np.flatnonzero(comp == small)
        outside = np.flatnonzero(comp != small)
        d, j = cKDTree(slots[outside]).query(slots[inside], k=1)
        i = int(d.argmin())
        a, b = int(inside[i]), int(outside[j[i]])
        edges.add((min(a, b), max(a, b)))


def lambda_max(n: int, edges: list[tuple[int, int]]) -> float:
    """λ_max of the unit-weight Laplacian."""
    if n < 2 or not edges:
        return 0.0
    if n <= 2000:
        return float(g.laplacian_spectrum(g.csr(n, edges))[-1])
    from scipy.sparse.linalg import eigsh

    return float(eigsh(g.laplacian(g.csr(n, edges)).astype(float), k=1, which="LA",
                       return_eigenvectors=False)[0])
