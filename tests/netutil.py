"""Shared by the tests that start processes on real sockets: free ports, and processes
started in their own session with their output in a log file, killed as a group."""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path

from sitl_plant.flight import free_udp_ports

__all__ = ["free_udp_ports", "kill_groups", "start_logged"]


def start_logged(argv: list[str], log: Path, env: dict[str, str] | None = None
                 ) -> subprocess.Popen:
    """``argv`` in a new session (its own process group), stdout and stderr to ``log``."""
    fh = open(log, "w")  # noqa: SIM115 - the child holds it; closed when it exits
    try:
        return subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True, env=env)
    finally:
        fh.close()  # the child has its own copy of the descriptor


def kill_groups(*procs: subprocess.Popen | None) -> None:
    """SIGKILL the process group of each process still running, and reap it."""
    for p in procs:
        if p is None:
            continue
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        p.wait()
