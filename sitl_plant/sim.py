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
from sitl_plant.physics import ExternalInputs, Plant, PlantOutput, RigidBodyState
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
    before t = 0 (disturbances act from t = 0 only). Time is an integer step count times dt,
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
    ) -> None:
        self.scenario = scenario
        self.seed = scenario.run.seed if seed is None else seed
        af = scenario.airframe
        self.plant = Plant(af, actuators=scenario.actuators, ground_z_m=ground_z_m)
        self.disturbance = scenario.disturbance(seed=self.seed, scale=disturbance_scale)
        self.sensors = SensorSuite(scenario.sensors, seed=np.random.SeedSequence([self.seed, 1]))
        self.dt_s = scenario.physics_dt_s
        self._i0 = int(preroll_steps)
        self.step_index = 0
        ref0 = scenario.trajectory.sample(0.0)
        start = ref0.pos_ned_m if start_pos_ned_m is None else np.asarray(start_pos_ned_m, float)
        self.state: RigidBodyState = RigidBodyState.hover(af, start, ref0.yaw_rad)
        self.output: PlantOutput | None = None
        self.ext: ExternalInputs = ExternalInputs.zero()
        self._zero = ExternalInputs.zero()
        self._scale = disturbance_scale
        self.switches = SimSwitches()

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

    def step(self, cmd: ActuatorCommand) -> list[Measurement]:
        """Advance one physics step under ``cmd``; returns the sensor samples released by its
        end. A non-finite command raises ValueError and changes nothing."""
        t = self.time_s
        ext = self.disturbance.sample(t) if t >= 0.0 else self._zero
        state, out = self.plant.step(self.state, cmd, ext, self.dt_s)
        self.state, self.output, self.ext = state, out, ext
        self.step_index += 1
        return self.sensors.poll(self.time_s, state, out)

    def advance(self, cmd: ActuatorCommand, n_steps: int) -> list[Measurement]:
        """``n_steps`` physics steps under the held ``cmd``; the samples released meanwhile."""
        released: list[Measurement] = []
        for _ in range(n_steps):
            released.extend(self.step(cmd))
        return released
