#!/usr/bin/env python3
"""The companion's full cycle, warm, in one process (issue 5 floor: p99 ≤ 200 µs).

    .venv/bin/python benchmarks/companion_cycle.py [--steps 5000] [--mode motors]

A ``sitl-plant`` process object and a ``Companion`` on an in-memory MAVLink link (both real:
pymavlink frames, the plant's autopilot, streams and lockstep order), stepped alternately as
``tests/test_companion_process.py`` does. Timed: ``Companion.step`` only (decode what the
plant sent, EKF, offboard machine, NDOB + allocation, encode and send), in the FLY part of
the helix, with the start-up heap frozen as the processes do. No sockets, no other process
between cycles: the figure is the cycle's own cost; benchmarks/realtime_loop.py measures it
inside the three-process loop, where the caches go cold between cycles.
"""

from __future__ import annotations

import argparse
import gc
import time

import numpy as np

from companion.mavlink.offboard import Phase
from companion.process import Companion, CompanionConfig
from mavlink_bridge.transport import MemoryTransport
from sitl_plant.autopilot.geo import GeoPoint
from sitl_plant.mav.process import PX4_HOME, LinkSpec, PlantProcess

DT = 0.004


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--mode", default="motors", choices=("motors", "attitude"))
    ap.add_argument("--all-streams", action="store_true",
                    help="keep the autopilot's whole onboard stream set (a shared link); "
                         "default: the companion stops what it does not read, as sitl-flight "
                         "runs it on a link of its own")
    args = ap.parse_args()
    k = [0]

    def now() -> float:
        return k[0] * DT

    a, b = MemoryTransport.pair(clock=now)
    proc = PlantProcess("sitl", [LinkSpec("onboard", "memory", "onboard")],
                        home=GeoPoint(*PX4_HOME), transports={"onboard": a}, log=lambda s: None)
    comp = Companion(b, CompanionConfig(mode=args.mode, controller="ndob", duration_s=None,
                                        stop_unread_streams=not args.all_streams),
                     clock=now, log=lambda s: None)
    try:
        while comp.phase is not Phase.FLY:
            proc.control_step()
            k[0] += 1
            comp.step(now())
            if k[0] > 30 / DT:
                raise SystemExit(f"no FLY after 30 s: {comp.phase}")
        gc.collect()
        gc.freeze()
        cycle = np.empty(args.steps)
        for i in range(args.steps):
            proc.control_step()
            k[0] += 1
            t0 = time.perf_counter()
            comp.step(now())
            cycle[i] = time.perf_counter() - t0
        if comp.phase is not Phase.FLY:
            raise SystemExit(f"left FLY: {comp.phase}")
    finally:
        proc.close()
    us = cycle * 1e6
    streams = "all onboard streams" if args.all_streams else "unread streams stopped"
    print(f"companion cycle ({args.mode}, NDOB, FLY, {streams}, {args.steps} steps, warm, "
          "one process): "
          f"p50 {np.percentile(us, 50):.0f} µs, p99 {np.percentile(us, 99):.0f} µs, "
          f"max {us.max():.0f} µs")


if __name__ == "__main__":
    main()
