"""sitl-flight over MAVLink: sitl-plant, mavlink-bridge and companion as real processes.

The README's main command on a short version of the paper scenario; the NDOB result against
the in-process run; lockstep determinism across processes; attitude mode through a lossy
bridge; the companion when the plant dies under it.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from netutil import kill_groups, start_logged
from pymavlink import mavutil

from companion.flightlog import read_flight_log
from mavlink_bridge.transport import LinkImpairment
from sitl_plant.flight import fly_mavlink, free_udp_ports
from sitl_plant.runner import run_inproc
from sitl_plant.scenario import SCENARIO_DIR, load_scenario

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
QUICK_START_S = 18.0  # the climb to the helix's start (5 m up, 2 m across) takes ~15 s


def short_scenario(tmp_path: Path, name: str = "paper", duration_s: float = 7.0) -> Path:
    """The shipped scenario ``name`` with a shorter duration (the step at 5 s included)."""
    text = (SCENARIO_DIR / f"{name}.toml").read_text(encoding="utf-8")
    text, n = re.subn(r"(?m)^duration_s = .*$", f"duration_s = {duration_s}", text)
    assert n == 1
    path = tmp_path / f"{name}_short.toml"
    path.write_text(text, encoding="utf-8")
    return path


def readme_main_command() -> list[str]:
    """The README's main command line (the one running sitl-flight), split as a shell would."""
    for line in (ROOT / "README.md").read_text(encoding="utf-8").splitlines():
        if "tools/dev.py run sitl-flight" in line:
            return shlex.split(line.strip())
    raise AssertionError("README has no sitl-flight command")


def test_readme_main_command_flies_over_mavlink(tmp_path):
    argv = readme_main_command()
    assert "--inproc" not in argv, "the main command is the MAVLink run"
    scen = short_scenario(tmp_path)
    out = tmp_path / "run"
    i, j = argv.index("--scenario"), argv.index("--out")
    argv[i + 1], argv[j + 1] = str(scen), str(out)
    res = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=400)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    assert "over MAVLink" in res.stdout and "ndob" in res.stdout and "pid" in res.stdout
    meta = json.loads((out / "metrics.json").read_text())
    assert meta["transport"] == "mavlink" and meta["lockstep"] is True
    runs = {r["controller"]: r for r in meta["runs"]}
    assert set(runs) == {"ndob", "pid"}
    assert runs["ndob"]["companion_mode"] == "motors"
    assert runs["pid"]["companion_mode"] == "position"
    # every process started was stopped cleanly (SIGINT → exit 0)
    for r in runs.values():
        assert r["exit_codes"] == {"plant": 0, "bridge": 0, "companion": 0}, r["exit_codes"]
    # the core floors hold over MAVLink too
    nd = runs["ndob"]
    assert nd["max_pos_error_m"] <= 0.05 and nd["max_att_error_rad"] <= 0.10
    assert nd["step_recovery_s"] < 1.0
    for name in ("ndob", "pid"):
        data = np.loadtxt(out / name / f"{name}.csv", delimiter=",", skiprows=1, ndmin=2)
        assert data.shape[0] >= 0.95 * 7.0 * 250
        assert (out / name / "flight.tlog").stat().st_size > 100_000
    assert list(out.glob("*.png"))
    # the tlog is readable by pymavlink (what mavlogdump and MAVExplorer use)
    mlog = mavutil.mavlink_connection(str(out / "ndob" / "flight.tlog"))
    seen: set[str] = set()
    n = 0
    while (m := mlog.recv_match()) is not None:
        seen.add(m.get_type())
        n += 1
    assert {"HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED", "SET_ACTUATOR_CONTROL_TARGET",
            "TIMESYNC", "COMMAND_LONG", "COMMAND_ACK"} <= seen
    assert n > 10_000


def test_ndob_over_mavlink_within_20_percent_of_inproc(tmp_path):
    sc = load_scenario(short_scenario(tmp_path, duration_s=10.0))
    mav = fly_mavlink(sc, "ndob", tmp_path / "ndob").metrics  # settled 8 s before the start
    inproc = run_inproc(sc, "ndob").metrics
    assert mav.max_pos_error_m <= 1.2 * inproc.max_pos_error_m + 1e-3, (mav, inproc)
    assert mav.rms_pos_error_m <= 1.2 * inproc.rms_pos_error_m + 1e-3, (mav, inproc)
    assert mav.max_pos_error_m <= 0.05 and mav.max_att_error_rad <= 0.10


