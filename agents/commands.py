"""Fleet commands, for `AgentRuntime`: each acted on once, every copy answered.

The ground sends a command again (same id) until the agents it is for answer
(`gcs.ground.Ground`), so an agent remembers the ids of the commands it acted on (or refused
once taken) for ANSWERED_KEEP_S, longer than a signed command stays fresh
(`agents.signed.MAX_AGE_S`), and answers a copy from there without acting again. A refusal by
the intake (malformed, unsigned, stale: `agents.intake`) is answered and not remembered, so a
copy that fails a check never stands for the command's later, genuine copies. A motion
command (takeoff, goto_start, start_formation) first sent (`sent_s`) before a stop the agent
acted on (hold, land, abort) is refused: a late copy never moves a vehicle the fleet was told
to stop. A malformed command is refused with a reason (`agents.intake`), never an exception
in the step.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from typing import Any

from agents.control.controller import ControllerState
from agents.intake import FleetCommand, Refusal, parse_command
from agents.landing import LAND_CLEAR_TIMEOUT_S
from agents.wire import Lifecycle

log = logging.getLogger(__name__)
ANSWERED_KEEP_S = 60.0  # how long an id acted on is remembered: a copy is answered, not acted on
ANSWERED_MAX = 4096  # and at most this many (the intake takes at most 20 a second per host)
MOTION = ("takeoff", "goto_start", "start_formation", "mission", "join")
STOPS = ("hold", "land", "abort")


class FleetCommands:
    """Mixed into `AgentRuntime` (it reads and drives the runtime's state, link and bus)."""

    def _on_command(self, cmd: FleetCommand | Refusal | dict[str, Any], now_w: float) -> None:
        """Act on a fleet command once (by its id: the ground sends it again until answered)
        and answer every copy; answer a refusal (`agents.intake`) with its reason."""
        if isinstance(cmd, dict):  # given in memory, not off the bus: checked the same way
            cmd = parse_command(cmd)
        if not cmd.for_agent(self.agent_id) and not (
                isinstance(cmd, FleetCommand) and cmd.cmd == "mission"):
            return
        if isinstance(cmd, Refusal):
            self._answer(cmd.cmd, cmd.id, False, cmd.reason, remember=False, of=cmd.of)
            return
        if cmd.id in self.answered:
            self.bus.publish_ack(self.answered[cmd.id][0])
            return
        self._act(cmd)

    def _answer(self, name: str | None, cid: str | None, ok: bool, why: str, *,
                remember: bool = True, of: str | None = None) -> None:
        ack = {"agent": self.agent_id, "cmd": name, "id": cid, "ok": ok, "reason": why,
               "state": self.state.name}
        if of is not None:
            ack["of"] = of
        if remember and cid is not None:
            now_m = time.monotonic()
            self.answered[cid] = (ack, now_m)
            while self.answered and (len(self.answered) > ANSWERED_MAX or now_m - next(
                    iter(self.answered.values()))[1] > ANSWERED_KEEP_S):
                self.answered.popitem(last=False)
        self.bus.publish_ack(ack)
        (log.info if ok else log.warning)("command %s: %s %s", name, "ok" if ok else "refused",
                                          why)

    def _amend(self, cmd: FleetCommand) -> tuple[bool, str]:
        """The fleet command `mission`: the mission amended in flight (agents.mission_amend)."""
        from agents.mission_amend import AmendRefused, amend, digest, parse_steps

        if self.params.mission is None:
            return False, "this fleet flies no mission (give its file a mission: to amend one)"
        waiting = self.reserve and (self.joining is not None or self.state in (
            Lifecycle.HEALTHY, Lifecycle.ARMED, Lifecycle.TAKEOFF))  # a reserve's, on its way
        if (self.state is not Lifecycle.FORMATION and not waiting) or self.t0 is None:
            return False, f"not flying its mission (state {self.state.name})"
        if cmd.steps is None or cmd.not_before is None:
            return False, "mission needs steps and not_before"
        if cmd.agents is not None:  # every agent flies one mission, or they fly apart
            return False, "a mission amendment goes to the whole fleet (no agents list)"
        try:
            steps, plan = amend(self.cfg, self.mission_steps, self.t0, cmd.not_before,
                                parse_steps(cmd.steps), time.time(), cmd.base)
        except (AmendRefused, ValueError) as exc:  # (ValueError: pydantic's, never a crash)
            return False, str(exc)
        if self.index in plan.steps[-1].out and self.state is Lifecycle.FORMATION:
            # (the ground leaves out the agents it has lost: this one flies, its slot is needed)
            return False, ("it leaves this agent out (without), and this agent flies the "
                           "formation")
        self.mission_steps, self.mission_digest = steps, digest(steps)
        self.mission_amendments += 1
        self.params = replace(self.params, mission=plan)
        return True, f"mission {self.mission_digest}: {len(steps)} steps, ends " \
                     f"{plan.end_s:.1f} s after t0"

    def _act(self, cmd: FleetCommand) -> None:
        name, sent = cmd.cmd, cmd.sent_s
        ok, why = True, ""
        s = self.state
        if name in STOPS and sent is not None:
            self.last_stop_sent_s = max(self.last_stop_sent_s, sent)
        if name in STOPS and self.joining is not None:  # a stop ends a join, at any stage
            from agents.join import end_join

            end_join(self, f"stopped by {name}")
        if self.exiting and name in MOTION:
            ok, why = False, "stopping"
        elif name in MOTION and sent is not None and \
                sent < self.last_stop_sent_s:
            ok, why = False, "sent before a later hold, land or abort"
        elif name == "takeoff":
            if s is Lifecycle.HEALTHY:
                self._enter(Lifecycle.ARMED)
                self.link.arm()
            elif s not in (Lifecycle.ARMED, Lifecycle.TAKEOFF, Lifecycle.HOLD):
                ok, why = False, f"cannot take off from {s.name}"
        elif name == "goto_start":
            if s in (Lifecycle.HOLD, Lifecycle.READY, Lifecycle.GOTO_START):
                if s is Lifecycle.HOLD:
                    self.was_offboard = False
                self._enter(Lifecycle.GOTO_START)
            else:
                ok, why = False, f"cannot go to start from {s.name}"
        elif name == "start_formation":
            t0 = cmd.t0
            if self.reserve and s is Lifecycle.HEALTHY and self.joining is None and \
                    t0 is not None:  # the fleet's clock, kept on the ground (agents.join)
                self.t0 = t0
                why = "a reserve: on the ground until `gcs join`"
            elif s is not Lifecycle.READY:
                ok, why = False, f"not ready (state {s.name})"
            elif t0 is None:
                ok, why = False, "start_formation needs a finite t0 (wall-clock seconds)"
            else:
                self.t0, self.latched = t0, False
                self.ctrl = ControllerState.initial(1)
                self._enter(Lifecycle.FORMATION)
        elif name == "mission":
            ok, why = self._amend(cmd)
        elif name == "join":
            from agents.join import join_refusal, start_join

            why = join_refusal(self, time.time()) or ""
            ok = not why
            if ok:
                start_join(self)
        elif name == "hold":
            if s is Lifecycle.ARMED and self.reserve:  # armed for a join: it stays down
                self._land_now()
                why = "a reserve armed on the ground: it stays there"
            elif s in (Lifecycle.FORMATION, Lifecycle.READY, Lifecycle.GOTO_START,
                       Lifecycle.TAKEOFF, Lifecycle.HOLD):
                self.link.hold()
                self.was_offboard = False
                self._enter(Lifecycle.HOLD)
            else:
                ok, why = False, f"cannot hold from {s.name}"
        elif name in ("land", "abort"):
            if s in (Lifecycle.CONNECTING, Lifecycle.HEALTHY, Lifecycle.LANDED):
                ok, why = (s is not Lifecycle.CONNECTING), "on the ground"
            elif name == "land" and s in (Lifecycle.GOTO_START, Lifecycle.READY,
                                          Lifecycle.FORMATION) and self.was_offboard:
                # still in OFFBOARD: first step aside from any drone below (see _clear_below)
                self.clearing_until = time.monotonic() + LAND_CLEAR_TIMEOUT_S
                self._enter(Lifecycle.LANDING)
            else:
                self._land_now()
        else:
            ok, why = False, f"unknown command {name!r}"
        self._answer(name, cmd.id, ok, why)
