"""Whether the predefined-time law (32) brings the formation in by t_f: mode by mode.

With the formation command alone (no obstacle near, no limit reached) (32) is linear in the
virtual agents' disagreement d = q_v − mean(q_v), and the graph Laplacian L decouples it: along
the eigenvector of eigenvalue λ, e = −λ d and

    u = λ ḣ_p(t) d(0) − k_f λ (d − h_p(t) d(0)).

(32)'s feedforward cancels the error dynamics only for λ = 1; every other mode is left a
residual at t_f of order (k_f λ)⁻² (docs/controller.md), and a graph with a small λ₂ (a long
ring) is left far from its shape at t_f. Here each mode is flown on its own through a vehicle
response — the ideal integrator, or a linear model of the vehicle's velocity loop (PX4's, below
its tilt limit) — at the control rate, with each command held over its period as the live loop
holds it, from a small amplitude (the loop is linear: the ratio d(t)/d(0) holds for any). The
formation error at time t is then d(t) = V diag(r(t)) Vᵀ d(0), from the config's starts; the
horizontal axes take the horizontal response, the vertical the vertical one.

What this leaves out: obstacles and the avoidance, the velocity limits (`tf_feasibility` checks
those), telemetry latency and the estimate noise. It is a lower bound on what the live fleet
needs; `gcs sim --dynamics px4` is the whole picture.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agents.config import FleetConfig
from agents.control import graph as g
from agents.control.consensus import tbg_scalar, virtual_positions
from gcs.metrics import convergence_time
from sitl_mock.dynamics import make_dynamics
from sitl_mock.motion import _first_order

FloatArray = NDArray[np.float64]
MAX_AGENTS = 500  # beyond this, the check is skipped (a dense eigendecomposition per call)
AMPLITUDE_M = 1e-3  # each mode's start: small, so that no vehicle limit is ever reached
SETTLE_HORIZON = 3.0  # settling is looked for up to this many t_f, and to 2 t_f + 15 s


@dataclass(frozen=True)
class Reach:
    """The formation error of (32) on one vehicle response, from the config's starts."""

    model: str
    k_f: float
    tf_s: float
    error_at_tf_m: float
    settled_s: float | None  # first time after which the error stays within the tolerance
    tolerance_m: float
    diverges: bool  # the error grows: larger at the end of the horizon than at the start


class _Ideal:
    """p' = u."""

    def __init__(self, m: int, period: float):
        self.p, self.t = np.full(m, AMPLITUDE_M), period

    def step(self, u: FloatArray) -> FloatArray:
        self.p = self.p + self.t * u
        return self.p


