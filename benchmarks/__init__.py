"""Performance benchmarks (speed and memory, measured side by side), run by hand from the repository root:
``python -m benchmarks.<name>``.

Results go to ``benchmarks/results/``. Studies are in ``studies/``, stress and mutation tools in ``tools/``.
"""
