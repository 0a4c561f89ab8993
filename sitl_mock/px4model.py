"""PX4's offboard velocity response (multicopter, default gains), fitted to PX4 SIH: the
`px4` model of `sitl_mock.dynamics`, the one the mock flies and the simulator's reference.

The facts it rests on (docs/px4-response.md): the horizontal velocity PID with the attitude
loop's lag, the tilt limit and linear drag; a first-order vertical response with a dead time;
PX4's offboard speed limits. Stepped by RK4 sub-steps (the simulator's reference) or by the
exact zero-order-hold solution of its linear loop (the mock's 100 Hz tick).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from sitl_mock.motion import (
    _EPS_S,
    G_M_S2,
    MAX_SUBSTEP_S,
    VehicleState,
    _check_init,
    _check_step,
    _delayed,
    _expm,
    _first_order,
    _frozen,
    _grid,
    _new_delay_line,
    _norm_scale,
    _push,
    _ro,
)


@dataclass(frozen=True)
class Px4VelocityModel:
    """PX4's offboard velocity response (multicopter, default gains), fitted to PX4 SIH.

    The command is first limited as PX4 does: horizontal norm <= xy_vel_max_m_s, climb (+z)
    <= z_vel_max_up_m_s, descent (-z) <= z_vel_max_dn_m_s.
    Horizontal, per axis: e = v_cmd - v; a_sp = kp e + ki int(e) - kd v', limited in horizontal
    norm to g tan(tilt_max_deg) (integration stops while saturated); a' = (a_sp - a)/tau_accel_s;
    v' = a - drag_1_s v. Vertical: first order, tau_z_s, dead time dead_time_z_s.
    The D term acts on the velocity derivative v' (``kd_acts_on="vel_dot"``), as PX4's velocity
    loop does (``- vel_dot * MPC_XY_VEL_D_ACC``); with it a least-squares refit of tau_accel_s
    and drag_1_s to the reference data lands within 4 % of these defaults (bench/fit_px4_model.py).
    ``"accel"`` puts it on the thrust-side a instead (- kd a): north RMS 0.090 / 0.072 m/s on the
    two recordings instead of 0.060 / 0.058.
    internal: "accel_xy_m_s2" (N, 2), "vel_err_int_xy_m" (N, 2), and the vertical command delay
    line "cmd_z_hist" (N, K, 1) m/s, "cmd_z_age_s" (N, K). xy = (east, north).
    """

    kp_xy_1_s: float = 1.8
    ki_xy_1_s2: float = 0.4
    kd_xy: float = 0.2
    tau_accel_s: float = 0.246
    drag_1_s: float = 1.054
    tilt_max_deg: float = 45.0
    tau_z_s: float = 0.20
    dead_time_z_s: float = 0.055
    xy_vel_max_m_s: float = 12.0
    z_vel_max_up_m_s: float = 3.0
    z_vel_max_dn_m_s: float = 1.5
    kd_acts_on: str = "vel_dot"
    # the horizontal RK4 sub-step: 2 ms by default (the simulator's reference accuracy); the
    # mock's 100 Hz physics tick takes one 10 ms step (error ~1e-7 of the fitted lags' scale)
    max_substep_s: float = MAX_SUBSTEP_S
    # "rk4": the horizontal loop by RK4 sub-steps (the simulator's reference). "exact": the
    # exact zero-order-hold solution of the loop, linear while the tilt limit is not reached
    # (one 4x4 matrix product per step, what the mock's 100 Hz tick takes), RK4 for a step
    # in which any vehicle's acceleration setpoint comes within 2 % of the limit.
    horizontal: str = "rk4"
    name: str = field(default="px4", init=False)

    def __post_init__(self) -> None:
        if not (self.tau_accel_s > 0 and self.tau_z_s > 0 and self.dead_time_z_s >= 0
                and self.ki_xy_1_s2 > 0 and 0 < self.tilt_max_deg < 90):
            raise ValueError("Px4VelocityModel: time constants and ki must be > 0, dead time "
                             ">= 0, tilt_max_deg in (0, 90)")
        if min(self.xy_vel_max_m_s, self.z_vel_max_up_m_s, self.z_vel_max_dn_m_s) < 0:
            raise ValueError("Px4VelocityModel: speed limits must be >= 0")
        if self.kd_acts_on not in ("vel_dot", "accel"):
            raise ValueError("Px4VelocityModel: kd_acts_on must be 'vel_dot' or 'accel'")
        if self.horizontal not in ("rk4", "exact"):
            raise ValueError("Px4VelocityModel: horizontal must be 'rk4' or 'exact'")
        object.__setattr__(self, "_zoh", {})  # dt -> (Ad, Bd) of the unsaturated loop

    def _linear(self) -> tuple[NDArray, NDArray, NDArray]:
        """The unsaturated horizontal loop per axis: x' = A x + B u, x = [p, v, a, int(e)];
        and C with a_sp = C @ [x; u] (the acceleration setpoint, to check the tilt limit)."""
        d, kp, ki, kd, tau = (self.drag_1_s, self.kp_xy_1_s, self.ki_xy_1_s2, self.kd_xy,
                              self.tau_accel_s)
        # a_sp = kp (u - v) + ki I - kd (a - d v)  [vel_dot]  or  - kd a  [accel]
        c = np.array([0.0, -kp + (kd * d if self.kd_acts_on == "vel_dot" else 0.0), -kd, ki, kp])
        a = np.array([[0.0, 1.0, 0.0, 0.0],
                      [0.0, -d, 1.0, 0.0],
                      [0.0, c[1] / tau, (c[2] - 1.0) / tau, c[3] / tau],
                      [0.0, -1.0, 0.0, 0.0]])
        b = np.array([0.0, 0.0, kp / tau, 1.0])
        return a, b, c

    def _discrete(self, h: float) -> tuple[NDArray, NDArray, NDArray]:
        got = self._zoh.get(h)
        if got is None:
            a, b, c = self._linear()
            m = np.zeros((5, 5))
            m[:4, :4], m[:4, 4] = a, b
            e = _expm(m * h)
            got = self._zoh[h] = (e[:4, :4], e[:4, 4], c)
        return got

    @property
    def accel_xy_max_m_s2(self) -> float:
        """Horizontal acceleration limit from the tilt limit, m/s^2."""
        return G_M_S2 * math.tan(math.radians(self.tilt_max_deg))

    def limit_command(self, cmd: NDArray) -> NDArray:
        """PX4's offboard velocity limits applied to cmd (N, 3) m/s ENU."""
        k = _norm_scale(cmd[:, 0], cmd[:, 1], self.xy_vel_max_m_s)
        out = cmd * k[:, None]
        out[:, 2] = np.clip(cmd[:, 2], -self.z_vel_max_dn_m_s, self.z_vel_max_up_m_s)
        return out

    def init(self, pos_enu_m: NDArray, vel_enu_m_s: NDArray | None = None) -> VehicleState:
        """State of N vehicles at pos (N, 3) m, vel (N, 3) m/s ENU, in steady state."""
        pos, vel = _check_init(pos_enu_m, vel_enu_m_s)
        v_xy = self.limit_command(vel)[:, :2]
        accel = self.drag_1_s * v_xy  # holds v_xy against drag ...
        kd_a = self.kd_xy if self.kd_acts_on == "accel" else 0.0
        integ = (1.0 + kd_a) * accel / self.ki_xy_1_s2  # ... with zero velocity error
        hist, age = _new_delay_line(self.limit_command(vel)[:, 2:], self.dead_time_z_s)
        return VehicleState(_ro(pos), _ro(vel), self._internal(accel, integ, hist, age))

    @staticmethod
    def _internal(accel: NDArray, integ: NDArray, hist: NDArray, age: NDArray
                  ) -> dict[str, NDArray]:
        return {"accel_xy_m_s2": _ro(accel), "vel_err_int_xy_m": _ro(integ),
                "cmd_z_hist": _ro(hist), "cmd_z_age_s": _ro(age)}

    def _rhs(self, x: NDArray, u: NDArray) -> NDArray:
        """Horizontal derivative of x = [p, v, a, int(e)] (N, 8) with command u (N, 2)."""
        v, a = x[:, 2:4], x[:, 4:6]
        e, v_dot = u - v, a - self.drag_1_s * v
        a_sp = (self.kp_xy_1_s * e + self.ki_xy_1_s2 * x[:, 6:8]
                - self.kd_xy * (v_dot if self.kd_acts_on == "vel_dot" else a))
        k = _norm_scale(a_sp[:, 0], a_sp[:, 1], self.accel_xy_max_m_s2)[:, None]
        di = np.where(k < 1.0, 0.0, e)
        return np.concatenate([v, v_dot, (a_sp * k - a) / self.tau_accel_s, di], axis=1)

    def _vertical_shared(self, pz: NDArray, vz: NDArray, hist: NDArray, age: NDArray,
                         cmd_z: NDArray, dt_s: float):
        """The vertical step of `_grid`, `_delayed` and `_push` (same breaks, same values) for
        a delay line whose ages all vehicles share, computed on one row of plain floats."""
        dead = self.dead_time_z_s
        ages = age[0].tolist()
        cuts = sorted(c for c in {dead - a for a in ages[1:]} | {dead}
                      if _EPS_S < c < dt_s - _EPS_S)
        knots = [0.0]
        for c in cuts:
            if c - knots[-1] > _EPS_S:
                knots.append(c)
        knots.append(dt_s)
        for s0, s1 in itertools.pairwise(knots):
            alpha = dead - 0.5 * (s0 + s1)
            if alpha <= 0.0:
                u_z = cmd_z
            else:
                u_z = hist[:, max(sum(a >= alpha for a in ages) - 1, 0)]
            dv, dp = _first_order(vz, u_z, self.tau_z_s, s1 - s0)
            pz, vz = pz + dp, vz + dv
        new_ages = [a + dt_s for a in ages] + [dt_s]
        keep = max(sum(a >= dead for a in new_ages) - 1, 0)
        n = age.shape[0]
        hist = np.concatenate([hist[:, keep:], cmd_z[:, None, :]], axis=1)
        age = np.broadcast_to(np.array(new_ages[keep:]), (n, len(new_ages) - keep))
        return pz, vz, hist, age

    def _exact_xy(self, x: NDArray, u_xy: NDArray, h: float) -> NDArray | None:
        """The horizontal state after h by the exact linear solution, or None if the tilt
        limit may act in this step (then RK4 takes it)."""
        k8, b8, c8, c_u = self._discrete8(h)
        lim = 0.98 * self.accel_xy_max_m_s2
        x1 = x @ k8 + u_xy @ b8
        cu = c_u * u_xy
        for xx in (x, x1):  # the acceleration setpoint at both ends, per vehicle
            a_sp = xx @ c8 + cu
            if (a_sp * a_sp).sum(axis=1).max(initial=0.0) > lim * lim:
                return None
        return x1

    def _discrete8(self, h: float) -> tuple[NDArray, NDArray, NDArray, float]:
        """`_discrete` for the interleaved state rows [p_e p_n v_e v_n a_e a_n I_e I_n] (N, 8),
        both axes at once: x' = x k8 + u b8, a_sp = x c8 + c_u u (one product each)."""
        got = self._zoh.get(("8", h))
        if got is None:
            ad, bd, c = self._discrete(h)
            eye = np.eye(2)
            got = self._zoh["8", h] = (np.kron(ad, eye).T, np.kron(bd[:, None], eye).T,
                                       np.kron(c[None, :4], eye).T, float(c[4]))
        return got

    def step(self, state: VehicleState, vel_cmd_enu_m_s: NDArray, dt_s: float) -> VehicleState:
        """Advance dt_s (s) with the commanded velocity (N, 3) m/s ENU held."""
        cmd = self.limit_command(_check_step(state, vel_cmd_enu_m_s, dt_s))
        inn = state.internal
        # Horizontal: classical RK4, n equal sub-steps <= MAX_SUBSTEP_S (no delay, so no breaks),
        # or the exact solution where it applies
        x = np.concatenate([state.pos_enu_m[:, :2], state.vel_enu_m_s[:, :2],
                            inn["accel_xy_m_s2"], inn["vel_err_int_xy_m"]], axis=1)
        u_xy = cmd[:, :2]
        exact = self._exact_xy(x, u_xy, dt_s) if self.horizontal == "exact" else None
        if exact is not None:
            x = exact
        else:
            n = math.ceil(dt_s / self.max_substep_s - 1e-9)
            h = dt_s / n
            for _ in range(n):
                k1 = self._rhs(x, u_xy)
                k2 = self._rhs(x + 0.5 * h * k1, u_xy)
                k3 = self._rhs(x + 0.5 * h * k2, u_xy)
                k4 = self._rhs(x + h * k3, u_xy)
                x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        # Vertical: exact first order, piecewise over the changes of the delayed command.
        hist, age = inn["cmd_z_hist"], inn["cmd_z_age_s"]
        pz, vz = state.pos_enu_m[:, 2:], state.vel_enu_m_s[:, 2:]
        if age.shape[0] and (age == age[0]).all():  # one delay line for all (always so
            # when every vehicle steps together): its breaks in plain floats
            pz, vz, hist, age = self._vertical_shared(pz, vz, hist, age, cmd[:, 2:], dt_s)
        else:
            grid = _grid(age, self.dead_time_z_s, dt_s, None)
            for s0, s1 in itertools.pairwise(grid):
                u_z = _delayed(hist, age, cmd[:, 2:], self.dead_time_z_s, 0.5 * (s0 + s1))
                dv, dp = _first_order(vz, u_z, self.tau_z_s, s1 - s0)
                pz, vz = pz + dp, vz + dv
            hist, age = _push(hist, age, cmd[:, 2:], self.dead_time_z_s, dt_s)
        x = _frozen(x)  # fresh (a product or an RK4 sum) and held by nobody: read-only views
        return VehicleState(_frozen(np.concatenate([x[:, 0:2], pz], axis=1)),
                            _frozen(np.concatenate([x[:, 2:4], vz], axis=1)),
                            {"accel_xy_m_s2": x[:, 4:6], "vel_err_int_xy_m": x[:, 6:8],
                             "cmd_z_hist": _ro(hist), "cmd_z_age_s": _ro(age)})