def test_lockstep_across_processes_is_deterministic(tmp_path):
    """Two lockstep flights of one scenario and seed give the same truth, byte for byte:
    one through the bridge, one with the companion on the plant's own link (direct), so the
    bridge changes nothing either."""
    sc = load_scenario(short_scenario(tmp_path, duration_s=2.5))
    a = fly_mavlink(sc, "ndob", tmp_path / "a", scenario_start_s=QUICK_START_S)
    b = fly_mavlink(sc, "ndob", tmp_path / "b", scenario_start_s=QUICK_START_S, direct=True)
    assert not (tmp_path / "b" / "bridge.log").exists()  # no bridge in the direct flight
    ta = (tmp_path / "a" / "truth.csv").read_bytes()
    tb = (tmp_path / "b" / "truth.csv").read_bytes()
    assert ta == tb
    assert a.metrics.max_pos_error_m == b.metrics.max_pos_error_m


@pytest.mark.slow  # real processes for ~45 s; pytest -m slow
def test_attitude_mode_through_a_lossy_bridge(tmp_path):
    """NDOB position loop in the companion, the autopilot's attitude loop inside; 10 % of the
    packets lost each way in the bridge (the lockstep answers get through by retries of the
    plant's tick)."""
    sc = load_scenario(short_scenario(tmp_path, duration_s=4.0))
    run = fly_mavlink(sc, "ndob", tmp_path / "att", mode="attitude",
                      link=LinkImpairment(loss=0.1), scenario_start_s=QUICK_START_S)
    assert run.mode == "attitude"
    assert run.metrics.max_pos_error_m < 0.5
    phases, log = read_flight_log(tmp_path / "att" / "companion.csv")
    assert (log[:, 1] == phases.index("fly")).sum() >= 0.95 * 4.0 * 250
    stats = json.loads((tmp_path / "att" / "bridge_stats.json").read_text())
    assert "companion" in json.dumps(stats)






def test_companion_aborts_when_the_plant_dies(tmp_path):
    """The plant is SIGKILLed mid-flight: the companion's lockstep clock runs on after 5 s of
    silence, the heartbeat times out 3 s later, it aborts (exit 1) and stops sending."""
    p_onb, p_comp, p_gcs, p_api = free_udp_ports(4)
    plant = start_logged([str(BIN / "sitl-plant"), "--scenario", "sitl", "--lockstep",
                    "--lockstep-peer", "1:191", "--onboard", f"udpout://127.0.0.1:{p_onb}",
                    "--gcs", f"udpout://127.0.0.1:{p_gcs}", "--api",
                    f"udpout://127.0.0.1:{p_api}"], tmp_path / "plant.log")
    bridge = start_logged([str(BIN / "mavlink-bridge"), "--autopilot", f"udpin://127.0.0.1:{p_onb}",
                     "--endpoint", f"companion=udpin://127.0.0.1:{p_comp}"],
                    tmp_path / "bridge.log")
    comp = None
    try:
        time.sleep(0.3)
        comp = start_logged([str(BIN / "companion"), "--connect", f"udpout://127.0.0.1:{p_comp}",
                       "--mode", "attitude", "--lockstep", "--log", str(tmp_path / "c.csv")],
                      tmp_path / "companion.log")
        deadline = time.monotonic() + 120
        while "Offboard: fly" not in (tmp_path / "companion.log").read_text():
            assert time.monotonic() < deadline and comp.poll() is None, \
                (tmp_path / "companion.log").read_text()[-1500:]
            time.sleep(0.1)
        time.sleep(0.5)
        # from the kill, not from the reaping: tearing down the plant (~200 MiB with numba)
        # took 20 ms once, while the companion's 5 s count starts at the last tick it read
        killed = time.monotonic()
        os.killpg(plant.pid, signal.SIGKILL)
        plant.wait()
        code = comp.wait(timeout=30)
        took = time.monotonic() - killed
        text = (tmp_path / "companion.log").read_text()
        assert code == 1, text[-1500:]
        assert "heartbeat lost" in text and "aborted" in text
        assert 4.95 <= took <= 15.0, took  # 5 s after the last tick (sent at most ms after)
    finally:
        kill_groups(*(p for p in (comp, bridge, plant) if p is not None))


