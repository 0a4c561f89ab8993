"""Consensus of virtual agents: the formation task (Section 3.2).

Shapes: N agents, M neighbour slots per agent (padded; a padded slot has weight 0), 3 axes.
Positions in the fleet ENU frame, metres; velocities m/s; times in seconds from the formation
start t0.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


# The consensus reads every position carried on to the period's time by its velocity over its
# age (`carried`): the vehicle's own (streamed at the control rate, so up to a period old, in a
# phase against the loop that each run draws anew) and each neighbour's beacon. Uncarried, those
# ages add to the vehicle's lag: on the live config (k_f·λ_max = 5.2 1/s) a run whose own
# positions came 40 ms old rang on after t_f at 0.04-0.06 m against its 0.05 m tolerance for
# 12 s (formed at 32 s, not 21 s); carried, the simulator with own data 40-60 ms and
# neighbours' 60-120 ms old forms as it does on fresh data (20.8 s). Never beyond this age
# (older data pauses the formation or faults the vehicle anyway).
CARRY_MAX_S = 0.5


def carried(pos, vel, age_s):
    """Where a vehicle whose data is `age_s` old is now, to first order: `pos` + `vel` · age,
    the age clipped to [0, CARRY_MAX_S] (not a number: 0); a velocity that is not finite
    carries nothing. (3,) with a float age, or (K,3) with (K,) ages: an agent host calls it
    once per agent and period for its own position and once for all its neighbours'."""
    vel = np.asarray(vel, dtype=np.float64)
    if not math.isfinite(float(np.vdot(vel, vel))):  # a NaN or inf (or a square past 1e308)
        vel = np.where(np.isfinite(vel), vel, 0.0)
    if isinstance(age_s, float | int) or np.ndim(age_s) == 0:  # one: Python's arithmetic
        age = float(age_s)
        return pos + (min(age, CARRY_MAX_S) if age > 0.0 else 0.0) * vel
    age = np.fmin(np.fmax(age_s, 0.0), CARRY_MAX_S)  # fmax takes 0 over a NaN
    return pos + age[..., None] * vel


def carried_beacons(used: list, field: str) -> np.ndarray:
    """(K,3): `field` (a position) of each neighbour's beacon state in `used` ((id, state, age
    s) rows; the state has `vel_enu_m_s` too) carried on by its velocity over its age, as
    `carried` carries them (the same floating-point operations; only a zero's sign may
    differ); (0,3) if none. In Python's
    arithmetic: a host calls it for every agent each period, with a handful of neighbours,
    where stacking them into arrays for `carried` cost three times as much."""
    if not used:
        return np.zeros((0, 3))
    rows = []
    for _, st, age in used:
        p, v = getattr(st, field).tolist(), st.vel_enu_m_s.tolist()
        a = float(age)  # (a float32 age would round the sums to float32)
        a = a if a > 0.0 else 0.0  # a NaN age carries nothing, as `carried`
        if a > CARRY_MAX_S:
            a = CARRY_MAX_S
        # a component that is not finite carries nothing (x - x is 0 only for a finite x)
        rows.append([p[0] + a * v[0] if v[0] - v[0] == 0.0 else p[0],
                     p[1] + a * v[1] if v[1] - v[1] == 0.0 else p[1],
                     p[2] + a * v[2] if v[2] - v[2] == 0.0 else p[2]])
    return np.array(rows, dtype=np.float64)


def virtual_positions(pos_enu_m: FloatArray, offset_enu_m: FloatArray) -> FloatArray:
    """q_vi = q_i + v_i (21). Both (N,3) -> (N,3)."""
    return pos_enu_m + offset_enu_m


def consensus_error(
    qv_self: FloatArray, qv_nbrs: FloatArray, weights: FloatArray
) -> FloatArray:
    """e_vi = Σ_j a_ij (q_vj − q_vi) over graph neighbours (23).

    qv_self (N,3), qv_nbrs (N,M,3), weights (N,M) → (N,3). The live agent calls it with N = 1
    and its neighbours' beacons; the simulator with every agent and a padded neighbour table.
    """
    if qv_self.shape[0] <= 64:  # a few rows: one call
        return np.matmul(weights[:, None, :], qv_nbrs - qv_self[:, None, :])[:, 0, :]
    # many (the simulator's large fleets): slot by slot, half the cost of the batched product
    e = np.zeros_like(qv_self)
    for j in range(weights.shape[1]):
        e += weights[:, j, None] * (qv_nbrs[:, j] - qv_self)
    return e


def time_base_generator(t_s: FloatArray | float, tf_s: float) -> tuple[FloatArray, FloatArray]:
    """The cubic TBG of Section 4.2: h_p = 2(t/t_f)³ − 3(t/t_f)² + 1 for 0 ≤ t < t_f, else 0.

    Returns (h_p, ḣ_p). Before the start (t < 0) h_p = 1, ḣ_p = 0; h_p(0) = 1, h_p(t_f) = 0
    and ḣ_p(0) = ḣ_p(t_f) = 0 as Theorem 3.2 requires.
    """
    t = np.asarray(t_s, dtype=np.float64)
    s = np.clip(t / tf_s, 0.0, 1.0)
    h = 2.0 * s**3 - 3.0 * s**2 + 1.0
    dh = (6.0 * s**2 - 6.0 * s) / tf_s
    return h, dh


def finite_time_velocity(e_v: FloatArray, k: float) -> FloatArray:
    """u_i = k ⌊e_vi⌉^½, elementwise |e|^½ sign(e) (26)–(27). (N,3) → (N,3)."""
    return k * np.sign(e_v) * np.sqrt(np.abs(e_v))


def tbg_scalar(t_s: float, tf_s: float) -> tuple[float, float]:
    """`time_base_generator` for one time (plain floats: the per-period hot path)."""
    s = min(max(t_s / tf_s, 0.0), 1.0)
    return 2.0 * s**3 - 3.0 * s**2 + 1.0, (6.0 * s**2 - 6.0 * s) / tf_s


def predefined_time_velocity(
    e_v: FloatArray, e_v0: FloatArray, t_s: float, tf_s: float, k_f: float
) -> FloatArray:
    """u_i = −ḣ_p(t) e_vi(0) + k_f (e_vi(t) − h_p(t) e_vi(0)) (32).

    e_v, e_v0 (N,3); t_s the time since the common start t0 at which e_v0 was latched.
    """
    h, dh = tbg_scalar(float(t_s), tf_s)
    return k_f * e_v - (dh + k_f * h) * e_v0


def peak_tbg_speed(displacement_m: FloatArray | float, tf_s: float) -> FloatArray:
    """Largest speed the cubic TBG asks for to cover a displacement in t_f: 1.5·|d|/t_f."""
    return 1.5 * np.abs(np.asarray(displacement_m, dtype=np.float64)) / tf_s
