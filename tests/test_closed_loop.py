"""Closed-loop SITL runs in one process, asserting the issue's floors on the `paper` scenario."""

import dataclasses

import numpy as np
import pytest

from sitl_plant.runner import run_inproc
from sitl_plant.scenario import load_scenario


@pytest.fixture(scope="module")
def paper_runs():
    sc = load_scenario("paper")
    return {c: run_inproc(sc, c) for c in ("ndob", "pid")}


def test_ndob_meets_floors_on_paper(paper_runs):
    m = paper_runs["ndob"].metrics
    assert m.max_pos_error_m <= 0.05
    assert m.max_att_error_rad <= 0.10
    assert m.step_recovered and m.step_recovery_s < 1.0
    assert m.window_s[0] == 2.0 and m.sim_time_s > 19.9


def test_ndob_beats_pid_and_observer_tracks_disturbance(paper_runs):
    nd, pid = paper_runs["ndob"], paper_runs["pid"]
    assert nd.metrics.rms_pos_error_m < 0.5 * pid.metrics.rms_pos_error_m
    assert nd.metrics.step_peak_pos_error_m < pid.metrics.step_peak_pos_error_m
    log = nd.log
    t = log.col("t_s")
    win = t > 6.0  # after the step has been estimated
    true = log.cols("dp_true_n_m_s2", "dp_true_e_m_s2", "dp_true_d_m_s2")[win]
    hat = log.cols("dp_hat_n_m_s2", "dp_hat_e_m_s2", "dp_hat_d_m_s2")[win]
    # The observer follows the lumped disturbance (profile + drag + model mismatch): the
    # residual is a fraction of the disturbance itself.
    assert np.sqrt(np.mean((true - hat) ** 2)) < 0.35 * np.sqrt(np.mean(true**2))


def test_same_seed_same_result_other_seed_differs():
    sc = dataclasses.replace(load_scenario("paper"),
                             run=dataclasses.replace(load_scenario("paper").run, duration_s=3.0))
    a = run_inproc(sc, "ndob").log.data
    b = run_inproc(sc, "ndob").log.data
    c = run_inproc(sc, "ndob", seed=2).log.data
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_literal_reading_on_ideal_actuators_within_paper_claims():
    m = run_inproc(load_scenario("paper_literal"), "ndob").metrics
    # The paper's own claim (< 0.15 m, < 0.17 rad), in the paper's idealised world.
    assert m.max_pos_error_m < 0.15
    assert m.max_att_error_rad < 0.17


def test_cleaning_pass_holds_the_spray_point():
    m = run_inproc(load_scenario("cleaning"), "ndob").metrics
    assert m.max_pos_error_m < 0.10
