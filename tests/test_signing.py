"""MAVLink 2 signing on MavConnection (mavlink_bridge.signing): signed exchange over memory
links, unsigned / wrong-key / replayed / altered frames rejected and counted by reason, the
allow-unsigned ids, keys from files and environment variables, the source allow-list."""

from __future__ import annotations

import hashlib
import os

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as M

from companion.params import ConfigError
from mavlink_bridge.connection import MavConnection, encode
from mavlink_bridge.signing import (
    SIGNING_EPOCH_UNIX_S,
    SigningConfig,
    SourceAllowList,
    load_key,
    parse_key,
    signing_timestamp,
)
from mavlink_bridge.transport import MemoryTransport

KEY = hashlib.sha256(b"insulator cleaning").digest()
OTHER = hashlib.sha256(b"somebody else").digest()
T0 = SIGNING_EPOCH_UNIX_S + 3.0e8  # some Unix time in 2024


class Clock:
    def __init__(self, t: float = T0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def pair(tx_cfg: SigningConfig | None, rx_cfg: SigningConfig | None, clock: Clock | None = None,
         **rx_kw):
    clock = clock or Clock()
    a, b = MemoryTransport.pair()
    tx = MavConnection(a, system_id=1, component_id=191, signing=tx_cfg, signing_clock=clock)
    rx = MavConnection(b, system_id=1, component_id=1, signing=rx_cfg, signing_clock=clock,
                       **rx_kw)
    return tx, rx, clock


def heartbeat():
    return M.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)


def arm():
    return M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)


def test_signed_exchange_both_ways_and_frame_layout():
    cfg = SigningConfig(KEY, link_id=3)
    tx, rx, clock = pair(cfg, cfg)
    for k in range(20):
        clock.t += 0.004
        frame = tx.send(arm() if k % 2 else heartbeat())
        assert frame[2] & M.MAVLINK_IFLAG_SIGNED and frame[-13] == 3
        got = rx.poll()
        assert len(got) == 1 and got[0].msg.get_signed() and got[0].raw == frame
    rx.send(heartbeat())
    assert [r.name for r in tx.poll()] == ["HEARTBEAT"]
    assert rx.stats.signing.signed_in == 20 and rx.stats.signing.rejected == 0
    assert tx.stats.signing.signed_out == 20 and tx.stats.signing.signed_in == 1
    # pymavlink's own checker agrees with our signature
    ref = M.MAVLink(None)
    ref.signing.secret_key = KEY
    assert ref.decode(bytearray(frame)).get_type() == "COMMAND_LONG"


def test_timestamps_follow_the_wall_clock_and_never_repeat():
    cfg = SigningConfig(KEY)
    tx, rx, clock = pair(cfg, cfg)
    stamps = []
    for _ in range(5):  # the clock stands still: timestamps still increase by one per frame
        f = tx.send(heartbeat())
        stamps.append(int.from_bytes(f[-12:-6], "little"))
    assert stamps == list(range(stamps[0], stamps[0] + 5))
    assert stamps[0] == signing_timestamp(clock.t)
    clock.t += 10.0
    f = tx.send(heartbeat())
    assert int.from_bytes(f[-12:-6], "little") == signing_timestamp(clock.t)
    assert len(rx.poll()) == 6


def test_unsigned_and_wrong_key_rejected_and_counted_when_required():
    cfg = SigningConfig(KEY)
    logs: list[str] = []
    _, rx, _ = pair(None, cfg, log=logs.append)
    for _ in range(5):
        rx.feed(encode(arm(), system_id=42, component_id=1))  # MAVLink 2 unsigned
        rx.feed(encode(arm(), system_id=42, force_mavlink1=True))  # MAVLink 1: never signed
    assert rx.stats.signing.unsigned == 10 and rx.stats.received == 0
    assert rx.stats.signature_errors == 10 and rx.stats.crc_errors == 0
    wrong, rx2, _ = pair(SigningConfig(OTHER), cfg)
    for _ in range(7):
        wrong.send(arm())
    assert rx2.poll() == [] and rx2.stats.signing.bad_signature == 7
    assert rx2.stats.signing.rejected == 7 and rx2.stats.signing.signed_in == 0
    assert logs and "unsigned frame from system 42" in logs[0]
    assert len(logs) == 1  # one line per (reason, source), then every 1000th


def test_altered_signed_frame_is_rejected():
    cfg = SigningConfig(KEY)
    tx, rx, _ = pair(cfg, cfg)
    frame = bytearray(tx.encode(arm()))
    good = bytes(frame)
    frame[-1] ^= 0x01  # signature byte
    assert rx.feed(bytes(frame)) == []
    frame = bytearray(good)
    frame[-8] ^= 0x40  # timestamp: the signature no longer matches
    assert rx.feed(bytes(frame)) == []
    assert rx.stats.signing.bad_signature == 2
    assert len(rx.feed(good)) == 1  # the genuine frame still passes afterwards


