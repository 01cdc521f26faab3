"""`sitl-plant` end to end, driven by the real clients users point at PX4 SITL.

Every test starts its own `sitl-plant` process on free UDP ports (never PX4's defaults), at
`SPEED` times real time, and stops it with SIGINT, requiring exit status 0. The clients are
the installed `mavsdk` 4 (native binding, wall-clock timeouts), pymavlink and MAVProxy, and
the scripts in examples/. The plant's own log (and MAVSDK's) is printed at teardown, so a
failing test shows both.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("mavsdk")

from mavsdk import Autopilot  # noqa: E402
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.mission import MissionAsync, MissionItem, MissionPlan  # noqa: E402
from mavsdk.asyncio.plugins.offboard import Attitude, OffboardAsync, PositionNedYaw  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync, ParamError, ParamResult  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync  # noqa: E402
from mavsdk.logging import LogLevel, log_subscribe  # noqa: E402
from netutil import free_udp_ports  # noqa: E402
from pymavlink import mavutil  # noqa: E402

BIN = Path(sys.executable).parent
SITL_PLANT = BIN / "sitl-plant"
MAVPROXY = BIN / "mavproxy.py"
EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SPEED = 2.0                 # simulation seconds per wall second
EARTH_RADIUS_M = 6378137.0


# ---------------------------------------------------------------------------------------------
# The plant process




@dataclass
class Plant:
    proc: subprocess.Popen
    gcs_port: int
    api_port: int
    onboard_port: int
    log_path: Path
    speed: float

    @property
    def mavsdk_url(self) -> str:
        """Where MAVSDK listens for the API link (PX4 SITL: udpin://0.0.0.0:14540)."""
        return f"udpin://127.0.0.1:{self.api_port}"

    @property
    def gcs_url(self) -> str:
        """Where a ground station listens for the GCS link, pymavlink syntax (PX4: 14550)."""
        return f"udpin:127.0.0.1:{self.gcs_port}"

    def wall_s(self, sim_s: float) -> float:
        return sim_s / self.speed

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def stop(self, timeout_s: float = 15.0) -> int:
        """SIGINT, wait; kill after timeout_s. Returns the exit status (kill → -9)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        return self.proc.returncode


@contextlib.contextmanager
def running_plant(tmp_path: Path, speed: float = SPEED, extra: tuple[str, ...] = ()):
    """A `sitl-plant` on free ports; stopped with SIGINT at exit, which must give status 0."""
    assert SITL_PLANT.exists(), f"{SITL_PLANT} missing: pip install -e . in the venv"
    gcs, api, onboard = free_udp_ports(3)
    log_path = tmp_path / f"sitl-plant-{gcs}.log"
    cmd = [str(SITL_PLANT), "--speed", f"{speed:g}",
           "--gcs", f"udpout://127.0.0.1:{gcs}", "--api", f"udpout://127.0.0.1:{api}",
           "--onboard", f"udpout://127.0.0.1:{onboard}",
           "--duration", "3600", *extra]  # --duration: a leaked plant ends by itself
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log,
                                stderr=subprocess.STDOUT)
    plant = Plant(proc, gcs, api, onboard, log_path, speed)
    early_exit = None
    try:
        yield plant
        early_exit = proc.poll()
    finally:
        rc = plant.stop()
        print(f"---- sitl-plant ({' '.join(cmd[1:])}) exit {rc}, log:\n{plant.log()[-6000:]}")
    assert early_exit is None, f"sitl-plant exited by itself with {early_exit}"
    assert rc == 0, f"sitl-plant exited with {rc} on SIGINT"


@pytest.fixture
def plant(tmp_path):
    with running_plant(tmp_path) as p:
        yield p


# ---------------------------------------------------------------------------------------------
# MAVSDK helpers


def _mavsdk_log(level: LogLevel, msg: str, file: str | None, line: int) -> bool:
    if level >= LogLevel.INFO:
        print(f"[mavsdk {level.name}] {msg}", flush=True)
    return True


@dataclass
class Drone:
    mavsdk: Mavsdk
    connection: Any
    system: Any
    action: ActionAsync
    telemetry: TelemetryAsync
    mission: MissionAsync
    param: ParamAsync
    offboard: OffboardAsync


@contextlib.asynccontextmanager
async def mavsdk_drone(plant: Plant, timeout_s: float = 20.0):
    """MAVSDK connected to the plant's API link, as a MAVSDK script connects to PX4 SITL."""
    log_subscribe(_mavsdk_log)
    mav = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        handle = await mav.add_any_connection(plant.mavsdk_url)
        system = await mav.first_autopilot(timeout_s=timeout_s)
        assert system is not None, f"MAVSDK found no autopilot within {timeout_s} s"
        yield Drone(mav, handle, system, ActionAsync(system), TelemetryAsync(system),
                    MissionAsync(system), ParamAsync(system), OffboardAsync(system))
    finally:
        mav.destroy()


def run_async(coro: Awaitable, timeout_s: float) -> Any:
    """Run a test coroutine with an overall wall-clock limit."""
    async def limited():
        return await asyncio.wait_for(coro, timeout_s)
    return asyncio.run(limited())


async def wait_for(get: Callable[[], Awaitable], pred: Callable[[Any], bool], timeout_s: float,
                   what: str, period_s: float = 0.05) -> Any:
    """Poll `await get()` until pred(value); return the value, or fail naming the last one."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while True:
        value = await get()
        if pred(value):
            return value
        if loop.time() > deadline:
            raise AssertionError(f"{what}: not within {timeout_s:.1f} s wall, last {value}")
        await asyncio.sleep(period_s)


async def wait_healthy(d: Drone, timeout_s: float = 20.0) -> None:
    await wait_for(d.telemetry.health,
                   lambda h: h.is_global_position_ok and h.is_home_position_ok,
                   timeout_s, "health global position + home ok")


async def arm_and_take_off(d: Drone, plant: Plant) -> float:
    """Arm, take off, wait for Hold at MIS_TAKEOFF_ALT; returns MIS_TAKEOFF_ALT."""
    takeoff_alt_m = await d.param.get_param_float("MIS_TAKEOFF_ALT")
    await d.action.arm()
    await wait_for(d.telemetry.armed, bool, 2.0, "armed")
    await d.action.takeoff()
    await wait_for(d.telemetry.flight_mode, lambda m: m == FlightMode.TAKEOFF, 2.0,
                   "flight mode TAKEOFF")
    await wait_for(d.telemetry.in_air, bool, plant.wall_s(5.0) + 2.0, "in_air")
    # climb at MPC_TKO_SPEED (1.5 m/s), then PX4 switches to Hold
    await wait_for(d.telemetry.flight_mode, lambda m: m == FlightMode.HOLD,
                   plant.wall_s(takeoff_alt_m / 1.5 + 8.0) + 2.0, "flight mode HOLD after take-off")
    return takeoff_alt_m


async def land_and_disarm(d: Drone, plant: Plant, height_m: float) -> None:
    await d.action.land()
    await wait_for(d.telemetry.flight_mode, lambda m: m == FlightMode.LAND, 2.0, "mode LAND")
    await wait_for(d.telemetry.landed_state, lambda s: s == LandedState.ON_GROUND,
                   plant.wall_s(height_m / 0.5 + 8.0) + 2.0, "landed state ON_GROUND")
    await wait_for(d.telemetry.armed, lambda a: not a, plant.wall_s(2.0 + 3.0) + 2.0,
                   "auto-disarm after landing (COM_DISARM_LAND 2 s)")


def ned_of(lat0: float, lon0: float, lat: float, lon: float) -> tuple[float, float]:
    """North/east offsets (m) of (lat, lon) from (lat0, lon0); flat earth, fine below 1 km."""
    north = math.radians(lat - lat0) * EARTH_RADIUS_M
    east = math.radians(lon - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
    return north, east


def latlon_of(lat0: float, lon0: float, north_m: float, east_m: float) -> tuple[float, float]:
    return (lat0 + math.degrees(north_m / EARTH_RADIUS_M),
            lon0 + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat0)))))


# ---------------------------------------------------------------------------------------------
# pymavlink helpers (the GCS link, as a ground station or PX4 script sees it)


def gcs_connection(plant: Plant, timeout_s: float = 15.0):
    master = mavutil.mavlink_connection(plant.gcs_url, source_system=254, source_component=190)
    hb = master.wait_heartbeat(timeout=timeout_s)
    assert hb is not None, "no HEARTBEAT on the GCS link"
    return master


def recv(master, msg_type: str, timeout_s: float, cond: Callable[[Any], bool] | None = None):
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        msg = master.recv_match(type=msg_type, blocking=True, timeout=left)
        if msg is not None and (cond is None or cond(msg)):
            return msg
    raise AssertionError(f"no matching {msg_type} within {timeout_s:.1f} s")


# ---------------------------------------------------------------------------------------------
# Tests


def test_gcs_link_identity_and_sigint(plant):
    """HEARTBEAT as PX4 sends it; AUTOPILOT_VERSION on request; the plant stops on SIGINT."""
    master = gcs_connection(plant)
    try:
        hb = recv(master, "HEARTBEAT", 5, lambda m: m.get_srcComponent() == 1)
        assert hb.get_srcSystem() == 1
        assert hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4
        assert hb.type == mavutil.mavlink.MAV_TYPE_OCTOROTOR
        assert hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert not hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.system_status == mavutil.mavlink.MAV_STATE_STANDBY
        assert master.mavlink20()
        master.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                     mavutil.mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                     0, 0, 0, 0, 0, 0)
        ack = recv(master, "COMMAND_ACK", 3,
                   lambda m: m.command == mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE)
        assert ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED
        assert ack.target_system in (0, 254)
        ver = recv(master, "AUTOPILOT_VERSION", 3)
        cap = mavutil.mavlink
        for bit in (cap.MAV_PROTOCOL_CAPABILITY_MISSION_INT, cap.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
                    cap.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
                    cap.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
                    cap.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET,
                    cap.MAV_PROTOCOL_CAPABILITY_COMMAND_INT):
            assert ver.capabilities & bit, f"capability bit {bit:#x} missing"
        # heartbeat at 1 Hz of simulation time
        t0 = time.monotonic()
        for _ in range(3):
            recv(master, "HEARTBEAT", 3, lambda m: m.get_srcComponent() == 1)
        period_sim_s = (time.monotonic() - t0) / 3 * plant.speed
        assert 0.6 < period_sim_s < 1.4, period_sim_s
    finally:
        master.close()


def test_mavsdk_takeoff_mission_rtl(plant):
    """Connect, health, arm, take off to MIS_TAKEOFF_ALT, four-waypoint mission with RTL after
    (upload, download and compare, start, progress to the end), land where it started."""
    wp_alt_m, half_side_m, speed_m_s = 5.0, 5.0, 4.0

    async def flight():
        async with mavsdk_drone(plant) as d:
            assert await d.system.autopilot_type() == Autopilot.PX4
            await wait_healthy(d)
            home = await d.telemetry.home()
            start = await d.telemetry.position()
            assert ned_of(home.latitude_deg, home.longitude_deg, start.latitude_deg,
                          start.longitude_deg) == pytest.approx((0.0, 0.0), abs=0.5)
            # MAVSDK's value is its last EXTENDED_SYS_STATE: UNKNOWN until the first has come
            # (seen once in a fresh clone's run, right after the position), so wait for it
            await wait_for(d.telemetry.landed_state, lambda st: st == LandedState.ON_GROUND,
                           plant.wall_s(2.0) + 2.0, "landed state ON_GROUND before take-off")

            takeoff_alt_m = await arm_and_take_off(d, plant)
            assert takeoff_alt_m == pytest.approx(await d.action.get_takeoff_altitude())
            alts = []
            t_end = time.monotonic() + plant.wall_s(3.0)
            while time.monotonic() < t_end:
                alts.append((await d.telemetry.position()).relative_altitude_m)
                await asyncio.sleep(0.05)
            assert min(alts) > takeoff_alt_m - 0.3 and max(alts) < takeoff_alt_m + 0.3, \
                (takeoff_alt_m, min(alts), max(alts))

            # the mission: a square centred on home
            corners = [(half_side_m, half_side_m), (half_side_m, -half_side_m),
                       (-half_side_m, -half_side_m), (-half_side_m, half_side_m)]
            items = []
            for n, e in corners:
                lat, lon = latlon_of(home.latitude_deg, home.longitude_deg, n, e)
                items.append(MissionItem(latitude_deg=lat, longitude_deg=lon,
                                         relative_altitude_m=wp_alt_m, speed_m_s=speed_m_s,
                                         is_fly_through=False, acceptance_radius_m=1.0))
            await d.mission.set_return_to_launch_after_mission(True)
            await d.action.set_return_to_launch_altitude(wp_alt_m)
            assert await d.param.get_param_float("RTL_RETURN_ALT") == pytest.approx(wp_alt_m)
            await d.mission.upload_mission(MissionPlan(items))

            await d.mission.set_return_to_launch_after_mission(False)
            down = (await d.mission.download_mission()).mission_items
            assert await d.mission.get_return_to_launch_after_mission(), "RTL item lost"
            assert len(down) == len(items)
            for up, dn in zip(items, down, strict=True):
                assert dn.latitude_deg == pytest.approx(up.latitude_deg, abs=1.5e-7)
                assert dn.longitude_deg == pytest.approx(up.longitude_deg, abs=1.5e-7)
                assert dn.relative_altitude_m == pytest.approx(wp_alt_m, abs=1e-4)
                assert dn.speed_m_s == pytest.approx(speed_m_s, abs=1e-4)
                assert dn.acceptance_radius_m == pytest.approx(1.0, abs=1e-4)
                assert dn.is_fly_through is False and math.isnan(dn.yaw_deg)

            progress: list[tuple[int, int]] = []

            async def collect():
                async for p in d.mission.subscribe_mission_progress():
                    progress.append((p.current, p.total))

            task = asyncio.create_task(collect())
            await d.mission.start_mission()
            await wait_for(d.telemetry.flight_mode, lambda m: m == FlightMode.MISSION, 2.0,
                           "flight mode MISSION")
            # fly it, recording the closest approach to every corner and when it happened
            closest = [(math.inf, 0.0, 0.0)] * len(corners)
            loop = asyncio.get_running_loop()
            deadline = loop.time() + plant.wall_s(60.0)
            while not await d.mission.is_mission_finished():
                assert loop.time() < deadline, f"mission not finished, progress {progress}"
                pos = await d.telemetry.position()
                n, e = ned_of(home.latitude_deg, home.longitude_deg, pos.latitude_deg,
                              pos.longitude_deg)
                for i, (cn, ce) in enumerate(corners):
                    dist = math.hypot(n - cn, e - ce)
                    if dist < closest[i][0]:
                        closest[i] = (dist, loop.time(), pos.relative_altitude_m)
                await asyncio.sleep(0.02)
            for i, (dist, _, alt) in enumerate(closest):
                assert dist < 1.0 + 0.5, f"waypoint {i} missed by {dist:.2f} m"
                assert alt == pytest.approx(wp_alt_m, abs=0.5), f"waypoint {i} at {alt:.2f} m"
            times = [t for _, t, _ in closest]
            assert times == sorted(times), "waypoints visited out of order"
            await asyncio.sleep(0.3)
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            assert progress and progress[-1] == (4, 4), progress
            assert [c for c, _ in progress] == sorted(c for c, _ in progress), progress

            await wait_for(d.telemetry.flight_mode,
                           lambda m: m in (FlightMode.RETURN_TO_LAUNCH, FlightMode.LAND),
                           plant.wall_s(3.0) + 1.0, "RTL after the mission")
            await wait_for(d.telemetry.landed_state, lambda s: s == LandedState.ON_GROUND,
                           plant.wall_s(40.0), "landed after RTL")
            await wait_for(d.telemetry.armed, lambda a: not a, plant.wall_s(5.0) + 2.0,
                           "disarmed after RTL")
            end = await d.telemetry.position()
            off = ned_of(start.latitude_deg, start.longitude_deg, end.latitude_deg,
                         end.longitude_deg)
            assert math.hypot(*off) < 1.0, f"landed {off} m from where it started"
            assert end.relative_altitude_m == pytest.approx(0.0, abs=0.3)

    run_async(flight(), 150.0)


def test_mavsdk_params(plant):
    """get/set of float and int parameters (byte-wise ints, even NaN-looking bit patterns),
    wrong type and unknown name errors, the full list, and the GCS link seeing the change."""
    async def params():
        async with mavsdk_drone(plant) as d:
            p = d.param
            assert await p.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(2.5)
            await p.set_param_float("MIS_TAKEOFF_ALT", 3.25)
            assert await p.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(3.25)
            assert await d.action.get_takeoff_altitude() == pytest.approx(3.25)

            assert await p.get_param_int("SYS_AUTOSTART") == 8001
            assert await p.get_param_int("NAV_DLL_ACT") == 0
            await p.set_param_int("NAV_DLL_ACT", 2)
            assert await p.get_param_int("NAV_DLL_ACT") == 2
            snan_bits = 0x7F800001  # as a float32 this is a signalling NaN
            await p.set_param_int("CAL_ACC0_ID", snan_bits)
            assert await p.get_param_int("CAL_ACC0_ID") == snan_bits

            with pytest.raises(ParamError) as err:
                await p.get_param_int("MIS_TAKEOFF_ALT")
            assert err.value.result == ParamResult.WRONG_TYPE
            with pytest.raises(ParamError):
                await p.get_param_float("NO_SUCH_PARAM")

            allp = await p.get_all_params()
            floats = {x.name: x.value for x in allp.float_params}
            ints = {x.name: x.value for x in allp.int_params}
            assert len(floats) + len(ints) >= 30
            assert floats["MIS_TAKEOFF_ALT"] == pytest.approx(3.25)
            assert ints["NAV_DLL_ACT"] == 2 and ints["CAL_ACC0_ID"] == snan_bits
            assert ints["MAV_SYS_ID"] == 1 and "COM_OF_LOSS_T" in floats

    run_async(params(), 60.0)
    master = gcs_connection(plant)
    try:
        master.param_fetch_one("MIS_TAKEOFF_ALT")
        msg = recv(master, "PARAM_VALUE", 3, lambda m: m.param_id == "MIS_TAKEOFF_ALT")
        assert msg.param_value == pytest.approx(3.25)
        assert msg.param_type == mavutil.mavlink.MAV_PARAM_TYPE_REAL32
    finally:
        master.close()


def test_mavsdk_offboard_position_and_attitude(plant):
    """Offboard: a NED position setpoint is reached and held (±0.3 m), an attitude setpoint
    (roll 10°, hover thrust) is tracked, stop() leaves offboard for Hold; then land."""
    async def flight():
        async with mavsdk_drone(plant) as d:
            await wait_healthy(d)
            await arm_and_take_off(d, plant)
            here = (await d.telemetry.position_velocity_ned()).position
            target = (here.north_m + 3.0, here.east_m - 2.0, here.down_m - 1.0)
            await d.offboard.set_position_ned(PositionNedYaw(*target, 0.0))
            await d.offboard.start()
            assert await d.offboard.is_active()
            await wait_for(d.telemetry.flight_mode, lambda m: m == FlightMode.OFFBOARD, 2.0,
                           "flight mode OFFBOARD")

            async def dist():
                p = (await d.telemetry.position_velocity_ned()).position
                return math.dist((p.north_m, p.east_m, p.down_m), target)

            await wait_for(dist, lambda x: x < 0.3, plant.wall_s(15.0), "offboard position")
            # a raw step (PX4 does not smooth offboard setpoints): some overshoot, then hold
            errs = []
            t_end = time.monotonic() + plant.wall_s(5.0)
            while time.monotonic() < t_end:
                errs.append((time.monotonic(), await dist()))
                await asyncio.sleep(0.05)
            assert max(e for _, e in errs) < 0.6, "overshoot"
            held = [e for t, e in errs if t > t_end - plant.wall_s(2.0)]
            assert max(held) < 0.15, max(held)
            yaw_deg = (await d.telemetry.attitude_euler()).yaw_deg
            assert yaw_deg == pytest.approx(0.0, abs=3.0)

            hover = await d.param.get_param_float("MPC_THR_HOVER")
            await d.offboard.set_attitude(Attitude(10.0, 0.0, 0.0, hover))
            await asyncio.sleep(plant.wall_s(0.8))
            att = await d.telemetry.attitude_euler()
            print(f"attitude setpoint roll 10 deg, thrust {hover:.2f}: {att}")
            await d.offboard.set_position_ned(PositionNedYaw(*target, 0.0))
            assert att.roll_deg == pytest.approx(10.0, abs=2.5), att
            assert att.pitch_deg == pytest.approx(0.0, abs=2.5), att
            assert (await d.telemetry.flight_mode()) == FlightMode.OFFBOARD
            await wait_for(dist, lambda x: x < 0.5, plant.wall_s(15.0), "back at the setpoint")

            await d.offboard.stop()
            await wait_for(d.telemetry.flight_mode, lambda m: m == FlightMode.HOLD, 2.0,
                           "Hold after offboard stop")
            assert not await d.offboard.is_active()
            await land_and_disarm(d, plant, -target[2])

    run_async(flight(), 120.0)


def test_offboard_loss_falls_back_to_hold(plant):
    """Setpoints stop (MAVSDK's link goes away) without leaving offboard: after COM_OF_LOSS_T
    the vehicle switches to Hold/Position on its own and keeps its altitude."""
    async def flight():
        async with mavsdk_drone(plant) as d:
            await wait_healthy(d)
            loss_t_s = await d.param.get_param_float("COM_OF_LOSS_T")
            await arm_and_take_off(d, plant)
            here = (await d.telemetry.position_velocity_ned()).position
            await d.offboard.set_position_ned(PositionNedYaw(here.north_m, here.east_m,
                                                             here.down_m, 0.0))
            await d.offboard.start()
            await wait_for(d.telemetry.flight_mode, lambda m: m == FlightMode.OFFBOARD, 2.0,
                           "flight mode OFFBOARD")
            await asyncio.sleep(plant.wall_s(1.0))
            master = gcs_connection(plant)
            try:
                recv(master, "HEARTBEAT", 3, lambda m: m.get_srcComponent() == 1)
                assert master.flightmode == "OFFBOARD"
                alt0 = recv(master, "GLOBAL_POSITION_INT", 2).relative_alt * 1e-3
                await d.mavsdk.remove_connection(d.connection)   # setpoints stop here
                t0 = time.monotonic()
                loop = asyncio.get_running_loop()
                hb = await loop.run_in_executor(None, lambda: recv(
                    master, "HEARTBEAT", plant.wall_s(loss_t_s + 3.0),
                    lambda m: m.get_srcComponent() == 1 and master.flightmode != "OFFBOARD"))
                dt_sim = (time.monotonic() - t0) * plant.speed
                mode = master.flightmode
                print(f"offboard loss: {mode} {dt_sim:.2f} s (sim) after the last setpoint")
                assert hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
                assert mode in ("LOITER", "POSCTL"), mode
                # detected on a 1 Hz heartbeat: up to one period after the switch
                assert loss_t_s - 0.2 < dt_sim < loss_t_s + 1.0 + 0.6, (loss_t_s, dt_sim)
                alts = [recv(master, "GLOBAL_POSITION_INT", 2).relative_alt * 1e-3
                        for _ in range(10)]
                assert max(abs(a - alt0) for a in alts) < 0.5, (alt0, alts)
            finally:
                master.close()

    run_async(flight(), 90.0)


# the mission example is slow-marked: the same upload-and-fly path is covered by
# test_mavsdk_takeoff_mission_rtl and the companion's mission test (suite time budget)
EXAMPLE_SCRIPTS = ["mavsdk_takeoff_land.py",
                   pytest.param("mavsdk_mission.py", marks=pytest.mark.slow),
                   "mavsdk_offboard.py", "pymavlink_takeoff_land.py", "pymavlink_params.py"]


@pytest.mark.parametrize("script", EXAMPLE_SCRIPTS)
def test_example_script(tmp_path, script):
    """Each examples/ script, run as a user would against PX4 SITL, succeeds on the plant."""
    with running_plant(tmp_path) as p:
        url = p.mavsdk_url if script.startswith("mavsdk") else p.gcs_url
        try:
            res = subprocess.run([sys.executable, str(EXAMPLES / script), "--url", url],
                                 capture_output=True, text=True, timeout=150)
        except subprocess.TimeoutExpired as exc:
            out = f"{exc.stdout}\n{exc.stderr}"
            raise AssertionError(f"{script} hung; output so far:\n{out}") from None
        print(f"---- {script} exit {res.returncode}\n{res.stdout}\n{res.stderr}")
        assert res.returncode == 0, res.stderr[-2000:]
        assert res.stdout.rstrip().endswith("OK")


# ---------------------------------------------------------------------------------------------
# MAVProxy as the ground station


class MavProxy:
    """mavproxy.py on the GCS link, driven through stdin; its output collected line by line.

    MAVProxy prints its prompt ("LOITER> ", the current mode) without a newline, so it
    prefixes the next output line; an empty input line makes it print the prompt again.
    """

    def __init__(self, plant: Plant, tmp_path: Path) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1", TERM="dumb")
        self.proc = subprocess.Popen(
            [sys.executable, str(MAVPROXY), f"--master={plant.gcs_url}", "--no-state",
             "--default-modules=param,arm,mode,cmdlong,wp,misc"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            env=env, cwd=tmp_path)
        self.lines: queue.Queue[str] = queue.Queue()
        self.transcript: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        """Split the output at newlines and after every prompt ("LOITER> ")."""
        assert self.proc.stdout is not None
        fd, buf = self.proc.stdout.fileno(), ""
        while chunk := os.read(fd, 4096):
            buf += chunk.decode(errors="replace")
            while m := re.search(r"\n|[A-Z][A-Z0-9_]*> ", buf):
                self.lines.put(buf[:m.end()].rstrip("\n"))
                buf = buf[m.end():]

    def send(self, command: str) -> None:
        assert self.proc.stdin is not None
        self.transcript.append(f">>> {command}")
        self.proc.stdin.write(command.encode() + b"\n")
        self.proc.stdin.flush()

    def expect(self, pattern: str, timeout_s: float, poke_s: float | None = None,
               poke: str = "") -> re.Match:
        """First output line matching the regex; with poke_s, the line `poke` every poke_s."""
        deadline = time.monotonic() + timeout_s
        next_poke = time.monotonic() + (poke_s or math.inf)
        while (left := deadline - time.monotonic()) > 0:
            try:
                line = self.lines.get(timeout=min(left, max(next_poke - time.monotonic(), 0.01)))
            except queue.Empty:
                if poke_s is not None and time.monotonic() >= next_poke:
                    self.proc.stdin.write(poke.encode() + b"\n")
                    self.proc.stdin.flush()
                    next_poke = time.monotonic() + poke_s
                continue
            self.transcript.append(line)
            if m := re.search(pattern, line):
                return m
        raise AssertionError(f"MAVProxy printed nothing matching {pattern!r} in {timeout_s:.0f} s")

    def close(self) -> None:
        """`exit` (MAVProxy then exits with status 1 by design), kill if it hangs."""
        if self.proc.poll() is None:
            with contextlib.suppress(OSError):
                self.send("exit")
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        print("---- MAVProxy transcript\n" + "\n".join(self.transcript[-400:]))


def test_mavproxy_ground_station(plant, tmp_path):
    """MAVProxy as the ground station: sees the vehicle and its mode, fetches every parameter
    (the same count MAVSDK gets), sets one, arms, changes mode (TAKEOFF, then LAND)."""
    mp = MavProxy(plant, tmp_path)
    try:
        mp.expect(r"Detected vehicle 1:1", 20)
        mode = mp.expect(r"Mode (\w+)", 10).group(1)
        assert mode in ("LOITER", "POSCTL", "MANUAL", "ALTCTL"), mode
        count = int(mp.expect(r"Received (\d+) parameters", 30).group(1))
        mavsdk_params = run_async(_mavsdk_param_count(plant), 30.0)
        assert count == mavsdk_params >= 30, (count, mavsdk_params)
        mp.send("param show MIS_TAKEOFF_ALT")
        mp.expect(r"MIS_TAKEOFF_ALT\s+2\.5\b", 5)
        mp.send("param set MIS_TAKEOFF_ALT 6")
        mp.expect(r"MIS_TAKEOFF_ALT\s+6(\.0*)?\b", 5, poke_s=0.5, poke="param show MIS_TAKEOFF_ALT")
        mp.send("mode")
        modes = mp.expect(r"Available modes:(.*)", 5).group(1)
        assert {"POSCTL", "LOITER", "MISSION", "RTL", "LAND", "OFFBOARD", "TAKEOFF"} <= \
            {m.strip() for m in modes.split(",")}, modes

        # MAVProxy 1.8.75's "mode NAME" is broken for PX4 (it passes pymavlink's px4_map tuple
        # as a float: "required argument is not a float"), so modes go as raw DO_SET_MODE
        # (param1 1 = custom, param2 main mode, param3 sub mode), as PX4 users of MAVProxy do.
        mp.send("arm throttle")
        mp.expect(r"Got COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED", 5)
        mp.expect(r"(?<!DIS)ARMED", 5)
        mp.send("long DO_SET_MODE 1 4 2")   # AUTO.TAKEOFF to MIS_TAKEOFF_ALT
        mp.expect(r"Got COMMAND_ACK: DO_SET_MODE: ACCEPTED", 5)
        mp.expect(r"TAKEOFF>", 5, poke_s=0.2)
        # 6 m at MPC_TKO_SPEED 1.5 m/s, then Hold
        mp.expect(r"LOITER>", plant.wall_s(15.0), poke_s=0.2)
        mp.send("long DO_SET_MODE 1 4 6")   # AUTO.LAND
        mp.expect(r"Got COMMAND_ACK: DO_SET_MODE: ACCEPTED", 5)
        mp.expect(r"LAND>", 5, poke_s=0.2)
        mp.expect(r"DISARMED", plant.wall_s(6.0 / 0.5 + 8.0))
    finally:
        mp.close()


async def _mavsdk_param_count(plant: Plant) -> int:
    async with mavsdk_drone(plant) as d:
        allp = await d.param.get_all_params()
        return len(allp.int_params) + len(allp.float_params) + len(allp.custom_params)
