"""Scenario files (TOML): vehicle, trajectory, disturbances, sensors, estimator, gains, rates.

A scenario is loaded whole or not at all: every error raises ConfigError naming the file, the
table and field, and the allowed values. Shipped scenarios live in ``sitl_plant/scenarios``
and are found by name (``paper``); anything else is a path.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion.airframe import Airframe, load_airframe
from companion.control.ndob import NdobGains
from companion.control.pid import PidGains
from companion.estimation.ekf import EkfConfig
from companion.params import ConfigError, ParamGroup, param
from companion.trajectory import Trajectory, trajectory_from_table
from sitl_plant.disturbances import Disturbance, build_disturbance
from sitl_plant.sensors import SensorConfig, sensor_config_from_dict

SCENARIO_DIR = Path(__file__).parent / "scenarios"


@dataclass(frozen=True)
class RunConfig(ParamGroup):
    duration_s: float = param("SIM_DURATION", 20.0, 0.1, 7200.0, "s", "simulated duration")
    seed: int = param("SIM_SEED", 1, 0, 2**31 - 1, "", "random seed", is_int=True)
    physics_hz: float = param("SIM_PHYS_HZ", 1000.0, 500.0, 20000.0, "Hz", "physics rate")
    control_hz: float = param("SIM_CTRL_HZ", 250.0, 20.0, 2000.0, "Hz", "control rate")


@dataclass(frozen=True)
class MetricsConfig(ParamGroup):
    """Definitions behind the Table-3 figures (printed with the table)."""

    window_start_s: float = param("MET_WIN_START", 2.0, 0.0, 3600.0, "s",
                                  "steady-state window starts (initial transient excluded)")
    step_time_s: float = param("MET_STEP_T", 5.0, 0.0, 3600.0, "s", "time of the step")
    step_exclude_s: float = param("MET_STEP_EXCL", 1.0, 0.0, 60.0, "s",
                                  "window after the step excluded from steady state")
    recovery_band_m: float = param("MET_REC_BAND", 0.05, 0.001, 10.0, "m",
                                   "recovered once the error stays inside this band")


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    source: str
    run: RunConfig
    airframe: Airframe
    actuators: str  # "rotors" | "ideal"
    trajectory: Trajectory
    disturbance_tables: tuple[dict[str, Any], ...]
    sensors: SensorConfig
    estimator_enabled: bool
    ekf: EkfConfig
    ndob: NdobGains
    pid: PidGains
    metrics: MetricsConfig
    raw: dict[str, Any] = field(repr=False, compare=False, default_factory=dict)

    @property
    def physics_dt_s(self) -> float:
        return 1.0 / self.run.physics_hz

    @property
    def control_every(self) -> int:
        """Physics steps per control step."""
        return round(self.run.physics_hz / self.run.control_hz)

    @property
    def control_dt_s(self) -> float:
        return self.control_every * self.physics_dt_s

    def disturbance(self, seed: int | None = None, scale: float = 1.0,
                    types: frozenset[str] | None = None) -> Disturbance:
        """Build the disturbance models for ``seed`` (default: the scenario's); ``types``
        keeps only tables of those types (each model keeps its own seed either way)."""
        tables = [dict(t) for t in self.disturbance_tables]
        if types is not None:
            # A disabled model is scaled to zero rather than dropped, so the others keep
            # the random streams they would have had (seeds follow the table index).
            for t in tables:
                if t.get("type") not in types:
                    t["scale"] = 0.0
        if scale != 1.0:
            for t in tables:
                t["scale"] = float(t.get("scale", 1.0)) * scale
        return build_disturbance(
            tables, seed=self.run.seed if seed is None else seed,
            duration_s=self.run.duration_s, source=self.source,
        )


_TOP = {"scenario", "vehicle", "trajectory", "disturbance", "sensors", "estimator",
        "controller", "metrics"}


def _table(d: dict[str, Any], key: str, source: str) -> dict[str, Any]:
    v = d.get(key, {})
    if not isinstance(v, dict):
        raise ConfigError(f"{source}: [{key}] must be a table")
    return v


def scenario_from_dict(d: dict[str, Any], source: str) -> Scenario:
    unknown = set(d) - _TOP
    if unknown:
        raise ConfigError(f"{source}: unknown table(s) {sorted(unknown)}; allowed: {sorted(_TOP)}")
    sc = dict(_table(d, "scenario", source))
    name = str(sc.pop("name", Path(source).stem))
    description = str(sc.pop("description", ""))
    run = RunConfig.from_mapping(sc, f"{source}: [scenario]")
    ratio = run.physics_hz / run.control_hz
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ConfigError(f"{source}: [scenario].physics_hz ({run.physics_hz:g}) must be an "
                          f"integer multiple of control_hz ({run.control_hz:g})")
    veh = dict(_table(d, "vehicle", source))
    actuators = veh.pop("actuators", "rotors")
    if actuators not in ("rotors", "ideal"):
        raise ConfigError(f"{source}: [vehicle].actuators = {actuators!r}: must be "
                          "\"rotors\" or \"ideal\"")
    airframe_name = veh.pop("airframe", "octo_x")
    if veh:
        raise ConfigError(f"{source}: [vehicle]: unknown key(s) {sorted(veh)}")
    airframe_path = Path(airframe_name)
    if airframe_path.suffix and not airframe_path.is_absolute():
        airframe_path = Path(source).parent / airframe_path
    try:
        airframe = load_airframe(airframe_path if airframe_path.suffix else airframe_name)
    except ConfigError as exc:
        raise ConfigError(f"{source}: [vehicle].airframe: {exc}") from None
    dist = d.get("disturbance", [])
    if not isinstance(dist, list) or not all(isinstance(x, dict) for x in dist):
        raise ConfigError(f"{source}: disturbances must be given as [[disturbance]] tables")
    est = dict(_table(d, "estimator", source))
    enabled = est.pop("enabled", True)
    if not isinstance(enabled, bool):
        raise ConfigError(f"{source}: [estimator].enabled must be true or false")
    ctrl = _table(d, "controller", source)
    unknown_ctrl = set(ctrl) - {"ndob", "pid"}
    if unknown_ctrl:
        raise ConfigError(f"{source}: [controller]: unknown controller(s) {sorted(unknown_ctrl)}")
    scenario = Scenario(
        name=name,
        description=description,
        source=source,
        run=run,
        airframe=airframe,
        actuators=actuators,
        trajectory=trajectory_from_table(_table(d, "trajectory", source), source),
        disturbance_tables=tuple(dist),
        sensors=sensor_config_from_dict(_table(d, "sensors", source), f"{source}: [sensors]"),
        estimator_enabled=enabled,
        ekf=EkfConfig.from_mapping(est, f"{source}: [estimator]"),
        ndob=NdobGains.from_mapping(_table(ctrl, "ndob", source), f"{source}: [controller.ndob]"),
        pid=PidGains.from_mapping(_table(ctrl, "pid", source), f"{source}: [controller.pid]"),
        metrics=MetricsConfig.from_mapping(_table(d, "metrics", source), f"{source}: [metrics]"),
        raw=d,
    )
    scenario.disturbance()  # build once now so a bad [[disturbance]] fails at load time
    return scenario


def shipped_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a shipped scenario by name or a TOML file by path."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = SCENARIO_DIR / f"{name_or_path}.toml"
        if not path.exists():
            raise ConfigError(f"scenario {str(name_or_path)!r} not found; shipped: "
                              f"{', '.join(shipped_scenarios())} (or give a .toml path)")
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"scenario file {str(path)!r} not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return scenario_from_dict(data, str(path))
