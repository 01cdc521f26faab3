"""The simulated world on one clock: physics, disturbances and sensors.

`Simulation` is what every run drives — the in-process runner (sitl_plant/runner.py) and the
`sitl-plant` process — so that both fly the same code path. It holds the explicit
`RigidBodyState` and advances it in fixed physics steps under a held actuator command; the
caller decides when to step (lockstep) or paces it against a clock (real time).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion.params import ParamGroup, param
from companion.types import ActuatorCommand, Measurement
from sitl_plant.physics import (
    ZERO_EXTERNAL_VALUES,
    ExternalInputs,
    OutputValues,
    Plant,
    PlantOutput,
    RigidBodyState,
)
from sitl_plant.scenario import Scenario
from sitl_plant.sensors import SensorSuite


@dataclass(frozen=True)
class SimSwitches(ParamGroup):
    """The scenario's disturbance switches, exposed as parameters of the plant."""

    wind: int = param("SIM_WIND_EN", 1, 0, 1, "", "wind model on (1) or off (0)", is_int=True)
    jet: int = param("SIM_JET_EN", 1, 0, 1, "", "water-jet reaction on (1) or off (0)",
                     is_int=True)
    paper: int = param("SIM_PAPER_EN", 1, 0, 1, "", "paper d_p/d_eta profile on (1) or off",
                       is_int=True)
    scale: float = param("SIM_DIST_SCALE", 1.0, 0.0, 10.0, "", "scales every disturbance")


