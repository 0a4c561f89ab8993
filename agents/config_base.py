"""The fleet file's shared pieces: strict numbers and the strict, frozen base model."""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, Strict

# numbers: finite (allow_inf_nan=False on the models), and strict, so `yes` is not 1.0
Real = Annotated[float, Strict()]
PositiveFloat = Annotated[float, Strict(), Field(gt=0)]
PositiveInt = Annotated[int, Strict(), Field(gt=0)]
Vec3 = tuple[Real, Real, Real]
Vec2 = tuple[Real, Real]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
