"""``sitl-flight``: fly a scenario with one or more controllers and write the run folder."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from companion.fileio import write_text_atomic
from companion.params import ConfigError


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON so that a reader never sees a half-written file."""
    write_text_atomic(path, json.dumps(data, indent=2) + "\n")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sitl-flight",
        description="Fly a scenario on the SITL octocopter with the NDOB and/or PID controller.",
    )
    p.add_argument("--inproc", action="store_true",
                   help="run plant, EKF and controller in one process, in lockstep (default: "
                        "sitl-plant, mavlink-bridge and companion as processes on MAVLink)")
    p.add_argument("--mode", choices=("motors", "attitude"), default="motors",
                   help="MAVLink runs: what the companion's NDOB sends — the eight rotor "
                        "commands, or attitude + thrust into the autopilot's attitude loop")
    p.add_argument("--realtime", action="store_true",
                   help="MAVLink runs on the wall clock (not lockstep); the bridge also serves "
                        "a ground station on udp 14550 to watch")
    p.add_argument("--companion-link", choices=("bridge", "direct"), default="bridge",
                   help="MAVLink runs: the companion through mavlink-bridge (shared with the "
                        "ground stations; default), or on the plant's onboard link itself, as "
                        "MAVSDK on PX4 SITL's udp 14540 (faster lockstep; no --link-*)")
    lk = p.add_argument_group(
        "degraded companion link (MAVLink runs; injected by mavlink-bridge, seeded)")
    lk.add_argument("--link-loss", type=float, default=0.0, metavar="P",
                    help="probability that a packet on the companion's path is lost, [0, 1)")
    lk.add_argument("--link-duplicate", type=float, default=0.0, metavar="P",
                    help="probability that a packet is delivered twice, [0, 1]")
    lk.add_argument("--link-reorder", type=float, default=0.0, metavar="P",
                    help="probability that a packet is held 50 ms (later ones overtake it)")
    lk.add_argument("--link-latency-ms", type=float, default=0.0, metavar="MS",
                    help="added latency, ms each way (needs --realtime)")
    lk.add_argument("--link-jitter-ms", type=float, default=0.0, metavar="MS",
                    help="added uniform jitter U[0, MS) ms on top of the latency (needs "
                         "--realtime)")
    lk.add_argument("--link-direction", choices=("both", "to-companion", "to-autopilot"),
                    default="both", help="impair the bridge's sends to the companion "
                    "(telemetry), to the autopilot (setpoints), or both (default)")
    lk.add_argument("--link-seed", type=int, default=1, help="impairment seed (default 1)")
    p.add_argument("--scenario", default="paper", help="shipped scenario name or a .toml path")
    p.add_argument("--controller", default="ndob,pid",
                   help="comma-separated controllers to fly: ndob, pid (default: both)")
    p.add_argument("--out", type=Path, default=Path("runs/latest"), help="run folder")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    mc = p.add_argument_group("Monte Carlo (with --inproc; sitl_plant/montecarlo.py)")
    mc.add_argument("--monte-carlo", type=int, default=None, metavar="N",
                    help="fly N seeds (--seed .. --seed+N-1) with each controller; writes "
                         "montecarlo.json/.csv and a histogram to --out")
    mc.add_argument("--dist-scale", default="1", metavar="X|LO:HI",
                    help="disturbance amplitude scale: fixed X, or drawn per seed from LO:HI")
    mc.add_argument("--executor", default="local", help="where runs go: local | dask")
    mc.add_argument("--workers", type=int, default=None,
                    help="worker processes (default: os.cpu_count())")
    mc.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="dask scheduler address (default: start a LocalCluster)")
    return p


_LINK_OPTIONS = (("link_loss", "--link-loss", 0.0, 1.0, False),
                 ("link_duplicate", "--link-duplicate", 0.0, 1.0, True),
                 ("link_reorder", "--link-reorder", 0.0, 1.0, True),
                 ("link_latency_ms", "--link-latency-ms", 0.0, 10_000.0, True),
                 ("link_jitter_ms", "--link-jitter-ms", 0.0, 10_000.0, True))