@pytest.mark.parametrize("bad", [["--mode", "sideways"], ["--duration", "-1"],
                                 ["--trajectory", "/nonexistent.toml"]])
def test_companion_cli_refuses_bad_arguments(bad):
    res = subprocess.run([str(BIN / "companion"), "--connect", "udpout://127.0.0.1:9", *bad],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert res.stderr.strip()


def _running_with(text: str) -> list[str]:
    res = subprocess.run(["pgrep", "-af", text], capture_output=True, text=True)
    return [line for line in res.stdout.splitlines() if "pgrep" not in line]


@pytest.mark.parametrize("sig", [signal.SIGINT,
                                 pytest.param(signal.SIGTERM, marks=pytest.mark.slow)])
def test_sitl_flight_stops_every_process_it_started_when_interrupted(tmp_path, sig):
    out = tmp_path / "run"
    # long enough that the (fast) lockstep flight cannot end before the signal
    scenario = short_scenario(tmp_path, duration_s=300.0)
    proc = subprocess.Popen([str(BIN / "sitl-flight"), "--scenario", str(scenario),
                             "--controller", "ndob", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        log = out / "ndob" / "companion.log"
        deadline = time.monotonic() + 120
        while not (log.exists() and "goto start" in log.read_text()):
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.1)
        children = [x for x in _running_with(str(out)) if int(x.split()[0]) != proc.pid]
        assert len(children) == 3, children  # plant, bridge, companion
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 130, err
        assert "every process stopped" in err
        assert _running_with(str(out)) == []
    finally:
        if proc.poll() is None:
            proc.kill()
        for line in _running_with(str(out)):
            os.kill(int(line.split()[0]), signal.SIGKILL)


def test_realtime_run_serves_a_ground_station(tmp_path):
    """--realtime: on the wall clock, with the bridge sending to a ground-station port; the
    GCS hears the autopilot and the companion, and reads a companion gain through the bridge."""
    from sitl_plant.flight import fly_mavlink

    (gcs_port,) = free_udp_ports(1)
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255,
                                     source_component=190)
    heard: dict[tuple[int, int], int] = {}
    texts: list[str] = []
    values: dict[str, float] = {}
    import threading

    done = threading.Event()

    def listen() -> None:
        asked_s = -1.0
        while not done.is_set():
            m = gcs.recv_match(blocking=True, timeout=0.2)
            if m is None:
                continue
            src = (m.get_srcSystem(), m.get_srcComponent())
            heard[src] = heard.get(src, 0) + 1
            if m.get_type() == "STATUSTEXT":
                texts.append(m.text)
            elif m.get_type() == "PARAM_VALUE" and src == (1, 191):
                values[m.param_id] = m.param_value
            now = time.monotonic()
            if "NDOB_K1" not in values and (1, 191) in heard and now - asked_s > 1.0:
                gcs.mav.param_request_read_send(1, 191, b"NDOB_K1", -1)  # as QGC: retried
                asked_s = now

    t = threading.Thread(target=listen, daemon=True)
    t.start()
    sc = load_scenario(short_scenario(tmp_path, duration_s=2.5))
    t0 = time.monotonic()
    try:
        run = fly_mavlink(sc, "ndob", tmp_path / "rt", realtime=True, scenario_start_s=18.0,
                          gcs_url=f"udpout://127.0.0.1:{gcs_port}")
    finally:
        done.set()
        t.join(2)
        gcs.close()
    wall = time.monotonic() - t0
    assert wall >= 18.0 + 2.5  # real time, not lockstep
    assert heard.get((1, 1), 0) > 100 and heard.get((1, 191), 0) >= 10
    assert any("Offboard: fly" in x for x in texts)
    assert values.get("NDOB_K1") == pytest.approx(sc.ndob.k1, rel=1e-6)
    assert run.metrics.max_pos_error_m < 0.2  # real time on a shared machine: late steps