def test_replayed_frames_rejected_per_stream():
    cfg = SigningConfig(KEY)
    tx, rx, clock = pair(cfg, cfg)
    frames = [tx.encode(arm()) for _ in range(10)]
    for f in frames:
        assert len(rx.feed(f)) == 1
    for f in frames:  # captured and sent again: every one is an old timestamp
        assert rx.feed(f) == []
    assert rx.stats.signing.replayed == 10 and rx.stats.signing.signed_in == 10
    # out of order within one stream counts as a replay too (the rule is "strictly newer")
    a, b = tx.encode(arm()), tx.encode(arm())
    assert len(rx.feed(b)) == 1 and rx.feed(a) == []
    assert rx.stats.signing.replayed == 11
    # another link id is another stream: accepted
    tx3, _, _ = pair(SigningConfig(KEY, link_id=9), None, clock)
    assert len(rx.feed(tx3.encode(arm()))) == 1


def test_new_stream_older_than_a_minute_is_a_replay():
    cfg = SigningConfig(KEY)
    old_clock = Clock(T0 - 120.0)
    tx, _, _ = pair(cfg, None, old_clock)
    captured = tx.encode(arm())  # signed two minutes ago
    _, rx, _ = pair(None, cfg, Clock(T0))
    assert rx.feed(captured) == [] and rx.stats.signing.replayed == 1
    old_clock.t = T0 - 30.0  # 30 s behind: a peer whose clock lags, accepted
    assert len(rx.feed(tx.encode(arm()))) == 1


def test_forged_future_timestamp_does_not_block_genuine_frames():
    """pymavlink's check_signature records the timestamp before checking the signature; ours
    does not, so a forged frame with a far-future timestamp changes nothing."""
    cfg = SigningConfig(KEY)
    tx, rx, clock = pair(cfg, cfg)
    assert len(rx.feed(tx.encode(arm()))) == 1
    forger, _, _ = pair(SigningConfig(OTHER), None, Clock(T0 + 1e6))
    assert rx.feed(forger.encode(arm())) == []
    clock.t += 0.01
    assert len(rx.feed(tx.encode(arm()))) == 1
    assert rx.stats.signing.bad_signature == 1 and rx.stats.signing.replayed == 0


def test_unsigned_accepted_when_not_required_but_bad_signatures_never():
    cfg = SigningConfig(KEY, require=False)
    _, rx, _ = pair(None, cfg)
    assert len(rx.feed(encode(arm(), system_id=255))) == 1
    assert len(rx.feed(encode(arm(), system_id=255, force_mavlink1=True))) == 1
    wrong, _, _ = pair(SigningConfig(OTHER), None)
    assert rx.feed(wrong.encode(arm())) == []
    s = rx.stats.signing
    assert (s.unsigned_in, s.bad_signature, s.unsigned) == (2, 1, 0)


def test_allow_unsigned_ids_only():
    cfg = SigningConfig(KEY, allow_unsigned=frozenset({M.MAVLINK_MSG_ID_RADIO_STATUS}))
    _, rx, _ = pair(None, cfg)
    radio = M.MAVLink_radio_status_message(200, 180, 90, 10, 12, 0, 0)
    assert [r.name for r in rx.feed(encode(radio, system_id=51, component_id=68))] == [
        "RADIO_STATUS"]
    assert rx.feed(encode(arm())) == [] and rx.feed(encode(heartbeat())) == []
    assert rx.stats.signing.unsigned == 2 and rx.stats.signing.unsigned_in == 1


def test_signed_frames_recovered_after_noise_in_a_stream():
    cfg = SigningConfig(KEY)
    tx, rx, _ = pair(cfg, cfg)
    data = b"\xfd\x07noise" + tx.encode(heartbeat()) + bytes(range(40)) + tx.encode(arm())
    got = []
    for k in range(0, len(data), 7):  # a byte stream, 7 bytes at a time
        got += rx.feed(data[k:k + 7], "tcp", datagram=False)
    assert [r.name for r in got] == ["HEARTBEAT", "COMMAND_LONG"]


