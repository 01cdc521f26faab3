#!/usr/bin/env python3
"""Over-MAVLink lockstep real-time factor (issue 5, benchmark 3): simulated s per wall s.

    .venv/bin/python benchmarks/lockstep_factor.py [--scenario paper] [--controller ndob]
                                                   [--mode motors] [--out DIR]
                                                   [--direct] [--repeat N]

Flies what ``sitl-flight --scenario paper --controller ndob`` flies, through
``sitl_plant.flight.fly_mavlink``: sitl-plant, mavlink-bridge and companion as three
processes, the plant waiting each control step for the companion's TIMESYNC answer. Prints

- the whole flight: simulated s (take-off, climb, settle and the scenario) / wall s, from the
  moment the plant's clock starts (the companion joined) to the end of the FLY part;
- the FLY part alone (the scenario's 20 s: trajectory, disturbances);
- per process: CPU s (user + system) and CPU s per simulated s.

Sim time against wall time comes from the plant's .tlog (every frame stamped with simulation
time, flushed each step): a sampler thread records (wall time, tlog size) at 50 Hz, and the
tlog read afterwards maps a size to a simulation time. Floor: ≥ 10× real time.

``--repeat N`` flies N times, one after the other, and ends with the median of each factor:
on this shared machine one flight's factor moves by ±10 % from one minute to the next.
"""

from __future__ import annotations

import argparse
import os
import struct
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from floors import report

from sitl_plant import flight
from sitl_plant.scenario import Scenario, load_scenario

CLK_TCK = os.sysconf("SC_CLK_TCK")


def proc_cpu_s(pid: int) -> float | None:
    """User + system CPU s of process ``pid`` (from /proc/<pid>/stat), None if gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            data = fh.read()
    except OSError:
        return None
    fields = data[data.rfind(b")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime (fields 14, 15)


def tlog_times(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(end offset in bytes, simulation time s) of every frame of a .tlog."""
    data = path.read_bytes()
    ends, times = [], []
    i, n = 0, len(data)
    while i + 9 <= n:
        (t_us,) = struct.unpack_from(">Q", data, i)
        magic = data[i + 8]
        if magic == 0xFD and i + 11 <= n:
            ln = data[i + 9] + 12 + (13 if data[i + 10] & 1 else 0)
        elif magic == 0xFE:
            ln = data[i + 9] + 8
        else:
            raise ValueError(f"{path}: bad frame at byte {i}")
        i += 8 + ln
        ends.append(i)
        times.append(t_us * 1e-6)
    return np.array(ends), np.array(times)


class Sampler:
    """Records the started processes' CPU and the tlog's size against wall time."""

    def __init__(self, tlog: Path) -> None:
        self.tlog = tlog
        self.pids: dict[str, int] = {}
        self.cpu: dict[str, float] = {}
        self.samples: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            now = time.perf_counter()
            try:
                size = self.tlog.stat().st_size
            except OSError:
                size = 0
            self.samples.append((now, size))
            for name, pid in list(self.pids.items()):
                c = proc_cpu_s(pid)
                if c is not None:
                    self.cpu[name] = c

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--controller", default="ndob", choices=("ndob", "pid"))
    ap.add_argument("--mode", default="motors", choices=flight.MODES)
    ap.add_argument("--out", type=Path, default=None, help="run folder (default: temporary)")
    ap.add_argument("--direct", action="store_true",
                    help="the companion on the plant's onboard link (no bridge in the chain)")
    ap.add_argument("--pin", choices=("split", "one"), default=None,
                    help="split: the plant on CPU 0, the companion and the bridge on CPU 1; "
                         "one: every process on CPU 1")
    ap.add_argument("--rt-priority", type=int, default=None, metavar="N",
                    help="the processes under SCHED_FIFO at N, with the CPU latency request "
                         "(mavlink_bridge/sched.py; needs root)")
    ap.add_argument("--repeat", type=int, default=1, metavar="N",
                    help="fly N times and print the medians (default 1)")
    args = ap.parse_args()
    if args.repeat < 1:
        ap.error("--repeat must be at least 1")
    sc = load_scenario(args.scenario)
    out = args.out or Path(tempfile.mkdtemp(prefix="lockstep_factor_"))
    factors = [fly_once(args, sc, out / (args.controller if args.repeat == 1
                                         else f"{args.controller}-{i + 1}"))
               for i in range(args.repeat)]
    whole, fly = np.median([f[0] for f in factors]), np.median([f[1] for f in factors])
    if args.repeat > 1:
        print(f"median of {args.repeat} flights: whole flight {whole:.2f}x, FLY part "
              f"{fly:.2f}x real time (each: "
              + ", ".join(f"{a:.2f}/{b:.2f}" for a, b in factors) + ")")
    report("lockstep_factor", float(whole),
           ("direct" if args.direct else "through the bridge")
           + (f", pinned ({args.pin})" if args.pin else ""),
           f"whole flight, median of {args.repeat}; FLY part {fly:.2f}×")
    return 0


