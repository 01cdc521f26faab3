"""The emulated PX4 autopilot core (sitl_plant/autopilot), closed loop with the SITL plant.

Lockstep in simulated time: the `paper` scenario without disturbances, the vehicle starting on
a ground plane at the origin (home = PX4 SITL's default), sensors and EKF in the loop. Checks
use ground truth where they judge the flight and the autopilot's events where they judge its
decisions.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest

from sitl_plant.autopilot.core import (
    LANDED_IN_AIR,
    LANDED_ON_GROUND,
    MISSION_COMPLETE,
    RESULT_ACCEPTED,
    RESULT_DENIED,
    RESULT_TEMPORARILY_REJECTED,
    Armed,
    AttitudeTarget,
    Autopilot,
    AutopilotState,
    Disarmed,
    Failsafe,
    LandedStateChanged,
    MissionCurrentChanged,
    MissionItemReached,
    ModeChanged,
    MotorTarget,
    PositionTarget,
    StatusText,
)
from sitl_plant.autopilot.geo import (
    EARTH_RADIUS_M,
    PX4_SITL_HOME,
    GeoPoint,
    MapProjection,
    geodetic_to_ned,
    ned_to_geodetic,
)
from sitl_plant.autopilot.mission import (
    DO_CHANGE_SPEED,
    NAV_FENCE_CIRCLE_EXCLUSION,
    NAV_FENCE_POLYGON_VERTEX_INCLUSION,
    NAV_LAND,
    NAV_RETURN_TO_LAUNCH,
    NAV_TAKEOFF,
    NAV_WAYPOINT,
    Mission,
    MissionItem,
)
from sitl_plant.autopilot.modes import (
    IMPLEMENTED,
    FlightMode,
    decode_custom_mode,
    decode_main_sub,
    encode_custom_mode,
)
from sitl_plant.autopilot.navigator import (
    FenceShape,
    build_fence,
    fence_violation,
    traj_step,
)
from sitl_plant.autopilot.params import AutopilotParams
from sitl_plant.scenario import load_scenario
from sitl_plant.sim import Simulation

PROJ = MapProjection(PX4_SITL_HOME)
NAN = math.nan


# ---------------------------------------------------------------------------------------------
# Harness
# ---------------------------------------------------------------------------------------------


class Flight:
    """Simulation + autopilot in lockstep; events collected as (t, event)."""

    def __init__(self, **params: float) -> None:
        sc = dataclasses.replace(load_scenario("paper"), disturbance_tables=())
        self.sim = Simulation(sc, start_pos_ned_m=np.zeros(3), ground_z_m=0.0)
        self.ap = Autopilot.from_scenario(sc, params=AutopilotParams(**params))
        self.st: AutopilotState = self.ap.init(self.sim.time_s)
        self.every = sc.control_every
        self.pending: list = []
        self.events: list = []
        self.stream = None  # offboard target (or callable t -> target) sent at 25 Hz
        self._k = 0

    @property
    def t(self) -> float:
        return self.sim.time_s

    @property
    def pos(self) -> np.ndarray:
        return self.sim.state.pos_ned_m

    def run(self, duration_s: float, until=None, each=None) -> bool:
        """Fly ``duration_s`` (or until ``until(self)``); True if ``until`` fired."""
        t_end = self.t + duration_s
        while self.t < t_end - 1e-9:
            if self.stream is not None and self._k % 10 == 0:
                tg = self.stream(self.t) if callable(self.stream) else self.stream
                self.st = self.ap.set_offboard(self.st, tg, t_s=self.t)
            self._k += 1
            self.st, cmd, ev = self.ap.step(self.st, self.pending, self.t)
            self.events.extend((self.t, e) for e in ev)
            if each is not None:
                each(self)
            self.pending = self.sim.advance(cmd, self.every)
            if until is not None and until(self):
                return True
        return False

    def cmd(self, name: str, *args, **kwargs):
        self.st, res = getattr(self.ap, name)(self.st, *args, t_s=self.t, **kwargs)
        self.events.extend((self.t, e) for e in res.events)
        return res

    def of(self, kind: type) -> list:
        return [(t, e) for t, e in self.events if isinstance(e, kind)]

    def texts(self) -> list[str]:
        return [e.text for _, e in self.events if isinstance(e, StatusText)]


def _wp(seq: int, n: float, e: float, alt: float, cmd: int = NAV_WAYPOINT, hold: float = 0.0,
        acc: float = 0.0) -> MissionItem:
    lat, lon = PROJ.reproject(n, e)
    return MissionItem(seq, 6, cmd, 0, 1, hold, acc, 0.0, NAN, round(lat * 1e7),
                       round(lon * 1e7), alt)


def _airborne(**params: float) -> Flight:
    f = Flight(**params)
    f.run(1.0)
    assert f.cmd("arm").accepted
    assert f.cmd("takeoff").accepted
    assert f.run(10.0, until=lambda f: f.st.mode is FlightMode.AUTO_LOITER)
    f.run(1.0)
    return f


@pytest.fixture(scope="module")
def hovering() -> Flight:
    """Hovering at 2.5 m above home in Hold (copied per test)."""
    return _airborne(rtl_return_alt_m=5.0, rtl_descend_alt_m=3.0)


@pytest.fixture
def hover(hovering: Flight) -> Flight:
    f = copy.deepcopy(hovering)
    f.events = []
    return f


# ---------------------------------------------------------------------------------------------
# Modes, geodesy, navigator pieces
# ---------------------------------------------------------------------------------------------


def test_custom_mode_encoding_matches_px4():
    assert encode_custom_mode(FlightMode.OFFBOARD) == 6 << 16
    assert FlightMode.AUTO_MISSION.custom_mode == (4 << 16) | (4 << 24) == 67371008
    assert FlightMode.AUTO_LOITER.custom_mode == 50593792  # what PX4 reports in Hold
    for m in FlightMode:
        assert decode_custom_mode(m.custom_mode) is m
        assert decode_main_sub(m.main, m.sub) is m
    assert decode_main_sub(3, 7) is FlightMode.POSCTL  # sub ignored outside AUTO
    with pytest.raises(ValueError):
        decode_main_sub(4, 9)
    assert FlightMode.MANUAL not in IMPLEMENTED and FlightMode.OFFBOARD.implemented


def test_projection_round_trip_and_scale():
    for n, e, d in [(0.0, 0.0, 0.0), (100.0, -50.0, -30.0), (-2500.0, 4000.0, 12.0)]:
        g = ned_to_geodetic((n, e, d))
        np.testing.assert_allclose(geodetic_to_ned(g), [n, e, d], atol=1e-6)
    g = ned_to_geodetic((100.0, 0.0, -10.0))
    # 100 m north on PX4's sphere is 100 / R rad of latitude; altitude = home − z.
    assert g.lat_deg - PX4_SITL_HOME.lat_deg == pytest.approx(math.degrees(100 / EARTH_RADIUS_M),
                                                             rel=1e-6)
    assert g.lon_deg == pytest.approx(PX4_SITL_HOME.lon_deg, abs=1e-12)
    assert g.alt_amsl_m == pytest.approx(498.0)
    east = PROJ.project(PX4_SITL_HOME.lat_deg, PX4_SITL_HOME.lon_deg + 0.001)[1]
    assert east == pytest.approx(math.radians(0.001) * EARTH_RADIUS_M
                                 * math.cos(math.radians(PX4_SITL_HOME.lat_deg)), rel=1e-6)
    with pytest.raises(ValueError):
        GeoPoint(91.0, 0.0, 0.0)
    assert GeoPoint(0.0, 190.0, 0.0).lon_deg == pytest.approx(-170.0)


def test_trajectory_reaches_goal_within_limits():
    p, v = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    goal = (6.0, 8.0, -4.0)
    dt = 0.004
    for _ in range(5000):
        q, w, arrived = traj_step(p, v, goal, 5.0, 1.5, 1.0, 3.0, 4.0, dt)
        dv = np.subtract(w, v) / dt
        assert math.hypot(w[0], w[1]) <= 5.0 + 1e-9 and -1.5 - 1e-9 <= w[2] <= 1.0
        assert math.hypot(dv[0], dv[1]) <= 3.0 + 1e-6 and abs(dv[2]) <= 4.0 + 1e-6
        # Never (beyond rounding of the braking profile) past the goal along the line.
        assert np.dot(np.subtract(goal, q), goal) / np.linalg.norm(goal) >= -0.015
        p, v = q, w
        if arrived:
            break
    assert arrived and p == goal and v == (0.0, 0.0, 0.0)


def test_fence_geometry():
    square = [(10, 10), (10, -10), (-10, -10), (-10, 10)]
    items = [_wp(i, n, e, 0.0, NAV_FENCE_POLYGON_VERTEX_INCLUSION) for i, (n, e) in
             enumerate(square)]
    items = [dataclasses.replace(it, param1=4.0, frame=0, mission_type=1) for it in items]
    lat, lon = PROJ.reproject(5.0, 5.0)
    items.append(MissionItem(4, 0, NAV_FENCE_CIRCLE_EXCLUSION, param1=2.0, x=round(lat * 1e7),
                             y=round(lon * 1e7), mission_type=1))
    shapes = build_fence(Mission(1, tuple(items)), PROJ)
    assert [s.inclusion for s in shapes] == [True, False]
    home = (0.0, 0.0, 0.0)
    assert fence_violation(shapes, (0.0, 0.0, -5.0), home, 0.0, 0.0) is None
    assert "outside" in fence_violation(shapes, (11.0, 0.0, -5.0), home, 0.0, 0.0)
    assert "exclusion" in fence_violation(shapes, (5.5, 4.5, -5.0), home, 0.0, 0.0)
    assert "horizontal" in fence_violation((), (6.0, 0.0, -1.0), home, 5.0, 0.0)
    assert "height" in fence_violation((), (0.0, 0.0, -11.0), home, 0.0, 10.0)
    ring = FenceShape(True, center=(0.0, 0.0), radius_m=3.0)
    assert ring.contains(2.0, 2.0) and not ring.contains(2.5, 2.5)


# ---------------------------------------------------------------------------------------------
# Closed loop
# ---------------------------------------------------------------------------------------------


def test_a_broken_covariance_fails_the_position_check_without_raising():
    """A diverged EKF can leave a negative or NaN position variance: the autopilot reports
    the position as not OK (a pre-arm failure) instead of raising from its telemetry."""
    import dataclasses

    f = Flight()
    f.run(1.0)
    assert f.ap.prearm_failures(f.st, f.t) == []
    for bad in (-1e-3, float("nan")):
        p = np.array(f.st.ekf.P)
        p[0, 0] = bad
        p.flags.writeable = False
        st = dataclasses.replace(f.st, ekf=dataclasses.replace(f.st.ekf, P=p))
        assert f.ap.prearm_failures(st, f.t) != []
        f.ap.telemetry(st)  # no exception


def test_arm_takeoff_hold_land_autodisarm():
    f = Flight()
    assert f.cmd("arm").result == RESULT_TEMPORARILY_REJECTED  # no estimate yet
    f.run(1.0)
    assert f.ap.prearm_failures(f.st, f.t) == []
    assert f.cmd("arm").accepted and f.st.armed
    assert f.cmd("takeoff").accepted and f.st.mode is FlightMode.AUTO_TAKEOFF
    assert f.run(8.0, until=lambda f: f.st.mode is FlightMode.AUTO_LOITER)
    assert -f.pos[2] == pytest.approx(2.5, abs=0.2)
    assert f.st.landed_state == LANDED_IN_AIR
    start = f.pos.copy()
    worst = []
    f.run(5.0, each=lambda f: worst.append(np.linalg.norm(f.pos - start)))
    assert max(worst) < 0.2
    assert abs(-f.pos[2] - 2.5) < 0.2

    assert f.cmd("land").accepted
    assert f.run(15.0, until=lambda f: not f.st.armed)
    landed = [t for t, e in f.of(LandedStateChanged) if e.new == LANDED_ON_GROUND]
    disarmed = f.of(Disarmed)
    assert len(landed) == 1 and disarmed[-1][1].reason == "landing"
    assert disarmed[-1][0] - landed[0] == pytest.approx(2.0, abs=0.01)  # COM_DISARM_LAND
    assert f.pos[2] == 0.0 and np.linalg.norm(f.pos[:2] - start[:2]) < 0.3
    assert "Disarmed by landing" in f.texts()


def test_preflight_auto_disarm():
    f = Flight(disarm_prflt_s=3.0)
    f.run(1.0)
    t_arm = f.t
    assert f.cmd("arm").accepted
    assert f.run(5.0, until=lambda f: not f.st.armed)
    (t, e), = f.of(Disarmed)
    assert e.reason == "preflight" and t - t_arm == pytest.approx(3.0, abs=0.01)
    np.testing.assert_allclose(f.pos, 0.0, atol=1e-9)  # never left the ground


def test_mission_four_waypoints_then_rtl():
    f = Flight(rtl_return_alt_m=6.0, rtl_descend_alt_m=3.0)
    items = (_wp(0, 8, 0, 5.0), _wp(1, 8, 8, 5.0, hold=1.0), _wp(2, 0, 8, 6.0),
             _wp(3, -3, 2, 5.0, acc=1.0), MissionItem(4, 2, NAV_RETURN_TO_LAUNCH))
    f.run(1.0)
    assert f.cmd("set_mission", Mission(0, items)).accepted
    assert f.cmd("set_mode", FlightMode.AUTO_MISSION).accepted
    assert f.cmd("arm").accepted
    passed = {i: np.inf for i in range(4)}
    targets = [np.array([8, 0, -5.0]), np.array([8, 8, -5.0]), np.array([0, 8, -6.0]),
               np.array([-3, 2, -5.0])]

    def track(f: Flight) -> None:
        for i, tg in enumerate(targets):
            passed[i] = min(passed[i], float(np.linalg.norm(f.pos - tg)))

    assert f.run(60.0, until=lambda f: not f.st.armed and f.t > 5.0, each=track)
    assert [e.seq for _, e in f.of(MissionItemReached)] == [0, 1, 2, 3, 4]
    assert all(d < 2.5 for d in passed.values())
    assert passed[3] < 1.2  # acceptance radius 1 m from the item
    currents = [e.seq for _, e in f.of(MissionCurrentChanged)]
    assert currents[-1] == 4 and f.of(MissionCurrentChanged)[-1][1].mission_state == \
        MISSION_COMPLETE
    assert [e.new for _, e in f.of(ModeChanged)][-1] is FlightMode.AUTO_RTL
    home = np.array(f.st.home_ned_m)
    assert np.linalg.norm(f.pos[:2] - home[:2]) < 0.5 and f.pos[2] == 0.0
    # Waypoint 1 was held 1 s: its reached event is ≥ 1 s after the vehicle came within 2 m.
    t_reached = dict((e.seq, t) for t, e in f.of(MissionItemReached))
    assert t_reached[1] - t_reached[0] > 1.0


def test_mission_takeoff_speed_and_land_item_away_from_home():
    f = Flight()
    items = (MissionItem(0, 6, NAV_TAKEOFF, param4=NAN, z=4.0, x=0, y=0),
             MissionItem(1, 2, DO_CHANGE_SPEED, param1=1.0, param2=2.0),
             _wp(2, 4.0, 3.0, 4.0), _wp(3, 6.0, 3.0, 0.0, cmd=NAV_LAND))
    f.run(1.0)
    assert f.cmd("set_mission", Mission(0, items)).accepted
    assert f.cmd("arm").accepted
    assert f.cmd("mission_start").accepted
    speeds = []
    f.run(40.0, until=lambda f: not f.st.armed and f.t > 3.0,
          each=lambda f: speeds.append(math.hypot(*f.sim.state.vel_ned_m_s[:2])))
    assert [e.seq for _, e in f.of(MissionItemReached)] == [0, 1, 2, 3]
    assert f.st.mission_state == MISSION_COMPLETE and not f.st.armed
    assert max(speeds) < 2.3  # DO_CHANGE_SPEED 2 m/s (not the 5 m/s cruise)
    np.testing.assert_allclose(f.pos, [6.0, 3.0, 0.0], atol=0.3)


def test_rtl_from_a_distance(hover: Flight):
    f = hover
    lat, lon = PROJ.reproject(15.0, -10.0)
    alt = f.st.home.alt_amsl_m + 4.0
    assert f.cmd("reposition", lat, lon, alt).accepted
    assert f.run(15.0, until=lambda f: np.linalg.norm(f.pos - [15, -10, -4]) < 0.2)
    assert f.cmd("set_mode", FlightMode.AUTO_RTL).accepted
    heights = []
    assert f.run(40.0, until=lambda f: not f.st.armed, each=lambda f: heights.append(-f.pos[2]))
    assert max(heights) == pytest.approx(5.0, abs=0.3)  # climbed to RTL_RETURN_ALT
    home = np.array(f.st.home_ned_m)
    assert np.linalg.norm(f.pos[:2] - home[:2]) < 0.5 and f.pos[2] == 0.0
    assert f.of(Disarmed)[-1][1].reason == "landing"


def _go_offboard(f: Flight, target) -> None:
    f.stream = target
    f.run(0.2)
    assert f.cmd("set_mode", FlightMode.OFFBOARD).accepted


def test_offboard_position_and_velocity(hover: Flight):
    f = hover
    _go_offboard(f, PositionTarget(pos_ned_m=(2.0, 1.0, -3.0), yaw_rad=0.5))
    f.run(6.0)
    np.testing.assert_allclose(f.pos, [2.0, 1.0, -3.0], atol=0.1)
    assert f.sim.state.euler_rad[2] == pytest.approx(0.5, abs=0.03)
    f.stream = PositionTarget(vel_ned_m_s=(1.0, -0.5, 0.0))
    f.run(4.0)
    np.testing.assert_allclose(f.sim.state.vel_ned_m_s, [1.0, -0.5, 0.0], atol=0.1)
    assert f.st.mode is FlightMode.OFFBOARD and f.st.armed


def test_offboard_attitude_hover_thrust_and_motor_target(hover: Flight):
    f = hover
    q_level = np.array([1.0, 0.0, 0.0, 0.0])
    _go_offboard(f, AttitudeTarget(q_wxyz=q_level, thrust_norm=f.ap.params.thr_hover))
    z0 = f.pos[2]
    f.run(2.0)
    assert abs(f.pos[2] - z0) < 0.3  # hover thrust holds the altitude roughly
    assert abs(f.sim.state.euler_rad[0]) < 0.02 and abs(f.sim.state.euler_rad[1]) < 0.02
    af = f.ap.airframe
    c_hover = (af.hover_omega_rad_s - af.omega_min_rad_s) / (af.omega_max_rad_s
                                                             - af.omega_min_rad_s)
    f.stream = MotorTarget(np.full(8, c_hover))
    z1 = f.pos[2]
    f.run(1.0)
    np.testing.assert_allclose(f.sim.state.rotor_omega_rad_s, af.hover_omega_rad_s, rtol=1e-3)
    assert abs(f.pos[2] - z1) < 0.2
    tel = f.ap.telemetry(f.st)
    np.testing.assert_allclose(tel.rotor_controls, c_hover, atol=1e-9)


def test_offboard_loss_falls_back_to_hold(hover: Flight):
    """Default COM_OBL_RC_ACT 0 (Position, no RC → NAV_RCL_ACT): Hold for COM_FAIL_ACT_T first
    (the Land after it: tests/test_failsafe_hold.py)."""
    f = hover
    _go_offboard(f, PositionTarget(pos_ned_m=(1.0, 0.0, -2.5)))
    f.run(3.0)
    f.stream = None
    t_last = f.st.ob_last_s
    assert f.run(3.0, until=lambda f: f.st.mode is not FlightMode.OFFBOARD)
    (t, e), = f.of(ModeChanged)[-1:]
    assert e.new is FlightMode.AUTO_LOITER
    loss_t = f.ap.params.of_loss_t_s
    assert loss_t < t - t_last <= loss_t + 0.01
    assert ("offboard_loss", "hold") in [(e.kind, e.action) for _, e in f.of(Failsafe)]
    p0 = f.pos.copy()
    drift = []
    f.run(3.0, each=lambda f: drift.append(np.linalg.norm(f.pos - p0)))
    assert max(drift) < 0.3 and f.st.armed


def test_geofence_breach_returns_home(hover: Flight):
    f = hover
    f.ap = dataclasses.replace(f.ap, params=dataclasses.replace(
        f.ap.params, gf_max_hor_dist_m=5.0, gf_action=3))
    lat, lon = PROJ.reproject(10.0, 0.0)
    res = f.cmd("reposition", lat, lon)  # the target itself is outside: refused
    assert res.result == RESULT_DENIED and f.st.mode is FlightMode.AUTO_LOITER
    _go_offboard(f, PositionTarget(pos_ned_m=(10.0, 0.0, -2.5)))
    assert f.run(14.0, until=lambda f: f.st.mode is FlightMode.AUTO_RTL)
    f.stream = None
    # COM_FAIL_ACT_T: Hold (at the braking point) for 5 s, then Return.
    (t_hold, hold), (t_rtl, rtl) = f.of(ModeChanged)[-2:]
    assert (hold.old, hold.new, rtl.new) == (FlightMode.OFFBOARD, FlightMode.AUTO_LOITER,
                                            FlightMode.AUTO_RTL)
    assert t_rtl - t_hold == pytest.approx(f.ap.params.fail_act_t_s, abs=0.005)
    assert f.pos[0] > 5.0  # it breached, braked beyond the fence and held there
    assert [(e.kind, e.action) for _, e in f.of(Failsafe)] == [("geofence", "hold"),
                                                              ("geofence", "return")]
    assert any(t.startswith("Geofence breached") for t in f.texts())
    assert f.run(40.0, until=lambda f: not f.st.armed)
    assert np.linalg.norm(f.pos[:2]) < 0.5


def test_invalid_inputs_are_refused_and_change_nothing(hover: Flight):
    f = hover
    ap, st = f.ap, f.st
    bad = [PositionTarget(pos_ned_m=(0.0, NAN, -2.0)), PositionTarget(),
           PositionTarget(vel_ned_m_s=(0.0, 0.0)), PositionTarget(pos_ned_m=(0, 0, -1),
                                                                  yaw_rad=math.inf),
           AttitudeTarget(q_wxyz=(1.0, 0.0, 0.0, 0.0), thrust_norm=1.5),
           AttitudeTarget(q_wxyz=(1.0, 0.1, 0.0, 0.0), thrust_norm=0.5),
           AttitudeTarget(thrust_norm=0.5), MotorTarget(np.full(8, 1.2)),
           MotorTarget(np.full(4, 0.5)), MotorTarget([0.5] * 7 + [NAN])]
    for tg in bad:
        with pytest.raises(ValueError):
            ap.set_offboard(st, tg, t_s=f.t)
    # OFFBOARD without setpoints, or with a stale one (PX4's offboardCheck: the last setpoint
    # must be younger than COM_OF_LOSS_T; one fresh setpoint is enough, as MAVSDK relies on).
    st1, res = ap.set_mode(st, FlightMode.OFFBOARD, t_s=f.t)
    assert res.result == RESULT_TEMPORARILY_REJECTED and st1 is st
    one = ap.set_offboard(st, PositionTarget(pos_ned_m=(0, 0, -2.5)), t_s=f.t)
    stale = f.t + ap.params.of_loss_t_s + 0.1
    st1, res = ap.set_mode(one, FlightMode.OFFBOARD, t_s=stale)
    assert res.result == RESULT_TEMPORARILY_REJECTED and st1 is one
    _, res = ap.set_mode(one, FlightMode.OFFBOARD, t_s=f.t + 0.05)
    assert res.result == RESULT_ACCEPTED
    st1, res = ap.disarm(st, t_s=f.t)
    assert res.result == RESULT_DENIED and st1 is st and st.armed
    st1, res = ap.set_mode(st, FlightMode.MANUAL, t_s=f.t)
    assert res.result == RESULT_DENIED and st1 is st
    st1, res = ap.set_current(st, 3, t_s=f.t)  # no mission
    assert res.result == RESULT_DENIED and st1 is st
    st1, res = ap.change_speed(st, NAN, t_s=f.t)
    assert res.result == RESULT_DENIED and st1 is st
    st1, res = ap.set_mode(st, FlightMode.AUTO_MISSION, t_s=f.t)
    assert res.result == RESULT_DENIED and st1 is st
    # The vehicle keeps holding as if nothing had been sent.
    p0 = f.pos.copy()
    f.run(1.0)
    assert np.linalg.norm(f.pos - p0) < 0.1 and f.st.mode is FlightMode.AUTO_LOITER
    # Forced disarm in the air is obeyed (param2 = 21196).
    assert f.cmd("disarm", True).accepted and not f.st.armed


def test_flip_is_detected_as_crash_and_disarms(hover: Flight):
    f = hover
    af = f.ap.airframe
    right = np.sin(af.azimuth_rad) > 0.0  # rotors right of the x axis roll the vehicle left
    _go_offboard(f, MotorTarget(np.where(right, 0.9, 0.1)))
    assert f.run(2.0, until=lambda f: not f.st.armed)
    (t_dis, e), = f.of(Disarmed)
    assert e.reason == "crash" and f.st.crashed
    assert any(t.startswith("crash detected") for t in f.texts())
    assert f.ap.telemetry(f.st).system_status == 6  # MAV_STATE_EMERGENCY
    assert np.all(f.st.rotor_cmd_rad_s == np.zeros(8)) or max(f.st.rotor_cmd_rad_s) == 0.0


def test_free_fall_impact_is_a_crash(hover: Flight):
    f = hover
    _go_offboard(f, PositionTarget(pos_ned_m=(0.0, 0.0, -4.0)))
    f.run(3.0)
    f.stream = MotorTarget(np.zeros(8))
    assert f.run(3.0, until=lambda f: not f.st.armed)
    assert f.of(Disarmed)[-1][1].reason == "crash"
    assert any("impact" in t for t in f.texts())


def test_low_battery_warns_then_holds_then_lands(hover: Flight):
    f = hover
    # 12 mAh left of 40 (hover draws ≈ 10 A): low, critical (RTL) and emergency (land) follow.
    f.ap = dataclasses.replace(f.ap, params=dataclasses.replace(
        f.ap.params, bat_capacity_mah=40.0, low_bat_act=3))
    f.st = dataclasses.replace(f.st, battery=dataclasses.replace(f.st.battery, soc=0.17))
    tel = f.ap.telemetry(f.st)
    assert 14.0 < tel.battery_voltage_v < 16.5 and 5.0 < tel.battery_current_a < 20.0
    assert f.run(15.0, until=lambda f: f.st.mode is FlightMode.AUTO_LAND)
    # COM_FAIL_ACT_T (PX4 v1.14): the critical level's Return starts a 5 s Hold; the emergency
    # level arriving during it keeps the deadline and makes the action the worse one, Land.
    fs = [(t, e.kind, e.action) for t, e in f.of(Failsafe)]
    assert [x[1:] for x in fs] == [("battery_low", "warning"), ("battery_critical", "hold"),
                                   ("battery_emergency", "hold"), ("battery_emergency", "land")]
    assert fs[3][0] - fs[1][0] == pytest.approx(f.ap.params.fail_act_t_s, abs=0.005)
    modes = [e.new for _, e in f.of(ModeChanged)]
    assert modes == [FlightMode.AUTO_LAND]  # the Hold is the mode it was in already
    assert f.ap.telemetry(f.st).battery_remaining < 0.05


def test_telemetry_reports_the_estimate(hover: Flight):
    f = hover
    tel = f.ap.telemetry(f.st)
    est = f.st.estimate
    assert tel.armed and tel.mode is FlightMode.AUTO_LOITER
    assert tel.custom_mode == FlightMode.AUTO_LOITER.custom_mode and tel.base_mode == 129
    assert tel.system_status == 4 and tel.landed_state == LANDED_IN_AIR
    np.testing.assert_array_equal(tel.pos_ned_m, est.pos_ned_m)  # estimate, not truth
    assert not np.array_equal(tel.pos_ned_m, f.pos)
    np.testing.assert_allclose(PROJ.to_ned(tel.position), est.pos_ned_m, atol=1e-6)
    assert tel.relative_alt_m == pytest.approx(2.5, abs=0.1)
    assert tel.home_valid and tel.home.alt_amsl_m == pytest.approx(488.0, abs=0.05)
    assert tel.prearm_ok and tel.gps_ok and tel.ekf_ok and tel.gyro_ok and tel.mag_ok
    assert np.all((tel.rotor_controls > 0.3) & (tel.rotor_controls < 1.0))
    assert tel.throttle == pytest.approx(1.117 * 9.81 / f.ap.airframe.max_thrust_n, rel=0.1)
    assert tel.ground_speed_m_s < 0.1 and abs(tel.climb_rate_m_s) < 0.1
    assert 0.99 < tel.battery_remaining <= 1.0 and tel.mission_total == 0
    assert np.linalg.norm(tel.q_wxyz) == pytest.approx(1.0)


def test_events_of_arming_and_home():
    f = Flight()
    f.run(1.0)
    res = f.cmd("arm")
    kinds = [type(e).__name__ for e in res.events]
    assert kinds == ["HomeChanged", "Armed", "StatusText"]
    assert isinstance(res.events[1], Armed) and not res.events[1].forced
    home = res.events[0].home
    assert home.lat_deg == pytest.approx(PX4_SITL_HOME.lat_deg, abs=1e-6)
    assert f.cmd("arm").result == RESULT_ACCEPTED  # already armed
    assert f.cmd("disarm").accepted  # on the ground


def test_takeoff_selected_before_arming_climbs_at_arming():
    f = Flight()
    f.run(1.0)
    alt = f.st.home.alt_amsl_m + 3.5
    assert f.cmd("takeoff", alt, yaw_deg=90.0).accepted  # PX4: the mode is selected ...
    f.run(1.0)
    assert np.allclose(f.pos, 0.0, atol=1e-9) and not f.st.armed
    assert f.cmd("arm").accepted  # ... and the climb starts at arming
    assert f.run(8.0, until=lambda f: f.st.mode is FlightMode.AUTO_LOITER)
    f.run(2.0)
    assert -f.pos[2] == pytest.approx(3.5, abs=0.15)
    assert f.sim.state.euler_rad[2] == pytest.approx(math.pi / 2, abs=0.05)
    assert [e.new for _, e in f.of(LandedStateChanged)] == [3, 2]  # TAKEOFF, then IN_AIR


def test_reposition_speed_and_body_rate_target(hover: Flight):
    f = hover
    assert f.cmd("change_speed", 2.0).accepted
    lat, lon = PROJ.reproject(6.0, 0.0)
    assert f.cmd("reposition", lat, lon, NAN, 0.0).accepted  # keep altitude, face north
    speeds = []
    assert f.run(10.0, until=lambda f: np.linalg.norm(f.pos[:2] - [6.0, 0.0]) < 0.1,
                 each=lambda f: speeds.append(np.linalg.norm(f.sim.state.vel_ned_m_s)))
    assert 1.8 < max(speeds) < 2.3 and abs(f.pos[2] + 2.5) < 0.2
    # Body rates + hover thrust: the rates are flown (no attitude loop: the tilt is whatever
    # it was, only its rates are held at zero).
    _go_offboard(f, AttitudeTarget(body_rates_frd_rad_s=(0.0, 0.0, 0.5),
                                   thrust_norm=f.ap.params.thr_hover))
    rates = []
    f.run(1.0, each=lambda f: rates.append(f.sim.state.omega_frd_rad_s.copy()))
    late = np.array(rates[125:])
    np.testing.assert_allclose(late.mean(axis=0), [0.0, 0.0, 0.5], atol=0.05)
    assert np.abs(late[:, :2]).max() < 0.1


def test_the_ekf_step_made_ahead_is_taken_only_for_the_inputs_it_was_made_with():
    f = Flight()
    f.run(1.0)  # the filter is running
    st, ms, t = f.st, f.pending, f.t
    assert st.ekf is not None and ms
    ref_state, ref_cmd, _ = f.ap.step(st, ms, t)
    ahead = f.ap.estimate_ahead(st, ms, t)
    assert ahead is not None
    got_state, got_cmd, _ = f.ap.step(st, ms, t, ahead=ahead)
    for fl in dataclasses.fields(ref_state.estimate):
        assert np.array_equal(getattr(got_state.estimate, fl.name),
                              getattr(ref_state.estimate, fl.name))
    assert np.array_equal(got_state.ekf.x, ref_state.ekf.x)
    assert np.array_equal(got_state.ekf.P, ref_state.ekf.P)
    assert np.array_equal(got_cmd.rotor_omega_rad_s, ref_cmd.rotor_omega_rad_s)
    # taken: a marked result comes out of the step
    marked = dataclasses.replace(ahead.result[1], pos_ned_m=np.array([1.0, 2.0, -3.0]))
    taken = dataclasses.replace(ahead, result=(ahead.result[0], marked))
    assert f.ap.step(st, ms, t, ahead=taken)[0].estimate is marked
    # not taken when anything it was made with changed: the samples (another list), the
    # time, the filter or the configuration (a parameter change builds a new autopilot)
    for args, ap in (((st, list(ms), t), f.ap), ((st, ms, t + 0.004), f.ap),
                     ((dataclasses.replace(st, ekf=copy.copy(st.ekf)), ms, t), f.ap),
                     ((st, ms, t), dataclasses.replace(f.ap, ekf_config=copy.copy(
                         f.ap.ekf_config)))):
        assert ap.step(*args, ahead=taken)[0].estimate is not marked
    assert f.ap.estimate_ahead(f.ap.init(0.0), ms, t) is None  # no filter yet
