"""The companion's flight log writes what it is given, arrays or plain sequences alike."""

from __future__ import annotations

import math

import numpy as np

from companion.flightlog import COLUMNS, FlightLog, read_flight_log
from companion.types import StateEstimate, TrajectoryPoint


def test_rows_of_arrays_and_of_sequences_read_back_the_same(tmp_path):
    path = tmp_path / "companion.csv"
    log = FlightLog(path, ("a", "b"), background=False)
    ref = TrajectoryPoint(np.array([1.0, -2.0, -5.0]), np.array([0.1, 0.2, 0.3]),
                          np.zeros(3), np.zeros(3), yaw_rad=0.5)
    est = StateEstimate(3.0, np.array([1.01, -2.02, -4.99]), np.array([0.11, 0.19, 0.31]),
                        np.array([0.01, -0.02, 0.49]), np.zeros(3))
    sp = np.array([0.012345678912, -0.03, 0.5])
    tau = np.array([0.1, -0.2, 0.3])
    log.step(3.0, 1, 2.5, ref, est, sp, 14.7, tau, np.array([0.4, 0.5, 0.6]), None)
    ref_t = TrajectoryPoint((1.0, -2.0, -5.0), [0.1, 0.2, 0.3], (0.0,) * 3, (0.0,) * 3,
                            yaw_rad=0.5)
    est_t = StateEstimate(3.0, (1.01, -2.02, -4.99), [0.11, 0.19, 0.31], (0.01, -0.02, 0.49),
                          (0.0,) * 3)
    log.step(3.0, 1, 2.5, ref_t, est_t, tuple(sp.tolist()), 14.7, list(tau), (0.4, 0.5, 0.6),
             None)
    log.step(3.004, 0, None, ref, est, None, math.nan, None, None, None)
    log.close()
    phases, rows = read_flight_log(path)
    assert phases == ("a", "b") and rows.shape == (3, len(COLUMNS))
    np.testing.assert_array_equal(rows[0], rows[1])
    col = {c: i for i, c in enumerate(COLUMNS)}
    assert rows[0, col["roll_sp_rad"]] == float(f"{0.012345678912:.9g}")
    assert rows[0, col["ref_yaw_rad"]] == 0.5 and rows[0, col["tau_req_z_nm"]] == 0.3
    assert all(math.isnan(rows[0, col[f"deta_hat_{a}_rad_s2"]]) for a in "xyz")
    assert math.isnan(rows[2, col["t_traj_s"]]) and math.isnan(rows[2, col["roll_sp_rad"]])
    assert rows[2, col["est_yaw_rad"]] == 0.49
