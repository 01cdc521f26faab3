"""A simple battery for the emulated autopilot: charge counting, voltage and a rotor-power load.

Load: electrical power ``P = P_hover (T / T_hover)^1.5 + P_idle`` while armed (momentum theory:
induced power grows with thrust^1.5), ``P_idle`` alone while disarmed. Pack voltage from the
state of charge ``s`` (linear open-circuit curve between BAT1_V_EMPTY and BAT1_V_CHARGED per
cell) minus the internal-resistance drop: ``V = V_oc − I R`` with ``I = P / V``, i.e.
``V = (V_oc + √(V_oc² − 4 P R)) / 2``. Charge: ``ds/dt = −I / (3.6 C_mAh)``. With the default
160 W at hover and BAT1_CAPACITY 5000 mAh a 4S pack (≈ 15.5 V) lasts ≈ 28 min in hover.

Reported "remaining" is the state of charge (coulomb counting, as PX4 does with a known
capacity). BAT1_CAPACITY ≤ 0 (unknown) disables the drain: the pack stays full.
Warning levels follow PX4: 0 none, 1 low (< BAT_LOW_THR), 2 critical (< BAT_CRIT_THR),
3 emergency (< BAT_EMERGEN_THR).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.frozen import builder
from companion.params import ParamGroup, param
from sitl_plant.autopilot.params import AutopilotParams

LEVEL_NONE = 0
LEVEL_LOW = 1
LEVEL_CRITICAL = 2
LEVEL_EMERGENCY = 3


@dataclass(frozen=True)
class BatteryModel(ParamGroup):
    """Load and resistance of the simulated pack (names marked *ours* do not exist in PX4)."""

    hover_power_w: float = param("SIM_BAT_P_HOVER", 160.0, 1.0, 100000.0, "W",
                                 "ours: electrical power at hover thrust")
    idle_power_w: float = param("SIM_BAT_P_IDLE", 3.0, 0.0, 1000.0, "W",
                                "ours: avionics power, always drawn")
    r_internal_ohm: float = param("BAT1_R_INTERNAL", 0.02, 0.0, 0.5, "Ohm",
                                  "pack internal resistance (PX4: −1 = estimate; ours fixed)")


@dataclass(frozen=True, slots=True)
class BatteryState:
    """State of charge ``soc`` (0..1), consumed charge (mAh), and the last voltage/current."""

    soc: float = 1.0
    consumed_mah: float = 0.0
    voltage_v: float = math.nan
    current_a: float = 0.0


_battery_state = builder(BatteryState)  # every control step, without the frozen __init__


def open_circuit_voltage(soc: float, params: AutopilotParams) -> float:
    """Pack open-circuit voltage (V) at state of charge ``soc``."""
    s = min(max(soc, 0.0), 1.0)
    v_cell = params.bat_v_empty_v + s * (params.bat_v_charged_v - params.bat_v_empty_v)
    return params.bat_n_cells * v_cell


def battery_step(state: BatteryState, power_w: float, dt_s: float, params: AutopilotParams,
                 model: BatteryModel) -> BatteryState:
    """Drain ``power_w`` (W, electrical) for ``dt_s`` (s)."""
    v_oc = open_circuit_voltage(state.soc, params)
    r = model.r_internal_ohm
    disc = v_oc * v_oc - 4.0 * power_w * r
    v = 0.5 * (v_oc + math.sqrt(disc)) if disc > 0.0 else 0.5 * v_oc  # past max power: sag
    i = power_w / v if v > 0.0 else 0.0
    cap = params.bat_capacity_mah
    if cap <= 0.0:
        return _battery_state(state.soc, state.consumed_mah + i * dt_s / 3.6, v, i)
    used = i * dt_s / 3.6  # mAh
    return _battery_state(max(0.0, state.soc - used / cap), state.consumed_mah + used, v, i)


def load_power_w(thrust_n: float, hover_thrust_n: float, armed: bool,
                 model: BatteryModel) -> float:
    """Electrical power (W) drawn at collective thrust ``thrust_n`` (module docstring)."""
    if not armed:
        return model.idle_power_w
    r = max(thrust_n, 0.0) / hover_thrust_n
    return model.hover_power_w * r * math.sqrt(r) + model.idle_power_w


def warning_level(soc: float, params: AutopilotParams) -> int:
    """0 none, 1 low, 2 critical, 3 emergency (PX4's thresholds on the remaining fraction)."""
    if soc < params.bat_emergen_thr:
        return LEVEL_EMERGENCY
    if soc < params.bat_crit_thr:
        return LEVEL_CRITICAL
    if soc < params.bat_low_thr:
        return LEVEL_LOW
    return LEVEL_NONE
