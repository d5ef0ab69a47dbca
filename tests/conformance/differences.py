"""Where our vehicle (`sitl run`) deliberately differs from ArduCopter SITL, by check name, with the reason a user
would accept. For "ours" each check named here is expected to fail (xfail strict: when it starts passing it must
leave this list). On ArduCopter every check must pass; a check that fails there is a wrong check.
"""

DELIBERATE: dict[str, str] = {
}
