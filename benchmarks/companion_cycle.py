#!/usr/bin/env python3
"""The companion's full cycle, warm, in one process (issue 5 floor: p99 ≤ 200 µs).

    .venv/bin/python benchmarks/companion_cycle.py [--steps 5000] [--mode motors]

A ``sitl-plant`` process object and a ``Companion`` on an in-memory MAVLink link (both real:
pymavlink frames, the plant's autopilot, streams and lockstep order), stepped alternately as
``tests/test_companion_process.py`` does. Timed, in the FLY part of the helix, with the
start-up heap frozen as the processes do: the cycle to the command (the floor's "decode,
EKF, control, encode": decode what the plant sent, EKF, offboard machine, NDOB +
allocation, encode and send), and the whole ``Companion.step``, which adds what comes after
the command is out (the link monitor, the flight-log row). No sockets, no other process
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


class CyclePair:
    """A ``sitl-plant`` process object and a ``Companion`` (NDOB) on an in-memory MAVLink
    link, on one simulated clock (``k`` control steps of ``DT``); also used by
    benchmarks/cache_penalty.py."""

    def __init__(self, mode: str = "motors", *, stop_unread_streams: bool = True) -> None:
        self.k = 0
        a, b = MemoryTransport.pair(clock=self.now)
        self.proc = PlantProcess("sitl", [LinkSpec("onboard", "memory", "onboard")],
                                 home=GeoPoint(*PX4_HOME), transports={"onboard": a},
                                 log=lambda s: None)
        self.comp = Companion(b, CompanionConfig(mode=mode, controller="ndob",
                                                 duration_s=None,
                                                 stop_unread_streams=stop_unread_streams),
                              clock=self.now, log=lambda s: None)

    def now(self) -> float:
        return self.k * DT

    def plant_step(self) -> None:
        """The plant's control step, then the clock on to the companion's turn."""
        self.proc.control_step()
        self.k += 1

    def fly(self, timeout_s: float = 30.0) -> None:
        """Step both until the companion flies the trajectory (SystemExit after timeout_s)."""
        while self.comp.phase is not Phase.FLY:
            self.plant_step()
            self.comp.step(self.now())
            if self.k > timeout_s / DT:
                raise SystemExit(f"no FLY after {timeout_s:g} s: {self.comp.phase}")

    def close(self) -> None:
        self.proc.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--mode", default="motors", choices=("motors", "attitude"))
    ap.add_argument("--all-streams", action="store_true",
                    help="keep the autopilot's whole onboard stream set (a shared link); "
                         "default: the companion stops what it does not read, as sitl-flight "
                         "runs it on a link of its own")
    args = ap.parse_args()
    pair = CyclePair(args.mode, stop_unread_streams=not args.all_streams)
    comp = pair.comp
    try:
        pair.fly()
        gc.collect()
        gc.freeze()
        cycle = np.empty(args.steps)
        whole = np.empty(args.steps)
        pc = time.perf_counter
        for i in range(args.steps):
            pair.plant_step()
            now = pair.now()
            # Companion.step's parts, timed apart (the command is sent inside _control)
            t0 = pc()
            u = comp._receive(now, None)
            comp._control(u, now)
            t1 = pc()
            comp._after_command(u, now)
            comp._write_log()
            whole[i] = pc() - t0
            cycle[i] = t1 - t0
        if comp.phase is not Phase.FLY:
            raise SystemExit(f"left FLY: {comp.phase}")
    finally:
        pair.close()
    streams = "all onboard streams" if args.all_streams else "unread streams stopped"
    for what, v in (("to the command", cycle), ("whole step", whole)):
        us = v * 1e6
        print(f"companion cycle, {what} ({args.mode}, NDOB, FLY, {streams}, {args.steps} "
              "steps, warm, one process): "
              f"p50 {np.percentile(us, 50):.0f} µs, p99 {np.percentile(us, 99):.0f} µs, "
              f"max {us.max():.0f} µs")


if __name__ == "__main__":
    main()
