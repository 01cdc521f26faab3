"""A short soak (benchmarks/soak.py): 4 simulated minutes of offboard flight and missions,
sitl-plant, mavlink-bridge and a chain of companion processes in lockstep; memory and loop
time must not grow, and the flights must have been flown (about 2.5 min of wall time)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import soak  # noqa: E402

SIM_S = 240.0
WINDOW_S = 30.0
# Memory: a leak of one small object (≥ 64 B) per 4 ms control step is ≥ 16 kB per simulated
# second, ≥ 9 MiB per 10 simulated minutes; a process whose RSS rose more than 3 MiB per 10
# minutes after its warm-up (least squares) is leaking. Growth end − start is bounded the same
# way over the process's life, plus 1 MiB for the allocator's granularity (arenas, pages).
SLOPE_MIB_PER_10MIN = 3.0
GRANULARITY_MIB = 1.0
# Loop time: CPU per simulated second of the plant (and of the bridge), and the plant's median
# step period, last windows against the first ones. A cost that grows with the run's length
# shows as a ratio; 1.5 leaves room for the shared, loaded 2-core machine (wall figures).
DRIFT_RATIO = 1.5
# Flights: the minimum-snap mission path passes each point at rest where it holds; the
# companion's attitude mode (NDOB position loop on the autopilot's attitude loop) tracks the
# paper's helix within ~5 cm (docs/companion.md): a mission point missed by more than 15 cm,
# or the ellipse tracked worse than 15 cm once settled (10 cm RMS, the start's step in the
# reference velocity included), is a failed flight.
MISSION_POINT_M = 0.15
OFFBOARD_MAX_M = 0.15
OFFBOARD_RMS_M = 0.10


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> soak.SoakReport:
    out = tmp_path_factory.mktemp("soak")
    return soak.run_soak(SIM_S, out, window_s=WINDOW_S, log=lambda s: None)


@pytest.mark.slow
def test_soak_flew_offboard_and_missions(report: soak.SoakReport) -> None:
    print("\n" + soak.table(report))
    assert report.sim_s >= SIM_S - 25.0
    kinds = [s.kind for s in report.sessions]
    assert "offboard" in kinds and "mission" in kinds, kinds
    assert all(s.exit_code == 0 for s in report.sessions)
    for s in report.sessions:
        assert s.fly_end_s - s.fly_start_s > 10.0, s
        if s.kind == "mission":
            assert len(s.closest_m) == len(soak.MISSIONS[s.mission])
            assert max(s.closest_m) < MISSION_POINT_M, s
        else:
            assert s.max_pos_error_settled_m < OFFBOARD_MAX_M, s
            assert s.rms_pos_error_m < OFFBOARD_RMS_M, s
    assert report.peer_stalls == 0  # lockstep throughout: the plant never ran on alone


@pytest.mark.slow
def test_soak_memory_is_bounded(report: soak.SoakReport) -> None:
    names = {p.name for p in report.processes}
    assert {"plant", "bridge"} <= names
    for p in report.processes:
        growth = p.rss_end_mib - p.rss_start_mib
        span_10min = (p.sim_end_s - p.sim_start_s) / 600.0
        assert growth < SLOPE_MIB_PER_10MIN * span_10min + GRANULARITY_MIB, p
        if p.name in ("plant", "bridge"):  # the whole soak: enough samples for a slope
            assert p.rss_slope_mib_per_10min < SLOPE_MIB_PER_10MIN, p


@pytest.mark.slow
def test_soak_loop_time_does_not_drift(report: soak.SoakReport) -> None:
    assert len(report.windows) >= 6
    d = soak.drift(report, n=2)
    for key in ("plant_cpu_per_sim_s", "bridge_cpu_per_sim_s", "step_ms_median"):
        first, last = d[key]
        assert math.isfinite(first) and math.isfinite(last) and first > 0.0, key
        assert last < DRIFT_RATIO * first, (key, first, last)
    first, last = d["rms_pos_error_m"]
    assert last < DRIFT_RATIO * first + 0.01, ("tracking", first, last)
