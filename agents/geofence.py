"""The geofence on a velocity command (`runtime.geofence`), for `AgentRuntime`."""

from __future__ import annotations

import math

import numpy as np


def fence_command(runtime, u: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """The geofence on a command: at or beyond a face no further out, outside it back in at the
    goto speed (per axis; plain floats: three numbers, every period). `runtime` is the config's
    `runtime` block."""
    g = runtime.geofence
    if g is None:
        return u
    px, py, pz = pos.tolist()
    if not (math.isfinite(px) and math.isfinite(py) and math.isfinite(pz)):
        return u
    back = runtime.goto_speed_m_s
    out = []
    for p, c, lo, hi in zip((px, py, pz), u.tolist(), g.min_enu_m, g.max_enu_m, strict=True):
        if p < lo:
            c = back  # outside: come back in
        elif p > hi:
            c = -back
        elif (p <= lo and c < 0) or (p >= hi and c > 0):
            c = 0.0  # at a face: no further
        out.append(c)
    return np.array(out)
