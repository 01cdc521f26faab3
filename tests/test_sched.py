"""--rt-priority (mavlink_bridge/sched.py): validated, applied or refused clearly."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from companion.params import ConfigError
from mavlink_bridge.sched import apply_rt_priority


def test_no_priority_changes_nothing():
    before = os.sched_getscheduler(0)
    assert apply_rt_priority(None) == "normal scheduling"
    assert os.sched_getscheduler(0) == before


@pytest.mark.parametrize("bad", [0, 100, -5, True])
def test_out_of_range_is_refused_before_anything_changes(bad):
    before = os.sched_getscheduler(0)
    with pytest.raises(ConfigError, match=r"--rt-priority .*\[1, 99\]"):
        apply_rt_priority(bad)
    assert os.sched_getscheduler(0) == before


def test_applied_in_a_child_or_refused_with_the_reason():
    # in a child process: SCHED_FIFO must not leak into the test runner
    code = ("import os; from mavlink_bridge.sched import apply_rt_priority\n"
            "from companion.params import ConfigError\n"
            "try:\n    print(apply_rt_priority(3), os.sched_getscheduler(0) == os.SCHED_FIFO)\n"
            "except ConfigError as e:\n    print('refused', e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=30, check=True).stdout.strip()
    assert out.startswith("SCHED_FIFO priority 3, ") and out.endswith(" True") or (
        out.startswith("refused") and "CAP_SYS_NICE" in out), out


@pytest.mark.parametrize("script", ["sitl-plant", "mavlink-bridge", "companion"])
def test_the_processes_refuse_a_bad_priority(script):
    exe = os.path.join(os.path.dirname(sys.executable), script)
    args = {"sitl-plant": [], "mavlink-bridge": ["--autopilot", "udpin://127.0.0.1:0",
                                               "--endpoint", "gcs=udpout://127.0.0.1:9"],
            "companion": ["--connect", "udpout://127.0.0.1:9"]}[script]
    r = subprocess.run([exe, *args, "--rt-priority", "150"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2
    assert "--rt-priority = 150" in r.stderr


def test_blas_runs_single_threaded_after_the_call():
    code = ("import numpy, threadpoolctl\nfrom companion.threads import single_threaded_blas\n"
            "single_threaded_blas(); single_threaded_blas()\n"
            "print(sorted({p['num_threads'] for p in threadpoolctl.threadpool_info()"
            " if p['user_api'] == 'blas'}))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True).stdout.strip()
    assert out == "[1]"
