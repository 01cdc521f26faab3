"""`sitl-plant`: the octocopter plant behind an emulated PX4 autopilot, on MAVLink links.

One loop, one control step (4 ms of simulation) per iteration: poll every link, step the
autopilot core (EKF, modes, PID loops), advance the physics under its command, publish what
is due. Real time by default (``--speed X`` runs X times faster: every rate and timeout is in
simulation time, as with PX4_SIM_SPEED_FACTOR); ``--lockstep`` runs the loop as fast as it
can, deterministically, with time taken only from the step count.
"""

from __future__ import annotations

import argparse
import math
import select
import signal
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as M

from companion.fileio import AppendLog
from companion.flightlog import CsvRows
from companion.params import ConfigError
from companion.threads import single_threaded_blas
from companion.types import ImuSample
from mavlink_bridge.cli import (
    add_security_arguments,
    describe_security,
    security_counters,
    security_from_args,
)
from mavlink_bridge.connection import MavConnection
from mavlink_bridge.sched import (
    add_rt_arguments,
    apply_rt_priority,
    freeze_startup_objects,
)
from mavlink_bridge.signing import SigningConfig, SourceAllowList
from mavlink_bridge.transport import Transport, TransportError, open_transport
from mavlink_bridge.urls import parse_endpoint
from sitl_plant.autopilot.core import EkfAhead
from sitl_plant.autopilot.geo import GeoPoint
from sitl_plant.mav import streams, telemetry
from sitl_plant.mav.server import AutopilotServer, Link
from sitl_plant.truthlog import truth_columns, truth_row_of

PX4_HOME = (47.397742, 8.545594, 488.0)


class TlogWriter:
    """Telemetry log in MAVProxy's .tlog format, written as it goes (each step's frames handed
    to a background writer in one chunk: :class:`companion.fileio.AppendLog`): readable by
    pymavlink's mavlogdump and MAVExplorer up to the moment of a crash, and the real-time
    loop never waits on the disk. ``background=False``: written in the caller's thread."""

    def __init__(self, path: str, clock: Callable[[], float], *, background: bool = True
                 ) -> None:
        self._log = AppendLog(path, background=background)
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
        self._log.write(struct.pack(">Q", round(self._clock() * 1e6) & (2**64 - 1)) + frame)

    def flush(self) -> None:
        self._log.flush()

    def close(self) -> None:
        self._log.close()


@dataclass(frozen=True)
class LinkSpec:
    name: str
    url: str
    mode: str  # "normal" | "onboard" (PX4 MAVLink instance modes)
    sitl_extras: bool = False
    phase_s: float = 0.0  # the default streams' start (streams.StreamSchedule)
    stagger: bool = False  # the default streams one control step apart (ditto)


# Real time, after a stall (this process or the host paused): the missed steps are made up,
# so that the autopilot's clock keeps to the wall clock as PX4's does, but not back to back:
# each reads its inputs once the answer to the last one's telemetry (an offboard setpoint)
# has come, or this many step periods after that telemetry went out; and a wait for a step
# that ends more than that late (the stall came while the plant waited) is followed by the
# same wait, since the controller was paused as well, perhaps in the middle of its answer.
# A controller that answers each sample within that much (a companion: ~0.3 ms, through the
# bridge p99 ~1.2 ms) then misses none of them, and the backlog goes at the pace of its
# answers; back to back, every missed step but the last read its inputs before its command
# came.
CATCH_UP_GAP = 0.5
# ... but only this many step periods behind the wall clock: further behind (a long stall),
# the steps run back to back, as a burst of samples read at once after a stall is no
# evidence of latency to a link monitor (the companion's, LH_LAG_MAX 25 ms for LH_LAG_T
# 40 ms), where samples late for as long as a paced catch-up takes are.
CATCH_UP_BACKLOG = 3.0

# The API link's default streams start 8 ms after the GCS link's (PX4's instances are not in
# step): their 50 Hz streams (GLOBAL_POSITION_INT on both, ATTITUDE and LOCAL_POSITION_NED on
# the GCS link, ATTITUDE_QUATERNION and HIGHRES_IMU on the API link) then fall on different
# 4 ms control steps instead of all on every fifth.
API_STREAM_PHASE_S = 0.008

