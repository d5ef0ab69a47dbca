"""The MAVLink face of the simulated vehicle: system 1, component 1, speaking like ArduCopter SITL over UDP (held
to ArduCopter 4.7.0-dev SITL, issue 15; it reports itself as 4.6.2, whose parameter names it keeps).

- :mod:`~sitl.mavlink_vehicle.endpoint`: sockets, the clock (real time × speed, as fast as possible, lockstep),
  signing, receiving and dispatching; :class:`MavlinkVehicle` serves a :class:`sitl.vehicle.Vehicle`;
- :mod:`~sitl.mavlink_vehicle.streams`: the messages it sends (HEARTBEAT, ATTITUDE, GENERATOR_STATUS, ...) built from
  the vehicle's state, and their default rates in simulated time;
- :mod:`~sitl.mavlink_vehicle.commands`: COMMAND_LONG / COMMAND_INT, SET_MODE, the GUIDED setpoints and the battery
  setpoint;
- :mod:`~sitl.mavlink_vehicle.global_targets`: "fly here" latitude / longitude / altitude targets in the local frame;
- :mod:`~sitl.mavlink_vehicle.servers`: the parameter and mission protocols;
- :mod:`~sitl.mavlink_vehicle.fields`: integers and text as the wire holds them.

What both ends of a link share (the dialect, signing, frames and home, command numbers, mission items) is
:mod:`infra.mavlink`; the vehicle itself (modes, arming, missions) knows nothing of MAVLink.
"""

from sitl.mavlink_vehicle.endpoint import Clock, MavlinkVehicle, parse_out
from sitl.mavlink_vehicle.streams import DEFAULT_INTERVALS_S

__all__ = ["Clock", "DEFAULT_INTERVALS_S", "MavlinkVehicle", "parse_out"]
