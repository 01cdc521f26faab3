#!/usr/bin/env python3
"""Host stalls: how often does this machine stop every program on it for milliseconds?

    .venv/bin/python benchmarks/host_stalls.py [--seconds 40] [--rt-priority N]

One probe process per CPU, pinned to it, under SCHED_FIFO when ``--rt-priority`` is given
(above any process at a lower priority, so only the kernel or the hypervisor can hold it
back), wakes every ``--period-ms`` (2 ms) at absolute deadlines of CLOCK_MONOTONIC and records
each wake later than ``--threshold-ms`` (1 ms): (deadline, wake). No project code runs in it.
A 250 Hz loop cannot keep its rate through such a stall, whatever its code: this is the
floor of the real-time benchmark's dropped cycles on this machine. Prints the stalls per CPU,
those seen on every CPU at once (the whole virtual machine paused), the longest, the rate
per 10 000 periods of 4 ms, and their phase in a 100 ms cycle.

:class:`StallProbe` runs the same probes beside another measurement
(benchmarks/realtime_loop.py): which of its late cycles fell in a host stall.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Stall:
    """A probe's wake later than the threshold: ``due_s`` its deadline, ``woke_s`` when it ran
    (CLOCK_MONOTONIC, s). The probe did not run in [due_s, woke_s]."""

    cpu: int
    due_s: float
    woke_s: float

    @property
    def late_s(self) -> float:
        return self.woke_s - self.due_s


def probe(cpu: int, period_s: float, threshold_s: float, priority: int | None) -> None:
    """The probe process: wake every ``period_s`` on ``cpu`` until stdin closes, then print
    the late wakes as JSON [[due, woke], …]."""
    os.sched_setaffinity(0, {cpu})
    if priority is not None:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    os.set_blocking(sys.stdin.fileno(), False)
    late: list[tuple[float, float]] = []
    due = time.monotonic() + period_s
    n = 0
    while True:
        wait = due - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        now = time.monotonic()
        if now - due > threshold_s:
            late.append((due, now))
        # the next deadline after now: a stall is one late wake, not a burst of them
        due += period_s * max(1, int((now - due) / period_s) + 1)
        n += 1
        if n % 50 == 0:
            try:
                if os.read(sys.stdin.fileno(), 1) == b"":
                    break  # the parent closed our stdin: done
            except BlockingIOError:
                pass
    print(json.dumps(late))


class StallProbe:
    """The probes (one per CPU) as child processes, from :meth:`start` to :meth:`stop`."""

    def __init__(self, *, period_s: float = 0.002, threshold_s: float = 0.001,
                 priority: int | None = None) -> None:
        self.period_s, self.threshold_s, self.priority = period_s, threshold_s, priority
        self.cpus = sorted(os.sched_getaffinity(0))
        self._procs: list[subprocess.Popen] = []

    def start(self) -> None:
        for cpu in self.cpus:
            argv = [sys.executable, __file__, "--probe", str(cpu), "--period-ms",
                    str(self.period_s * 1e3), "--threshold-ms", str(self.threshold_s * 1e3)]
            if self.priority is not None:
                argv += ["--rt-priority", str(self.priority)]
            self._procs.append(subprocess.Popen(argv, stdin=subprocess.PIPE,
                                                stdout=subprocess.PIPE, text=True))

    def stop(self) -> list[Stall]:
        """End the probes; every stall they saw, by deadline."""
        out: list[Stall] = []
        for cpu, p in zip(self.cpus, self._procs, strict=True):
            assert p.stdin is not None and p.stdout is not None
            p.stdin.close()
            text = p.stdout.read()
            p.wait(timeout=10)
            if p.returncode != 0:
                raise RuntimeError(f"stall probe on CPU {cpu} exited with {p.returncode}")
            out += [Stall(cpu, d, w) for d, w in json.loads(text)]
        self._procs = []
        return sorted(out, key=lambda s: s.due_s)


def in_stall(stalls: list[Stall], t0_s: np.ndarray, t1_s: np.ndarray) -> np.ndarray:
    """For each interval [t0_s[i], t1_s[i]] (s, CLOCK_MONOTONIC): did a stall overlap it?"""
    t0_s, t1_s = np.asarray(t0_s, dtype=float), np.asarray(t1_s, dtype=float)
    if not stalls:
        return np.zeros(t1_s.shape, dtype=bool)
    due = np.array([s.due_s for s in stalls])
    order = np.argsort(due)
    due = due[order]
    woke_max = np.maximum.accumulate(np.array([s.woke_s for s in stalls])[order])
    k = np.searchsorted(due, t1_s, side="right")  # the stalls that began by t1
    return (k > 0) & (woke_max[np.maximum(k - 1, 0)] >= t0_s)


def all_cpu(stalls: list[Stall], n_cpus: int) -> list[Stall]:
    """The stalls that overlap a stall on every other CPU (the whole machine paused)."""
    out = []
    for s in stalls:
        cpus = {o.cpu for o in stalls if o.due_s <= s.woke_s and o.woke_s >= s.due_s}
        if len(cpus) == n_cpus:
            out.append(s)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--period-ms", type=float, default=2.0)
    ap.add_argument("--threshold-ms", type=float, default=1.0)
    ap.add_argument("--rt-priority", type=int, default=None, metavar="N")
    ap.add_argument("--probe", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.probe is not None:
        probe(args.probe, args.period_ms * 1e-3, args.threshold_ms * 1e-3, args.rt_priority)
        return 0
    sp = StallProbe(period_s=args.period_ms * 1e-3, threshold_s=args.threshold_ms * 1e-3,
                    priority=args.rt_priority)
    sp.start()
    t0 = time.monotonic()
    time.sleep(args.seconds)
    t1 = time.monotonic()
    stalls = sp.stop()
    n = len(sp.cpus)
    whole = all_cpu(stalls, n)
    periods = (t1 - t0) / 0.004
    print(f"host stalls over {t1 - t0:.1f} s, {n} probes (one per CPU, "
          f"{'SCHED_FIFO ' + str(args.rt_priority) if args.rt_priority else 'SCHED_OTHER'}), "
          f"wake every {args.period_ms:g} ms, late > {args.threshold_ms:g} ms counted:")
    for cpu in sp.cpus:
        mine = [s.late_s * 1e3 for s in stalls if s.cpu == cpu]
        print(f"  CPU {cpu}: {len(mine)} stalls, longest {max(mine, default=0.0):.1f} ms, "
              f"{sum(mine):.0f} ms in all")
    # one stall of the whole machine is seen once per CPU: count it once
    events = [s for s in whole if s.cpu == sp.cpus[0]]
    print(f"  on every CPU at once (the machine paused): {len(events)}, "
          f"{len(events) * 10000.0 / periods:.1f} per 10 000 periods of 4 ms, longest "
          f"{max((s.late_s * 1e3 for s in events), default=0.0):.1f} ms")
    if events:
        phase = np.array([s.due_s % 0.1 for s in events]) * 1e3
        print(f"  their deadlines' phase in a 100 ms cycle of CLOCK_MONOTONIC (ms): "
              f"{np.array2string(np.sort(phase), precision=1, separator=' ')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
