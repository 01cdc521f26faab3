"""In-process lockstep runner: plant physics, disturbances, sensors, EKF and a controller in
one loop, at fixed rates. The MAVLink runs reuse the same pieces across processes.

Timeline per control step (every ``control_every`` physics steps):
sensors release what was sampled ``latency`` ago → EKF step → controller step → the
command is held (zero-order) over the next ``control_every`` physics steps.

A pre-roll of ``PREROLL_S`` runs before t = 0 with the reference held at p_d(0) and no
disturbance, so the EKF is initialised and converged when the trajectory starts; the vehicle
starts at rest, level, rotors at hover speed, at p_d(0).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.airframe import allocator, motor_model, vehicle_model
from companion.control.base import Controller, ControlOutput
from companion.control.ndob import NdobController
from companion.control.pid import PidController
from companion.estimation.ekf import ekf_init, ekf_step
from companion.geometry import quat_to_euler_floats, wrap_pi
from companion.threads import single_threaded_blas
from companion.types import (
    AttitudeSample,
    PositionSample,
    StateEstimate,
    TrajectoryPoint,
)
from sitl_plant.logs import RunLog, lumped_disturbances, run_columns
from sitl_plant.metrics import RunMetrics, compute_metrics
from sitl_plant.physics import OutputValues, RigidBodyState
from sitl_plant.scenario import Scenario
from sitl_plant.sim import Simulation

PREROLL_S = 1.0
CONTROLLERS = ("ndob", "pid")


def build_controller(name: str, scenario: Scenario) -> Controller:
    """The named controller, configured from the scenario (same allocation for both)."""
    af = scenario.airframe
    veh = vehicle_model(af)
    alloc = allocator(af, scenario.actuators)
    dt = scenario.control_dt_s
    if name == "ndob":
        return NdobController(scenario.ndob, veh, alloc, motor_model(af, scenario.actuators), dt)
    if name == "pid":
        return PidController(scenario.pid, veh, alloc)
    raise ValueError(f"unknown controller {name!r}; choose from {', '.join(CONTROLLERS)}")


@dataclass(frozen=True)
class RunResult:
    controller: str
    log: RunLog
    metrics: RunMetrics


def truth_estimate(t_s: float, s: RigidBodyState) -> StateEstimate:
    """Ground truth as the controllers' StateEstimate (the estimator switched off)."""
    return StateEstimate(t_s, s.pos_ned_m, s.vel_ned_m_s, s.euler_rad, s.omega_frd_rad_s)


def _held(ref: TrajectoryPoint) -> TrajectoryPoint:
    z = np.zeros(3)
    return TrajectoryPoint(ref.pos_ned_m, z, z, z, ref.yaw_rad)


