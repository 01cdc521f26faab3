#!/usr/bin/env python3
"""Long soak (issue 6): missions and offboard flight in lockstep for a long simulated time,
with every process's memory and loop time sampled over the run.

    .venv/bin/python benchmarks/soak.py [--sim-minutes 30] [--out DIR] [--offboard-s S]
                                        [--window-s S] [--scenario sitl]
    .venv/bin/python benchmarks/soak.py --reanalyse DIR    # the figures of a run again

One ``sitl-plant`` (``--lockstep --lockstep-peer 1:191``, sitl_plant/flight.py's setup) and one
``mavlink-bridge`` run for the whole soak; the companion flies a chain of sessions, each its
own ``companion --lockstep --mode attitude`` process, alternating

* offboard: ``--trajectory examples/soak/ellipse.toml --duration S`` (the paper's helix
  without its climb: the same ellipse, round and round at 5 m), and
* a mission: uploaded by this script over MAVLink (pymavlink, the plant's GCS link, during
  the offboard session before it) and flown by ``--trajectory mission`` (minimum-snap path
  through its waypoints, holds at some), two missions in turn;

each session ends with a handback to HOLD, and the next companion takes over the hovering
vehicle (OFFBOARD again; the vehicle stays armed and airborne). The plant waits for the next
companion (``--peer-timeout 30``), so the whole soak is paced by lockstep: simulated time
never runs without a companion. The last session ends at ``--sim-minutes``.

Measured: RSS (/proc/PID/status VmRSS) and CPU of every process at 10 Hz
(realtime_loop.ProcSampler, raw samples in OUT/raw.json); the plant's and each companion's
timing rows (NDOB_TIMING_DIR: the plant's wall time after each control step, the companion's
cycle time from receive to setpoint sent where its loop marks the cycle's start); the plant's
truth CSV and each companion's flight log (tracking error on the FLY phase, closest approach
to each mission point). Per window of simulated time: wall time per simulated second, median
and p99 plant step period, CPU per simulated second of the plant, the bridge and the
companion, median companion cycle, RMS tracking error. Written to OUT/soak.json, with a
table printed.

The BAT1_CAPACITY is raised to 50 000 mAh over PARAM_SET at the start: the default
5000 mAh pack lasts ≈ 28 min in hover, and the soak is about memory, not a battery failsafe.
No .tlog is written (every frame of 30 min would be gigabytes).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M
from realtime_loop import ProcSampler  # this folder (the script's, or put on sys.path)

from companion.flightlog import read_csv_rows, read_flight_log
from companion.geo import PX4_SITL_HOME, MapProjection
from mavlink_bridge.connection import TIMING_ENV
from sitl_plant.autopilot.mission import MissionItem
from sitl_plant.flight import FlightError, _Processes, _script, free_udp_ports
from sitl_plant.truthlog import truth_columns

ROOT = Path(__file__).resolve().parent.parent
ELLIPSE = ROOT / "examples" / "soak" / "ellipse.toml"
CONTROL_DT_S = 0.004
PEER_TIMEOUT_S = 30.0  # the plant waits this long (wall) for the next companion to join
WARMUP_S = 30.0  # simulated s after a process's start left out of its RSS slope (imports,
# first-use caches, allocator arenas settling)
SETTLE_S = 5.0
MIN_MISSION_ROOM_S = 90.0  # simulated s a mission session needs (go to start, fly, hand back)
FRAME_REL_ALT_INT = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
# (north, east, down) m and hold s: a cleaning pattern up and down a string (A), a square (B)
MISSION_A = (((0.0, 0.0, -4.0), 2.0), ((1.5, 0.0, -4.0), 0.0), ((1.5, 0.0, -5.0), 2.0),
             ((0.0, 0.0, -5.0), 0.0), ((0.0, 0.0, -6.0), 2.0), ((1.5, 0.0, -6.0), 0.0),
             ((0.75, 1.0, -5.0), 2.0))
MISSION_B = (((2.0, 2.0, -5.0), 1.0), ((2.0, -2.0, -5.0), 1.0), ((-2.0, -2.0, -5.0), 1.0),
             ((-2.0, 2.0, -5.0), 1.0), ((2.0, 2.0, -5.0), 1.0), ((0.0, 0.0, -5.0), 2.0))
MISSIONS = (MISSION_A, MISSION_B)


# ------------------------------------------------------------------------------------------
# results
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ProcessFigures:
    """Memory of one process over its life (MiB; slope in MiB per 10 simulated minutes,
    least squares over the samples after ``WARMUP_S``)."""

    name: str
    sim_start_s: float
    sim_end_s: float
    rss_start_mib: float  # first sample after the warm-up
    rss_end_mib: float  # last sample
    rss_max_mib: float
    rss_slope_mib_per_10min: float
    cpu_s: float


@dataclass(frozen=True)
class WindowFigures:
    """One window of simulated time [t0, t1) s. Wall per simulated second includes the
    companion hand-overs; the step period (wall ms between plant control steps of 4 ms) and
    the CPU do not depend on them."""

    t0_s: float
    t1_s: float
    wall_per_sim_s: float
    step_ms_median: float
    step_ms_p99: float
    plant_cpu_per_sim_s: float
    companion_cpu_per_sim_s: float  # the sessions running in the window, each from 2 s
    # after it joined (its start-up, while the clock stands still, is left out)
    bridge_cpu_per_sim_s: float
    companion_cycle_us_median: float  # receive → setpoint sent (nan: hook not available)
    rms_pos_error_m: float  # over the FLY rows in the window (nan: none)


@dataclass(frozen=True)
class SessionFigures:
    """One companion session: what it flew and how well (truth against its reference)."""

    index: int
    kind: str  # offboard | mission
    mission: int | None  # index into MISSIONS
    exit_code: int | None
    sim_start_s: float
    fly_start_s: float
    fly_end_s: float
    max_pos_error_m: float
    rms_pos_error_m: float
    max_pos_error_settled_m: float  # after the first SETTLE_S of FLY (offboard: the ellipse
    # starts at speed from the held start, a step in the reference's velocity)
    closest_m: tuple[float, ...] = ()  # mission: closest true approach to each point


@dataclass(frozen=True)
class SoakReport:
    sim_s: float
    wall_s: float
    offboard_fly_s: float
    mission_fly_s: float
    sessions: tuple[SessionFigures, ...]
    processes: tuple[ProcessFigures, ...]
    windows: tuple[WindowFigures, ...]
    peer_stalls: int  # times the plant went on without a companion
    plant_log_tail: str = ""
    notes: tuple[str, ...] = field(default=())  # the last STATUSTEXTs the GCS heard


# ------------------------------------------------------------------------------------------
# ground station (pymavlink, the plant's GCS link)
# ------------------------------------------------------------------------------------------


class Gcs:
    """A minimal ground station: follows the plant's time, mode and armed state, uploads
    missions and sets parameters (blocking, with retries)."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255,
                                               source_component=190, dialect="common")
        self.time_s = 0.0  # the plant's simulated time (ATTITUDE / LOCAL_POSITION_NED)
        self.custom_mode = 0
        self.armed = False
        self.texts: list[str] = []
        self._beat = -math.inf

    def pump(self, types: tuple[str, ...] = ()) -> list:
        """Read everything waiting; return the messages whose type is in ``types``."""
        now = time.monotonic()
        if now - self._beat >= 1.0 and self.conn.last_address is not None:
            self.conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            self._beat = now
        out = []
        while True:
            msg = self.conn.recv_msg()
            if msg is None:
                return out
            t = msg.get_type()
            if msg.get_srcSystem() != 1 or msg.get_srcComponent() != 1:
                continue
            if t in ("ATTITUDE", "LOCAL_POSITION_NED"):
                self.time_s = max(self.time_s, msg.time_boot_ms * 1e-3)
            elif t == "HEARTBEAT":
                self.custom_mode = msg.custom_mode
                self.armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            elif t == "STATUSTEXT":
                self.texts.append(f"{self.time_s:.1f} {msg.text}")
            if t in types:
                out.append(msg)

    def upload(self, points: tuple, timeout_s: float = 20.0) -> None:
        """Upload ``points`` ((n, e, d) m, hold s) as NAV_WAYPOINTs, altitude above home."""
        proj = MapProjection(PX4_SITL_HOME)
        items = []
        for seq, ((n, e, d), hold) in enumerate(points):
            lat, lon = proj.reproject(n, e)
            items.append(MissionItem(seq, FRAME_REL_ALT_INT, M.MAV_CMD_NAV_WAYPOINT,
                                     int(seq == 0), 1, hold, 0.1, 0.0, math.nan,
                                     round(lat * 1e7), round(lon * 1e7), -d))
        count = M.MAVLink_mission_count_message(1, 1, len(items), 0)
        self.conn.mav.send(count)
        deadline = time.monotonic() + timeout_s
        last = time.monotonic()
        while time.monotonic() < deadline:
            for msg in self.pump(("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK")):
                if msg.target_system != 255:
                    continue
                last = time.monotonic()
                if msg.get_type() == "MISSION_ACK":
                    if msg.type != M.MAV_MISSION_ACCEPTED:
                        raise FlightError(f"mission upload refused: MISSION_ACK {msg.type}")
                    return
                self.conn.mav.send(items[msg.seq].to_message(1, 1))
            if time.monotonic() - last > 2.0:  # nothing asked for: start again
                self.conn.mav.send(count)
                last = time.monotonic()
            time.sleep(0.005)
        raise FlightError("mission upload: no MISSION_ACK")

    def set_param(self, name: str, value: float, timeout_s: float = 10.0) -> None:
        msg = M.MAVLink_param_set_message(1, 1, name.encode(), value, M.MAV_PARAM_TYPE_REAL32)
        deadline = time.monotonic() + timeout_s
        sent = -math.inf
        while time.monotonic() < deadline:
            if time.monotonic() - sent > 1.0:
                self.conn.mav.send(msg)
                sent = time.monotonic()
            for pv in self.pump(("PARAM_VALUE",)):
                if pv.param_id == name and abs(pv.param_value - value) <= 1e-3 * abs(value):
                    return
            time.sleep(0.01)
        raise FlightError(f"PARAM_SET {name} = {value}: no echo")

    def close(self) -> None:
        self.conn.close()