def fly_once(args: argparse.Namespace, sc: Scenario, folder: Path) -> tuple[float, float]:
    """One flight, its figures printed; (whole-flight factor, FLY-part factor)."""
    sampler = Sampler(folder / "flight.tlog")
    start = flight._Processes.start

    def _start(self, name, argv):  # record each process's pid for the sampler
        p = start(self, name, argv)
        sampler.pids[name] = p.pid
        if args.pin and len(os.sched_getaffinity(0)) >= 2:
            os.sched_setaffinity(p.pid, {0} if name == "plant" and args.pin == "split"
                                 else {1})
        return p

    flight._Processes.start = _start  # type: ignore[method-assign]
    sampler.start()
    t0 = time.perf_counter()
    try:
        run = flight.fly_mavlink(sc, args.controller, folder, mode=args.mode,
                                 direct=args.direct, rt_priority=args.rt_priority)
    finally:
        sampler.stop()
        flight._Processes.start = start  # type: ignore[method-assign]
    wall_total = time.perf_counter() - t0
    ends, times = tlog_times(folder / "flight.tlog")
    w = np.array([s[0] - t0 for s in sampler.samples])
    size = np.array([s[1] for s in sampler.samples])
    # sim time reached at each sample: the last frame fully written by then
    k = np.searchsorted(ends, size, side="right") - 1
    sim = np.where(k >= 0, times[np.clip(k, 0, None)], np.nan)

    def wall_at(t_sim: float) -> float:
        j = int(np.argmax(np.nan_to_num(sim, nan=-1.0) >= t_sim - 1e-9))
        return float(w[j])

    t_start = flight.SCENARIO_START_S
    t_end = t_start + sc.run.duration_s
    # the plant's clock starts at 0 when the companion joins; before that the tlog holds
    # only heartbeats at t = 0
    w_clock = wall_at(0.004)
    w_fly0, w_fly1 = wall_at(t_start), wall_at(t_end)
    whole = t_end / (w_fly1 - w_clock)
    fly = sc.run.duration_s / (w_fly1 - w_fly0)
    print(f"{args.scenario}/{args.controller} ({run.mode}) over MAVLink, lockstep, "
          f"{'companion on the plant directly' if args.direct else 'through the bridge'}"
          f"{f', pinned ({args.pin})' if args.pin else ''}"
          f"{f', SCHED_FIFO {args.rt_priority}' if args.rt_priority else ''}; "
          f"run folder {folder}")
    print(f"fly_mavlink wall {wall_total:.2f} s (with start-up, log join and metrics)")
    print(f"whole flight: {t_end:.1f} sim s in {w_fly1 - w_clock:.2f} wall s = {whole:.2f}x "
          f"real time")
    print(f"FLY part:     {sc.run.duration_s:.1f} sim s in {w_fly1 - w_fly0:.2f} wall s = "
          f"{fly:.2f}x real time")
    for name in ("plant", "bridge", "companion"):
        if name not in sampler.pids:
            continue
        c = sampler.cpu.get(name, float("nan"))
        print(f"  {name:9s} CPU {c:6.2f} s = {c / (w_fly1 - w_clock) * 100:5.1f} % of the "
              f"flight's wall time, {c / t_end * 1e3:6.1f} ms CPU per sim s "
              f"({c / (t_end / sc.control_dt_s) * 1e6:5.0f} µs per control step)")
    print(f"max e_p {run.metrics.max_pos_error_m:.4f} m, "
          f"rms e_p {run.metrics.rms_pos_error_m:.4f} m (the flight is unchanged)")
    return whole, fly


if __name__ == "__main__":
    sys.exit(main())
