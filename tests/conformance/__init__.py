"""The conformance suite of issue 15: one client-side suite, run against real ArduCopter SITL (the oracle) and `sitl run`."""
