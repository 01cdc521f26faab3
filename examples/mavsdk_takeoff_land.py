#!/usr/bin/env python3
"""Take off, hover, land — a MAVSDK (>= 4, native binding) script written for PX4 SITL.

Works unchanged against PX4 SITL and against `sitl-plant`:

    sitl-plant &                       # or: make px4_sitl gz_x500
    python examples/mavsdk_takeoff_land.py [--url udpin://0.0.0.0:14540]

Exits 0 when the vehicle has taken off, hovered, landed and disarmed; 1 otherwise.
"""

from __future__ import annotations

import argparse
import asyncio
import sys

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.telemetry import LandedState, TelemetryAsync
from mavsdk.logging import log_subscribe


async def wait_until(check, timeout_s: float, what: str, period_s: float = 0.1) -> None:
    """Poll `check()` (async, returns bool) until true; raise TimeoutError after timeout_s."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not await check():
        if loop.time() > deadline:
            raise TimeoutError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        await asyncio.sleep(period_s)


async def wait_healthy(telemetry: TelemetryAsync) -> None:
    async for health in telemetry.subscribe_health():
        if health.is_global_position_ok and health.is_home_position_ok:
            return


async def run(url: str, hover_s: float) -> None:
    mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        await mavsdk.add_any_connection(url)
        print(f"Waiting for an autopilot on {url} ...")
        drone = await mavsdk.first_autopilot(timeout_s=30.0)
        if drone is None:
            raise TimeoutError("no autopilot found")
        action = ActionAsync(drone)
        telemetry = TelemetryAsync(drone)

        print("Waiting for global position and home position ...")
        await asyncio.wait_for(wait_healthy(telemetry), timeout=60.0)
        takeoff_alt_m = await action.get_takeoff_altitude()
        print(f"-- Takeoff altitude {takeoff_alt_m:.2f} m")

        print("-- Arming")
        await action.arm()
        print("-- Taking off")
        await action.takeoff()

        async def high_enough() -> bool:
            return (await telemetry.position()).relative_altitude_m > takeoff_alt_m - 0.3

        await wait_until(high_enough, 30.0, "take-off altitude")
        pos = await telemetry.position()
        print(f"-- Reached {pos.relative_altitude_m:.2f} m, hovering {hover_s:.0f} s")
        await asyncio.sleep(hover_s)

        print("-- Landing")
        await action.land()

        async def landed() -> bool:
            return await telemetry.landed_state() == LandedState.ON_GROUND

        async def disarmed() -> bool:
            return not await telemetry.armed()

        await wait_until(landed, 60.0, "landed state ON_GROUND")
        print("-- Landed, waiting for auto-disarm")
        await wait_until(disarmed, 30.0, "disarm")
        print("-- Disarmed")
    finally:
        mavsdk.destroy()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default="udpin://0.0.0.0:14540", help="MAVSDK connection URL")
    parser.add_argument("--hover", type=float, default=3.0, help="hover time, s")
    parser.add_argument("--verbose", action="store_true", help="show MAVSDK's own log")
    args = parser.parse_args()
    if not args.verbose:
        log_subscribe(lambda level, msg, file, line: level < 2)  # keep warnings and errors
    try:
        asyncio.run(run(args.url, args.hover))
    except (ActionError, TimeoutError) as exc:
        print(f"FAILED: {exc}", file=sys.stderr)
        return 1
    print("OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
