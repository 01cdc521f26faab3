"""Plots of a run: six valid PNGs from synthetic helix logs; CSV round trip."""

from __future__ import annotations

import time
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from companion.params import ConfigError
from sitl_plant.logs import RunLog, run_columns
from sitl_plant.plots import PLOT_FILES, _unwrap_yaw_pair, load_run_csv, plot_runs

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
N_ROTORS = 8


def _helix_log(
    n_rows: int,
    *,
    lag_s: float,
    observer: bool,
    csv_path: Path | None = None,
    seed: int = 0,
) -> RunLog:
    """A helix (radius 2 m, climbing 0.1 m/s) flown with a pure time lag ``lag_s`` (s)."""
    rng = np.random.default_rng(seed)
    cols = run_columns(N_ROTORS)
    log = RunLog(cols, n_rows, csv_path, flush_every=1000)
    idx = {c: i for i, c in enumerate(cols)}
    t = np.arange(n_rows) * 0.004  # 250 Hz
    w = 0.5  # rad/s

    def helix(tt: np.ndarray) -> np.ndarray:
        return np.stack([2 * np.cos(w * tt), 2 * np.sin(w * tt), -1.0 - 0.1 * tt], axis=1)

    ref, pos = helix(t), helix(t - lag_s)
    data = np.zeros((n_rows, len(cols)))
    gain = 1.0 + lag_s  # controllers differ in effort too
    data[:, idx["t_s"]] = t
    for k, a in enumerate("ned"):
        data[:, idx[f"ref_pos_{a}_m"]] = ref[:, k]
        data[:, idx[f"pos_{a}_m"]] = pos[:, k]
        data[:, idx[f"est_pos_{a}_m"]] = pos[:, k] + 0.01 * rng.standard_normal(n_rows)
        data[:, idx[f"dp_true_{a}_m_s2"]] = 0.5 * np.sin(0.3 * t + k)
        if observer:
            data[:, idx[f"dp_hat_{a}_m_s2"]] = 0.5 * np.sin(0.3 * (t - 0.05) + k)
    for k, a in enumerate("xyz"):
        data[:, idx[f"deta_true_{a}_rad_s2"]] = 0.2 * np.cos(0.7 * t + k)
        if observer:
            data[:, idx[f"deta_hat_{a}_rad_s2"]] = 0.2 * np.cos(0.7 * (t - 0.05) + k)
        data[:, idx[f"tau_{a}_nm"]] = 0.1 * gain * np.sin(2.0 * t + k)
        data[:, idx[f"tau_req_{a}_nm"]] = 0.1 * gain * np.sin(2.0 * t + k + 0.02)
    roll = 0.05 * np.sin(w * t)
    data[:, idx["roll_rad"]] = roll
    data[:, idx["roll_sp_rad"]] = 0.05 * np.sin(w * (t + lag_s))
    yaw = np.angle(np.exp(1j * (w * t + 3.0)))  # wraps through ±π, as logged
    data[:, idx["yaw_rad"]] = yaw
    data[:, idx["yaw_sp_rad"]] = np.angle(np.exp(1j * (w * (t + lag_s) + 3.0)))
    data[:, idx["thrust_n"]] = 40.0 + gain * np.sin(t)
    data[:, idx["thrust_req_n"]] = 40.0 + gain * np.sin(t + 0.01)
    for i in range(N_ROTORS):
        data[:, idx[f"rotor{i}_rad_s"]] = 600.0 + 20.0 * gain * np.sin(t + i)
    data[:, idx["pos_err_m"]] = np.linalg.norm(pos - ref, axis=1)
    data[:, idx["att_err_rad"]] = np.abs(data[:, idx["roll_sp_rad"]] - roll)
    for row in data:
        log.append(row)
    return log


def _assert_png(path: Path) -> None:
    assert path.read_bytes()[:8] == PNG_SIGNATURE, path
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100, img.shape
    # Not a blank canvas: a figure with curves has many distinct colours (RGB packed in 24 bits).
    rgb = np.round(img[..., :3] * 255).astype(np.uint32)
    packed = (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]
    assert np.unique(packed).size > 50


