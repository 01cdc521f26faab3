#!/usr/bin/env python3
"""Where one lockstep step's wall time goes, plant and companion side by side (issue 5).

    .venv/bin/python benchmarks/lockstep_timeline.py [--steps 4000]

Flies the `paper` scenario in lockstep with the companion on the plant's onboard link (as
``sitl-flight --companion-link direct``): ``sitl-plant`` and ``companion`` as processes,
each started through this file with a few of its methods wrapped to record CLOCK_MONOTONIC
marks (comparable across the processes of one machine). Afterwards the marks of ``--steps``
steps of the FLY part are matched step by step and the median of each segment is printed:
the plant's serial part, the hand-over to the companion, the companion's parts, the
hand-over back; each hand-over split into the wake-up and the read that brought the frames
(reading, pymavlink's decode, the delivery). Then the plant's work after its tick (the other
links' telemetry, the truth row, the next step's EKF step made ahead), which overlaps the
companion's step, and how often it was not done when the answer came; and the companion's
link monitor, which steps after its answer is out. The wrappers cost
~1 µs per mark; the flight itself is unchanged.
"""

from __future__ import annotations

import argparse
import pickle
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve()

# (module, attribute path, mark before, mark after) per process
_MARKS = {
    "plant": [("sitl_plant.mav.process", "PlantProcess._await_peer", "wait0", "answer"),
              ("sitl_plant.autopilot.core", "Autopilot.step", "ap0", "ap1"),
              ("sitl_plant.sim", "Simulation.advance", None, "physics"),
              ("sitl_plant.mav.server", "AutopilotServer._publish_common", None, "common"),
              ("sitl_plant.mav.process", "PlantProcess._send_tick", None, "tick"),
              ("sitl_plant.mav.server", "AutopilotServer.poll_links", "pl0", "pl1")],
    "companion": [("mavlink_bridge.connection", "MavConnection.poll", "cp0", "cp1"),
                  ("companion.process", "Companion._receive", "rx0", "rx1"),
                  ("companion.process", "Companion._estimate", None, "ekf"),
                  ("companion.process", "Companion._link_health", "h0", "h1"),
                  ("companion.process", "Companion._setpoint", "sp0", "sp1"),
                  ("companion.process", "Companion._after_command", "answered", None)],
}


def _child(which: str, out: str, argv: list[str]) -> None:
    """Run ``sitl-plant`` or ``companion`` with the marks of ``_MARKS[which]``; write them
    to ``out`` (pickle of (tag, monotonic s) in order) at exit."""
    import atexit
    import importlib

    rec: list[tuple[str, float]] = []
    mono = time.monotonic
    for modname, qual, before, after in _MARKS[which]:
        owner = importlib.import_module(modname)
        *path, name = qual.split(".")
        for p in path:
            owner = getattr(owner, p)
        fn = getattr(owner, name)

        def wrapped(*a, _fn=fn, _b=before, _a=after, **k):
            if _b:
                rec.append((_b, mono()))
            r = _fn(*a, **k)
            if _a:
                rec.append((_a, mono()))
            return r
        setattr(owner, name, wrapped)

    def dump() -> None:
        with open(out, "wb") as fh:
            pickle.dump(rec, fh)
    atexit.register(dump)
    main = importlib.import_module("sitl_plant.mav.process" if which == "plant"
                                   else "companion.process").main
    sys.argv = [which, *argv]
    raise SystemExit(main())


def _series(rec: list[tuple[str, float]], tag: str) -> np.ndarray:
    return np.array([t for k, t in rec if k == tag])