def test_key_from_file_hex_raw_and_env(tmp_path):
    hexfile = tmp_path / "key.hex"
    hexfile.write_text(KEY.hex().upper() + "\n")
    raw = tmp_path / "key.bin"
    raw.write_bytes(KEY)
    assert load_key(path=hexfile) == KEY and load_key(path=raw) == KEY
    cfg = SigningConfig.from_file(hexfile, link_id=2, allow_unsigned=[109])
    assert cfg.key == KEY and cfg.link_id == 2 and cfg.allow_unsigned == frozenset({109})
    assert KEY.hex() not in repr(cfg) and "key=" not in repr(cfg)
    env = {"DRONE_MAV_KEY": "0x" + KEY.hex()}
    assert SigningConfig.from_env("DRONE_MAV_KEY", environ=env).key == KEY
    os.environ["TEST_SIGNING_KEY_6"] = KEY.hex()
    try:
        assert SigningConfig.from_env("TEST_SIGNING_KEY_6").source.endswith("TEST_SIGNING_KEY_6")
    finally:
        del os.environ["TEST_SIGNING_KEY_6"]


@pytest.mark.parametrize(("content", "match"), [
    (b"abc", "32 raw bytes or 64 hex digits, got 3 bytes"),
    (b"zz" * 32, "not hexadecimal"),
    (b"00" * 32, "all zeros"),
    (bytes(32), "all zeros"),
    (b"ab" * 33, "got 66 bytes"),
])
def test_bad_key_files_name_the_file(tmp_path, content, match):
    f = tmp_path / "bad.key"
    f.write_bytes(content)
    with pytest.raises(ConfigError, match=match) as exc:
        SigningConfig.from_file(f)
    assert str(f) in str(exc.value)


def test_bad_key_sources():
    with pytest.raises(ConfigError, match="cannot read"):
        load_key(path="/nonexistent/dir/key")
    with pytest.raises(ConfigError, match="NOPE_KEY is not set"):
        SigningConfig.from_env("NOPE_KEY", environ={})
    with pytest.raises(ConfigError, match="environment variable K: .*not hexadecimal"):
        SigningConfig.from_env("K", environ={"K": "g" * 64})
    with pytest.raises(ConfigError, match="exactly one"):
        load_key()
    with pytest.raises(ConfigError, match="link_id"):
        SigningConfig(KEY, link_id=256)
    with pytest.raises(ConfigError, match="32 bytes"):
        SigningConfig(KEY[:31])
    assert parse_key(KEY.hex().encode(), "x") == KEY


def test_source_allow_list_drops_commands_from_others():
    allow = SourceAllowList.parse("1, 245")
    logs: list[str] = []
    _, rx, _ = pair(None, None, allow_sources=allow, log=logs.append)
    assert len(rx.feed(encode(arm(), system_id=245, component_id=190))) == 1
    assert len(rx.feed(encode(arm(), system_id=1, component_id=191))) == 1
    for _ in range(3):
        assert rx.feed(encode(arm(), system_id=66, component_id=190)) == []
    sp = M.MAVLink_set_attitude_target_message(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.5)
    assert rx.feed(encode(sp, system_id=66)) == []
    # telemetry and heartbeats from anyone still pass (only commands are filtered)
    assert len(rx.feed(encode(heartbeat(), system_id=66))) == 1
    assert rx.stats.filtered[66] == 4 and sum(rx.stats.filtered.values()) == 4
    assert logs == ["mavlink: command from system 66 dropped (COMMAND_LONG: system id not on "
                    "the allow-list; 1 so far)"]
    every = SourceAllowList(frozenset({1}), message_ids=None)
    assert not every.admits(M.MAVLINK_MSG_ID_HEARTBEAT, 2) and every.admits(0, 1)


def test_allow_list_errors():
    with pytest.raises(ConfigError, match="--allow-sysid: 'one' must be system ids"):
        SourceAllowList.parse("one", "--allow-sysid")
    with pytest.raises(ConfigError, match="256 must be an integer in"):
        SourceAllowList.parse("1,256")
    with pytest.raises(ConfigError, match="empty"):
        SourceAllowList.parse("")


