"""The plant's MAVLink side: streams, command dispatch and the `sitl-plant` process.

Everything here translates between MAVLink messages (pymavlink) and the transport-free
autopilot core (sitl_plant/autopilot); no flight logic lives here.
"""
