"""One live agent's identification of its vehicle at its start (`vehicles.response.identify`).

`AgentRuntime` holds one `StartIdentification` when the law is tracking and the config asks
for it. In GOTO_START, once the vehicle is at its start, in OFFBOARD and still, the agent flies
the manoeuvre of `agents.identify.Excitation` on top of its position hold, recording every
command it sends and every velocity sample, then fits the response on a worker thread while
it holds. Only then does it report READY, flying the fitted response (or the config's, saying
why, where the fit does not hold up, the vehicle was never still, or the fit failed or took
too long). If the response it will fly cannot fly the configured t_f within the limits from
the config's plan, the agent puts the vehicle in PX4's hold and faults before the formation
starts, with the shortest t_f it allows: the ground then lands the fleet.
"""

from __future__ import annotations

import logging
import math
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from agents.identify import (
    STILL_FOR_S,
    STILL_M_S,
    Excitation,
    Identified,
    Recorder,
    excursion_allowed,
)
from agents.identify import fit_response as _fit

if TYPE_CHECKING:
    from agents.runtime import AgentRuntime

log = logging.getLogger(__name__)
_POOL: ThreadPoolExecutor | None = None
STILL_WAIT_S = 10.0  # not still at its start after this long: not identified (the config's)
FIT_TIMEOUT_S = 20.0  # a fit not done after this long: the config's response


def _submit(fn, *args) -> Future:
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=1, thread_name_prefix="identify")
    return _POOL.submit(fn, *args)


def _fit_and_profile(rec: Recorder, base, agent: AgentRuntime) -> tuple[Identified, str | None]:
    """The fit, the profiles the formation will read, and whether the response fitted can fly
    t_f (the plan that check needs takes a fraction of a second: here, not in a period)."""
    from agents.control.tracking import profile_of

    got = _fit(rec, base)
    for shape in ("septic", "bump"):
        profile_of(got.response, agent.cfg.control.tracking.tf_s, shape)
    return got, (tf_refusal(agent, got.response, "identified") if got.fitted else None)


