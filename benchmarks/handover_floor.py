#!/usr/bin/env python3
"""What a hand-over between two processes costs on this machine, with no MAVLink at all.

    .venv/bin/python benchmarks/handover_floor.py [--round-trips 20000]

A lockstep step hands over twice: the plant's tick to the companion, the companion's answer
back. This times the bare mechanism: two processes bouncing a 100-byte datagram over
loopback UDP (as sitl-plant and companion do), each blocking in ``recv`` until it arrives,
and for comparison an AF_UNIX datagram pair and a pair of pipes. Printed: the round trip's
p50/p90/p99, i.e. two hand-overs, first as an ordinary process sees them, then with the
CPU latency request held (PM QoS, ``mavlink_bridge.sched.hold_cpu_latency``), as the
lockstep plant and companion hold it: that second figure is the part of a lockstep step
that no change to the project's code can remove. (The request lasts while this process
lives, so the order is fixed; another process holding it makes both figures alike.)
"""

from __future__ import annotations

import argparse
import os
import socket
import time
from collections.abc import Callable

import numpy as np

PAYLOAD = b"x" * 100


def _pair(kind: str) -> tuple[Callable[[bytes], object], Callable[[], bytes],
                              Callable[[bytes], object], Callable[[], bytes], list]:
    """(send_a, recv_a, send_b, recv_b, things to close) for one kind of channel."""
    if kind == "udp":
        a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        a.bind(("127.0.0.1", 0))
        b.bind(("127.0.0.1", 0))
        a.connect(b.getsockname())
        b.connect(a.getsockname())
        return a.send, lambda: a.recv(2048), b.send, lambda: b.recv(2048), [a, b]
    if kind == "unix":
        a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        return a.send, lambda: a.recv(2048), b.send, lambda: b.recv(2048), [a, b]
    r1, w1 = os.pipe()
    r2, w2 = os.pipe()
    return (lambda d: os.write(w1, d), lambda: os.read(r2, 2048),
            lambda d: os.write(w2, d), lambda: os.read(r1, 2048), [r1, w1, r2, w2])


def round_trips(kind: str, n: int) -> np.ndarray:
    """``n`` round trips (s) between this process and a forked echo."""
    send_a, recv_a, send_b, recv_b, res = _pair(kind)
    pid = os.fork()
    if pid == 0:  # the echo: blocks in recv, sends back at once
        try:
            for _ in range(n):
                send_b(recv_b())
        finally:
            os._exit(0)
    rt = np.empty(n)
    try:
        for i in range(n):
            t0 = time.perf_counter()
            send_a(PAYLOAD)
            recv_a()
            rt[i] = time.perf_counter() - t0
    finally:
        os.waitpid(pid, 0)
        for r in res:
            if isinstance(r, int):
                os.close(r)
            else:
                r.close()
    return rt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--round-trips", type=int, default=20000)
    args = ap.parse_args()
    from mavlink_bridge.sched import hold_cpu_latency

    for held in (False, True):
        if held:
            what = hold_cpu_latency()
            if what != "CPU latency 0 µs":
                print(f"(not repeated with the CPU latency request: {what})")
                return
            print("with the CPU latency request held, as the lockstep processes hold it:")
        else:
            print("an ordinary process (no CPU latency request):")
        for kind, label in (("udp", "loopback UDP (the project's)"),
                            ("unix", "AF_UNIX datagram"), ("pipe", "two pipes")):
            us = round_trips(kind, args.round_trips)[100:] * 1e6  # (the first ones warm up)
            p50, p90, p99 = np.percentile(us, [50, 90, 99])
            print(f"  round trip, {label:28s}: p50 {p50:6.1f} µs  p90 {p90:6.1f}  "
                  f"p99 {p99:6.1f}  (one hand-over ≈ {p50 / 2:.0f} µs)")


if __name__ == "__main__":
    main()
