#!/usr/bin/env python3
"""Real-time factor of the in-process simulation (issue 5): simulated s per wall s.

    .venv/bin/python benchmarks/realtime_factor.py [--scenario paper] [--controller ndob]
                                                   [--runs 3]

Times what ``sitl-flight --inproc --scenario paper --controller ndob`` flies, through
``sitl_plant.runner.run_inproc`` (pre-roll, plant, disturbances, sensors, EKF, controller,
logging; no CSV, no plots), and prints each run and the median. The pre-roll (1 s) is flown
but not counted as simulated time, so the factor is conservative. Floor: ≥ 25× for ``paper``.
The machine is shared and noisy: compare medians within one session.
"""

from __future__ import annotations

import argparse
import statistics
import time

from floors import report

from sitl_plant.runner import run_inproc
from sitl_plant.scenario import load_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--controller", default="ndob")
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    sc = load_scenario(args.scenario)
    run_inproc(sc, args.controller)  # warm-up: imports, caches, CPU clock
    walls, cpus = [], []
    for i in range(args.runs):
        t0, c0 = time.perf_counter(), time.process_time()
        run_inproc(sc, args.controller)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        print(f"run {i + 1}: {sc.run.duration_s:.1f} sim s in {walls[-1]:.3f} wall s "
              f"({cpus[-1]:.3f} CPU s) = {sc.run.duration_s / walls[-1]:.1f}x real time")
    med, med_cpu = statistics.median(walls), statistics.median(cpus)
    # CPU time is the fairer figure on a loaded machine (other processes steal the core).
    print(f"median: {med:.3f} wall s ({med_cpu:.3f} CPU s) for {sc.run.duration_s:.1f} sim s "
          f"= {sc.run.duration_s / med:.1f}x real time ({sc.run.duration_s / med_cpu:.1f}x "
          f"per CPU s) ({args.scenario}/{args.controller})")
    report("inproc_factor", sc.run.duration_s / med, "",
           f"median of {args.runs}: {med:.3f} s wall for {sc.run.duration_s:g} s")


if __name__ == "__main__":
    main()
