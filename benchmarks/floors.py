"""Issue 5's floors, declared once, and the figures the benchmarks report against them.

A benchmark calls :func:`report` with its headline figure. When the environment variable
``BENCH_RESULTS`` names a file (``tools/dev.py bench`` sets it to ``DIR/results.jsonl``), one
JSON line is appended to it at once, so a bench run that dies half-way keeps what it had.
Run on its own, a benchmark prints as before and reports nowhere. ``run_all.py`` reads the
file back at the end and prints the table of :func:`summary_markdown` (also written to
``DIR/summary.md``): each floor, the figure of each variant measured, met or not.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

ENV = "BENCH_RESULTS"


@dataclass(frozen=True, slots=True)
class Floor:
    """One floor of issue 5: ``value <= limit`` (``at_most``) or ``value >= limit``."""

    key: str
    what: str
    unit: str
    limit: float
    at_most: bool

    def met(self, value: float) -> bool:
        """Whether ``value`` meets the floor (a non-finite figure never does)."""
        if not math.isfinite(value):
            return False
        return value <= self.limit if self.at_most else value >= self.limit

    def with_unit(self, value: str) -> str:
        """``value`` followed by the unit ("30 µs", "25×")."""
        if not self.unit:
            return value
        return f"{value}{self.unit}" if self.unit == "×" else f"{value} {self.unit}"

    def text(self) -> str:
        return f"{self.what} {'≤' if self.at_most else '≥'} {self.with_unit(f'{self.limit:g}')}"


FLOORS: tuple[Floor, ...] = (
    Floor("ndob_step_us", "NDOB cascade step, median", "µs", 30.0, True),
    Floor("ekf_step_us", "EKF predict + update, median", "µs", 50.0, True),
    Floor("companion_cycle_p99_us", "companion cycle (decode, EKF, control, encode), p99",
          "µs", 200.0, True),
    Floor("inproc_factor", "in-process `paper` run, real-time factor", "×", 25.0, False),
    Floor("rotorpy_ratio", "plant steps/s over RotorPy's, same physics rate", "×", 10.0,
          False),
    Floor("lockstep_factor", "over-MAVLink lockstep, real-time factor", "×", 10.0, False),
    Floor("realtime_p99_ms", "real time at 250 Hz, p99 latency (sample → command read)",
          "ms", 2.0, True),
    Floor("realtime_dropped_per_10k", "real time at 250 Hz, dropped cycles per 10 000", "",
          0.0, True),
    Floor("batch_1000_min", "1000 `paper` runs", "min", 10.0, True),
)
_BY_KEY = {f.key: f for f in FLOORS}


def report(key: str, value: float, variant: str = "", note: str = "") -> None:
    """Record ``value`` for the floor ``key`` (one of :data:`FLOORS`), as measured by
    ``variant`` (e.g. "direct"); ``note``: what else the reader should know. Appends to the
    file ``$BENCH_RESULTS`` if that is set, else does nothing. Raises KeyError for a key
    that is not a floor's."""
    if key not in _BY_KEY:
        raise KeyError(f"no floor {key!r}; the floors: {', '.join(_BY_KEY)}")
    path = os.environ.get(ENV)
    if not path:
        return
    line = json.dumps({"key": key, "variant": variant, "value": float(value), "note": note},
                      ensure_ascii=False)
    with open(path, "a", encoding="utf-8") as fh:
        fh.write(line + "\n")


def read_results(path: Path) -> list[dict]:
    """The records of a results file (:func:`report`); a missing file has none. Raises
    ValueError naming the line for one that is not a record."""
    if not path.exists():
        return []
    out = []
    for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            if rec["key"] not in _BY_KEY:
                raise KeyError(rec["key"])
            out.append({"key": rec["key"], "variant": str(rec.get("variant", "")),
                        "value": float(rec["value"]), "note": str(rec.get("note", ""))})
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"{path}:{i}: not a benchmark record ({exc}): {line[:80]}") \
                from exc
    return out


@dataclass(frozen=True, slots=True)
class Row:
    """One line of the summary: a floor and one variant's figure (None: not measured)."""

    floor: Floor
    variant: str
    value: float | None
    note: str

    @property
    def met(self) -> bool | None:
        return None if self.value is None else self.floor.met(self.value)


def summary_rows(records: Iterable[dict]) -> list[Row]:
    """Every floor in declared order, with each variant's last figure in the order first
    reported; a floor nothing reported gets one row with no figure."""
    by_floor: dict[str, dict[str, dict]] = {f.key: {} for f in FLOORS}
    for rec in records:
        by_floor[rec["key"]][rec["variant"]] = rec  # a repeated variant: the last one
    rows = []
    for f in FLOORS:
        recs = by_floor[f.key]
        if not recs:
            rows.append(Row(f, "", None, "not measured in this run"))
        rows.extend(Row(f, r["variant"], r["value"], r["note"]) for r in recs.values())
    return rows


def _figure(row: Row) -> str:
    if row.value is None:
        return "–"
    v = row.value
    return row.floor.with_unit(f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}")


def summary_markdown(rows: Sequence[Row]) -> str:
    """The rows as a Markdown table: floor, variant, figure, met (yes / **no** / –)."""
    lines = ["| floor (issue 5) | variant | figure | met |", "|---|---|---|---|"]
    for r in rows:
        met = "–" if r.met is None else ("yes" if r.met else "**no**")
        variant = (f"{r.variant} ({r.note})" if r.variant else r.note) if r.note else r.variant
        lines.append(f"| {r.floor.text()} | {variant} | {_figure(r)} | {met} |")
    return "\n".join(lines) + "\n"
