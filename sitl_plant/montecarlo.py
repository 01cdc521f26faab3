"""Monte Carlo batches of in-process runs: N seeds × controllers, spread over an executor.

Each run is ``sitl_plant.runner.run_inproc`` — the single-run code path, nothing else — fed
by a small picklable :class:`RunSpec` (the scenario's parsed TOML, controller, seed,
disturbance scale), so the same specs can go to local processes or to a distributed engine:

* :class:`LocalExecutor`: ``concurrent.futures.ProcessPoolExecutor`` on this machine
  (default ``os.cpu_count()`` workers);
* :class:`DaskExecutor`: a ``dask.distributed`` client — on a scheduler the user names, or
  on a ``LocalCluster`` started for the batch. Remote workers need this package installed.

The batch summary (``montecarlo.json``, ``montecarlo.csv``, ``montecarlo_hist.png``) holds
every run's metrics and, per controller, the median / p90 / max of max and RMS position
error and max attitude error, and the worst seeds. A run that raises is recorded with its
error and left out of the distributions (its seed is listed as failed).

Disturbance scales are either fixed or drawn uniformly from ``[lo, hi]`` by a generator
seeded with the run's seed alone, so a seed's scale does not depend on N or on order.
"""

from __future__ import annotations

import copy
import csv
import io
import json
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from companion.fileio import write_text_atomic

MAX_RUNS = 100_000
MAX_SCALE = 100.0
MAX_WORKERS = 1024
SUMMARY_METRICS = ("max_pos_error_m", "rms_pos_error_m", "max_att_error_rad")
N_WORST = 5
EXECUTORS = ("local", "dask")
# Salt of the scale generator, so a run's scale stream is not the plant's seed stream.
_SCALE_SALT = 0x5CA1E


class MonteCarloError(ValueError):
    """A bad batch request (argument out of range, executor unavailable)."""


@dataclass(frozen=True, slots=True)
class RunSpec:
    """One run of a batch, picklable and self-contained (no file needed on the worker).

    ``scenario_raw``: the scenario's parsed TOML (``Scenario.raw``); ``scenario_source``: its
    path (error messages, relative airframe paths); ``disturbance_scale``: multiplies every
    disturbance amplitude (1 = as in the file)."""

    index: int
    scenario_raw: dict[str, Any] = field(repr=False, compare=False, hash=False)
    scenario_source: str
    controller: str
    seed: int
    disturbance_scale: float = 1.0
    actuation_delay_steps: int = 0


# One run at a time per process (a threaded dask worker): under the GIL threads gain no
# parallelism, and the lazily built per-config caches (controllers) stay single-writer. The
# EKF's scratch filter is per thread (companion.estimation.ekf._filter_for).
_RUN_LOCK = threading.Lock()


@lru_cache(maxsize=8)
def _scenario_cached(raw_json: str, source: str):
    from sitl_plant.scenario import scenario_from_dict

    return scenario_from_dict(json.loads(raw_json), source)


def run_spec(spec: RunSpec) -> dict[str, Any]:
    """Fly one spec with ``run_inproc`` (no CSV) → result dict: ``index``, ``seed``,
    ``disturbance_scale``, ``controller``, ``metrics`` (``RunMetrics.as_json()``) or
    ``error`` (a string) if the run raised, ``cpu_s`` (process CPU seconds of the run).
    Runs in the worker process."""
    from sitl_plant.runner import run_inproc

    out: dict[str, Any] = {"index": spec.index, "seed": spec.seed,
                           "disturbance_scale": spec.disturbance_scale,
                           "controller": spec.controller, "metrics": None, "error": None,
                           "cpu_s": None}
    cpu0 = time.process_time()
    try:
        # Parsed once per worker and scenario (TOML tables are JSON-representable).
        with _RUN_LOCK:
            sc = _scenario_cached(json.dumps(spec.scenario_raw, sort_keys=True),
                                  spec.scenario_source)
            res = run_inproc(sc, spec.controller, seed=spec.seed,
                             disturbance_scale=spec.disturbance_scale,
                             actuation_delay_steps=spec.actuation_delay_steps)
        out["metrics"] = res.metrics.as_json()
    except Exception as exc:  # one bad seed must not lose the other runs of the batch
        out["error"] = f"{type(exc).__name__}: {exc}"
    # CPU seconds of this process for the run: unlike wall time, not inflated by other
    # load on the machine (the worker runs one spec at a time).
    out["cpu_s"] = time.process_time() - cpu0
    return out


