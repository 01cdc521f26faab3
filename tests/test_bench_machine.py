"""benchmarks/machine.py: the machine's settings a bench run records, read from a tree of
files laid out as /proc and /sys are (no real machine state is asserted)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

from machine import describe  # noqa: E402 - benchmarks/ is not a package


def _tree(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text, encoding="utf-8")


def test_it_reads_the_cpu_the_kernel_knobs_and_the_environment(tmp_path):
    proc, sys_ = tmp_path / "proc", tmp_path / "sys"
    cpu = "processor\t: {}\ncpu family\t: 26\nmodel\t\t: 2\nmodel name\t: AMD EPYC\n\n"
    _tree(proc, {
        "cpuinfo": cpu.format(0) + cpu.format(1),
        "sys/kernel/osrelease": "7.3.0-test\n",
        "sys/kernel/sched_vcpu_pack": "9\n",
        "sys/kernel/sched_rt_runtime_us": "1000000\n",
        "sys/kernel/hostname": "not a scheduler knob\n",
    })
    _tree(sys_, {
        "devices/system/cpu/cpuidle/current_driver": "haltpoll\n",
        "kernel/mm/transparent_hugepage/enabled": "always [madvise] never\n",
        "kernel/mm/damon/admin/kdamonds/0/state": "on\n",
        "kernel/mm/damon/admin/kdamonds/0/contexts/0/schemes/0/action": "pageout\n",
        "kernel/mm/damon/admin/kdamonds/nr_kdamonds": "1\n",
    })
    env = {"OPENBLAS_CORETYPE": "Haswell", "HOME": "/root", "OMP_NUM_THREADS": "1"}
    lines = describe(env, proc, sys_, blas="openblas 0.3 Haswell, 1 threads")
    assert lines[0] == "cpu: AMD EPYC, family 26 model 2 ×2"
    assert "kernel: 7.3.0-test" in lines
    assert "cpuidle current_driver: haltpoll" in lines
    assert "kernel.sched_vcpu_pack: 9" in lines and "kernel.sched_rt_runtime_us: 1000000" in lines
    assert not any("hostname" in ln for ln in lines)  # only the sched_* knobs
    assert "transparent_hugepage enabled: always [madvise] never" in lines
    assert "damon kdamond 0: on, schemes pageout" in lines
    # the variables that move numpy and numba, in order; nothing else from the environment
    assert [ln for ln in lines if ln.startswith("env ")] == [
        "env OMP_NUM_THREADS: 1", "env OPENBLAS_CORETYPE: Haswell"]
    assert "blas: openblas 0.3 Haswell, 1 threads" in lines
    assert all(": " in ln for ln in lines)


def test_what_cannot_be_read_is_left_out(tmp_path):
    lines = describe({}, tmp_path / "no-proc", tmp_path / "no-sys")
    assert len(lines) == 1 and lines[0].startswith("python: ")  # only what needs no file
