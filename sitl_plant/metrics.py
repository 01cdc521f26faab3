"""Table-3 metrics, defined precisely (the paper leaves them undefined; NOTES.md).

All errors use ground truth, not the estimate:

* position error ``e_p(t) = ‖p(t) − p_d(t)‖`` (m);
* attitude error ``e_η(t) = ‖wrap(η(t) − η_d(t))‖`` (rad), η_d the attitude setpoint the
  position loop asks for (before any command filter), yaw wrapped to (−π, π];
* steady-state window ``W = [t_w, T] \\ [t_s, t_s + Δ)``: the initial transient before ``t_w``
  and the first Δ after the step at ``t_s`` are excluded;
* ``max_*`` / ``rms_*``: maximum / root-mean-square of e over W;
* ``step_peak_pos_error_m``: maximum of e_p over ``[t_s, t_s + 2 s]``;
* ``step_recovery_s``: time from ``t_s`` until e_p re-enters, for good, the band
  ``b = max(b_min, 1.1 · max e_p over [t_w, t_s))`` — searched up to ``t_s + 5 s`` (a run still
  outside then reports 5.0 and ``step_recovered = false``);
* ``thrust_rms_n`` / ``torque_rms_nm``: RMS over W of the thrust and of ‖τ‖ the rotors produce.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from sitl_plant.logs import RunLog
from sitl_plant.scenario import MetricsConfig

RECOVERY_HORIZON_S = 5.0
STEP_PEAK_HORIZON_S = 2.0


@dataclass(frozen=True)
class RunMetrics:
    controller: str
    max_pos_error_m: float
    rms_pos_error_m: float
    max_att_error_rad: float
    rms_att_error_rad: float
    step_peak_pos_error_m: float
    step_recovery_s: float
    step_recovered: bool
    recovery_band_m: float
    thrust_rms_n: float
    torque_rms_nm: float
    window_s: tuple[float, float]
    sim_time_s: float
    wall_time_s: float

    def as_json(self) -> dict:
        d = asdict(self)
        d["window_s"] = [float(x) for x in self.window_s]
        return d


def compute_metrics(
    log: RunLog, cfg: MetricsConfig, controller: str, wall_time_s: float
) -> RunMetrics:
    t = log.col("t_s")
    e_p = log.col("pos_err_m")
    e_a = log.col("att_err_rad")
    t_end = float(t[-1])
    ts, t0 = cfg.step_time_s, cfg.window_start_s
    win = (t >= t0) & ~((t >= ts) & (t < ts + cfg.step_exclude_s))
    if not win.any():
        raise ValueError("metrics window is empty: run shorter than window_start_s")
    thrust = log.col("thrust_n")
    tau = np.linalg.norm(log.cols("tau_x_nm", "tau_y_nm", "tau_z_nm"), axis=1)

    def rms(x: np.ndarray) -> float:
        return float(np.sqrt(np.mean(x[win] ** 2)))

    pre = (t >= t0) & (t < ts)
    band = max(cfg.recovery_band_m, 1.1 * float(e_p[pre].max()) if pre.any() else 0.0)
    if ts < t_end:
        after = (t >= ts) & (t <= ts + STEP_PEAK_HORIZON_S)
        peak = float(e_p[after].max()) if after.any() else 0.0
        horizon = (t >= ts) & (t <= ts + RECOVERY_HORIZON_S)
        outside = np.nonzero(horizon & (e_p > band))[0]
        if outside.size == 0:
            recovery, recovered = 0.0, True
        else:
            last = outside[-1]
            recovered = last + 1 < len(t) and t[last + 1] < ts + RECOVERY_HORIZON_S
            recovery = float(t[last + 1] - ts) if recovered else RECOVERY_HORIZON_S
    else:
        peak, recovery, recovered = float("nan"), float("nan"), False
    return RunMetrics(
        controller=controller,
        max_pos_error_m=float(e_p[win].max()),
        rms_pos_error_m=rms(e_p),
        max_att_error_rad=float(e_a[win].max()),
        rms_att_error_rad=rms(e_a),
        step_peak_pos_error_m=peak,
        step_recovery_s=recovery,
        step_recovered=bool(recovered),
        recovery_band_m=band,
        thrust_rms_n=rms(thrust),
        torque_rms_nm=rms(tau),
        window_s=(t0, t_end),
        sim_time_s=t_end,
        wall_time_s=wall_time_s,
    )


def metric_definitions(cfg: MetricsConfig) -> str:
    """The definitions printed under the table."""
    ts, d = cfg.step_time_s, cfg.step_exclude_s
    return (
        f"e_p = |p - p_d| (true position), e_att = |wrap(eta - eta_d)| (true attitude vs the "
        f"position loop's setpoint).\n"
        f"Steady-state window W = [{cfg.window_start_s:g} s, end] minus [{ts:g}, {ts + d:g}) s; "
        f"Max/RMS over W.\n"
        f"Step peak: max e_p over [{ts:g}, {ts + STEP_PEAK_HORIZON_S:g}] s. Recovery: time after "
        f"{ts:g} s until e_p stays within max({cfg.recovery_band_m:g} m, 1.1 x pre-step max);"
        f" '>' = not recovered by {ts + RECOVERY_HORIZON_S:g} s.\n"
        f"Thrust/torque RMS: rotor-produced f and |tau| over W."
    )


def format_table(runs: list[RunMetrics], cfg: MetricsConfig, title: str) -> str:
    head = (f"{'controller':<10} {'max e_p m':>10} {'rms e_p m':>10} {'max e_att rad':>13} "
            f"{'rms e_att rad':>13} {'step peak m':>11} {'recovery s':>10} {'f rms N':>8} "
            f"{'|tau| rms Nm':>12}")
    lines = [title, head, "-" * len(head)]
    for r in runs:
        rec = f"{r.step_recovery_s:.2f}" if r.step_recovered else f">{r.step_recovery_s:.1f}"
        lines.append(
            f"{r.controller:<10} {r.max_pos_error_m:>10.4f} {r.rms_pos_error_m:>10.4f} "
            f"{r.max_att_error_rad:>13.4f} {r.rms_att_error_rad:>13.4f} "
            f"{r.step_peak_pos_error_m:>11.4f} {rec:>10} {r.thrust_rms_n:>8.3f} "
            f"{r.torque_rms_nm:>12.4f}"
        )
    lines.append("")
    lines.append(metric_definitions(cfg))
    return "\n".join(lines)
