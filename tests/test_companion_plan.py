"""What the companion flies: flight-plan files, mission items → NED points → minimum-snap path,
and the flight log written as it goes."""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
import pytest

from companion.flightlog import COLUMNS, FlightLog, read_flight_log
from companion.flightplan import load_flight_plan
from companion.geo import PX4_SITL_HOME, MapProjection
from companion.mavlink.mission_client import (
    FRAME_GLOBAL_RELATIVE_ALT_INT,
    NAV_LAND,
    NAV_TAKEOFF,
    NAV_WAYPOINT,
    MissionWaypoint,
    mission_path,
)
from companion.params import ConfigError
from companion.trajectory import Helix
from companion.types import StateEstimate, TrajectoryPoint
from companion.waypoints import MinSnapTrajectory
from sitl_plant.scenario import SCENARIO_DIR, load_scenario

PROJ = MapProjection(PX4_SITL_HOME)


def _wp(seq: int, cmd: int, n: float, e: float, rel_alt: float, hold: float = 0.0,
        here: bool = False) -> MissionWaypoint:
    lat, lon = (math.nan, math.nan) if here else PROJ.reproject(n, e)
    return MissionWaypoint(seq, cmd, FRAME_GLOBAL_RELATIVE_ALT_INT, lat, lon, rel_alt, hold)


def test_scenario_file_is_a_flight_plan_with_the_same_trajectory_and_gains():
    sc = load_scenario("paper")
    plan = load_flight_plan(SCENARIO_DIR / "paper.toml")
    assert isinstance(plan.trajectory, Helix) and plan.trajectory == sc.trajectory
    assert plan.ndob == sc.ndob and plan.pid == sc.pid


@pytest.mark.parametrize("text, where", [
    ("[trajectory]\ntype = 'spiral'\n", "[trajectory].type"),
    ("[trajectory]\ntype = 'hover'\npos_ned_m = [0, 0]\n", "[trajectory].pos_ned_m"),
    ("[controller.ndob]\nk1 = -3.0\n", "k1"),
    ("[controller]\nndob = 3\n", "[controller.ndob]"),
    ("not toml = = =", "not valid TOML"),
])
def test_bad_flight_plans_name_the_file_and_field(tmp_path, text, where):
    p = tmp_path / "plan.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_flight_plan(p)
    assert str(p) in str(exc.value) and where in str(exc.value)


def test_mission_items_become_ned_points_from_takeoff_to_land():
    here = (0.3, -0.2, 0.0)
    items = [_wp(0, NAV_TAKEOFF, 0, 0, 4.0, here=True), _wp(1, NAV_WAYPOINT, 5.0, 2.0, 4.0, 1.0),
             _wp(2, NAV_WAYPOINT, 5.0, -3.0, 6.0), _wp(3, NAV_LAND, 0, 0, 0.0, here=True)]
    mp = mission_path(items, PROJ, here)
    assert mp.ends_with == NAV_LAND and mp.seqs == (0, 1, 2)
    assert np.allclose(mp.points_ned_m, [(0.3, -0.2, -4.0), (5.0, 2.0, -4.0),
                                         (5.0, -3.0, -6.0)], atol=1e-6)
    assert mp.hold_s == (0.0, 1.0, 0.0)
    traj = MinSnapTrajectory.through(np.array(mp.points_ned_m), max_speed_m_s=1.0,
                                     max_acc_m_s2=1.0, hold_s=np.array(mp.hold_s))
    for p, t in zip(mp.points_ned_m, traj.waypoint_times_s, strict=True):
        assert np.allclose(traj.sample(float(t)).pos_ned_m, p, atol=1e-9)
    assert traj.peak_speed_m_s <= 1.0 + 1e-6
    with pytest.raises(ValueError, match="at least 2"):
        mission_path(items[:1], PROJ, here)


def test_flight_log_reads_back_while_and_after_writing(tmp_path):
    path = tmp_path / "c.csv"
    log = FlightLog(path, ("connecting", "fly"), background=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the header alone: no rows, quietly
        phases, rows = read_flight_log(path)
    assert phases == ("connecting", "fly") and rows.shape == (0, len(COLUMNS))
    log.close()
    log = FlightLog(path, ("connecting", "fly"))
    z = np.zeros(3)
    ref = TrajectoryPoint(np.array([1.0, 2.0, -3.0]), z, z, z, 0.5)
    est = StateEstimate(0.0, np.array([1.1, 2.0, -3.0]), z, z, z)
    for k in range(5):
        log.step(k * 0.004, 1, k * 0.004, ref, est, None, 11.0, None, z, None)
    # still open: every row reaches the disk within moments (a background thread writes them)
    deadline = time.monotonic() + 2.0
    while True:
        phases, rows = read_flight_log(path)
        if rows.shape[0] == 5 or time.monotonic() > deadline:
            break
        time.sleep(0.01)
    assert phases == ("connecting", "fly") and rows.shape == (5, len(COLUMNS))
    log.close()
    assert rows[-1, COLUMNS.index("ref_pos_d_m")] == -3.0
    assert math.isnan(rows[0, COLUMNS.index("roll_sp_rad")])
