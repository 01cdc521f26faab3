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
                   help="run plant, EKF and controller in one process, in lockstep")
    p.add_argument("--scenario", default="paper", help="shipped scenario name or a .toml path")
    p.add_argument("--controller", default="ndob,pid",
                   help="comma-separated controllers to fly: ndob, pid (default: both)")
    p.add_argument("--out", type=Path, default=Path("runs/latest"), help="run folder")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if not args.inproc:
        print("sitl-flight: only --inproc is available so far (the MAVLink multi-process run "
              "comes with the companion/bridge processes)", file=sys.stderr)
        return 2
    # Imports here keep `--help` fast and free of numpy/scipy start-up.
    from sitl_plant.metrics import format_table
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
    table = format_table(runs, scenario.metrics,
                         f"Scenario {scenario.name!r} (seed {seed}, {scenario.actuators} "
                         f"actuators, EKF {'on' if scenario.estimator_enabled else 'off'})")
    (out / "table.txt").write_text(table + "\n", encoding="utf-8")
    if not args.no_plots:
        from sitl_plant.plots import plot_runs

        plot_runs({n: r.log for n, r in results.items()}, out, scenario.name,
                  step_time_s=scenario.metrics.step_time_s)
    print(table)
    print(f"\nrun folder: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
