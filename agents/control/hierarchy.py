"""The hierarchical combination (40) of avoidance (priority) and formation, in closed form.

For a 1×3 Jacobian J: J⁺ = Jᵀ/(J Jᵀ), N = I − J⁺J, ė_o = −λ e_o,
ė'_o = h ė_o + (1 − h) J u_c, and u = J⁺ ė'_o + N u_c = u_c + h J⁺ (ė_o − J u_c).

(50) claims (J_c N_o)⁺ = I, which is false (N_o is a rank-2 projector, its own pseudo-inverse,
and J_c N_o (J_c N_o)ᵀ is singular); with J_c = I the term (J_c N_o)⁺(u_c − J_o⁺ ė'_o) is
N_o u_c, which is what the form above uses. With h = 0 it returns u_c bit for bit.

`one_sided=True` is an option beyond the seed: the avoidance task only ever *adds* separation
(ė'_radial = max(ė_o, J u_c)), so formation motion that already moves away from the obstacle
is not held back at the security distance.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def hierarchical_velocity(
    u_c: FloatArray,
    jac: FloatArray,
    e_o: FloatArray,
    h: FloatArray,
    lam: float,
    one_sided: bool = False,
) -> FloatArray:
    """u (N,3) from the formation velocity u_c (N,3), J (N,3), e_o (N,), h (N,) in [0, 1]."""
    if not np.count_nonzero(h):
        return u_c  # exactly u_c: the velocity is continuous when avoidance switches
    jj = np.vecdot(jac, jac)
    correction = -lam * e_o - np.vecdot(jac, u_c)  # ė_o − J u_c
    if one_sided:
        correction = np.maximum(correction, 0.0)
    coef = h * correction / np.maximum(jj, 1e-300)  # h (ė_o − J u_c) / (J Jᵀ)
    if not math.isfinite(coef.sum()):  # a row with h = 0 must not take a NaN from its J
        coef = np.where(h > 0.0, coef, 0.0)
    return u_c + coef[:, None] * jac