def run_inproc(
    scenario: Scenario,
    controller: str,
    *,
    seed: int | None = None,
    disturbance_scale: float = 1.0,
    csv_path: Path | None = None,
    progress: Callable[[float], None] | None = None,
    actuation_delay_steps: int = 0,
) -> RunResult:
    """Fly ``scenario`` with ``controller`` ("ndob" | "pid") in lockstep, in this process.

    ``actuation_delay_steps``: the command computed at a control step is applied that many
    control steps later (0: at once). 1 is what a controller on the far side of a MAVLink
    link gets in lockstep (its command reaches the autopilot's next cycle); the tuning uses
    it so that the gains keep a delay margin."""
    single_threaded_blas()
    if actuation_delay_steps < 0:
        raise ValueError(f"actuation_delay_steps = {actuation_delay_steps}: must be ≥ 0")
    wall0 = time.perf_counter()
    af = scenario.airframe
    ctrl = build_controller(controller, scenario)
    use_ekf = scenario.estimator_enabled
    traj = scenario.trajectory
    inv_j = (1.0 / af.inertia_kg_m2).tolist()
    m = af.mass_kg
    every = scenario.control_every
    dt_c = scenario.control_dt_s
    n_pre = round(PREROLL_S / scenario.physics_dt_s / every) * every
    n_total = n_pre + round(scenario.run.duration_s / scenario.physics_dt_s)
    sim = Simulation(scenario, seed=seed, disturbance_scale=disturbance_scale,
                     preroll_steps=n_pre)

    ref0 = traj.sample(0.0)
    cmd = sim.plant.hover_command()
    delayed = [cmd] * actuation_delay_steps  # commands computed but not yet applied
    log = RunLog(run_columns(af.n_rotors), (n_total - n_pre) // every + 2, csv_path)
    ekf_state = None
    last_att: AttitudeSample | None = None
    last_pos: PositionSample | None = None
    ctrl_state = None
    pending: list = []
    last_progress = -1.0
    try:
        while sim.step_index < n_total:
            t = sim.time_s
            estimate: StateEstimate | None
            if use_ekf:
                for s in pending:
                    if isinstance(s, AttitudeSample):
                        last_att = s
                    elif isinstance(s, PositionSample):
                        last_pos = s
                if ekf_state is None and last_att is not None and last_pos is not None:
                    ekf_state = ekf_init(scenario.ekf, last_att, last_pos)
                    pending = [s for s in pending if s.time_s > ekf_state.time_s]
                estimate = None
                if ekf_state is not None:
                    ekf_state, estimate = ekf_step(ekf_state, pending, t, scenario.ekf)
            else:
                estimate = truth_estimate(t, sim.state)
            if estimate is not None:
                ref = traj.sample(t) if t >= 0.0 else _held(ref0)
                if ctrl_state is None:
                    ctrl_state = ctrl.init(estimate)
                ctrl_state, out = ctrl.step(ctrl_state, estimate, ref, dt_c)
                if delayed:
                    delayed.append(out.command)
                    cmd = delayed.pop(0)
                else:
                    cmd = out.command
                if t >= -1e-12:
                    _log_row(log, t, sim.truth_values(), ref, estimate, out, sim.output_values(), m,
                             inv_j)
            if progress is not None and t >= 0 and t - last_progress >= 0.5:
                progress(t)
                last_progress = t
            # The command is held over the control interval; the sensors' releases go to
            # the EKF at the next control step.
            pending = sim.advance(cmd, every)
    finally:
        log.close()
    if progress is not None:
        progress(scenario.run.duration_s)
    wall = time.perf_counter() - wall0
    metrics = compute_metrics(log, scenario.metrics, controller, wall)
    return RunResult(controller, log, metrics)


def _log_row(
    log: RunLog,
    t: float,
    truth: tuple[list[float], list[float], tuple[float, ...]],
    ref: TrajectoryPoint,
    est: StateEstimate,
    out: ControlOutput,
    po: OutputValues | None,
    m: float,
    inv_j: list[float],
) -> None:
    """Append the row of control step ``t``; ``truth`` and ``po``: the simulation's
    :meth:`~Simulation.truth_values` and :meth:`~Simulation.output_values`."""
    # Python floats, not numpy on 3-vectors: a row is ~60 scalars and numpy's per-call
    # overhead would dominate (this runs every control step).
    y, w, ext = truth
    pos = y[0:3]
    q = y[6:10]
    euler = quat_to_euler_floats(*q)
    if po is not None:
        thrust, tau = po[0], po[1]
        dp_true, deta_true = lumped_disturbances(q, po, m, inv_j)
    else:
        thrust = out.command.wrench.thrust_n
        tau = out.command.wrench.torque_frd_nm.tolist()
        dp_true = deta_true = [0.0, 0.0, 0.0]
    sp = out.euler_sp_rad.tolist()
    ref_pos = ref.pos_ned_m.tolist()
    # written out, in sum()'s order (the same bits, without a generator per row)
    att_err = math.sqrt(wrap_pi(euler[0] - sp[0]) ** 2 + wrap_pi(euler[1] - sp[1]) ** 2
                        + wrap_pi(euler[2] - sp[2]) ** 2)
    pos_err = math.sqrt((pos[0] - ref_pos[0]) ** 2 + (pos[1] - ref_pos[1]) ** 2
                        + (pos[2] - ref_pos[2]) ** 2)
    log.append([
        t, *y[0:6], *euler, *y[10:13],
        *ref_pos, *ref.vel_ned_m_s.tolist(), *sp,
        *est.pos_ned_m.tolist(), *est.vel_ned_m_s.tolist(), *est.euler_rad.tolist(),
        out.requested.thrust_n, *out.requested.torque_frd_nm.tolist(),
        thrust, *tau, *w,
        *dp_true, *out.d_p_hat_m_s2.tolist(), *deta_true, *out.d_eta_hat_rad_s2.tolist(),
        *ext[15:18],
        pos_err, att_err,
    ])
