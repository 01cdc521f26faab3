"""The `sitl-plant` process: lockstep determinism, speed factor, port in use, clean stop."""

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from netutil import free_udp_ports
from pymavlink import mavutil

SCRIPT = str(Path(sys.executable).parent / "sitl-plant")


def links(ports: list[int]) -> list[str]:
    return ["--gcs", f"udpout://127.0.0.1:{ports[0]}", "--api", f"udpout://127.0.0.1:{ports[1]}",
            "--onboard", f"udpout://127.0.0.1:{ports[2]}"]


def test_lockstep_runs_are_byte_identical_and_readable_by_pymavlink(tmp_path):
    logs = []
    for k in range(2):
        tlog = tmp_path / f"run{k}.tlog"
        res = subprocess.run([SCRIPT, "--lockstep", "--duration", "5", "--tlog", str(tlog),
                              *links(free_udp_ports(3))], capture_output=True, text=True,
                             timeout=120)
        assert res.returncode == 0, res.stderr
        logs.append(tlog.read_bytes())
    assert len(logs[0]) > 50_000 and logs[0] == logs[1]
    mlog = mavutil.mavlink_connection(str(tmp_path / "run0.tlog"))
    types: dict[str, int] = {}
    while (m := mlog.recv_match()) is not None:
        types[m.get_type()] = types.get(m.get_type(), 0) + 1
    assert types["HEARTBEAT"] >= 3 * 5  # 1 Hz on each of the three links
    assert types["ATTITUDE"] > 200


def _started(proc: subprocess.Popen) -> float:
    """Wait for the plant's start-up line (imports done, links open); its wall time."""
    assert proc.stderr is not None
    for line in proc.stderr:
        if "links:" in line:
            return time.monotonic()
    raise AssertionError(f"no start-up line, exit {proc.wait()}")


def test_speed_factor_scales_wall_time():
    proc = subprocess.Popen([SCRIPT, "--speed", "4", "--duration", "4",
                             *links(free_udp_ports(3))], stderr=subprocess.PIPE, text=True)
    try:
        t0 = _started(proc)
        _, err = proc.communicate(timeout=60)
        wall = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert 0.9 < wall < 2.5  # 4 simulated s at 4×: ~1 s from the start of the loop


def test_port_in_use_is_a_clear_error():
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    port = busy.getsockname()[1]
    try:
        p = free_udp_ports(2)
        res = subprocess.run([SCRIPT, "--gcs", f"udpin://127.0.0.1:{port}",
                              "--api", f"udpout://127.0.0.1:{p[0]}",
                              "--onboard", f"udpout://127.0.0.1:{p[1]}", "--duration", "1"],
                             capture_output=True, text=True, timeout=60)
    finally:
        busy.close()
    assert res.returncode == 2
    assert f"127.0.0.1:{port} already in use" in res.stderr and "Traceback" not in res.stderr


def test_sigint_stops_cleanly():
    proc = subprocess.Popen([SCRIPT, *links(free_udp_ports(3))], stderr=subprocess.PIPE,
                            text=True)
    try:
        _started(proc)
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "stopped" in err and "Traceback" not in err


def test_bad_arguments():
    res = subprocess.run([SCRIPT, "--gcs", "udp://nowhere", "--duration", "1"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "udp://nowhere" in res.stderr
    res = subprocess.run([SCRIPT, "--scenario", "no_such", "--duration", "1"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "no_such" in res.stderr


def test_sigint_stops_a_plant_waiting_for_its_lockstep_peer():
    """No companion ever answers: the plant waits (up to 60 s for a first peer) but a SIGINT
    stops it at once, with its logs closed."""
    proc = subprocess.Popen([SCRIPT, *links(free_udp_ports(3)), "--lockstep",
                             "--lockstep-peer", "1:191"], stderr=subprocess.PIPE, text=True)
    try:
        _started(proc)
        time.sleep(0.5)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=20)
        waited = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "stopped" in err and "Traceback" not in err
    assert waited < 3.0  # not the 60 s first-peer timeout
