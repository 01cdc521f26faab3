"""Offboard loss → Hold for COM_FAIL_ACT_T → Land (the emulated PX4's failsafe delay).

PX4 v1.14's ``FailsafeBase``: a failsafe whose action is Return or Land holds for
COM_FAIL_ACT_T first (a mode command in the meantime takes over); COM_OBL_RC_ACT 0 (Position,
the default) needs RC, which the emulation never has, so the manual-control-loss failsafe
NAV_RCL_ACT (here 3, Land) acts, delayed (PX4 PR #26289). COM_OBL_RC_ACT 3/4/5 are PX4's mode
fallback: at once. Timing is closed-form on the control grid (dt = 4 ms): setpoints stop at t0
(the last one) → failsafe at the first step t > t0 + COM_OF_LOSS_T → Land at the first step
t ≥ t_fs + COM_FAIL_ACT_T.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
from test_autopilot import Flight, _airborne, _go_offboard

from sitl_plant.autopilot.core import (
    Disarmed,
    Failsafe,
    FlightMode,
    ModeChanged,
    PositionTarget,
    StatusText,
)

DT = 0.004  # control step of the `paper` scenario (250 Hz)
HOLD_SP = PositionTarget(pos_ned_m=(0.0, 0.0, -2.5))


@pytest.fixture(scope="module")
def offboard_hovering() -> Flight:
    """In OFFBOARD at 2.5 m, setpoints streaming at 25 Hz (copied per test)."""
    f = _airborne()
    _go_offboard(f, HOLD_SP)
    f.run(1.0)
    return f


def _flight(base: Flight, **params: float) -> Flight:
    f = copy.deepcopy(base)
    f.events = []
    if params:
        f.ap = dataclasses.replace(f.ap, params=dataclasses.replace(f.ap.params, **params))
    return f


def _modes(f: Flight) -> list[tuple[float, FlightMode]]:
    return [(t, e.new) for t, e in f.of(ModeChanged)]


def _stop_setpoints(f: Flight) -> float:
    """Stop the stream; returns t0, the time of the last setpoint."""
    f.stream = None
    return f.st.ob_last_s


def test_defaults_are_hold_5_s_then_land(offboard_hovering: Flight):
    p = offboard_hovering.ap.params
    assert (p.obl_rc_act, p.rcl_act, p.fail_act_t_s, p.of_loss_t_s) == (0, 3, 5.0, 1.0)


def test_offboard_loss_holds_com_fail_act_t_then_lands_upright(offboard_hovering: Flight):
    f = _flight(offboard_hovering)
    p, fl = f.ap.params, f.ap.flight
    t0 = _stop_setpoints(f)
    p0 = f.pos.copy()
    drift: list[float] = []
    assert f.run(20.0, until=lambda f: not f.st.armed,
                 each=lambda f: drift.append(float(np.linalg.norm(f.pos - p0))))
    (t_fs, m1), (t_land, m2) = _modes(f)
    assert (m1, m2) == (FlightMode.AUTO_LOITER, FlightMode.AUTO_LAND)
    # failsafe: the first control step with t − t0 > COM_OF_LOSS_T
    assert t0 + p.of_loss_t_s < t_fs <= t0 + p.of_loss_t_s + DT + 1e-9
    # Land: the first control step at or after t_fs + COM_FAIL_ACT_T
    assert t_fs + p.fail_act_t_s - 1e-9 <= t_land < t_fs + p.fail_act_t_s + DT
    assert [(e.kind, e.action) for _, e in f.of(Failsafe)] == [("offboard_loss", "hold"),
                                                              ("offboard_loss", "land")]
    texts = [(t, e.text) for t, e in f.of(StatusText)]
    assert (t_fs, "Failsafe activated: entering Hold for 5 seconds") in texts
    assert (t_land, "Failsafe: offboard lost, switching to Land") in texts
    # Held in place during the delay (the setpoint was hover at p0).
    n_hold = int((t_land - t0) / DT)
    assert max(drift[:n_hold]) < 0.1
    # Descent from 2.5 m at ≤ MPC_Z_V_AUTO_DN and ≥ MPC_LAND_SPEED, then the land detector's
    # trigger time, then COM_DISARM_LAND to the disarm.
    t_touch = [t for t, e in f.of(StatusText) if e.text == "Landing detected"][0]
    h = 2.5
    assert t_land + h / p.z_v_auto_dn_m_s < t_touch
    assert t_touch < t_land + h / p.land_speed_m_s + fl.lnd_trig_time_s + 1.5
    (t_dis, dis), = f.of(Disarmed)
    assert dis.reason == "landing"
    assert t_dis - t_touch == pytest.approx(p.disarm_land_s, abs=DT + 1e-9)
    # landed upright where it hovered
    s = f.sim.state
    assert s.pos_ned_m[2] == 0.0 and np.hypot(*(s.pos_ned_m[:2] - p0[:2])) < 0.1
    assert abs(s.euler_rad[0]) < 0.02 and abs(s.euler_rad[1]) < 0.02


@pytest.mark.parametrize("delay_s", [0.0, 0.1])
def test_no_delay_at_or_below_0_1_s_lands_at_once(offboard_hovering: Flight, delay_s: float):
    f = _flight(offboard_hovering, fail_act_t_s=delay_s)
    t0 = _stop_setpoints(f)
    assert f.run(1.5, until=lambda f: f.st.mode is not FlightMode.OFFBOARD)
    (t_fs, m), = _modes(f)
    assert m is FlightMode.AUTO_LAND and t_fs <= t0 + 1.0 + DT + 1e-9
    assert [(e.kind, e.action) for _, e in f.of(Failsafe)] == [("offboard_loss", "land")]


@pytest.mark.parametrize(("obl", "rcl", "want"), [
    (4, 3, [FlightMode.AUTO_LAND]),  # COM_OBL_RC_ACT Land: PX4's mode fallback, no delay
    (5, 3, [FlightMode.AUTO_LOITER]),  # Hold, and it stays
    (0, 1, [FlightMode.AUTO_LOITER]),  # NAV_RCL_ACT Hold: nothing to delay
    (0, 2, [FlightMode.AUTO_LOITER, FlightMode.AUTO_RTL]),  # PX4's default pair: Hold, Return
])
def test_action_by_parameter(offboard_hovering: Flight, obl: int, rcl: int,
                             want: list[FlightMode]):
    f = _flight(offboard_hovering, obl_rc_act=obl, rcl_act=rcl, fail_act_t_s=1.0)
    t0 = _stop_setpoints(f)
    f.run(3.0)
    modes = _modes(f)
    assert [m for _, m in modes] == want
    assert modes[0][0] <= t0 + 1.0 + DT + 1e-9
    if len(modes) == 2:
        assert modes[1][0] - modes[0][0] == pytest.approx(1.0, abs=DT + 1e-9)
    assert f.st.armed and f.st.fs_pending_mode is None


def test_disarm_action_is_not_delayed(offboard_hovering: Flight):
    f = _flight(offboard_hovering, rcl_act=6)
    t0 = _stop_setpoints(f)
    assert f.run(1.5, until=lambda f: not f.st.armed)
    (t, e), = f.of(Disarmed)
    assert e.reason == "failsafe" and t <= t0 + 1.0 + DT + 1e-9


@pytest.mark.parametrize("mode", [FlightMode.AUTO_LOITER, FlightMode.OFFBOARD])
def test_mode_command_during_the_hold_takes_over(offboard_hovering: Flight, mode: FlightMode):
    """A mode command in the delay is a user takeover: the pending Land is dropped (the same
    mode, Hold, counts too: PX4 compares the user's intended mode)."""
    f = _flight(offboard_hovering)
    _stop_setpoints(f)
    assert f.run(2.0, until=lambda f: f.st.fs_pending_mode is not None)
    f.run(1.0)
    if mode is FlightMode.OFFBOARD:
        f.stream = HOLD_SP
        f.run(0.1)
    assert f.cmd("set_mode", mode).accepted
    assert f.st.fs_pending_mode is None and f.st.mode is mode
    f.run(6.0)
    assert f.st.mode is mode and f.st.armed and not f.of(Disarmed)
    assert ("offboard_loss", "land") not in [(e.kind, e.action) for _, e in f.of(Failsafe)]


def test_forced_disarm_during_the_hold_drops_the_action(offboard_hovering: Flight):
    f = _flight(offboard_hovering)
    _stop_setpoints(f)
    assert f.run(2.0, until=lambda f: f.st.fs_pending_mode is FlightMode.AUTO_LAND)
    assert f.cmd("disarm", True).accepted
    assert f.st.fs_pending_mode is None and np.isnan(f.st.fs_action_at_s)
