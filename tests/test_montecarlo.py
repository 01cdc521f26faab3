"""Monte Carlo batches (sitl_plant/montecarlo.py): every executor gives exactly the numbers of
``run_inproc`` called directly, the summary is numpy's statistics of the per-run values, the
files are written, and bad requests are clear exit-2 errors."""

import csv
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sitl_plant import cli
from sitl_plant.montecarlo import (
    SUMMARY_METRICS,
    DaskExecutor,
    LocalExecutor,
    MonteCarloError,
    RunSpec,
    make_specs,
    parse_scale,
    run_batch,
    run_montecarlo,
    run_spec,
    scale_for_seed,
    summarize,
)
from sitl_plant.runner import run_inproc
from sitl_plant.scenario import SCENARIO_DIR, load_scenario

SCRIPT = Path(sys.executable).parent / "sitl-flight"
N = 4
SEED0 = 11
SCALE = (0.5, 1.5)
CONTROLLERS = ("ndob", "pid")


def _bits(v):
    """Floats by their exact hex form (bit equality that also holds for NaN == NaN)."""
    if isinstance(v, float):
        return v.hex()
    return [_bits(x) for x in v] if isinstance(v, list) else v


def _without_wall(m: dict) -> dict:
    return {k: _bits(v) for k, v in m.items() if k != "wall_time_s"}


