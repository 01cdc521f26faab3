"""PNG figures comparing the controllers of one scenario, from run logs or their CSV files.

Uses matplotlib's object-oriented API (``Figure`` + ``savefig``), not pyplot: no global backend
state is touched and nothing is shown; PNGs are rendered by Agg. Every figure has a title, unit
labels, a legend and a grid; a dashed vertical line marks the step time when one is given.
Controllers keep one colour across all figures; the reference/setpoint is drawn dashed.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Protocol

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from companion.params import ConfigError

FIGSIZE_IN = (10.0, 7.0)
DPI = 110
PLOT_FILES = (
    "path_3d.png",
    "position.png",
    "attitude.png",
    "errors.png",
    "control_effort.png",
    "disturbance.png",
)
# Fraction of the run treated as initial transient in the zoomed error panels (when no
# settle time is given).
_DEFAULT_SETTLE_FRACTION = 0.25
_REF_STYLE = {"color": "black", "linestyle": "--", "linewidth": 1.2, "zorder": 3}  # on top
_LINE_W = 1.1


class RunLike(Protocol):
    """What the plots read: ``sitl_plant.logs.RunLog`` or :class:`CsvRun`."""

    columns: tuple[str, ...]

    @property
    def data(self) -> np.ndarray: ...

    def col(self, name: str) -> np.ndarray: ...

    def cols(self, *names: str) -> np.ndarray: ...


class CsvRun:
    """Read-only run table loaded from a CSV written by ``RunLog`` (same col/cols API)."""

    __slots__ = ("columns", "index", "_data")

    def __init__(self, columns: tuple[str, ...], data: np.ndarray) -> None:
        self.columns = columns
        self.index = {c: i for i, c in enumerate(columns)}
        self._data = data
        self._data.flags.writeable = False

    @property
    def data(self) -> np.ndarray:
        """(rows, columns) array, read-only."""
        return self._data

    def col(self, name: str) -> np.ndarray:
        return self._data[:, self.index[name]]

    def cols(self, *names: str) -> np.ndarray:
        return self._data[:, [self.index[n] for n in names]]


def load_run_csv(path: Path) -> CsvRun:
    """Load a run CSV (header row of column names, comma-separated floats) as a :class:`CsvRun`.

    A file cut short mid-row (run killed while writing) is read up to its last full row.
    Raises ``ConfigError`` if the header is missing or a row has the wrong number of fields.
    """
    path = Path(path)
    with open(path, encoding="ascii") as fh:
        header = fh.readline().strip()
        body = fh.read()
    if not header:
        raise ConfigError(f"{path}: header: missing (expected comma-separated column names)")
    columns = tuple(header.split(","))
    lines = body.splitlines()
    if lines and not body.endswith("\n"):
        lines = lines[:-1]  # partial last line of an interrupted run
    rows = [ln for ln in lines if ln.strip()]
    if not rows:
        return CsvRun(columns, np.empty((0, len(columns))))
    try:
        data = np.loadtxt(rows, delimiter=",", ndmin=2)
    except ValueError as exc:
        raise ConfigError(
            f"{path}: rows: not {len(columns)} comma-separated floats ({exc})"
        ) from exc
    if data.shape[1] != len(columns):
        raise ConfigError(
            f"{path}: rows: {data.shape[1]} fields per row, header has {len(columns)}"
        )
    return CsvRun(columns, data)


def plot_runs(
    runs: Mapping[str, RunLike],
    out_dir: Path,
    scenario_name: str,
    step_time_s: float | None = None,
    *,
    settle_time_s: float | None = None,
) -> list[Path]:
    """Write the six comparison PNGs (``PLOT_FILES``) into ``out_dir``; return their paths.

    ``runs`` maps controller name (e.g. "ndob", "pid") to its log. The reference trajectory is
    taken from the first run. ``step_time_s`` (s) draws a dashed marker; ``settle_time_s`` (s)
    starts the zoomed "steady state" error panels (default: after the first quarter of the run).
    """
    if not runs:
        raise ValueError("plot_runs: runs is empty (need at least one controller log)")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    colors = {name: f"C{i % 10}" for i, name in enumerate(runs)}
    builders = (
        _fig_path_3d,
        _fig_position,
        _fig_attitude,
        _fig_errors,
        _fig_control_effort,
        _fig_disturbance,
    )
    paths = []
    for fname, build in zip(PLOT_FILES, builders, strict=True):
        fig = Figure(figsize=FIGSIZE_IN, dpi=DPI, layout="constrained")
        if build is _fig_errors:
            build(fig, runs, colors, scenario_name, step_time_s, settle_time_s)
        else:
            build(fig, runs, colors, scenario_name, step_time_s)
        path = out_dir / fname
        fig.savefig(path, dpi=DPI, format="png")
        fig.clear()  # Figure is not registered with pyplot; dropping it frees it
        paths.append(path)
    return paths


# --- helpers ----------------------------------------------------------------------------------


def _first(runs: Mapping[str, RunLike]) -> RunLike:
    return next(iter(runs.values()))


def _finish(ax: Axes, ylabel: str, step_time_s: float | None, xlabel: str | None = None) -> None:
    ax.set_ylabel(ylabel)
    if xlabel is not None:
        ax.set_xlabel(xlabel)
    ax.grid(True, alpha=0.4)
    if step_time_s is not None:
        ax.axvline(step_time_s, color="grey", linestyle="--", linewidth=1.0)


def _legend(fig: Figure, axes: list[Axes], step_time_s: float | None) -> None:
    """One legend for the figure (same handles on every axis), plus the step marker entry."""
    handles, labels = [], []
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            if lab not in labels and not lab.startswith("_"):
                handles.append(h)
                labels.append(lab)
    if step_time_s is not None:
        from matplotlib.lines import Line2D

        handles.append(Line2D([], [], color="grey", linestyle="--", linewidth=1.0))
        labels.append(f"step at {step_time_s:g} s")
    fig.legend(handles, labels, loc="outside lower center", ncols=min(len(labels), 4))


def _unwrap_yaw_pair(yaw_rad: np.ndarray, yaw_sp_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Continuous yaw for display: the actual unwrapped, the setpoint at the wrapped error.

    Logged yaw is wrapped to (−π, π]; unwrapping both separately can leave them 2π apart.
    """
    act = np.unwrap(yaw_rad)
    return act, act + np.angle(np.exp(1j * (yaw_sp_rad - act)))