class Simulation:
    """Physics + disturbances + sensors of a scenario, starting ``preroll_steps`` physics steps
    before t = 0 (disturbances act from t = ``scenario_start_s`` only, at their own time
    t − ``scenario_start_s``). Time is an integer step count times dt,
    so every run sees bit-identical sample times.

    The vehicle starts at rest, level, rotors at hover speed, at ``start_pos_ned_m`` (default:
    the trajectory's start) — or on the ground plane if ``ground_z_m`` is given and the start
    lies there.
    """

    def __init__(
        self,
        scenario: Scenario,
        *,
        seed: int | None = None,
        disturbance_scale: float = 1.0,
        preroll_steps: int = 0,
        start_pos_ned_m: np.ndarray | None = None,
        ground_z_m: float | None = None,
        scenario_start_s: float = 0.0,
    ) -> None:
        self.scenario = scenario
        self.seed = scenario.run.seed if seed is None else seed
        af = scenario.airframe
        self.plant = Plant(af, actuators=scenario.actuators, ground_z_m=ground_z_m)
        self.disturbance = scenario.disturbance(seed=self.seed, scale=disturbance_scale)
        self.sensors = SensorSuite(scenario.sensors, seed=np.random.SeedSequence([self.seed, 1]))
        self.dt_s = scenario.physics_dt_s
        self._i0 = int(preroll_steps)
        # The scenario's own clock (disturbance profiles, gusts, valve ramps) starts here: the
        # MAVLink runs take off first and start the experiment at this simulation time.
        self.scenario_start_s = float(scenario_start_s)
        self.step_index = 0
        ref0 = scenario.trajectory.sample(0.0)
        start = ref0.pos_ned_m if start_pos_ned_m is None else np.asarray(start_pos_ned_m, float)
        # The state lives as flat Python floats between steps; the RigidBodyState and the last
        # step's PlantOutput are built on first use (`state`, `output`): the sensors need
        # them at their sample times only, a fraction of the physics steps.
        self._state: RigidBodyState | None = RigidBodyState.hover(af, start, ref0.yaw_rad)
        self._y, self._w = self.plant.flatten(self._state)
        self._output: PlantOutput | None = None
        self._pending: tuple | None = None
        # External inputs of the last step as ExternalInputs.values(); `ext` builds the object.
        self._ext_values = ZERO_EXTERNAL_VALUES
        self._ext: ExternalInputs | None = ExternalInputs.zero()
        self._zero_checked = self.plant.check_external(ZERO_EXTERNAL_VALUES)
        self._scale = disturbance_scale
        self.switches = SimSwitches()
        # external_ahead: (first step, the model they came from, [(values, checked), ...])
        self._ext_ahead: tuple[int, object, list] | None = None

    def set_switches(self, switches: SimSwitches) -> None:
        """Apply the disturbance switches from now on (models rebuilt with the same seeds,
        so turning one back on resumes its own noise sequence)."""
        types = frozenset(k for k, on in (("wind", switches.wind), ("jet", switches.jet),
                                          ("paper", switches.paper)) if on)
        self.disturbance = self.scenario.disturbance(
            seed=self.seed, scale=self._scale * switches.scale, types=types)
        self.switches = switches

    @property
    def time_s(self) -> float:
        """Simulation time of the current state (an integer number of physics steps)."""
        return (self.step_index - self._i0) * self.dt_s

    @property
    def state(self) -> RigidBodyState:
        """The vehicle's ground-truth state now."""
        if self._state is None:
            self._state = self.plant.unflatten(self._y, self._w)
        return self._state

    def truth_values(self) -> tuple[list[float], list[float], tuple[float, ...]]:
        """The ground truth now as floats, without building :attr:`state` and :attr:`ext`:
        ``(y, w, ext_values)`` = p (3), v (3), q_wxyz (4), ω FRD (3); the rotor speeds (rad/s);
        the last step's external inputs as :meth:`ExternalInputs.values`. The per-step logs'
        path. Every step replaces these objects and never modifies them: a caller may keep
        them after the simulation moves on, and must not modify them either."""
        return self._y, self._w, self._ext_values

    def output_values(self) -> OutputValues | None:
        """:attr:`output` as :data:`~sitl_plant.physics.OutputValues` (None before the first
        step), without building it: the per-step logs' path (:meth:`Plant.log_values_of`)."""
        if self._pending is None:
            return None
        return self.plant.log_values_of(self._pending)

    def _kinematics(self) -> list[float]:
        return self._y  # (p, v, q, ω: the flat state's first 13 floats, never modified)

    def _sf(self) -> tuple[float, float, float]:
        assert self._pending is not None
        return self.plant.specific_force_of(self._pending)

    @property
    def ext(self) -> ExternalInputs:
        """The external inputs of the last step (zero before the first one)."""
        if self._ext is None:
            self._ext = ExternalInputs.from_values(self._ext_values)
        return self._ext

    @property
    def output(self) -> PlantOutput | None:
        """The plant's output at the current state (from the last step; None before it)."""
        if self._output is None and self._pending is not None:
            self._output = self.plant.output_of(self._pending)
        return self._output

    def step(self, cmd: ActuatorCommand) -> list[Measurement]:
        """Advance one physics step under ``cmd``; returns the sensor samples released by its
        end. A non-finite command raises ValueError and changes nothing."""
        return self._step(self.plant.check_command(cmd))

    def external_ahead(self, n_steps: int) -> None:
        """Compute the external inputs of the next ``n_steps`` physics steps now: they depend
        on time alone, so the lockstep plant makes them while its peer steps, and
        :meth:`advance` takes them from here (the same values: the same calls, made earlier;
        a change of the disturbance models in between, :meth:`set_switches`, discards them)."""
        i0 = self.step_index - self._i0
        self._ext_ahead = (i0, self.disturbance,
                           [self._external_now(i0 + j) for j in range(n_steps)])

    def _external(self, i: int) -> tuple[tuple[float, ...], tuple]:
        """The external input values of step ``i`` (counted from the end of the pre-roll)
        and their checked form for the plant (zero before the scenario starts)."""
        ahead = self._ext_ahead
        if ahead is not None and ahead[1] is self.disturbance:
            j = i - ahead[0]
            if 0 <= j < len(ahead[2]):
                return ahead[2][j]
        return self._external_now(i)

    def _external_now(self, i: int) -> tuple[tuple[float, ...], tuple]:
        ts = i * self.dt_s - self.scenario_start_s
        if ts < 0.0:
            return ZERO_EXTERNAL_VALUES, self._zero_checked
        d = self.disturbance
        sample_values = getattr(d, "sample_values", None)  # the models' scalar fast path
        values = sample_values(ts) if sample_values is not None else d.sample(ts).values()
        return values, self.plant.check_external(values)

    def _step(self, checked_cmd: tuple) -> list[Measurement]:
        i = self.step_index - self._i0
        values, checked_ext = self._external(i)
        self._y, self._w, self._pending = self.plant.flat_step(self._y, self._w, checked_cmd,
                                                               checked_ext, self.dt_s)
        self._state = self._output = self._ext = None
        self._ext_values = values
        self.step_index += 1
        return self.sensors.poll_flat((i + 1) * self.dt_s, self._kinematics, self._sf)

    def advance(self, cmd: ActuatorCommand, n_steps: int) -> list[Measurement]:
        """``n_steps`` physics steps under the held ``cmd``; the samples released meanwhile.

        Steps after which the sensors take no sample run together in one call of the
        compiled kernel (:meth:`Plant.flat_steps`), the sensors polled after the last: the
        same steps and samples, without the interpreter's cost per step."""
        checked = self.plant.check_command(cmd)  # once: the command is held
        released: list[Measurement] = []
        k = 0
        while k < n_steps:
            m = self._quiet_steps(n_steps - k)
            if m > 1:
                done = self._batch(checked, m)
                k += done
                if done == m:  # the batch's last step made too: the sensors' turn
                    released.extend(self.sensors.poll_flat(
                        (self.step_index - self._i0) * self.dt_s, self._kinematics, self._sf))
                    continue
            released.extend(self._step(checked))
            k += 1
        return released

    def _quiet_steps(self, most: int) -> int:
        """How many of the next ``most`` steps end before the sensors' next sample, plus one
        (the batch's last step, after which they are polled: what was released meanwhile
        comes then, in the same order)."""
        nxt = self.sensors.next_sample_s
        i = self.step_index - self._i0
        dt = self.dt_s
        m = 1
        while m < most and (i + m) * dt < nxt:  # step i + m - 1 ends at (i + m) dt
            m += 1
        return m

    def _batch(self, checked: tuple, m: int) -> int:
        """Make up to ``m`` steps in one kernel call (the sensors polled by the caller after
        the last); returns the number made: fewer at a step that is not free flight, which
        :meth:`_step` makes then."""
        i0 = self.step_index - self._i0
        exts = [self._external(i0 + j) for j in range(m)]
        y, w, pending, done = self.plant.flat_steps(self._y, self._w, checked,
                                                    [e[1] for e in exts], self.dt_s)
        if done:
            self._y, self._w = y, w
            self._pending = pending  # (None after an early stop: _step comes next)
            self._state = self._output = self._ext = None
            self._ext_values = exts[done - 1][0]
            self.step_index += done
        return done
