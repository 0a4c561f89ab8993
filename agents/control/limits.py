"""Velocity saturation and the t_f feasibility check.

Saturation scales the whole command by one factor (its direction is kept, so a saturated
formation command still points at the formation), the smallest factor that satisfies every
configured limit: the 3-D norm, the horizontal norm, each axis, and PX4-like asymmetric
vertical limits (climb and descent).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class VelocityLimits:
    max_speed_m_s: float | None = None  # 3-D norm
    max_horizontal_m_s: float | None = None  # ‖(u_x, u_y)‖
    max_axis_m_s: tuple[float, float, float] | None = None  # |u_x|, |u_y|, |u_z|
    max_up_m_s: float | None = None  # u_z ≤ (ENU, z up)
    max_down_m_s: float | None = None  # −u_z ≤

    def scale_factor(self, u: FloatArray) -> FloatArray:
        """The factor in (0, 1] that brings each row of u (N,3) within every limit."""
        f = np.ones(u.shape[0])

        def cap(value: FloatArray, limit: float | None) -> None:
            nonlocal f
            if limit is None:
                return
            with np.errstate(divide="ignore", invalid="ignore"):
                f = np.minimum(f, np.where(value > limit, limit / value, 1.0))

        cap(np.linalg.norm(u, axis=1), self.max_speed_m_s)
        cap(np.linalg.norm(u[:, :2], axis=1), self.max_horizontal_m_s)
        if self.max_axis_m_s is not None:
            for k in range(3):
                cap(np.abs(u[:, k]), self.max_axis_m_s[k])
        cap(u[:, 2], self.max_up_m_s)
        cap(-u[:, 2], self.max_down_m_s)
        return f

    @cached_property
    def any(self) -> bool:
        return any(x is not None for x in (self.max_speed_m_s, self.max_horizontal_m_s,
                                           self.max_axis_m_s, self.max_up_m_s, self.max_down_m_s))

    def saturate(self, u: FloatArray) -> FloatArray:
        if not self.any:
            return u
        return u * self.scale_factor(u)[:, None]

    def speed_bound(self, direction: FloatArray) -> FloatArray:
        """Largest speed allowed along unit directions (N,3)."""
        return self.scale_factor(direction * 1e6) * 1e6


@lru_cache(maxsize=16)
def _no_rows(n: int) -> NDArray[np.bool_]:
    """No bad row (read-only, shared)."""
    r = np.zeros(n, dtype=bool)
    r.flags.writeable = False
    return r


def sanitize(u: FloatArray) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Rows with any non-finite component become 0 (never forwarded). Returns (u, bad rows)."""
    if math.isfinite(u.sum()):  # a NaN or ±inf anywhere makes the sum non-finite
        return u, _no_rows(u.shape[0])
    bad = ~np.isfinite(u).all(axis=1)
    if not np.count_nonzero(bad):  # finite entries whose sum overflows
        return u, bad
    return np.where(bad[:, None], 0.0, u), bad


@dataclass(frozen=True)
class Feasibility:
    ok: bool
    peak_speed_m_s: float  # what the TBG asks for, 1.5·|d|/t_f, worst agent
    allowed_speed_m_s: float  # what the limits allow along that agent's path
    min_tf_s: float  # the shortest t_f the limits allow for this start
    worst_agent: int


def tf_feasibility(
    displacement_enu_m: FloatArray, tf_s: float, limits: VelocityLimits
) -> Feasibility:
    """Can every agent cover its displacement (N,3) in t_f under the cubic TBG's profile?

    Under ideal tracking each virtual agent travels straight to the consensus point with the
    cubic profile, peak speed 1.5·‖d‖/t_f (at t_f/2).
    """
    dist = np.linalg.norm(displacement_enu_m, axis=1)
    if dist.size == 0 or not np.any(dist > 0):
        return Feasibility(True, 0.0, np.inf, 0.0, -1)
    unit = displacement_enu_m / np.maximum(dist, 1e-12)[:, None]
    allowed = limits.speed_bound(unit)
    peak = 1.5 * dist / tf_s
    min_tf = 1.5 * dist / allowed
    worst = int(np.argmax(min_tf))
    return Feasibility(bool(np.all(peak <= allowed * (1 + 1e-9))), float(peak[worst]),
                       float(allowed[worst]), float(min_tf[worst]), worst)
