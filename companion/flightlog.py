"""The companion's flight log: one CSV row per control step, written and flushed as it goes.

A companion killed at any moment leaves a file that ``numpy.loadtxt(path, delimiter=",",
skiprows=1)`` reads up to its last row (each row is flushed: at 250 Hz that costs a few µs).
Columns carry their units; time is the autopilot's clock (s), the one the samples carry, so
that the log joins the plant's truth log on ``t_s``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.fileio import AppendLog
from companion.types import StateEstimate, TrajectoryPoint

_AX = ("n", "e", "d")
_BODY = ("x", "y", "z")

COLUMNS: tuple[str, ...] = (
    "t_s", "phase", "t_traj_s",
    *(f"ref_pos_{a}_m" for a in _AX), *(f"ref_vel_{a}_m_s" for a in _AX), "ref_yaw_rad",
    *(f"est_pos_{a}_m" for a in _AX), *(f"est_vel_{a}_m_s" for a in _AX),
    "est_roll_rad", "est_pitch_rad", "est_yaw_rad",
    "roll_sp_rad", "pitch_sp_rad", "yaw_sp_rad",
    "thrust_req_n", *(f"tau_req_{a}_nm" for a in _BODY),
    *(f"dp_hat_{a}_m_s2" for a in _AX), *(f"deta_hat_{a}_rad_s2" for a in _BODY),
)
_NAN3 = (float("nan"),) * 3


class CsvRows:
    """Append-only CSV of float rows (``comment`` lines first, then the header), each row
    handed to the file in one write (:class:`companion.fileio.AppendLog`: by a background
    thread, so the caller's loop never waits on the disk), so that a reader sees whole rows
    only. ``background=False`` writes in the caller's thread (lockstep: no thread hand-over
    per row, and a disk stall only slows simulated time down)."""

    def __init__(self, path: Path, columns: tuple[str, ...], comment: str = "", *,
                 background: bool = True) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.columns = columns
        head = "".join(f"# {line}\n" for line in comment.splitlines())
        self._log: AppendLog | None = AppendLog(
            path, head=(head + ",".join(columns) + "\n").encode("ascii"), background=background)
        self.rows = 0
        self._fmt = ",".join(["%.9g"] * len(columns)) + "\n"

    def write(self, values: tuple[float, ...] | list[float]) -> None:
        if self._log is None:
            return
        if len(values) != len(self.columns):
            raise ValueError(f"{self.path}: {len(values)} values for {len(self.columns)} columns")
        # one %-format for the whole row (a third faster than a join over f-strings)
        self._log.write((self._fmt % tuple(values)).encode("ascii"))
        self._log.flush()
        self.rows += 1

    def close(self) -> None:
        """Write what is queued and close (the file is complete when this returns)."""
        if self._log is not None:
            log, self._log = self._log, None
            log.close()


def read_csv_rows(path: Path, columns: tuple[str, ...] | None = None
                  ) -> tuple[list[str], tuple[str, ...], np.ndarray]:
    """(comment lines, column names, rows) of a :class:`CsvRows` file, complete or cut short;
    ``columns`` given: the header must match it."""
    comments: list[str] = []
    with open(path, encoding="ascii") as fh:
        line = fh.readline()
        while line.startswith("#"):
            comments.append(line[1:].strip())
            line = fh.readline()
        header = tuple(line.strip().split(","))
        if columns is not None and header != columns:
            raise ValueError(f"{path}: unexpected columns")
        start = fh.tell()
        if not fh.read(1):  # the header alone (no row written yet): no rows, and no warning
            return comments, header, np.empty((0, len(header)))
        fh.seek(start)
        data = np.loadtxt(fh, delimiter=",", ndmin=2)
    return comments, header, data.reshape(-1, len(header))


class FlightLog(CsvRows):
    """The companion's log: :data:`COLUMNS` (``phase`` is the index in ``phases``)."""

    def __init__(self, path: Path, phases: tuple[str, ...], *, background: bool = True) -> None:
        super().__init__(path, COLUMNS, "phases: " + ",".join(phases), background=background)

    def step(self, t_s: float, phase: int, t_traj_s: float | None, ref: TrajectoryPoint,
             est: StateEstimate, euler_sp_rad: np.ndarray | None, thrust_n: float,
             torque_nm: np.ndarray | None, d_p_hat: np.ndarray | None,
             d_eta_hat: np.ndarray | None) -> None:
        self.write((t_s, phase, float("nan") if t_traj_s is None else t_traj_s,
                    *_floats(ref.pos_ned_m), *_floats(ref.vel_ned_m_s), ref.yaw_rad,
                    *_floats(est.pos_ned_m), *_floats(est.vel_ned_m_s),
                    *_floats(est.euler_rad), *_floats(euler_sp_rad), thrust_n,
                    *_floats(torque_nm), *_floats(d_p_hat), *_floats(d_eta_hat)))


def _floats(a: np.ndarray | None) -> list[float] | tuple[float, ...]:
    """The entries of a row's vector as Python floats (NaNs for None): unpacking an array
    makes a numpy scalar per entry, ~5x the cost of ``tolist`` (every control step)."""
    if a is None:
        return _NAN3
    return a.tolist() if type(a) is np.ndarray else [float(v) for v in a]


def read_flight_log(path: Path) -> tuple[tuple[str, ...], np.ndarray]:
    """(phase names, rows × :data:`COLUMNS`) of a companion flight log."""
    comments, _, data = read_csv_rows(path, COLUMNS)
    phases = next((tuple(c.removeprefix("phases: ").split(",")) for c in comments
                   if c.startswith("phases: ")), ())
    return phases, data
