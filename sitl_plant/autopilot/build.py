"""Assemble the emulated autopilot of a scenario: core, parameter table, mission store."""

from __future__ import annotations

from typing import Any

from companion.control.pid import PidGains
from sitl_plant.autopilot.core import Autopilot
from sitl_plant.autopilot.geo import GeoPoint
from sitl_plant.autopilot.mission import MissionServer
from sitl_plant.autopilot.params import ParamServer, ParamTable
from sitl_plant.scenario import Scenario
from sitl_plant.sim import SimSwitches


def build_autopilot(scenario: Scenario, home: GeoPoint, system_id: int = 1, *,
                    gains: PidGains | None = None
                    ) -> tuple[Autopilot, Any, ParamServer, MissionServer]:
    """The autopilot core (home = the local origin), its power-on state, and the protocol
    servers over its parameters (plus the simulation's switches) and missions. ``gains``:
    the cascade's (default PX4's)."""
    ap = Autopilot.from_scenario(scenario, origin=home, gains=gains)
    table = ParamTable((*ap.param_groups(), SimSwitches()))
    params = ParamServer(table, sysid=system_id, compid=1)
    missions = MissionServer(sysid=system_id, compid=1)
    return ap, ap.init(0.0), params, missions