class Executor(Protocol):
    """Where a batch runs. ``map_unordered`` yields ``fn(spec)`` for every spec, in
    completion order (results carry their spec's index); ``close`` releases the workers."""

    workers: int

    def map_unordered(self, fn: Callable[[RunSpec], dict[str, Any]],
                      specs: Sequence[RunSpec]) -> Iterator[dict[str, Any]]: ...

    def close(self) -> None: ...


def _check_workers(workers: int | None) -> int:
    w = (os.cpu_count() or 1) if workers is None else workers
    if not 1 <= w <= MAX_WORKERS:
        raise MonteCarloError(f"workers = {w}: must be in [1, {MAX_WORKERS}]")
    return w


class LocalExecutor:
    """Runs on this machine's cores: a process pool of ``workers`` (default os.cpu_count())."""

    def __init__(self, workers: int | None = None) -> None:
        self.workers = _check_workers(workers)
        self._pool: ProcessPoolExecutor | None = None

    def map_unordered(self, fn: Callable[[RunSpec], dict[str, Any]],
                      specs: Sequence[RunSpec]) -> Iterator[dict[str, Any]]:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=min(self.workers, max(len(specs), 1)))
        # Bounded submission: at most a few specs queued per worker, so a 100 000-run batch
        # does not hold 100 000 futures (and pickled scenarios) at once.
        it = iter(specs)
        live = set()
        limit = 4 * self.workers
        for spec in it:
            live.add(self._pool.submit(fn, spec))
            if len(live) >= limit:
                break
        while live:
            done, live = wait(live, return_when=FIRST_COMPLETED)
            for f in done:
                yield f.result()
                nxt = next(it, None)
                if nxt is not None:
                    live.add(self._pool.submit(fn, nxt))

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


class DaskExecutor:
    """Runs on a ``dask.distributed`` cluster: ``address`` of an existing scheduler
    (``tcp://host:8786``), or None to start a ``LocalCluster`` of ``workers`` single-threaded
    worker processes (``processes=False``: threads in this process, for tests)."""

    def __init__(self, address: str | None = None, workers: int | None = None,
                 processes: bool = True) -> None:
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError:
            raise MonteCarloError("the dask executor needs dask.distributed: "
                                  "pip install 'dask[distributed]'") from None
        self._cluster = None
        if address is None:
            self.workers = _check_workers(workers)
            self._cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1,
                                         processes=processes, dashboard_address=None)
            self._client = Client(self._cluster)
        else:
            try:
                self._client = Client(address, timeout="10s")
            except (OSError, TimeoutError) as exc:
                raise MonteCarloError(f"cannot reach the dask scheduler at {address!r}: "
                                      f"{exc}") from None
            self.workers = max(len(self._client.scheduler_info().get("workers", {})), 1)

    def map_unordered(self, fn: Callable[[RunSpec], dict[str, Any]],
                      specs: Sequence[RunSpec]) -> Iterator[dict[str, Any]]:
        from dask.distributed import as_completed

        # pure=False: every spec is its own task even if two specs were equal.
        futures = [self._client.submit(fn, s, pure=False) for s in specs]
        for f in as_completed(futures):
            yield f.result()

    def close(self) -> None:
        self._client.close()
        if self._cluster is not None:
            self._cluster.close()


def make_executor(name: str, workers: int | None = None,
                  address: str | None = None) -> LocalExecutor | DaskExecutor:
    """``"local"`` or ``"dask"`` (``address`` only for dask). Raises MonteCarloError."""
    if name == "local":
        if address is not None:
            raise MonteCarloError("--scheduler is for --executor dask")
        return LocalExecutor(workers)
    if name == "dask":
        return DaskExecutor(address, workers)
    raise MonteCarloError(f"unknown executor {name!r}; choose from {', '.join(EXECUTORS)}")