class _Lag:
    """v' = (u(t − dead) − v)/tau, p' = v: exact, with each command held over its period."""

    def __init__(self, m: int, period: float, tau_s: float, dead_s: float):
        self.p, self.v = np.full(m, AMPLITUDE_M), np.zeros(m)
        self.t, self.tau = period, tau_s
        n = int(dead_s // period)
        self.theta = dead_s - n * period  # the older command's share of each period
        self.hist = [np.zeros(m)] * (n + 2)  # u_{k-n-1}, u_{k-n}, ..., u_k

    def _hold(self, u: FloatArray, s: float) -> None:
        if s <= 0.0:
            return
        dv, dp = _first_order(self.v, u, self.tau, s)
        self.p, self.v = self.p + dp, self.v + dv

    def step(self, u: FloatArray) -> FloatArray:
        self.hist = [*self.hist[1:], u]
        self._hold(self.hist[0], self.theta)
        self._hold(self.hist[1], self.t - self.theta)
        return self.p


class _Px4Horizontal:
    """PX4's horizontal velocity loop below its tilt limit: the exact zero-order-hold solution
    of the linear loop of `Px4VelocityModel` (x = [p, v, a, ∫e])."""

    def __init__(self, m: int, period: float, model):
        ad, bd, _ = model._discrete(period)
        self.adt, self.bd = ad.T, bd
        self.x = np.zeros((m, 4))
        self.x[:, 0] = AMPLITUDE_M

    def step(self, u: FloatArray) -> FloatArray:
        self.x = self.x @ self.adt + u[:, None] * self.bd
        return self.x[:, 0]


def _responses(name: str, m: int, period: float):
    """The (horizontal, vertical) linear responses of the dynamics model `name`, for m modes."""
    model = make_dynamics(name)
    if name == "ideal":
        return _Ideal(m, period), _Ideal(m, period)
    if name == "first-order":
        return (_Lag(m, period, model.tau_s, model.dead_time_s),
                _Lag(m, period, model.tau_s, model.dead_time_s))
    if name == "px4":
        return (_Px4Horizontal(m, period, model),
                _Lag(m, period, model.tau_z_s, model.dead_time_z_s))
    raise ValueError(f"no linear response for dynamics {name!r}")


def mode_ratios(lams: FloatArray, k_f: float, tf_s: float, rate_hz: float, model: str,
                horizon_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """d(t)/d(0) of each mode (eigenvalue `lams`) of (32) flown through `model`, every control
    period up to `horizon_s`: times (K,), horizontal ratios (K,M), vertical ratios (K,M)."""
    m = lams.size
    period = 1.0 / rate_hz
    steps = math.ceil(horizon_s * rate_hz)
    resp = _responses(model, m, period)
    out = np.empty((2, steps + 1, m))
    out[:, 0] = AMPLITUDE_M
    d = [np.full(m, AMPLITUDE_M), np.full(m, AMPLITUDE_M)]
    for k in range(steps):
        h, dh = tbg_scalar(k * period, tf_s)
        lam_ff = lams * AMPLITUDE_M * (dh + k_f * h)  # u = λ a (ḣ_p + k_f h_p) − k_f λ d
        for j in (0, 1):
            d[j] = resp[j].step(lam_ff - k_f * lams * d[j])
            out[j, k + 1] = d[j]
    out /= AMPLITUDE_M
    return np.arange(steps + 1) * period, out[0], out[1]


def reach(cfg: FleetConfig, model: str, tolerance_m: float, k_f: float | None = None,
          tf_s: float | None = None, settle: bool = True) -> Reach | None:
    """The formation error at t_f and (with `settle`) the settling time of `cfg`'s predefined
    law on `model` (None for another law, one agent, or more than MAX_AGENTS)."""
    from agents.assemble import graph_csr

    c = cfg.control
    n = len(cfg.agents)
    if c.law != "predefined" or n < 2 or n > MAX_AGENTS:
        return None
    k_f = c.predefined.k_f if k_f is None else k_f
    tf_s = c.predefined.tf_s if tf_s is None else tf_s
    lap = g.laplacian_dense(graph_csr(cfg))
    lams, vecs = np.linalg.eigh(0.5 * (lap + lap.T))
    qv = virtual_positions(cfg.starts_enu_m(), cfg.offsets_enu_m())
    coef = vecs.T @ (qv - qv.mean(axis=0))  # (N,3): each mode's share of the start
    # settling is looked for well past the launcher's own wait (2 t_f + 10 s): an error that
    # overshoots and comes back above the tolerance is seen
    horizon = max(SETTLE_HORIZON * tf_s, 2.0 * tf_s + 10.0) + 5.0 if settle else tf_s
    t, r_h, r_z = mode_ratios(lams, k_f, tf_s, c.rate_hz, model, horizon + 1.0 / c.rate_hz)
    # d(t) = V diag(r(t)) c, per axis; the error is the largest ‖d_i(t)‖
    with np.errstate(over="ignore", invalid="ignore"):
        dx = (r_h * coef[:, 0]) @ vecs.T
        dy = (r_h * coef[:, 1]) @ vecs.T
        dz = (r_z * coef[:, 2]) @ vecs.T
        err = np.sqrt(dx**2 + dy**2 + dz**2).max(axis=1)
    err = np.where(np.isfinite(err), err, np.inf)
    at_tf = float(np.interp(tf_s, t, err))
    settled = convergence_time(t, err, tolerance_m) if settle else None
    return Reach(model, k_f, tf_s, at_tf, settled, tolerance_m, bool(err[-1] > err[0]))


def smallest_passing(ok, lo: float, hi: float) -> float | None:
    """An x in (lo, hi] with ok(x), within 2 % of the smallest where ok is monotone (the
    returned x itself always passed); None if not ok(hi)."""
    if not ok(hi):
        return None
    while hi - lo > 0.02 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    return hi


def smallest_k_f(cfg: FleetConfig, model: str, tolerance_m: float, k_max: float
                 ) -> float | None:
    """The smallest k_f ≤ k_max whose error at t_f is within `tolerance_m` on `model`, or
    None if k_max does not bring it in."""
    return smallest_passing(lambda k: reach(cfg, model, tolerance_m, k_f=k, settle=False)
                   .error_at_tf_m <= tolerance_m, 0.0, k_max)


def shortest_tf(cfg: FleetConfig, model: str, tolerance_m: float, tf_max: float
                ) -> float | None:
    """The shortest t_f ≤ tf_max (at the configured k_f) whose error at t_f is within
    `tolerance_m` on `model`, or None."""
    return smallest_passing(lambda tf: reach(cfg, model, tolerance_m, tf_s=tf, settle=False)
                   .error_at_tf_m <= tolerance_m, 0.0, tf_max)


def late_grace_s(tf_s: float) -> float:
    """How late after t_f a formation may come in before `gcs check` refuses the plan."""
    return max(2.0, 0.1 * tf_s)


def reach_notes(cfg: FleetConfig, sim: bool = True, live: bool = True, fixes: bool = True
                ) -> list[str]:
    """`reach_findings`' texts."""
    return [text for text, _, _ in reach_findings(cfg, sim, live, fixes)]


def reach_findings(cfg: FleetConfig, sim: bool = True, live: bool = True, fixes: bool = True
                   ) -> list[tuple[str, str, Reach]]:
    """What (32) leaves out of a predefined-time fleet's shape at t_f: on the simulator's
    dynamics (`sim`) and on the live vehicles' response (`live`: PX4's, which the mock flies
    too), each (with `fixes`; a search of about a second) with the k_f or the t_f that brings
    it in. Returns (text, "sim" or "live", the Reach) per finding; a finding about both is
    "sim"."""
    from agents.assemble import graph_csr
    from agents.checks import PX4_STABLE_RATE_1_S

    c = cfg.control
    if c.law != "predefined" or not 2 <= len(cfg.agents) <= MAX_AGENTS:
        return []
    lams = g.laplacian_spectrum(graph_csr(cfg))
    lam2, lam_max = float(lams[1]), float(lams[-1])
    k_discrete = 1.8 / (lam_max / c.rate_hz)  # k_f λ_max T < 2, with a margin
    k_px4 = min(k_discrete, PX4_STABLE_RATE_1_S / lam_max)
    cases: dict[tuple[str, float], list] = {}  # (model, tolerance) -> [where..., k_max, kind]
    if sim:
        dyn = cfg.simulation.dynamics
        cases[dyn, cfg.simulation.tolerance_m] = [
            [f"`gcs sim` ({dyn} dynamics)"], k_discrete if dyn == "ideal" else k_px4, "sim"]
    if live:
        key = ("px4", cfg.vehicles.live_tolerance_m(cfg.simulation.tolerance_m))
        cases.setdefault(key, [[], k_px4, "live"])[0].append("the live vehicles")
    notes: list[tuple[str, str, Reach]] = []
    k_f, tf = c.predefined.k_f, c.predefined.tf_s
    for (model, tol), (wheres, k_max, kind) in cases.items():
        r = reach(cfg, model, tol)
        if r is None or r.error_at_tf_m <= tol:
            continue
        what = {"px4": "PX4's velocity response", "ideal": "ideal vehicles",
                "first-order": "a first-order velocity response"}[model]
        head = f"control.predefined: on {what} ({' and '.join(wheres)}) the formation "
        if r.diverges:
            notes.append((head + f"never forms: the loop diverges (k_f·λ_max(L) = "
                          f"{k_f * lam_max:.1f} 1/s); keep k_f ≲ {k_max:.2f}", kind, r))
            continue
        when = (f"within it from {r.settled_s:.1f} s" if r.settled_s is not None else
                f"not within it by {SETTLE_HORIZON * tf:g} s")
        k_min = smallest_k_f(cfg, model, tol, k_max) if fixes and k_max > k_f else None
        if not fixes:
            fix = "`gcs check` names a k_f or t_f that brings it in"
        elif k_min is not None:
            fix = f"k_f = {k_min:.2f} brings it in by t_f (stable below {k_max:.2f})"
        else:
            tf_min = shortest_tf(cfg, model, tol, 8.0 * tf)
            fix = (f"t_f = {tf_min:.1f} s brings it in at this k_f" if tf_min is not None
                   else f"no t_f up to {8.0 * tf:g} s brings it in at this k_f")
        notes.append((head + f"is {r.error_at_tf_m:.3g} m from its shape at t_f = {tf:g} s "
                      f"(tolerance {tol:g} m) and {when}: (32) leaves a residual at t_f that "
                      f"shrinks with k_f·λ₂(L) (here {k_f:g} × {lam2:.2f}); {fix}", kind, r))
    return notes


def too_late(r: Reach, by_s: float) -> bool:
    """Whether `r` diverges or is not within its tolerance by `by_s` (s from t0)."""
    return r.diverges or r.settled_s is None or r.settled_s > by_s
