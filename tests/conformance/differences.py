"""Where our vehicle (`sitl run`) differs from ArduCopter SITL, by check name (the test function without
``test_``), with the reason. For "ours" each check named here is expected to fail (xfail strict: when it starts
passing it must leave this list). On ArduCopter every check must pass: a check that fails there is a wrong check.

The list is re-measured with `python -m tests.conformance.table` (docs/conformance.md).
"""

DELIBERATE: dict[str, str] = {
    # empty: the last entry (auto_mission_heading, our nose turning 3-4 s after an AUTO corner) went when
    # sitl.autopilot's AUTO legs faced the waypoint and turned to the next leg before the corner (0.7-1.1 s after
    # it, ArduCopter 0.5-0.8 s)
}
