"""Velocity-response models of simulated multicopters, vectorised over N vehicles.

Data in, data out: ``state = model.step(state, vel_cmd_enu_m_s, dt_s)``. Pure numpy, no I/O.

Frames and units: every vector is in the fleet frame, ENU (x east, y north, z up), metres and
m/s; arrays are ``(N, 3)`` for N vehicles. The command is held constant (zero-order hold) over
``dt_s``; models with dynamics sub-step internally at <= ``MAX_SUBSTEP_S`` and split sub-steps
where a delayed command changes, so a dead time is exact for any ``dt_s`` (not only multiples).

Non-finite commands: a NaN or +-inf component of a vehicle's command is treated as 0 m/s for that
component (that vehicle, that step), so the state always stays finite. A non-finite or
non-positive ``dt_s`` raises ``ValueError``.

Initial state: ``init(pos, vel)`` puts each vehicle in the steady state of tracking a command
equal to ``vel`` for ever (command history = ``vel`` after the model's own limits; for ``px4`` the
acceleration and integrator that hold ``vel`` against drag).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from sitl_mock.motion import (
    MAX_SUBSTEP_S,
    DynamicsModel,
    VehicleState,
    _check_init,
    _check_step,
    _delayed,
    _first_order,
    _frozen,
    _grid,
    _new_delay_line,
    _norm_scale,
    _push,
    _ro,
)
from sitl_mock.px4model import Px4VelocityModel

__all__ = ["MAX_SUBSTEP_S", "MODELS", "DynamicsModel", "FirstOrderVelocity", "IdealIntegrator",
           "Px4VelocityModel", "VehicleState", "make_dynamics", "simulate"]


@dataclass(frozen=True)
class IdealIntegrator:
    """The seed paper's single integrator: pos += cmd*dt, vel = cmd. No limits, no lag."""

    name: str = field(default="ideal", init=False)

    def init(self, pos_enu_m: NDArray, vel_enu_m_s: NDArray | None = None) -> VehicleState:
        """State of N vehicles at pos (N, 3) m and vel (N, 3) m/s, fleet ENU."""
        pos, vel = _check_init(pos_enu_m, vel_enu_m_s)
        return VehicleState(_ro(pos), _ro(vel), {})

    def step(self, state: VehicleState, vel_cmd_enu_m_s: NDArray, dt_s: float) -> VehicleState:
        """Advance dt_s (s) with the commanded velocity (N, 3) m/s ENU held."""
        cmd = _check_step(state, vel_cmd_enu_m_s, dt_s)  # a fresh array
        return VehicleState(_frozen(state.pos_enu_m + cmd * dt_s), _frozen(cmd), {})


