"""What every flight controller of the companion returns, whatever its law.

A controller is an immutable object holding its configuration, with two pure methods
(python-control's ``updfcn`` shape)::

    state = ctrl.init(estimate)
    state, out = ctrl.step(state, estimate, reference, dt_s)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from companion.types import ActuatorCommand, StateEstimate, TrajectoryPoint, WrenchCommand


@dataclass(frozen=True, slots=True)
class ControlOutput:
    """One control step's result (all vectors float64)."""

    command: ActuatorCommand  # rotor speeds after allocation, and the wrench they produce
    requested: WrenchCommand  # what the law asked for before allocation limits
    euler_sp_rad: np.ndarray  # (3,) attitude setpoint from the position loop
    d_p_hat_m_s2: np.ndarray  # (3,) translational disturbance estimate, NED specific force
    d_eta_hat_rad_s2: np.ndarray  # (3,) rotational disturbance estimate, FRD angular accel.


class Controller(Protocol):
    name: str

    def init(self, estimate: StateEstimate) -> Any: ...

    def step(
        self, state: Any, estimate: StateEstimate, reference: TrajectoryPoint, dt_s: float
    ) -> tuple[Any, ControlOutput]: ...


def require_finite(name: str, *arrays: Any) -> None:
    """Raise ValueError if any value is NaN/Inf: bad input must never reach an actuator."""
    for a in arrays:
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: non-finite input {a!r}")
