"""The simulated hybrid hexacopter: what a real ArduCopter 4.6 with an engine-generator and a battery would be to
a ground station or a companion computer, in software.

The data flow, inside out:

- :mod:`sitl.model`: the physics (airframe, rotors, engine, generator, bus, battery, fuel, wind), pure functions;
- :mod:`sitl.plant`: that model integrated one control period at a time (:class:`sitl.plant.Plant`);
- :mod:`sitl.autopilot`: ArduCopter's position cascade on the plant's state, the baseline the companion's
  policies are measured against;
- :mod:`sitl.vehicle`: modes, arming, missions, parameters and the simulated clock around the plant and the
  autopilot; it knows no MAVLink;
- :mod:`sitl.mavlink_vehicle`: its MAVLink face (UDP outs, streams, commands, parameter and mission protocols,
  signing, real-time / fast / lockstep clocks), over the MAVLink layer it shares with the companion,
  :mod:`infra.mavlink`;
- :mod:`sitl.flightlog`: its DataFlash flight log, which ``logtools`` reads back (the byte table is
  :mod:`infra.dataflash`, shared with the reader).

``sitl run`` (:mod:`sitl.cli`) puts them together: a vehicle on the plant, served on ``--out`` ports, optionally
logging with ``--log``. Nothing outside ``sitl`` reaches past ``sitl.model``, ``sitl.plant`` and ``sitl.autopilot``
(docs/design.md); the companion talks to the vehicle over MAVLink only.
"""
