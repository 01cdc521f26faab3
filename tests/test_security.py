"""Signing and the command allow-list across real processes (issue 6, security).

sitl-plant, mavlink-bridge and companion share one key file (``--signing-key-file``,
``--require-signing``); the plant also takes commands only from systems 1 and 255
(``--allow-sysid``). A pymavlink "intruder" on the plant's GCS link sends ARM and
DO_SET_MODE unsigned, with a wrong key, and signed from a system not on the list: none has
any effect (no COMMAND_ACK, not armed, the flight goes on) and the plant counts each kind.
"""

from __future__ import annotations

import hashlib
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from netutil import free_udp_ports, kill_groups, start_logged
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M

BIN = Path(sys.executable).parent
KEY = hashlib.sha256(b"issue 6: the companion link").digest()
WRONG = hashlib.sha256(b"somebody else").digest()
MAV_MODE_FLAG_SAFETY_ARMED = 128






def _interrupt(p: subprocess.Popen, timeout_s: float = 10.0) -> int:
    os.killpg(p.pid, signal.SIGINT)
    return p.wait(timeout_s)


def _wait_for(path: Path, text: str, proc: subprocess.Popen, timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    while True:
        log = path.read_text(encoding="utf-8", errors="replace")
        if text in log:
            return log
        assert proc.poll() is None and time.monotonic() < deadline, log[-2000:]
        time.sleep(0.05)


def _counters(log: str, name: str) -> dict[str, int]:
    """The security counters the process logged at exit for link ``name``."""
    m = re.search(re.escape(name) + r": signing: (\d+) signed in, (\d+) unsigned accepted, "
                  r"rejected (\d+) \(unsigned (\d+), bad signature (\d+), replayed (\d+)\); "
                  r"allow-list dropped (\d+)", log)
    assert m, log[-2000:]
    keys = ("signed_in", "unsigned_in", "rejected", "unsigned", "bad_signature", "replayed",
            "filtered")
    return dict(zip(keys, (int(g) for g in m.groups()), strict=True))


class Gcs:
    """A pymavlink ground station listening where the plant's GCS link sends. It receives
    with no key (pymavlink then accepts signed frames unchecked, so no answer is missed) and
    sends as any of several identities: ``who`` = (system id, key or None)."""

    def __init__(self, port: int) -> None:
        self.m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255,
                                            source_component=190)
        self._packers: dict[tuple[int, bytes | None], M.MAVLink] = {}

    def wait_heartbeat(self, timeout_s: float = 30.0):
        hb = self.m.recv_match(type="HEARTBEAT", blocking=True, timeout=timeout_s)
        assert hb is not None, "no heartbeat from the plant"
        return hb

    def send(self, msg, who: tuple[int, bytes | None]) -> None:
        mav = self._packers.get(who)
        if mav is None:
            mav = M.MAVLink(None, srcSystem=who[0], srcComponent=190)
            if who[1] is not None:
                mav.signing.secret_key = who[1]
                mav.signing.sign_outgoing = True
                mav.signing.timestamp = int((time.time() - 1_420_070_400) * 100_000)
            self._packers[who] = mav
        self.m.write(msg.pack(mav))

    def arm(self, who) -> None:
        self.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                 1, 0, 0, 0, 0, 0, 0), who)

    def land_mode(self, who) -> None:  # PX4 AUTO (4) / LAND (6)
        self.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                                 1, 4, 6, 0, 0, 0, 0), who)

    def acks(self, seconds: float) -> tuple[list, bool]:
        """COMMAND_ACKs received in ``seconds``, and whether a heartbeat said armed."""
        acks, armed = [], False
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            msg = self.m.recv_match(blocking=True, timeout=0.1)
            if msg is None:
                continue
            if msg.get_type() == "COMMAND_ACK":
                acks.append(msg)
            elif msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
                armed |= bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        return acks, armed

    def close(self) -> None:
        self.m.close()


UNSIGNED = (255, None)
WRONG_KEY = (255, WRONG)
FOREIGN = (42, KEY)  # the right key, a system not on the allow-list
GENUINE = (255, KEY)


