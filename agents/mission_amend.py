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

from agents.config_mission import (
    HoldSpec,
    HoldStep,
    LandStep,
    MissionStep,
    ReshapeSpec,
    ReshapeStep,
)

if TYPE_CHECKING:
    from agents.config import FleetConfig
    from agents.control.mission import MissionPlan

MIN_LEAD_S = 0.2  # an amendment's new steps must begin at least this far ahead of now
REASSIGN_LEAD_S = 2.0  # `reassign_slots`: the ground's amendment takes over from a boundary
# this far after it found the loss (`gcs.mission_watch.SlotReassignment`; `gcs sim` the same)
MIN_HOLD_S = 1e-3  # the hold that fills the time to not_before after a mission's end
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
          new_steps: list, now_unix: float, base: str | None = None
          ) -> tuple[list, MissionPlan]:
    """(the amended steps, their plan), or AmendRefused. `base`: the digest of the mission
    the command amends (refused if `steps` are another: amendments apply in the order they
    were made, never on top of one this agent missed). Refused too when its first new step
    would begin less than MIN_LEAD_S from `now_unix` (a copy too late to take over at a step
    boundary still ahead)."""
    from agents.assemble import mission_plan
    from agents.checks_mission import mission_problems

    if base is not None and base != digest(steps):
        raise AmendRefused(f"it amends mission {base}, and this one flies {digest(steps)} "
                           "(an amendment in between missed, or sent twice)")
    kinds = [kind_of(s) for s in new_steps]
    if "land" in kinds[:-1]:
        raise AmendRefused(f"steps[{kinds.index('land')}]: land: must be the last step")
    new_steps = new_steps[:-1] if kinds and kinds[-1] == "land" else new_steps
    if not new_steps:
        raise AmendRefused("no step to fly (land the fleet with gcs land)")
    plan = mission_plan(cfg, steps)
    t_nb = not_before_unix - t0_unix
    b = boundary_index(plan, t_nb)
    if b is not None:
        kept, boundary = list(steps[:plan.steps[b].index + 1]), plan.steps[b].t1_s
    else:  # the mission is over by then: hold until then
        kept = [steps[st.index] for st in plan.steps if st.kind != "land"]
        kept.append(HoldStep(hold=HoldSpec(s=max(t_nb - plan.end_s, MIN_HOLD_S))))
        boundary = max(t_nb, plan.end_s)
    if t0_unix + boundary < now_unix + MIN_LEAD_S:
        raise AmendRefused(f"its new steps were to begin {now_unix - t0_unix - boundary:.1f} s "
                           "ago (a late copy, or clocks apart)")
    amended = [*kept, *new_steps, LandStep()]
    problems = mission_problems(cfg.model_copy(update={"mission": amended}), amended=True)
    if problems:
        p, m = problems[0]
        if p.startswith("mission["):  # name the new step as the command numbered it
            k = int(p[len("mission["):p.index("]")])
            p = f"steps[{k - len(kept)}]{p[p.index(']') + 1:]}" if k >= len(kept) else p
        raise AmendRefused(f"{p}: {m}")
    return amended, mission_plan(cfg, amended)


def boundary_index(plan: MissionPlan, t_nb_s: float) -> int | None:
    """The step whose end is the first step boundary at or after t_nb (s since t0), where an
    amendment takes over (`amend`); None once the mission's last motion is over."""
    for k, st in enumerate(plan.steps):
        if st.kind == "land":
            return None
        if st.t1_s >= t_nb_s:
            return k
    return None


def reassigned(cfg: FleetConfig, steps: list, t0_unix: float, not_before_unix: float,
               lost: set[int]) -> list | None:
    """`reassign_slots`: the new steps (for `amend`) that reassign the slots among the agents
    not `lost` — a reshape of the shape flown at the boundary, made for them (if that shape is
    generated: `shape:`, not `offsets:`), then the mission's steps after the boundary with the
    lost agents left out (`without`: each later shape made for the agents left). None when
    there is nothing to reassign (the mission over by then, or its shapes all given as
    offsets)."""
    from agents.assemble import mission_plan

    plan = mission_plan(cfg, steps)
    b = boundary_index(plan, not_before_unix - t0_unix)
    if b is None or not lost:
        return None
    k = plan.steps[b].index
    shape = None
    for item in steps[:k + 1]:
        kind = kind_of(item)
        if kind in ("form", "reshape"):
            spec = getattr(item, kind)
            shape = spec.shape if spec.shape is not None else \
                (None if spec.offsets is not None else shape)
    out = sorted(lost)
    new: list = []
    after = steps[k + 1] if k + 1 < len(steps) else None
    if after is not None and kind_of(after) in ("form", "reshape") and \
            getattr(after, kind_of(after)).shape is not None:
        shape = None  # a shape is made next anyway (an earlier reassignment's): no other
    if shape is not None:
        new.append(ReshapeStep(reshape=ReshapeSpec(shape=shape, tf_s=cfg.control.predefined.tf_s,
                                                   without=out)))
    later = False
    for item in steps[k + 1:]:
        kind = kind_of(item)
        if kind == "land":
            break
        if kind in ("form", "reshape"):
            spec = getattr(item, kind)
            item = item.model_copy(update={kind: spec.model_copy(update={
                "without": sorted(set(spec.without) | set(out))})})
            later = later or spec.shape is not None
        new.append(item)
    if shape is None and not later:
        return None
    return _feasible_tf(cfg, list(steps[:k + 1]), new) if shape is not None else new


def _feasible_tf(cfg: FleetConfig, kept: list, new: list) -> list:
    """`new` with its first step (the inserted reshape) slow enough for the velocity limits:
    its t_f `control.predefined.tf_s`, or 5 % over the least t_f its slots' paths allow
    (`tf_feasibility`)."""
    from agents.assemble import mission_plan, velocity_limits
    from agents.control.limits import tf_feasibility

    plan = mission_plan(cfg, [*kept, *new])
    st, prev = plan.steps[len(kept)], plan.steps[len(kept) - 1]
    keep = [k for k in range(len(cfg.ids)) if k not in st.out]
    move = (st.end_point[None] - st.offsets)[keep] - (prev.end_point[None] - prev.offsets)[keep]
    f = tf_feasibility(move, st.tf_s, velocity_limits(cfg.control))
    if f.ok:
        return new
    spec = new[0].reshape
    return [ReshapeStep(reshape=spec.model_copy(update={"tf_s": 1.05 * f.min_tf_s})), *new[1:]]
