"""The companion's MAVLink side: the link to the autopilot and the decisions about it.

* :mod:`~companion.mavlink.link` — :class:`CompanionLink`: heartbeat, stream requests,
  decoded samples (AttitudeSample / PositionSample / ImuSample), ACKs, heartbeat loss.
* :mod:`~companion.mavlink.profile` — :class:`AutopilotProfile` (the autopilot-specific part:
  modes, offboard entry, arming, thrust normalisation, setpoint encoders) and
  :class:`Px4Profile`.
* :mod:`~companion.mavlink.offboard` — the offboard state machine (pure).
* :mod:`~companion.mavlink.mission_client` — mission download (pure) and waypoint conversion.

``companion.control`` and ``companion.estimation`` never import this package (nor pymavlink).
Nothing is imported here, so importing a submodule loads only what it needs.
"""
