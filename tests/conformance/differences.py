"""Where our vehicle (`sitl run`) differs from ArduCopter SITL, by check name (the test function without
``test_``), with the reason. For "ours" each check named here is expected to fail (xfail strict: when it starts
passing it must leave this list). On ArduCopter every check must pass: a check that fails there is a wrong check.

The list is re-measured with `python -m tests.conformance.table` (docs/conformance.md).
"""

DELIBERATE: dict[str, str] = {
    # Not a choice but a fidelity gap left open (measured 2026-12-16; the defect, a vehicle that never yaws
    # and flies M1 backwards, is fixed: heading_guided passes and mid-leg ours faces the next waypoint).
    "auto_mission_heading": "at each AUTO corner ours slows to about 2 m/s and its nose follows the velocity target "
                            "round the corner, so it faces the new leg 3-4 s after the corner; ArduCopter's S-curve "
                            "path starts the turn before the corner and faces the new leg 0.5-0.8 s after it. "
                            "Mid-leg both face the next waypoint (ours within about 7 deg, ArduCopter 1-2 deg)",
}
