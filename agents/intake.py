"""Fleet commands as they come off the bus: a schema, a rate, and a bounded queue.

The bus hands every payload on the fleet's command key to `CommandIntake.take`, on Zenoh's
callback thread, never the control loop's. Past READ_PER_S (a bucket of its own) a payload is
dropped unread: a flood of 4,000 a second cost each agent process 0.08 of a core read and
checked (tests/test_rogue_bus.py). A payload read is
- refused (counted: `BusStats.commands_rejected`, and by cause) when it is longer than
  MAX_COMMAND_BYTES, not JSON, not signed by the operator, stale (`agents.signed`: security
  on), or not a `FleetCommand`; the reason names the field, as pydantic finds it;
- dropped (counted: `commands_dropped`) past the host's rate, a token bucket of RATE_PER_S with
  BURST: a flood takes neither the control loop's time nor the log nor memory. The ground sends
  a few commands a minute, and a copy of one every 0.5 s until it is answered
  (`gcs.ground.RESEND_S`): a dropped copy comes again.
A refusal that names an id is answered (ok false, the reason) by the agents it was for, at most
REFUSALS_ANSWERED_PER_S a second per host; beyond that it is only counted. A payload that fails
authentication (unsigned, unknown signer, bad signature) is answered with `id` null and the id
it claims in `of`: what anyone can write never answers, coalesces with or shadows an id the
operator sent. The host logs its
refusals and drops at most once every LOG_EVERY_S, with the counts since.

An agent takes at most `MAX_PER_STEP` commands a period (`agents.runtime`): a burst that
reaches a host of a hundred agents costs each period a few commands per agent, not the burst.
"""

from __future__ import annotations

import collections
import json
import logging
import time
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from agents.signed import Unsealed, check_fresh, unseal

log = logging.getLogger(__name__)
MAX_COMMAND_BYTES = 4096  # a command with the ids of a thousand agents is ~7 kB: `agents` is
MAX_TARGETS = 512  # ... bounded, and a larger fleet is commanded whole or in parts
RATE_PER_S, BURST = 20.0, 40.0  # commands a host takes
READ_PER_S = 200.0  # payloads a host reads (burst as many)
REFUSALS_ANSWERED_PER_S = 5.0
MAX_PER_STEP = 2  # commands an agent acts on in one control period
LOG_EVERY_S = 5.0
COMMAND_NAMES = ("takeoff", "goto_start", "start_formation", "hold", "land", "abort", "mission",
                 "join")

Finite = Annotated[float, Field(allow_inf_nan=False)]
AgentId = Annotated[int, Field(ge=0, le=2**31 - 1)]


