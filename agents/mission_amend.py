"""A mission amended in flight (`gcs goto`, `gcs reshape`, `gcs mission`: the fleet command
`mission`). The command carries new steps and `not_before` (wall clock); every agent — and the
launcher — computes the same amended mission from the same three things: the steps it flies,
the formation's t0 and the command. The steps up to the first step boundary at or after
`not_before` are kept as they are (the step in flight finishes: at a boundary the reference is
at rest and the command continuous); if the mission is over by then, a hold fills the time to
`not_before`; then the new steps, then the landing. The amended mission passes the fleet file's
own checks (`agents.checks_mission`) or is refused as a whole. Each mission has a digest (the
first 64 bits of a SHA-256 of its steps) that every agent reports in its status, so that the
ground sees agents that fly different missions (a command that did not reach one)."""

from __future__ import annotations

import hashlib
import json
from typing import TYPE_CHECKING, Any

from pydantic import TypeAdapter, ValidationError

from agents.config_mission import HoldSpec, HoldStep, LandStep, MissionStep

if TYPE_CHECKING:
    from agents.config import FleetConfig
    from agents.control.mission import MissionPlan

MIN_LEAD_S = 0.2  # an amendment must take effect at least this far ahead of now
_STEPS = TypeAdapter(list[MissionStep])


class AmendRefused(ValueError):
    """An amendment that cannot be flown; the message says why (an agent's answer)."""


def kind_of(step) -> str:
    return next(iter(type(step).model_fields))


def parse_steps(raw: Any) -> list:
    """New steps as the command carries them (JSON: the fleet file's `mission:` items)."""
    try:
        return _STEPS.validate_python(raw)
    except ValidationError as exc:
        from agents.config import _loc_to_path

        first = exc.errors()[0]
        where = _loc_to_path(("steps", *first["loc"]))
        raise AmendRefused(f"{where}: {first['msg']}") from None


def digest(steps: list) -> str:
    """The first 64 bits of a SHA-256 of the steps (their canonical JSON), hex."""
    text = json.dumps([s.model_dump(mode="json") for s in steps], sort_keys=True,
                      separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def amend(cfg: FleetConfig, steps: list, t0_unix: float, not_before_unix: float,
          new_steps: list, now_unix: float) -> tuple[list, MissionPlan]:
    """(the amended steps, their plan), or AmendRefused."""
    from agents.assemble import mission_plan
    from agents.checks_mission import mission_problems

    if not_before_unix < now_unix + MIN_LEAD_S:
        raise AmendRefused(f"it was to take effect {now_unix - not_before_unix:.1f} s ago "
                           "(a late copy, or clocks apart)")
    new_steps = [s for s in new_steps if kind_of(s) != "land"]
    if not new_steps:
        raise AmendRefused("no step to fly (land the fleet with gcs land)")
    plan = mission_plan(cfg, steps)
    t_nb = not_before_unix - t0_unix
    kept: list = []
    for st in plan.steps:
        if st.kind == "land":
            break
        kept.append(steps[st.index])
        if st.t1_s >= t_nb:
            break
    if t_nb > plan.end_s:  # the mission is over by then: hold until then
        kept.append(HoldStep(hold=HoldSpec(s=round(t_nb - plan.end_s, 3))))
    amended = [*kept, *new_steps, LandStep()]
    problems = mission_problems(cfg.model_copy(update={"mission": amended}))
    if problems:
        p, m = problems[0]
        if p.startswith("mission["):  # name the new step as the command numbered it
            k = int(p[len("mission["):p.index("]")])
            p = f"steps[{k - len(kept)}]{p[p.index(']') + 1:]}" if k >= len(kept) else p
        raise AmendRefused(f"{p}: {m}")
    return amended, mission_plan(cfg, amended)