def _rotor_columns(run: RunLike) -> list[str]:
    return [c for c in run.columns if c.startswith("rotor") and c.endswith("_rad_s")]


def _has_estimate(run: RunLike) -> bool:
    hat = run.cols("dp_hat_n_m_s2", "dp_hat_e_m_s2", "dp_hat_d_m_s2",
                   "deta_hat_x_rad_s2", "deta_hat_y_rad_s2", "deta_hat_z_rad_s2")
    return hat.size > 0 and bool(np.any(hat != 0.0))


# --- figures ----------------------------------------------------------------------------------


def _fig_path_3d(fig, runs, colors, scenario_name, step_time_s) -> None:
    ax = fig.add_subplot(projection="3d")
    ref = _first(runs).cols("ref_pos_n_m", "ref_pos_e_m", "ref_pos_d_m")
    ax.plot(ref[:, 0], ref[:, 1], -ref[:, 2], label="reference", **_REF_STYLE)
    for name, run in runs.items():
        p = run.cols("pos_n_m", "pos_e_m", "pos_d_m")
        ax.plot(p[:, 0], p[:, 1], -p[:, 2], color=colors[name], linewidth=_LINE_W, label=name)
        if step_time_s is not None and len(p):
            k = int(np.searchsorted(run.col("t_s"), step_time_s))
            if k < len(p):
                ax.scatter(p[k, 0], p[k, 1], -p[k, 2], color=colors[name], marker="o", s=25)
    if len(ref):
        ax.scatter(ref[0, 0], ref[0, 1], -ref[0, 2], color="black", marker="^", s=30,
                   label="start")
    ax.set_xlabel("north (m)")
    ax.set_ylabel("east (m)")
    ax.set_zlabel("altitude = −down (m)")
    ax.set_title(f"{scenario_name}: 3-D path" + (
        f" (dots: position at the step, t = {step_time_s:g} s)" if step_time_s is not None else ""
    ))
    ax.legend(loc="upper left")
    ax.grid(True)


