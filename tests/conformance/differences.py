"""Where our vehicle (`sitl run`) differs from ArduCopter SITL, by check name (the test function without
``test_``), with the reason. For "ours" each check named here is expected to fail (xfail strict: when it starts
passing it must leave this list). On ArduCopter every check must pass: a check that fails there is a wrong check.

The list is re-measured with `python -m tests.conformance.table` (docs/conformance.md).
"""

DELIBERATE: dict[str, str] = {
    # --- not a choice: defects being fixed (issue 15); each entry goes when its check passes on ours
    "modes_on_ground": "not deliberate, a defect being fixed: DO_SET_MODE ALT_HOLD (2) is answered DENIED; the wire "
                       "layer (sitl/mavlink_vehicle/commands.py) checks mode numbers against "
                       "infra.mavlink.commands.MODE_NAMES, which lacks ALT_HOLD 2 and POSHOLD 16, while sitl.vehicle "
                       "flies both (VEHICLE_MODES)",
    "modes_in_flight": "not deliberate, a defect being fixed: ALT_HOLD refused in flight too (same cause as "
                       "modes_on_ground)",
}
