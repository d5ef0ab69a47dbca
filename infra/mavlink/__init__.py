"""The one MAVLink layer that the simulated vehicle (``sitl``) and the companion share.

- :mod:`~infra.mavlink.dialect`: the ``hybrid_uav`` dialect (ardupilotmega plus HYBRID_BATTERY_SETPOINT), generated
  on first use and cached;
- :mod:`~infra.mavlink.signing`: MAVLink 2 signing with the C library's accept order, key files;
- :mod:`~infra.mavlink.frames`: MAV_FRAME numbers, the type mask, home and the NED ↔ global conversion;
- :mod:`~infra.mavlink.commands`: MAV_CMD / MAV_RESULT numbers and ArduCopter's mode numbers;
- :mod:`~infra.mavlink.mission`: mission items (local and on the wire) and missions from waypoints.

Nothing here knows the aircraft or the vehicle's internals; importing a module opens nothing.
"""
