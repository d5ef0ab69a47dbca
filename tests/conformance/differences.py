"""Where our vehicle (`sitl run`) differs from ArduCopter SITL, by check name (the test function without
``test_``), with the reason. For "ours" each check named here is expected to fail (xfail strict: when it starts
passing it must leave this list). On ArduCopter every check must pass: a check that fails there is a wrong check.

The list is re-measured with `python -m tests.conformance.table` (docs/conformance.md).
"""

DELIBERATE: dict[str, str] = {
    # --- not a choice: defects being fixed (issue 15); each entry goes when its check passes on ours
    "modes_on_ground": "ALT_HOLD is refused (fix in progress)",
    "modes_in_flight": "ALT_HOLD is refused (fix in progress)",
}
