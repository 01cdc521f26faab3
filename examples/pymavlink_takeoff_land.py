#!/usr/bin/env python3
"""Take off and land with pymavlink, the way PX4 SITL scripts do it (GCS link, port 14550).

Waits for a heartbeat and a home position, switches to Hold (AUTO.LOITER) with
DO_SET_MODE, arms with COMMAND_LONG, takes off with NAV_TAKEOFF to 4 m above the current
altitude (param7 is AMSL on PX4), hovers, lands with NAV_LAND and waits for the disarm.

    python examples/pymavlink_takeoff_land.py [--url udpin:0.0.0.0:14550]

Exits 0 on success, 1 on any failure.
"""

from __future__ import annotations

import argparse
import math
import sys
import time

from pymavlink import mavutil

CLIMB_M = 4.0


class Failure(Exception):
    pass


def recv(master, msg_type: str, timeout_s: float, condition=None):
    """Next message of msg_type satisfying condition(msg), or Failure after timeout_s."""
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise Failure(f"no {msg_type} within {timeout_s:.0f} s")
        msg = master.recv_match(type=msg_type, blocking=True, timeout=left)
        if msg is not None and (condition is None or condition(msg)):
            return msg


def command(master, cmd: int, *params: float, retries: int = 3) -> None:
    """COMMAND_LONG with up to 7 params; raise Failure unless it is ACCEPTED."""
    p = list(params) + [0.0] * (7 - len(params))
    for _ in range(retries):
        master.mav.command_long_send(master.target_system, master.target_component, cmd, 0, *p)
        try:
            ack = recv(master, "COMMAND_ACK", 1.5, lambda m: m.command == cmd)
        except Failure:
            continue
        if ack.result != mavutil.mavlink.MAV_RESULT_ACCEPTED:
            raise Failure(f"command {cmd} refused: result {ack.result}")
        return
    raise Failure(f"no COMMAND_ACK for command {cmd}")


def wait_flightmode(master, mode: str, timeout_s: float) -> None:
    recv(master, "HEARTBEAT", timeout_s,
         lambda m: m.get_srcComponent() == 1 and master.flightmode == mode)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default="udpin:0.0.0.0:14550", help="pymavlink connection")
    parser.add_argument("--hover", type=float, default=3.0, help="hover time, s")
    args = parser.parse_args()

    master = mavutil.mavlink_connection(args.url, source_system=255, source_component=190)
    try:
        hb = master.wait_heartbeat(timeout=30)
        if hb is None:
            raise Failure("no heartbeat")
        print(f"Heartbeat from system {hb.get_srcSystem()} component {hb.get_srcComponent()}, "
              f"mode {master.flightmode}")
        recv(master, "GPS_RAW_INT", 30, lambda m: m.fix_type >= 3)
        home = recv(master, "HOME_POSITION", 30)
        print(f"Home at {home.latitude * 1e-7:.7f}, {home.longitude * 1e-7:.7f}, "
              f"{home.altitude * 1e-3:.1f} m AMSL")

        print("-- Hold mode")
        master.set_mode("LOITER")
        wait_flightmode(master, "LOITER", 5)

        print("-- Arming")
        command(master, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        recv(master, "HEARTBEAT", 5, lambda m: master.motors_armed())

        pos = recv(master, "GLOBAL_POSITION_INT", 5)
        target_amsl_m = pos.alt * 1e-3 + CLIMB_M
        print(f"-- Taking off to {target_amsl_m:.1f} m AMSL")
        command(master, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan,
                math.nan, target_amsl_m)
        pos = recv(master, "GLOBAL_POSITION_INT", 30,
                   lambda m: m.relative_alt * 1e-3 > pos.relative_alt * 1e-3 + CLIMB_M - 0.3)
        print(f"-- At {pos.relative_alt * 1e-3:.2f} m above home, mode {master.flightmode}")
        time.sleep(args.hover)

        print("-- Landing")
        command(master, mavutil.mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0)
        recv(master, "EXTENDED_SYS_STATE", 60,
             lambda m: m.landed_state == mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND)
        print("-- Landed, waiting for auto-disarm")
        recv(master, "HEARTBEAT", 30,
             lambda m: m.get_srcComponent() == 1 and not master.motors_armed())
        print("-- Disarmed")
    except Failure as exc:
        print(f"FAILED: {exc}", file=sys.stderr)
        return 1
    finally:
        master.close()
    print("OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