def link_impairment_from_args(args: argparse.Namespace) -> Any:
    """The :class:`~mavlink_bridge.transport.LinkImpairment` the ``--link-*`` options ask for,
    or None when none is set; ConfigError naming the option on a bad value or combination."""
    import math

    values = {}
    for attr, option, low, high, high_ok in _LINK_OPTIONS:
        v = getattr(args, attr)
        if not (math.isfinite(v) and low <= v and (v <= high if high_ok else v < high)):
            bracket = "]" if high_ok else ")"
            raise ConfigError(f"{option} {v!r}: must be in [{low:g}, {high:g}{bracket}")
        values[attr] = v
    if not any(values.values()):
        return None
    if args.inproc:
        raise ConfigError("--link-* options impair the MAVLink bridge: not with --inproc")
    if args.companion_link == "direct":
        raise ConfigError("--link-* options impair the MAVLink bridge: not with "
                          "--companion-link direct")
    if (values["link_latency_ms"] or values["link_jitter_ms"]) and not args.realtime:
        raise ConfigError("--link-latency-ms / --link-jitter-ms need --realtime (in lockstep "
                          "the plant waits for the companion: wall-clock delays never reach "
                          "simulated time)")
    if not 0 <= args.link_seed < 2**31:
        raise ConfigError(f"--link-seed {args.link_seed}: must be in [0, 2^31)")
    from mavlink_bridge.transport import LinkImpairment

    return LinkImpairment(loss=values["link_loss"], duplicate=values["link_duplicate"],
                          reorder=values["link_reorder"],
                          latency_s=values["link_latency_ms"] * 1e-3,
                          jitter_s=values["link_jitter_ms"] * 1e-3)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.inproc and (args.realtime or args.mode != "motors"
                        or args.companion_link != "bridge"):
        print("sitl-flight: --realtime, --mode and --companion-link are for MAVLink runs "
              "(without --inproc)", file=sys.stderr)
        return 2
    try:
        link = link_impairment_from_args(args)
    except ConfigError as exc:
        print(f"sitl-flight: {exc}", file=sys.stderr)
        return 2
    if args.monte_carlo is not None:
        from sitl_plant.montecarlo import cli_main

        return cli_main(args)
    # Imports here keep `--help` fast and free of numpy/scipy start-up.
    from sitl_plant.runner import CONTROLLERS, run_inproc
    from sitl_plant.scenario import load_scenario

    names = [c.strip() for c in args.controller.split(",") if c.strip()]
    bad = [c for c in names if c not in CONTROLLERS]
    if bad or not names:
        print(f"sitl-flight: unknown controller(s) {bad}; choose from {', '.join(CONTROLLERS)}",
              file=sys.stderr)
        return 2
    try:
        scenario = load_scenario(args.scenario)
    except ConfigError as exc:
        print(f"sitl-flight: {exc}", file=sys.stderr)
        return 2
    if args.seed is not None and not 0 <= args.seed < 2**31:
        print("sitl-flight: --seed must be in [0, 2^31)", file=sys.stderr)
        return 2
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    seed = scenario.run.seed if args.seed is None else args.seed
    if not args.inproc:
        return _mavlink_main(args, scenario, names, out, seed, link)
    results = {}
    for name in names:
        bar = None
        progress = None
        if not args.quiet:
            from tqdm import tqdm

            bar = tqdm(total=round(scenario.run.duration_s, 3), unit="sim s", delay=2.0,
                       desc=f"{scenario.name}/{name}", file=sys.stderr,
                       bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} "
                                  "sim s [{elapsed}<{remaining}]")

            def progress(t: float, _bar=bar) -> None:
                _bar.update(round(t, 3) - _bar.n)

        try:
            results[name] = run_inproc(scenario, name, seed=seed, csv_path=out / f"{name}.csv",
                                       progress=progress)
        finally:
            if bar is not None:
                bar.close()
    runs = [r.metrics for r in results.values()]
    write_json_atomic(out / "metrics.json", {
        "scenario": scenario.name,
        "transport": "inproc",
        "seed": seed,
        "source": scenario.source,
        "runs": [r.as_json() for r in runs],
    })
    return _report(args, scenario, results, out,
                   f"Scenario {scenario.name!r} (seed {seed}, {scenario.actuators} "
                   f"actuators, EKF {'on' if scenario.estimator_enabled else 'off'})")