@pytest.fixture(scope="module")
def short_path(tmp_path_factory) -> Path:
    text = (SCENARIO_DIR / "paper.toml").read_text(encoding="utf-8")
    text, n = re.subn(r"(?m)^duration_s = .*$", "duration_s = 3.0", text)
    assert n == 1
    path = tmp_path_factory.mktemp("mc") / "paper_short.toml"
    path.write_text(text, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def scenario(short_path):
    return load_scenario(short_path)


@pytest.fixture(scope="module")
def specs(scenario):
    return make_specs(scenario, CONTROLLERS, N, SEED0, SCALE)


@pytest.fixture(scope="module")
def direct(scenario, specs):
    """run_inproc called directly for each spec (the single-run path): index → metrics."""
    return {s.index: _without_wall(run_inproc(scenario, s.controller, seed=s.seed,
                                              disturbance_scale=s.disturbance_scale)
                                   .metrics.as_json()) for s in specs}


@pytest.fixture(scope="module")
def local_results(specs):
    ex = LocalExecutor(workers=2)
    try:
        return run_batch(specs, ex)
    finally:
        ex.close()


def test_specs_cover_seeds_controllers_and_reproducible_scales(scenario, specs):
    assert [(s.seed, s.controller) for s in specs] == [
        (SEED0 + k, c) for k in range(N) for c in CONTROLLERS]
    assert [s.index for s in specs] == list(range(2 * N))
    scales = [s.disturbance_scale for s in specs[::2]]
    assert all(SCALE[0] <= x < SCALE[1] for x in scales) and len(set(scales)) == N
    # A seed's scale depends on the seed alone, not on N or the position in the batch.
    more = make_specs(scenario, ("pid",), N + 3, SEED0 - 3, SCALE)
    assert [s.disturbance_scale for s in more[3:]] == scales
    assert scale_for_seed(5, 0.7, 0.7) == 0.7
    assert parse_scale("2") == (2.0, 2.0) and parse_scale("0.5:1.5") == (0.5, 1.5)


def test_local_executor_is_bit_equal_to_run_inproc(specs, direct, local_results):
    assert [r["index"] for r in local_results] == list(range(len(specs)))
    for r, s in zip(local_results, specs, strict=True):
        assert r["error"] is None
        assert (r["seed"], r["controller"], r["disturbance_scale"]) == (
            s.seed, s.controller, s.disturbance_scale)
        assert _without_wall(r["metrics"]) == direct[s.index]  # exact float equality
    # The scale really reaches the plant: different seeds/scales, different errors.
    assert len({r["metrics"]["max_pos_error_m"] for r in local_results}) == len(specs)


@pytest.mark.parametrize("processes", [True, False], ids=["processes", "threads"])
def test_dask_local_cluster_gives_the_same_numbers(specs, direct, processes):
    pytest.importorskip("dask.distributed")
    ex = DaskExecutor(workers=2, processes=processes)
    try:
        assert ex.workers == 2
        res = run_batch(specs, ex)
    finally:
        ex.close()
    assert [r["index"] for r in res] == list(range(len(specs)))
    for r in res:
        assert r["error"] is None
        assert _without_wall(r["metrics"]) == direct[r["index"]]


class SerialExecutor:
    """A user's own executor: anything with workers / map_unordered / close plugs in."""

    workers = 1

    def map_unordered(self, fn, specs):
        for s in reversed(specs):  # any completion order must do
            yield fn(s)

    def close(self) -> None:
        pass


def test_summary_is_numpy_of_the_runs_and_files_are_written(tmp_path, scenario, direct):
    rep = run_montecarlo(scenario, CONTROLLERS, N, tmp_path, seed0=SEED0, scale=SCALE,
                         executor=SerialExecutor())
    doc = json.loads((tmp_path / "montecarlo.json").read_text())
    assert doc["n_seeds"] == N and doc["seed0"] == SEED0 and doc["workers"] == 1
    assert len(doc["runs"]) == 2 * N
    for r in doc["runs"]:
        assert _without_wall(r["metrics"]) == direct[r["index"]]
    for c in CONTROLLERS:
        runs = [r for r in doc["runs"] if r["controller"] == c]
        s = doc["summary"][c]
        assert s["runs"] == N and s["failed_seeds"] == []
        for m in SUMMARY_METRICS:
            v = np.array([r["metrics"][m] for r in runs])
            d = s["distribution"][m]
            assert d["median"] == float(np.median(v))
            assert d["p90"] == float(np.percentile(v, 90))
            assert d["max"] == float(np.max(v))
        worst = sorted(runs, key=lambda r: -r["metrics"]["max_pos_error_m"])
        assert [w["seed"] for w in s["worst_seeds"]] == [r["seed"] for r in worst]
        assert s["worst_seeds"][0]["max_pos_error_m"] == s["distribution"]["max_pos_error_m"][
            "max"]
    assert doc["summary"] == json.loads(json.dumps(rep.summary))
    with open(tmp_path / "montecarlo.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 * N
    for row, r in zip(rows, doc["runs"], strict=True):
        assert float(row["max_pos_error_m"]) == r["metrics"]["max_pos_error_m"]
        assert int(row["seed"]) == r["seed"] and row["controller"] == r["controller"]
    assert (tmp_path / "montecarlo_hist.png").stat().st_size > 10_000


def test_worst_seeds_nan_first_ties_by_seed_and_failures_listed(scenario):
    def res(i, seed, e):
        return {"index": i, "seed": seed, "disturbance_scale": 1.0, "controller": "ndob",
                "error": None, "metrics": {"max_pos_error_m": e, "rms_pos_error_m": e / 2,
                                           "max_att_error_rad": e * 3}}

    rs = [res(0, 5, 0.2), res(1, 3, 0.2), res(2, 9, float("nan")), res(3, 1, 0.1),
          res(4, 2, 0.3)]
    bad = run_spec(RunSpec(5, scenario.raw, scenario.source, "lqr", 7))
    assert bad["metrics"] is None and "lqr" in bad["error"]
    summary = summarize([*rs, bad], n_worst=4)
    s = summary["ndob"]
    assert [w["seed"] for w in s["worst_seeds"]] == [9, 2, 3, 5]
    assert s["runs"] == 5 and s["failed_seeds"] == []
    assert summary["lqr"]["runs"] == 0 and summary["lqr"]["failed_seeds"] == [7]
    assert summary["lqr"]["distribution"]["max_pos_error_m"] is None


def test_cli_monte_carlo_progress_and_files(tmp_path, short_path):
    out = tmp_path / "mc"
    res = subprocess.run(
        [str(SCRIPT), "--inproc", "--scenario", str(short_path), "--monte-carlo", "3",
         "--controller", "ndob", "--seed", "20", "--dist-scale", "0.8:1.2", "--workers", "2",
         "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "3/3" in res.stderr  # the tqdm progress bar, in runs
    assert "worst seeds" in res.stdout and "runs/min" in res.stdout
    doc = json.loads((out / "montecarlo.json").read_text())
    assert [r["seed"] for r in doc["runs"]] == [20, 21, 22]
    assert doc["executor"] == "LocalExecutor" and doc["workers"] == 2
    assert [r["disturbance_scale"] for r in doc["runs"]] == [
        scale_for_seed(s, 0.8, 1.2) for s in (20, 21, 22)]
    assert (out / "montecarlo.csv").exists() and (out / "montecarlo_hist.png").exists()


@pytest.mark.parametrize("extra, msg", [
    (["--monte-carlo", "0"], "[1, 100000]"),
    (["--monte-carlo", "100001"], "[1, 100000]"),
    (["--monte-carlo", "2", "--dist-scale", "2:1"], "LO <= HI"),
    (["--monte-carlo", "2", "--dist-scale", "-1"], "LO <= HI"),
    (["--monte-carlo", "2", "--dist-scale", "a:b"], "LO:HI"),
    (["--monte-carlo", "2", "--executor", "ray"], "unknown executor 'ray'"),
    (["--monte-carlo", "2", "--workers", "0"], "workers = 0"),
    (["--monte-carlo", "2", "--controller", "lqr"], "unknown controller"),
    (["--monte-carlo", "2", "--seed", str(2**31 - 1)], "2^31"),
    (["--monte-carlo", "2", "--scheduler", "tcp://x:1"], "--scheduler is for"),
])
def test_bad_arguments_exit_2(tmp_path, capsys, extra, msg):
    rc = cli.main(["--inproc", "--out", str(tmp_path / "o"), "--quiet", *extra])
    err = capsys.readouterr().err
    assert rc == 2 and msg in err and "Traceback" not in err
    assert not (tmp_path / "o" / "montecarlo.json").exists()


def test_monte_carlo_needs_inproc_and_dask_missing_is_clear(tmp_path, capsys, monkeypatch):
    assert cli.main(["--monte-carlo", "2", "--out", str(tmp_path)]) == 2
    assert "add --inproc" in capsys.readouterr().err
    # Import of dask.distributed fails as if it were not installed.
    monkeypatch.setitem(sys.modules, "dask.distributed", None)
    assert cli.main(["--inproc", "--monte-carlo", "2", "--executor", "dask",
                     "--out", str(tmp_path)]) == 2
    assert "pip install 'dask[distributed]'" in capsys.readouterr().err
    with pytest.raises(MonteCarloError, match="dask"):
        DaskExecutor()
