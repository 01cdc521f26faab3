"""The compiled NDOB step (companion/control/ndob_jit.py) against the Python path.

``NdobController(..., compiled=False)`` is the reference. Every field of the new state and
of the output is compared, one step from the same inputs, on seeded random cases that reach
the allocator's desaturation (roll/pitch scaled, thrust shifted, yaw scaled to 0), the thrust
and tilt limits, the observer clamps and the ±π wraps, for every observer feed, with and
without the motor-lag model, at the nominal and at other step sizes; then chains of steps and
a whole closed-loop run.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

import sitl_plant.runner as runner
from companion.airframe import allocator, load_airframe, motor_model, vehicle_model
from companion.control import ndob_jit
from companion.control.allocation import Allocator, MotorModel, UnlimitedAllocator
from companion.control.ndob import (
    AttitudeLoopState,
    NdobController,
    NdobGains,
    NdobState,
    PositionLoopState,
)
from companion.geometry import GRAVITY_M_S2
from companion.types import StateEstimate, TrajectoryPoint
from sitl_plant.scenario import load_scenario

AF = load_airframe("octo_x")
VEH = vehicle_model(AF)
DT = 0.004
RTOL, ATOL = 1e-12, 1e-12
LAG = MotorModel(AF.tau_up_s, AF.tau_down_s)


def controllers(feed: int, kind: str, lag: bool, **gains) -> tuple[NdobController, ...]:
    al = allocator(AF, "rotors") if kind == "limited" else UnlimitedAllocator(AF.effectiveness)
    g = NdobGains(obs_feed=feed, **gains)
    c = NdobController(g, VEH, al, LAG if lag else MotorModel(), DT)
    p = NdobController(g, VEH, al, LAG if lag else MotorModel(), DT, compiled=False)
    assert c.is_compiled and not p.is_compiled
    return c, p


def random_case(rng: np.random.Generator, level: int):
    """Estimate, reference, state; level 0 near hover, 1 strong, 2 far beyond every limit."""
    s = (0.01, 3.0, 30.0)[level]
    turns = 2 * math.pi * rng.integers(-1, 2)  # angles a turn apart: the ±π wraps
    eta_c = np.r_[rng.normal(0, min(0.2, s), 2), rng.uniform(-math.pi, math.pi)]
    yaw_d = eta_c[2] + rng.normal(0, 0.02 * s) + turns
    eta = eta_c + rng.normal(0, min(0.1 * s, 1.0), 3) + [0, 0, turns]
    est = StateEstimate(0.0, rng.normal(0, s, 3), rng.normal(0, s, 3), eta,
                        rng.normal(0, s, 3))
    ref = TrajectoryPoint(rng.normal(0, s, 3), rng.normal(0, s, 3), rng.normal(0, s, 3),
                          np.zeros(3), float(yaw_d))
    cf_x = np.array([eta_c, rng.normal(0, s, 3),
                     eta_c + rng.normal(0, 0.05, 3) + [0, 0, turns]])
    pos = PositionLoopState(rng.normal(0, 10 * s, 3), est.vel_ned_m_s + rng.normal(0, 0.1, 3),
                            np.r_[rng.normal(0, 2 * s, 2),
                                  VEH.mass_kg * GRAVITY_M_S2 + rng.normal(0, s)])
    att = AttitudeLoopState(rng.normal(0, 100 * s, 3),
                            est.omega_frd_rad_s + rng.normal(0, 0.1, 3), cf_x)
    rotors = rng.uniform(AF.omega_min_rad_s, AF.omega_max_rad_s, AF.n_rotors)
    st = NdobState(pos, att, rotors,
                   float(VEH.mass_kg * GRAVITY_M_S2 * rng.uniform(0.3, 1.8)),
                   rng.normal(0, 0.3 * s, 3), rng.normal(0, 0.3 * s, 3))
    return est, ref, st


def assert_same(a, b, path: str = "") -> None:
    """Every field (recursively through the dataclasses) equal to RTOL/ATOL, same types."""
    if isinstance(b, tuple):
        assert isinstance(a, tuple) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{path}[{i}]")
    elif dataclasses.is_dataclass(a):
        assert type(a) is type(b), path
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(b, np.ndarray):
        assert isinstance(a, np.ndarray) and a.dtype == np.float64, path
        assert a.shape == b.shape and a.flags.writeable == b.flags.writeable, path
        np.testing.assert_allclose(a, b, rtol=RTOL, atol=ATOL, err_msg=path)
    else:
        assert type(a) is type(b), (path, type(a), type(b))
        assert a == pytest.approx(b, rel=RTOL, abs=ATOL, nan_ok=True), path


def kernel_out(ctrl: NdobController, st: NdobState, est, ref, dt: float) -> np.ndarray:
    """The raw kernel output for one step (the packing NdobController.step does)."""
    par = ctrl._jit[1] if dt == DT else ctrl._jit_par(ctrl._consts(dt))
    e = np.concatenate((est.pos_ned_m, est.vel_ned_m_s, est.euler_rad, est.omega_frd_rad_s,
                        ref.pos_ned_m, ref.vel_ned_m_s, ref.acc_ned_m_s2,
                        (ref.yaw_rad, dt, st.thrust_applied_n)))
    return ndob_jit.kernel()(e, st.pos.z_p, st.pos.vel_prev_ned_m_s, st.pos.u_prev_ned_n,
                             st.att.z_eta, st.att.omega_prev_frd_rad_s, st.att.cf_x,
                             st.torque_applied_frd_nm, st.torque_requested_frd_nm,
                             st.rotor_omega_pred_rad_s, par)


# ---------------------------------------------------------------- one step

@pytest.mark.parametrize("lag", [True, False])
@pytest.mark.parametrize("kind", ["limited", "unlimited"])
@pytest.mark.parametrize("feed", [0, 1, 2])
def test_compiled_step_matches_python_path(feed, kind, lag):
    c, p = controllers(feed, kind, lag, dp_max=3.0, deta_max=60.0)
    rng = np.random.default_rng(100 + 10 * feed + 2 * (kind == "limited") + lag)
    seen = set()
    for i in range(120):  # 12 combinations × 120 = 1440 random cases
        est, ref, st = random_case(rng, level=i % 3)
        dt = DT if i % 4 else float(rng.choice([0.001, 0.0025, 0.01, rng.uniform(1e-4, 0.02)]))
        a = c.step(st, est, ref, dt)
        b = p.step(st, est, ref, dt)
        assert_same(a, b)
        if kind == "limited":
            al = p.allocator.allocate(b[1].requested.thrust_n, b[1].requested.torque_frd_nm)
            seen.add((al.rp_scale < 1.0, al.yaw_scale == 0.0, 0.0 < al.yaw_scale < 1.0,
                      al.thrust_shifted))
    if kind == "limited":
        # plain, roll/pitch scaled with yaw dropped, yaw partly scaled, thrust shifted
        assert (False, False, False, False) in seen, seen
        assert any(s[0] and s[1] for s in seen)
        assert any(s[2] for s in seen) and any(s[3] for s in seen)


def test_kernel_allocation_flags_and_limits_match_python():
    """rp_scale, λ and thrust_shifted of the in-kernel allocation are Allocator.allocate's, and
    the position loop's limits (tilt, thrust range, observer clamps) were all reached."""
    c, p = controllers(1, "limited", True, dp_max=2.0, deta_max=40.0)
    al = p.allocator
    rng = np.random.default_rng(41)
    hits = {"rp": 0, "yaw0": 0, "yaw_part": 0, "shift": 0, "fmax": 0, "fmin": 0, "tilt": 0}
    cos_t = math.cos(math.radians(p.gains.tilt_max_deg))
    for i in range(300):
        est, ref, st = random_case(rng, level=i % 3)
        out = kernel_out(c, st, est, ref, DT)
        f, tau = out[ndob_jit.O_F], out[ndob_jit.O_TAU:ndob_jit.O_TAU + 3]
        want = al.allocate(f, tau)
        assert out[ndob_jit.O_STATUS] == ndob_jit.ST_OK
        assert out[ndob_jit.O_RPS] == pytest.approx(want.rp_scale, rel=RTOL)
        assert out[ndob_jit.O_LAM] == pytest.approx(want.yaw_scale, rel=RTOL, abs=ATOL)
        assert (out[ndob_jit.O_SHIFT] == 1.0) == want.thrust_shifted
        np.testing.assert_allclose(out[ndob_jit.O_OMEGA:ndob_jit.O_OMEGA + AF.n_rotors],
                                   want.omega_rad_s, rtol=RTOL, atol=ATOL)
        u = out[ndob_jit.O_U:ndob_jit.O_U + 3]
        hits["rp"] += want.rp_scale < 1.0
        hits["yaw0"] += want.yaw_scale == 0.0
        hits["yaw_part"] += 0.0 < want.yaw_scale < 1.0
        hits["shift"] += want.thrust_shifted
        hits["fmax"] += math.isclose(f, VEH.max_thrust_n, rel_tol=1e-12)
        hits["fmin"] += math.isclose(u[2], VEH.min_thrust_n * cos_t, rel_tol=1e-12)
        hits["tilt"] += math.isclose(math.hypot(u[0], u[1]),
                                     u[2] * math.tan(math.radians(p.gains.tilt_max_deg)),
                                     rel_tol=1e-9)
    assert all(v > 0 for v in hits.values()), hits