def parse_scale(text: str) -> tuple[float, float]:
    """``"X"`` (fixed) or ``"LO:HI"`` (uniform) → (lo, hi), 0 ≤ lo ≤ hi ≤ MAX_SCALE."""
    parts = text.split(":")
    try:
        if len(parts) == 1:
            lo = hi = float(parts[0])
        elif len(parts) == 2:
            lo, hi = float(parts[0]), float(parts[1])
        else:
            raise ValueError
    except ValueError:
        raise MonteCarloError(f"--dist-scale {text!r}: give a number X or a range LO:HI") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo <= hi <= MAX_SCALE):
        raise MonteCarloError(f"--dist-scale {text!r}: need 0 <= LO <= HI <= {MAX_SCALE:g}")
    return lo, hi


def scale_for_seed(seed: int, lo: float, hi: float) -> float:
    """The disturbance scale of ``seed``: ``lo`` if fixed, else uniform on [lo, hi) drawn
    from a generator seeded by the seed alone (reproducible, independent of N)."""
    if lo == hi:
        return lo
    u = np.random.default_rng([seed, _SCALE_SALT]).random()
    return float(lo + (hi - lo) * u)


def make_specs(scenario, controllers: Sequence[str], n: int, seed0: int,
               scale: tuple[float, float] = (1.0, 1.0),
               actuation_delay_steps: int = 0) -> list[RunSpec]:
    """Seeds ``seed0 .. seed0+n-1``, each flown by every controller (index = position)."""
    from sitl_plant.runner import CONTROLLERS

    if not 1 <= n <= MAX_RUNS:
        raise MonteCarloError(f"--monte-carlo {n}: number of runs must be in [1, {MAX_RUNS}]")
    if not 0 <= seed0 or seed0 + n > 2**31:
        raise MonteCarloError(f"seeds {seed0}..{seed0 + n - 1}: must lie in [0, 2^31)")
    bad = [c for c in controllers if c not in CONTROLLERS]
    if bad or not controllers:
        raise MonteCarloError(f"unknown controller(s) {bad}; choose from {', '.join(CONTROLLERS)}")
    lo, hi = scale
    if not 0.0 <= lo <= hi <= MAX_SCALE:
        raise MonteCarloError(f"disturbance scale range [{lo}, {hi}]: need 0 <= lo <= hi <= "
                              f"{MAX_SCALE:g}")
    raw = copy.deepcopy(scenario.raw)
    specs = []
    for k in range(n):
        seed = seed0 + k
        s = scale_for_seed(seed, lo, hi)
        for c in controllers:
            specs.append(RunSpec(len(specs), raw, scenario.source, c, seed, s,
                                 actuation_delay_steps))
    return specs