def test_plant_behind_a_signed_link_obeys_only_signed_fresh_commands():
    """The plant's GCS link with signing required (connection swapped in after construction:
    the CLI wiring is not done here): an unsigned or wrongly signed ARM is dropped before the
    autopilot sees it (no ACK), a signed one arms, and the same signed frame replayed after a
    disarm does nothing."""
    from sitl_plant.autopilot.geo import GeoPoint
    from sitl_plant.mav.process import PX4_HOME, LinkSpec, PlantProcess

    box: dict[str, PlantProcess] = {}
    a, b = MemoryTransport.pair(clock=lambda: box["p"].time_s if "p" in box else 0.0)
    proc = box["p"] = PlantProcess("sitl", [LinkSpec("gcs", "memory", "normal", True)],
                                   home=GeoPoint(*PX4_HOME), transports={"gcs": a},
                                   log=lambda s: None)
    clock = Clock()
    cfg = SigningConfig(KEY)
    link = proc.server.links[0]
    link.conn = MavConnection(a, system_id=1, component_id=1, signing=cfg, signing_clock=clock)
    gcs = MavConnection(b, system_id=255, component_id=190, signing=cfg, signing_clock=clock)
    intruder = MavConnection(b, system_id=255, component_id=190)
    forger = MavConnection(b, system_id=255, component_id=190,
                           signing=SigningConfig(OTHER), signing_clock=clock)

    def run(s: float) -> list:
        out = []
        for _ in range(round(s / 0.004)):
            proc.control_step()
            clock.t += 0.004
            out += [r.msg for r in gcs.poll()]
        return out

    def armed() -> bool:
        return proc.server.autopilot.telemetry(proc.server.state).armed

    try:
        run(1.0)
        arm_cmd = M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        for conn in (intruder, forger):
            conn.send(arm_cmd)
            got = run(0.1)
            assert not armed() and not [m for m in got if m.get_type() == "COMMAND_ACK"]
        captured = gcs.send(arm_cmd)
        got = run(0.1)
        assert armed() and [m.result for m in got if m.get_type() == "COMMAND_ACK"] == [0]
        assert all(m.get_signed() for m in got)  # the plant signs what it sends
        gcs.send(M.MAVLink_command_long_message(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0))
        run(0.1)
        assert not armed()
        b.send(captured)  # the recorded signed ARM, replayed
        run(0.1)
        assert not armed()
        s = link.conn.stats.signing
        assert (s.unsigned, s.bad_signature, s.replayed) == (1, 1, 1)
    finally:
        proc.close()


_ATTACKS = ("genuine", "genuine", "unsigned", "wrong_key", "replay", "altered")


def _signing_case(plan: list[str], flip: int) -> None:
    from fuzzutil import TALLY

    cfg = SigningConfig(KEY, allow_unsigned=frozenset({M.MAVLINK_MSG_ID_RADIO_STATUS}))
    tx, rx, clock = pair(cfg, cfg)
    wrong, _, _ = pair(SigningConfig(OTHER), None, clock)
    plain, _, _ = pair(None, None, clock)
    sent: list[bytes] = []
    expect = {"genuine": 0, "unsigned": 0, "wrong_key": 0, "replay": 0, "altered": 0}
    for what in plan:
        clock.t += 0.001
        if what == "replay" and not sent:
            what = "genuine"
        if what == "genuine":
            frame = tx.encode(arm())
            sent.append(frame)
        elif what == "unsigned":
            frame = plain.encode(arm())
        elif what == "wrong_key":
            frame = wrong.encode(arm())
        elif what == "replay":
            frame = sent[flip % len(sent)]
        else:
            b = bytearray(tx.encode(arm()))
            b[10 + flip % (len(b) - 10)] ^= 1 << (flip % 8)  # payload, CRC or signature block
            frame = bytes(b)
        expect[what] += 1
        got = rx.feed(frame)
        TALLY.inputs["signing"] += 1
        assert len(got) == (what == "genuine"), (what, got)
    s = rx.stats.signing
    assert s.signed_in == expect["genuine"]
    assert s.unsigned == expect["unsigned"] and s.replayed == expect["replay"]
    # an altered frame fails its CRC (counted there) or, CRC intact, its signature
    assert s.bad_signature + rx.stats.crc_errors + rx.stats.bad_frames == \
        expect["wrong_key"] + expect["altered"]
    for k in ("unsigned", "replayed", "bad_signature"):
        TALLY.outcomes[f"signing: rejected {k}"] += getattr(s, k)
    TALLY.outcomes["signing: rejected altered (CRC)"] += rx.stats.crc_errors + rx.stats.bad_frames
    TALLY.outcomes["signing: accepted genuine"] += s.signed_in
    TALLY.invalid_executed["signing"] += 0  # every accepted frame was a genuine one (above)
    TALLY.crashes["signing"] += 0


_FAST = settings(derandomize=True, deadline=None, database=None, max_examples=200)


@_FAST
@given(st.lists(st.sampled_from(_ATTACKS), min_size=1, max_size=30), st.integers(0, 10**6))
def test_signing_campaign_counts_every_rejection_by_reason(plan, flip):
    _signing_case(plan, flip)


@pytest.mark.slow
@settings(_FAST, max_examples=3000)
@given(st.lists(st.sampled_from(_ATTACKS), min_size=1, max_size=30), st.integers(0, 10**6))
def test_signing_long_campaign(plan, flip):
    _signing_case(plan, flip)
