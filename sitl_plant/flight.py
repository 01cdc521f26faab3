"""``sitl-flight`` over MAVLink: plant, bridge and companion as separate processes.

For each controller, in a run folder ``OUT/<controller>/``::

    sitl-plant  --scenario S --lockstep --lockstep-peer 1:191 --scenario-start T0 ...
        ⇅ udp (the plant's onboard link)
    mavlink-bridge --autopilot udpin://… --endpoint companion=udpin://… [--endpoint gcs=…]
        ⇅ udp
    companion --trajectory S.toml --gains S.toml --start-at T0 --duration D --lockstep ...

``ndob`` is the companion's NDOB cascade (``--mode motors``: the eight rotor commands, with the
scenario's gains; or ``attitude``: SET_ATTITUDE_TARGET into the autopilot's attitude loop,
with the companion's default gains); ``pid`` is the
autopilot's own PX4-style cascade (with the scenario's tuned gains) flying the same trajectory
from the companion's offboard position/velocity/acceleration setpoints.

The vehicle starts on the ground at the local origin, takes off in OFFBOARD, climbs to the
trajectory's start and holds it; at simulation time ``T0`` (:data:`SCENARIO_START_S`) the
trajectory and the scenario's disturbances start together, so that trajectory time is the
scenario's time, as in the in-process run. The plant logs the ground truth, the companion its
reference and estimate, both on the autopilot's clock; they are joined on time into the run
log of the in-process runner (same columns, same metrics, same plots), with ``t_s`` the
trajectory time.

Lockstep (default): the plant waits each control step for the companion's TIMESYNC answer
(deterministic for a seed). ``realtime``: everything on the wall clock, and the bridge also
serves a ground station on 14550 (QGroundControl, MAVProxy) to watch. Every process started
is stopped on success, error or Ctrl-C.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from companion.flightlog import COLUMNS as FLIGHT_COLUMNS
from companion.flightlog import read_csv_rows, read_flight_log
from companion.geometry import wrap_pi
from companion.params import ConfigError
from sitl_plant.logs import RunLog, run_columns
from sitl_plant.metrics import RunMetrics, compute_metrics
from sitl_plant.scenario import Scenario
from sitl_plant.truthlog import truth_columns

if TYPE_CHECKING:
    from mavlink_bridge.transport import LinkImpairment

SCENARIO_START_S = 25.0  # take-off, climb to the start (≤ 10 m) and settle fit in this
GCS_URL = "udpout://127.0.0.1:14550"
MODES = ("motors", "attitude")
#: which way the companion link's impairment acts: both ways, or only the bridge's sends to
#: the companion (telemetry) or to the autopilot (the companion's setpoints and commands)
LINK_DIRECTIONS = ("both", "to-companion", "to-autopilot")


class FlightError(RuntimeError):
    """A MAVLink run did not produce a flight (a process failed or timed out)."""


@dataclass(frozen=True)
class MavlinkRun:
    controller: str
    mode: str  # what the companion sent: motors | attitude | position
    log: RunLog
    metrics: RunMetrics
    folder: Path
    exit_codes: dict[str, int | None]


def free_udp_ports(n: int) -> list[int]:
    """n distinct loopback UDP ports that were free a moment ago (bound at once, released)."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _script(name: str) -> list[str]:
    """The console script ``name`` of this installation (next to this Python)."""
    exe = Path(sys.executable).with_name(name)
    if exe.exists():
        return [str(exe)]
    module = {"sitl-plant": "sitl_plant.mav.process", "mavlink-bridge": "mavlink_bridge.cli",
              "companion": "companion.process"}[name]
    return [sys.executable, "-m", module]


