"""The companion process: Companion against the real plant in process (lockstep, in-memory
links, one simulation clock) in motor and attitude modes; the CLI against sitl-plant."""

from __future__ import annotations

import socket

import numpy as np
import pytest

from companion.mavlink.offboard import Phase, SetpointKind
from companion.mavlink.profile import Mode
from companion.process import Companion, CompanionConfig, main
from mavlink_bridge.transport import MemoryTransport
from sitl_plant.autopilot.geo import GeoPoint
from sitl_plant.mav.process import PX4_HOME, LinkSpec, PlantProcess

PX4_HOLD = (4 << 16) | (3 << 24)
PX4_OFFBOARD = 6 << 16
DT = 0.004


class Lockstep:
    """Plant process + Companion over in-memory links, alternating control steps."""

    def __init__(self, config: CompanionConfig, comp_clock_rate: float = 1.0) -> None:
        self.k = 0
        self.rate = comp_clock_rate  # the companion's clock s per plant s
        a, b = MemoryTransport.pair(clock=self.now)
        self.proc = PlantProcess("sitl", [LinkSpec("onboard", "memory", "onboard")],
                                 home=GeoPoint(*PX4_HOME), transports={"onboard": a},
                                 log=lambda s: None)
        self.logs: list[str] = []
        self.comp = Companion(b, config, clock=self.comp_now, log=self.logs.append,
                              shared_clock=comp_clock_rate == 1.0)
        self.errors: list[np.ndarray] = []  # truth − reference in FLY (3,), m
        self.est_errors: list[float] = []  # |estimate − reference| in FLY, m
        self.fly_t: list[float] = []
        self.modes: set[int] = set()

    def now(self) -> float:
        return self.k * DT

    def comp_now(self) -> float:
        return self.k * DT * self.rate

    def tick(self) -> None:
        self.proc.control_step()
        self.k += 1
        self.comp.step(self.comp_now())
        ref = self.comp.reference
        if ref is not None and ref.kind is SetpointKind.TRAJECTORY and \
                self.comp.phase is Phase.FLY:
            truth = self.proc.sim.state.pos_ned_m
            self.errors.append(truth - ref.reference.pos_ned_m)
            self.est_errors.append(float(np.linalg.norm(self.comp.estimate.pos_ned_m
                                                        - ref.reference.pos_ned_m)))
            self.fly_t.append(ref.t_traj_s)
        tel = self.proc.server.autopilot.telemetry(self.proc.server.state)
        self.modes.add(tel.custom_mode)

    def run_until(self, done, timeout_s: float) -> None:
        for _ in range(round(timeout_s / DT)):
            self.tick()
            if done():
                return
        raise AssertionError(f"timed out in {self.comp.phase}: {self.logs[-5:]}")

    def close(self) -> None:
        self.proc.close()


def _fly(config: CompanionConfig, comp_clock_rate: float = 1.0) -> Lockstep:
    ls = Lockstep(config, comp_clock_rate)
    try:
        ls.run_until(lambda: ls.comp.phase is Phase.FLY, 30.0)
        tel = ls.proc.server.autopilot.telemetry(ls.proc.server.state)
        assert tel.armed and tel.custom_mode == PX4_OFFBOARD
        # at the helix's start: 2 m above the take-off point, x = 0 (origin shifted by a_x)
        start = ls.comp.trajectory.sample(0.0).pos_ned_m
        assert np.allclose(start, [0.0, 0.0, -2.0], atol=0.1)
        assert np.linalg.norm(ls.comp.estimate.pos_ned_m - start) < 0.2
        assert np.linalg.norm(ls.proc.sim.state.pos_ned_m - start) < 0.5
        ls.run_until(lambda: ls.comp.finished, 20.0)
        for _ in range(round(1.0 / DT)):
            ls.tick()
    finally:
        ls.close()
    return ls


def _check_flight(ls: Lockstep, bound_m: float, duration_s: float) -> str:
    comp = ls.comp
    assert comp.phase is Phase.DONE, comp.state.reason
    assert [s.split(" (")[0] for s in comp.statuses] == [
        "Offboard: streaming", "Offboard: request offboard", "Offboard: arming",
        "Offboard: goto start", "Offboard: fly", "Offboard: handback", "Offboard: done"]
    t = np.array(ls.fly_t)
    assert t[-1] > duration_s - 0.02
    err = np.array(ls.errors)[t >= 2.0]
    e3 = np.linalg.norm(err, axis=1)
    eh = np.hypot(err[:, 0], err[:, 1])
    ee = np.array(ls.est_errors)[t >= 2.0]
    report = (f"truth 3D max {e3.max():.3f} rms {np.sqrt(np.mean(e3**2)):.3f}, horizontal max "
              f"{eh.max():.3f}, estimate-vs-reference max {ee.max():.3f} m")
    # horizontal and in the autopilot's own frame: the control error; the vertical truth
    # error also holds the plant autopilot's local-z offset (~0.2 m after take-off)
    assert eh.max() < bound_m and ee.max() < bound_m, report
    assert e3.max() < bound_m + 0.2, report
    tel = ls.proc.server.autopilot.telemetry(ls.proc.server.state)
    assert tel.custom_mode == PX4_HOLD and tel.armed
    assert PX4_OFFBOARD in ls.modes
    # the helix climbed: 0.5 m/s over the flight
    assert tel.pos_ned_m[2] < -2.0 - 0.5 * duration_s + 0.5
    return report