# PX4 SITL's instances: GCS (normal, → 14550), API/offboard (onboard, → 14540, where MAVSDK
# listens), payload/companion (onboard, → 14030). Every link's default streams are staggered
# one control step apart: their load is spread over the steps (a lockstep plant builds them
# while its peer steps). On the companion's link, in step, its 1, 5 and 10 Hz streams all fell
# on the whole-second step: a dozen more messages for the bridge and the companion to decode
# there, which held the answer ~1 ms and made a real-time step miss it (docs/performance.md,
# "Session 15"). The streams the companion asks for start when it asks, as before.
DEFAULT_LINKS = (
    LinkSpec("gcs", "udpout://127.0.0.1:14550", "normal", True, stagger=True),
    LinkSpec("api", "udpout://127.0.0.1:14540", "onboard", phase_s=API_STREAM_PHASE_S,
             stagger=True),
    LinkSpec("onboard", "udpout://127.0.0.1:14030", "onboard", stagger=True),
)


class PlantProcess:
    """The plant process's state: simulation, autopilot and links (built fully configured)."""

    def __init__(self, scenario_name: str, links: list[LinkSpec], *, home: GeoPoint,
                 system_id: int = 1, log: Callable[[str], None] | None = None,
                 transports: dict[str, Transport] | None = None,
                 tlog_path: str | None = None,
                 lockstep_peer: tuple[int, int] | None = None,
                 peer_timeout_s: float = 3.0, peer_start_timeout_s: float = 60.0,
                 truth_path: Path | None = None,
                 scenario_start_s: float = 0.0, seed: int | None = None,
                 tuned_pid: bool = False,
                 signing: SigningConfig | None = None,
                 allow_sources: SourceAllowList | None = None,
                 log_thread: bool = True) -> None:
        """``transports`` (by link name) replaces opening the links' URLs — e.g. in-memory
        transports in tests. ``tlog_path`` records every frame sent and received (tlog
        format: 8-byte big-endian µs timestamp of simulation time, then the frame).

        ``lockstep_peer`` (sysid, compid): an external controller stepped with the plant (see
        :meth:`control_step`); ``peer_timeout_s``/``peer_start_timeout_s``: wall time to wait
        for its answer once it answered before / for its first answer. ``truth_path``: the
        ground-truth CSV (:mod:`sitl_plant.truthlog`). ``scenario_start_s``: simulation time
        at which the scenario's disturbances start (their t = 0). ``seed`` overrides the
        scenario's; ``tuned_pid``: the autopilot's cascade flies with the scenario's
        ``[controller.pid]`` gains instead of PX4's defaults. ``signing`` / ``allow_sources``:
        MAVLink 2 signing and the command allow-list on every link
        (:mod:`mavlink_bridge.signing`). ``log_thread``: the tlog and the truth CSV are written
        by background threads (real time: the loop never waits on the disk); ``False`` writes
        them in the loop (lockstep: no hand-over to another thread each step)."""
        from companion.estimation.ekf import warm_up as ekf_warm_up
        from sitl_plant.autopilot.build import build_autopilot
        from sitl_plant.scenario import load_scenario
        from sitl_plant.sim import SimSwitches, Simulation

        self.log = log or (lambda s: print(s, file=sys.stderr, flush=True))
        self.scenario = load_scenario(scenario_name)
        if not (math.isfinite(scenario_start_s) and scenario_start_s >= 0.0):
            raise ConfigError(f"scenario start {scenario_start_s!r}: must be ≥ 0 s")
        for name, v in (("peer timeout", peer_timeout_s),
                        ("peer start timeout", peer_start_timeout_s)):
            if not (math.isfinite(v) and v > 0.0):
                raise ConfigError(f"lockstep {name} {v!r}: must be > 0 s")
        self.sim = Simulation(self.scenario, ground_z_m=0.0, start_pos_ned_m=np.zeros(3),
                              scenario_start_s=scenario_start_s, seed=seed)
        autopilot, state, params, missions = build_autopilot(
            self.scenario, home, system_id, gains=self.scenario.pid if tuned_pid else None)
        ekf_warm_up()  # the autopilot's compiled EKF step now, not in the first step
        opened: list[Link] = []
        try:
            for spec in links:
                if transports is not None and spec.name in transports:
                    transport = transports[spec.name]
                else:
                    transport = open_transport(parse_endpoint(spec.url))
                conn = MavConnection(transport, system_id=system_id, component_id=1,
                                     clock=lambda: self.sim.time_s, signing=signing,
                                     allow_sources=allow_sources, log=self.log)
                opened.append(Link(spec.name, conn, streams.StreamSchedule(
                    spec.mode, spec.sitl_extras, spec.phase_s,
                    stagger_s=self.scenario.control_dt_s if spec.stagger else 0.0)))
        except BaseException:
            for link in opened:
                link.conn.transport.close()
            raise
        self.server = AutopilotServer(autopilot, state, opened, params, missions,
                                      system_id=system_id, log=self.log)
        self.server.on_params = lambda table: self.sim.set_switches(table.group(SimSwitches))
        self.every = self.scenario.control_every
        self.pending: list = []
        self._ahead: EkfAhead | None = None  # the next step's EKF step, made ahead (lockstep)
        self._stop: Callable[[], bool] = lambda: False  # run()'s stop flag, for the waits
        self.tlog = TlogWriter(tlog_path, lambda: self.sim.time_s,
                               background=log_thread) if tlog_path else None
        if self.tlog is not None:
            for link in self.server.links:
                self.tlog.attach(link.conn)
        self.peer = lockstep_peer
        self.peer_timeout_s = float(peer_timeout_s)
        self.peer_start_timeout_s = float(peer_start_timeout_s)
        self.peer_engaged = False  # the peer answered and is waited for each step
        self.peer_stalls = 0  # times the peer did not answer in time
        self.peer_reengaged = 0  # times a stalled peer answered again and was waited for again
        self.catch_up_steps = 0  # real time: steps run late, CATCH_UP_GAP after the last (run)
        self.late_wakes = 0  # real time: waits that ended over CATCH_UP_GAP late (run)
        self._stalled_ns = -1  # ts1 of the tick the peer last failed to answer
        self._revived = False  # a stalled peer answered a tick sent after its stall
        self._expected_ns: int | None = None  # ts1 of the TIMESYNC request awaiting an answer
        self._peer_links: set[str] = set()
        self.truth = None
        if truth_path is not None:
            self.truth = CsvRows(truth_path, truth_columns(self.scenario.airframe.n_rotors),
                                 f"scenario: {self.scenario.name}; scenario start "
                                 f"{scenario_start_s:g} s", background=log_thread)

    @property
    def time_s(self) -> float:
        return self.sim.time_s

    def control_step(self) -> None:
        """One control step: [wait for the lockstep peer's answer to the last tick] → poll
        the links → autopilot step → physics under its command → publish what is due →
        [tick: TIMESYNC(tc1 = 0, ts1 = t in ns) to the peer].

        With a lockstep peer the answer (TIMESYNC tc1 ≠ 0, ts1 echoed, sent by the peer after
        its own step's setpoints, so everything it sent for this tick has arrived) is awaited
        before the next step, with a wall-clock timeout: a peer that stops answering is
        logged and no longer waited for (the simulation goes on, so the autopilot's
        offboard-loss failsafe acts in simulation time) until it answers again."""
        t = self.sim.time_s
        if self.peer is not None:
            if self._expected_ns is None:
                # before anything is published: the peer joins at a defined time (it steps
                # once at t with nothing received; the tick after step 0 repeats t, which it
                # answers without stepping again)
                self._expected_ns = round(t * 1e9)
                self._send_tick()
            polled = self._await_peer(t)
        else:
            polled = False
        if not polled:  # (the wait polled the links as the peer's answer came: nothing new)
            self.server.poll_links(t)
        srv = self.server
        srv.state, cmd, events = srv.autopilot.step(srv.state, self.pending, t,
                                                    ahead=self._ahead)
        self._ahead = None
        for m in self.pending:
            if isinstance(m, ImuSample):
                srv.imu = m
        # the truth at t: its row is formatted once the tick is out (it overlaps the peer's
        # step); the truth values and output at t are not changed by the advance
        truth = (t, self.sim.truth_values(), self.sim.output_values(),
                 srv.state.q_sp_wxyz) if self.truth is not None else None
        self.pending = self.sim.advance(cmd, self.every)
        if self.peer is None:
            srv.publish(t, events)
        else:
            # the peer's links first, with the tick: the peer steps while the others are served
            srv.publish(t, events, first=self._peer_links, then=self._tick_at(t))
        if truth is not None:
            self.truth.write(truth_row_of(*truth, self.sim.plant.airframe))
        if self.tlog is not None:
            self.tlog.flush()
        if self.peer is not None:
            # the next step's EKF step (on the samples just released) and external inputs
            # (functions of time), while the peer steps
            self._ahead = srv.autopilot.estimate_ahead(srv.state, self.pending, self.sim.time_s)
            self.sim.external_ahead(self.every)

    def _wait_until(self, deadline: float, dt: float, clock: Callable[[], float],
                    sleep: Callable[[float], None],
                    answer_after: tuple[int, float] | None = None) -> float:
        """Serve the sockets until ``clock()`` reaches ``deadline`` (or ``stop()``, or data
        came in a wait longer than ``dt``); ``answer_after`` (n, t): or, from time t on, once
        the server has taken more than n offboard setpoints. Returns how late it returned
        (s, against ``deadline``; < 0 early)."""
        srv = self.server
        target = deadline
        while True:
            if answer_after is not None and srv.offboard_setpoints > answer_after[0]:
                deadline = min(deadline, answer_after[1])  # the answer is in
                answer_after = None
            wait = deadline - clock()
            if wait <= 0 or self._stop():
                break
            fds = self.filenos()
            if fds:
                if select.select(fds, [], [], wait)[0]:
                    # read now (else select returns at once until the deadline: a spinning
                    # loop); handled at the coming step's time, as it would be by that
                    # step's own poll
                    srv.poll_links(self.sim.time_s)
            else:
                sleep(wait)
            if wait > dt:  # late data between steps is handled at the next step
                break
        return clock() - target

    def _tick_at(self, t: float) -> Callable[[], None]:
        def tick() -> None:
            self._expected_ns = round(t * 1e9)
            self._send_tick()
        return tick

    def _send_tick(self) -> None:
        assert self._expected_ns is not None
        msg = M.MAVLink_timesync_message(0, self._expected_ns)
        for link in self.server.links:
            if not self._peer_links or link.name in self._peer_links:
                link.conn.send(msg)

    def _answered(self) -> bool:
        srv = self.server
        ok = False
        for sysid, compid, ts1, name in srv.timesync_replies:
            if (sysid, compid) != self.peer:
                continue
            if ts1 == self._expected_ns:
                ok = True
                self._peer_links.add(name)
            elif not self.peer_engaged and ts1 > self._stalled_ns >= 0:
                # A stalled peer (or a restarted one) answering any tick sent since the
                # stall: the loop runs unpaced meanwhile, so the answer to the *current*
                # tick can never have arrived yet; it is awaited from the next step on.
                self._revived = True
                self._peer_links.add(name)
        srv.timesync_replies.clear()
        return ok

    def _await_peer(self, t: float) -> bool:
        """Wait for the peer's answer to the last tick (see :meth:`control_step`); True if the
        links were polled just now, when the answer came."""
        if self._answered():
            self.peer_engaged = True
            return False
        first = not self.peer_engaged and self.peer_stalls == 0
        if not self.peer_engaged and not first:
            if not self._revived:
                return False  # stalled before: not waited for until it answers again
            self._revived = False
            self.peer_engaged = True
            self.peer_reengaged += 1
            sysid, compid = self.peer  # type: ignore[misc]
            self.log(f"sitl-plant: lockstep peer {sysid}/{compid} answers again at "
                     f"t = {t:.3f} s: waiting for it each step again")
        wall0 = time.monotonic()
        deadline = wall0 + (self.peer_start_timeout_s if first else self.peer_timeout_s)
        # A tick or its answer lost on the way (a lossy link) is healed by sending the tick
        # again: the peer answers a repeated tick without stepping twice.
        period = 0.1 if first else 0.02
        resend = wall0 + period
        beat = wall0
        while True:
            if self._stop():  # SIGINT/SIGTERM while waiting: stop now, not at the timeout
                return False
            fds = self.filenos()
            now = time.monotonic()
            wait = min(deadline, resend) - now
            if fds and wait > 0:
                ready = select.select(fds, [], [], wait)[0]
                self.server.poll_links(t, ready=ready)
            else:
                self.server.poll_links(t)
            if self._answered():
                self.peer_engaged = True
                return True
            now = time.monotonic()
            if now >= deadline:
                break
            if now >= resend:  # lost, or (first) the peer was not listening yet
                self._send_tick()
                resend = now + period
                if first and now >= beat:  # time stands still: heartbeats on the wall
                    beat = now + 1.0  # clock, so that ground stations and MAVSDK find us
                    hb = telemetry.build(streams.HEARTBEAT, self.server.snapshot())
                    for link in self.server.links:
                        link.conn.send(hb)
        self.peer_engaged = False
        self.peer_stalls += 1
        self._stalled_ns = self._expected_ns if self._expected_ns is not None else 0
        self._revived = False
        sysid, compid = self.peer  # type: ignore[misc]
        self.log(f"sitl-plant: lockstep peer {sysid}/{compid} did not answer within "
                 f"{deadline - wall0:g} s at t = {t:.3f} s: going on without it")
        return False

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
        if self.truth is not None:
            self.truth.close()

    def run(self, *, speed: float, lockstep: bool, duration_s: float | None,
            stop: Callable[[], bool], clock: Callable[[], float] = time.monotonic,
            sleep: Callable[[float], None] = time.sleep) -> None:
        """Control steps until ``stop()`` or ``duration_s`` of simulation time: as fast as the
        lockstep allows, or at ``speed`` × real time on ``clock`` (s, monotonic), waiting in
        ``select`` on the links' sockets (in ``sleep`` where there are none). In real time
        the simulation keeps to the wall clock's schedule; steps missed in a stall (this
        process or the host paused) are made up, each starting when an offboard setpoint
        has come since the last one ended, or :data:`CATCH_UP_GAP` periods after it
        (:attr:`catch_up_steps`); a wait that ends more than that late is followed by the
        same wait (:attr:`late_wakes`). More than :data:`CATCH_UP_BACKLOG` periods behind,
        the steps run back to back."""
        self._stop = stop
        dt = self.scenario.control_dt_s
        min_gap = CATCH_UP_GAP * dt / speed  # wall s from a step's end to the next's start
        max_backlog = CATCH_UP_BACKLOG * dt / speed  # wall s behind: beyond, back to back
        wall0 = clock()
        last = -math.inf  # wall time at the end of the last step
        n_sp = 0  # offboard setpoints taken by then
        t0 = self.sim.time_s
        while not stop():
            if duration_s is not None and self.sim.time_s - t0 >= duration_s - 1e-9:
                return
            if not lockstep:
                # Wait (serving the sockets) until the wall clock reaches this step.
                deadline = wall0 + (self.sim.time_s - t0 + dt) / speed
                if clock() - deadline > max_backlog:
                    self.catch_up_steps += 1  # far behind: at once, back to back
                    late = -math.inf
                elif deadline < last + min_gap:
                    # making up for a stall: from its time on, the step waits for the answer
                    # to the last one (a setpoint), or min_gap from the last one's end
                    self.catch_up_steps += 1
                    late = self._wait_until(last + min_gap, dt, clock, sleep,
                                            answer_after=(n_sp, deadline))
                else:
                    late = self._wait_until(deadline, dt, clock, sleep)
                if min_gap < late <= max_backlog:
                    # Woken that late: a stall, which may have paused the controller too,
                    # in the middle of its answer: it gets the same time after it.
                    self.late_wakes += 1
                    self._wait_until(clock() + min_gap, dt, clock, sleep,
                                     answer_after=(n_sp, -math.inf))
            self.control_step()
            if not lockstep:
                last = clock()  # the step's telemetry is out: the controller's time begins
                n_sp = self.server.offboard_setpoints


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
    p.add_argument("--lockstep-peer", type=_peer, default=None, metavar="SYSID:COMPID",
                   help="with --lockstep: also wait each control step for this controller's "
                        "TIMESYNC answer (e.g. 1:191, the companion)")
    p.add_argument("--peer-timeout", type=float, default=3.0, metavar="S",
                   help="wall time to wait for the lockstep peer once it answered (default 3)")
    p.add_argument("--truth", type=Path, default=None, metavar="CSV",
                   help="write the ground truth, one row per control step")
    p.add_argument("--scenario-start", type=float, default=0.0, metavar="S",
                   help="simulation time at which the scenario's disturbances start")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.add_argument("--tuned-pid", action="store_true",
                   help="the autopilot's PID cascade uses the scenario's [controller.pid] "
                        "gains (default: PX4's defaults)")
    add_security_arguments(p, "every link of the plant")
    add_rt_arguments(p)
    return p


