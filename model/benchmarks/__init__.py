"""Benchmarks of the model: scripts that print figures (run by hand, not in the test suite)."""
