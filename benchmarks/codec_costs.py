#!/usr/bin/env python3
"""pymavlink's own cost per frame, hot: pack and decode of the messages a lockstep step carries.

    .venv/bin/python benchmarks/codec_costs.py [--n 20000]

Each message is packed (``MAVLink_message.pack``) and its frame decoded (``MAVLink.decode``)
``--n`` times in a loop, best of 5 repeats: the library's cost with warm caches, the lower
bound of what a step's frames cost inside the loop (where the caches are cold:
benchmarks/cache_penalty.py). A lockstep step packs ~6 of these frames and decodes ~5.4.
"""

from __future__ import annotations

import argparse
import timeit

from pymavlink.dialects.v20 import common as M


def messages() -> dict[str, object]:
    """One message of each kind on the lockstep chain, with non-trivial field values."""
    return {
        "ATTITUDE": M.MAVLink_attitude_message(1000, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6),
        "HIGHRES_IMU": M.MAVLink_highres_imu_message(1000, *([0.1] * 13), 7, 0),
        "LOCAL_POSITION_NED": M.MAVLink_local_position_ned_message(1000, *([0.1] * 6)),
        "TIMESYNC": M.MAVLink_timesync_message(0, 123456789),
        "SET_ACTUATOR_CONTROL_TARGET": M.MAVLink_set_actuator_control_target_message(
            1000, 0, 1, 1, [0.5] * 8),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000)
    n = ap.parse_args().n
    tx = M.MAVLink(None, srcSystem=1, srcComponent=1)
    rx = M.MAVLink(None)
    print(f"{'message':30s} {'pack µs':>8s} {'decode µs':>10s} {'bytes':>6s}")
    for name, msg in messages().items():
        frame = bytes(msg.pack(tx))
        back = rx.decode(bytearray(frame))
        if back.get_type() != name:
            raise SystemExit(f"{name}: decoded as {back.get_type()}")
        pack = min(timeit.repeat(lambda m=msg: m.pack(tx), number=n, repeat=5)) / n
        dec = min(timeit.repeat(lambda f=frame: rx.decode(bytearray(f)), number=n,
                                repeat=5)) / n
        print(f"{name:30s} {pack * 1e6:8.2f} {dec * 1e6:10.2f} {len(frame):6d}")


if __name__ == "__main__":
    main()