class FleetCommand(BaseModel):
    """One fleet command as the ground sends it (`gcs.ground.Ground.send`)."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)
    cmd: Literal[COMMAND_NAMES]  # type: ignore[valid-type]
    id: Annotated[str, Field(min_length=1, max_length=64)]
    sent_s: Finite | None = None  # wall clock when the ground first sent it (every copy)
    agents: Annotated[list[AgentId], Field(max_length=MAX_TARGETS)] | None = None  # None: all
    t0: Finite | None = None  # start_formation: the formation's start, wall clock
    # mission: the new steps (the fleet file's `mission:` items, agents.mission_amend) and the
    # wall clock they take over at the first step boundary after
    steps: Annotated[list[dict[str, Any]], Field(max_length=64)] | None = None
    not_before: Finite | None = None
    base: Annotated[str, Field(max_length=32)] | None = None  # the mission it amends (digest)
    origin: Annotated[str, Field(max_length=64)] | None = None  # who: user@host (tool)

    def for_agent(self, agent_id: int) -> bool:
        return self.agents is None or agent_id in self.agents


@dataclass(frozen=True)
class Refusal:
    """A command refused before any agent acted on it, to be answered by `agents`."""

    reason: str
    id: str | None
    cmd: str | None
    agents: tuple[int, ...] | None  # None: every agent of the host
    of: str | None = None  # the id an unauthenticated payload claims (answered with id null)

    def for_agent(self, agent_id: int) -> bool:
        return self.agents is None or agent_id in self.agents


def refusal_reason(exc: ValidationError) -> str:
    e = exc.errors(include_url=False)[0]
    where = ".".join(str(p) for p in e["loc"]) or "command"
    return f"{where}: {e['msg']}" + (f" ({len(exc.errors())} errors)" if exc.error_count() > 1
                                     else "")


def parse_command(obj: dict[str, Any] | FleetCommand) -> FleetCommand | Refusal:
    """A command given in memory (tests, an agent's own land at exit) as the bus would."""
    if isinstance(obj, FleetCommand):
        return obj
    try:
        return FleetCommand.model_validate(obj)
    except ValidationError as exc:
        return _refusal(obj, refusal_reason(exc))


def _refusal(obj: Any, reason: str) -> Refusal:
    if not isinstance(obj, dict):
        return Refusal(reason, None, None, None)
    cid, name, targets = obj.get("id"), obj.get("cmd"), obj.get("agents")
    ok_targets = isinstance(targets, list) and len(targets) <= MAX_TARGETS and all(
        isinstance(t, int) and not isinstance(t, bool) for t in targets)
    return Refusal(reason, cid if isinstance(cid, str) and 0 < len(cid) <= 64 else None,
                   name if isinstance(name, str) and len(name) <= 32 else None,
                   tuple(targets) if ok_targets else None)


class TokenBucket:
    def __init__(self, rate_per_s: float, burst: float):
        self.rate, self.burst = rate_per_s, burst
        self.tokens, self.t = burst, None

    def take(self, now_m: float, n: float = 1.0) -> bool:
        """Take `n` tokens, all or none."""
        if self.t is not None:
            self.tokens = min(self.burst, self.tokens + max(0.0, now_m - self.t) * self.rate)
        self.t = now_m
        if self.tokens >= n:
            self.tokens -= n
            return True
        return False


class CommandIntake:
    """Payloads → commands for a host's agents, refusals to answer, or nothing (see the
    module). With `operator` (the operator's public key) only commands it signed, fresh, are
    taken (`agents.signed`); with None (security off), plain ones. Not thread-safe: one per
    host, called from its bus's command callback."""

    def __init__(self, operator: Ed25519PublicKey | None = None, rate_per_s: float = RATE_PER_S,
                 burst: float = BURST, refusals_per_s: float = REFUSALS_ANSWERED_PER_S):
        self.operator = operator
        self.commands = TokenBucket(rate_per_s, burst)
        self.reads = TokenBucket(READ_PER_S, READ_PER_S)
        self.refusals = TokenBucket(refusals_per_s, refusals_per_s)
        self.refused, self.dropped = 0, 0
        self.causes: collections.Counter[str] = collections.Counter()  # refusals by cause
        self._since = {"refused": 0, "dropped": 0}
        self.last_reason = ""
        self._logged_m: float | None = None

    def take(self, payload: bytes, now_m: float, now_w: float | None = None
             ) -> FleetCommand | Refusal | None:
        """A command to queue, a refusal to answer, or None (dropped or refused unanswered:
        counted either way). `now_w`: this host's wall clock (a signed command's age)."""
        out: FleetCommand | Refusal | None = None
        if not self.reads.take(now_m):
            self._drop()
        elif len(payload) > MAX_COMMAND_BYTES:
            out = self._refuse(Refusal(f"longer than {MAX_COMMAND_BYTES} bytes", None, None,
                                       None), "too long", now_m)
        else:
            out = self._read(payload, now_m, time.time() if now_w is None else now_w)
        self._log(now_m)
        return out

    def _read(self, payload: bytes, now_m: float, now_w: float) -> FleetCommand | Refusal | None:
        try:
            obj = json.loads(payload)
        except (ValueError, RecursionError):
            return self._refuse(Refusal("not JSON", None, None, None), "malformed", now_m)
        try:
            body = unseal(obj, self.operator)
        except Unsealed as exc:
            r = _refusal(exc.body, exc.reason)
            return self._refuse(Refusal(r.reason, None, r.cmd, r.agents, of=r.id), exc.cause,
                                now_m)
        try:
            cmd = FleetCommand.model_validate(body)
        except ValidationError as exc:
            return self._refuse(_refusal(body, refusal_reason(exc)), "malformed", now_m)
        if self.operator is not None:
            try:
                check_fresh(cmd.sent_s, now_w)
            except Unsealed as exc:
                return self._refuse(_refusal(body, exc.reason), exc.cause, now_m)
        if not self.commands.take(now_m):
            self._drop()
            return None
        return cmd

    def _drop(self) -> None:
        self.dropped += 1
        self._since["dropped"] += 1

    def _refuse(self, r: Refusal, cause: str, now_m: float) -> Refusal | None:
        self.refused += 1
        self.causes[cause] += 1
        self._since["refused"] += 1
        self.last_reason = r.reason
        return r if (r.id or r.of) is not None and self.refusals.take(now_m) else None

    def _log(self, now_m: float) -> None:
        """The first refusal or drop at once, then at most one line every LOG_EVERY_S."""
        if not any(self._since.values()) or (
                self._logged_m is not None and now_m - self._logged_m < LOG_EVERY_S):
            return
        log.warning("commands %s: %d refused (last: %s), %d dropped past %g a second",
                    "so far" if self._logged_m is None else
                    f"in the last {now_m - self._logged_m:.0f} s", self._since["refused"],
                    self.last_reason or "-", self._since["dropped"], self.commands.rate)
        self._since = dict.fromkeys(self._since, 0)
        self._logged_m = now_m