def test_signed_flight_through_the_bridge_and_intruders_change_nothing(tmp_path):
    keyfile = tmp_path / "link.key"
    keyfile.write_text(KEY.hex() + "\n")
    os.chmod(keyfile, 0o600)
    sec = ["--signing-key-file", str(keyfile), "--require-signing"]
    p_onb, p_comp, p_gcs, p_api = free_udp_ports(4)
    plant = start_logged([str(BIN / "sitl-plant"), "--scenario", "sitl", "--lockstep",
                    "--lockstep-peer", "1:191", "--peer-timeout", "1",
                    "--onboard", f"udpout://127.0.0.1:{p_onb}",
                    "--gcs", f"udpout://127.0.0.1:{p_gcs}", "--api", f"udpout://127.0.0.1:{p_api}",
                    *sec, "--allow-sysid", "1,255"], tmp_path / "plant.log")
    bridge = start_logged([str(BIN / "mavlink-bridge"), "--autopilot", f"udpin://127.0.0.1:{p_onb}",
                     "--endpoint", f"companion=udpin://127.0.0.1:{p_comp}",
                     "--stats-interval", "0", *sec], tmp_path / "bridge.log")
    procs = [plant, bridge]
    gcs: Gcs | None = None
    try:
        # While the plant waits for its lockstep peer: ARM and LAND mode from three intruders.
        gcs = Gcs(p_gcs)
        gcs.wait_heartbeat()
        intruders = (UNSIGNED, WRONG_KEY, FOREIGN)
        for _ in range(3):
            for who in intruders:
                gcs.arm(who)
                gcs.land_mode(who)
        acks, armed = gcs.acks(1.0)
        assert acks == [] and not armed
        comp = start_logged([str(BIN / "companion"), "--connect", f"udpout://127.0.0.1:{p_comp}",
                       "--mode", "attitude", "--lockstep", "--duration", "2", *sec],
                      tmp_path / "companion.log")
        procs.append(comp)
        _wait_for(tmp_path / "companion.log", "Offboard: fly", comp, 60)
        for _ in range(5):  # mid-flight: LAND mode from each intruder
            for who in intruders:
                gcs.land_mode(who)
        assert comp.wait(60) == 0, (tmp_path / "companion.log").read_text()[-2000:]
        clog = (tmp_path / "companion.log").read_text()
        assert "companion: done" in clog
        c = _counters(clog, "companion")
        assert c["signed_in"] > 1000 and c["rejected"] == 0 and c["unsigned_in"] == 0
        gcs.acks(0.5)  # drain
        # a genuine ground station (the key, system 255) is obeyed: LAND accepted
        gcs.land_mode(GENUINE)
        acks, _ = gcs.acks(1.5)
        assert any(a.command == M.MAV_CMD_DO_SET_MODE and a.result == 0 for a in acks), acks
        assert _interrupt(plant) == 0 and _interrupt(bridge) == 0
        plog = (tmp_path / "plant.log").read_text()
        g = _counters(plog, "sitl-plant: link gcs0")
        # 6 commands + 5 mid-flight each from the unsigned and the wrong-key intruder
        assert g["unsigned"] >= 11 and g["bad_signature"] >= 11
        assert g["filtered"] >= 11 and "system 42" in plog
        onb = _counters(plog, "sitl-plant: link onboard")
        assert onb["rejected"] == 0 and onb["signed_in"] > 1000
        b = _counters((tmp_path / "bridge.log").read_text(), "mavlink-bridge: companion")
        assert b["rejected"] == 0 and b["signed_in"] > 1000
        # the signatures went through the bridge untouched: the plant accepted them
    finally:
        if gcs is not None:
            gcs.close()
        kill_groups(*procs)


