#!/usr/bin/env python3
"""Run every issue-5 benchmark in one go, one after the other, and keep their output.

    python3 tools/dev.py bench [--full] [--rt-priority N] [--out DIR]

Each benchmark runs as its own process (a fresh interpreter: no benchmark warms another's
caches) with its default arguments; its output is echoed and written to DIR/<name>.txt as it
comes, with the load average before and after (the machine is shared: compare figures
within one run); DIR/machine.txt records the machine's settings first (benchmarks/
machine.py). ``--full`` adds the long ones: batch throughput with N = 1000 (about 10 min
on 2 idle cores). ``--rt-priority N`` runs the real-time loop under SCHED_FIFO. The soak
(benchmarks/soak.py, 15 min) is an issue-6 figure and is run on its own.
RotorPy's anchor needs the bench extra (``.venv/bin/pip install -e '.[bench]'``); without it
that benchmark reports the missing package and the others go on.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

from floors import ENV, read_results, summary_markdown, summary_rows
from machine import blas_kernel, describe

HERE = Path(__file__).resolve().parent


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="also batch throughput at N = 1000")
    ap.add_argument("--rt-priority", type=int, default=None, metavar="N")
    ap.add_argument("--out", type=Path, default=None,
                    help="output folder (default runs/bench-<UTC time>)")
    args = ap.parse_args()
    out = args.out or HERE.parent / "runs" / time.strftime("bench-%Y%m%dT%H%M%SZ", time.gmtime())
    out.mkdir(parents=True, exist_ok=True)
    rt = [] if args.rt_priority is None else ["--rt-priority", str(args.rt_priority)]
    results = out / "results.jsonl"  # each benchmark's headline figures (floors.report)
    results.write_text("", encoding="utf-8")
    # the settings the figures depend on (the same code moves up to 1.6x with the hour)
    machine = "\n".join(describe(os.environ, blas=blas_kernel())) + "\n"
    (out / "machine.txt").write_text(machine, encoding="utf-8")
    print(f"=== machine (also in {out / 'machine.txt'}):\n{machine}", end="", flush=True)
    plan = [
        ("step_costs", []),
        ("plant_costs", []),
        ("companion_cycle", []),
        ("companion_cycle", ["--all-streams"]),
        ("companion_cycle", ["--alone"]),
        ("companion_cycle", ["--alone", "--wait-us", "3800", "--cpu-latency"]),
        ("cycle_instructions", []),
        ("jitter_floor", []),
        ("handover_floor", []),
        ("codec_costs", []),
        ("cache_penalty", []),
        ("realtime_factor", []),
        ("rotorpy_anchor", []),
        ("batch_throughput", ["--full"] if args.full else []),
        ("lockstep_factor", ["--repeat", "3"]),
        ("lockstep_factor", ["--direct", "--repeat", "3"]),
        ("lockstep_timeline", []),
        ("realtime_loop", rt),
        ("realtime_loop", [*rt, "--direct"]),
        # the three processes on one CPU: a stall of that CPU stops them all, which the
        # plant's catch-up absorbs; on two, a stall of the companion's alone drops steps
        ("realtime_loop", [*rt, "--cpus", "1"]),
        ("realtime_loop", [*rt, "--direct", "--cpus", "1"]),
        ("host_stalls", [] if args.rt_priority is None
         else ["--rt-priority", str(min(args.rt_priority + 10, 99))]),
    ]
    failed = []
    for name, extra in plan:
        tags = "".join("_" + a.lstrip("-") for a in extra
                       if a in ("--direct", "--all-streams", "--alone", "--wait-us", "--cpus"))
        path = out / f"{name}{tags}.txt"
        cmd = [sys.executable, str(HERE / f"{name}.py"), *extra]
        print(f"\n=== {name}: {' '.join(cmd[1:])} (load {_load()})", flush=True)
        t0 = time.monotonic()
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(f"# {' '.join(cmd)}\n# load before: {_load()}\n")
            fh.flush()
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    text=True, env=dict(os.environ, MPLBACKEND="Agg",
                                                        **{ENV: str(results)}))
            assert proc.stdout is not None
            for line in proc.stdout:
                sys.stdout.write(line)
                fh.write(line)
                fh.flush()
            rc = proc.wait()
            fh.write(f"# exit {rc}, {time.monotonic() - t0:.1f} s wall, load after: {_load()}\n")
        if rc != 0:
            failed.append(name)
    table = summary_markdown(summary_rows(read_results(results)))
    (out / "summary.md").write_text(table, encoding="utf-8")
    print(f"\nagainst the floors (also in {out / 'summary.md'}):\n{table}")
    print(f"outputs in {out}" + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