def test_overflowing_input_sum_is_not_an_error_and_still_matches():
    """The one-sum finiteness test can overflow on finite inputs: as in the Python path the
    per-array check then passes and the step goes on (to NaN here: the law overflows too)."""
    c, p = controllers(1, "limited", True)
    est, ref, st = random_case(np.random.default_rng(3), level=0)
    big = StateEstimate(0.0, np.array([1e308, 1e308, 0.0]), est.vel_ned_m_s, est.euler_rad,
                        est.omega_frd_rad_s)
    assert_same(c.step(st, big, ref, DT), p.step(st, big, ref, DT))


# ---------------------------------------------------------------- chains and closed loop

@pytest.mark.parametrize("feed", [0, 1, 2])
def test_chained_steps_agree_and_never_share_buffers(feed):
    """500 steps fed back on themselves (the controller's own state, a moving estimate):
    compiled and Python stay together, and no state shares memory with an earlier one."""
    c, p = controllers(feed, "limited", True)
    rng = np.random.default_rng(9 + feed)
    est0, _, _ = random_case(rng, level=0)
    sa = sb = c.init(est0)
    prev_arrays: list[np.ndarray] = []
    for k in range(500):
        t = k * DT
        est = StateEstimate(t, est0.pos_ned_m + 0.1 * math.sin(t) + rng.normal(0, 0.01, 3),
                            rng.normal(0, 0.2, 3), np.r_[rng.normal(0, 0.05, 2), 0.3 * t],
                            rng.normal(0, 0.3, 3))
        ref = TrajectoryPoint(np.array([math.sin(t), 0.0, -5.0]), np.zeros(3), np.zeros(3),
                              np.zeros(3), 0.3 * t)
        (sa, oa), (sb, ob) = c.step(sa, est, ref, DT), p.step(sb, est, ref, DT)
        assert_same(sa, sb)
        assert_same(oa, ob)
        arrays = [sa.pos.z_p, sa.pos.vel_prev_ned_m_s, sa.pos.u_prev_ned_n, sa.att.z_eta,
                  sa.att.omega_prev_frd_rad_s, sa.att.cf_x, sa.rotor_omega_pred_rad_s,
                  sa.torque_applied_frd_nm, sa.torque_requested_frd_nm]
        for a in arrays:
            assert not any(np.shares_memory(a, b) for b in prev_arrays)
        # the output's arrays apart from the state's (as the Python path: only τ requested)
        for a in (oa.euler_sp_rad, oa.d_p_hat_m_s2, oa.d_eta_hat_rad_s2):
            assert not any(np.shares_memory(a, b) for b in arrays)
        prev_arrays = arrays


