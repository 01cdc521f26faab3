#!/usr/bin/env python3
"""Real-time closed loop over MAVLink at 250 Hz (issue 5, benchmark 4).

    .venv/bin/python benchmarks/realtime_loop.py [--scenario paper] [--out DIR]

Flies ``sitl-flight --realtime --scenario paper --controller ndob`` (sitl_plant.flight.
fly_mavlink, realtime=True): the plant in real time (no --lockstep), the bridge, the companion
on its own 250 Hz wall clock. The plant and the companion write timing rows
(``NDOB_TIMING_DIR``, off by default: mavlink_bridge.connection.timing_log), all in
CLOCK_MONOTONIC, which the processes of one machine share:

- plant, after each control step's telemetry went out: the ATTITUDE it carried (time_boot_ms)
  and the wall time; and for each offboard setpoint read: its frame sequence number and the
  wall time the plant's loop read it;
- companion, for each setpoint sent: the newest ATTITUDE it had (time_boot_ms), the frame's
  sequence number, the wall time sent and its cycle time (from the poll that began the step
  — receive and decode — through EKF and control to the setpoint encoded and sent).

Joined on the sequence number, each command gives the latency from the publication of the
sample it answers to (a) its sending by the companion — the loop's latency up to the wire,
the bridge adds one loopback hop each way — and (b) its reading by the plant's loop, which
reads between control steps only (so (b) includes the wait for the next plant step).
The latency and the dropped steps are also split by the sample's step: at a whole second,
at another tenth, or any other (where the plant's 1, 5 and 10 Hz streams fall due).
Dropped/late cycles: plant control steps that got no new command since the previous one,
and companion cycles more than 1.5 periods after the previous one, per 10 000. Companion
CPU (% of one core) and resident memory from /proc. Floors: p99 ≤ 2 ms, 0 dropped in 10 000,
companion cycle ≤ 200 µs p99.

With ``--rt-priority``, host-stall probes (benchmarks/host_stalls.py: one process per CPU,
no project code, SCHED_FIFO 10 above the loop's, waking every 1 ms) run beside the flight;
each dropped step and late companion cycle is checked against the stalls they saw (a wake
over 0.5 ms late), and the share of all steps that chance alone would attribute is printed.
``--cpus 1``: the processes on one CPU (their ``--cpus``), so that a stall of that CPU stops
them all, which the plant's catch-up absorbs (sitl_plant.mav.process.CATCH_UP_GAP).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from floors import report
from host_stalls import StallProbe, in_stall

from mavlink_bridge.connection import TIMING_ENV
from sitl_plant import flight
from sitl_plant.scenario import load_scenario

CLK_TCK = os.sysconf("SC_CLK_TCK")


def proc_cpu_rss(pid: int) -> tuple[float, int] | None:
    """(user + system CPU s, resident set kB) of process ``pid`` from /proc, None if gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            stat = fh.read()
        with open(f"/proc/{pid}/status", encoding="ascii", errors="replace") as fh:
            status = fh.read()
    except OSError:
        return None
    fields = stat[stat.rfind(b")") + 2:].split()
    rss = 0
    for line in status.splitlines():
        if line.startswith("VmRSS:"):
            rss = int(line.split()[1])
    return (int(fields[11]) + int(fields[12])) / CLK_TCK, rss


