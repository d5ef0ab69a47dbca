"""The companion computer's decisions for a hybrid (engine-generator + battery) multirotor: how to split the load
between generator and battery, and how to fly the path, with the benchmark that measures both.

Its place in the flow (docs/design.md): the plant parameters come from ``sitl.model`` (a preset, a TOML file, or
what ``logtools identify`` fitted), and the companion turns them into a policy.

- In process, pure decisions over ``sitl.model``: :mod:`companion.design` and :mod:`companion.preview` (the lateral
  LQR and its wind preview), :mod:`companion.lateral` (the lateral laws), :mod:`companion.dispatch` (the online
  battery-dispatch policies), :mod:`companion.optimal` and :mod:`companion.thesis_repro` (the clairvoyant bounds and
  the thesis's plans), :mod:`companion.energy_space`, :mod:`companion.estimator` (the online EKF).
- ``companion evaluate`` (:mod:`companion.evaluate`, :mod:`companion.results`): every policy flown on the in-process
  plant (``sitl.plant`` with ``sitl.autopilot`` as the baseline it is measured against), scored on corrected fuel.
- ``companion run`` (:mod:`companion.run_cli`, :mod:`companion.loop`): the same policy in real time against a
  vehicle (``sitl run`` or a real ArduPilot) over MAVLink 2, through the MAVLink layer the vehicle shares,
  :mod:`infra.mavlink`: :mod:`companion.link` (transport, commands, missions), :mod:`companion.telemetry` (the
  vehicle as the companion sees it), :mod:`companion.limits` (what may be asked of it),
  :mod:`companion.mission_plan` (the vehicle's mission as a reference) and :mod:`companion.summary` (what a flight
  reports). It never imports the simulated vehicle's internals.
- The live dashboard is :mod:`infra.dashboard` (:mod:`companion.dashboard`), the one ``logtools view`` replays with.
"""
