"""Benchmarks (run as scripts or modules; not part of the test suite)."""
