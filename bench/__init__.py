"""Benchmarks (pytest-benchmark) and the ``qnav bench`` helpers."""
