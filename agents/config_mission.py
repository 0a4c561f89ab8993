"""The fleet file's `mission:` list: what the formation does after it forms (docs/missions.md).

Each item is a one-key mapping, one step, flown in order from the formation's start t0:

- ``form``: the consensus of the virtual agents with the agents' offsets (or `shape` /
  `offsets`), pinned to a point (`at_enu_m`; default: the consensus point of the configured
  starts), reached in `tf_s` (the predefined time; default `control.predefined.tf_s`).
- ``move``: the formation's reference point through waypoints (`through_enu_m`), each leg from
  rest to rest, at most `speed_m_s` or in `leg_s` seconds per leg.
- ``hold``: the formation holds `s` seconds.
- ``reshape``: new offsets (`shape` or `offsets`) about the current point, reached in `tf_s`.
- ``land``: the mission's end (the fleet lands); only last.

Absent, the mission is today's single ``form``. The validation names YAML paths
(``mission[2].reshape.tf_s``); the checks that need the whole fleet are `agents.checks`'.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BeforeValidator, Discriminator, Field, Tag, model_validator

from agents.config_base import PositiveFloat, Vec3, _Strict

SHAPES = ("line", "ring", "grid")


class ShapeSpec(_Strict):
    """A generated set of offsets: `kind` with neighbouring slots `spacing_m` apart, in the
    order of `agents:` (line along `axis_enu`, horizontal ring or grid), at the altitude of the
    formation's point. The offsets are v_i = −slot_i (the slot is the point less v_i)."""

    kind: Literal["line", "ring", "grid"]
    spacing_m: PositiveFloat = 1.5
    axis_enu: Vec3 = (1.0, 0.0, 0.0)  # a line's direction (made unit)

    @model_validator(mode="after")
    def _axis(self):
        if not any(abs(x) > 0.0 for x in self.axis_enu):
            raise ValueError("axis_enu must not be zero")
        return self


class _Shaped(_Strict):
    shape: ShapeSpec | None = None
    offsets: dict[int, Vec3] | None = None  # agent id -> v_i, every agent of the fleet
    # agents left out from this step on (lost ones: the ground's reassignment of the slots,
    # `reassign_slots`): a shape is made for the others; their slots are not checked
    without: list[int] = Field(default_factory=list, max_length=512)

    @model_validator(mode="after")
    def _one(self):
        if self.shape is not None and self.offsets is not None:
            raise ValueError("give shape or offsets, not both")
        return self


class FormSpec(_Shaped):
    tf_s: PositiveFloat | None = None
    at_enu_m: Vec3 | None = None


class MoveSpec(_Strict):
    through_enu_m: list[Vec3] = Field(min_length=1)
    speed_m_s: PositiveFloat | None = None  # the highest speed of each leg
    leg_s: list[PositiveFloat] | None = None  # or each leg's duration

    @model_validator(mode="after")
    def _timed(self):
        if (self.speed_m_s is None) == (self.leg_s is None):
            raise ValueError("give speed_m_s or leg_s (one duration per waypoint)")
        if self.leg_s is not None and len(self.leg_s) != len(self.through_enu_m):
            raise ValueError(f"leg_s has {len(self.leg_s)} durations for "
                             f"{len(self.through_enu_m)} waypoints")
        return self


class HoldSpec(_Strict):
    s: PositiveFloat


class ReshapeSpec(_Shaped):
    tf_s: PositiveFloat

    @model_validator(mode="after")
    def _given(self):
        if self.shape is None and self.offsets is None:
            raise ValueError("reshape needs shape or offsets")
        return self


class LandSpec(_Strict):
    pass


def _empty(v):
    return {} if v is None else v  # `- form:` / `- land:` with nothing under them


class FormStep(_Strict):
    form: Annotated[FormSpec, BeforeValidator(_empty)] = FormSpec()


class MoveStep(_Strict):
    move: MoveSpec


class HoldStep(_Strict):
    hold: HoldSpec


class ReshapeStep(_Strict):
    reshape: ReshapeSpec


class LandStep(_Strict):
    land: Annotated[LandSpec, BeforeValidator(_empty)] = LandSpec()


STEP_KINDS = ("form", "move", "hold", "reshape", "land")


def _step_kind(v) -> str | None:
    """A step's tag (its one key), so that an error names only that step's problems; the
    tags read `step:KIND` and are left out of the YAML paths (`agents.config._loc_to_path`)."""
    if isinstance(v, dict):
        keys = list(v)
        return f"step:{keys[0]}" if len(keys) == 1 and keys[0] in STEP_KINDS else None
    for k in STEP_KINDS:
        if hasattr(v, k):
            return f"step:{k}"
    return None


MissionStep = Annotated[
    Annotated[FormStep, Tag("step:form")] | Annotated[MoveStep, Tag("step:move")] |
    Annotated[HoldStep, Tag("step:hold")] | Annotated[ReshapeStep, Tag("step:reshape")] |
    Annotated[LandStep, Tag("step:land")],
    Discriminator(_step_kind, custom_error_type="mission_step",
                  custom_error_message="a step is one of form:, move:, hold:, reshape:, land: "
                                       "(a mapping of one key)")]
AgentLoss = Literal["land", "continue"]
