"""Benchmarks that print tables (``particlepose bench``, ``bench-tracking``), the bounded load
test, and the rendered frames they and the demo send."""