class StartIdentification:
    def __init__(self, agent: AgentRuntime):
        # the fit's modules, imported here at start rather than on the worker thread beside
        # the agents' loop
        import scipy.linalg
        import scipy.optimize
        import scipy.signal  # noqa: F401

        self.agent = agent
        cfg = agent.cfg
        self.base = agent.params.tracking.response
        others = [k for k in range(len(cfg.agents)) if k != agent.index]
        starts = cfg.starts_enu_m()
        ob = agent.obstacles
        clear = float(ob.nearest_each(agent.start[None])[1][0]) if ob.k else math.inf
        # every vehicle may be anywhere within the start tolerance of its start when its
        # manoeuvre begins: the room is what is left beyond that
        tol = cfg.runtime.start_tolerance_m
        self.excitation = excursion_allowed(
            agent.start, agent.body_radius + tol, starts[others],
            np.array([cfg.agents[k].body_radius_m + tol for k in others]), clear,
            Excitation(cfg.vehicles.response.identify_amplitude_m_s))
        self.rec = Recorder()
        self.began_m: float | None = None
        self.at_start_m: float | None = None
        self.still_since_m: float | None = None
        self.future: Future | None = None
        self.submitted_m = 0.0
        self.result: Identified | None = None
        if self.excitation is None:
            self.result = Identified(self.base, False, "no room for the manoeuvre at this start "
                                     "(another start or an obstacle too near)")
            log.warning("agent %d: %s", agent.agent_id, self.result.reason)

    @property
    def done(self) -> bool:
        return self.result is not None

    def away(self) -> None:
        """The vehicle is not at its start (before the manoeuvre): wait for it afresh."""
        if self.began_m is None:
            self.at_start_m = self.still_since_m = None

    def step(self, tel, now_m: float, hold_u: np.ndarray) -> np.ndarray:
        """At its start, in GOTO_START, every period until `done`: the command to send."""
        if self.result is not None:
            return hold_u
        if self.began_m is None:
            if self.at_start_m is None:
                self.at_start_m = now_m
            # still, and the hold settled: the fit starts its models from rest
            if float(np.linalg.norm(tel.vel_enu_m_s)) >= STILL_M_S or \
                    float(np.linalg.norm(hold_u)) >= STILL_M_S:
                self.still_since_m = None
            elif self.still_since_m is None:
                self.still_since_m = now_m
            still = self.still_since_m is not None and now_m - self.still_since_m >= STILL_FOR_S
            if not still:
                if now_m - self.at_start_m >= STILL_WAIT_S:  # never still: not from rest
                    self._keep(f"the vehicle was not still at its start for {STILL_FOR_S:g} s "
                               f"within {STILL_WAIT_S:g} s: not identified")
                return hold_u
            self.began_m = now_m
            log.info("agent %d: identifying the vehicle's response (%.2f m/s doublets)",
                     self.agent.agent_id, self.excitation.amplitude_m_s)
        tau = now_m - self.began_m
        if tau <= self.excitation.duration_s:
            u = hold_u + self.excitation.command(tau)
            self.rec.command(now_m, u)
        else:
            u = hold_u
            if self.future is None:
                self.submitted_m = now_m
                self.future = _submit(_fit_and_profile, self.rec, self.base, self.agent)
            elif self.future.done():
                self._finish()
            elif now_m - self.submitted_m > FIT_TIMEOUT_S:  # (left to finish unheeded)
                self._keep(f"the fit did not finish in {FIT_TIMEOUT_S:g} s")
        if tel.last_position_s >= self.began_m and self.future is None:
            self.rec.velocity(tel.last_position_s, tel.vel_enu_m_s, tel.position_boot_ms)
        return u

    def sent(self, u: np.ndarray, now_m: float, sent_m: float) -> None:
        """The command `step` returned at `now_m`, as the geofence let it go out at `sent_m`
        (what is recorded: on a loaded machine the period's start and the send can be far
        apart, and the vehicle flies the command from when it arrives)."""
        if self.future is None and self.rec.t_cmd and self.rec.t_cmd[-1] == now_m:
            self.rec.u[-1] = np.array(u, float)
            self.rec.t_cmd[-1] = max(sent_m, now_m)

    def _keep(self, why: str) -> None:
        """No identification: the config's response is flown (which `gcs check` and `gcs
        launch` checked against t_f before take-off), and the status says why."""
        self._conclude(Identified(self.base, False, why), None)

    def _finish(self) -> None:
        try:
            got, refusal = self.future.result()
        except Exception as exc:  # a fit that fails: fly the config's response, and say so
            got, refusal = Identified(self.base, False, f"fit failed: {exc!r}"), None
        self._conclude(got, refusal)

    def _conclude(self, r: Identified, refusal: str | None) -> None:
        a = self.agent
        self.result = r
        if r.fitted:
            a.params = replace(a.params, tracking=replace(a.params.tracking, response=r.response))
            log.info("agent %d: identified response %s", a.agent_id, r.report())
        else:
            log.warning("agent %d: identification: %s", a.agent_id, r.reason)
        if refusal:  # the vehicle is left holding where it is (PX4's own hold), not to its
            a.link.hold()  # offboard-loss failsafe; the ground then lands the fleet
            a._fault(refusal)

    def status(self) -> dict[str, Any]:
        if self.result is not None:
            return self.result.report()
        return {"source": "identifying" if self.began_m is not None else "waiting"}


def tf_refusal(agent: AgentRuntime, resp, source: str) -> str | None:
    """Why `resp` cannot fly the configured t_f from the config's plan (this agent's row), or
    None: the check `gcs check` makes for the config's response, for the one to be flown."""
    from agents.assemble import velocity_limits
    from agents.checks_tracking import _planned
    from agents.control.tracking_limits import fits, shortest_tf

    cfg, k = agent.cfg, agent.index
    qv, c, b = _planned(cfg)
    d, bk = (c - qv[k])[None], b[k][None]
    tf = cfg.control.tracking.tf_s
    limits = velocity_limits(cfg.control)
    if fits(resp, tf, d, limits, b_enu_m=bk)[0]:
        return None
    need = shortest_tf(resp, d, limits, b_enu_m=bk)[0]
    return (f"the vehicle's {source} response needs t_f ≥ {need:.2f} s from this start "
            f"within the limits; control.tracking.tf_s is {tf:g} s: not flying the formation")