class ProcSampler:
    """(wall, CPU s, RSS kB) of each started process, sampled at 10 Hz."""

    def __init__(self) -> None:
        self.pids: dict[str, int] = {}
        self.samples: dict[str, list[tuple[float, float, int]]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(0.1):
            now = time.monotonic()
            for name, pid in list(self.pids.items()):
                r = proc_cpu_rss(pid)
                if r is not None:
                    self.samples.setdefault(name, []).append((now, *r))

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def window(self, name: str, w0: float, w1: float) -> tuple[float, int]:
        """(CPU % of one core over [w0, w1], max RSS kB in it)."""
        s = [x for x in self.samples.get(name, []) if w0 <= x[0] <= w1]
        if len(s) < 2:
            return float("nan"), 0
        return (s[-1][1] - s[0][1]) / (s[-1][0] - s[0][0]) * 100.0, max(x[2] for x in s)


class StealSampler:
    """The machine's steal time (/proc/stat, jiffies: time the hypervisor ran something else
    on our virtual CPUs) against CLOCK_MONOTONIC, sampled every 2 ms: is a pause of the loop
    a pause of the whole virtual machine?"""

    def __init__(self) -> None:
        self.samples: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    @staticmethod
    def steal_jiffies() -> int | None:
        try:
            with open("/proc/stat", "rb") as fh:
                fields = fh.readline().split()
        except OSError:
            return None
        return int(fields[8]) if len(fields) > 8 else None

    def _run(self) -> None:
        while not self._stop.wait(0.002):
            s = self.steal_jiffies()
            if s is not None:
                self.samples.append((time.monotonic(), s))

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def stolen_s(self, t0: float, t1: float) -> float:
        """Steal time (s, all CPUs) counted between the samples around [t0, t1]."""
        if len(self.samples) < 2:
            return float("nan")
        t = np.array([s[0] for s in self.samples])
        j = np.array([s[1] for s in self.samples])
        i0 = max(int(np.searchsorted(t, t0)) - 1, 0)
        i1 = min(int(np.searchsorted(t, t1)), len(t) - 1)
        return float(j[i1] - j[i0]) / CLK_TCK


def _read(path: Path) -> list[list[str]]:
    return [line.split(",") for line in path.read_text().splitlines() if line]


def pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if a.size else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--out", type=Path, default=None, help="run folder (default: temporary)")
    ap.add_argument("--rt-priority", type=int, default=None, metavar="N",
                    help="run the three processes under SCHED_FIFO at priority N")
    ap.add_argument("--direct", action="store_true",
                    help="the companion on the plant's onboard link (no bridge in its path)")
    ap.add_argument("--cpus", default=None, metavar="LIST",
                    help="run the processes on these CPUs only (their --cpus), e.g. 1")
    ap.add_argument("--no-stall-probe", action="store_true",
                    help="without the host stall probes (host_stalls.py) beside the run")
    args = ap.parse_args()
    sc = load_scenario(args.scenario)
    out = args.out or Path(tempfile.mkdtemp(prefix="realtime_loop_"))
    folder = out / "ndob"
    folder.mkdir(parents=True, exist_ok=True)
    sampler = ProcSampler()
    start = flight._Processes.start

    def _start(self, name, argv):  # record each process's pid for the sampler
        p = start(self, name, argv)
        sampler.pids[name] = p.pid
        return p

    flight._Processes.start = _start  # type: ignore[method-assign]
    old_env = os.environ.get(TIMING_ENV)
    os.environ[TIMING_ENV] = str(folder)
    sampler.start()
    steal = StealSampler()
    steal.start()
    # host stalls, seen by probes with no project code above the loop's priority (under
    # SCHED_OTHER they would also see the loop's own long cycles: no attribution then)
    probe = None
    if args.rt_priority is not None and not args.no_stall_probe:
        probe = StallProbe(period_s=0.001, threshold_s=0.0005,
                           priority=min(args.rt_priority + 10, 99))
        probe.start()
    run = None
    try:
        run = flight.fly_mavlink(sc, "ndob", folder, realtime=True,
                                 rt_priority=args.rt_priority, cpus=args.cpus,
                                 direct=args.direct)
    except flight.FlightError as exc:  # the timing rows are still worth reading
        print(f"the flight failed: {str(exc).splitlines()[0]}")
    finally:
        sampler.stop()
        steal.stop()
        stalls = probe.stop() if probe is not None else None
        if stalls is not None:
            (folder / "host_stalls.csv").write_text(
                "".join(f"{x.cpu},{x.due_s:.6f},{x.woke_s:.6f}\n" for x in stalls))
        flight._Processes.start = start  # type: ignore[method-assign]
        if old_env is None:
            del os.environ[TIMING_ENV]
        else:
            os.environ[TIMING_ENV] = old_env
    plant = _read(folder / "plant_timing.csv")
    comp = np.array([[float(x) for x in r] for r in _read(folder / "companion_timing.csv")])
    pub = {int(r[2]): float(r[3]) for r in plant if r[0] == "p" and r[2] != "-1"}
    # each step: its sim time and the wall time its telemetry went out
    sims, steps = np.array([(float(r[1]), float(r[3])) for r in plant if r[0] == "p"]).T
    reads = [(int(r[2]), float(r[3])) for r in plant if r[0] == "c"]
    # the measured window: the companion's setpoint stream, less 1 s at either end
    w0, w1 = comp[0, 2] + 1.0, comp[-1, 2] - 1.0
    # each step's phase in the plant's 1 s stream cycle (0 = the step at a whole second)
    period = sc.control_dt_s
    per_s = round(1.0 / period)
    phase_of = {int(r[2]): round(float(r[1]) / period) % per_s
                for r in plant if r[0] == "p" and r[2] != "-1"}
    lat_send, lat_read, read_phase = [], [], []
    j = 0
    for att_ms, seq, sent, _cycle in comp:
        if not w0 <= sent <= w1:
            continue
        while j < len(reads) and reads[j][1] < sent:
            j += 1  # a read before the send belongs to an earlier command
        k = j
        while k < len(reads) and k < j + 4 and reads[k][0] != int(seq):
            k += 1
        t_pub = pub.get(int(att_ms))
        if t_pub is None:
            continue
        lat_send.append(sent - t_pub)
        if k < len(reads) and reads[k][0] == int(seq):
            lat_read.append(reads[k][1] - t_pub)
            read_phase.append(phase_of[int(att_ms)])
            j = k + 1
    ls, lr = np.array(lat_send) * 1e3, np.array(lat_read) * 1e3
    # plant steps in the window without a new command since the previous step
    in_w = (steps >= w0) & (steps <= w1)
    st = steps[in_w]
    # how far each step is behind the wall clock's schedule (s; the median taken as on time)
    behind = steps - sims
    behind = np.maximum(behind - np.median(behind), 0.0)[in_w]
    rw = np.array([r[1] for r in reads])
    fresh = np.diff(np.searchsorted(rw, st))
    n_steps = fresh.size
    dropped = int(np.sum(fresh == 0))
    # each dropped step: was the virtual machine's CPU stolen in the 50 ms before it?
    drop_t = st[1:][fresh == 0]
    in_steal = sum(1 for t in drop_t if steal.stolen_s(t - 0.05, t) > 0.0)
    cw = comp[(comp[:, 2] >= w0) & (comp[:, 2] <= w1)]
    gaps = np.diff(cw[:, 2])
    late_c = int(np.sum(gaps > 1.5 * period))
    if stalls is not None:
        # a dropped step: its command was due between the last step's sample and this step,
        # or, for a step the plant runs late to catch up after a stall, from a period before
        # its time on the schedule; a late cycle: between the companion's last send and this
        hit = in_stall(stalls, np.minimum(st[:-1], st[1:] - period - behind[1:]), st[1:])
        drop_host = int(np.sum(hit[fresh == 0]))
        chance = float(np.mean(hit)) * 100.0  # of every step: what chance alone attributes
        late_i = np.nonzero(gaps > 1.5 * period)[0]
        late_host = int(np.sum(in_stall(stalls, cw[late_i, 2], cw[late_i + 1, 2])))
        win_stalls = [x for x in stalls if w0 <= x.due_s <= w1]
    cycle = cw[:, 3] * 1e6
    step_gap = np.diff(st) * 1e3
    cpu_c, rss_c = sampler.window("companion", w0, w1)
    cpu_p, rss_p = sampler.window("plant", w0, w1)
    cpu_b, rss_b = sampler.window("bridge", w0, w1)
    per10k = 10000.0 / max(n_steps, 1)
    print(f"{args.scenario}/ndob (motors) over MAVLink in real time, "
          f"{'companion on the plant directly' if args.direct else 'through the bridge'}"
          f"{f', SCHED_FIFO {args.rt_priority}' if args.rt_priority else ''}"
          f"{f', on CPUs {args.cpus}' if args.cpus else ''}; "
          f"run folder {folder}")
    print(f"window {w1 - w0:.1f} s wall: {n_steps} plant steps, {cw.shape[0]} companion "
          f"setpoints, {lr.size} matched")
    print(f"latency sample published → command sent by the companion (ms): "
          f"p50 {pct(ls, 50):.3f}  p99 {pct(ls, 99):.3f}  max {np.max(ls):.3f}")
    print(f"latency sample published → command read by the plant's loop (ms): "
          f"p50 {pct(lr, 50):.3f}  p99 {pct(lr, 99):.3f}  max {np.max(lr):.3f}")
    variant = ("direct" if args.direct else "through the bridge") + (
        f", CPUs {args.cpus}" if args.cpus else "") + (
        f", SCHED_FIFO {args.rt_priority}" if args.rt_priority else "")
    report("realtime_p99_ms", pct(lr, 99), variant, f"max {np.max(lr):.2f} ms")
    report("realtime_dropped_per_10k", dropped * per10k, variant,
           f"{dropped} in {n_steps} steps")
    print(f"plant steps without a new command: {dropped} ({dropped * per10k:.1f} per 10 000); "
          f"companion cycles late (> 1.5 periods): {late_c} "
          f"({late_c * 10000.0 / max(gaps.size, 1):.1f} per 10 000)")
    print(f"steal time (the hypervisor ran something else on this VM's CPUs) in the window: "
          f"{steal.stolen_s(w0, w1) * 1e3:.0f} ms; dropped steps with steal in the 50 ms "
          f"before them: {in_steal} of {dropped}")
    if stalls is not None:
        print(f"host stalls (probes with no project code, one per CPU, SCHED_FIFO above the "
              f"loop's, late > 0.5 ms) in the window: {len(win_stalls)}, longest "
              f"{max((x.late_s for x in win_stalls), default=0.0) * 1e3:.1f} ms; dropped "
              f"steps in one (or in the period after it): {drop_host} of {dropped} (of all "
              f"steps: {chance:.1f} %); late companion cycles in one: {late_host} of {late_c}")
    # by the sample's step: at a whole second, at another tenth, or any other (the plant's
    # 1, 5 and 10 Hz streams fall due on the first two; an unstaggered link's all together)
    rph = np.array(read_phase)
    dph = np.round(sims[in_w][:-1][fresh == 0] / period).astype(int) % per_s
    for name, sel, dsel in (
            ("whole seconds", rph == 0, dph == 0),
            ("other tenths", (rph % (per_s // 10) == 0) & (rph != 0),
             (dph % (per_s // 10) == 0) & (dph != 0)),
            ("other steps", rph % (per_s // 10) != 0, dph % (per_s // 10) != 0)):
        v = lr[sel]
        print(f"  samples at {name}: {v.size}, sample → command read p50 "
              f"{pct(v, 50) if v.size else math.nan:.3f}  max "
              f"{np.max(v) if v.size else math.nan:.3f} ms; dropped after one: {int(dsel.sum())}")
    print(f"plant step period (ms): p50 {pct(step_gap, 50):.3f}  p99 {pct(step_gap, 99):.3f}  "
          f"max {np.max(step_gap):.3f}")
    print(f"companion cycle (receive+decode, EKF, control, encode+send) (µs): "
          f"p50 {pct(cycle, 50):.0f}  p99 {pct(cycle, 99):.0f}  max {np.max(cycle):.0f}")
    print(f"CPU (% of one core) / RSS: companion {cpu_c:.1f} % / {rss_c / 1024:.1f} MiB, "
          f"plant {cpu_p:.1f} % / {rss_p / 1024:.1f} MiB, bridge {cpu_b:.1f} % / "
          f"{rss_b / 1024:.1f} MiB")
    if run is not None:
        print(f"max e_p {run.metrics.max_pos_error_m:.4f} m, rms e_p "
              f"{run.metrics.rms_pos_error_m:.4f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
