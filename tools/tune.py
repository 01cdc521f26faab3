#!/usr/bin/env python3
"""Reproducible gain tuning, the same procedure for both controllers, so the comparison is fair.

Procedure (docs/results.md): start from the defaults (PX4's for the PID); search the gains that
matter for tracking — PID: MPC_XY_P, MPC_Z_P, MPC_XY_VEL_P/I/D_ACC, MPC_Z_VEL_P/I_ACC,
MC_ROLL_P = MC_PITCH_P; NDOB: K1, K2, K_p, K3, K4, K_eta, the command-filter ωn — with
Nelder–Mead in log-gain space, within the declared parameter bounds, minimising

    J = rms e_p + 0.5 · rms e_att + 10 · max(0, max e_p − 1 m)        (window as in metrics)

on the scenario flown with a *tuning seed* (default 1001) that the evaluation (seed 1) never
uses, taking the worst J over actuation delays of 0 … ``--delay-steps`` control steps (default
1: the command applied at once, as in process, and one step later, as across MAVLink in
lockstep; gains tuned at zero delay alone were found to diverge with one step of delay).
PID: MPC_TILT_MAX is set to 45° (PX4's default, and NDOB's limit); the rate loop keeps
its loop-shaped defaults (companion/control/pid.py). Prints the [controller.*] table to paste
into the scenario file.

    .venv/bin/python tools/tune.py --controller pid --scenario paper --evals 150
"""

from __future__ import annotations

import argparse
import dataclasses
import math

import numpy as np
from scipy.optimize import minimize

from sitl_plant.runner import run_inproc
from sitl_plant.scenario import load_scenario

TUNED = {
    "pid": ("xy_p", "z_p", "xy_vel_p", "xy_vel_i", "xy_vel_d", "z_vel_p", "z_vel_i", "roll_p"),
    "ndob": ("k1", "k2", "kp", "k3", "k4", "keta", "cf_wn"),
}
# --inner (PID): also the attitude-rate loops; pitch copies roll.
INNER = ("yaw_p", "roll_rate_p", "roll_rate_i", "roll_int_lim", "yaw_rate_p", "yaw_rate_i",
         "yaw_int_lim")
PITCH_OF = {"roll_p": "pitch_p", "roll_rate_p": "pitch_rate_p", "roll_rate_i": "pitch_rate_i",
            "roll_int_lim": "pitch_int_lim"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", choices=sorted(TUNED), default="pid")
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--seed", type=int, default=1001, help="tuning seed (not the eval seed)")
    ap.add_argument("--evals", type=int, default=150)
    ap.add_argument("--inner", action="store_true", help="PID: tune the rate loops too")
    ap.add_argument("--delay-steps", type=int, default=1,
                    help="worst J over actuation delays 0..N control steps (default 1)")
    args = ap.parse_args()
    base = load_scenario(args.scenario)
    ctrl = args.controller
    tuned = TUNED[ctrl] + (INNER if args.inner and ctrl == "pid" else ())
    # from the declared defaults (PX4's for the PID), not from the scenario's tuned values
    if ctrl == "pid":
        start = dataclasses.replace(type(base.pid)(), tilt_max_deg=45.0)
    else:
        start = type(base.ndob)()
    x0 = np.log([max(getattr(start, f), 0.05) for f in tuned])
    best: dict = {"j": math.inf}

    def gains_of(x: np.ndarray):
        vals = {f: float(np.exp(v)) for f, v in zip(tuned, x, strict=True)}
        if ctrl == "pid":
            vals.update({PITCH_OF[f]: vals[f] for f in PITCH_OF if f in vals})
        from companion.params import specs

        for s in specs(type(start)):
            if s.field in vals:
                vals[s.field] = min(max(vals[s.field], s.min), s.max)
        return dataclasses.replace(start, **vals)

    def cost(x: np.ndarray) -> float:
        g = gains_of(x)
        sc = dataclasses.replace(base, **{ctrl: g})
        j, m = -math.inf, None
        for delay in range(args.delay_steps + 1):
            try:
                md = run_inproc(sc, ctrl, seed=args.seed, actuation_delay_steps=delay).metrics
            except ValueError:
                return 1e3
            jd = (md.rms_pos_error_m + 0.5 * md.rms_att_error_rad
                  + 10 * max(0.0, md.max_pos_error_m - 1))
            if not math.isfinite(jd):
                return 1e3
            if jd > j:
                j, m = jd, md
        assert m is not None
        if j < best["j"]:
            best.update(j=j, gains=g, metrics=m)
            print(f"J={j:.4f} rms_p={m.rms_pos_error_m:.4f} max_p={m.max_pos_error_m:.4f} "
                  + " ".join(f"{f}={getattr(g, f):.3f}" for f in tuned), flush=True)
        return j

    minimize(cost, x0, method="Nelder-Mead",
             options={"maxfev": args.evals, "xatol": 0.02, "fatol": 1e-4, "initial_simplex":
                      np.vstack([x0] + [x0 + 0.5 * np.eye(len(x0))[i] for i in range(len(x0))])})
    g = best["gains"]
    print(f"\n[controller.{ctrl}]  # tools/tune.py --controller {ctrl} --scenario "
          f"{args.scenario} --seed {args.seed} --evals {args.evals} --delay-steps "
          f"{args.delay_steps}{' --inner' if args.inner else ''}: J = {best['j']:.4f}")
    extra = (*(PITCH_OF[f] for f in tuned if f in PITCH_OF), "tilt_max_deg") \
        if ctrl == "pid" else ()
    for f in (*tuned, *extra):
        print(f"{f} = {getattr(g, f):.4g}")


if __name__ == "__main__":
    main()
