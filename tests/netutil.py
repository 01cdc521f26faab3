"""Shared by the tests that start processes on real sockets."""

from sitl_plant.flight import free_udp_ports

__all__ = ["free_udp_ports"]
