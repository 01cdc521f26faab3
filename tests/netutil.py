"""Shared by the tests that start processes on real sockets."""

import socket


def free_udp_ports(n: int) -> list[int]:
    """n distinct UDP ports that were free a moment ago (all bound at once, then released)."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()