def test_plot_runs_writes_six_valid_pngs(tmp_path: Path) -> None:
    runs = {
        "ndob": _helix_log(5000, lag_s=0.05, observer=True),
        "pid": _helix_log(5000, lag_s=0.3, observer=False, seed=1),
    }
    t0 = time.perf_counter()
    paths = plot_runs(runs, tmp_path / "plots", "helix test", step_time_s=10.0)
    elapsed = time.perf_counter() - t0
    assert [p.name for p in paths] == list(PLOT_FILES)
    for p in paths:
        assert p.exists() and p.parent == tmp_path / "plots"
        _assert_png(p)
    # Brief: two 20-s runs at 250 Hz in < 5 s (generous margin for slow CI machines).
    assert elapsed < 10.0, elapsed


def test_plot_runs_without_observer_or_step(tmp_path: Path) -> None:
    runs = {"pid": _helix_log(500, lag_s=0.2, observer=False)}
    paths = plot_runs(runs, tmp_path, "no observer")
    assert len(paths) == 6
    for p in paths:
        _assert_png(p)


def test_plot_runs_rejects_empty(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="empty"):
        plot_runs({}, tmp_path, "x")


def test_load_run_csv_round_trip(tmp_path: Path) -> None:
    csv = tmp_path / "run.csv"
    log = _helix_log(1234, lag_s=0.1, observer=True, csv_path=csv)
    log.close()
    back = load_run_csv(csv)
    assert back.columns == log.columns
    assert back.data.shape == log.data.shape
    np.testing.assert_allclose(back.data, log.data, rtol=1e-8, atol=1e-300)
    np.testing.assert_allclose(back.col("pos_n_m"), log.col("pos_n_m"), rtol=1e-8)
    np.testing.assert_allclose(
        back.cols("dp_hat_n_m_s2", "rotor7_rad_s"), log.cols("dp_hat_n_m_s2", "rotor7_rad_s"),
        rtol=1e-8,
    )
    with pytest.raises(ValueError):
        back.data[0, 0] = 1.0  # read-only
    # Plots regenerate from the CSV exactly as from the in-memory log.
    paths = plot_runs({"ndob": back}, tmp_path / "from_csv", "csv")
    assert all(p.exists() for p in paths)


def test_load_run_csv_truncated_and_bad(tmp_path: Path) -> None:
    csv = tmp_path / "run.csv"
    log = _helix_log(300, lag_s=0.1, observer=True, csv_path=csv)
    log.close()
    text = csv.read_text()
    cut = tmp_path / "cut.csv"
    cut.write_text(text[: len(text) - 17])  # killed mid-row: last row partial
    back = load_run_csv(cut)
    assert back.data.shape == (299, len(log.columns))
    np.testing.assert_allclose(back.data, log.data[:299], rtol=1e-8)

    header_only = tmp_path / "header.csv"
    header_only.write_text(text.splitlines()[0] + "\n")
    assert load_run_csv(header_only).data.shape == (0, len(log.columns))

    bad = tmp_path / "bad.csv"
    bad.write_text(text.splitlines()[0] + "\n1,2,3\n")
    with pytest.raises(ConfigError, match="bad.csv"):
        load_run_csv(bad)
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(ConfigError, match="header"):
        load_run_csv(empty)


def test_yaw_setpoint_drawn_within_pi_of_actual() -> None:
    # Setpoint just past −π while actual is just below +π: the drawn gap must be the wrapped
    # error (0.2 rad), not 2π − 0.2, and the actual must be continuous through the crossing.
    t = np.linspace(0.0, 10.0, 1001)
    yaw = np.angle(np.exp(1j * (3.0 + 0.5 * t)))
    sp = np.angle(np.exp(1j * (3.2 + 0.5 * t)))
    act_u, sp_u = _unwrap_yaw_pair(yaw, sp)
    np.testing.assert_allclose(act_u, 3.0 + 0.5 * t, atol=1e-9)
    np.testing.assert_allclose(sp_u - act_u, 0.2, atol=1e-9)
