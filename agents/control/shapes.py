"""Formation shapes: slot positions (N,3) centred on the origin, neighbouring slots a spacing
apart. `gcs new-fleet` builds fleets on them and a mission's `reshape` flies them
(`agents.control.mission`). Pure numpy."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
SHAPES = ("line", "ring", "grid", "sphere")


def slots(kind: str, n: int, spacing_m: float,
          axis_enu: tuple[float, float, float] = (1.0, 0.0, 0.0)) -> FloatArray:
    """n slots of `kind`, centred on the origin: a line along `axis_enu`, a horizontal ring,
    a horizontal grid (boustrophedon, so that consecutive slots neighbour), or a sphere (a
    Fibonacci lattice)."""
    if n == 1:
        return np.zeros((1, 3))
    if kind == "line":
        axis = np.asarray(axis_enu, np.float64)
        norm = float(np.linalg.norm(axis))
        if not norm > 0.0:
            raise ValueError("a line's axis must not be zero")
        pts = np.arange(n, dtype=np.float64)[:, None] * spacing_m * (axis / norm)[None]
    elif kind == "ring":
        r = spacing_m / (2.0 * math.sin(math.pi / n))
        a = 2.0 * math.pi * np.arange(n) / n
        pts = np.column_stack([r * np.cos(a), r * np.sin(a), np.zeros(n)])
    elif kind == "grid":
        side = math.ceil(math.sqrt(n))
        k = np.arange(n)
        row, col = k // side, k % side
        col = np.where(row % 2 == 1, side - 1 - col, col)  # boustrophedon: neighbours in order
        pts = np.column_stack([col * spacing_m, row * spacing_m, np.zeros(n)]).astype(float)
    elif kind == "sphere":
        # about equal area per point, so the radius for a spacing is √(n/(4π))·spacing (and at
        # least the spacing for the fewest points)
        r = max(spacing_m, spacing_m * math.sqrt(n / (4.0 * math.pi)) * 1.05)
        k = np.arange(n) + 0.5
        z = 1.0 - 2.0 * k / n
        ang = math.pi * (1.0 + math.sqrt(5.0)) * k
        rho = np.sqrt(1.0 - z * z)
        pts = r * np.column_stack([rho * np.cos(ang), rho * np.sin(ang), z])
    else:
        raise ValueError(f"unknown shape {kind!r} (one of {', '.join(SHAPES)})")
    return pts - pts.mean(axis=0)
