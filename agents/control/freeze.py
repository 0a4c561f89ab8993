"""Commands that are safe to be frozen with (`runtime.freeze_safe_s`, beyond the seed).

If an agent's process stalls, its vehicle flies the last setpoint on until PX4 declares the
offboard link lost (COM_OF_LOSS_T, 1 s) and then brakes to a hold. At the tracking law's speeds
(4–5 m/s) that is metres of flight nobody steers: a mock flight with the agent host frozen for
1.5 s in the middle of the formation put an agent into a column. So each command u is scaled
down, where it has to be, until the straight flight along it for T = `freeze_safe_s` keeps the
body clear of every obstacle's surface and of every other agent flying its own command for as
long (the agents of one frozen host all fly on).

- Obstacles are convex, so the distance to one along a straight segment is a convex function
  of the position along it: its minimum is found by a ternary search (exact to 1 mm here).
- Two agents flying straight: their relative position is d₀ + (u_i − u_j)t, whose nearest
  approach over [0, T] is in closed form.
- The scale is the largest of 1, ½, ¼, ... (down to 1/64, then 0) that keeps everything
  clear: a command is never turned, only shortened, and a command that is already safe is left
  exactly as it was.

This does not steer: the avoidance task does. It only bounds how far a frozen agent can carry
its vehicle. Pure numpy.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
MARGIN_M = 0.05
SCALES = (1.0, 0.5, 0.25, 0.125, 1 / 16, 1 / 32, 1 / 64, 0.0)
TERNARY_STEPS = 24


def _segment_clearance(obstacles, start: FloatArray, delta: FloatArray) -> FloatArray:
    """Per row, the smallest signed distance to any obstacle along start + s·delta, s ∈ [0, 1]
    (each obstacle convex: ternary search on s per obstacle); an obstacle further than the
    segment's length counts at its distance from the start."""
    n = start.shape[0]
    signed0 = obstacles.query(start)[0]  # (N, K)
    out = signed0.min(axis=1)
    length = np.linalg.norm(delta, axis=1)
    for k, shape in enumerate(obstacles.shapes):
        if not np.any(signed0[:, k] <= length + 1.0):  # out of reach of every row
            continue
        lo, hi = np.zeros(n), np.ones(n)
        for _ in range(TERNARY_STEPS):
            a, b = lo + (hi - lo) / 3.0, hi - (hi - lo) / 3.0
            fa = shape.nearest(start + a[:, None] * delta).signed
            fb = shape.nearest(start + b[:, None] * delta).signed
            lower = fa < fb  # the minimum lies left of b
            hi = np.where(lower, b, hi)
            lo = np.where(lower, lo, a)
        s = 0.5 * (lo + hi)
        ends = np.minimum(shape.nearest(start).signed, shape.nearest(start + delta).signed)
        out = np.minimum(out, np.minimum(shape.nearest(start + s[:, None] * delta).signed,
                                         ends))
    return out


def _pair_clear(pos: FloatArray, u: FloatArray, others: FloatArray, other_u: FloatArray,
                hold_s: float, gap: FloatArray) -> FloatArray:
    """Per row, whether the nearest approach to each other agent over [0, T], both flying
    straight, stays above its gap (N,M)."""
    d0 = pos[:, None, :] - others  # (N,M,3)
    dv = u[:, None, :] - other_u
    vv = np.einsum("nmk,nmk->nm", dv, dv)
    t = np.where(vv > 1e-12, -np.einsum("nmk,nmk->nm", d0, dv) / np.maximum(vv, 1e-12), 0.0)
    t = np.clip(t, 0.0, hold_s)
    near = np.linalg.norm(d0 + t[..., None] * dv, axis=2)
    ok = ~np.isfinite(near) | (near >= gap)
    return ok.all(axis=1)


def freeze_safe(u: FloatArray, pos: FloatArray, hold_s: float, radii: FloatArray,
                obstacles=None, others: FloatArray | None = None,
                other_radius: float | None = None, other_u: FloatArray | None = None
                ) -> FloatArray:
    """u (N,3) scaled per row so that flying it straight for `hold_s` keeps every body clear.
    pos (N,3); radii (N,) the agents' body radii; obstacles an `ObstacleSet`; others (N,M,3)
    the other agents' positions per agent (NaN: none), other_u (N,M,3) their commands or
    velocities (0 if not given: a held vehicle), other_radius their body radius."""
    if hold_s <= 0.0:
        return u
    u = np.asarray(u, np.float64)
    n = u.shape[0]
    scale = np.ones(n)
    todo = np.ones(n, bool)
    obs_gap = radii + MARGIN_M
    if others is not None and others.shape[1]:
        o_u = np.zeros_like(others) if other_u is None else other_u
        rr = other_radius if other_radius is not None else float(radii.max())
        pair_gap = radii[:, None] + rr + MARGIN_M
        # agents already nearer than that: only their own approach must not shrink further
        now = np.linalg.norm(pos[:, None, :] - others, axis=2)
        pair_gap = np.where(np.isfinite(now), np.minimum(pair_gap, now), pair_gap)
    have_obs = obstacles is not None and obstacles.k
    if have_obs:
        obs_gap = np.minimum(obs_gap, obstacles.query(pos)[0].min(axis=1))
    for s in SCALES:
        if not todo.any():
            break
        rows = np.nonzero(todo)[0]
        us = u[rows] * s
        ok = np.ones(rows.size, bool)
        if have_obs and s > 0.0:
            ok &= _segment_clearance(obstacles, pos[rows], us * hold_s) >= obs_gap[rows] - 1e-9
        if others is not None and others.shape[1] and s > 0.0:
            ok &= _pair_clear(pos[rows], us, others[rows], o_u[rows], hold_s, pair_gap[rows])
        scale[rows[ok]] = s
        todo[rows[ok]] = False
    scale[todo] = 0.0
    return u if np.all(scale == 1.0) else u * scale[:, None]
