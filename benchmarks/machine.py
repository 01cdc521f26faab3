#!/usr/bin/env python3
"""What the machine a bench run ran on was set to, as far as it moves the figures (issue 5).

    .venv/bin/python benchmarks/machine.py

The same code ran 7.5× and 12.2× in lockstep within a quarter of an hour on this machine
(docs/performance.md, "Session 16"), so a run's figures mean little without the settings it
ran under. ``tools/dev.py bench`` writes this to ``DIR/machine.txt`` before the first
benchmark. Only reads: the CPU, the kernel, its idle driver and scheduler knobs (this
kernel has non-upstream ones, e.g. ``sched_vcpu_pack``), transparent huge pages, DAMON's
monitors (which page out cold file cache), the OpenBLAS variables and the BLAS kernel numpy
picked. Each line is ``key: value``; what cannot be read is left out.
"""

from __future__ import annotations

import os
import platform
import sys
from collections.abc import Mapping
from pathlib import Path

_ENV_PREFIXES = ("OPENBLAS_", "OMP_", "MKL_", "NUMBA_", "PYTHONHASHSEED")


def _read(path: Path) -> str | None:
    try:
        return path.read_text(encoding="utf-8", errors="replace").strip()
    except OSError:
        return None


def describe(env: Mapping[str, str], proc: Path = Path("/proc"), sys_: Path = Path("/sys"),
             blas: str | None = None) -> list[str]:
    """``key: value`` lines for the machine under ``proc`` and ``sys_`` (the real ones by
    default; a test passes a tree of its own) and the environment ``env``; ``blas``: the
    BLAS line (see :func:`blas_kernel`), None to leave it out."""
    out: list[str] = []
    cpuinfo = _read(proc / "cpuinfo") or ""
    fields: dict[str, str] = {}
    n_cpus = 0
    for ln in cpuinfo.splitlines():
        key, sep, value = ln.partition(":")
        key = key.strip()
        if not sep:
            continue
        if key == "processor":
            n_cpus += 1
        fields.setdefault(key, value.strip())  # (the first CPU's)
    if "model name" in fields:
        fam = (f", family {fields['cpu family']} model {fields.get('model', '?')}"
               if "cpu family" in fields else "")
        out.append(f"cpu: {fields['model name']}{fam} ×{n_cpus}")
    kernel = _read(proc / "sys/kernel/osrelease")
    if kernel:
        out.append(f"kernel: {kernel}")
    idle = sys_ / "devices/system/cpu/cpuidle"
    for name in ("current_driver", "current_governor"):
        v = _read(idle / name)
        if v:
            out.append(f"cpuidle {name}: {v}")
    for p in sorted((proc / "sys/kernel").glob("sched_*")):  # (none if the folder is not there)
        v = _read(p)
        if v is not None and "\n" not in v:
            out.append(f"kernel.{p.name}: {v}")
    for name in ("enabled", "defrag"):
        v = _read(sys_ / "kernel/mm/transparent_hugepage" / name)
        if v:
            out.append(f"transparent_hugepage {name}: {v}")
    kd = sys_ / "kernel/mm/damon/admin/kdamonds"
    if kd.is_dir():
        for d in sorted(p for p in kd.iterdir() if p.name.isdigit()):
            state = _read(d / "state")
            actions = sorted({a for a in (_read(s) for s in d.glob("contexts/*/schemes/*/action"))
                              if a})
            out.append(f"damon kdamond {d.name}: {state or '?'}"
                       + (f", schemes {', '.join(actions)}" if actions else ""))
    for key in sorted(env):
        if key.startswith(_ENV_PREFIXES):
            out.append(f"env {key}: {env[key]}")
    if blas is not None:
        out.append(f"blas: {blas}")
    out.append(f"python: {platform.python_implementation()} {platform.python_version()}")
    return out


def blas_kernel() -> str:
    """numpy's BLAS library and the kernel it picked for this CPU (threadpoolctl), e.g.
    ``openblas 0.3.31 Haswell, 2 threads``."""
    try:
        import numpy  # noqa: F401, PLC0415 - loads the BLAS library threadpoolctl inspects
        from threadpoolctl import threadpool_info  # noqa: PLC0415
    except ImportError as exc:
        return f"unknown ({exc})"
    libs = [i for i in threadpool_info() if i.get("user_api") == "blas"]
    if not libs:
        return "none found"
    return "; ".join(f"{i.get('internal_api')} {i.get('version')} {i.get('architecture')}, "
                     f"{i.get('num_threads')} threads" for i in libs)


def main() -> None:
    for line in describe(os.environ, blas=blas_kernel()):
        print(line)
    sys.stdout.flush()


if __name__ == "__main__":
    main()
