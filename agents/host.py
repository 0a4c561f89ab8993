"""An agent host: the agents of the drones that share a machine, stepped by one loop.

Each agent keeps its own vehicle link, lifecycle and view of its neighbours (its
`AgentRuntime`); the host steps them one after the other every control period, then hands the
period's beacons to the bus (`flush`, one batch, published off the loop by the bus's own
thread). One process per drone — a companion computer — is the same loop with one agent.

The loop runs at `control.rate_hz` on the monotonic clock. A period that ends late is counted
(missed deadline) and the next one starts at once, never in a burst to catch up: the agents
measure their own period (`AgentRuntime.loop_dt`) and slow the formation accordingly.
On stop every agent leaves its vehicle safe (`begin_exit`), and the loop goes on — setpoints
keep streaming to the vehicles still side-stepping before they land — until every agent says
its vehicle is safe (`exit_done`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence

import numpy as np

from agents.loopstats import Recent
from agents.runtime import AgentRuntime, solve_formation
from agents.wire import Lifecycle

log = logging.getLogger(__name__)


def run_agents(agents: Sequence[AgentRuntime], stop: Callable[[], bool],
               flush: Callable[[], None] | None = None) -> int:
    """Step `agents` every control period until `stop()`, then bring every vehicle to safety.
    Returns 1 if any agent ended in FAULT, else 0."""
    period = agents[0].period
    nxt = time.monotonic()
    work = HostWork()
    try:
        while not stop():
            _period(agents, flush, work)
            nxt = _sleep_until(agents, nxt + period)
    finally:
        for a in agents:
            try:
                a.begin_exit()
            except Exception:  # one agent's failure never keeps the others from landing
                log.exception("agent %d: begin_exit failed", a.agent_id)
        # every agent goes on (its beacon too: a landing drone below is what the others step
        # aside from) until all are done
        pending = list(agents)
        while pending:
            _period(agents, flush, work)
            pending = [a for a in pending if not _done(a)]
            nxt = _sleep_until(agents, nxt + period)
        log.info("host loop: %s; %d missed deadlines", work.summary(period),
                 agents[0].stats.missed_deadlines)
    return 1 if any(a.state is Lifecycle.FAULT for a in agents) else 0


def _done(a: AgentRuntime) -> bool:
    try:
        return a.exit_done()
    except Exception:
        log.exception("agent %d: exit_done failed", a.agent_id)
        return True


def _guarded(a: AgentRuntime, what: str, fn) -> None:
    try:
        fn()
    except Exception:  # a bug in one agent's step must not stop the others' setpoints
        log.exception("agent %d: %s failed", a.agent_id, what)
        a.pending = None


class HostWork:
    """How long each period's work took, by stage (the last 2,000 periods), for the log at
    exit: what a late period was late for."""

    STAGES = ("read and decide", "controller", "setpoints and beacons", "flush")

    def __init__(self) -> None:
        self.total = Recent()
        self.stages = [Recent() for _ in self.STAGES]
        self.periods = 0
        self.over = 0  # periods whose work alone took longer than the period

    def add(self, marks: list[float], period: float) -> None:
        took = marks[-1] - marks[0]
        self.total.append(took)
        for k, r in enumerate(self.stages):
            r.append(marks[k + 1] - marks[k])
        self.periods += 1
        self.over += took > period

    def summary(self, period: float) -> str:
        if not self.periods:
            return "no period run"
        n = len(self.total)

        def q(r: Recent) -> str:
            v = r.values[:n] * 1e3
            return f"p50 {np.percentile(v, 50):.1f} p99 {np.percentile(v, 99):.1f} max " \
                   f"{v.max():.1f} ms"

        return (f"{self.periods} periods of {period * 1e3:.0f} ms, {self.over} whose work took "
                f"longer; work {q(self.total)}; " +
                "; ".join(f"{name} {q(r)}" for name, r in zip(self.STAGES, self.stages,
                                                               strict=True)))


def _period(agents: Sequence[AgentRuntime], flush, work: HostWork | None = None) -> None:
    """One period of every agent: read and decide (`begin_step`), one batched controller call
    for those in FORMATION (`solve_formation`), then beacons out (`end_step`)."""
    t_start = time.monotonic()
    marks = [t_start]
    for a in agents:
        _guarded(a, "step", a.begin_step)
    marks.append(time.monotonic())
    try:
        solve_formation([a for a in agents if a.pending is not None])
    except Exception:  # then each on its own, so that one bad row cannot stop the rest
        log.exception("batched controller failed; stepping the agents one by one")
        for a in agents:
            if a.pending is not None:
                _guarded(a, "controller", lambda a=a: solve_formation([a]))
    marks.append(time.monotonic())
    for a in agents:
        if a.pending is not None:  # its controller failed: a zero command, never silence
            _guarded(a, "zero command", lambda a=a: a.complete(np.zeros(3), 0.0))
        _guarded(a, "beacon", a.end_step)
    marks.append(time.monotonic())
    took = marks[-1] - t_start
    for a in agents:
        a._account(took / len(agents))
    if flush is not None:
        flush()
    marks.append(time.monotonic())
    if work is not None:
        work.add(marks, agents[0].period)


def _sleep_until(agents: Sequence[AgentRuntime], nxt: float) -> float:
    slack = nxt - time.monotonic()
    if slack > 0:
        time.sleep(slack)
        return nxt
    for a in agents:
        a.stats.missed_deadlines += 1
    return time.monotonic()