# ------------------------------------------------------------------------------------------
# the run
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Session:
    index: int
    kind: str
    mission: int | None
    name: str
    log: Path
    timing_dir: Path
    sim_start_s: float
    exit_code: int | None


def _wait_session(procs: _Processes, name: str, gcs: Gcs, timeout_s: float,
                  on_fly: object = None) -> int | None:
    """Wait for companion ``name`` to exit, pumping the GCS; ``on_fly()`` once the plant is
    in OFFBOARD with the clock 5 s past the session's start (the mission upload)."""
    p = procs.procs[name]
    t_enter = gcs.time_s
    deadline = time.monotonic() + timeout_s
    while p.poll() is None:
        if time.monotonic() > deadline:
            raise FlightError(f"{name} did not finish within {timeout_s:g} s wall")
        procs.check_alive("plant", "bridge")
        gcs.pump()
        if on_fly is not None and gcs.custom_mode == _OFFBOARD and gcs.time_s > t_enter + 5.0:
            on_fly()  # type: ignore[operator]
            on_fly = None
        time.sleep(0.05)
    return p.returncode


_OFFBOARD = 6 << 16  # PX4 custom main mode OFFBOARD in HEARTBEAT.custom_mode


def run_soak(sim_s: float, out: Path, *, offboard_s: float | None = None,
             window_s: float = 60.0, missions_in_row: int = 2, scenario: str = "sitl",
             log: Callable[[str], None] = print) -> SoakReport:
    """Fly the soak for ``sim_s`` simulated seconds into the run folder ``out``; returns the
    figures (also written to ``out/soak.json``). ``offboard_s``: simulated s per offboard
    session (default sim_s / 4, at least 60); ``missions_in_row``: mission sessions after
    each offboard session (the missions A, B, A, … in turn)."""
    if not (math.isfinite(sim_s) and sim_s >= 120.0):
        raise ValueError(f"sim_s = {sim_s!r}: at least 120 s (an offboard and a mission)")
    offboard_s = max(60.0, sim_s / 4.0) if offboard_s is None else offboard_s
    out.mkdir(parents=True, exist_ok=True)
    wall0 = time.monotonic()
    p_onb, p_comp, p_gcs, p_api = free_udp_ports(4)
    plant = [*_script("sitl-plant"), "--scenario", scenario, "--lockstep",
             "--lockstep-peer", "1:191", "--peer-timeout", f"{PEER_TIMEOUT_S:g}",
             "--onboard", f"udpout://127.0.0.1:{p_onb}", "--gcs", f"udpout://127.0.0.1:{p_gcs}",
             "--api", f"udpout://127.0.0.1:{p_api}", "--truth", str(out / "truth.csv"),
             "--duration", f"{sim_s + 600.0:g}"]
    bridge = [*_script("mavlink-bridge"), "--autopilot", f"udpin://127.0.0.1:{p_onb}",
              "--endpoint", f"companion=udpin://127.0.0.1:{p_comp}",
              "--stats-file", str(out / "bridge_stats.json")]
    comp0 = [*_script("companion"), "--connect", f"udpout://127.0.0.1:{p_comp}",
             "--mode", "attitude", "--lockstep"]
    procs = _Processes(out)
    sampler = ProcSampler()
    gcs = Gcs(p_gcs)
    sessions: list[_Session] = []
    old_env = os.environ.get(TIMING_ENV)
    try:
        os.environ[TIMING_ENV] = str(out)
        sampler.pids["plant"] = procs.start("plant", plant).pid
        sampler.pids["bridge"] = procs.start("bridge", bridge).pid
        sampler.start()
        time.sleep(0.3)
        procs.check_alive("plant", "bridge")
        uploaded: list[int] = []  # the missions uploaded (index into MISSIONS), in order

        def _prepare() -> None:  # during an offboard session: parameters, the next mission
            if not uploaded:
                gcs.set_param("BAT1_CAPACITY", 50000.0)
                log(f"soak: t = {gcs.time_s:.1f} s, BAT1_CAPACITY set")
            k = len(uploaded) % len(MISSIONS)
            gcs.upload(MISSIONS[k])
            uploaded.append(k)
            log(f"soak: t = {gcs.time_s:.1f} s, mission {'AB'[k]} uploaded")

        kind = "offboard"
        in_row = 0  # missions flown since the last offboard session
        while True:
            remaining = sim_s - gcs.time_s
            if kind == "mission" and remaining < MIN_MISSION_ROOM_S:
                kind = "offboard"  # no room for the mission: the last offboard session
            if kind == "offboard":
                last = remaining - offboard_s < MIN_MISSION_ROOM_S + 30.0
                dur = max(remaining - 15.0, 10.0) if last else offboard_s
                args = ["--trajectory", str(ELLIPSE), "--duration", f"{dur:.1f}"]
                mission = None
            else:
                mission = uploaded[-1]
                args = ["--trajectory", "mission"]
                last = False
            k = len(sessions)
            name = f"companion_{k}"
            tdir = out / name
            tdir.mkdir(exist_ok=True)
            os.environ[TIMING_ENV] = str(tdir)
            clog = out / f"{name}.csv"
            t_start = gcs.time_s
            log(f"soak: t = {t_start:.1f} s, session {k}: {kind}"
                + (f" {'AB'[mission]}" if mission is not None else f" {dur:.0f} s"))
            sampler.pids[name] = procs.start(name, [*comp0, *args, "--log", str(clog)]).pid
            # the next session's mission is uploaded while this one flies (not after the
            # last one, nor after the last mission of a row)
            want = not last and (kind == "offboard" or in_row + 1 < missions_in_row)
            n_up = len(uploaded)
            timeout = (dur if kind == "offboard" else 300.0) + 180.0
            code = _wait_session(procs, name, gcs, timeout, _prepare if want else None)
            sessions.append(_Session(k, kind, mission, name, clog, tdir, t_start, code))
            if code != 0:
                tail = (out / f"{name}.log").read_text(encoding="utf-8")[-1500:]
                raise FlightError(f"{name} exited with {code}:\n{tail}")
            if last or gcs.time_s >= sim_s - 20.0:
                break
            in_row = in_row + 1 if kind == "mission" else 0
            kind = "mission" if len(uploaded) > n_up else "offboard"
        # the plant's clock stands still without a companion: time to stop
    finally:
        sampler.stop()
        procs.stop_all()
        gcs.close()
        if old_env is None:
            os.environ.pop(TIMING_ENV, None)
        else:
            os.environ[TIMING_ENV] = old_env
    wall = time.monotonic() - wall0
    raw = {"wall_s": wall, "window_s": window_s, "texts": gcs.texts[-20:],
           "sessions": [{**asdict(s), "log": s.log.name, "timing_dir": s.timing_dir.name}
                        for s in sessions],  # file names in ``out``
           "samples": sampler.samples}
    (out / "raw.json").write_text(json.dumps(raw), encoding="utf-8")
    return reanalyse(out)


