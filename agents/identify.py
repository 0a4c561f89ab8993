"""Identify a vehicle's velocity response at take-off (`vehicles.response.identify`).

The tracking law (`agents.control.tracking`) flies the inverse of an assumed velocity response.
By default that is the config's (`vehicles.response`: PX4's fitted numbers). With `identify:
true` each agent measures its own vehicle instead, once, at its start and before it reports
READY:

1. **Excite.** A doublet on the horizontal diagonal, then one on the vertical, on top of the
   position hold at the start (`Excitation`): +A for `half_s`, −A for `half_s`, then a settle.
   The vehicle moves at most about A · half_s from its start and comes back (0.25 m for the
   defaults), and `excursion_allowed` shrinks A where another start or an obstacle is nearer.
2. **Record** every command as sent and every velocity sample as received (`Recorder`),
   on the agent's own clock.
3. **Fit** the model family of the config's response to that record (`fit_response`, on a
   worker thread): for `px4`, PX4's horizontal velocity loop with the config's gains (PX4
   parameters the operator knows) and the plant's attitude lag `tau_accel_s` and drag
   `drag_1_s`; the vertical first order `tau_z_s` with its dead time `dead_time_z_s`; for
   `first-order`, `tau_s`. The commands are held between sends (zero-order hold) and each
   model is stepped exactly on a 2 ms grid from rest; its velocity is compared with the
   measured one at every sample (output error, least squares).
4. **Judge** the fit: too few samples or too little motion, a parameter at its bound, or one
   the data do not pin down (its least-squares standard error, inflated for correlated
   residuals, over `MAX_RELATIVE_SE` of it), and the config's response is kept (saying why).
   Each axis's residual is taken with its mean removed (an estimator's slow velocity error).

The model is the vehicle's own, never the mock's code: the same fit runs on PX4 SITL or real
hardware. Pure numpy and scipy; no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.control.tracking import Response

FloatArray = NDArray[np.float64]

GRID_S = 0.002  # the fit's simulation step
MIN_SAMPLES = 40  # fewer velocity samples than this over the excitation: no fit
# a fitted parameter is believed if its standard error is within this share of it, or within
# its floor (a dead time or a drag near 0)
MAX_RELATIVE_SE = 0.2
SE_FLOOR = {"tau_accel_s": 0.02, "drag_1_s": 0.1, "tau_z_s": 0.02, "dead_time_z_s": 0.02,
            "tau_s": 0.02}
# the vehicle must be this still (speed) for STILL_FOR_S before the manoeuvre starts: the fit
# starts every model from rest
STILL_M_S = 0.05
STILL_FOR_S = 1.0
Z_AMPLITUDE_M_S = 0.5  # the vertical doublet's amplitude at most (PX4 descends at 1.5 m/s)
# bounds of the fitted parameters: a fit that lands on one is not believed
BOUNDS = {"tau_accel_s": (0.02, 2.0), "drag_1_s": (0.0, 5.0), "tau_z_s": (0.02, 2.0),
          "dead_time_z_s": (0.0, 0.3), "tau_s": (0.02, 3.0)}


@dataclass(frozen=True)
class Excitation:
    """The identification manoeuvre: a doublet of `amplitude_m_s` along the horizontal
    diagonal, then one vertically (at most `Z_AMPLITUDE_M_S`), each +A for `half_s`, −A for
    `half_s`, then `settle_s` at 0 (m/s, ENU, on top of the position hold)."""

    # 1 s halves: long enough for the velocity to near the plateau where PX4's proportional
    # term balances the drag (e = d·v/kp), which is what pins the drag down; at 0.25 m/s the
    # vehicle still goes no further than 0.25 m. (0.5 s halves at 0.5 m/s, the same reach:
    # drag 0.93-1.30 for 1.054 over six noisy seeds; these: 0.89-1.16, mean 1.077, over ten)
    amplitude_m_s: float = 0.25
    half_s: float = 1.0
    settle_s: float = 1.2

    @property
    def leg_s(self) -> float:
        return 2.0 * self.half_s + self.settle_s

    @property
    def duration_s(self) -> float:
        return 2.0 * self.leg_s

    @property
    def excursion_m(self) -> float:
        """How far from its start the manoeuvre takes the vehicle, at most (the command's own
        displacement; the vehicle's lag only shortens it)."""
        return self.amplitude_m_s * self.half_s

    def command(self, tau_s: float) -> FloatArray:
        """The excitation command (3,) at tau_s since the manoeuvre began (0 outside it)."""
        leg, k = divmod(max(tau_s, 0.0), self.leg_s)
        sign = 1.0 if k < self.half_s else (-1.0 if k < 2.0 * self.half_s else 0.0)
        u = np.zeros(3)
        if leg == 0.0:
            u[:2] = sign * self.amplitude_m_s / math.sqrt(2.0)
        elif leg == 1.0:
            u[2] = sign * min(self.amplitude_m_s, Z_AMPLITUDE_M_S)
        return u


def excursion_allowed(start: FloatArray, body_radius_m: float, others: FloatArray,
                      other_radii: FloatArray, obstacle_distance_m: float,
                      wanted: Excitation) -> Excitation | None:
    """The excitation scaled down to what the nearest other start and obstacle leave: the
    manoeuvre may take up half the gap to another agent's start (it may be identifying too)
    and half the gap to an obstacle's surface, with 5 cm to spare. None: not even a tenth of
    the wanted amplitude fits (no identification)."""
    room = math.inf
    if len(others):
        gaps = np.linalg.norm(np.asarray(others, float) - start, axis=1) - body_radius_m - \
            np.asarray(other_radii, float)
        room = min(room, float(gaps.min()) / 2.0 - 0.05)
    if math.isfinite(obstacle_distance_m):
        room = min(room, (obstacle_distance_m - body_radius_m) / 2.0 - 0.05)
    if room >= wanted.excursion_m:
        return wanted
    if room < 0.1 * wanted.excursion_m:
        return None
    return replace(wanted, amplitude_m_s=wanted.amplitude_m_s * room / wanted.excursion_m)


@dataclass
class Recorder:
    """What the vehicle was told and did during the manoeuvre, on the agent's clock."""

    t_cmd: list[float] = field(default_factory=list)
    u: list[FloatArray] = field(default_factory=list)
    t_vel: list[float] = field(default_factory=list)
    v: list[FloatArray] = field(default_factory=list)
    boot_ms: list[int] = field(default_factory=list)  # the vehicle's stamps (-1: unknown)

    def command(self, t_s: float, u: FloatArray) -> None:
        self.t_cmd.append(t_s)
        self.u.append(np.array(u, float))

    def velocity(self, t_s: float, v: FloatArray, boot_ms: int = -1) -> None:
        if not self.t_vel or t_s > self.t_vel[-1]:  # each sample once
            self.t_vel.append(t_s)
            self.v.append(np.array(v, float))
            self.boot_ms.append(int(boot_ms))

    def sample_times(self) -> FloatArray:
        """When each velocity was measured, on the agent's clock. A sample is read some time
        after the vehicle measured it (the stream's period, the link, our own period). Where
        the vehicle stamps its samples (time_boot_ms) the stamps are mapped onto our clock by
        the smallest receipt delay seen: the offset of the clocks, give or take that delay's
        floor. Else the receipt times."""
        t = np.asarray(self.t_vel, float)
        boot = np.asarray(self.boot_ms, float) * 1e-3
        # a sample without a stamp, or one whose stamp does not move on (a vehicle that
        # rebooted, a repeated or reordered message), is placed by its receipt time
        good = (boot >= 0.0) & (boot > np.maximum.accumulate(np.r_[-1.0, boot[:-1]]))
        if np.count_nonzero(good) < max(2, t.size // 2):
            return t
        offset = float(np.min(t[good] - boot[good]))
        return np.where(good, boot + offset, t)


@dataclass(frozen=True)
class Identified:
    """A fit's outcome: the response to fly (`response`: the fitted one, or the config's when
    `fitted` is False, with `reason`), and the residual per axis group (m/s)."""

    response: Response
    fitted: bool
    reason: str = ""
    rms_xy_m_s: float = math.nan
    rms_z_m_s: float = math.nan
    samples: int = 0
    std_errors: dict[str, float] = field(default_factory=dict)

    def report(self) -> dict[str, Any]:
        """For the status, the logs and metrics.json."""
        keys = {"px4": ("tau_accel_s", "drag_1_s", "tau_z_s", "dead_time_z_s"),
                "first-order": ("tau_s",)}.get(self.response.model, ())
        return {"source": "identified" if self.fitted else "config",
                "model": self.response.model, "reason": self.reason,
                **{k: round(float(getattr(self.response, k)), 4) for k in keys},
                "rms_xy_m_s": _round(self.rms_xy_m_s), "rms_z_m_s": _round(self.rms_z_m_s),
                "samples": self.samples,
                "std_errors": {k: _round(x) for k, x in self.std_errors.items()}}


def _rms(x: FloatArray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if np.size(x) else math.nan


def _round(x: float) -> float | None:
    return round(x, 4) if math.isfinite(x) else None


# ---- the models, stepped exactly on the grid ----------------------------------------------
def _px4_xy(resp: Response, tau_accel_s: float, drag_1_s: float, u: FloatArray) -> FloatArray:
    """PX4's horizontal loop (the `px4` model of agents.control.tracking, linear: no tilt
    limit) from rest, driven by u (K,) on the grid: the velocity (K,) at each grid point. (A
    vehicle still for a second under a settled position hold is at rest to a few mm/s.)"""
    from scipy.linalg import expm
    from scipy.signal import lfilter, ss2tf

    kp, ki, kd, d, tau = resp.kp_xy_1_s, resp.ki_xy_1_s2, resp.kd_xy, drag_1_s, tau_accel_s
    # x = (v, a, I): v' = a − d v; a' = (kp (u − v) + ki I − kd v' − a)/τ; I' = u − v
    a_mat = np.array([[-d, 1.0, 0.0],
                      [(-kp + kd * d) / tau, (-kd - 1.0) / tau, ki / tau],
                      [-1.0, 0.0, 0.0]])
    b_vec = np.array([[0.0], [kp / tau], [1.0]])
    m = np.zeros((4, 4))
    m[:3, :3], m[:3, 3:] = a_mat, b_vec
    e = expm(m * GRID_S)
    num, den = ss2tf(e[:3, :3], e[:3, 3:], np.array([[1.0, 0.0, 0.0]]), np.zeros((1, 1)))
    # v[k] is the state at grid point k, before u[k] acts: with D = 0 the transfer function's
    # leading coefficient is 0, so the one-step delay is in it already
    return lfilter(num[0], den, u)


def _first_order(tau_s: float, u: FloatArray) -> FloatArray:
    """v' = (u − v)/τ from rest, exactly under a zero-order hold on the grid."""
    from scipy.signal import lfilter

    a = math.exp(-GRID_S / tau_s)
    return np.concatenate([[0.0], lfilter([1.0 - a], [1.0, -a], u)[:-1]])


def _delayed(u: FloatArray, delay_s: float) -> FloatArray:
    """u (K,) on the grid, delay_s later (linear between grid points; 0 before the start)."""
    k = np.arange(u.size) - delay_s / GRID_S
    return np.interp(k, np.arange(u.size), u, left=0.0)


# ---- the fit ----------------------------------------------------------------------------
def fit_response(rec: Recorder, base: Response) -> Identified:
    """Fit `base`'s model family to a manoeuvre's record (see the module's text); the config's
    response (`base`) is kept, saying why, where the data or the fit do not hold up."""
    if base.model == "ideal":
        return Identified(base, False, "model ideal: nothing to identify")
    n = len(rec.t_vel)
    if n < MIN_SAMPLES or not rec.t_cmd:
        return Identified(base, False, f"{n} velocity samples (< {MIN_SAMPLES})", samples=n)
    t_cmd, u = np.asarray(rec.t_cmd), np.stack(rec.u)
    t_vel, v = rec.sample_times(), np.stack(rec.v)
    if not (np.isfinite(u).all() and np.isfinite(v).all()):
        return Identified(base, False, "non-finite data in the record", samples=n)
    t0 = t_cmd[0]
    keep = t_vel >= t0
    t_vel, v = t_vel[keep] - t0, v[keep]
    grid = np.arange(0.0, float(t_vel[-1]) + GRID_S, GRID_S)
    held = np.clip(np.searchsorted(t_cmd - t0, grid, side="right") - 1, 0, None)
    ug = u[held]  # (K, 3): the command in force at each grid point
    at = np.clip(np.rint(t_vel / GRID_S).astype(np.int64), 0, grid.size - 1)

    from scipy.optimize import least_squares, minimize_scalar

    # an offset of the readings (an estimator's velocity error, wandering over seconds: the
    # vehicle tracks its command in its estimate) is no part of the response: each axis's
    # residual is taken with its mean removed. (A trend as well would take up part of the
    # drag's slow effect: 5 % off it without noise.)
    q_drift = np.linalg.qr(np.ones_like(t_vel)[:, None])[0]

    def drift_free(r):
        return r - q_drift @ (q_drift.T @ r)

    def resid_xy(p):
        return np.concatenate([drift_free(_px4_xy(base, p[0], p[1], ug[:, k])[at] - v[:, k])
                               for k in (0, 1)])

    def resid_z(tau, delay):
        return drift_free(_first_order(tau, _delayed(ug[:, 2], delay))[at] - v[:, 2])

    # the motion each leg of the manoeuvre gives its axes (the residual is judged against it)
    leg_xy = t_vel < float(t_cmd[-1] - t0) / 2.0
    motion_xy = float(np.sqrt(np.mean(v[leg_xy, :2] ** 2))) if leg_xy.any() else 0.0
    motion_z = float(np.sqrt(np.mean(v[~leg_xy, 2] ** 2))) if (~leg_xy).any() else 0.0
    if min(motion_xy, motion_z) < 0.02:
        return Identified(base, False, f"too little motion to fit (RMS {motion_xy:.3f} m/s "
                          f"horizontal, {motion_z:.3f} vertical)", samples=n)
    if base.model == "first-order":
        def resid_fo(tau):
            return np.concatenate([drift_free(_first_order(tau, ug[:, k])[at] - v[:, k])
                                   for k in range(3)])

        res = minimize_scalar(lambda tau: float(np.sum(resid_fo(tau) ** 2)),
                              bounds=BOUNDS["tau_s"], method="bounded")
        tau = float(res.x)
        r = resid_fo(tau).reshape(3, -1)
        jac = ((resid_fo(tau + 1e-3) - resid_fo(tau - 1e-3)) / 2e-3)[:, None]
        return _judge(base, replace(base, tau_s=tau), {"tau_s": tau},
                      {"tau_s": _std_errors(jac, r.ravel(), 3)[0]}, _rms(r[:2, leg_xy]),
                      _rms(r[2, ~leg_xy]), len(at))
    lo, hi = zip(BOUNDS["tau_accel_s"], BOUNDS["drag_1_s"], strict=True)
    x0 = np.clip([base.tau_accel_s, base.drag_1_s], np.array(lo) + 1e-3, np.array(hi) - 1e-3)
    xy = least_squares(resid_xy, x0, bounds=(lo, hi), x_scale=[0.1, 0.5])
    rms_xy = _rms(xy.fun.reshape(2, -1)[:, leg_xy])
    # vertical: the dead time on a 5 ms scan, the lag fitted at each
    best = (math.inf, base.tau_z_s, base.dead_time_z_s)
    for delay in np.arange(0.0, BOUNDS["dead_time_z_s"][1] + 1e-9, 0.005):
        r = minimize_scalar(lambda tau, dl=delay: float(np.sum(resid_z(tau, dl) ** 2)),
                            bounds=BOUNDS["tau_z_s"], method="bounded",
                            options={"xatol": 1e-4})
        if r.fun < best[0]:
            best = (float(r.fun), float(r.x), float(delay))
    rms_z = _rms(resid_z(best[1], best[2])[~leg_xy])
    params = {"tau_accel_s": float(xy.x[0]), "drag_1_s": float(xy.x[1]),
              "tau_z_s": best[1], "dead_time_z_s": best[2]}
    # the parameters' standard errors, from the residuals' Jacobian (numerical for vertical)
    dz = [(resid_z(best[1] + 1e-3, best[2]) - resid_z(best[1] - 1e-3, best[2])) / 2e-3,
          (resid_z(best[1], best[2] + 2e-3) - resid_z(best[1], max(best[2] - 2e-3, 0.0))) /
          (best[2] + 2e-3 - max(best[2] - 2e-3, 0.0))]
    se = [*_std_errors(xy.jac, xy.fun, 2), *_std_errors(np.stack(dz, axis=1),
                                                        resid_z(best[1], best[2]), 1)]
    return _judge(base, replace(base, **params), params, dict(zip(params, se, strict=True)),
                  rms_xy, rms_z, len(at))


def _std_errors(jac: FloatArray, resid: FloatArray, axes: int) -> list[float]:
    """The least-squares standard error of each parameter, sqrt(diag(s² (JᵀJ)⁻¹)), for
    residuals that are not white: s² is inflated by (1 + ρ)/(1 − ρ), ρ the residuals' lag-one
    autocorrelation within each of the `axes` series (an AR(1) noise's effective sample size).
    Slow, correlated errors thus do not pass for many independent ones."""
    n, p = jac.shape
    r = resid.reshape(axes, -1)
    den = float(np.sum(r * r))
    rho = float(np.sum(r[:, 1:] * r[:, :-1]) / den) if den > 0.0 else 0.0
    rho = min(max(rho, 0.0), 0.95)
    s2 = float(resid @ resid) / max(n - p - axes, 1) * (1.0 + rho) / (1.0 - rho)
    try:
        cov = np.linalg.inv(jac.T @ jac) * s2
    except np.linalg.LinAlgError:
        return [math.inf] * p
    return [math.sqrt(x) if x >= 0 else math.inf for x in np.diag(cov)]


def _judge(base: Response, fitted: Response, params: dict[str, float], se: dict[str, float],
           rms_xy: float, rms_z: float, samples: int) -> Identified:
    """The fitted response, unless a parameter is at its bound or not pinned down by the data
    (a standard error over `MAX_RELATIVE_SE` of it, and over its floor `SE_FLOOR`)."""
    kw = {"rms_xy_m_s": rms_xy, "rms_z_m_s": rms_z, "samples": samples,
          "std_errors": dict(se)}
    for name, x in params.items():
        lo, hi = BOUNDS[name]
        if (x <= lo + 1e-3 * (hi - lo) and lo > 0.0) or x >= hi - 1e-3 * (hi - lo):
            return Identified(base, False, f"{name} = {x:.3g} at its bound [{lo:g}, {hi:g}]: "
                              "keeping the config's response", **kw)
        if not se[name] <= max(MAX_RELATIVE_SE * abs(x), SE_FLOOR[name]):
            return Identified(base, False, f"{name} = {x:.3g} ± {se[name]:.2g}: the data do "
                              "not pin it down; keeping the config's response", **kw)
    return Identified(fitted, True, "", **kw)
