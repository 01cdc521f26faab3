#!/usr/bin/env python3
"""Instructions per companion cycle and per plant control step, counted by valgrind (issue 5).

    .venv/bin/python benchmarks/cycle_instructions.py [--cycles 2000]

The wall-clock figures of this machine move by up to 2x from one hour to the next, so a
change of a few per cent in the cycle's cost cannot be seen in them, even in interleaved A/B
runs. The number of instructions the CPU executes for the same work does not move:
``valgrind --tool=callgrind`` counts them, the same to ~0.1 % from run to run whatever else
the machine is doing (it runs the program ~50x slower, so it measures cost, not time).

Two workloads of benchmarks/companion_cycle.py, each in its own process under callgrind,
with counting switched on (``callgrind_control -i on``) only around the measured part, after
the flight has reached the FLY part of the helix and the start-up heap is frozen:

- ``alone``: the companion's whole step, fed the datagrams a plant sent it (``--alone``);
- ``pair``: the plant's control step and the companion's step, alternately, in one process
  (the plant with its onboard link only, as in companion_cycle.py: no ground links).

Printed: instructions per cycle of each, and their difference, the plant's control step (with
the in-memory links' delivery). ``PYTHONHASHSEED=0`` keeps dict and set layouts the same from
run to run. Compare two trees with ``PYTHONPATH=TREE`` as for the other benchmarks.
"""

from __future__ import annotations

import argparse
import gc
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _wait_for(path: Path, proc: subprocess.Popen | None = None, timeout_s: float = 600.0
              ) -> None:
    t_end = time.monotonic() + timeout_s
    while not path.exists():
        if proc is not None and proc.poll() is not None:
            raise SystemExit(f"the counted process ended early (exit {proc.returncode})")
        if time.monotonic() > t_end:
            raise SystemExit(f"timed out waiting for {path.name}")
        time.sleep(0.05)


def _child(mode: str, cycles: int, handshake: Path) -> None:
    """The workload: warm up, write ``ready``, wait for ``go``, run ``cycles`` steps, write
    ``done``, wait for ``stop``."""
    sys.path.insert(0, str(HERE))
    from companion_cycle import CyclePair, Replay  # noqa: PLC0415 - the child's workload

    pair: CyclePair | Replay = (Replay("motors", cycles + 300, stop_unread_streams=True)
                                if mode == "alone" else CyclePair("motors"))
    comp = pair.comp

    def cycle() -> None:
        pair.plant_step()
        now = pair.now()
        comp.step(now)

    try:
        pair.fly()
        for _ in range(200):  # warm
            cycle()
        gc.collect()
        gc.freeze()
        (handshake / "ready").touch()
        _wait_for(handshake / "go")
        for _ in range(cycles):
            cycle()
        (handshake / "done").touch()
        _wait_for(handshake / "stop")
    finally:
        pair.close()


def totals_of(callgrind_out: Path) -> int:
    """The ``totals:`` line of a callgrind output file (instructions, Ir)."""
    m = re.search(r"^totals:\s+(\d+)", callgrind_out.read_text(errors="replace"), re.M)
    if m is None:
        raise SystemExit(f"no totals in {callgrind_out}")
    return int(m.group(1))


def count(mode: str, cycles: int) -> int:
    """Instructions per cycle of ``mode`` (one process under callgrind)."""
    with tempfile.TemporaryDirectory(prefix="cycle_instructions_") as tmp:
        d = Path(tmp)
        out = d / "callgrind.out"
        cmd = ["valgrind", "--tool=callgrind", "--instr-atstart=no",
               f"--callgrind-out-file={out}", sys.executable, str(Path(__file__).resolve()),
               "--child", mode, "--cycles", str(cycles), "--handshake", str(d)]
        env = dict(os.environ, PYTHONHASHSEED="0")
        with open(d / "log", "w") as log:
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
            try:
                _wait_for(d / "ready", proc)
                subprocess.run(["callgrind_control", "-i", "on", str(proc.pid)], check=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                (d / "go").touch()
                _wait_for(d / "done", proc)
                subprocess.run(["callgrind_control", "-i", "off", str(proc.pid)], check=True,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                (d / "stop").touch()
                if proc.wait(timeout=120) != 0:
                    raise SystemExit(f"{mode}: exit {proc.returncode}:\n"
                                     + (d / "log").read_text()[-2000:])
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
        return round(totals_of(out) / cycles)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=2000)
    ap.add_argument("--alone-only", action="store_true",
                    help="only the companion's step (half the time: for A/B of its code)")
    ap.add_argument("--child", choices=("alone", "pair"), help=argparse.SUPPRESS)
    ap.add_argument("--handshake", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args.child, args.cycles, args.handshake)
        return
    missing = [t for t in ("valgrind", "callgrind_control") if shutil.which(t) is None]
    if missing:
        raise SystemExit(f"needs {' and '.join(missing)} (Debian: apt install valgrind)")
    alone = count("alone", args.cycles)
    print(f"instructions per cycle (callgrind, {args.cycles} cycles of the FLY part, motors, "
          "NDOB, unread streams stopped):")
    print(f"  companion step, alone (replayed datagrams)  {alone:9,d}")
    if args.alone_only:
        return
    pair = count("pair", args.cycles)
    print(f"  plant control step + companion step         {pair:9,d}")
    print(f"  difference: the plant's control step        {pair - alone:9,d}")


if __name__ == "__main__":
    main()
