"""The companion's MAVLink edge: the link (asyncio transports + pymavlink's codec), typed telemetry decoded
once at the edge, the autopilot flavours (ArduPilot, PX4) and MAVLink 2 signing keys.

Nothing here imports `sitl`: the companion runs on the vehicle without the simulator.
"""