def _fig_position(fig, runs, colors, scenario_name, step_time_s) -> None:
    axes = fig.subplots(3, 1, sharex=True)
    ref_run = _first(runs)
    t_ref = ref_run.col("t_s")
    ref = ref_run.cols("ref_pos_n_m", "ref_pos_e_m", "ref_pos_d_m") * np.array([1.0, 1.0, -1.0])
    labels = ("north (m)", "east (m)", "altitude (m)")
    for i, ax in enumerate(axes):
        ax.plot(t_ref, ref[:, i], label="reference", **_REF_STYLE)
        for name, run in runs.items():
            sign = -1.0 if i == 2 else 1.0
            p = run.col(("pos_n_m", "pos_e_m", "pos_d_m")[i]) * sign
            ax.plot(run.col("t_s"), p, color=colors[name], linewidth=_LINE_W, label=name)
        _finish(ax, labels[i], step_time_s, "time (s)" if i == 2 else None)
    axes[0].set_title(f"{scenario_name}: position vs reference (NED, altitude = −down)")
    _legend(fig, list(axes), step_time_s)


def _fig_attitude(fig, runs, colors, scenario_name, step_time_s) -> None:
    axes = fig.subplots(3, 1, sharex=True)
    names = ("roll", "pitch", "yaw")
    for i, ax in enumerate(axes):
        for name, run in runs.items():
            t = run.col("t_s")
            act = run.col(f"{names[i]}_rad")
            sp = run.col(f"{names[i]}_sp_rad")
            if i == 2:
                act, sp = _unwrap_yaw_pair(act, sp)
            ax.plot(t, sp, color=colors[name], linestyle="--", linewidth=1.0, alpha=0.8,
                    label=f"{name} setpoint")
            ax.plot(t, act, color=colors[name], linewidth=_LINE_W, label=f"{name} actual")
        _finish(ax, f"{names[i]} (rad)", step_time_s, "time (s)" if i == 2 else None)
    axes[0].set_title(f"{scenario_name}: attitude, setpoint (dashed) vs actual (solid)")
    _legend(fig, list(axes), step_time_s)


def _fig_errors(fig, runs, colors, scenario_name, step_time_s, settle_time_s) -> None:
    axes = fig.subplots(2, 2, sharex="col")
    t_all = np.concatenate([run.col("t_s") for run in runs.values()])
    if settle_time_s is None and t_all.size:
        t0, t1 = float(t_all.min()), float(t_all.max())
        settle_time_s = t0 + _DEFAULT_SETTLE_FRACTION * (t1 - t0)
    t_w = settle_time_s if settle_time_s is not None else 0.0
    specs = (("pos_err_m", "position error ‖p − p_d‖ (m)"),
             ("att_err_rad", "attitude error ‖η − η_d‖ (rad)"))
    for row, (col, ylabel) in enumerate(specs):
        ax_full, ax_zoom = axes[row]
        peak = 0.0
        for name, run in runs.items():
            t, e = run.col("t_s"), run.col(col)
            ax_full.plot(t, e, color=colors[name], linewidth=_LINE_W, label=name)
            w = t >= t_w
            ax_zoom.plot(t[w], e[w], color=colors[name], linewidth=_LINE_W, label=name)
            if np.any(w):
                peak = max(peak, float(np.nanmax(e[w])))
        if peak > 0.0:
            ax_zoom.set_ylim(0.0, 1.05 * peak)
        last = row == 1
        _finish(ax_full, ylabel, step_time_s, "time (s)" if last else None)
        _finish(ax_zoom, ylabel, step_time_s, "time (s)" if last else None)
    axes[0, 0].set_title("whole run")
    axes[0, 1].set_title(f"after the initial transient (t ≥ {t_w:.3g} s)")
    fig.suptitle(f"{scenario_name}: tracking errors (ground truth)")
    _legend(fig, list(axes.ravel()), step_time_s)


