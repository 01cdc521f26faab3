"""benchmarks/floors.py: the benchmarks' figures against issue 5's floors (no benchmark runs
here; the figures are given)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

import floors  # noqa: E402 - benchmarks/ is not a package
from floors import FLOORS, Floor, read_results, report, summary_markdown, summary_rows  # noqa: E402


def test_met_follows_the_direction_and_the_boundary_counts():
    at_most = Floor("x", "x", "µs", 200.0, True)
    at_least = Floor("y", "y", "×", 10.0, False)
    assert at_most.met(199.9) and at_most.met(200.0) and not at_most.met(200.1)
    assert at_least.met(10.0) and at_least.met(36.4) and not at_least.met(9.99)
    for f in (at_most, at_least):  # a non-finite figure (a failed run) never meets one
        assert not f.met(math.nan) and not f.met(math.inf) and not f.met(-math.inf)
    assert at_most.text() == "x ≤ 200 µs" and at_least.text() == "y ≥ 10×"


def test_the_declared_floors_are_the_issues():
    by_key = {f.key: f for f in FLOORS}
    assert len(by_key) == len(FLOORS)
    assert (by_key["ndob_step_us"].limit, by_key["ekf_step_us"].limit) == (30.0, 50.0)
    assert by_key["companion_cycle_p99_us"].limit == 200.0
    assert not by_key["inproc_factor"].at_most and by_key["inproc_factor"].limit == 25.0
    assert by_key["lockstep_factor"].limit == 10.0 and by_key["rotorpy_ratio"].limit == 10.0
    assert by_key["realtime_p99_ms"].limit == 2.0
    assert by_key["realtime_dropped_per_10k"].met(0.0)
    assert not by_key["realtime_dropped_per_10k"].met(1.0)
    assert by_key["batch_1000_min"].met(6.4) and not by_key["batch_1000_min"].met(10.5)


def test_report_appends_only_when_asked(tmp_path, monkeypatch):
    path = tmp_path / "results.jsonl"
    monkeypatch.delenv(floors.ENV, raising=False)
    report("ndob_step_us", 19.4)
    assert not path.exists()  # run alone: nowhere
    monkeypatch.setenv(floors.ENV, str(path))
    report("lockstep_factor", 6.36, "direct", "median of 3")
    report("lockstep_factor", 3.98, "bridge")
    report("lockstep_factor", 6.50, "direct")  # the same variant again: the last one counts
    with pytest.raises(KeyError, match="no floor 'lockstep'"):
        report("lockstep", 1.0)
    recs = read_results(path)
    assert [(r["variant"], r["value"]) for r in recs] == [
        ("direct", 6.36), ("bridge", 3.98), ("direct", 6.50)]
    rows = [r for r in summary_rows(recs) if r.floor.key == "lockstep_factor"]
    assert [(r.variant, r.value, r.met) for r in rows] == [
        ("direct", 6.50, False), ("bridge", 3.98, False)]


def test_summary_lists_every_floor_and_says_what_was_not_measured():
    recs = [{"key": "companion_cycle_p99_us", "variant": "alone", "value": 227.0, "note": ""},
            {"key": "inproc_factor", "variant": "", "value": 30.6, "note": "median of 3"}]
    rows = summary_rows(recs)
    assert [r.floor.key for r in rows] == [f.key for f in FLOORS]  # one row each here
    got = {r.floor.key: r for r in rows}
    assert got["companion_cycle_p99_us"].met is False and got["inproc_factor"].met is True
    assert got["rotorpy_ratio"].value is None and got["rotorpy_ratio"].met is None
    md = summary_markdown(rows).splitlines()
    assert md[0] == "| floor (issue 5) | variant | figure | met |"
    assert len(md) == 2 + len(FLOORS)
    assert "| alone | 227 µs | **no** |" in md[2 + [f.key for f in FLOORS].index(
        "companion_cycle_p99_us")]
    assert md[2 + [f.key for f in FLOORS].index("inproc_factor")].endswith(
        "| median of 3 | 30.6× | yes |")
    assert md[2 + [f.key for f in FLOORS].index("rotorpy_ratio")].endswith(
        "| not measured in this run | – | – |")


def test_a_damaged_results_file_names_the_line(tmp_path):
    path = tmp_path / "results.jsonl"
    path.write_text('{"key": "ekf_step_us", "variant": "", "value": 25.6}\n\n'
                    '{"key": "ekf_step_us", "value": "fast"}\n', encoding="utf-8")
    with pytest.raises(ValueError, match=r"results.jsonl:3: not a benchmark record"):
        read_results(path)
    path.write_text('{"key": "no_such", "value": 1}\n', encoding="utf-8")
    with pytest.raises(ValueError, match=r":1: "):
        read_results(path)
    assert read_results(tmp_path / "missing.jsonl") == []
