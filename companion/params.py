"""Parameters declared once: name, unit, default and bounds, as PX4's parameter YAML.

A parameter group is a frozen dataclass whose fields are declared with :func:`param`. The same
declaration serves three readers: scenario/airframe TOML files (keys are field names), the
MAVLink parameter protocol (keys are the ``name`` strings, at most 16 characters) and the docs.
Construction always validates, so no object exists with an out-of-range value::

    @dataclass(frozen=True)
    class Gains(ParamGroup):
        k1: float = param("NDOB_K1", 3.0, 0.1, 50.0, "1/s", "position error gain")
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Self


class ConfigError(ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range.

    The message names the source (file), the field and the allowed range.
    """


@dataclass(frozen=True, slots=True)
class ParamSpec:
    """One declared parameter."""

    name: str  # MAVLink-style id, ≤ 16 chars
    default: float
    min: float
    max: float
    unit: str
    description: str
    is_int: bool = False
    field: str = ""  # python attribute name, filled in by specs()

    def check(self, value: Any, where: str) -> float | int:
        """Return ``value`` coerced to the declared type, or raise ConfigError naming ``where``."""
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if self.is_int and float(value) != int(value):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        v = float(value)
        if not math.isfinite(v):
            raise ConfigError(f"{where}: must be finite, got {value!r}")
        if not (self.min <= v <= self.max):
            raise ConfigError(
                f"{where} = {value!r}: must be in [{self.min:g}, {self.max:g}] {self.unit}".rstrip()
            )
        return int(v) if self.is_int else v


def param(
    name: str,
    default: float,
    min: float,  # noqa: A002 - mirrors PX4's YAML keys
    max: float,  # noqa: A002
    unit: str,
    description: str,
    *,
    is_int: bool = False,
) -> Any:
    """Declare a dataclass field as a bounded parameter (see module docstring)."""
    if len(name) > 16:
        raise ValueError(f"parameter name {name!r} is longer than 16 characters")
    spec = ParamSpec(name, default, min, max, unit, description, is_int)
    return dataclasses.field(default=int(default) if is_int else float(default),
                             metadata={"param": spec})


class ParamGroup:
    """Mixin for frozen dataclasses of :func:`param` fields: validation and loading."""

    def __post_init__(self) -> None:
        for spec in specs(type(self)):
            spec.check(getattr(self, spec.field), f"{type(self).__name__}.{spec.field}")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], source: str = "<mapping>") -> Self:
        """Build from ``{field_name: value}``; unknown keys and bad values raise ConfigError."""
        by_field = {s.field: s for s in specs(cls)}
        unknown = sorted(set(values) - set(by_field))
        if unknown:
            raise ConfigError(
                f"{source}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(by_field)}"
            )
        kwargs = {k: by_field[k].check(v, f"{source}: {k}") for k, v in values.items()}
        return cls(**kwargs)

    def with_param(self, name: str, value: float) -> Self:
        """Copy with the parameter called ``name`` (MAVLink id) set; raises ConfigError."""
        for spec in specs(type(self)):
            if spec.name == name:
                return dataclasses.replace(self, **{spec.field: spec.check(value, name)})
        raise ConfigError(f"unknown parameter {name!r}")

    def as_params(self) -> dict[str, float | int]:
        """``{MAVLink id: value}`` for every declared parameter."""
        return {s.name: getattr(self, s.field) for s in specs(type(self))}


@functools.cache  # classes are immutable declarations: the answer never changes
def specs(cls: type) -> tuple[ParamSpec, ...]:
    """The declared parameters of a ParamGroup dataclass, in field order."""
    out = []
    for f in dataclasses.fields(cls):
        spec = f.metadata.get("param")
        if spec is not None:
            out.append(dataclasses.replace(spec, field=f.name))
    return tuple(out)
