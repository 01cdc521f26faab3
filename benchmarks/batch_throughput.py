#!/usr/bin/env python3
"""Batch throughput (issue 5): ``paper``-scenario runs per minute for N = 1, 10, 100 (and 1000
with ``--full``), different seeds and disturbance scales, through the Monte Carlo path.

    .venv/bin/python benchmarks/batch_throughput.py [--full] [--ns 1,10,100] [--workers K]
                                                    [--controller ndob] [--scale 0.5:1.5]

Each N is one ``sitl_plant.montecarlo.run_montecarlo`` batch (seeds 1000.., scales drawn per
seed) on a fresh LocalExecutor (process pool of ``--workers``, default os.cpu_count()), so the
pool start-up is in the figure. Prints wall time, runs/min, the per-run wall time inside the
workers, the median CPU seconds per run, the speed-up over N = 1 and the 1-minute load average
(the machine is shared: wall figures under load > cores are inflated; the CPU column is not).
Floor: 1000 runs in ≤ 10 min (≥ 100 runs/min).
"""

from __future__ import annotations

import argparse
import os
import statistics

from floors import report

from sitl_plant.montecarlo import LocalExecutor, parse_scale, run_montecarlo
from sitl_plant.scenario import load_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--controller", default="ndob")
    ap.add_argument("--ns", default="1,10,100", help="comma-separated batch sizes")
    ap.add_argument("--full", action="store_true", help="also N = 1000")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--scale", default="0.5:1.5", help="disturbance scale X or LO:HI")
    args = ap.parse_args()
    sc = load_scenario(args.scenario)
    ns = [int(x) for x in args.ns.split(",")] + ([1000] if args.full else [])
    scale = parse_scale(args.scale)
    print(f"{args.scenario}/{args.controller}: {sc.run.duration_s:g} s simulated per run, "
          f"disturbance scale {args.scale}, {os.cpu_count()} CPUs")
    print(f"{'N':>6} {'workers':>7} {'wall s':>8} {'runs/min':>9} {'run wall s':>14} "
          f"{'run CPU s':>9} {'x N=1':>6} {'load1':>6}")
    print(f"{'':>36} {'(median)':>14} {'(median)':>9}")
    base = None
    for n in ns:
        ex = LocalExecutor(args.workers)
        try:
            rep = run_montecarlo(sc, [args.controller], n, None, seed0=1000, scale=scale,
                                 executor=ex)
        finally:
            ex.close()
        failed = [r["seed"] for r in rep.results if r["metrics"] is None]
        per_run = statistics.median(r["metrics"]["wall_time_s"] for r in rep.results
                                    if r["metrics"] is not None)
        cpu = statistics.median(r["cpu_s"] for r in rep.results)
        rpm = 60.0 * len(rep.results) / rep.wall_s
        base = rpm if base is None else base
        print(f"{n:>6} {min(ex.workers, n):>7} {rep.wall_s:>8.2f} {rpm:>9.1f} {per_run:>14.3f} "
              f"{cpu:>9.3f} {rpm / base:>6.2f} {os.getloadavg()[0]:>6.2f}"
              + (f"  FAILED seeds {failed}" if failed else ""), flush=True)
    last = ns[-1]
    report("batch_1000_min", 1000.0 / rpm, f"N = {last}" if last >= 1000
           else f"from N = {last}'s {rpm:.0f} runs/min", f"{rpm:.1f} runs/min")
    w = args.workers or os.cpu_count() or 1
    print(f"CPU-bound estimate at the last median CPU/run: {60.0 * w / cpu:.0f} runs/min on "
          f"{w} idle cores; 1000 runs in {1000 * cpu / w / 60.0:.1f} min")


if __name__ == "__main__":
    main()
