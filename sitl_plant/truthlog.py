"""Ground truth of a MAVLink run, one CSV row per control step, written as it goes.

The in-process runner logs truth, reference and estimate in one row (sitl_plant/logs.py);
across processes the plant writes the truth (this file) and the companion its reference and
estimate (companion/flightlog.py), both on the autopilot's clock, and ``sitl-flight`` joins
them on ``t_s`` into the same run-log columns.
"""

from __future__ import annotations

import numpy as np

from companion.geometry import quat_to_euler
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


def lumped_disturbances(sim: Simulation) -> tuple[np.ndarray, np.ndarray]:
    """(d_p NED m/s², d_η FRD rad/s²) as the observers define them: everything but the rotors
    and gravity, from the last physics step's output (zeros before the first step)."""
    po = sim.output
    if po is None:
        return np.zeros(3), np.zeros(3)
    af = sim.plant.airframe
    s = sim.state
    dp = s.rotation @ (po.specific_force_frd_m_s2 + np.array([0.0, 0.0, po.thrust_n
                                                               / af.mass_kg]))
    deta = po.ang_accel_frd_rad_s2 - po.torque_frd_nm / af.inertia_kg_m2
    return dp, deta


def truth_row(t_s: float, sim: Simulation,
              q_sp_wxyz: tuple[float, float, float, float] | None = None) -> list[float]:
    """The values of :func:`truth_columns` for the simulation's current state;
    ``q_sp_wxyz``: the autopilot's attitude setpoint (NaN when None)."""
    s, po = sim.state, sim.output
    dp, deta = lumped_disturbances(sim)
    thrust = po.thrust_n if po is not None else float("nan")
    tau = po.torque_frd_nm if po is not None else (float("nan"),) * 3
    return [t_s, *s.pos_ned_m, *s.vel_ned_m_s, *s.euler_rad, *s.omega_frd_rad_s, thrust, *tau,
            *s.rotor_omega_rad_s, *dp, *deta, *sim.ext.wind_ned_m_s,
            *(quat_to_euler(np.array(q_sp_wxyz)) if q_sp_wxyz is not None else _NAN3)]
