"""Studies and diagnostics, run by hand from the repository root: ``python -m studies.<name>``.

Each script produces the numbers of a page of ``docs/studies/``; results go to ``studies/results/``.
Performance benchmarks are in ``benchmarks/``, stress and mutation tools in ``tools/``.
"""
