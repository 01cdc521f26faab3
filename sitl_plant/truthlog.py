"""Ground truth of a MAVLink run, one CSV row per control step, written as it goes.

The in-process runner logs truth, reference and estimate in one row (sitl_plant/logs.py);
across processes the plant writes the truth (this file) and the companion its reference and
estimate (companion/flightlog.py), both on the autopilot's clock, and ``sitl-flight`` joins
them on ``t_s`` into the same run-log columns.
"""

from __future__ import annotations

from companion.airframe import Airframe
from companion.geometry import quat_to_euler_floats
from sitl_plant.logs import lumped_disturbances
from sitl_plant.physics import OutputValues
from sitl_plant.sim import Simulation

_AX = ("n", "e", "d")
_BODY = ("x", "y", "z")
_NAN3 = (float("nan"),) * 3


def truth_columns(n_rotors: int) -> tuple[str, ...]:
    return ("t_s", *(f"pos_{a}_m" for a in _AX), *(f"vel_{a}_m_s" for a in _AX),
            "roll_rad", "pitch_rad", "yaw_rad", "p_rad_s", "q_rad_s", "r_rad_s",
            "thrust_n", *(f"tau_{a}_nm" for a in _BODY),
            *(f"rotor{i}_rad_s" for i in range(n_rotors)),
            *(f"dp_true_{a}_m_s2" for a in _AX), *(f"deta_true_{a}_rad_s2" for a in _BODY),
            *(f"wind_{a}_m_s" for a in _AX),
            "ap_roll_sp_rad", "ap_pitch_sp_rad", "ap_yaw_sp_rad")


def truth_row(t_s: float, sim: Simulation,
              q_sp_wxyz: tuple[float, float, float, float] | None = None) -> list[float]:
    """The values of :func:`truth_columns` for the simulation's current state;
    ``q_sp_wxyz``: the autopilot's attitude setpoint (NaN when None)."""
    return truth_row_of(t_s, sim.truth_values(), sim.output_values(), q_sp_wxyz,
                        sim.plant.airframe)


def truth_row_of(t_s: float, truth: tuple[list[float], list[float], tuple[float, ...]],
                 po: OutputValues | None, q_sp_wxyz: tuple[float, float, float, float] | None,
                 af: Airframe) -> list[float]:
    """:func:`truth_row` of a simulation's :meth:`~Simulation.truth_values` and
    :meth:`~Simulation.output_values` (None before the first physics step), taken at
    ``t_s`` (immutable: the row can be formatted after the simulation moved on)."""
    y, w, ext = truth
    if po is None:  # before the first physics step
        thrust, tau, dp, deta = float("nan"), _NAN3, [0.0] * 3, [0.0] * 3
    else:
        thrust, tau = po[0], po[1]
        dp, deta = lumped_disturbances(y[6:10], po, af.mass_kg,
                                       (1.0 / af.inertia_kg_m2).tolist())
    return [t_s, *y[0:6], *quat_to_euler_floats(*y[6:10]), *y[10:13], thrust, *tau,
            *w, *dp, *deta, *ext[15:18],
            *(quat_to_euler_floats(*map(float, q_sp_wxyz)) if q_sp_wxyz is not None
              else _NAN3)]
