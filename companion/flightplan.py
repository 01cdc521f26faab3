"""Flight-plan files for the companion: a TOML file's ``[trajectory]`` and
``[controller.ndob]`` / ``[controller.pid]`` tables.

A `sitl_plant` scenario file is such a file (its other tables — disturbances, sensors — are
the plant's and ignored here), so the companion flies a scenario's path with its gains without
depending on the simulator. Errors raise ConfigError naming the file, the table and field.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.control.ndob import NdobGains
from companion.control.pid import PidGains
from companion.params import ConfigError
from companion.trajectory import Trajectory, trajectory_from_table


@dataclass(frozen=True, slots=True)
class FlightPlan:
    trajectory: Trajectory | None  # None: the file has no [trajectory]
    ndob: NdobGains
    pid: PidGains
    source: str


def _read(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"flight plan {str(path)!r} not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def load_flight_plan(path: Path | str) -> FlightPlan:
    """Read ``path`` whole or raise ConfigError (nothing half-read)."""
    path = Path(path)
    d = _read(path)
    src = str(path)
    traj_t = d.get("trajectory")
    if traj_t is not None and not isinstance(traj_t, dict):
        raise ConfigError(f"{src}: [trajectory] must be a table")
    ctrl = d.get("controller", {})
    if not isinstance(ctrl, dict):
        raise ConfigError(f"{src}: [controller] must be a table")
    tables = {}
    for name in ("ndob", "pid"):
        t = ctrl.get(name, {})
        if not isinstance(t, dict):
            raise ConfigError(f"{src}: [controller.{name}] must be a table")
        tables[name] = t
    return FlightPlan(
        trajectory=None if traj_t is None else trajectory_from_table(traj_t, src),
        ndob=NdobGains.from_mapping(tables["ndob"], f"{src}: [controller.ndob]"),
        pid=PidGains.from_mapping(tables["pid"], f"{src}: [controller.pid]"),
        source=src,
    )
