#!/usr/bin/env python3
"""Anchor the plant's speed against RotorPy (issue 5): 10 s of hover at 1 kHz, same run.

    .venv/bin/pip install -e '.[bench]'        # RotorPy
    .venv/bin/python benchmarks/rotorpy_anchor.py [--seconds 10]

RotorPy's ``Multirotor.step`` (its shipped default: scipy ``solve_ivp`` RK45 per step,
rotor first-order lag, aerodynamics on; Hummingbird quadrotor parameters, rotor-speed
commands) against our ``Plant.step`` (classic RK4, eight rotors with lag, drag; the
``octo_x`` airframe) and the flat-state ``Plant.flat_step`` that ``Simulation`` uses. Both
hover with the hover rotor speed held. Prints steps per wall second of each, and ours over
theirs. Times are CPU seconds (``time.process_time``): the machine is shared.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from floors import report

from companion.airframe import load_airframe
from sitl_plant.physics import ExternalInputs, Plant, RigidBodyState


def rotorpy_hover(n: int, dt: float) -> tuple[float, float]:
    """(CPU s for n steps, final |position drift| m) of RotorPy's Multirotor hovering."""
    from rotorpy.vehicles.hummingbird_params import quad_params
    from rotorpy.vehicles.multirotor import Multirotor

    w_hover = float(np.sqrt(quad_params["mass"] * 9.81 / (4 * quad_params["k_eta"])))
    state = {"x": np.zeros(3), "v": np.zeros(3), "q": np.array([0.0, 0.0, 0.0, 1.0]),
             "w": np.zeros(3), "wind": np.zeros(3), "rotor_speeds": np.full(4, w_hover)}
    vehicle = Multirotor(quad_params, initial_state=state, control_abstraction="cmd_motor_speeds")
    control = {"cmd_motor_speeds": np.full(4, w_hover)}
    t0 = time.process_time()
    for _ in range(n):
        state = vehicle.step(state, control, dt)
    return time.process_time() - t0, float(np.linalg.norm(state["x"]))


def ours_hover(n: int, dt: float, flat: bool) -> tuple[float, float]:
    """(CPU s for n steps, final |position drift| m) of our plant hovering (octo_x)."""
    af = load_airframe("octo_x")
    plant = Plant(af, "rotors")
    s = RigidBodyState.hover(af, [0.0, 0.0, -10.0])
    cmd = plant.hover_command()
    ext = ExternalInputs.zero()
    t0 = time.process_time()
    if flat:
        y, w = plant.flatten(s)
        checked_cmd = plant.check_command(cmd)
        for _ in range(n):
            y, w, _pending = plant.flat_step(y, w, checked_cmd, plant.check_external(
                ext.values()), dt)
        s = plant.unflatten(y, w)
    else:
        for _ in range(n):
            s, _out = plant.step(s, cmd, ext, dt)
    return time.process_time() - t0, float(np.linalg.norm(s.pos_ned_m - [0.0, 0.0, -10.0]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    dt = 1e-3
    n = round(args.seconds / dt)
    ours_hover(500, dt, flat=False)  # warm-up
    try:
        t_theirs, drift_theirs = rotorpy_hover(n, dt)
    except ImportError as exc:
        raise SystemExit(f"rotorpy is not installed ({exc}): pip install -e '.[bench]'") from exc
    t_ours, drift_ours = ours_hover(n, dt, flat=False)
    t_flat, drift_flat = ours_hover(n, dt, flat=True)
    print(f"{args.seconds:g} s of hover at 1 kHz ({n} steps), CPU time:")
    rows = [("RotorPy Multirotor.step (RK45, 4 rotors, aero)", t_theirs, drift_theirs),
            ("our Plant.step (RK4, 8 rotors, drag, output)", t_ours, drift_ours),
            ("our Plant.flat_step (what Simulation runs)", t_flat, drift_flat)]
    for name, t, drift in rows:
        print(f"  {name:<50} {n / t:>9.0f} steps/s  {t / n * 1e6:7.1f} µs/step  "
              f"drift {drift:.1e} m")
    print(f"ratio ours/RotorPy: Plant.step {t_theirs / t_ours:.1f}x, "
          f"flat_step {t_theirs / t_flat:.1f}x")
    rate = f"RotorPy {n / t_theirs:.0f} steps/s"
    report("rotorpy_ratio", t_theirs / t_ours, "Plant.step", rate)
    report("rotorpy_ratio", t_theirs / t_flat, "flat_step (what Simulation runs)", rate)


if __name__ == "__main__":
    main()
