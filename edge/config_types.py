"""The building blocks of every config table: the `Section` base and the value types.

A module of its own, importing nothing of the project, so that the sensor drivers'
config models (drivers/*_config.py) can build on it while `edge.config` builds the
`[sensors]` union from them without an import cycle.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

PositiveFloat = Annotated[float, Field(gt=0)]
NonNegativeFloat = Annotated[float, Field(ge=0)]
#: the floats that may be infinite: a margin or a ratio whose `inf` means "no such rule"
NonNegativeOrInf = Annotated[float, Field(ge=0, allow_inf_nan=True)]
AtLeastOneOrInf = Annotated[float, Field(ge=1, allow_inf_nan=True)]
Fraction = Annotated[float, Field(ge=0, le=1)]
#: a stereo pair's left-to-right baseline in metres (the sim pairs' and the layouts' range)
StereoBaseline = Annotated[float, Field(ge=0.1, le=0.5)]
Vector3 = tuple[float, float, float]
Matrix4 = tuple[
    tuple[float, float, float, float],
    tuple[float, float, float, float],
    tuple[float, float, float, float],
    tuple[float, float, float, float],
]


class Section(BaseModel):
    """A config table: unknown keys are errors, and every float (alone, in a range, vector
    or matrix) must be finite, because an infinite timeout or a NaN bound silently turns
    off the check that uses it; a field whose `inf` means something says so by its type
    (NonNegativeOrInf, AtLeastOneOrInf)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
