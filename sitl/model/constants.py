"""Physical constants used across the model, each defined once."""

#: Standard gravity, m/s^2 (CGPM 1901; ISO 80000-3).
GRAVITY_M_S2 = 9.80665
