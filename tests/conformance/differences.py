"""Where our vehicle (`sitl run`) differs from ArduCopter SITL, by check name (the test function without
``test_``), with the reason. For "ours" each check named here is expected to fail (xfail strict: when it starts
passing it must leave this list). On ArduCopter every check must pass: a check that fails there is a wrong check.

The list is re-measured with `python -m tests.conformance.table` (docs/conformance.md).
"""

DELIBERATE: dict[str, str] = {
}
