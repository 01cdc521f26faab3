"""Faults across real processes (issue 6): the companion SIGKILLed mid-flight (the plant's
offboard-loss failsafe lands the vehicle upright inside the geofence; a restarted companion
flies again), the plant restarted under a running companion (``--reconnect``), and logs left
readable by kill -9 (tlog parsed by pymavlink, CSVs by numpy)."""

from __future__ import annotations

import math
import os
import re
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from netutil import free_udp_ports, kill_groups, start_logged
from pymavlink import mavutil

from companion.flightlog import read_csv_rows, read_flight_log

BIN = Path(sys.executable).parent
FENCE_M = 15.0  # GF_MAX_HOR_DIST set for the flight
MAIN_AUTO, SUB_LAND, SUB_LOITER, MAIN_OFFBOARD = 4, 6, 3, 6
ARMED = 128






def _wait_for(path: Path, text: str, proc: subprocess.Popen, timeout_s: float,
              count: int = 1) -> str:
    deadline = time.monotonic() + timeout_s
    while True:
        log = path.read_text(encoding="utf-8", errors="replace")
        if log.count(text) >= count:
            return log
        assert proc.poll() is None and time.monotonic() < deadline, log[-2000:]
        time.sleep(0.05)


def _plant(ports: tuple[int, int, int], folder: Path, *extra: str) -> list[str]:
    p_onb, p_gcs, p_api = ports
    return [str(BIN / "sitl-plant"), "--scenario", "sitl",
            "--onboard", f"udpout://127.0.0.1:{p_onb}", "--gcs", f"udpout://127.0.0.1:{p_gcs}",
            "--api", f"udpout://127.0.0.1:{p_api}", "--tlog", str(folder / "flight.tlog"),
            "--truth", str(folder / "truth.csv"), *extra]


class Gcs:
    """pymavlink ground station on the plant's GCS link: parameters, mode and time."""

    def __init__(self, port: int) -> None:
        self.m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
        self.modes: list[tuple[int, int, bool]] = []  # (main, sub, armed) as they change
        self.time_s = 0.0  # the autopilot's time (last time_boot_ms seen)
        self.texts: list[str] = []
        self.mode_times: list[float] = []  # autopilot time of each entry of ``modes``

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            msg = self.m.recv_match(blocking=True, timeout=0.05)
            if msg is None or msg.get_srcComponent() != 1:
                continue
            t = msg.get_type()
            if hasattr(msg, "time_boot_ms"):
                self.time_s = max(self.time_s, msg.time_boot_ms * 1e-3)
            if t == "HEARTBEAT":
                mode = ((msg.custom_mode >> 16) & 0xFF, msg.custom_mode >> 24,
                        bool(msg.base_mode & ARMED))
                if not self.modes or self.modes[-1] != mode:
                    self.modes.append(mode)
                    self.mode_times.append(self.time_s)
            elif t == "STATUSTEXT":
                self.texts.append(msg.text)

    def set_param(self, name: str, value: float, is_int: bool) -> None:
        ptype = mavutil.mavlink.MAV_PARAM_TYPE_INT32 if is_int else \
            mavutil.mavlink.MAV_PARAM_TYPE_REAL32
        # integers go bytewise in the float field, as PX4 (PARAM_ENCODE_BYTEWISE)
        wire = struct.unpack("<f", struct.pack("<i", int(value)))[0] if is_int else float(value)
        for _ in range(20):
            self.m.mav.param_set_send(1, 1, name.encode(), wire, ptype)
            msg = self.m.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
            if msg is None or msg.param_id != name:
                continue
            got = (struct.unpack("<i", struct.pack("<f", msg.param_value))[0] if is_int
                   else msg.param_value)
            if math.isclose(got, value):
                return
        raise AssertionError(f"{name} not set")

    def close(self) -> None:
        self.m.close()