def test_closed_loop_paper_run_is_the_same(monkeypatch):
    """The whole `paper` run (plant, sensors, EKF, controller): same max position error."""
    sc = load_scenario("paper")
    fast = runner.run_inproc(sc, "ndob")
    monkeypatch.setattr(runner, "NdobController",
                        functools.partial(NdobController, compiled=False))
    assert not runner.build_controller("ndob", sc).is_compiled
    slow = runner.run_inproc(sc, "ndob")
    assert fast.metrics.sim_time_s > 19.9
    assert abs(fast.metrics.max_pos_error_m - slow.metrics.max_pos_error_m) <= 1e-9
    assert abs(fast.metrics.rms_pos_error_m - slow.metrics.rms_pos_error_m) <= 1e-9
    np.testing.assert_allclose(fast.log.data, slow.log.data, rtol=1e-9, atol=1e-9)


def test_threads_get_their_own_results():
    """One controller stepped from several threads at once (a threaded dask worker)."""
    c, p = controllers(1, "limited", True)
    rng = np.random.default_rng(77)
    cases = [random_case(rng, level=i % 3) for i in range(200)]
    want = [p.step(st, est, ref, DT) for est, ref, st in cases]
    errors: list[BaseException] = []

    def work() -> None:
        try:
            for (est, ref, st), w in zip(cases, want, strict=True):
                assert_same(c.step(st, est, ref, DT), w)
        except BaseException as e:  # noqa: BLE001 - reported by the main thread
            errors.append(e)

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors[0]