def test_motor_mode_ndob_flies_the_helix_and_hands_back_to_hold():
    ls = _fly(CompanionConfig(mode="motors", controller="ndob", duration_s=8.0))
    print("\nmotors/ndob:", _check_flight(ls, 0.3, 8.0))


def test_attitude_mode_ndob_flies_the_helix_and_hands_back_to_hold():
    ls = _fly(CompanionConfig(mode="attitude", controller="ndob", duration_s=8.0))
    print("\nattitude/ndob:", _check_flight(ls, 0.5, 8.0))


def test_an_autopilot_clock_slower_than_ours_is_followed():
    # The autopilot's clock 500 ppm slower than ours (5× a crystal's drift): over the ~17 s
    # run its samples' offset to our clock drifts by ~8.5 ms. The EKF runs at our time + the
    # least-latency offset, forgotten at 1 ms/s, so it stays near the newest sample; an
    # all-time offset would put it ~8.5 ms ahead, and after ~17 min past EKF_MAX_LAT.
    drift = 5e-4
    ls = _fly(CompanionConfig(mode="motors", controller="ndob", duration_s=8.0), 1.0 + drift)
    print("\nmotors/ndob, autopilot clock 500 ppm slow:", _check_flight(ls, 0.3, 8.0))
    ekf = ls.comp.ekf
    assert ekf is not None and ekf.n_att_rejected == 0 and ekf.n_pos_rejected == 0
    newest_s = (ls.k - 1) * DT  # the plant's time at its last step, which the companion read
    assert drift * newest_s > 0.008
    assert -1e-9 <= ekf.time_s - newest_s < 1e-3, ekf.time_s - newest_s


def test_config_and_cli_errors():
    with pytest.raises(Exception, match="mode"):
        CompanionConfig(mode="rates")
    assert main(["--connect", "bogus://x"]) == 2
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        assert main(["--connect", f"udpin://127.0.0.1:{s.getsockname()[1]}"]) == 2
    finally:
        s.close()
    assert CompanionConfig(handback=Mode.LAND).handback is Mode.LAND


def test_autopilot_heartbeat_loss_aborts_and_stops_streaming():
    """The plant goes silent mid-flight (process gone): samples stop first (0.5 s: the
    companion tries to hand back to HOLD), then the heartbeat times out (3 s): it aborts —
    never fighting the autopilot's own failsafe — and stops sending setpoints."""
    ls = Lockstep(CompanionConfig(mode="attitude", controller="ndob", duration_s=30.0))
    try:
        ls.run_until(lambda: ls.comp.phase is Phase.FLY, 30.0)
        t_lost = ls.now()
        seen: dict[Phase, float] = {}
        while not ls.comp.finished and ls.now() - t_lost < 10.0:
            ls.k += 1  # time passes, the plant does not step: no telemetry, no heartbeat
            ls.comp.step(ls.now())
            seen.setdefault(ls.comp.phase, ls.now() - t_lost)
        assert ls.comp.phase is Phase.ABORTED
        assert 0.4 <= seen[Phase.HANDBACK] <= 0.7
        # 3 s after the last heartbeat, which came 0–1 s before the plant went silent
        assert 2.0 <= seen[Phase.ABORTED] <= 3.1
        sent_at_abort = ls.comp.link.conn.stats.sent
        for _ in range(round(1.0 / DT)):
            ls.k += 1
            ls.comp.step(ls.now())
        # after the abort only the companion's own 1 Hz heartbeat goes out, no setpoints
        assert ls.comp.link.conn.stats.sent - sent_at_abort <= 2
    finally:
        ls.close()


