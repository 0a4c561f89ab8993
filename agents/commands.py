"""Fleet commands, for `AgentRuntime`: each acted on once, every copy answered.

The ground sends a command again (same id) until the agents it is for answer
(`gcs.ground.Ground`), so an agent remembers the ids it answered (the newest ANSWERED_KEEP) and
answers a copy from there without acting again. A motion command (takeoff, goto_start,
start_formation) first sent (`sent_s`) before a stop the agent acted on (hold, land, abort) is
refused: a late copy never moves a vehicle the fleet was told to stop. A malformed `agents`
field is refused with a reason, never an exception in the step.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

from agents.control.controller import ControllerState
from agents.landing import LAND_CLEAR_TIMEOUT_S
from agents.wire import Lifecycle

log = logging.getLogger(__name__)
ANSWERED_KEEP = 64  # command ids remembered: a resent copy is answered, never acted on again
MOTION = ("takeoff", "goto_start", "start_formation")
STOPS = ("hold", "land", "abort")


class FleetCommands:
    """Mixed into `AgentRuntime` (it reads and drives the runtime's state, link and bus)."""

    def _on_command(self, cmd: dict[str, Any], now_w: float) -> None:
        """Act on a fleet command once (by its id: the ground sends it again until answered)
        and answer every copy."""
        targets = cmd.get("agents")
        if targets is not None and (not isinstance(targets, list) or not all(
                isinstance(t, int) and not isinstance(t, bool) for t in targets)):
            self._answer(cmd, False, "agents must be a list of agent ids")
            return
        if targets is not None and self.agent_id not in targets:
            return
        cid = cmd.get("id")
        if isinstance(cid, str) and cid in self.answered:
            self.bus.publish_ack(self.answered[cid])
            return
        self._act(cmd)

    def _answer(self, cmd: dict[str, Any], ok: bool, why: str) -> None:
        name, cid = cmd.get("cmd"), cmd.get("id")
        ack = {"agent": self.agent_id, "cmd": name, "id": cid, "ok": ok, "reason": why,
               "state": self.state.name}
        if isinstance(cid, str):
            self.answered[cid] = ack
            if len(self.answered) > ANSWERED_KEEP:
                self.answered.popitem(last=False)
        self.bus.publish_ack(ack)
        (log.info if ok else log.warning)("command %s: %s %s", name, "ok" if ok else "refused",
                                          why)

    def _act(self, cmd: dict[str, Any]) -> None:
        name = cmd.get("cmd")
        ok, why = True, ""
        s = self.state
        sent = cmd.get("sent_s")
        sent = float(sent) if isinstance(sent, int | float) and math.isfinite(sent) else None
        if name in STOPS and sent is not None:
            self.last_stop_sent_s = max(self.last_stop_sent_s, sent)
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
            t0 = cmd.get("t0")
            if s is not Lifecycle.READY:
                ok, why = False, f"not ready (state {s.name})"
            elif not isinstance(t0, int | float) or not math.isfinite(t0):
                ok, why = False, "start_formation needs a finite t0 (wall-clock seconds)"
            else:
                self.t0, self.latched = float(t0), False
                self.ctrl = ControllerState.initial(1)
                self._enter(Lifecycle.FORMATION)
        elif name == "hold":
            if s in (Lifecycle.FORMATION, Lifecycle.READY, Lifecycle.GOTO_START,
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
        self._answer(cmd, ok, why)
