"""Replay of signed packets across processes (issue 6, security).

A ``sitl-plant`` requiring MAVLink 2 signing (``--signing-key-file``, ``--require-signing``)
listens on a udpin GCS link. A ground station with the key sends a signed forced ARM — its
datagram is kept byte for byte, as a sniffer on the loopback would record it — then a signed
DISARM. Later the captured ARM is sent again from another socket: its signature is valid but
its timestamp is older than the stream's last one, so the plant rejects it as *replayed*,
sends no COMMAND_ACK and stays disarmed. A frame signed with a timestamp 120 s in the past on
a fresh stream (link id) is rejected as replayed too (a new stream may be at most 60 s
behind). A fresh command from the second socket, signed now, is obeyed: the socket is not
what is checked. The plant's exit counters (per link) must show exactly these rejections.
"""

from __future__ import annotations

import hashlib
import os
import signal
import socket
import sys
import time
from pathlib import Path

import pytest
from netutil import free_udp_ports, kill_groups, start_logged
from pymavlink.dialects.v20 import common as M
from test_security import _counters

BIN = Path(sys.executable).parent
KEY = hashlib.sha256(b"issue 6: replay").digest()
EPOCH_2015 = 1_420_070_400
ARMED = M.MAV_MODE_FLAG_SAFETY_ARMED


class Station:
    """A UDP socket with its own MAVLink 2 signer (``link_id``; timestamp = now + offset)."""

    def __init__(self, port: int, link_id: int, ts_offset_s: float = 0.0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.dest = ("127.0.0.1", port)
        self.mav = M.MAVLink(None, srcSystem=255, srcComponent=190)
        self.mav.signing.secret_key = KEY
        self.mav.signing.sign_outgoing = True
        self.mav.signing.link_id = link_id
        self.mav.signing.timestamp = int((time.time() + ts_offset_s - EPOCH_2015) * 100_000)
        self.parser = M.MAVLink(None)  # no key: reads the plant's signed frames unchecked
        self.parser.robust_parsing = True

    def send(self, msg) -> bytes:
        data = msg.pack(self.mav)
        self.sock.sendto(data, self.dest)
        return data

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.dest)

    def receive(self, seconds: float) -> list:
        out, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data = self.sock.recv(65535)
            except BlockingIOError:
                time.sleep(0.01)
                continue
            out.extend(self.parser.parse_buffer(data) or [])
        return out

    def close(self) -> None:
        self.sock.close()


def _arm(value: float):
    return M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, value,
                                          21196, 0, 0, 0, 0, 0)


def _acks(msgs: list, command: int) -> list[int]:
    return [m.result for m in msgs if m.get_type() == "COMMAND_ACK" and m.command == command]


def _armed(msgs: list) -> list[bool]:
    return [bool(m.base_mode & ARMED) for m in msgs
            if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1]


@pytest.mark.slow  # a real-time plant for ~6 s; pytest -m slow
def test_replayed_signed_command_is_rejected_and_counted(tmp_path):
    keyfile = tmp_path / "link.key"
    keyfile.write_text(KEY.hex())
    os.chmod(keyfile, 0o600)
    p_gcs, p_onb, p_api = free_udp_ports(3)
    plant = start_logged([str(BIN / "sitl-plant"), "--scenario", "sitl",
                          "--gcs", f"udpin://127.0.0.1:{p_gcs}",
                          "--onboard", f"udpout://127.0.0.1:{p_onb}",
                          "--api", f"udpout://127.0.0.1:{p_api}",
                          "--signing-key-file", str(keyfile), "--require-signing"],
                         tmp_path / "plant.log")
    a = Station(p_gcs, link_id=1)
    b = Station(p_gcs, link_id=2)
    c = Station(p_gcs, link_id=3, ts_offset_s=-120.0)
    try:
        deadline = time.monotonic() + 60
        while "links:" not in (tmp_path / "plant.log").read_text():
            assert plant.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        a.send(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))  # udpin: speak first
        assert a.receive(1.0), "no telemetry from the plant"
        captured = a.send(_arm(1))  # the datagram as it went over UDP
        got = a.receive(1.5)
        assert _acks(got, M.MAV_CMD_COMPONENT_ARM_DISARM) == [M.MAV_RESULT_ACCEPTED]
        assert _armed(got)[-1]
        a.send(_arm(0))
        got = a.receive(1.5)
        assert _acks(got, M.MAV_CMD_COMPONENT_ARM_DISARM) == [M.MAV_RESULT_ACCEPTED]
        assert not _armed(got)[-1]
        # later, from another socket: the captured ARM (valid signature, stale timestamp)
        b.send(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))  # fresh: b is a known peer
        for _ in range(3):
            b.send_raw(captured)
        c.send(_arm(1))  # signed 120 s ago, first frame of its stream
        got_a, got_b = a.receive(1.5), b.receive(0.1)
        assert _acks(got_a + got_b, M.MAV_CMD_COMPONENT_ARM_DISARM) == []
        assert not any(_armed(got_a))
        # the same socket with a frame signed now is obeyed
        b.send(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                              M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                              0, 0, 0, 0, 0, 0))
        got_b = b.receive(1.0)
        assert _acks(got_b, M.MAV_CMD_REQUEST_MESSAGE) == [M.MAV_RESULT_ACCEPTED]
        os.killpg(plant.pid, signal.SIGINT)
        assert plant.wait(15) == 0
    finally:
        for s in (a, b, c):
            s.close()
        kill_groups(plant)
    log = (tmp_path / "plant.log").read_text()
    g = _counters(log, "sitl-plant: link gcs0")
    # 3 replays of the captured ARM + 1 frame from 120 s ago; nothing else rejected
    assert g["replayed"] == 4, g
    assert g["rejected"] == 4 and g["bad_signature"] == 0 and g["unsigned"] == 0, g
    assert g["signed_in"] >= 5  # 2 heartbeats, ARM, DISARM, REQUEST_MESSAGE
    assert "replay" in log
    print(f"\nreplay: plant counters {g}")
