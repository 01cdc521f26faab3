#!/usr/bin/env python3
"""What this machine does to a fixed piece of Python work: its p99 against its median.

    .venv/bin/python benchmarks/jitter_floor.py [--n 3000] [--work-us 140]

The companion-cycle floor is a p99 (≤ 200 µs). This times one fixed loop of pure-Python
arithmetic (no allocation after the first call, the collector off, no I/O), sized to about
``--work-us`` µs, ``--n`` times: back to back, and with a 4 ms sleep before each (as a 250 Hz
loop waits for its next sample). Its spread is the machine's, not the code's: interrupts,
the hypervisor, caches and clocks after a sleep. A cycle of median m can expect a p99 near
m times the ratio printed here; or, since a slow repetition is one that something outside
the process hit, and the hit costs about the same whatever the work is, near m plus the
p99 − p50 printed here.

Then the interruptions themselves: a loop that only reads the clock, for ``--gaps-s`` (3 s),
records every gap over 15 µs between two reads (the process did not run): how many a
second, their sizes, the share of the time they take, and when they come in the 4 ms
period of the kernel's 250 Hz tick (CONFIG_HZ here), in 0.25 ms bins of CLOCK_MONOTONIC.
"""

from __future__ import annotations

import argparse
import gc
import time

import numpy as np


def _work(n: int) -> float:
    s = 0.0
    for i in range(n):
        s += i * 0.5
    return s


def _iterations_for(work_us: float) -> int:
    """Loop length that takes about ``work_us`` µs here (median of a few trials)."""
    n = 1000
    trials = []
    for _ in range(21):
        t0 = time.perf_counter()
        _work(n)
        trials.append(time.perf_counter() - t0)
    per_iter = float(np.median(trials)) / n
    return max(1, round(work_us * 1e-6 / per_iter))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=3000)
    ap.add_argument("--work-us", type=float, default=140.0)
    ap.add_argument("--gaps-s", type=float, default=3.0)
    args = ap.parse_args()
    gc.disable()
    iters = _iterations_for(args.work_us)
    for label, pause_s in (("back to back", 0.0), ("after a 4 ms sleep", 0.004)):
        ts = np.empty(args.n)
        for k in range(args.n):
            if pause_s:
                time.sleep(pause_s)
            t0 = time.perf_counter()
            _work(iters)
            ts[k] = time.perf_counter() - t0
        us = ts * 1e6
        p50, p90, p99 = np.percentile(us, [50, 90, 99])
        print(f"fixed work, {label:18s}: p50 {p50:6.0f} µs  p90 {p90:6.0f}  p99 {p99:6.0f}  "
              f"max {us.max():6.0f}  p99/p50 {p99 / p50:.2f}  p99 - p50 {p99 - p50:4.0f} µs")
    if args.gaps_s > 0:
        gap_census(args.gaps_s)


def gap_census(seconds: float) -> None:
    """Print the gaps over 15 µs of a loop reading the clock for ``seconds``."""
    clock = time.monotonic_ns
    starts, sizes = [], []
    last = clock()
    end = last + int(seconds * 1e9)
    while last < end:
        now = clock()
        if now - last > 15_000:
            starts.append(last)
            sizes.append(now - last)
        last = now
    t_ms = np.array(starts, dtype=float) * 1e-6
    d_us = np.array(sizes, dtype=float) * 1e-3
    if d_us.size == 0:
        print("interruptions over 15 µs: none")
        return
    big = d_us >= 60.0
    print(f"interruptions of a loop on the clock, over 15 µs: {d_us.size / seconds:.0f}/s "
          f"(≥ 60 µs: {big.sum() / seconds:.0f}/s), size p50 {np.median(d_us):.0f} µs, "
          f"p90 {np.percentile(d_us, 90):.0f}, max {d_us.max():.0f}; "
          f"{d_us.sum() / (seconds * 1e4):.1f} % of the time")
    for label, sel in (("all", np.ones(d_us.size, bool)), ("≥ 60 µs", big)):
        hist = np.histogram(t_ms[sel] % 4.0, bins=16, range=(0.0, 4.0))[0]
        print(f"  {label:8s} by phase in 4 ms (0.25 ms bins): {' '.join(map(str, hist))}")


if __name__ == "__main__":
    main()
