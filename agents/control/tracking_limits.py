"""What the limits allow the tracking law (agents/control/tracking.py): does a feedforward fit
the velocity limits, PX4's own speed limits and its tilt limit, and the shortest t_f that does.
`gcs check`, `gcs launch` and an agent that identified its vehicle (agents/identifying.py) ask.

Pure numpy; no I/O.
"""

from __future__ import annotations

import math

import numpy as np

from agents.control.limits import VelocityLimits
from agents.control.tracking import FloatArray, Profile, Response, build_profile

# PX4's own offboard limits (MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP / _DN) and tilt limit (45°)
PX4_LIMITS = VelocityLimits(max_horizontal_m_s=12.0, max_up_m_s=3.0, max_down_m_s=1.5)
PX4_ACCEL_MAX_M_S2 = 9.80665  # g·tan 45°
HEADROOM = 0.8  # the feedforward may use this much of a limit; the rest is the feedback's
CHECK_POINTS = 801


def _table(prof: Profile) -> FloatArray:
    """A profile's g over the motion and at its end (the tail's start), per axis: (K+1, 3)."""
    return np.concatenate([prof.g, np.array(prof.tail_g)[:, None]], axis=1)[[0, 0, 1]].T


def fits(resp: Response, tf_s: float, d_enu_m: FloatArray, limits: VelocityLimits,
         headroom: float = HEADROOM, b_enu_m: FloatArray | None = None) -> tuple[bool, int]:
    """Does the feedforward for displacements D (N,3) (and detours b (N,3)) over t_f stay
    within `headroom` of the velocity limits (and, for PX4, of its own speed and tilt
    limits)? (ok, worst agent)."""
    prof = build_profile(resp, tf_s, CHECK_POINTS)
    u = d_enu_m[:, None, :] * _table(prof)[None, :, :]  # (N, K, 3)
    acc_k = np.linalg.norm(d_enu_m[:, None, :2] * prof.accel_sp[None, :, None], axis=2)
    if b_enu_m is not None and np.any(b_enu_m != 0.0):
        det = build_profile(resp, tf_s, CHECK_POINTS, "bump")
        u = u + b_enu_m[:, None, :] * _table(det)[None, :, :]
        acc_k = np.linalg.norm(d_enu_m[:, None, :2] * prof.accel_sp[None, :, None] +
                               b_enu_m[:, None, :2] * det.accel_sp[None, :, None], axis=2)
    u = u / headroom
    flat = u.reshape(-1, 3)
    f = limits.scale_factor(flat) if limits.any else np.ones(flat.shape[0])
    if resp.model == "px4":
        f = np.minimum(f, PX4_LIMITS.scale_factor(flat))
    worst = f.reshape(u.shape[:2]).min(axis=1)
    if resp.model == "px4":
        acc = acc_k.max(axis=1) / headroom
        worst = np.minimum(worst, np.where(acc > PX4_ACCEL_MAX_M_S2,
                                           PX4_ACCEL_MAX_M_S2 / np.maximum(acc, 1e-12), 1.0))
    k = int(np.argmin(worst)) if worst.size else -1
    return bool(worst.size == 0 or worst[k] >= 1.0 - 1e-9), k


def shortest_tf(resp: Response, d_enu_m: FloatArray, limits: VelocityLimits,
                headroom: float = HEADROOM, b_enu_m: FloatArray | None = None
                ) -> tuple[float, int]:
    """The shortest t_f (s, to 1 %) whose feedforward `fits`, and the agent that sets it."""
    d_enu_m = np.asarray(d_enu_m, np.float64).reshape(-1, 3)
    kw = {"headroom": headroom, "b_enu_m": b_enu_m}
    if not np.any(np.abs(d_enu_m) > 0):
        return 0.0, -1
    lo, hi = 0.05, 1.0
    while not fits(resp, hi, d_enu_m, limits, **kw)[0]:
        lo, hi = hi, 2.0 * hi
        if hi > 1e5:
            return math.inf, fits(resp, hi, d_enu_m, limits, **kw)[1]
    while hi - lo > 0.01 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if fits(resp, mid, d_enu_m, limits, **kw)[0] else (mid, hi)
    return hi, fits(resp, lo, d_enu_m, limits, **kw)[1]
