"""A mission uploaded with MAVSDK, flown by the companion in OFFBOARD (motor mode, NDOB) through
the minimum-snap path, with the cleaning scenario's water jet, wind and gust on; every process
real (sitl-plant in lockstep with the companion, mavlink-bridge between them)."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mavsdk")

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan  # noqa: E402
from mavsdk.logging import log_subscribe  # noqa: E402
from netutil import start_logged  # noqa: E402

from companion.flightlog import read_csv_rows, read_flight_log  # noqa: E402
from companion.geo import PX4_SITL_HOME, MapProjection  # noqa: E402
from sitl_plant.flight import free_udp_ports  # noqa: E402
from sitl_plant.scenario import SCENARIO_DIR  # noqa: E402

BIN = Path(sys.executable).parent
START_S = 20.0  # the mission and the scenario's disturbances start together
# a cleaning pattern in front of an insulator string: up, across, down, back (NED, m)
WAYPOINTS_NED = [(0.0, 0.0, -3.0), (1.5, 0.0, -3.0), (1.5, 0.0, -4.5), (0.0, 0.0, -4.5),
                 (0.0, 1.0, -4.0)]




async def _upload(port: int) -> None:
    log_subscribe(lambda *a: True)  # MAVSDK's console chatter off
    proj = MapProjection(PX4_SITL_HOME)
    async with Mavsdk(Configuration.create_with_component_type(
            ComponentType.GROUND_STATION)) as mav:
        await mav.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await mav.first_autopilot(timeout_s=30.0)
        assert system is not None, "MAVSDK did not find the plant"
        items = []
        for n, e, d in WAYPOINTS_NED:
            lat, lon = proj.reproject(n, e)
            items.append(MissionItem(latitude_deg=lat, longitude_deg=lon,
                                     relative_altitude_m=-d, is_fly_through=False,
                                     acceptance_radius_m=0.1))
        mission = MissionAsync(system)
        await mission.set_return_to_launch_after_mission(False)
        await mission.upload_mission(MissionPlan(items))


def test_mavsdk_mission_flown_by_the_companion_within_10_cm(tmp_path):
    p_onb, p_comp, p_gcs, p_api = free_udp_ports(4)
    scen = str(SCENARIO_DIR / "cleaning.toml")
    plant = start_logged([str(BIN / "sitl-plant"), "--scenario", scen, "--lockstep",
                    "--lockstep-peer", "1:191", "--scenario-start", f"{START_S:g}",
                    "--onboard", f"udpout://127.0.0.1:{p_onb}",
                    "--gcs", f"udpout://127.0.0.1:{p_gcs}", "--api",
                    f"udpout://127.0.0.1:{p_api}", "--truth", str(tmp_path / "truth.csv")],
                   tmp_path / "plant.log")
    bridge = start_logged([str(BIN / "mavlink-bridge"), "--autopilot", f"udpin://127.0.0.1:{p_onb}",
                     "--endpoint", f"companion=udpin://127.0.0.1:{p_comp}"],
                    tmp_path / "bridge.log")
    comp = None
    try:
        # time stands still in the plant until the companion joins: MAVSDK uploads meanwhile
        asyncio.run(_upload(p_api))
        comp = start_logged([str(BIN / "companion"), "--connect", f"udpout://127.0.0.1:{p_comp}",
                       "--trajectory", "mission", "--gains", scen, "--start-at", f"{START_S:g}",
                       "--lockstep", "--log", str(tmp_path / "companion.csv")],
                      tmp_path / "companion.log")
        code = comp.wait(timeout=400)
        text = (tmp_path / "companion.log").read_text()
        assert code == 0, text[-2000:]
        assert "mission of 5 item(s) downloaded, 5 point(s) to fly" in text
    finally:
        for p in (comp, bridge, plant):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGINT)
        for p in (comp, bridge, plant):
            if p is not None:
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()
    _, cols, truth = read_csv_rows(tmp_path / "truth.csv")
    c = {k: i for i, k in enumerate(cols)}
    phases, log = read_flight_log(tmp_path / "companion.csv")
    fly = log[log[:, 1] == phases.index("fly")]
    t0, t1 = fly[0, 0], fly[-1, 0]
    assert abs(t0 - START_S) < 0.01  # the path started on time, with the disturbances
    during = truth[(truth[:, 0] >= t0) & (truth[:, 0] <= t1)]
    pos = during[:, [c["pos_n_m"], c["pos_e_m"], c["pos_d_m"]]]
    # the wind blew while the mission was flown (the jet's valve is open 5–15 s into it)
    assert np.abs(during[:, c["wind_e_m_s"]]).max() > 2.0
    closest = [float(np.min(np.linalg.norm(pos - np.array(wp), axis=1))) for wp in WAYPOINTS_NED]
    print("\nclosest approach to each waypoint (m):", " ".join(f"{c:.3f}" for c in closest))
    for wp, c in zip(WAYPOINTS_NED, closest, strict=True):
        assert c < 0.1, (wp, c)
