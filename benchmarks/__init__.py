"""Benchmarks, run by hand from the repository root: ``python -m benchmarks.<name>``.

Results go to ``benchmarks/results/``.
"""
