"""Run logs: one row per control step, kept in memory and appended to a CSV as the run goes.

The CSV is flushed every ``flush_every`` rows, so a run killed at any moment leaves a file that
``numpy.loadtxt(path, delimiter=",", skiprows=1)`` reads up to its last full chunk.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import IO

import numpy as np

from sitl_plant.physics import OutputValues

_AX = ("n", "e", "d")
_BODY = ("x", "y", "z")


def _vec(stem: str, unit: str, axes: tuple[str, ...] = _AX) -> list[str]:
    return [f"{stem}_{a}_{unit}" for a in axes]


def run_columns(n_rotors: int) -> tuple[str, ...]:
    """Column names of a run log (units in the names; NED axes n/e/d, FRD axes x/y/z)."""
    cols = ["t_s"]
    cols += _vec("pos", "m") + _vec("vel", "m_s")
    cols += ["roll_rad", "pitch_rad", "yaw_rad", "p_rad_s", "q_rad_s", "r_rad_s"]
    cols += _vec("ref_pos", "m") + _vec("ref_vel", "m_s")
    cols += ["roll_sp_rad", "pitch_sp_rad", "yaw_sp_rad"]
    cols += _vec("est_pos", "m") + _vec("est_vel", "m_s")
    cols += ["est_roll_rad", "est_pitch_rad", "est_yaw_rad"]
    cols += ["thrust_req_n"] + _vec("tau_req", "nm", _BODY)
    cols += ["thrust_n"] + _vec("tau", "nm", _BODY)
    cols += [f"rotor{i}_rad_s" for i in range(n_rotors)]
    cols += _vec("dp_true", "m_s2") + _vec("dp_hat", "m_s2")
    cols += _vec("deta_true", "rad_s2", _BODY) + _vec("deta_hat", "rad_s2", _BODY)
    cols += _vec("wind", "m_s")
    cols += ["pos_err_m", "att_err_rad"]
    return tuple(cols)


class RunLog:
    """Append-only table of float rows, mirrored to a CSV file if ``csv_path`` is given."""

    def __init__(
        self,
        columns: tuple[str, ...],
        capacity: int,
        csv_path: Path | None = None,
        flush_every: int = 250,
    ) -> None:
        self.columns = columns
        self.index = {c: i for i, c in enumerate(columns)}
        self._data = np.empty((max(capacity, 1), len(columns)))
        self._n = 0
        self._written = 0
        self._flush_every = flush_every
        self._fh: IO[str] | None = None
        if csv_path is not None:
            csv_path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(csv_path, "w", encoding="ascii")  # noqa: SIM115 - closed in close()
            self._fh.write(",".join(columns) + "\n")
            self._fh.flush()

    def append(self, row: np.ndarray | list[float]) -> None:
        if self._n == self._data.shape[0]:
            self._data = np.concatenate([self._data, np.empty_like(self._data)])
        self._data[self._n] = row
        self._n += 1
        if self._fh is not None and self._n - self._written >= self._flush_every:
            self._write_pending()

    def _write_pending(self) -> None:
        assert self._fh is not None
        np.savetxt(self._fh, self._data[self._written:self._n], delimiter=",", fmt="%.9g")
        self._fh.flush()
        self._written = self._n

    @property
    def data(self) -> np.ndarray:
        """(rows, columns) view of what was logged so far."""
        return self._data[: self._n]

    def col(self, name: str) -> np.ndarray:
        return self._data[: self._n, self.index[name]]

    def cols(self, *names: str) -> np.ndarray:
        return self._data[: self._n, [self.index[n] for n in names]]

    def close(self) -> None:
        if self._fh is not None:
            if self._n > self._written:
                self._write_pending()
            self._fh.close()
            self._fh = None


def lumped_disturbances(q_wxyz: Sequence[float], output: OutputValues, mass_kg: float,
                        inv_j: list[float]) -> tuple[list[float], list[float]]:
    """(d_p NED m/s², d_η FRD rad/s²) as the observers define them — everything but the
    rotors and gravity — from the attitude ``q_wxyz`` (4 floats) and the last physics step's
    output there as :meth:`Simulation.output_values` (thrust, torque, specific force, ω̇).
    Python floats: this runs every control step, where numpy's per-call overhead on
    3-vectors would dominate."""
    qw, qx, qy, qz = q_wxyz
    thrust_n, torque, (fx, fy, fz), ang_accel = output
    fz += thrust_n / mass_kg
    dp = [
        (1.0 - 2.0 * (qy * qy + qz * qz)) * fx + 2.0 * (qx * qy - qw * qz) * fy
        + 2.0 * (qx * qz + qw * qy) * fz,
        2.0 * (qx * qy + qw * qz) * fx + (1.0 - 2.0 * (qx * qx + qz * qz)) * fy
        + 2.0 * (qy * qz - qw * qx) * fz,
        2.0 * (qx * qz - qw * qy) * fx + 2.0 * (qy * qz + qw * qx) * fy
        + (1.0 - 2.0 * (qx * qx + qy * qy)) * fz,
    ]
    deta = [a - b * c for a, b, c in zip(ang_accel, torque, inv_j, strict=True)]
    return dp, deta
