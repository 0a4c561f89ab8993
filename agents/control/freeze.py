"""Commands that are safe to be frozen with (`runtime.freeze_safe_s`, beyond the seed).

If an agent's process stalls, its vehicle flies the last setpoint on until PX4 declares the
offboard link lost (COM_OF_LOSS_T, 1 s) and then brakes to a hold. At the tracking law's speeds
(4–5 m/s) that is metres of flight nobody steers: a mock flight with the agent host frozen for
1.5 s in the middle of the formation put an agent into a column. So every command is made safe
to hold for T = `freeze_safe_s`: flown straight for T, it brings no body to an obstacle's
surface or to another body.

The distance to a convex obstacle is a convex function along a straight line, so it falls at
most at its initial rate: with a closing speed c toward the obstacle (c = −u·n, n the outward
normal at the nearest point) and a distance ρ, the straight flight u for T keeps at least
ρ − cT. The command's closing speed toward each obstacle is therefore cut to
(ρ − r − margin)/T (r the body radius) by removing the excess along n: ḣ ≥ −h/T, a barrier
condition, continuous in the state. Toward another agent (centres d apart) each takes half:
(d − r_i − r_j − margin)/(2T), for the agents of one frozen host all fly on. Motion along or
away from an obstacle is untouched, the command's norm never grows, and where nothing is
within reach the command is exactly what it was. Prisms are convex per face only: for a
concave one the bound holds for the face that is nearest. Pure numpy.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
MARGIN_M = 0.05


def freeze_safe(u: FloatArray, pos: FloatArray, hold_s: float, radii: FloatArray,
                obstacles=None, others: FloatArray | None = None,
                other_radius: float | None = None) -> FloatArray:
    """u (N,3) with each closing speed cut so that flying it straight for `hold_s` keeps every
    body clear. pos (N,3); radii (N,) the agents' body radii; obstacles an `ObstacleSet`;
    others (N,M,3) the other agents' positions per agent (NaN: none) and their body radius."""
    if hold_s <= 0.0:
        return u
    u = np.array(u, np.float64)
    if obstacles is not None and obstacles.k:
        signed, normal = obstacles.query(pos)  # (N,K), (N,K,3)
        for k in range(signed.shape[1]):
            n = normal[:, k]
            closing = -np.einsum("ij,ij->i", u, n)
            allowed = np.maximum(signed[:, k] - radii - MARGIN_M, 0.0) / hold_s
            excess = np.maximum(closing - allowed, 0.0)
            if excess.any():
                u += excess[:, None] * n
    if others is not None and others.shape[1]:
        rr = radii + (other_radius if other_radius is not None else radii.max())
        d = pos[:, None, :] - others  # (N,M,3), from each other agent to this one
        dist = np.linalg.norm(d, axis=2)
        live = np.isfinite(dist) & (dist > 1e-9)
        for m in range(others.shape[1]):
            lm = live[:, m]
            if not lm.any():
                continue
            n = np.where(lm[:, None], d[:, m] / np.where(lm, dist[:, m], 1.0)[:, None], 0.0)
            closing = -np.einsum("ij,ij->i", u, n)
            gap = np.where(lm, dist[:, m], np.inf) - rr
            allowed = np.maximum(gap - MARGIN_M, 0.0) / (2.0 * hold_s)
            excess = np.where(lm, np.maximum(closing - allowed, 0.0), 0.0)
            if excess.any():
                u += excess[:, None] * n
    return u
