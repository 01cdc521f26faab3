"""tools/dev.py's byte-compile step: .pyc files written even where the import system may not
write them (PYTHONDONTWRITEBYTECODE), and left alone when they are current."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _load_dev():
    spec = importlib.util.spec_from_file_location("dev_tool", ROOT / "tools" / "dev.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_compile_packages_writes_pyc_despite_dont_write_bytecode(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    dev = _load_dev()
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    src = pkg / "mod.py"
    src.write_text("VALUE = 1\n")
    (pkg / "__init__.py").write_text("")
    monkeypatch.setenv("PYTHONDONTWRITEBYTECODE", "1")
    monkeypatch.setattr(dev, "ROOT", tmp_path)
    monkeypatch.setattr(dev, "PACKAGES", ("pkg",))
    monkeypatch.setattr(dev, "BIN", Path(sys.executable).parent)
    pyc = Path(importlib.util.cache_from_source(str(src)))
    assert not pyc.exists()

    dev.compile_packages()
    assert pyc.is_file()
    first = pyc.stat().st_mtime_ns

    # a process that may not write bytecode loads the code object from it (``-v`` says so)
    out = subprocess.run([sys.executable, "-v", "-c", "import pkg.mod"], cwd=tmp_path,
                         env=dict(os.environ), capture_output=True, text=True, check=True)
    assert f"# code object from '{pyc}'" in out.stderr

    dev.compile_packages()  # current: not rewritten
    assert pyc.stat().st_mtime_ns == first
