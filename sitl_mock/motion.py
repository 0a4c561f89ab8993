"""What every vehicle model of `sitl_mock.dynamics` shares: the state, the model protocol,
the checks of inputs, and the pieces the models are made of (delay lines, the exact first-order
step, limits, the matrix exponential).

The contract these enforce is `sitl_mock.dynamics`'s (frames, units, non-finite commands, the
initial steady state).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

G_M_S2 = 9.80665
MAX_SUBSTEP_S = 0.002
_EPS_S = 1e-9  # breakpoints closer than this to each other or to a step boundary are merged


def _ro(a: ArrayLike) -> NDArray[np.float64]:
    """A read-only float64 copy, so states cannot be changed behind ``step``'s back."""
    out = np.array(a, dtype=np.float64)
    out.flags.writeable = False
    return out


@dataclass(frozen=True)
class VehicleState:
    """Immutable state of N vehicles; ``step`` returns a new one.

    pos_enu_m: (N, 3) position, m, fleet ENU. vel_enu_m_s: (N, 3) velocity, m/s, fleet ENU.
    internal: model-specific arrays (integrators, delay lines, acceleration), leading dim N.
    """

    pos_enu_m: NDArray[np.float64]
    vel_enu_m_s: NDArray[np.float64]
    internal: dict[str, NDArray[np.float64]] = field(default_factory=dict)


class DynamicsModel(Protocol):
    """The seam between the mock's autopilot and its physics."""

    name: str

    def init(self, pos_enu_m: NDArray, vel_enu_m_s: NDArray | None = None) -> VehicleState: ...

    def step(self, state: VehicleState, vel_cmd_enu_m_s: NDArray, dt_s: float) -> VehicleState: ...


def _check_init(pos: ArrayLike, vel: ArrayLike | None) -> tuple[NDArray, NDArray]:
    pos_a = np.array(pos, dtype=np.float64)
    if pos_a.ndim != 2 or pos_a.shape[1] != 3:
        raise ValueError(f"pos_enu_m must have shape (N, 3), got {pos_a.shape}")
    vel_a = np.zeros_like(pos_a) if vel is None else np.array(vel, dtype=np.float64)
    if vel_a.shape != pos_a.shape:
        raise ValueError(f"vel_enu_m_s must have shape {pos_a.shape}, got {vel_a.shape}")
    if not (np.isfinite(pos_a).all() and np.isfinite(vel_a).all()):
        raise ValueError("initial position and velocity must be finite")
    return pos_a, vel_a


def _check_step(state: VehicleState, cmd: ArrayLike, dt_s: float) -> NDArray:
    """The command as (N, 3) float64 with non-finite components replaced by 0."""
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise ValueError(f"dt_s must be finite and > 0, got {dt_s!r}")
    cmd_a = np.array(cmd, dtype=np.float64)
    if cmd_a.shape != state.pos_enu_m.shape:
        raise ValueError(f"vel_cmd_enu_m_s must have shape {state.pos_enu_m.shape}, "
                         f"got {cmd_a.shape}")
    if math.isfinite(cmd_a.sum()):  # the common case; a NaN or ±inf makes the sum non-finite
        return cmd_a
    return np.where(np.isfinite(cmd_a), cmd_a, 0.0)


def _frozen(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """`_ro` for an array this module has just made and nobody else holds: no copy."""
    a.flags.writeable = False
    return a


def _norm_scale(x: NDArray, y: NDArray, limit: float | None) -> NDArray:
    """Factor (N,) that scales the 2D vectors (x, y) to norm <= limit (1 where within)."""
    n = np.hypot(x, y)
    if limit is None:
        return np.ones_like(n)
    return np.where(n > limit, limit / np.maximum(n, 1e-300), 1.0)


def _expm(m: NDArray) -> NDArray:
    """exp(m) of a small matrix by scaling and squaring of its Taylor series (to double
    precision: the scaled norm is at most 1/2 and 20 terms leave < 1e-25). The mock needs one
    per physics step length, and scipy.linalg would cost its every start 0.3 s of CPU."""
    norm = float(np.abs(m).sum(axis=1).max(initial=0.0))
    k = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0.5 else 0
    x = m / 2.0**k
    out = term = np.eye(m.shape[0])
    for i in range(1, 21):
        term = term @ x / i
        out = out + term
    for _ in range(k):
        out = out @ out
    return out


# --- delay line ----------------------------------------------------------------------------
# A piecewise-constant record of past commands: hist (N, K, M) values, oldest first, and
# age (N, K) how long ago (s, before the current step) each value started. The oldest value
# is taken to have held for ever before its start.

def _grid(age: NDArray, dead_s: float, dt_s: float, max_h_s: float | None) -> NDArray:
    """Sub-step boundaries (S+1,) from 0 to dt_s (s): at every change of the delayed command and,
    if max_h_s is given, at most max_h_s apart."""
    s = np.concatenate([dead_s - age[:, 1:].ravel(), [dead_s]])  # where a delayed value starts
    s = np.unique(s[(s > _EPS_S) & (s < dt_s - _EPS_S)])
    if s.size:
        s = s[np.concatenate(([True], np.diff(s) > _EPS_S))]
    knots = np.concatenate(([0.0], s, [dt_s]))
    if max_h_s is None:
        return knots
    pieces = [np.linspace(a, b, math.ceil((b - a) / max_h_s - 1e-9) + 1)[:-1]
              for a, b in itertools.pairwise(knots)]
    return np.concatenate([*pieces, [dt_s]])


def _delayed(hist: NDArray, age: NDArray, cmd: NDArray, dead_s: float, s: float) -> NDArray:
    """(N, M) command acting at time s into the step: the one issued dead_s earlier."""
    alpha = dead_s - s  # how long before the step start it was issued
    if alpha <= 0.0:
        return cmd
    idx = np.maximum((age >= alpha).sum(axis=1) - 1, 0)
    return hist[np.arange(hist.shape[0]), idx]


def _push(hist: NDArray, age: NDArray, cmd: NDArray, dead_s: float, dt_s: float
          ) -> tuple[NDArray, NDArray]:
    """The delay line after a step of dt_s with cmd (N, M), trimmed to what dead_s needs."""
    hist = np.concatenate([hist, cmd[:, None, :]], axis=1)
    age = np.concatenate([age + dt_s, np.full((age.shape[0], 1), dt_s)], axis=1)
    keep = int(np.min(np.maximum((age >= dead_s).sum(axis=1) - 1, 0))) if age.shape[0] else 0
    return hist[:, keep:], age[:, keep:]


def _new_delay_line(value: NDArray, dead_s: float) -> tuple[NDArray, NDArray]:
    """A delay line (hist, age) in which value (N, M) has always been commanded."""
    return value[:, None, :].copy(), np.full((value.shape[0], 1), dead_s)


def _first_order(v: NDArray, u: NDArray, tau_s: float, h: float) -> tuple[NDArray, NDArray]:
    """Exact (dv, dp) of v' = (u - v)/tau over h with u held constant."""
    decay = math.exp(-h / tau_s)
    return (u - v) * (1.0 - decay), u * h + (v - u) * tau_s * (1.0 - decay)


# --- models --------------------------------------------------------------------------------
