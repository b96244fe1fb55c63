"""Benchmarks behind ``rtloop bench SUBJECT``: speed and jitter are measured here, never asserted in tests.

Every figure is a median over repeated rounds, and where there is a baseline it is measured in the same
run, so ratios stay meaningful on a shared, noisy machine.
"""