def reanalyse(out: Path, window_s: float | None = None) -> SoakReport:
    """The figures of the run in ``out`` from its raw samples (``out/raw.json``), written to
    ``out/soak.json``."""
    raw = json.loads((out / "raw.json").read_text(encoding="utf-8"))
    sessions = [_Session(**{**d, "log": out / Path(d["log"]).name,
                            "timing_dir": out / Path(d["timing_dir"]).name})
                for d in raw["sessions"]]
    samples = {k: [tuple(x) for x in v] for k, v in raw["samples"].items()}
    report = analyse(out, sessions, samples, window_s or raw["window_s"], raw["wall_s"],
                     tuple(raw["texts"]))
    (out / "soak.json").write_text(json.dumps(_plain(asdict(report)), indent=1),
                                   encoding="utf-8")
    return report


def _plain(x: object) -> object:
    """``x`` as standard JSON values (NaN → null)."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(float(x)) else None
    return x


# ------------------------------------------------------------------------------------------
# analysis
# ------------------------------------------------------------------------------------------


def _plant_timing(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(sim s, wall s) after each plant control step (the timing rows "p")."""
    sim, wall = [], []
    with open(path, encoding="ascii") as fh:
        for line in fh:
            if line.startswith("p,"):
                f = line.split(",")
                if len(f) == 4:
                    sim.append(float(f[1]))
                    wall.append(float(f[3]))
    return np.array(sim), np.array(wall)


