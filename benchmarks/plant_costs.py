#!/usr/bin/env python3
"""Per-call cost of the simulation side of an in-process run (issue 5), median and p99 in µs.

    .venv/bin/python benchmarks/plant_costs.py [--n 4000]

The plant side only — plant physics step (free flight and standing on the ground),
disturbance sample, sensor poll, one whole ``Simulation.step`` (the three plus glue),
``Simulation.advance`` per physics step (what the runner calls: the command checked once,
state and output built only when read) and the runner's per-control-step log row — timed
call by call on inputs recorded from a real `paper` run flown on truth with the NDOB
controller (controller and EKF costs are in benchmarks/step_costs.py). The last line
scales the medians by the call counts of a 20 s `paper` run. The machine is shared and
noisy: compare medians within one run.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from companion.types import ActuatorCommand
from sitl_plant.logs import RunLog, run_columns
from sitl_plant.physics import ExternalInputs, Plant, RigidBodyState
from sitl_plant.runner import _log_row, build_controller, truth_estimate
from sitl_plant.scenario import load_scenario
from sitl_plant.sensors import SensorSuite
from sitl_plant.sim import Simulation


def timed(fn, n: int) -> tuple[float, float]:
    for i in range(min(n, 500)):  # warm-up (CPU clock, caches)
        fn(i)
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter_ns()
        fn(i)
        out[i] = time.perf_counter_ns() - t0
    out /= 1e3
    return float(np.median(out)), float(np.percentile(out, 99))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=4000)
    n = ap.parse_args().n
    sc = load_scenario("paper")
    dt = sc.physics_dt_s
    sim = Simulation(sc)
    ctrl = build_controller("ndob", sc)
    st = ctrl.init(truth_estimate(0.0, sim.state))
    states: list[RigidBodyState] = []
    cmds: list[ActuatorCommand] = []
    exts: list[ExternalInputs] = []
    rows = []
    cmd = None
    for i in range(n):
        t = sim.time_s
        if i % sc.control_every == 0:
            est = truth_estimate(t, sim.state)
            ref = sc.trajectory.sample(t)
            st, out = ctrl.step(st, est, ref, sc.control_dt_s)
            cmd = out.command
            rows.append((t, sim.truth_values(), ref, est, out, sim.output_values()))
        states.append(sim.state)
        cmds.append(cmd)
        exts.append(sim.disturbance.sample(t))
        sim.step(cmd)

    res: dict[str, tuple[float, float]] = {}
    plant = sim.plant
    res["plant step, free flight (RK4, rotors, drag)"] = timed(
        lambda i: plant.step(states[i], cmds[i], exts[i], dt), n)
    ground = Plant(sc.airframe, sc.actuators, ground_z_m=0.0)
    s_g = RigidBodyState.hover(sc.airframe, [0.0, 0.0, 0.0])
    idle = ground.hover_command()
    idle = ActuatorCommand(0.6 * idle.rotor_omega_rad_s, idle.wrench)
    res["plant step, resting on the ground"] = timed(
        lambda i: ground.step(s_g, idle, exts[i], dt), n)
    dist = sim.disturbance
    res["disturbance sample (paper profile)"] = timed(lambda i: dist.sample(i * dt), n)
    outs = [plant.step(states[i], cmds[i], exts[i], dt)[1] for i in range(n)]
    sensors = SensorSuite(sc.sensors, seed=1)
    res["sensor poll (all three sensors, per physics step)"] = timed(
        lambda i: sensors.poll((i + 1) * dt, states[i], outs[i]), n)
    sim2 = Simulation(sc)
    res["Simulation.step (plant + disturbance + sensors + glue)"] = timed(
        lambda i: sim2.step(cmds[i]), n)
    sim3 = Simulation(sc)
    every = sc.control_every
    med, p99 = timed(lambda i: sim3.advance(cmds[(i * every) % n], every), n // every)
    res["Simulation.advance, per physics step (the runner's path)"] = (med / every, p99 / every)
    m = sc.airframe.mass_kg
    inv_j = 1.0 / sc.airframe.inertia_kg_m2
    log = RunLog(run_columns(sc.airframe.n_rotors), len(rows) + 600)
    rows_ok = [r for r in rows if r[5] is not None]
    res["runner log row (per control step)"] = timed(
        lambda i: _log_row(log, *rows_ok[i % len(rows_ok)], m, inv_j), len(rows_ok) // 2)

    print(f"{'call':<58}{'median µs':>10}{'p99 µs':>10}")
    for name, (med, p99) in res.items():
        print(f"{name:<58}{med:>10.1f}{p99:>10.1f}")
    n_phys = round((sc.run.duration_s + 1.0) / dt)
    n_ctrl = n_phys // sc.control_every
    sim_s = res["Simulation.advance, per physics step (the runner's path)"][0] * n_phys * 1e-6
    log_s = res["runner log row (per control step)"][0] * n_ctrl * 1e-6
    print(f"per 20 s paper run (+1 s pre-roll): {n_phys} physics steps -> {sim_s:.3f} s, "
          f"{n_ctrl} log rows -> {log_s:.3f} s")


if __name__ == "__main__":
    main()