def test_companion_sigkilled_failsafe_lands_restart_flies_and_logs_survive_kill9(tmp_path):
    ports = tuple(free_udp_ports(3))
    plant = start_logged(_plant(ports, tmp_path, "--lockstep", "--lockstep-peer", "1:191",
                          "--peer-timeout", "1"), tmp_path / "plant.log")
    procs = [plant]
    gcs: Gcs | None = None
    comp_argv = [str(BIN / "companion"), "--connect", f"udpin://127.0.0.1:{ports[0]}",
                 "--mode", "attitude", "--lockstep"]
    try:
        gcs = Gcs(ports[1])
        gcs.m.wait_heartbeat(timeout=30)
        # the defaults: COM_OBL_RC_ACT 0 (Position; no RC → NAV_RCL_ACT 3, Land) after
        # COM_FAIL_ACT_T = 5 s in Hold
        gcs.set_param("GF_MAX_HOR_DIST", FENCE_M, False)
        c1 = start_logged([*comp_argv, "--log", str(tmp_path / "c1.csv")], tmp_path / "c1.log")
        procs.append(c1)
        _wait_for(tmp_path / "c1.log", "Offboard: fly", c1, 60)
        time.sleep(0.5)
        os.killpg(c1.pid, signal.SIGKILL)
        c1.wait()
        killed = time.monotonic()
        # failsafe: offboard lost → Hold (5 s) → LAND → landed → disarmed (simulation time)
        while not (gcs.modes and gcs.modes[-1][2] is False and any(
                m[:2] == (MAIN_AUTO, SUB_LAND) for m in gcs.modes)):
            assert time.monotonic() - killed < 30, (gcs.modes, gcs.texts)
            gcs.pump(0.1)
        t_disarmed = gcs.time_s
        wall_to_disarm = time.monotonic() - killed
        seq = [m[:2] for m in gcs.modes]
        assert (MAIN_OFFBOARD, 0) in seq
        # (modes repeat with the armed flag: the last OFFBOARD entry, the first LAND one)
        i_ob = len(seq) - 1 - seq[::-1].index((MAIN_OFFBOARD, 0))
        i_land = seq.index((MAIN_AUTO, SUB_LAND))
        assert i_land == i_ob + 2 and seq[i_ob + 1] == (MAIN_AUTO, SUB_LOITER), seq
        # HEARTBEAT at 1 Hz on the GCS link: each mode's first heartbeat is < 1 s late
        t_hold, t_land = gcs.mode_times[i_ob + 1], gcs.mode_times[i_land]
        assert 4.0 < t_land - t_hold < 6.0, (t_hold, t_land)
        assert any("offboard lost" in t for t in gcs.texts), gcs.texts
        assert "Failsafe activated: entering Hold for 5 seconds" in gcs.texts, gcs.texts
        plog = (tmp_path / "plant.log").read_text()
        assert "did not answer within 1 s" in plog
        # a restarted companion is waited for again and flies again
        c2 = start_logged([*comp_argv, "--log", str(tmp_path / "c2.csv")], tmp_path / "c2.log")
        procs.append(c2)
        _wait_for(tmp_path / "c2.log", "Offboard: fly", c2, 60)
        assert "answers again" in (tmp_path / "plant.log").read_text()
        time.sleep(0.5)
        # kill -9 both mid-flight: every log readable up to that moment
        for p in (c2, plant):
            os.killpg(p.pid, signal.SIGKILL)
        for p in (c2, plant):
            p.wait()
    finally:
        if gcs is not None:
            gcs.close()
        kill_groups(*procs)
    _, cols, truth = read_csv_rows(tmp_path / "truth.csv")
    c = {n: i for i, n in enumerate(cols)}
    t = truth[:, c["t_s"]]
    # the landing: the truth row at the disarm time the GCS saw
    k = int(np.searchsorted(t, t_disarmed))
    row = truth[min(k, len(t) - 1)]
    assert abs(row[c["pos_d_m"]]) < 0.05, row[c["pos_d_m"]]
    assert abs(row[c["roll_rad"]]) < 0.05 and abs(row[c["pitch_rad"]]) < 0.05
    seg = truth[t <= t_disarmed]
    hor = np.hypot(seg[:, c["pos_n_m"]], seg[:, c["pos_e_m"]])
    assert hor.max() < FENCE_M
    # the failsafe segment: from the stall (kill + 1 s wall; in sim time a step later) to the
    # disarm. Braking from the helix's speed tilts the vehicle (the land mode's velocity
    # loop, tilt-limited); the last metre down is flown upright.
    t_stall = float(re.search(r"did not answer within 1 s at t = ([0-9.]+) s", plog)[1])
    fs = truth[(t >= t_stall) & (t <= t_disarmed)]
    tilt = np.hypot(fs[:, c["roll_rad"]], fs[:, c["pitch_rad"]])
    assert tilt.max() < math.radians(45.0)  # MPC_TILTMAX_AIR
    low = fs[:, c["pos_d_m"]] > -1.0
    assert low.any() and tilt[low].max() < 0.2, tilt[low].max()
    assert truth[-1, c["pos_d_m"]] < -0.5, "flying again when killed"
    mlog = mavutil.mavlink_connection(str(tmp_path / "flight.tlog"))
    n = 0
    while mlog.recv_match() is not None:
        n += 1
    assert n > 10_000
    for name in ("c1.csv", "c2.csv"):
        phases, rows = read_flight_log(tmp_path / name)
        assert rows.shape[0] > 500 and (rows[:, 1] == phases.index("fly")).any()
    print(f"\nfailsafe: stall at t = {t_stall:.2f} s, Hold seen at {t_hold:.1f} s, Land at "
          f"{t_land:.1f} s, disarmed at t = {t_disarmed:.1f} s "
          f"({wall_to_disarm:.1f} s wall after the kill); max tilt {tilt.max():.2f} rad, "
          f"last metre {tilt[low].max():.3f} rad; landed {hor[-1]:.2f} m from home "
          f"(max {hor.max():.2f} m); truth {len(t)} rows, tlog {n} frames; modes {seq}")


