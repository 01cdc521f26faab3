#!/usr/bin/env python3
"""Bootstrap and run: creates ./.venv on first use, installs the project into it, runs a command.

    python3 tools/dev.py test [pytest args]     # the test suite (ruff + pytest)
    python3 tools/dev.py run CMD [args]         # a console script from the venv, e.g. sitl-flight
    python3 tools/dev.py bench [--full]         # every benchmark (benchmarks/run_all.py)

Only the standard library is used here, so it works with nothing but Python 3.11 installed.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
STAMP = VENV / ".installed-stamp"


def _stamp_text() -> str:
    return hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()


def ensure_venv() -> None:
    """Create the venv and (re)install the project when pyproject.toml changed."""
    if not (BIN / "python").exists():
        print(f"[dev] creating virtual environment in {VENV}", flush=True)
        venv.EnvBuilder(with_pip=True, clear=True).create(VENV)
    if STAMP.exists() and STAMP.read_text() == _stamp_text():
        return
    print("[dev] installing project and test extras (first run only)", flush=True)
    pip = [str(BIN / "python"), "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run([*pip, "install", "--upgrade", "pip"], check=True)
    subprocess.run([*pip, "install", "-e", f"{ROOT}[test]"], check=True)
    STAMP.write_text(_stamp_text())


PACKAGES = ("companion", "sitl_plant", "mavlink_bridge")


def compile_packages() -> None:
    """Byte-compile the project's packages (a no-op when the .pyc files are current).

    With PYTHONDONTWRITEBYTECODE set (as on this project's machines), the import system never
    writes .pyc files, so every process a flight or a test starts would compile the packages
    again (~0.5 s a process start here); compileall writes them regardless. A stale .pyc is
    never used: Python checks it against the source's mtime and size."""
    subprocess.run([str(BIN / "python"), "-m", "compileall", "-q", "-j", "0",
                    *(str(ROOT / p) for p in PACKAGES)], cwd=ROOT, check=False)


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in ("test", "run", "bench"):
        print(__doc__)
        return 2
    ensure_venv()
    compile_packages()
    env = dict(os.environ, MPLBACKEND="Agg")
    if argv[0] == "test":
        lint = subprocess.run([str(BIN / "ruff"), "check", str(ROOT)], cwd=ROOT, env=env)
        if lint.returncode != 0:
            return lint.returncode
        return subprocess.run(
            [str(BIN / "python"), "-m", "pytest", *argv[1:]], cwd=ROOT, env=env
        ).returncode
    if argv[0] == "bench":
        return subprocess.run([str(BIN / "python"), str(ROOT / "benchmarks" / "run_all.py"),
                               *argv[1:]], cwd=ROOT, env=env).returncode
    if len(argv) < 2:
        print("usage: tools/dev.py run CMD [args]")
        return 2
    return subprocess.run([str(BIN / argv[1]), *argv[2:]], cwd=ROOT, env=env).returncode


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