class _Processes:
    """Processes started for one run; :meth:`stop_all` ends every one (SIGINT, then kill)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.procs: dict[str, subprocess.Popen] = {}
        self._files: list = []

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        out = open(self.folder / f"{name}.log", "w", encoding="utf-8")  # noqa: SIM115
        self._files.append(out)
        out.write(" ".join(argv) + "\n")
        out.flush()
        p = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, start_new_session=True)
        self.procs[name] = p
        return p

    def check_alive(self, *names: str) -> None:
        for n in names:
            p = self.procs[n]
            if p.poll() is not None:
                tail = (self.folder / f"{n}.log").read_text(encoding="utf-8")[-800:]
                raise FlightError(f"{n} exited with {p.returncode}:\n{tail}")

    def stop_all(self, timeout_s: float = 5.0) -> dict[str, int | None]:
        for p in self.procs.values():
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGINT)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + timeout_s
        codes: dict[str, int | None] = {}
        for name, p in self.procs.items():
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait()
            codes[name] = p.returncode
        for f in self._files:
            f.close()
        return codes


def link_impairment_args(link: LinkImpairment, direction: str = "both",
                         seed: int = 1) -> list[str]:
    """``mavlink-bridge`` options impairing the companion's path through the bridge: its
    ``companion`` link (packets the bridge sends to the companion) and/or its ``autopilot``
    link (packets it sends to the autopilot: on that path, the companion's), ``direction``
    one of :data:`LINK_DIRECTIONS`. The bridge's reordering delay is its fixed 50 ms."""
    if direction not in LINK_DIRECTIONS:
        raise ConfigError(f"link direction {direction!r}: one of {', '.join(LINK_DIRECTIONS)}")
    names = {"both": ("companion", "autopilot"), "to-companion": ("companion",),
             "to-autopilot": ("autopilot",)}[direction]
    out: list[str] = []
    for option, value in (("--loss", link.loss), ("--duplicate", link.duplicate),
                          ("--reorder", link.reorder), ("--latency-ms", link.latency_s * 1e3),
                          ("--jitter-ms", link.jitter_s * 1e3)):
        if value > 0.0:
            for name in names:
                out += [option, f"{name}={value:.12g}"]
    if out:
        out += ["--seed", str(seed)]
    return out


def companion_mode(controller: str, mode: str) -> str:
    """What the companion sends for ``controller``: NDOB in ``mode``; PID → position."""
    return "position" if controller == "pid" else mode


def fly_mavlink(scenario: Scenario, controller: str, folder: Path, *, mode: str = "motors",
                seed: int | None = None, realtime: bool = False,
                scenario_start_s: float = SCENARIO_START_S, timeout_s: float | None = None,
                gcs_url: str | None = None,
                link: LinkImpairment | None = None, link_direction: str = "both",
                link_seed: int = 1, companion_args: tuple[str, ...] = (),
                rt_priority: int | None = None, cpus: str | None = None,
                direct: bool = False) -> MavlinkRun:
    """Fly ``scenario`` with ``controller`` through the three processes; the run folder
    ``folder`` gets every process's log, the .tlog, the truth and companion CSVs.
    ``link``: loss, duplicates, reordering, latency and jitter the bridge injects on the
    companion's path (``link_direction``, seeded with ``link_seed``;
    :func:`link_impairment_args`); wall-clock delays act in simulated time only with
    ``realtime``. ``companion_args``: extra ``companion`` options (e.g. its link
    health thresholds). ``rt_priority``: the three processes under SCHED_FIFO at this
    priority (``--rt-priority``; needs root or CAP_SYS_NICE); ``cpus``: all of them on these
    CPUs only (``--cpus``, e.g. "1"). ``direct``: the companion on the
    plant's onboard link itself, as PX4 SITL serves MAVSDK on its own MAVLink instance (udp
    14540), with no bridge in its path; a ground station (``gcs_url``) gets the plant's GCS
    link. No link impairment then (the bridge injects it)."""
    if controller not in ("ndob", "pid"):
        raise ValueError(f"controller {controller!r}: ndob or pid")
    if mode not in MODES:
        raise ValueError(f"mode {mode!r}: one of {', '.join(MODES)}")
    if direct and link is not None:
        raise ValueError("a link impairment needs the bridge in the companion's path "
                         "(not direct)")
    folder.mkdir(parents=True, exist_ok=True)
    duration = scenario.run.duration_s
    wall0 = time.perf_counter()
    p_onboard, p_comp, p_gcs, p_api = free_udp_ports(4)
    source = scenario.source
    cmode = companion_mode(controller, mode)
    if direct:  # the plant sends to the companion's port (PX4 SITL → MAVSDK on 14540)
        gcs = gcs_url or (GCS_URL if realtime else f"udpout://127.0.0.1:{p_gcs}")
        links = ["--onboard", f"udpout://127.0.0.1:{p_comp}", "--gcs", gcs]
    else:
        links = ["--onboard", f"udpout://127.0.0.1:{p_onboard}",
                 "--gcs", f"udpout://127.0.0.1:{p_gcs}"]
    plant = [*_script("sitl-plant"), "--scenario", source, *links,
             "--api", f"udpout://127.0.0.1:{p_api}",
             "--tlog", str(folder / "flight.tlog"), "--truth", str(folder / "truth.csv"),
             "--scenario-start", f"{scenario_start_s:g}", "--tuned-pid",
             "--duration", f"{scenario_start_s + duration + 5.0:g}"]
    if seed is not None:
        plant += ["--seed", str(seed)]
    if not realtime:
        plant += ["--lockstep", "--lockstep-peer", "1:191"]
    bridge = [*_script("mavlink-bridge"), "--autopilot", f"udpin://127.0.0.1:{p_onboard}",
              "--endpoint", f"companion=udpin://127.0.0.1:{p_comp}",
              "--stats-file", str(folder / "bridge_stats.json")]
    if link is not None:
        bridge += link_impairment_args(link, link_direction, link_seed)
    if realtime or gcs_url:
        bridge += ["--endpoint", f"gcs={gcs_url or GCS_URL}"]
    comp = [*_script("companion"),
            "--connect", f"{'udpin' if direct else 'udpout'}://127.0.0.1:{p_comp}",
            "--mode", cmode, "--controller", "ndob" if controller == "ndob" else "pid",
            "--trajectory", source,
            "--start-at", f"{scenario_start_s:g}", "--duration", f"{duration:g}",
            "--log", str(folder / "companion.csv")]
    if cmode == "motors":
        # The scenario's NDOB gains are tuned with the NDOB's own attitude loop; on the
        # autopilot's slower attitude loop (attitude mode) that position loop oscillates, so
        # attitude mode keeps the companion's default gains (docs/companion.md).
        comp += ["--gains", source]
    if not realtime:
        comp.append("--lockstep")
    if direct or not (realtime or gcs_url):
        # nothing else reads the companion's path (no ground station on the bridge)
        comp.append("--stop-unread-streams")
    comp += list(companion_args)
    if rt_priority is not None:
        for cmd in (plant, bridge, comp):
            cmd += ["--rt-priority", str(rt_priority)]
    if cpus is not None:
        for cmd in (plant, bridge, comp):
            cmd += ["--cpus", cpus]
    servers = ("plant",) if direct else ("plant", "bridge")
    procs = _Processes(folder)
    if timeout_s is None:
        # lockstep runs faster than real time; real time takes what it takes, plus margin
        timeout_s = 600.0 if not realtime else scenario_start_s + duration + 60.0
    try:
        if direct:
            c = procs.start("companion", comp)  # listening before the plant sends
            time.sleep(0.2)
            procs.start("plant", plant)
        else:
            procs.start("plant", plant)
            procs.start("bridge", bridge)
            time.sleep(0.2)
            procs.check_alive(*servers)
            c = procs.start("companion", comp)
        deadline = time.monotonic() + timeout_s
        while c.poll() is None:
            if time.monotonic() > deadline:
                raise FlightError(f"companion did not finish within {timeout_s:g} s wall")
            procs.check_alive(*servers)
            time.sleep(0.05)
    finally:
        codes = procs.stop_all()
    if codes.get("companion") != 0:
        tail = (folder / "companion.log").read_text(encoding="utf-8")[-800:]
        raise FlightError(f"companion exited with {codes.get('companion')}:\n{tail}")
    log = join_logs(scenario, folder / "truth.csv", folder / "companion.csv",
                    folder / f"{controller}.csv")
    metrics = compute_metrics(log, scenario.metrics, controller, time.perf_counter() - wall0)
    return MavlinkRun(controller, cmode, log, metrics, folder, codes)


def join_logs(scenario: Scenario, truth_csv: Path, companion_csv: Path,
              out_csv: Path | None = None) -> RunLog:
    """The FLY part of a MAVLink run as an in-process run log (:func:`run_columns`), ``t_s``
    = trajectory time: the plant's truth and the companion's rows joined on the control tick.
    """
    af = scenario.airframe
    _, tcols, truth = read_csv_rows(truth_csv, truth_columns(af.n_rotors))
    phases, comp = read_flight_log(companion_csv)
    fly = phases.index("fly")
    comp = comp[comp[:, 1] == fly]
    if comp.shape[0] == 0:
        raise FlightError(f"{companion_csv}: the companion never flew the trajectory")
    dt = scenario.control_dt_s
    ti = {int(k): i for i, k in enumerate(np.round(truth[:, 0] / dt))}
    rows = [(i, ti.get(int(k))) for i, k in enumerate(np.round(comp[:, 0] / dt))]
    rows = [(i, j) for i, j in rows if j is not None]
    tc = {c: k for k, c in enumerate(tcols)}
    cc = {c: k for k, c in enumerate(FLIGHT_COLUMNS)}
    ned, frd = ("n", "e", "d"), ("x", "y", "z")
    # Each run-log column, in order: (True, truth column) or (False, companion column);
    # t_s, the errors and the attitude setpoint are filled in below.
    src: list[tuple[bool, int]] = [(False, cc["t_traj_s"])]
    src += [(True, tc[f"pos_{a}_m"]) for a in ned] + [(True, tc[f"vel_{a}_m_s"]) for a in ned]
    src += [(True, tc[c]) for c in ("roll_rad", "pitch_rad", "yaw_rad", "p_rad_s", "q_rad_s",
                                    "r_rad_s")]
    src += [(False, cc[f"ref_pos_{a}_m"]) for a in ned]
    src += [(False, cc[f"ref_vel_{a}_m_s"]) for a in ned]
    sp_at = len(src)
    src += [(False, cc[c]) for c in ("roll_sp_rad", "pitch_sp_rad", "yaw_sp_rad")]
    src += [(False, cc[f"est_pos_{a}_m"]) for a in ned]
    src += [(False, cc[f"est_vel_{a}_m_s"]) for a in ned]
    src += [(False, cc[c]) for c in ("est_roll_rad", "est_pitch_rad", "est_yaw_rad",
                                     "thrust_req_n")]
    src += [(False, cc[f"tau_req_{a}_nm"]) for a in frd]
    src += [(True, tc["thrust_n"])] + [(True, tc[f"tau_{a}_nm"]) for a in frd]
    src += [(True, tc[f"rotor{k}_rad_s"]) for k in range(af.n_rotors)]
    src += [(True, tc[f"dp_true_{a}_m_s2"]) for a in ned]
    src += [(False, cc[f"dp_hat_{a}_m_s2"]) for a in ned]
    src += [(True, tc[f"deta_true_{a}_rad_s2"]) for a in frd]
    src += [(False, cc[f"deta_hat_{a}_rad_s2"]) for a in frd]
    src += [(True, tc[f"wind_{a}_m_s"]) for a in ned]
    ap_sp = [tc[c] for c in ("ap_roll_sp_rad", "ap_pitch_sp_rad", "ap_yaw_sp_rad")]
    pos_at, ref_at, eul_at = 1, 13, 7
    cols = run_columns(af.n_rotors)
    assert len(src) + 2 == len(cols)
    log = RunLog(cols, len(rows), out_csv)
    for i, j in rows:
        tr, cr = truth[j], comp[i]
        row = np.array([tr[k] if from_truth else cr[k] for from_truth, k in src] + [0.0, 0.0])
        if not np.all(np.isfinite(row[sp_at:sp_at + 3])):
            # position setpoints: the attitude setpoint is the autopilot's attitude loop's
            row[sp_at:sp_at + 3] = tr[ap_sp]
        sp = row[sp_at:sp_at + 3]
        row[-2] = np.linalg.norm(row[pos_at:pos_at + 3] - row[ref_at:ref_at + 3])
        row[-1] = (float(np.sqrt(np.sum(wrap_pi(row[eul_at:eul_at + 3] - sp) ** 2)))
                   if np.all(np.isfinite(sp)) else math.nan)
        log.append(row)
    log.close()
    return log
