"""Real-time scheduling for the three processes (``--rt-priority``), opt-in.

On Linux PX4 runs its work queues under SCHED_FIFO; here the plant, the bridge and the
companion can do the same, so that a 250 Hz loop on a shared machine is not preempted by
ordinary jobs (the loops block in ``select`` between steps, so a FIFO process does not starve
the machine). Needs root or CAP_SYS_NICE; refused with a clear error otherwise. It also asks
the kernel to keep the CPUs out of deep idle states while the process runs (PM QoS).
"""

from __future__ import annotations

import argparse
import gc
import os

from companion.params import ConfigError

RT_PRIORITY_MIN, RT_PRIORITY_MAX = 1, 99


def add_rt_arguments(p: argparse.ArgumentParser) -> None:
    """``--rt-priority N``: run under SCHED_FIFO at priority N (1–99; default: not);
    ``--cpus LIST``: run on these CPUs only (default: any)."""
    p.add_argument("--rt-priority", type=int, default=None, metavar="N",
                   help="run under SCHED_FIFO at priority N (1-99), as PX4 does on Linux; "
                        "needs root or CAP_SYS_NICE (default: normal scheduling)")
    p.add_argument("--cpus", type=parse_cpus, default=None, metavar="LIST",
                   help="run on these CPUs only, e.g. 1 or 0,2-3 (as taskset -c; default: "
                        "any)")


def parse_cpus(text: str) -> frozenset[int]:
    """A CPU list as ``taskset -c`` takes it ("1", "0,2-3") → the CPU numbers;
    argparse.ArgumentTypeError (a usage error) for anything else."""
    cpus: set[int] = set()
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise argparse.ArgumentTypeError(f"CPU list {text!r}: expected numbers and "
                                             "ranges, e.g. 0,2-3")
        a, b = int(lo), int(hi) if sep else int(lo)
        if b < a:
            raise argparse.ArgumentTypeError(f"CPU list {text!r}: range {part!r} runs "
                                             "backwards")
        cpus.update(range(a, b + 1))
    return frozenset(cpus)


def apply_rt_priority(priority: int | None, *, lockstep: bool = False,
                      cpus: frozenset[int] | None = None) -> str:
    """Switch this process to SCHED_FIFO at ``priority`` (None: nothing), with the CPU latency
    request; ``lockstep`` (a process stepped in turn with another) holds that request under
    normal scheduling too: each step hands over between processes. ``cpus``: run on those
    CPUs only (``--cpus``). Returns a short description for the start-up log line. Raises
    ConfigError (out of range, not permitted, not supported here) and changes nothing
    then."""
    if cpus is not None:
        if not hasattr(os, "sched_setaffinity"):
            raise ConfigError("--cpus: CPU affinity is not available on this system")
        allowed = os.sched_getaffinity(0)
        if not cpus or not cpus <= allowed:
            raise ConfigError(f"--cpus {_cpu_text(cpus)}: this process may run on CPUs "
                              f"{_cpu_text(allowed)} only")
        os.sched_setaffinity(0, cpus)
        try:
            sched = apply_rt_priority(priority, lockstep=lockstep)
        except ConfigError:
            os.sched_setaffinity(0, allowed)  # a refusal changes nothing
            raise
        return f"{sched}, CPUs {_cpu_text(cpus)}"
    if priority is None:
        return "normal scheduling" + (", " + hold_cpu_latency() if lockstep else "")
    if isinstance(priority, bool) or not RT_PRIORITY_MIN <= priority <= RT_PRIORITY_MAX:
        raise ConfigError(f"--rt-priority = {priority!r}: must be an integer in "
                          f"[{RT_PRIORITY_MIN}, {RT_PRIORITY_MAX}]")
    if not hasattr(os, "sched_setscheduler"):
        raise ConfigError("--rt-priority: SCHED_FIFO is not available on this system")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError as exc:
        raise ConfigError(f"--rt-priority {priority}: not permitted ({exc.strerror}); needs "
                          "root or CAP_SYS_NICE") from None
    except OSError as exc:
        raise ConfigError(f"--rt-priority {priority}: {exc.strerror}") from None
    return f"SCHED_FIFO priority {priority}, " + hold_cpu_latency()


def _cpu_text(cpus: frozenset[int] | set[int]) -> str:
    return ",".join(str(c) for c in sorted(cpus)) or "none"


_qos_fd: int | None = None  # held open for the process's life: the request lasts while open


def hold_cpu_latency() -> str:
    """Ask the kernel (PM QoS, /dev/cpu_dma_latency, as cyclictest does) to keep the CPUs out
    of idle states slower than 0 µs to leave, for the rest of the process's life: on an idle
    machine the first wake-up after a deep sleep cost the 250 Hz loop more than 1 ms at p99,
    and a lockstep chain, which hands over between processes at every step, ran 1.4× slower
    (docs/performance.md). Best effort: without the device or the right, nothing changes.
    Returns a short description for the start-up log line."""
    global _qos_fd
    if _qos_fd is not None:
        return "CPU latency 0 µs"
    try:
        fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
    except OSError as exc:
        return f"no CPU latency request ({exc.strerror})"
    try:
        os.write(fd, (0).to_bytes(4, "little", signed=True))
    except OSError as exc:
        os.close(fd)
        return f"no CPU latency request ({exc.strerror})"
    _qos_fd = fd
    return "CPU latency 0 µs"


def freeze_startup_objects() -> None:
    """Before a process's loop: collect, then move every object made during start-up (modules,
    parsers, compiled code: most of the heap) out of the cyclic collector's reach, so that its
    periodic full collections scan only what the loop allocates. A full collection over the
    whole start-up heap otherwise pauses a 250 Hz loop for milliseconds."""
    gc.collect()
    gc.freeze()
