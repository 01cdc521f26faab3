#!/usr/bin/env python3
"""Offboard control — position, velocity and attitude setpoints (MAVSDK >= 4, PX4 SITL).

Arms, takes off, starts offboard mode with NED position setpoints that fly a 5 m square,
then flies north with a velocity setpoint, tilts briefly with an attitude setpoint (roll
10 deg at hover thrust), holds position, stops offboard and lands.

    python examples/mavsdk_offboard.py [--url udpin://0.0.0.0:14540]

Exits 0 on success, 1 on any failure.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.offboard import (
    Attitude,
    OffboardAsync,
    OffboardError,
    PositionNedYaw,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.param import ParamAsync, ParamError
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync
from mavsdk.logging import log_subscribe

SIDE_M = 5.0
CLIMB_M = 2.0          # the square is flown this much above the take-off altitude
TOLERANCE_M = 0.5


async def wait_until(check, timeout_s: float, what: str) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not await check():
        if loop.time() > deadline:
            raise TimeoutError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        await asyncio.sleep(0.1)


async def wait_healthy(telemetry: TelemetryAsync) -> None:
    async for health in telemetry.subscribe_health():
        if health.is_global_position_ok and health.is_home_position_ok:
            return


async def run(url: str) -> None:
    mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        await mavsdk.add_any_connection(url)
        print(f"Waiting for an autopilot on {url} ...")
        drone = await mavsdk.first_autopilot(timeout_s=30.0)
        if drone is None:
            raise TimeoutError("no autopilot found")
        action = ActionAsync(drone)
        offboard = OffboardAsync(drone)
        telemetry = TelemetryAsync(drone)
        param = ParamAsync(drone)

        await asyncio.wait_for(wait_healthy(telemetry), timeout=60.0)
        try:
            hover_thrust = await param.get_param_float("MPC_THR_HOVER")
        except ParamError:
            hover_thrust = 0.5
        takeoff_alt_m = await action.get_takeoff_altitude()

        print("-- Arming")
        await action.arm()
        print("-- Taking off")
        await action.takeoff()

        async def high_enough() -> bool:
            return (await telemetry.position()).relative_altitude_m > takeoff_alt_m - 0.3

        await wait_until(high_enough, 30.0, "take-off altitude")
        await asyncio.sleep(1.0)

        start = (await telemetry.position_velocity_ned()).position
        n0, e0, d0 = start.north_m, start.east_m, start.down_m - CLIMB_M

        print("-- Setting the initial setpoint and starting offboard")
        await offboard.set_position_ned(PositionNedYaw(start.north_m, start.east_m,
                                                       start.down_m, 0.0))
        await offboard.start()

        async def in_offboard() -> bool:
            return await telemetry.flight_mode() == FlightMode.OFFBOARD

        await wait_until(in_offboard, 5.0, "flight mode OFFBOARD")

        for dn, de in ((SIDE_M, 0.0), (SIDE_M, SIDE_M), (0.0, SIDE_M), (0.0, 0.0)):
            target = (n0 + dn, e0 + de, d0)
            print(f"-- Position setpoint N {target[0]:.1f} E {target[1]:.1f} D {target[2]:.1f}")
            await offboard.set_position_ned(PositionNedYaw(*target, 0.0))

            async def arrived(target=target) -> bool:
                p = (await telemetry.position_velocity_ned()).position
                return math.dist((p.north_m, p.east_m, p.down_m), target) < TOLERANCE_M

            await wait_until(arrived, 20.0, f"arrival at {target}")

        print("-- Velocity setpoint: 2 m/s north for 2 s")
        await offboard.set_velocity_ned(VelocityNedYaw(2.0, 0.0, 0.0, 0.0))
        await asyncio.sleep(2.0)
        vn = (await telemetry.position_velocity_ned()).velocity.north_m_s
        print(f"   north velocity {vn:.2f} m/s")
        if vn < 1.0:
            raise RuntimeError(f"velocity setpoint not followed: v_north {vn:.2f} m/s")
        await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await asyncio.sleep(2.0)

        print(f"-- Attitude setpoint: roll 10 deg, thrust {hover_thrust:.2f}, for 1 s")
        await offboard.set_attitude(Attitude(10.0, 0.0, 0.0, hover_thrust))
        await asyncio.sleep(1.0)
        roll_deg = (await telemetry.attitude_euler()).roll_deg
        print(f"   roll {roll_deg:.1f} deg")
        await offboard.set_attitude(Attitude(0.0, 0.0, 0.0, hover_thrust))
        await asyncio.sleep(0.5)
        if roll_deg < 5.0:
            raise RuntimeError(f"attitude setpoint not followed: roll {roll_deg:.1f} deg")

        here = (await telemetry.position_velocity_ned()).position
        await offboard.set_position_ned(PositionNedYaw(here.north_m, here.east_m, d0, 0.0))
        await asyncio.sleep(2.0)

        print("-- Stopping offboard")
        await offboard.stop()
        print("-- Landing")
        await action.land()

        async def disarmed() -> bool:
            return not await telemetry.armed()

        await wait_until(disarmed, 60.0, "landing and disarm")
        print("-- Landed and disarmed")
    finally:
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
    except (ActionError, OffboardError, TimeoutError, RuntimeError) as exc:
        print(f"FAILED: {exc}", file=sys.stderr)
        return 1
    print("OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