def _report(args: argparse.Namespace, scenario: Any, results: dict[str, Any], out: Path,
            title: str) -> int:
    """The table (printed and in table.txt) and the plots of ``results`` (by controller)."""
    from sitl_plant.metrics import format_table

    table = format_table([r.metrics for r in results.values()], scenario.metrics, title)
    (out / "table.txt").write_text(table + "\n", encoding="utf-8")
    if not args.no_plots:
        from sitl_plant.plots import plot_runs

        plot_runs({n: r.log for n, r in results.items()}, out, scenario.name,
                  step_time_s=scenario.metrics.step_time_s)
    print(table)
    print(f"\nrun folder: {out}")
    return 0


def _mavlink_main(args: argparse.Namespace, scenario: Any, names: list[str], out: Path,
                  seed: int, link: Any = None) -> int:
    import signal

    from sitl_plant.flight import FlightError, fly_mavlink

    def _terminate(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt  # SIGTERM as Ctrl-C: the processes started get stopped

    # SIGINT too, explicitly, as the plant, bridge and companion do: a shell that starts us in
    # the background leaves SIGINT ignored, and then Python installs no KeyboardInterrupt
    signal.signal(signal.SIGTERM, _terminate)
    signal.signal(signal.SIGINT, _terminate)

    results = {}
    for name in names:
        print(f"sitl-flight: {scenario.name}/{name} over MAVLink "
              f"({'real time' if args.realtime else 'lockstep'}) ...", file=sys.stderr,
              flush=True)
        try:
            results[name] = fly_mavlink(scenario, name, out / name, mode=args.mode, seed=seed,
                                        realtime=args.realtime, link=link,
                                        link_direction=args.link_direction,
                                        link_seed=args.link_seed,
                                        direct=args.companion_link == "direct")
        except FlightError as exc:
            print(f"sitl-flight: {name}: {exc}", file=sys.stderr)
            return 1
        except KeyboardInterrupt:  # its processes were stopped on the way out
            print(f"sitl-flight: interrupted during {name}; every process stopped",
                  file=sys.stderr)
            return 130
    write_json_atomic(out / "metrics.json", {
        "scenario": scenario.name,
        "transport": "mavlink",
        "lockstep": not args.realtime,
        "link_impairment": None if link is None else {
            "loss": link.loss, "duplicate": link.duplicate, "reorder": link.reorder,
            "latency_ms": link.latency_s * 1e3, "jitter_ms": link.jitter_s * 1e3,
            "direction": args.link_direction, "seed": args.link_seed},
        "seed": seed,
        "source": scenario.source,
        "runs": [{**r.metrics.as_json(), "companion_mode": r.mode,
                  "tlog": str((r.folder / "flight.tlog").relative_to(out)),
                  "exit_codes": r.exit_codes} for r in results.values()],
    })
    modes = ", ".join(f"{n}: {r.mode}" for n, r in results.items())
    return _report(args, scenario, results, out,
                   f"Scenario {scenario.name!r} over MAVLink (seed {seed}, "
                   f"{'real time' if args.realtime else 'lockstep'}; companion sends {modes})")


if __name__ == "__main__":
    sys.exit(main())