@dataclass(frozen=True)
class FirstOrderVelocity:
    """Per axis v' = (cmd(t - dead_time_s) - v)/tau_s, acceleration limited.

    max_accel_m_s2 bounds the horizontal acceleration norm and, separately, |vertical accel|
    (None: unlimited). max_speed_m_s bounds the 3D norm of the command (None: unlimited).
    internal: "cmd_hist" (N, K, 3) m/s ENU and "cmd_age_s" (N, K), the delay line.
    """

    tau_s: float = 0.3
    dead_time_s: float = 0.05
    max_accel_m_s2: float | None = 5.0
    max_speed_m_s: float | None = None
    name: str = field(default="first-order", init=False)

    def __post_init__(self) -> None:
        if not self.tau_s > 0 or not self.dead_time_s >= 0:
            raise ValueError("tau_s must be > 0 and dead_time_s >= 0")
        for lim in (self.max_accel_m_s2, self.max_speed_m_s):
            if lim is not None and not lim > 0:
                raise ValueError("max_accel_m_s2 and max_speed_m_s must be > 0 or None")

    def _limit_cmd(self, cmd: NDArray) -> NDArray:
        if self.max_speed_m_s is None:
            return cmd
        n = np.sqrt(cmd[:, 0] ** 2 + cmd[:, 1] ** 2 + cmd[:, 2] ** 2)
        return cmd * np.where(n > self.max_speed_m_s, self.max_speed_m_s / np.maximum(n, 1e-300),
                              1.0)[:, None]

    def init(self, pos_enu_m: NDArray, vel_enu_m_s: NDArray | None = None) -> VehicleState:
        """State of N vehicles at pos (N, 3) m, vel (N, 3) m/s ENU, in steady state."""
        pos, vel = _check_init(pos_enu_m, vel_enu_m_s)
        hist, age = _new_delay_line(self._limit_cmd(vel), self.dead_time_s)
        return VehicleState(_ro(pos), _ro(vel), {"cmd_hist": _ro(hist), "cmd_age_s": _ro(age)})

    def step(self, state: VehicleState, vel_cmd_enu_m_s: NDArray, dt_s: float) -> VehicleState:
        """Advance dt_s (s) with the commanded velocity (N, 3) m/s ENU held."""
        cmd = self._limit_cmd(_check_step(state, vel_cmd_enu_m_s, dt_s))
        hist, age = state.internal["cmd_hist"], state.internal["cmd_age_s"]
        pos, vel = state.pos_enu_m.copy(), state.vel_enu_m_s.copy()
        amax = self.max_accel_m_s2  # without it the update is exact: no sub-steps needed
        grid = _grid(age, self.dead_time_s, dt_s, None if amax is None else MAX_SUBSTEP_S)
        for s0, s1 in itertools.pairwise(grid):
            h = s1 - s0
            u = _delayed(hist, age, cmd, self.dead_time_s, 0.5 * (s0 + s1))
            dv, dp = _first_order(vel, u, self.tau_s, h)
            if amax is not None:
                # Saturated where the initial accel exceeds the limit: constant limited accel.
                a = (u - vel) / self.tau_s
                k_xy = _norm_scale(a[:, 0], a[:, 1], amax)
                a_lim = np.column_stack([a[:, 0] * k_xy, a[:, 1] * k_xy,
                                         np.clip(a[:, 2], -amax, amax)])
                sat = np.column_stack([k_xy < 1.0, k_xy < 1.0, np.abs(a[:, 2]) > amax])
                dv = np.where(sat, a_lim * h, dv)
                dp = np.where(sat, (vel + 0.5 * a_lim * h) * h, dp)
            pos, vel = pos + dp, vel + dv
        hist, age = _push(hist, age, cmd, self.dead_time_s, dt_s)
        return VehicleState(_ro(pos), _ro(vel), {"cmd_hist": _ro(hist), "cmd_age_s": _ro(age)})


MODELS: dict[str, type] = {
    "ideal": IdealIntegrator,
    "first-order": FirstOrderVelocity,
    "px4": Px4VelocityModel,
}


def simulate(model: DynamicsModel, state: VehicleState, vel_cmd_enu_m_s: NDArray,
             dt_s: NDArray) -> tuple[NDArray, NDArray]:
    """Step through a command sequence: vel_cmd (T, N, 3) m/s ENU, each held for dt_s[k] (T,) s.

    Returns positions (T+1, N, 3) m and velocities (T+1, N, 3) m/s, ENU, starting with state's.
    """
    pos, vel = [state.pos_enu_m], [state.vel_enu_m_s]
    for cmd, dt in zip(vel_cmd_enu_m_s, dt_s, strict=True):
        state = model.step(state, cmd, float(dt))
        pos.append(state.pos_enu_m)
        vel.append(state.vel_enu_m_s)
    return np.stack(pos), np.stack(vel)


def make_dynamics(name: str, **params: float | str | None) -> DynamicsModel:
    """The model registered as name, built with params (its constructor's keyword arguments)."""
    try:
        cls = MODELS[name]
    except KeyError:
        raise ValueError(f"unknown dynamics model {name!r}; valid choices: "
                         f"{', '.join(sorted(MODELS))}") from None
    return cls(**params)
