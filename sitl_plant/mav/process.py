"""`sitl-plant`: the octocopter plant behind an emulated PX4 autopilot, on MAVLink links.

One loop, one control step (4 ms of simulation) per iteration: poll every link, step the
autopilot core (EKF, modes, PID loops), advance the physics under its command, publish what
is due. Real time by default (``--speed X`` runs X times faster: every rate and timeout is in
simulation time, as with PX4_SIM_SPEED_FACTOR); ``--lockstep`` runs the loop as fast as it
can, deterministically, with time taken only from the step count.
"""

from __future__ import annotations

import argparse
import select
import signal
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.params import ConfigError
from companion.types import ImuSample
from mavlink_bridge.connection import MavConnection
from mavlink_bridge.transport import Transport, TransportError, open_transport
from mavlink_bridge.urls import parse_endpoint
from sitl_plant.autopilot.geo import GeoPoint
from sitl_plant.mav import streams
from sitl_plant.mav.server import AutopilotServer, Link

PX4_HOME = (47.397742, 8.545594, 488.0)


class TlogWriter:
    """Telemetry log in MAVProxy's .tlog format, written as it goes (flushed every write
    batch): readable by pymavlink's mavlogdump and MAVExplorer up to the moment of a crash."""

    def __init__(self, path: str, clock: Callable[[], float]) -> None:
        self._fh = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._clock = clock

    def attach(self, conn: MavConnection) -> None:
        """Record what ``conn`` sends and receives (wraps its send and poll)."""
        send_to, send, poll = conn.send_to, conn.send, conn.poll

        def _send(msg: Any, **kw: Any) -> bytes:
            data = send(msg, **kw)
            self.write(data)
            return data

        def _send_to(msg: Any, peer: Any, **kw: Any) -> bytes:
            data = send_to(msg, peer, **kw)
            self.write(data)
            return data

        def _poll(timeout_s: float = 0.0) -> list:
            out = poll(timeout_s)
            for rm in out:
                self.write(rm.raw)
            return out

        conn.send, conn.send_to, conn.poll = _send, _send_to, _poll  # type: ignore[method-assign]

    def write(self, frame: bytes) -> None:
        self._fh.write(struct.pack(">Q", round(self._clock() * 1e6) & (2**64 - 1)) + frame)

    def flush(self) -> None:
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()


@dataclass(frozen=True)
class LinkSpec:
    name: str
    url: str
    mode: str  # "normal" | "onboard" (PX4 MAVLink instance modes)
    sitl_extras: bool = False


# PX4 SITL's instances: GCS (normal, → 14550), API/offboard (onboard, → 14540, where MAVSDK
# listens), payload/companion (onboard, → 14030).
DEFAULT_LINKS = (
    LinkSpec("gcs", "udpout://127.0.0.1:14550", "normal", True),
    LinkSpec("api", "udpout://127.0.0.1:14540", "onboard"),
    LinkSpec("onboard", "udpout://127.0.0.1:14030", "onboard"),
)