def _fig_control_effort(fig, runs, colors, scenario_name, step_time_s) -> None:
    axes = fig.subplots(3, 2, sharex=True)
    ax_f, ax_w = axes[0]
    for name, run in runs.items():
        t, c = run.col("t_s"), colors[name]
        ax_f.plot(t, run.col("thrust_req_n"), color=c, linestyle="--", linewidth=1.0,
                  alpha=0.8, label=f"{name} requested")
        ax_f.plot(t, run.col("thrust_n"), color=c, linewidth=_LINE_W, label=f"{name} realised")
        rotors = _rotor_columns(run)
        if rotors:
            w = run.cols(*rotors)
            ax_w.fill_between(t, w.min(axis=1), w.max(axis=1), color=c, alpha=0.3,
                              linewidth=0, label=f"{name} rotor min–max")
            ax_w.plot(t, w.mean(axis=1), color=c, linewidth=_LINE_W, label=f"{name} rotor mean")
        tau = run.cols("tau_x_nm", "tau_y_nm", "tau_z_nm")
        tau_req = run.cols("tau_req_x_nm", "tau_req_y_nm", "tau_req_z_nm")
        for i, ax in enumerate((axes[1, 0], axes[1, 1], axes[2, 0])):
            ax.plot(t, tau_req[:, i], color=c, linestyle="--", linewidth=1.0, alpha=0.8,
                    label=f"{name} requested")
            ax.plot(t, tau[:, i], color=c, linewidth=_LINE_W, label=f"{name} realised")
        axes[2, 1].plot(t, np.sqrt(np.sum(tau * tau, axis=1)), color=c, linewidth=_LINE_W,
                        label=f"{name} realised")
    _finish(ax_f, "thrust (N)", step_time_s)
    _finish(ax_w, "rotor speed (rad/s)", step_time_s)
    for ax, lab in ((axes[1, 0], "τ_x roll (N·m)"), (axes[1, 1], "τ_y pitch (N·m)"),
                    (axes[2, 0], "τ_z yaw (N·m)"), (axes[2, 1], "‖τ‖ (N·m)")):
        _finish(ax, lab, step_time_s, "time (s)" if ax in axes[2] else None)
    fig.suptitle(f"{scenario_name}: control effort, requested (dashed) vs realised by rotors")
    _legend(fig, list(axes.ravel()), step_time_s)


_DP = ("dp_true_n_m_s2", "dp_true_e_m_s2", "dp_true_d_m_s2")
_DP_HAT = ("dp_hat_n_m_s2", "dp_hat_e_m_s2", "dp_hat_d_m_s2")
_DE = ("deta_true_x_rad_s2", "deta_true_y_rad_s2", "deta_true_z_rad_s2")
_DE_HAT = ("deta_hat_x_rad_s2", "deta_hat_y_rad_s2", "deta_hat_z_rad_s2")


def _fig_disturbance(fig, runs, colors, scenario_name, step_time_s) -> None:
    axes = fig.subplots(2, 3, sharex=True)
    observed = {n: r for n, r in runs.items() if _has_estimate(r)}
    # Without any observer, still show the true disturbance the first controller flew through.
    shown = observed if observed else dict([next(iter(runs.items()))])
    labels_p = ("d_p north (m/s²)", "d_p east (m/s²)", "d_p down (m/s²)")
    labels_e = ("d_η x roll (rad/s²)", "d_η y pitch (rad/s²)", "d_η z yaw (rad/s²)")
    for name, run in shown.items():
        t, c = run.col("t_s"), colors[name]
        hat_color = "black" if len(shown) == 1 else c  # black reads best against one true curve
        for i in range(3):
            for row, (true_c, hat_c) in enumerate(((_DP[i], _DP_HAT[i]), (_DE[i], _DE_HAT[i]))):
                ax = axes[row, i]
                ax.plot(t, run.col(true_c), color=c, linewidth=_LINE_W, label=f"{name} true")
                if observed:
                    ax.plot(t, run.col(hat_c), color=hat_color, linestyle="--", linewidth=1.0,
                            alpha=0.85, label=f"{name} estimate")
    for i in range(3):
        _finish(axes[0, i], labels_p[i], step_time_s)
        _finish(axes[1, i], labels_e[i], step_time_s, "time (s)")
    what = ("true lumped disturbance (solid) vs observer estimate (dashed)" if observed
            else "true lumped disturbance (no controller has an observer estimate)")
    fig.suptitle(f"{scenario_name}: {what}")
    _legend(fig, list(axes.ravel()), step_time_s)
