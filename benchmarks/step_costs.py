#!/usr/bin/env python3
"""Per-step cost of the hot paths (issue 5, benchmark 1), median and p99 in µs, one run.

    .venv/bin/python benchmarks/step_costs.py [--n 5000]

Each function is timed call by call with time.perf_counter_ns on states taken from a real
`paper` run (so branches are the ones flown); the first 10 % of calls are discarded as
warm-up. The machine is shared and noisy: compare medians within one run, not across runs.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from floors import report

from companion.control.ndob import position_init, position_step, thrust_vector_to_attitude
from companion.control.pid import PidState, pid_cascade_step
from companion.estimation.ekf import ekf_step
from companion.geometry import euler_to_quat, euler_to_rotation
from sitl_plant.runner import build_controller, truth_estimate
from sitl_plant.scenario import load_scenario
from sitl_plant.sim import Simulation


def timed(fn, n: int) -> tuple[float, float]:
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter_ns()
        fn(i)
        out[i] = time.perf_counter_ns() - t0
    out = out[n // 10:] / 1e3
    return float(np.median(out)), float(np.percentile(out, 99))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5000)
    n = ap.parse_args().n
    sc = load_scenario("paper")
    sim = Simulation(sc)
    # A short closed-loop run on truth to collect realistic inputs.
    ctrl = build_controller("ndob", sc)
    st = ctrl.init(truth_estimate(0.0, sim.state))
    states, refs, ests, cmds, exts, samples = [], [], [], [], [], []
    pending: list = []
    from companion.estimation.ekf import ekf_init
    from companion.types import AttitudeSample, PositionSample

    att = pos = None
    first = None  # index of the control step at which the EKF can start
    for i in range(n):
        t = sim.time_s
        est = truth_estimate(t, sim.state)
        ref = sc.trajectory.sample(t)
        ests.append(est)
        refs.append(ref)
        st, out = ctrl.step(st, est, ref, sc.control_dt_s)
        states.append(sim.state)
        cmds.append(out.command)
        exts.append(sim.disturbance.sample(t))
        samples.append(pending)
        for m in pending:
            if isinstance(m, AttitudeSample):
                att = m
            elif isinstance(m, PositionSample):
                pos = m
        if first is None and att is not None and pos is not None:
            first = i + 1
            ekf0 = ekf_init(sc.ekf, att, pos)
        pending = sim.advance(out.command, sc.control_every)

    results = {}
    nd = build_controller("ndob", sc)
    nd_st = nd.init(ests[0])
    holder = {"s": nd_st}

    def ndob_step(i: int) -> None:
        holder["s"], _ = nd.step(holder["s"], ests[i], refs[i], sc.control_dt_s)

    results["NDOB cascade step (both loops, attitude extraction, allocation)"] = timed(
        ndob_step, n)
    pid = build_controller("pid", sc)
    holder["p"] = pid.init(ests[0])

    def pid_step(i: int) -> None:
        holder["p"], _ = pid.step(holder["p"], ests[i], refs[i], sc.control_dt_s)

    results["PID cascade step (with allocation)"] = timed(pid_step, n)
    # Attitude mode (what companion.process runs when the autopilot gets attitude setpoints):
    # the NDOB position loop and Step 2, or the PID cascade without allocation.
    g, veh, dt = sc.ndob, nd.vehicle, sc.control_dt_s
    holder["a"], holder["f"] = position_init(g, ests[0], veh), veh.hover_thrust_n

    def ndob_att_step(i: int) -> None:
        u_applied = holder["f"] * euler_to_rotation(ests[i].euler_rad)[:, 2]
        holder["a"], out = position_step(holder["a"], ests[i], refs[i], u_applied, dt, g, veh)
        holder["f"], euler_d = thrust_vector_to_attitude(out.u_ned_n, refs[i].yaw_rad)
        euler_to_quat(euler_d)

    results["NDOB attitude mode (position_step + Step 2 + quaternion)"] = timed(
        ndob_att_step, n)
    holder["q"] = PidState()

    def pid_att_step(i: int) -> None:
        holder["q"], _ = pid_cascade_step(holder["q"], ests[i], refs[i], dt, pid.gains,
                                          pid.vehicle)

    results["PID attitude mode (pid_cascade_step)"] = timed(pid_att_step, n)
    # EKF: replay the recorded sample stream in order from where it could start.
    holder["e"] = ekf0
    m_ekf = n - first

    def ekf_call(i: int) -> None:
        j = first + i
        holder["e"], _ = ekf_step(holder["e"], samples[j], ests[j].time_s, sc.ekf)

    results["EKF step (predict + updates of one control interval)"] = timed(ekf_call, m_ekf)
    plant = sim.plant

    def plant_step(i: int) -> None:
        plant.step(states[i], cmds[i], exts[i], sc.physics_dt_s)

    results["plant physics step (RK4, rotors, drag)"] = timed(plant_step, n)
    dist = sim.disturbance

    def dist_step(i: int) -> None:
        dist.sample(i * sc.physics_dt_s)

    results["disturbance sample (paper profile)"] = timed(dist_step, n)
    print(f"{'step':<66}{'median µs':>10}{'p99 µs':>10}")
    for name, (med, p99) in results.items():
        print(f"{name:<66}{med:>10.1f}{p99:>10.1f}")
    report("ndob_step_us",
           results["NDOB cascade step (both loops, attitude extraction, allocation)"][0])
    report("ekf_step_us", results["EKF step (predict + updates of one control interval)"][0])


if __name__ == "__main__":
    main()
