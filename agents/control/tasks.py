"""The avoidance task: task error e_o and Jacobian J of the obstacle an agent attends to.

Fixed obstacles (13)–(15): ρ = signed distance to the nearest surface point, J = the outward
unit normal (= (q − q_o)ᵀ/ρ outside), e_o = ρ − R.

Other agents (16)–(17), a prolate safety ellipsoid E = diag(1/a², 1/b², 1/c²) about the other
agent: s = dᵀ E d − 1, ρ = √s, J = (E d)ᵀ / ρ, e_o = ρ − R_a. (16) is imaginary inside the
ellipsoid (s < 0, already in collision) and its push-out speed −λ e_o / ‖J‖ = λ(R_a − ρ)ρ/‖Ed‖
fades to 0 at its surface. We clamp ρ from below at R_a/2, where the factor (R_a − ρ)ρ peaks:
closer than that (and inside the ellipsoid) the push-out is λR_a²/(4‖Ed‖), continuous at the
clamp and growing as the agents get closer (the velocity limits cap it), and nothing is NaN.
Coincident agents (d = 0) are separated along ±x by the order of their keys.

The seed attends to one obstacle at a time, "the nearest". Metric distance and the ellipsoid's
pseudo-distance are not comparable, so obstacles of both kinds are ranked by `margin` = e_o/R
(0 at the security boundary, −1 at contact): the most urgent is "nearest". `key` identifies the
obstacle (fixed obstacle k → k, agent j → n_fixed + j) so the controller can tell when it
changes identity.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from agents.control.obstacles import ObstacleSet

FloatArray = NDArray[np.float64]
_X_AXIS = np.array([1.0, 0.0, 0.0])
_X_AXIS.setflags(write=False)


@dataclass(frozen=True)
class Chosen:
    """The one obstacle each agent attends to."""

    key: NDArray[np.int64]  # (N,) −1 when nothing is sensed
    e_o: FloatArray  # (N,) task error (inf when nothing is sensed)
    jac: FloatArray  # (N,3) Jacobian row
    margin: FloatArray  # (N,) e_o / R for ranking, inf when nothing is sensed

    @staticmethod
    def none(n: int) -> Chosen:
        return Chosen(np.full(n, -1, np.int64), np.full(n, np.inf),
                      np.tile([1.0, 0.0, 0.0], (n, 1)), np.full(n, np.inf))


def nearest_fixed(
    pos_enu_m: FloatArray, obstacles: ObstacleSet | Sequence, security_m: float,
    sensing_range_m: float,
) -> Chosen:
    """The nearest fixed obstacle within sensing range (13)–(15). pos (N,3)."""
    n = pos_enu_m.shape[0]
    if not isinstance(obstacles, ObstacleSet):
        obstacles = ObstacleSet(list(obstacles))
    if obstacles.k == 0:
        return Chosen.none(n)
    k, signed, normal = obstacles.nearest_each(pos_enu_m)
    e_o = signed - security_m
    if signed.max() <= sensing_range_m:  # every one sensed (False with a NaN)
        return Chosen(key=k, e_o=e_o, jac=normal, margin=e_o / security_m)
    sensed = signed <= sensing_range_m
    return Chosen(
        key=np.where(sensed, k, -1),
        e_o=np.where(sensed, e_o, np.inf),
        jac=normal,
        margin=np.where(sensed, e_o / security_m, np.inf),
    )


def nearest_agent(
    pos_enu_m: FloatArray,
    other_pos_enu_m: FloatArray,
    other_valid: NDArray[np.bool_],
    other_key: NDArray[np.int64],
    self_key: NDArray[np.int64],
    semi_axes_m: tuple[float, float, float],
    security: float,
    sensing_range_m: float,
) -> Chosen:
    """The most urgent other agent through the safety ellipsoid (16)–(17).

    pos_enu_m (N,3); other_pos_enu_m (N,M,3) with other_valid (N,M) marking real slots (a live
    agent's fresh beacons, or the simulator's nearby agents; (1,M,3) when every agent sees the
    same set); other_key (N,M) and self_key (N,) the agents' keys.
    """
    n, m = pos_enu_m.shape[0], other_pos_enu_m.shape[1]
    if m == 0:
        return Chosen.none(n)
    metric = _metric(semi_axes_m)
    d = pos_enu_m[:, None, :] - other_pos_enu_m  # (N,M,3); other may be (1,M,3), shared
    both = (d * d) @ metric  # (N,M,2): dᵀEd and ‖d‖²
    sensed = other_valid & (both[..., 1] <= sensing_range_m**2)
    s = np.where(sensed, both[..., 0] - 1.0, np.inf)  # inf: not sensed (never NaN)
    j = s.argmin(axis=1)
    rows = _rows(n)
    s_j = s[rows, j]
    d_j = d[rows, j]
    key = other_key[rows, j]
    if s_j.min() <= 1e-12 - 1.0:  # coincident agents: s = −1 at d = 0
        coincident = (d_j * d_j).sum(axis=1) < 1e-18
        sign = np.where(self_key > key, 1.0, -1.0)
        d_j = np.where(coincident[:, None], np.stack(
            [sign * 1e-9, np.zeros(n), np.zeros(n)], axis=1), d_j)
    rho_raw = np.copysign(np.sqrt(np.abs(s_j)), s_j)  # inf where nothing is sensed
    rho = np.maximum(rho_raw, 0.5 * security)
    jac = d_j * metric[:, 0] / rho[:, None]
    e_o, margin = rho - security, (rho_raw - security) / security  # inf where none sensed
    if s_j.max() < np.inf:
        return Chosen(key=key, e_o=e_o, jac=jac, margin=margin)
    sensed_j = s_j < np.inf
    return Chosen(key=np.where(sensed_j, key, -1), e_o=e_o,
                  jac=np.where(sensed_j[:, None], jac, _X_AXIS), margin=margin)


@lru_cache(maxsize=16)
def _rows(n: int) -> NDArray[np.int64]:
    r = np.arange(n)
    r.setflags(write=False)
    return r


@lru_cache(maxsize=64)
def _metric(semi_axes_m: tuple[float, float, float]) -> FloatArray:
    """(3,2): d² @ it gives dᵀEd (16) and ‖d‖² in one product."""
    a, b, c = semi_axes_m
    e = np.array([[1.0 / a**2, 1.0], [1.0 / b**2, 1.0], [1.0 / c**2, 1.0]])
    e.setflags(write=False)
    return e


def choose(*options: Chosen) -> Chosen:
    """Per agent, the most urgent of several (fixed obstacles, agents)."""
    best = options[0]
    for other in options[1:]:
        take = other.margin < best.margin
        if not np.count_nonzero(take):
            continue
        best = Chosen(
            key=np.where(take, other.key, best.key),
            e_o=np.where(take, other.e_o, best.e_o),
            jac=np.where(take[:, None], other.jac, best.jac),
            margin=np.where(take, other.margin, best.margin),
        )
    return best