@pytest.mark.slow  # real time: flaky on a loaded machine; pytest -m slow
def test_plant_restarted_under_a_reconnecting_companion(tmp_path):
    """Real time: the plant is SIGKILLed while the companion is in OFFBOARD; the companion's
    3 s heartbeat timeout aborts (setpoints stop); --reconnect waits for the autopilot; a new
    plant on the same ports is flown again from the start."""
    ports = tuple(free_udp_ports(3))
    plant = start_logged(_plant(ports, tmp_path), tmp_path / "plant1.log")
    procs = [plant]
    try:
        comp = start_logged([str(BIN / "companion"), "--connect", f"udpin://127.0.0.1:{ports[0]}",
                       "--mode", "attitude", "--reconnect", "--log", str(tmp_path / "c.csv")],
                      tmp_path / "c.log")
        procs.append(comp)
        _wait_for(tmp_path / "c.log", "Offboard: goto start", comp, 30)
        os.killpg(plant.pid, signal.SIGKILL)
        plant.wait()
        killed = time.monotonic()
        log = _wait_for(tmp_path / "c.log", "--reconnect, waiting", comp, 15)
        # the heartbeat's timeout, or the handback its lost samples caused, giving up for
        # want of an ACK at the same moment (~3 s): either way the autopilot went away
        assert "heartbeat lost" in log or "nothing from the autopilot for" in log
        took = time.monotonic() - killed
        assert 2.5 <= took <= 6.0, took
        time.sleep(1.0)
        (tmp_path / "p2").mkdir()
        procs.append(start_logged(_plant(ports, tmp_path / "p2"), tmp_path / "plant2.log"))
        _wait_for(tmp_path / "c.log", "Offboard: goto start", comp, 30, count=2)
        assert comp.poll() is None
        phases, rows = read_flight_log(tmp_path / "c.csv.1")
        assert rows.shape[0] > 50
    finally:
        kill_groups(*procs)
