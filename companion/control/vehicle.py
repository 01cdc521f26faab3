"""The controllers' model of the vehicle: mass, inertia and thrust limits, nothing else.

The companion must not import ``sitl_plant``; the plant side builds a :class:`VehicleModel`
from its ``Airframe``::

    VehicleModel.from_numbers(af.mass_kg, af.inertia_kg_m2, af.max_thrust_n,
                              af.n_rotors * af.thrust_coeff_n_per_rad2_s2 * af.omega_min_rad_s**2,
                              source=af.name)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from companion.geometry import GRAVITY_M_S2
from companion.params import ConfigError


@dataclass(frozen=True, slots=True, eq=False)  # identity semantics: J is an array
class VehicleModel:
    """Rigid-body numbers the controllers need.

    ``inertia_kg_m2`` is the (3,) diagonal of J in FRD (stored as a read-only float64 copy);
    thrust is the collective force along −z_FRD, ``0 ≤ min_thrust_n < max_thrust_n`` (N).
    The scalar copies ``jx/jy/jz`` exist for the hot paths (numpy indexing costs ~100 ns each).
    """

    mass_kg: float
    inertia_kg_m2: np.ndarray  # (3,)
    max_thrust_n: float
    min_thrust_n: float = 0.0
    source: str = "<vehicle>"
    jx: float = field(init=False, repr=False, compare=False)
    jy: float = field(init=False, repr=False, compare=False)
    jz: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        src = self.source
        m = _finite(self.mass_kg, f"{src}: mass_kg")
        if not 0.01 <= m <= 1000.0:
            raise ConfigError(f"{src}: mass_kg = {m!r}: must be in [0.01, 1000] kg")
        try:
            j = np.array(self.inertia_kg_m2, dtype=float).reshape(3)
        except (TypeError, ValueError):
            raise ConfigError(
                f"{src}: inertia_kg_m2 must be 3 numbers (diagonal of J), "
                f"got {self.inertia_kg_m2!r}"
            ) from None
        for i, v in enumerate(j.tolist()):
            if not (math.isfinite(v) and 1e-7 <= v <= 1000.0):
                raise ConfigError(f"{src}: inertia_kg_m2[{i}] = {v!r}: must be in [1e-7, 1000] "
                                  "kg·m²")
        j.flags.writeable = False
        t_max = _finite(self.max_thrust_n, f"{src}: max_thrust_n")
        t_min = _finite(self.min_thrust_n, f"{src}: min_thrust_n")
        if not 0.0 <= t_min < t_max:
            raise ConfigError(f"{src}: need 0 ≤ min_thrust_n < max_thrust_n, got "
                              f"min_thrust_n = {t_min!r}, max_thrust_n = {t_max!r} N")
        if t_max <= m * GRAVITY_M_S2:
            raise ConfigError(f"{src}: max_thrust_n = {t_max!r} N cannot lift mass_kg = {m!r} "
                              f"(needs > {m * GRAVITY_M_S2:.3f} N)")
        set_ = object.__setattr__  # frozen dataclass: normalise the fields once, here
        set_(self, "mass_kg", m)
        set_(self, "inertia_kg_m2", j)
        set_(self, "max_thrust_n", t_max)
        set_(self, "min_thrust_n", t_min)
        jx, jy, jz = j.tolist()
        set_(self, "jx", jx)
        set_(self, "jy", jy)
        set_(self, "jz", jz)

    @classmethod
    def from_numbers(
        cls,
        mass_kg: float,
        inertia_kg_m2: Sequence[float] | np.ndarray,
        max_thrust_n: float,
        min_thrust_n: float = 0.0,
        source: str = "<vehicle>",
    ) -> VehicleModel:
        """Build and validate; bad numbers raise ConfigError naming ``source`` and the field."""
        return cls(mass_kg, np.asarray(inertia_kg_m2, dtype=float), max_thrust_n, min_thrust_n,
                   source)

    @property
    def hover_thrust_n(self) -> float:
        """m g (N)."""
        return self.mass_kg * GRAVITY_M_S2


def _finite(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(f"{where}: must be finite, got {value!r}")
    return v
