"""`sitl-flight --inproc` end to end on a short scenario: run folder, metrics.json, table."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from sitl_plant.plots import load_run_csv
from sitl_plant.scenario import SCENARIO_DIR

SCRIPT = Path(sys.executable).parent / "sitl-flight"
KEYS = {"controller", "max_pos_error_m", "rms_pos_error_m", "max_att_error_rad",
        "rms_att_error_rad", "step_peak_pos_error_m", "step_recovery_s", "thrust_rms_n",
        "torque_rms_nm", "window_s", "sim_time_s", "wall_time_s"}


def _short_paper(tmp_path: Path) -> Path:
    text = (SCENARIO_DIR / "paper.toml").read_text().replace("duration_s = 20.0",
                                                              "duration_s = 6.0")
    p = tmp_path / "short.toml"
    p.write_text(text)
    return p


def test_sitl_flight_inproc_writes_run_folder(tmp_path):
    out = tmp_path / "run"
    res = subprocess.run(
        [str(SCRIPT), "--inproc", "--scenario", str(_short_paper(tmp_path)),
         "--controller", "ndob,pid", "--out", str(out), "--quiet"],
        capture_output=True, text=True, timeout=300,
    )
    assert res.returncode == 0, res.stderr
    assert "max e_p m" in res.stdout and "Steady-state window" in res.stdout
    m = json.loads((out / "metrics.json").read_text())
    assert m["scenario"] == "paper" and m["transport"] == "inproc"
    assert [r["controller"] for r in m["runs"]] == ["ndob", "pid"]
    for r in m["runs"]:
        assert KEYS <= set(r)
        for k in KEYS - {"controller", "window_s"}:
            assert isinstance(r[k], float), k
        assert r["window_s"] == [2.0, r["sim_time_s"]]
    for name in ("ndob", "pid"):
        log = load_run_csv(out / f"{name}.csv")
        assert log.data.shape[0] == 1500  # 6 s at 250 Hz
        assert np.all(np.isfinite(log.data))
    for png in ("path_3d", "position", "attitude", "errors", "control_effort", "disturbance"):
        assert (out / f"{png}.png").stat().st_size > 10_000


def test_sitl_flight_bad_input_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text((SCENARIO_DIR / "paper.toml").read_text().replace("seed = 1", "seed = -4"))
    res = subprocess.run([str(SCRIPT), "--inproc", "--scenario", str(bad), "--out",
                          str(tmp_path / "o")], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert "bad.toml" in res.stderr and "seed" in res.stderr and "Traceback" not in res.stderr
    res = subprocess.run([str(SCRIPT), "--inproc", "--controller", "lqr"], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 2 and "lqr" in res.stderr
    assert not (tmp_path / "o").exists()