def _peer(text: str) -> tuple[int, int]:
    try:
        a, b = (int(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError("--lockstep-peer must be SYSID:COMPID, e.g. 1:191"
                                         ) from None
    if not (1 <= a <= 255 and 1 <= b <= 255):
        raise argparse.ArgumentTypeError("--lockstep-peer ids must be in [1, 255]")
    return a, b


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if not (0.01 <= args.speed <= 1000.0):
        print("sitl-plant: --speed must be in [0.01, 1000]", file=sys.stderr)
        return 2
    if args.seed is not None and not 0 <= args.seed < 2**31:
        print("sitl-plant: --seed must be in [0, 2^31)", file=sys.stderr)
        return 2
    if not 1 <= args.sysid <= 250:
        print("sitl-plant: --sysid must be in [1, 250]", file=sys.stderr)
        return 2
    gcs, api, onboard = DEFAULT_LINKS  # (their modes, phases and staggers; the URLs given)
    links = [replace(gcs, name=f"gcs{i}", url=url) for i, url in enumerate(args.gcs or [gcs.url])]
    links += [replace(api, url=args.api), replace(onboard, url=args.onboard)]
    try:
        if args.lockstep_peer is not None and not args.lockstep:
            raise ConfigError("--lockstep-peer needs --lockstep")
        sec = security_from_args(args)
        proc = PlantProcess(args.scenario, links, home=args.home, system_id=args.sysid,
                            tlog_path=args.tlog, lockstep_peer=args.lockstep_peer,
                            peer_timeout_s=args.peer_timeout, truth_path=args.truth,
                            scenario_start_s=args.scenario_start, seed=args.seed,
                            tuned_pid=args.tuned_pid, signing=sec.signing,
                            allow_sources=sec.allow_sources,
                            # lockstep: simulated time waits for a slow write anyway
                            log_thread=not args.lockstep)
        try:
            # last: a refusal leaves nothing open
            sched = apply_rt_priority(args.rt_priority, lockstep=args.lockstep,
                                      cpus=args.cpus)
        except ConfigError:
            proc.close()
            raise
    except (ConfigError, ValueError, TransportError) as exc:
        print(f"sitl-plant: {exc}", file=sys.stderr)
        return 2
    stopping = {"flag": False}

    def _stop(signum: int, _frame: object) -> None:
        stopping["flag"] = True

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    proc.log(f"sitl-plant: {proc.scenario.name}, links: "
             + ", ".join(f"{s.name}={s.url}" for s in links)
             + (", lockstep" if args.lockstep else f", speed {args.speed:g}")
             + (f" with peer {args.lockstep_peer[0]}:{args.lockstep_peer[1]}"
                if args.lockstep_peer else "") + "; " + describe_security(sec) + "; " + sched)
    single_threaded_blas()
    freeze_startup_objects()
    try:
        proc.run(speed=args.speed, lockstep=args.lockstep, duration_s=args.duration,
                 stop=lambda: stopping["flag"])
    finally:
        proc.close()
        for s, h in old.items():
            signal.signal(s, h)
        if sec.signing is not None or sec.allow_sources is not None:
            for link in proc.server.links:
                proc.log(security_counters(f"sitl-plant: link {link.name}", link.conn.stats))
        if proc.catch_up_steps or proc.late_wakes:
            proc.log(f"sitl-plant: {proc.late_wakes} stall(s) (woken over {CATCH_UP_GAP:g} "
                     f"period late), {proc.catch_up_steps} step(s) made up after them")
        if proc.peer is not None:
            proc.log(f"sitl-plant: lockstep peer stalled {proc.peer_stalls} time(s), "
                     f"re-engaged {proc.peer_reengaged} time(s)")
    proc.log("sitl-plant: stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
