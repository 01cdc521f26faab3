"""MAVLink links for the plant's PX4 emulation, the companion and the router.

Layers, as MAVSDK's Connection subclasses vs its message handling:
:mod:`~mavlink_bridge.urls` (endpoint URLs) → :mod:`~mavlink_bridge.transport` (bytes over
UDP/TCP/serial/memory) → :mod:`~mavlink_bridge.connection` (MAVLink framing and parsing with
pymavlink) → meaning (heartbeats, commands, missions: elsewhere). Nothing is imported here,
so ``import mavlink_bridge.urls`` does not load pymavlink.
"""