def _companion_timing(folder: Path) -> np.ndarray:
    """rows (wall sent s, cycle s) of one companion session's timing file."""
    path = folder / "companion_timing.csv"
    if not path.exists():
        return np.zeros((0, 2))
    rows = []
    with open(path, encoding="ascii") as fh:
        for line in fh:
            f = line.split(",")
            if len(f) == 4:
                rows.append((float(f[2]), float(f[3])))
    return np.array(rows).reshape(-1, 2)


def _fit_slope(t_s: np.ndarray, y: np.ndarray) -> float:
    if t_s.size < 3 or np.ptp(t_s) <= 0.0:
        return math.nan
    return float(np.polyfit(t_s, y, 1)[0])


def analyse(out: Path, sessions: list[_Session],
            samples: dict[str, list[tuple[float, float, int]]], window_s: float,
            wall_s: float, texts: tuple[str, ...]) -> SoakReport:
    """The figures from the run folder's files and the (wall s, CPU s, RSS kB) samples per
    process."""
    sim, wall = _plant_timing(out / "plant_timing.csv")
    if sim.size < 2:
        raise FlightError("no plant timing rows")
    # wall → simulated time (the plant's step times; monotonic in both)
    order = np.argsort(wall, kind="stable")
    w_sorted, s_sorted = wall[order], sim[order]

    def to_sim(w: np.ndarray) -> np.ndarray:
        return np.interp(w, w_sorted, s_sorted)

    t_end = float(sim[-1])
    # -- processes
    procs: list[ProcessFigures] = []
    for name, rows in samples.items():
        a = np.array(rows)
        a = a[a[:, 2] > 0] if a.size else a  # an exited, unreaped process has no VmRSS
        if a.shape[0] < 2:
            continue
        ts = to_sim(a[:, 0])
        rss = a[:, 2] / 1024.0
        t0 = float(ts[0])
        keep = ts >= t0 + WARMUP_S
        if np.count_nonzero(keep) < 3:
            keep = np.ones_like(keep)
        slope = _fit_slope(ts[keep], rss[keep]) * 600.0
        procs.append(ProcessFigures(name, t0, float(ts[-1]), float(rss[keep][0]),
                                    float(rss[-1]), float(rss.max()), slope,
                                    float(a[-1, 1])))
    # -- tracking, per session (truth read once)
    _, tcols, truth = read_csv_rows(out / "truth.csv", truth_columns(8))
    tc = {c: i for i, c in enumerate(tcols)}
    tpos = truth[:, [tc["pos_n_m"], tc["pos_e_m"], tc["pos_d_m"]]]
    tick = {int(k): i for i, k in enumerate(np.round(truth[:, 0] / CONTROL_DT_S))}
    fly_t: list[np.ndarray] = []
    fly_e: list[np.ndarray] = []
    figs: list[SessionFigures] = []
    for s in sessions:
        phases, rows = read_flight_log(s.log)
        fly = rows[rows[:, 1] == phases.index("fly")]
        pairs = [(i, tick.get(int(k))) for i, k in enumerate(np.round(fly[:, 0]
                                                                     / CONTROL_DT_S))]
        ii = np.array([i for i, j in pairs if j is not None], dtype=int)
        jj = np.array([j for _, j in pairs if j is not None], dtype=int)
        if ii.size == 0:
            figs.append(SessionFigures(s.index, s.kind, s.mission, s.exit_code, s.sim_start_s,
                                       math.nan, math.nan, math.nan, math.nan, math.nan))
            continue
        ref = fly[ii][:, 3:6]
        e = np.linalg.norm(tpos[jj] - ref, axis=1)
        fly_t.append(fly[ii, 0])
        fly_e.append(e)
        closest: tuple[float, ...] = ()
        if s.mission is not None:
            p = tpos[jj]
            closest = tuple(float(np.min(np.linalg.norm(p - np.array(pt), axis=1)))
                            for pt, _ in MISSIONS[s.mission])
        settled = e[fly[ii, 0] >= fly[ii[0], 0] + SETTLE_S]
        figs.append(SessionFigures(s.index, s.kind, s.mission, s.exit_code, s.sim_start_s,
                                   float(fly[ii[0], 0]), float(fly[ii[-1], 0]),
                                   float(e.max()), float(np.sqrt(np.mean(e * e))),
                                   float(settled.max()) if settled.size else math.nan,
                                   closest))
    ft = np.concatenate(fly_t) if fly_t else np.zeros(0)
    fe = np.concatenate(fly_e) if fly_e else np.zeros(0)
    # -- companion cycles, on the simulated clock
    cyc = [_companion_timing(s.timing_dir) for s in sessions]
    cw = np.concatenate([c for c in cyc if c.size]) if any(c.size for c in cyc) else np.zeros(
        (0, 2))
    # a cycle beyond 1 s is not a cycle: this companion's lockstep loop does not mark the
    # cycle's start for the timing hook (then the row holds the bare wall time)
    cw = cw[cw[:, 1] < 1.0]
    c_sim = to_sim(cw[:, 0]) if cw.size else np.zeros(0)
    # -- plant CPU on the simulated clock
    # CPU s against simulated s per process, each from 2 s after its clock started (its
    # start-up — imports, JIT — happens while the clock stands still: left out)
    def curves(names: list[str]) -> list[tuple[np.ndarray, np.ndarray]]:
        out_ = []
        for name in names:
            a = np.array(samples.get(name, []))
            if a.shape[0] >= 2:
                ts = to_sim(a[:, 0])
                keep = ts >= ts[0] + 2.0
                if np.count_nonzero(keep) >= 2:
                    out_.append((ts[keep], a[keep, 1]))
        return out_

    def rate(cs: list[tuple[np.ndarray, np.ndarray]], t0: float, t1: float) -> float:
        """CPU s per simulated s over [t0, t1] of the processes running then."""
        cpu = span = 0.0
        for ts, c in cs:
            a, b = max(t0, ts[0]), min(t1, ts[-1])
            if b > a:
                cpu += float(np.interp(b, ts, c) - np.interp(a, ts, c))
                span += b - a
        return cpu / span if span > 0.0 else math.nan

    plant_cpu, bridge_cpu = curves(["plant"]), curves(["bridge"])
    comp_cpu = curves([s.name for s in sessions])

    windows: list[WindowFigures] = []
    step_ms = np.diff(wall) * 1e3
    t0 = 0.0
    while t0 < t_end - 1.0:
        t1 = min(t0 + window_s, t_end)
        m = (sim[1:] >= t0) & (sim[1:] < t1)
        if np.count_nonzero(m) < 10:
            t0 = t1
            continue
        idx = np.nonzero(m)[0]
        w_span = wall[idx[-1] + 1] - wall[idx[0]]
        s_span = sim[idx[-1] + 1] - sim[idx[0]]
        cm = (c_sim >= t0) & (c_sim < t1)
        em = (ft >= t0) & (ft < t1)
        windows.append(WindowFigures(
            t0, t1, float(w_span / s_span) if s_span > 0 else math.nan,
            float(np.median(step_ms[m])), float(np.percentile(step_ms[m], 99)),
            rate(plant_cpu, t0, t1), rate(comp_cpu, t0, t1), rate(bridge_cpu, t0, t1),
            float(np.median(cw[cm, 1]) * 1e6) if np.any(cm) else math.nan,
            float(np.sqrt(np.mean(fe[em] ** 2))) if np.any(em) else math.nan))
        t0 = t1
    plant_log = (out / "plant.log").read_text(encoding="utf-8", errors="replace")
    off = sum(f.fly_end_s - f.fly_start_s for f in figs if f.kind == "offboard"
              and math.isfinite(f.fly_start_s))
    mis = sum(f.fly_end_s - f.fly_start_s for f in figs if f.kind == "mission"
              and math.isfinite(f.fly_start_s))
    # logged when it happens (the plant waiting for a companion after the last session is
    # stopped within 5 s, before its 30 s peer timeout, so that wait is not one)
    stalls = plant_log.count("did not answer within")
    return SoakReport(t_end, wall_s, off, mis, tuple(figs), tuple(procs), tuple(windows),
                      stalls, plant_log[-1500:], texts)


