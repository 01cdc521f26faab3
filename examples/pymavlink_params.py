#!/usr/bin/env python3
"""Fetch all parameters, set MIS_TAKEOFF_ALT and read it back — pymavlink, PX4 SITL GCS link.

PX4 encodes int32 parameters byte-wise: the int's four bytes travel in PARAM_VALUE's float
field, so they are decoded with struct, not read as floats.

    python examples/pymavlink_params.py [--url udpin:0.0.0.0:14550] [--value 3.0]

Exits 0 when every parameter arrived and MIS_TAKEOFF_ALT reads back the value set; 1 otherwise.
"""

from __future__ import annotations

import argparse
import struct
import sys
import time

from pymavlink import mavutil

INT32 = mavutil.mavlink.MAV_PARAM_TYPE_INT32
REAL32 = mavutil.mavlink.MAV_PARAM_TYPE_REAL32


class Failure(Exception):
    pass


def decode(msg) -> float | int:
    """The parameter's value: int32 from its bytes, float as is."""
    if msg.param_type == INT32:
        return struct.unpack("<i", struct.pack("<f", msg.param_value))[0]
    return msg.param_value


def fetch_all(master, timeout_s: float = 30.0) -> dict[str, tuple[float | int, int]]:
    """All parameters by name, as (value, MAV_PARAM_TYPE); re-requests the ones lost."""
    params: dict[str, tuple[float | int, int]] = {}
    seen: set[int] = set()
    count = None
    master.param_fetch_all()
    deadline = time.monotonic() + timeout_s
    while count is None or len(seen) < count:
        if time.monotonic() > deadline:
            raise Failure(f"got {len(seen)} of {count} parameters in {timeout_s:.0f} s")
        msg = master.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
        if msg is None:
            if count is None:
                master.param_fetch_all()
            else:  # the stream went quiet: ask for the missing indices one by one
                for index in sorted(set(range(count)) - seen)[:20]:
                    master.mav.param_request_read_send(master.target_system,
                                                       master.target_component, b"", index)
            continue
        count = msg.param_count
        seen.add(msg.param_index)
        params[msg.param_id] = (decode(msg), msg.param_type)
    return params


def wait_param(master, name: str, timeout_s: float = 3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = master.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
        if msg is not None and msg.param_id == name:
            return msg
    raise Failure(f"no PARAM_VALUE for {name}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default="udpin:0.0.0.0:14550", help="pymavlink connection")
    parser.add_argument("--value", type=float, default=3.0, help="new MIS_TAKEOFF_ALT, m")
    args = parser.parse_args()

    master = mavutil.mavlink_connection(args.url)
    try:
        hb = master.wait_heartbeat(timeout=30)
        if hb is None:
            raise Failure("no heartbeat")
        print(f"Heartbeat from system {hb.get_srcSystem()} component {hb.get_srcComponent()}")

        t0 = time.monotonic()
        params = fetch_all(master)
        n_int = sum(1 for _, kind in params.values() if kind == INT32)
        print(f"Fetched {len(params)} parameters ({n_int} int32, {len(params) - n_int} float) "
              f"in {time.monotonic() - t0:.1f} s")
        for name in ("MIS_TAKEOFF_ALT", "MAV_SYS_ID", "SYS_AUTOSTART", "COM_OF_LOSS_T"):
            if name in params:
                print(f"  {name:16s} = {params[name][0]}")
        if "MIS_TAKEOFF_ALT" not in params:
            raise Failure("MIS_TAKEOFF_ALT not in the parameter list")
        if params.get("MAV_SYS_ID", (master.target_system,))[0] != master.target_system:
            raise Failure(f"MAV_SYS_ID {params['MAV_SYS_ID'][0]} != heartbeat's system id")

        old = params["MIS_TAKEOFF_ALT"][0]
        print(f"-- Setting MIS_TAKEOFF_ALT {old} -> {args.value}")
        master.param_set_send("MIS_TAKEOFF_ALT", args.value, REAL32)
        echo = wait_param(master, "MIS_TAKEOFF_ALT")
        if abs(echo.param_value - args.value) > 1e-4:
            raise Failure(f"PARAM_SET echoed {echo.param_value}, expected {args.value}")

        master.param_fetch_one("MIS_TAKEOFF_ALT")
        back = wait_param(master, "MIS_TAKEOFF_ALT")
        print(f"-- Read back MIS_TAKEOFF_ALT = {back.param_value}")
        if abs(back.param_value - args.value) > 1e-4 or back.param_type != REAL32:
            raise Failure(f"read back {back.param_value} (type {back.param_type}), "
                          f"expected {args.value}")
    except Failure as exc:
        print(f"FAILED: {exc}", file=sys.stderr)
        return 1
    finally:
        master.close()
    print("OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