class PlantProcess:
    """The plant process's state: simulation, autopilot and links (built fully configured)."""

    def __init__(self, scenario_name: str, links: list[LinkSpec], *, home: GeoPoint,
                 system_id: int = 1, log: Callable[[str], None] | None = None,
                 transports: dict[str, Transport] | None = None,
                 tlog_path: str | None = None) -> None:
        """``transports`` (by link name) replaces opening the links' URLs — e.g. in-memory
        transports in tests. ``tlog_path`` records every frame sent and received (tlog
        format: 8-byte big-endian µs timestamp of simulation time, then the frame)."""
        from sitl_plant.autopilot.build import build_autopilot
        from sitl_plant.scenario import load_scenario
        from sitl_plant.sim import SimSwitches, Simulation

        self.log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self.scenario = load_scenario(scenario_name)
        self.sim = Simulation(self.scenario, ground_z_m=0.0, start_pos_ned_m=np.zeros(3))
        autopilot, state, params, missions = build_autopilot(self.scenario, home, system_id)
        opened: list[Link] = []
        try:
            for spec in links:
                if transports is not None and spec.name in transports:
                    transport = transports[spec.name]
                else:
                    transport = open_transport(parse_endpoint(spec.url))
                conn = MavConnection(transport, system_id=system_id, component_id=1,
                                     clock=lambda: self.sim.time_s)
                opened.append(Link(spec.name, conn, streams.StreamSchedule(spec.mode,
                                                                           spec.sitl_extras)))
        except BaseException:
            for link in opened:
                link.conn.transport.close()
            raise
        self.server = AutopilotServer(autopilot, state, opened, params, missions,
                                      system_id=system_id, log=self.log)
        self.server.on_params = lambda table: self.sim.set_switches(table.group(SimSwitches))
        self.every = self.scenario.control_every
        self.pending: list = []
        self.tlog = TlogWriter(tlog_path, lambda: self.sim.time_s) if tlog_path else None
        if self.tlog is not None:
            for link in self.server.links:
                self.tlog.attach(link.conn)

    @property
    def time_s(self) -> float:
        return self.sim.time_s

    def control_step(self) -> None:
        t = self.sim.time_s
        self.server.poll_links(t)
        srv = self.server
        srv.state, cmd, events = srv.autopilot.step(srv.state, self.pending, t)
        for m in self.pending:
            if isinstance(m, ImuSample):
                srv.imu = m
        self.pending = self.sim.advance(cmd, self.every)
        srv.publish(t, events)
        if self.tlog is not None:
            self.tlog.flush()

    def filenos(self) -> list[int]:
        out: list[int] = []
        for link in self.server.links:
            out.extend(link.conn.transport.filenos())
        return out

    def close(self) -> None:
        for link in self.server.links:
            link.conn.transport.close()
        if self.tlog is not None:
            self.tlog.close()

    def run(self, *, speed: float, lockstep: bool, duration_s: float | None,
            stop: Callable[[], bool]) -> None:
        dt = self.scenario.control_dt_s
        wall0 = time.monotonic()
        t0 = self.sim.time_s
        while not stop():
            if duration_s is not None and self.sim.time_s - t0 >= duration_s - 1e-9:
                return
            if not lockstep:
                # Wait (serving the sockets) until the wall clock reaches this step.
                deadline = wall0 + (self.sim.time_s - t0 + dt) / speed
                while True:
                    wait = deadline - time.monotonic()
                    if wait <= 0 or stop():
                        break
                    fds = self.filenos()
                    if fds:
                        select.select(fds, [], [], wait)
                    else:
                        time.sleep(wait)
                    if wait > dt:  # late data between steps is handled at the next step
                        break
            self.control_step()


def _home(text: str) -> GeoPoint:
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError("--home must be LAT,LON,ALT (deg, deg, m AMSL)") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and -500 <= alt <= 9000):
        raise argparse.ArgumentTypeError("--home out of range")
    return GeoPoint(lat, lon, alt)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sitl-plant", description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="sitl", help="shipped scenario name or .toml path")
    p.add_argument("--speed", type=float, default=1.0, help="speed factor (1 = real time)")
    p.add_argument("--lockstep", action="store_true", help="run as fast as possible, deterministic")
    p.add_argument("--home", type=_home, default=GeoPoint(*PX4_HOME), help="LAT,LON,ALT")
    p.add_argument("--gcs", action="append", metavar="URL",
                   help="GCS link(s), default udpout://127.0.0.1:14550 (repeatable)")
    p.add_argument("--api", metavar="URL", default=DEFAULT_LINKS[1].url,
                   help="API/offboard link (MAVSDK), default %(default)s")
    p.add_argument("--onboard", metavar="URL", default=DEFAULT_LINKS[2].url,
                   help="companion link, default %(default)s")
    p.add_argument("--sysid", type=int, default=1, help="MAVLink system id (default 1)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many sim s")
    p.add_argument("--tlog", default=None, metavar="PATH", help="record all frames (.tlog)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if not (0.01 <= args.speed <= 1000.0):
        print("sitl-plant: --speed must be in [0.01, 1000]", file=sys.stderr)
        return 2
    if not 1 <= args.sysid <= 250:
        print("sitl-plant: --sysid must be in [1, 250]", file=sys.stderr)
        return 2
    links = [LinkSpec(f"gcs{i}", url, "normal", True)
             for i, url in enumerate(args.gcs or [DEFAULT_LINKS[0].url])]
    links += [LinkSpec("api", args.api, "onboard"), LinkSpec("onboard", args.onboard, "onboard")]
    try:
        proc = PlantProcess(args.scenario, links, home=args.home, system_id=args.sysid,
                            tlog_path=args.tlog)
    except (ConfigError, ValueError, TransportError) as exc:
        print(f"sitl-plant: {exc}", file=sys.stderr)
        return 2
    stopping = {"flag": False}

    def _stop(signum: int, _frame: object) -> None:
        stopping["flag"] = True

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    proc.log(f"sitl-plant: {proc.scenario.name}, links: "
             + ", ".join(f"{s.name}={s.url}" for s in links)
             + (", lockstep" if args.lockstep else f", speed {args.speed:g}"))
    try:
        proc.run(speed=args.speed, lockstep=args.lockstep, duration_s=args.duration,
                 stop=lambda: stopping["flag"])
    finally:
        proc.close()
        for s, h in old.items():
            signal.signal(s, h)
    proc.log("sitl-plant: stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