def run_batch(specs: Sequence[RunSpec], executor: Executor,
              progress: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Every spec through ``executor`` with :func:`run_spec`; results sorted by index.
    ``progress`` is called with each result as it completes."""
    results: list[dict[str, Any]] = []
    for r in executor.map_unordered(run_spec, specs):
        results.append(r)
        if progress is not None:
            progress(r)
    results.sort(key=lambda r: r["index"])
    return results


def _worst_key(v: float) -> float:
    return math.inf if math.isnan(v) else v  # a NaN (diverged) run is the worst


def summarize(results: Sequence[dict[str, Any]], n_worst: int = N_WORST) -> dict[str, Any]:
    """Per controller: run count, failed seeds, median/p90/max (numpy, linear percentile)
    of SUMMARY_METRICS over the runs that finished, and the ``n_worst`` seeds by max
    position error (ties: lower seed first)."""
    out: dict[str, Any] = {}
    for c in dict.fromkeys(r["controller"] for r in results):
        ok = [r for r in results if r["controller"] == c and r["metrics"] is not None]
        failed = [r["seed"] for r in results if r["controller"] == c and r["metrics"] is None]
        dist = {}
        for m in SUMMARY_METRICS:
            v = np.array([r["metrics"][m] for r in ok], dtype=float)
            dist[m] = ({"median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
                        "max": float(np.max(v)), "mean": float(np.mean(v))} if v.size else None)
        ranked = sorted(ok, key=lambda r: (-_worst_key(r["metrics"]["max_pos_error_m"]),
                                           r["seed"]))
        out[c] = {
            "runs": len(ok),
            "failed_seeds": failed,
            "distribution": dist,
            "worst_seeds": [{"seed": r["seed"], "disturbance_scale": r["disturbance_scale"],
                             **{m: r["metrics"][m] for m in SUMMARY_METRICS}}
                            for r in ranked[:n_worst]],
        }
    return out


_CSV_HEAD = ("index", "seed", "disturbance_scale", "controller", "max_pos_error_m",
             "rms_pos_error_m", "max_att_error_rad", "rms_att_error_rad",
             "step_peak_pos_error_m", "step_recovery_s", "step_recovered", "recovery_band_m",
             "thrust_rms_n", "torque_rms_nm", "window_start_s", "window_end_s", "sim_time_s",
             "wall_time_s", "error")


def results_csv(results: Sequence[dict[str, Any]]) -> str:
    """One row per run (floats in repr, so they read back bit-equal); failed runs keep
    empty metric cells and their error."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(_CSV_HEAD)
    for r in results:
        m = dict(r["metrics"] or {})
        if m:
            m["window_start_s"], m["window_end_s"] = m.pop("window_s")
        row = [r["index"], r["seed"], repr(r["disturbance_scale"]), r["controller"]]
        row += ["" if k not in m else repr(m[k]) for k in _CSV_HEAD[4:-1]]
        row.append(r["error"] or "")
        w.writerow(row)
    return buf.getvalue()


def plot_histograms(results: Sequence[dict[str, Any]], path: Path, title: str) -> None:
    """Histograms of SUMMARY_METRICS, one panel each, controllers overlaid (plots.py style:
    OO matplotlib, Agg, one colour per controller, medians dashed)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from sitl_plant.plots import DPI

    labels = {"max_pos_error_m": "max position error (m)",
              "rms_pos_error_m": "RMS position error (m)",
              "max_att_error_rad": "max attitude error (rad)"}
    ctrls = list(dict.fromkeys(r["controller"] for r in results))
    colors = {c: f"C{i % 10}" for i, c in enumerate(ctrls)}
    fig = Figure(figsize=(12.0, 4.2))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(SUMMARY_METRICS))
    for ax, m in zip(axes, SUMMARY_METRICS, strict=True):
        vals = {c: np.array([r["metrics"][m] for r in results
                             if r["controller"] == c and r["metrics"] is not None], dtype=float)
                for c in ctrls}
        allv = np.concatenate([v[np.isfinite(v)] for v in vals.values()] + [np.zeros(0)])
        bins = np.histogram_bin_edges(allv, bins=min(40, max(10, int(allv.size ** 0.5) + 1))) \
            if allv.size and np.ptp(allv) > 0 else 10
        for c, v in vals.items():
            v = v[np.isfinite(v)]
            if not v.size:
                continue
            ax.hist(v, bins=bins, alpha=0.55, color=colors[c], label=f"{c} (n={v.size})")
            ax.axvline(float(np.median(v)), color=colors[c], linestyle="--", linewidth=1.2)
        ax.set_xlabel(labels[m])
        ax.set_ylabel("runs")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"{title} (dashed: medians)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)


@dataclass(frozen=True)
class BatchReport:
    results: list[dict[str, Any]]
    summary: dict[str, Any]
    wall_s: float
    workers: int


def run_montecarlo(scenario, controllers: Sequence[str], n: int, out: Path | None, *,
                   seed0: int | None = None, scale: tuple[float, float] = (1.0, 1.0),
                   executor: Executor | None = None, show_progress: bool = False,
                   plots: bool = True) -> BatchReport:
    """Fly ``n`` seeds (from ``seed0``, default the scenario's) with each controller on
    ``executor`` (default: a LocalExecutor, closed afterwards; a given one is left open),
    and write ``out``/montecarlo.{json,csv} and montecarlo_hist.png (if ``out``)."""
    seed0 = scenario.run.seed if seed0 is None else seed0
    specs = make_specs(scenario, controllers, n, seed0, scale)
    own = executor is None
    ex = LocalExecutor() if executor is None else executor
    bar = None
    if show_progress:
        from tqdm import tqdm

        bar = tqdm(total=len(specs), unit="run", desc=f"{scenario.name} monte carlo",
                   file=sys.stderr, smoothing=0.1)
    t0 = time.perf_counter()
    try:
        results = run_batch(specs, ex, None if bar is None else lambda _r: bar.update(1))
    finally:
        if bar is not None:
            bar.close()
        if own:
            ex.close()
    wall = time.perf_counter() - t0
    summary = summarize(results)
    if out is not None:
        out = Path(out)
        doc = {
            "scenario": scenario.name,
            "source": scenario.source,
            "transport": "inproc",
            "n_seeds": n,
            "seed0": seed0,
            "controllers": list(controllers),
            "disturbance_scale": {"lo": scale[0], "hi": scale[1],
                                  "drawn": scale[0] != scale[1]},
            "executor": type(ex).__name__,
            "workers": ex.workers,
            "wall_s": wall,
            "runs_per_min": 60.0 * len(specs) / wall if wall > 0 else None,
            "summary": summary,
            "runs": results,
        }
        write_text_atomic(out / "montecarlo.json", json.dumps(doc, indent=2) + "\n")
        write_text_atomic(out / "montecarlo.csv", results_csv(results))
        if plots:
            plot_histograms(results, out / "montecarlo_hist.png",
                            f"{scenario.name}: {n} seeds from {seed0}")
    return BatchReport(results, summary, wall, ex.workers)


def format_summary(summary: dict[str, Any]) -> str:
    """Text table: per controller and metric, median / p90 / max; then the worst seeds."""
    lines = [f"{'controller':<10} {'metric':<18} {'median':>10} {'p90':>10} {'max':>10}"]
    for c, s in summary.items():
        for m in SUMMARY_METRICS:
            d = s["distribution"][m]
            if d is not None:
                lines.append(f"{c:<10} {m:<18} {d['median']:>10.4f} {d['p90']:>10.4f} "
                             f"{d['max']:>10.4f}")
        worst = ", ".join(f"{w['seed']} ({w['max_pos_error_m']:.4f} m)" for w in s["worst_seeds"])
        lines.append(f"{c:<10} worst seeds by max e_p: {worst}")
        if s["failed_seeds"]:
            lines.append(f"{c:<10} FAILED seeds: {s['failed_seeds']}")
    return "\n".join(lines)


def cli_main(args: Any) -> int:
    """The ``sitl-flight --inproc --monte-carlo N`` branch (``args`` from cli._parser)."""
    from companion.params import ConfigError
    from sitl_plant.scenario import load_scenario

    def fail(msg: str) -> int:
        print(f"sitl-flight: {msg}", file=sys.stderr)
        return 2

    if not args.inproc:
        return fail("--monte-carlo runs in-process: add --inproc")
    n = args.monte_carlo
    if not 1 <= n <= MAX_RUNS:
        return fail(f"--monte-carlo {n}: number of runs must be in [1, {MAX_RUNS}]")
    if args.executor not in EXECUTORS:
        return fail(f"unknown executor {args.executor!r}; choose from {', '.join(EXECUTORS)}")
    names = [c.strip() for c in args.controller.split(",") if c.strip()]
    try:
        scale = parse_scale(args.dist_scale)
        scenario = load_scenario(args.scenario)
        seed0 = scenario.run.seed if args.seed is None else args.seed
        specs_check = make_specs(scenario, names, 1, seed0, scale)  # validate before workers
        del specs_check
        if seed0 + n > 2**31:
            raise MonteCarloError(f"seeds {seed0}..{seed0 + n - 1}: must lie in [0, 2^31)")
        ex = make_executor(args.executor, args.workers, args.scheduler)
    except (ConfigError, MonteCarloError) as exc:
        return fail(str(exc))
    try:
        rep = run_montecarlo(scenario, names, n, args.out, seed0=seed0, scale=scale,
                             executor=ex, show_progress=not args.quiet,
                             plots=not args.no_plots)
    finally:
        ex.close()
    n_runs = len(rep.results)
    print(f"Monte Carlo {scenario.name!r}: {n} seeds from {seed0} x {', '.join(names)} = "
          f"{n_runs} runs in {rep.wall_s:.1f} s on {rep.workers} {args.executor} worker(s) "
          f"({60.0 * n_runs / rep.wall_s:.1f} runs/min); disturbance scale "
          f"{scale[0]:g}" + (f"..{scale[1]:g}" if scale[0] != scale[1] else ""))
    print(format_summary(rep.summary))
    print(f"\nsummary: {args.out / 'montecarlo.json'}")
    failed = any(s["failed_seeds"] for s in rep.summary.values())
    return 1 if failed else 0