def test_wrong_key_companion_is_rejected_and_never_flies(tmp_path):
    keyfile, wrongfile = tmp_path / "a.key", tmp_path / "b.key"
    keyfile.write_bytes(KEY)  # 32 raw bytes
    wrongfile.write_text(WRONG.hex())
    p_onb, p_gcs, p_api = free_udp_ports(3)
    plant = start_logged([str(BIN / "sitl-plant"), "--scenario", "sitl",
                    "--onboard", f"udpout://127.0.0.1:{p_onb}",
                    "--gcs", f"udpout://127.0.0.1:{p_gcs}", "--api", f"udpout://127.0.0.1:{p_api}",
                    "--signing-key-env", "PLANT_KEY", "--require-signing"],
                   tmp_path / "plant.log", env={**os.environ, "PLANT_KEY": KEY.hex()})
    comp = start_logged([str(BIN / "companion"), "--connect", f"udpin://127.0.0.1:{p_onb}",
                   "--mode", "attitude", "--signing-key-file", str(wrongfile),
                   "--require-signing"], tmp_path / "companion.log")
    try:
        _wait_for(tmp_path / "plant.log", "signing required", plant, 30)
        _wait_for(tmp_path / "companion.log", "bad signature", comp, 30)
        time.sleep(1.0)
        assert _interrupt(comp) == 0
        assert _interrupt(plant) == 0
        clog = (tmp_path / "companion.log").read_text()
        plog = (tmp_path / "plant.log").read_text()
        assert "Offboard" not in clog and "airborne" not in clog
        c = _counters(clog, "companion")
        assert c["bad_signature"] > 100 and c["signed_in"] == 0
        onb = _counters(plog, "sitl-plant: link onboard")
        assert onb["bad_signature"] > 0 and onb["signed_in"] == 0
        assert KEY.hex() not in plog and KEY.hex() not in clog
    finally:
        kill_groups(comp, plant)


def test_defaults_bind_to_loopback_and_keys_never_come_from_the_command_line(tmp_path):
    from mavlink_bridge.urls import parse_endpoint
    from sitl_plant.mav.process import _parser

    args = _parser().parse_args([])
    for url in (args.api, args.onboard, "udpout://127.0.0.1:14550"):
        assert parse_endpoint(url).host == "127.0.0.1"
    # the bridge: an empty host means loopback, not every interface
    p = subprocess.Popen([str(BIN / "mavlink-bridge"), "--autopilot", "udpin://:0",
                          "--endpoint", "gcs=udpin://:0", "--duration", "0.5"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    try:
        _, err = p.communicate(timeout=30)
    finally:
        kill_groups(p)
    assert p.returncode == 0, err
    assert err.count("(bound 127.0.0.1:") == 2 and "0.0.0.0" not in err
    # no option takes a key literal; bad key sources are refused (exit 2, naming them)


def test_bad_security_options_are_refused_by_all_three(tmp_path, capsys, monkeypatch):
    from companion.process import main as companion_main
    from mavlink_bridge.cli import main as bridge_main
    from sitl_plant.mav.process import main as plant_main

    monkeypatch.delenv("UNSET_KEY_VAR_X", raising=False)
    bad = tmp_path / "short.key"
    bad.write_text("abcd")
    mains = {"sitl-plant": (plant_main, []),
             "companion": (companion_main, ["--connect", "udpout://127.0.0.1:9"]),
             "mavlink-bridge": (bridge_main, ["--autopilot", "udpin://:0",
                                              "--endpoint", "g=udpin://:0"])}
    for exe, (main, base) in mains.items():
        for extra, why in ((["--require-signing"], "needs --signing-key"),
                           (["--signing-key-file", str(bad)], "short.key"),
                           (["--signing-key-file", str(tmp_path / "none")], "cannot read"),
                           (["--signing-key-env", KEY.hex()], "not a key"),
                           (["--signing-key-env", "UNSET_KEY_VAR_X"], "UNSET_KEY_VAR_X"),
                           (["--allow-sysid", "1,300"], "--allow-sysid")):
            assert main([*base, *extra]) == 2, (exe, extra)
            err = capsys.readouterr().err
            assert why in err and KEY.hex() not in err, (exe, extra, err)