# ------------------------------------------------------------------------------------------
# summary
# ------------------------------------------------------------------------------------------


def drift(report: SoakReport, n: int = 3) -> dict[str, tuple[float, float]]:
    """(first, last) medians over the first and last ``n`` full windows, per loop figure."""
    full = [w for w in report.windows if w.t1_s - w.t0_s > 0.99 * (report.windows[0].t1_s
                                                                    - report.windows[0].t0_s)]
    n = max(1, min(n, len(full) // 2))
    first, last = full[:n], full[-n:]
    out = {}
    for f in ("wall_per_sim_s", "step_ms_median", "step_ms_p99", "plant_cpu_per_sim_s",
              "companion_cpu_per_sim_s", "bridge_cpu_per_sim_s", "companion_cycle_us_median",
              "rms_pos_error_m"):
        a = [getattr(w, f) for w in first if math.isfinite(getattr(w, f))]
        b = [getattr(w, f) for w in last if math.isfinite(getattr(w, f))]
        out[f] = (float(np.median(a)) if a else math.nan, float(np.median(b)) if b else math.nan)
    return out


def table(report: SoakReport) -> str:
    lines = [f"soak: {report.sim_s / 60:.1f} simulated min in {report.wall_s / 60:.1f} min "
             f"wall ({report.sim_s / report.wall_s:.2f}x), {len(report.sessions)} companion "
             f"sessions; FLY offboard {report.offboard_fly_s:.0f} s, missions "
             f"{report.mission_fly_s:.0f} s; plant without its peer {report.peer_stalls} "
             "time(s)", "",
             f"{'process':<14} {'t0-t1 (sim s)':>15} {'RSS start':>10} {'end':>7} {'max':>7} "
             f"{'slope MiB/10min':>16} {'CPU s':>7}"]
    for p in report.processes:
        lines.append(f"{p.name:<14} {p.sim_start_s:7.0f}-{p.sim_end_s:<7.0f} "
                     f"{p.rss_start_mib:10.1f} {p.rss_end_mib:7.1f} {p.rss_max_mib:7.1f} "
                     f"{p.rss_slope_mib_per_10min:16.2f} {p.cpu_s:7.1f}")
    lines += ["", f"{'session':<8} {'kind':<10} {'fly s':>7} {'max e_p m':>10} "
              f"{'settled':>8} {'rms e_p m':>10}  closest to mission points (m)"]
    for s in report.sessions:
        kind = s.kind + ("" if s.mission is None else " " + "AB"[s.mission])
        lines.append(f"{s.index:<8} {kind:<10} {s.fly_end_s - s.fly_start_s:7.1f} "
                     f"{s.max_pos_error_m:10.4f} {s.max_pos_error_settled_m:8.4f} "
                     f"{s.rms_pos_error_m:10.4f}  "
                     + " ".join(f"{c:.3f}" for c in s.closest_m))
    d = drift(report)
    lines += ["", "loop per window (first vs last 3 windows, medians):"]
    for k, (a, b) in d.items():
        lines.append(f"  {k:<27} {a:10.4g} -> {b:10.4g}")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim-minutes", type=float, default=30.0)
    ap.add_argument("--out", type=Path, default=None, help="run folder (default: temporary)")
    ap.add_argument("--offboard-s", type=float, default=None,
                    help="simulated s per offboard session (default: a quarter of the soak)")
    ap.add_argument("--window-s", type=float, default=60.0,
                    help="simulated s per loop-time window (default 60)")
    ap.add_argument("--scenario", default="sitl")
    ap.add_argument("--reanalyse", type=Path, default=None, metavar="DIR",
                    help="only recompute the figures of the run in DIR")
    args = ap.parse_args()
    if args.reanalyse is not None:
        print(table(reanalyse(args.reanalyse, args.window_s)))
        return 0
    out = args.out or Path(tempfile.mkdtemp(prefix="soak_"))
    report = run_soak(args.sim_minutes * 60.0, out, offboard_s=args.offboard_s,
                      window_s=args.window_s, scenario=args.scenario)
    print(table(report))
    print(f"\nfigures: {out / 'soak.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