def test_companion_flies_through_the_bridge_with_20_percent_loss():
    """plant ⇄ mavlink-bridge router ⇄ companion, in process and lockstep, the router dropping
    20 % of what it forwards in each direction (seeded): the companion still gets its stream
    requests and mode changes through (retries), flies the helix and hands back."""
    from mavlink_bridge.connection import MavConnection
    from mavlink_bridge.router import ImpairedTransport, Router
    from mavlink_bridge.transport import LinkImpairment

    k = {"k": 0}

    def now() -> float:
        return k["k"] * DT

    p_side, r_plant = MemoryTransport.pair(clock=now)
    r_comp, c_side = MemoryTransport.pair(clock=now)
    proc = PlantProcess("sitl", [LinkSpec("onboard", "memory", "onboard")],
                        home=GeoPoint(*PX4_HOME), transports={"onboard": p_side},
                        log=lambda s: None)
    lossy = LinkImpairment(loss=0.2)
    router = Router([
        ("autopilot", MavConnection(ImpairedTransport(r_plant, lossy, seed=[7, 1], clock=now),
                                    system_id=1, component_id=158)),
        ("companion", MavConnection(ImpairedTransport(r_comp, lossy, seed=[7, 2], clock=now),
                                    system_id=1, component_id=158)),
    ], clock=now)
    logs: list[str] = []
    comp = Companion(c_side, CompanionConfig(mode="attitude", duration_s=6.0), clock=now,
                     log=logs.append)
    errors = []
    try:
        for _ in range(round(60.0 / DT)):
            proc.control_step()
            router.step(0.0)
            k["k"] += 1
            comp.step(now())
            router.step(0.0)
            ref = comp.reference
            if comp.phase is Phase.FLY and ref is not None and ref.t_traj_s >= 2.0:
                errors.append(np.linalg.norm(proc.sim.state.pos_ned_m - ref.reference.pos_ned_m))
            if comp.finished:
                break
        assert comp.phase is Phase.DONE, logs[-5:]
        dropped = sum(link.injected_dropped for link in router.snapshot().links)
        assert dropped > 1000  # the loss really was there
        e = np.array(errors)
        print(f"\nthrough the bridge, 20 % loss: max {e.max():.3f} m, rms "
              f"{np.sqrt(np.mean(e ** 2)):.3f} m over {len(e)} steps")
        assert len(e) > 500 and e.max() < 0.5
    finally:
        proc.close()
        router.close()


def test_motor_mode_takes_over_a_vehicle_already_in_the_air():
    """A second companion session (motor mode) on a vehicle left hovering in Hold by the
    first: the autopilot says IN_AIR, so no ground take-off at idle thrust (it would drop);
    the cascade takes over where it is and flies the helix."""
    cfg = CompanionConfig(mode="motors", controller="ndob", duration_s=3.0)
    ls = Lockstep(cfg)
    try:
        ls.run_until(lambda: ls.comp.finished, 40.0)
        assert ls.comp.phase is Phase.DONE
        for _ in range(round(2.0 / DT)):  # the autopilot holds it
            ls.tick()
        z0 = float(ls.proc.sim.state.pos_ned_m[2])
        assert z0 < -2.0
        ls.comp.close()
        ls.logs.clear()
        ls.errors.clear()
        ls.fly_t.clear()
        a, b = MemoryTransport.pair(clock=ls.now)  # a new link for the new session
        ls.proc.server.links[0].conn.transport = a
        ls.comp = Companion(b, cfg, clock=ls.now, log=ls.logs.append)
        lowest = z0
        while not ls.comp.finished and ls.now() < 80.0:
            ls.tick()
            lowest = max(lowest, float(ls.proc.sim.state.pos_ned_m[2]))
        assert "companion: taking over in the air" in ls.logs, ls.logs
        assert ls.comp.phase is Phase.DONE and ls.fly_t, ls.logs[-5:]
        assert lowest < z0 + 0.3  # it never dropped
        err = np.linalg.norm(np.array(ls.errors)[np.array(ls.fly_t) >= 1.0], axis=1)
        assert err.max() < 0.3
    finally:
        ls.close()


def test_reconnect_follows_an_autopilot_that_went_away_whatever_the_abort_says() -> None:
    """The plant stops dead in OFFBOARD (nothing more from it): the companion aborts (the
    handback its lost samples cause finds no one to ACK it, or the heartbeat times out, at
    about the same time); for --reconnect either is the autopilot's going away. A live
    autopilot refusing a command, or one never heard, is not."""
    from companion.process import AUTOPILOT_GONE_S, should_reconnect

    ls = Lockstep(CompanionConfig(mode="attitude", controller="ndob", duration_s=None))
    try:
        ls.run_until(lambda: ls.comp.phase is Phase.FLY, 30.0)
        for _ in range(round(10.0 / DT)):  # the plant is dead: only the companion steps
            ls.k += 1
            ls.comp.step(ls.now())
            if ls.comp.phase.terminal:
                break
        assert ls.comp.phase is Phase.ABORTED, ls.logs[-5:]
        # in attitude mode the handback gives up first, at 2.99 s (the old rule, the abort
        # reason alone, did not start again then)
        assert ls.comp.state.reason == "mode hold: no ACK after 5", ls.comp.state.reason
        silent = ls.comp.link.silent_s(ls.now())
        assert 2.5 <= silent <= 3.5, silent  # (the heartbeat timeout is 3 s)
        assert should_reconnect(ls.comp.phase, ls.comp.state.reason, silent)
    finally:
        ls.close()
    assert should_reconnect(Phase.ABORTED, "mode hold: no ACK after 5", AUTOPILOT_GONE_S)
    assert not should_reconnect(Phase.ABORTED, "mode hold: no ACK after 5", 0.004)  # alive
    assert not should_reconnect(Phase.ABORTED, "autopilot is not PX4", float("inf"))
    assert should_reconnect(Phase.ABORTED, "heartbeat lost", 3.0)
    assert not should_reconnect(Phase.DONE, "", 5.0)
