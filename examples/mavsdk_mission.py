#!/usr/bin/env python3
"""Fly a square mission around home with RTL after — MAVSDK (>= 4) script for PX4 SITL.

Uploads four waypoints (a 10 m square centred on home, 5 m above it), downloads the mission
back and compares it, arms, starts the mission from the ground, follows its progress to the
end and waits until the vehicle has returned, landed and disarmed.

    python examples/mavsdk_mission.py [--url udpin://0.0.0.0:14540]

Exits 0 on success, 1 on any failure.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.mission import MissionAsync, MissionError, MissionItem, MissionPlan
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync
from mavsdk.logging import log_subscribe

EARTH_RADIUS_M = 6378137.0
SQUARE_HALF_SIDE_M = 5.0
ALTITUDE_M = 5.0
SPEED_M_S = 4.0


def offset(lat_deg: float, lon_deg: float, north_m: float, east_m: float) -> tuple[float, float]:
    """Latitude/longitude (deg) of a point north_m/east_m from (lat_deg, lon_deg)."""
    dlat = math.degrees(north_m / EARTH_RADIUS_M)
    dlon = math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat_deg))))
    return lat_deg + dlat, lon_deg + dlon


def same(a: float, b: float, tol: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or abs(a - b) <= tol


def compare(uploaded: list[MissionItem], downloaded: list[MissionItem]) -> list[str]:
    """Differences between two missions in the fields this script sets."""
    if len(uploaded) != len(downloaded):
        return [f"{len(uploaded)} items uploaded, {len(downloaded)} downloaded"]
    errors = []
    for i, (up, down) in enumerate(zip(uploaded, downloaded, strict=True)):
        for field, tol in (("latitude_deg", 1.5e-7), ("longitude_deg", 1.5e-7),
                           ("relative_altitude_m", 1e-3), ("speed_m_s", 1e-3),
                           ("acceptance_radius_m", 1e-3), ("yaw_deg", 1e-3)):
            a, b = getattr(up, field), getattr(down, field)
            if not same(a, b, tol):
                errors.append(f"item {i}: {field} uploaded {a}, downloaded {b}")
        if up.is_fly_through != down.is_fly_through:
            errors.append(f"item {i}: is_fly_through {up.is_fly_through} vs "
                          f"{down.is_fly_through}")
    return errors


async def wait_healthy(telemetry: TelemetryAsync) -> None:
    async for health in telemetry.subscribe_health():
        if health.is_global_position_ok and health.is_home_position_ok:
            return


async def print_progress(mission: MissionAsync) -> None:
    async for progress in mission.subscribe_mission_progress():
        print(f"Mission progress: {progress.current}/{progress.total}")


async def print_flight_mode(telemetry: TelemetryAsync) -> None:
    previous = None
    async for mode in telemetry.subscribe_flight_mode():
        if mode != previous:
            print(f"Flight mode: {mode.name}")
            previous = mode


async def wait_until(check, timeout_s: float, what: str) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not await check():
        if loop.time() > deadline:
            raise TimeoutError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        await asyncio.sleep(0.2)


async def run(url: str) -> None:
    mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    tasks: list[asyncio.Task] = []
    try:
        await mavsdk.add_any_connection(url)
        print(f"Waiting for an autopilot on {url} ...")
        drone = await mavsdk.first_autopilot(timeout_s=30.0)
        if drone is None:
            raise TimeoutError("no autopilot found")
        action = ActionAsync(drone)
        mission = MissionAsync(drone)
        telemetry = TelemetryAsync(drone)

        print("Waiting for global position and home position ...")
        await asyncio.wait_for(wait_healthy(telemetry), timeout=60.0)
        home = await telemetry.home()
        print(f"Home at {home.latitude_deg:.7f}, {home.longitude_deg:.7f}, "
              f"{home.absolute_altitude_m:.1f} m AMSL")

        items = []
        for north_m, east_m in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
            lat, lon = offset(home.latitude_deg, home.longitude_deg,
                              north_m * SQUARE_HALF_SIDE_M, east_m * SQUARE_HALF_SIDE_M)
            items.append(MissionItem(
                latitude_deg=lat, longitude_deg=lon, relative_altitude_m=ALTITUDE_M,
                speed_m_s=SPEED_M_S, is_fly_through=False,
                camera_action=MissionItem.CameraAction.NONE, acceptance_radius_m=1.0,
                vehicle_action=MissionItem.VehicleAction.NONE))
        plan = MissionPlan(items)

        await mission.set_return_to_launch_after_mission(True)
        await action.set_return_to_launch_altitude(ALTITUDE_M)
        print(f"-- Uploading {len(items)} waypoints")
        await mission.upload_mission(plan)

        print("-- Downloading the mission back")
        downloaded = await mission.download_mission()
        errors = compare(items, downloaded.mission_items)
        if not await mission.get_return_to_launch_after_mission():
            errors.append("downloaded mission has no RTL at the end")
        if errors:
            raise RuntimeError("downloaded mission differs: " + "; ".join(errors))
        print("-- Downloaded mission matches")

        tasks.append(asyncio.create_task(print_progress(mission)))
        tasks.append(asyncio.create_task(print_flight_mode(telemetry)))

        print("-- Arming")
        await action.arm()
        print("-- Starting mission")
        await mission.start_mission()

        await wait_until(mission.is_mission_finished, 120.0, "the end of the mission")
        print("-- Mission finished, returning to launch")

        async def returning_or_landed() -> bool:
            mode = await telemetry.flight_mode()
            return mode in (FlightMode.RETURN_TO_LAUNCH, FlightMode.LAND) or \
                not await telemetry.armed()

        await wait_until(returning_or_landed, 10.0, "RTL")

        async def disarmed() -> bool:
            return not await telemetry.armed()

        await wait_until(disarmed, 120.0, "landing and disarm")
        pos = await telemetry.position()
        print(f"-- Landed and disarmed at {pos.latitude_deg:.7f}, {pos.longitude_deg:.7f}")
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        mavsdk.destroy()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default="udpin://0.0.0.0:14540", help="MAVSDK connection URL")
    parser.add_argument("--verbose", action="store_true", help="show MAVSDK's own log")
    args = parser.parse_args()
    if not args.verbose:
        log_subscribe(lambda level, msg, file, line: level < 2)  # keep warnings and errors
    try:
        asyncio.run(run(args.url))
    except (ActionError, MissionError, TimeoutError, RuntimeError) as exc:
        print(f"FAILED: {exc}", file=sys.stderr)
        return 1
    print("OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