# ---------------------------------------------------------------- inputs and fall-backs

def test_odd_inputs_are_converted_like_the_python_path():
    """Lists, int vectors, strided and read-only views in the estimate or the state."""
    c, p = controllers(1, "limited", True)
    est, ref, st = random_case(np.random.default_rng(5), level=1)
    ro = est.euler_rad.copy()
    ro.flags.writeable = False
    wide = np.zeros(6)
    wide[::2] = est.vel_ned_m_s
    odd_est = StateEstimate(0.0, est.pos_ned_m.tolist(), wide[::2], ro, [0, 1, -1])
    odd_ref = TrajectoryPoint(list(ref.pos_ned_m), ref.vel_ned_m_s, ref.acc_ned_m_s2,
                              ref.jerk_ned_m_s3, np.float64(ref.yaw_rad))
    assert_same(c.step(st, odd_est, odd_ref, DT), p.step(st, odd_est, odd_ref, DT))
    cf = np.asfortranarray(st.att.cf_x)
    zp = st.pos.z_p.copy()
    zp.flags.writeable = False
    odd_st = NdobState(PositionLoopState(zp, st.pos.vel_prev_ned_m_s, st.pos.u_prev_ned_n),
                       AttitudeLoopState(st.att.z_eta, st.att.omega_prev_frd_rad_s, cf),
                       st.rotor_omega_pred_rad_s, 15, st.torque_applied_frd_nm,
                       st.torque_requested_frd_nm)
    assert_same(c.step(odd_st, est, ref, DT), p.step(odd_st, est, ref, DT))


def test_bad_inputs_raise_as_the_python_path():
    c, p = controllers(1, "limited", True)
    est, ref, st = random_case(np.random.default_rng(1), level=0)
    for bad_est, bad_ref, dt in [
        (dataclasses.replace(est, omega_frd_rad_s=np.array([0.0, math.inf, 0.0])), ref, DT),
        (dataclasses.replace(est, vel_ned_m_s=np.array([math.nan, 0.0, 0.0])), ref, DT),
        (est, dataclasses.replace(ref, yaw_rad=math.nan), DT),
        (est, ref, math.nan),
        (est, ref, math.inf),
    ]:
        for ctrl in (c, p):
            with pytest.raises(ValueError, match="non-finite"):
                ctrl.step(st, bad_est, bad_ref, dt)
    short = NdobState(st.pos, st.att, st.rotor_omega_pred_rad_s[:6], st.thrust_applied_n,
                      st.torque_applied_frd_nm, st.torque_requested_frd_nm)
    with pytest.raises(ValueError, match="rotor speeds"):
        c.step(short, est, ref, DT)
    with pytest.raises(ValueError, match="vectors"):
        c.step(st, dataclasses.replace(est, pos_ned_m=np.zeros(2)), ref, DT)


def test_python_path_for_unknown_allocators_and_when_asked():
    class Custom(Allocator):
        pass

    custom = Custom(AF.effectiveness, AF.omega_min_rad_s, AF.omega_max_rad_s)
    assert not NdobController(NdobGains(), VEH, custom, LAG, DT).is_compiled
    assert not NdobController(NdobGains(), VEH, allocator(AF), LAG, DT, compiled=False
                              ).is_compiled
    assert NdobController(NdobGains(), VEH, allocator(AF), motor_model(AF, "rotors"), DT
                          ).is_compiled
    assert runner.build_controller("ndob", load_scenario("paper")).is_compiled


def test_numba_disable_jit_runs_the_same_kernel_as_python():
    """NUMBA_DISABLE_JIT=1 (debugging): the kernel's source runs as Python, same results."""
    code = (
        "import sys; sys.path.insert(0, 'tests')\n"
        "import numpy as np\n"
        "from companion.control import ndob_jit\n"
        "from test_ndob_jit import DT, assert_same, controllers, random_case\n"
        "assert not hasattr(ndob_jit.kernel(), 'py_func')  # the plain function\n"
        "c, p = controllers(1, 'limited', True)\n"
        "rng = np.random.default_rng(2)\n"
        "for i in range(30):\n"
        "    est, ref, st = random_case(rng, level=i % 3)\n"
        "    assert_same(c.step(st, est, ref, DT), p.step(st, est, ref, DT))\n"
        "print('ok')\n"
    )
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1"}
    root = Path(__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]
