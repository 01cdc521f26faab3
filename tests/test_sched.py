"""--rt-priority and --cpus (mavlink_bridge/sched.py): validated, applied or refused clearly."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

import pytest

from companion.params import ConfigError
from mavlink_bridge.sched import apply_rt_priority, parse_cpus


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


def test_cpu_lists_parse_as_taskset_takes_them():
    assert parse_cpus("1") == {1}
    assert parse_cpus("0,2-3") == {0, 2, 3}
    assert parse_cpus(" 3 , 1") == {1, 3}
    for bad in ("", "a", "1-", "3-1", "1,,2", "-1"):
        with pytest.raises(argparse.ArgumentTypeError, match="CPU list"):
            parse_cpus(bad)


def test_cpus_applied_in_a_child_or_refused_before_anything_changes():
    allowed = sorted(os.sched_getaffinity(0))
    # in a child: the affinity must not leak into the test runner
    code = ("import os; from mavlink_bridge.sched import apply_rt_priority\n"
            "from companion.params import ConfigError\n"
            "before = os.sched_getaffinity(0)\n"
            f"print(apply_rt_priority(None, cpus=frozenset({{{allowed[-1]}}})),\n"
            "      sorted(os.sched_getaffinity(0)))\n"
            "os.sched_setaffinity(0, before)\n"
            "for cpus in (frozenset({4096}), frozenset()):\n"
            "    try:\n        apply_rt_priority(None, cpus=cpus)\n"
            "    except ConfigError as e:\n"
            "        print('refused', e, os.sched_getaffinity(0) == before)\n"
            "try:\n    apply_rt_priority(150, cpus=frozenset({%d}))\n" % allowed[0] +
            "except ConfigError as e:\n"
            "    print('refused', e, os.sched_getaffinity(0) == before)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=30, check=True).stdout.strip().splitlines()
    assert out[0] == f"normal scheduling, CPUs {allowed[-1]} [{allowed[-1]}]", out
    assert out[1].startswith("refused --cpus 4096: this process may run on CPUs ")
    assert out[1].endswith(" True")
    assert out[2].startswith("refused --cpus none:") and out[2].endswith(" True")
    # the priority refused after the affinity was set: the affinity restored
    assert out[3].startswith("refused --rt-priority = 150") and out[3].endswith(" True"), out


@pytest.mark.parametrize("script", ["sitl-plant", "companion"])
def test_the_processes_refuse_a_bad_cpu_list(script):
    exe = os.path.join(os.path.dirname(sys.executable), script)
    args = {"sitl-plant": [], "companion": ["--connect", "udpout://127.0.0.1:9"]}[script]
    r = subprocess.run([exe, *args, "--cpus", "2-1"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2
    assert "runs backwards" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([exe, *args, "--cpus", "4096", "--duration", "0.1"]
                       if script == "sitl-plant" else [exe, *args, "--cpus", "4096"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "--cpus 4096: this process may run on CPUs" in r.stderr, r.stderr
