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

``--alone``: the companion with no plant in the process, as on a companion computer. A first
flight records, step by step, the datagrams the plant sent; a fresh ``Companion`` (the same
configuration and clock, so it asks the same things at the same steps) is then fed them and
timed. ``--wait-us W``: each cycle starts W µs after the last one ended, waiting in
``select`` (``--wait sleep``, as the 250 Hz loop waits for its sample) or in a loop on the
clock (``--wait spin``: no system call, the CPU never idle); ``--cpu-latency`` holds the CPU
latency request the real-time and lockstep processes hold.
"""

from __future__ import annotations

import argparse
import gc
import select
import socket
import time
from collections import defaultdict
from dataclasses import replace

import numpy as np
from floors import report

from companion.mavlink.offboard import Phase
from companion.process import Companion, CompanionConfig
from mavlink_bridge.sched import hold_cpu_latency
from mavlink_bridge.transport import MemoryTransport
from sitl_plant.autopilot.geo import GeoPoint
from sitl_plant.mav.process import DEFAULT_LINKS, PX4_HOME, PlantProcess

DT = 0.004


class CyclePair:
    """A ``sitl-plant`` process object and a ``Companion`` (NDOB) on an in-memory MAVLink
    link, on one simulated clock (``k`` control steps of ``DT``); also used by
    benchmarks/cache_penalty.py."""

    def __init__(self, mode: str = "motors", *, stop_unread_streams: bool = True) -> None:
        self.k = 0
        a, b = MemoryTransport.pair(clock=self.now)
        # the companion's link as sitl-plant opens it (its mode, stagger), in memory
        self.proc = PlantProcess("sitl", [replace(DEFAULT_LINKS[2], url="memory")],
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


class Replay:
    """What the plant of a :class:`CyclePair` flight sent its companion, step by step, fed to
    a fresh ``Companion`` (configured as the pair's) with no plant in the process."""

    def __init__(self, mode: str, steps_after_fly: int, *, stop_unread_streams: bool) -> None:
        pair = CyclePair(mode, stop_unread_streams=stop_unread_streams)
        sent: dict[int, list[bytes]] = defaultdict(list)
        plant_end = pair.proc.server.links[0].conn.transport
        send_to = plant_end.send_to

        def recording(data: bytes, peer: object) -> None:
            sent[pair.k].append(bytes(data))
            send_to(data, peer)  # type: ignore[arg-type]
        plant_end.send_to = recording  # type: ignore[method-assign]
        try:
            pair.fly()
            self.k_fly = pair.k
            for _ in range(steps_after_fly + 1):
                pair.plant_step()
                pair.comp.step(pair.now())
        finally:
            pair.close()
        self.sent = dict(sent)
        self.k = 0
        self._feed, b = MemoryTransport.pair(clock=self.now)
        self.comp = Companion(b, CompanionConfig(mode=mode, controller="ndob", duration_s=None,
                                                 stop_unread_streams=stop_unread_streams),
                              clock=self.now, log=lambda s: None)

    def now(self) -> float:
        return self.k * DT

    def plant_step(self) -> None:
        """The recorded datagrams of the next step, delivered, and what the companion sent,
        dropped (not timed)."""
        self._feed.recv(0.0)
        for data in self.sent.get(self.k, ()):
            self._feed.send(data)
        self.k += 1

    def fly(self) -> None:
        """Replay up to the step the recorded flight reached FLY at."""
        while self.k < self.k_fly:
            self.plant_step()
            self.comp.step(self.now())
        if self.comp.phase is not Phase.FLY:
            raise SystemExit(f"replay: no FLY at step {self.k}: {self.comp.phase}")

    def close(self) -> None:
        self._feed.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--mode", default="motors", choices=("motors", "attitude"))
    ap.add_argument("--all-streams", action="store_true",
                    help="keep the autopilot's whole onboard stream set (a shared link); "
                         "default: the companion stops what it does not read, as sitl-flight "
                         "runs it on a link of its own")
    ap.add_argument("--alone", action="store_true",
                    help="no plant in the process: replay what a plant sent (see above)")
    ap.add_argument("--wait-us", type=float, default=0.0, metavar="W",
                    help="start each cycle W µs after the last one ended (default 0)")
    ap.add_argument("--wait", choices=("sleep", "spin"), default="sleep",
                    help="how to wait: select (default) or a loop on the clock")
    ap.add_argument("--cpu-latency", action="store_true",
                    help="hold the CPU latency request (as the real-time and lockstep "
                         "processes do)")
    args = ap.parse_args()
    if args.cpu_latency:
        print(hold_cpu_latency())
    unread = not args.all_streams
    pair: CyclePair | Replay = (Replay(args.mode, args.steps, stop_unread_streams=unread)
                                if args.alone else
                                CyclePair(args.mode, stop_unread_streams=unread))
    comp = pair.comp
    idle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # nothing ever comes: a timer
    wait_s = args.wait_us * 1e-6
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
            if wait_s > 0.0:
                if args.wait == "sleep":
                    select.select([idle], [], [], wait_s)
                else:
                    t_go = pc() + wait_s
                    while pc() < t_go:
                        pass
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
        idle.close()
    streams = "all onboard streams" if args.all_streams else "unread streams stopped"
    if args.alone:
        streams += ", alone (replayed)"
    if wait_s > 0.0:
        streams += f", {args.wait} {args.wait_us:g} µs before each"
    to_cmd = cycle * 1e6
    report("companion_cycle_p99_us", float(np.percentile(to_cmd, 99)),
           streams if args.alone else f"with the plant, {streams}",
           f"p50 {np.percentile(to_cmd, 50):.0f} µs")
    for what, v in (("to the command", cycle), ("whole step", whole)):
        us = v * 1e6
        print(f"companion cycle, {what} ({args.mode}, NDOB, FLY, {streams}, {args.steps} "
              "steps, warm, one process): "
              f"p50 {np.percentile(us, 50):.0f} µs, p99 {np.percentile(us, 99):.0f} µs, "
              f"max {us.max():.0f} µs")


if __name__ == "__main__":
    main()