def _before(s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """For each time in ``t``, the last mark of ``s`` before it."""
    i = np.searchsorted(s, t) - 1
    if np.any(i < 0):
        raise SystemExit("marks do not line up")
    return s[i]


def _after(s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """For each time in ``t``, the first mark of ``s`` at or after it."""
    i = np.searchsorted(s, t)
    if np.any(i >= len(s)):
        raise SystemExit("marks do not line up (a process ended early?)")
    return s[i]


def analyse(plant: list, comp: list, steps: int) -> None:
    ans = _series(plant, "answer")
    # from t = 26 s (the FLY part starts at 25 s, the plant's clock at the first answer)
    lo = max(min(6500, len(ans) - steps - 1), 0)
    a = ans[lo:lo + steps]
    ap0 = _after(_series(plant, "ap0"), a)
    ap1 = _after(_series(plant, "ap1"), ap0)
    phys = _after(_series(plant, "physics"), ap1)
    common = _after(_series(plant, "common"), phys)
    tick = _after(_series(plant, "tick"), common)
    rx0 = _after(_series(comp, "rx0"), tick)
    rx1 = _after(_series(comp, "rx1"), rx0)
    ekf = _after(_series(comp, "ekf"), rx1)
    sp0 = _after(_series(comp, "sp0"), ekf)
    sp1 = _after(_series(comp, "sp1"), sp0)
    answered = _after(_series(comp, "answered"), sp1)
    back = _after(ans, answered)
    # the plant's work after its tick (other links' telemetry, truth row, work made ahead),
    # done while the companion steps: it delays the answer's pick-up if it ends later
    wait0 = _after(_series(plant, "wait0"), tick)
    # the reads that brought the tick and the answer: the last poll before each was used
    cp1 = _before(_series(comp, "cp1"), rx0)
    cp0 = _before(_series(comp, "cp0"), cp1)
    pl1 = _before(_series(plant, "pl1"), back)
    pl0 = _before(_series(plant, "pl0"), pl1)
    period = np.diff(ans[lo:lo + steps + 1])
    rows = [
        ("plant: wait end -> autopilot step", ap0 - a),
        ("plant: autopilot step", ap1 - ap0),
        ("plant: physics, sensors, disturbances", phys - ap1),
        ("plant: snapshot, events", common - phys),
        ("plant: the peer's telemetry, the tick", tick - common),
        ("hand-over: write, wake-up, read and decode", rx0 - tick),
        ("  of it: write, wake-up, up to the read", cp0 - tick),
        ("  of it: read, decode (MavConnection.poll)", cp1 - cp0),
        ("companion: link bookkeeping", rx1 - rx0),
        ("companion: EKF", ekf - rx1),
        ("companion: offboard machine, inputs", sp0 - ekf),
        ("companion: controller, setpoint", sp1 - sp0),
        ("companion: the answer, written", answered - sp1),
        ("hand-over back: wake-up, decode, dispatch", back - answered),
        ("  of it: wake-up, up to the read", pl0 - answered),
        ("  of it: read, decode, dispatch (poll_links)", pl1 - pl0),
    ]
    print(f"lockstep step, paper, companion on the plant's link, {len(a)} steps of the FLY "
          f"part: period p50 {np.median(period) * 1e6:.0f} µs, mean "
          f"{period.mean() * 1e6:.0f} µs = {4e-3 / period.mean():.2f}x real time")
    print(f"{'segment':<46}{'p50 µs':>8}{'mean µs':>9}")
    total = 0.0
    for name, v in rows:
        if not name.startswith("  "):
            total += float(np.median(v))
        print(f"{name:<46}{np.median(v) * 1e6:>8.0f}{v.mean() * 1e6:>9.0f}")
    print(f"{'sum of the medians':<46}{total * 1e6:>8.0f}")
    h0 = _after(_series(comp, "h0"), answered)  # the link monitor: after the answer
    h1 = _after(_series(comp, "h1"), h0)
    health = h1 - h0
    after = wait0 - tick
    late = np.maximum(wait0 - answered, 0.0)
    print(f"{'off the chain: plant after its tick':<46}{np.median(after) * 1e6:>8.0f}"
          f"{after.mean() * 1e6:>9.0f}")
    print(f"{'off the chain: companion link monitor':<46}{np.median(health) * 1e6:>8.0f}"
          f"{health.mean() * 1e6:>9.0f}")
    print(f"  the plant still busy when the answer came: {np.mean(late > 0) * 100:.0f} % of "
          f"steps, by p50 {np.median(late[late > 0]) * 1e6 if np.any(late > 0) else 0:.0f} µs")


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        _child(sys.argv[2], sys.argv[3], sys.argv[4:])
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=4000)
    args = ap.parse_args()
    from sitl_plant.flight import free_udp_ports
    from sitl_plant.scenario import load_scenario

    scenario = load_scenario("paper").source
    tmp = Path(tempfile.mkdtemp(prefix="lockstep_timeline_"))
    p_comp, p_gcs, p_api = free_udp_ports(3)
    me = [sys.executable, str(HERE), "--child"]
    comp = subprocess.Popen(
        [*me, "companion", str(tmp / "companion.pkl"), "--connect",
         f"udpin://127.0.0.1:{p_comp}", "--mode", "motors", "--controller", "ndob",
         "--trajectory", scenario, "--start-at", "25", "--duration", "20",
         "--log", str(tmp / "companion.csv"), "--gains", scenario, "--lockstep",
         "--stop-unread-streams"],  # as sitl-flight --companion-link direct
        stderr=open(tmp / "companion.log", "w"))  # noqa: SIM115 - closed with the process
    try:
        time.sleep(1.5)  # listening before the plant sends
        plant = subprocess.run(
            [*me, "plant", str(tmp / "plant.pkl"), "--scenario", scenario,
             "--onboard", f"udpout://127.0.0.1:{p_comp}", "--gcs", f"udpout://127.0.0.1:{p_gcs}",
             "--api", f"udpout://127.0.0.1:{p_api}", "--tlog", str(tmp / "flight.tlog"),
             "--truth", str(tmp / "truth.csv"), "--scenario-start", "25", "--tuned-pid",
             "--duration", "50", "--lockstep", "--lockstep-peer", "1:191"],
            stderr=open(tmp / "plant.log", "w"), timeout=600, check=False)  # noqa: SIM115
        comp.wait(timeout=60)
    finally:
        if comp.poll() is None:
            comp.kill()
            comp.wait()
    if plant.returncode != 0 or comp.returncode != 0:
        raise SystemExit(f"plant exit {plant.returncode}, companion exit {comp.returncode}; "
                         f"logs in {tmp}")
    with open(tmp / "plant.pkl", "rb") as fh:
        p = pickle.load(fh)
    with open(tmp / "companion.pkl", "rb") as fh:
        c = pickle.load(fh)
    analyse(p, c, args.steps)
    print(f"run folder {tmp}")


if __name__ == "__main__":
    main()
