"""Experiment code that spans the whole pipeline (benchmarks, result pages); not part of any model package.

Found by ``nonrigid bench`` through the ``nonrigid.benchmarks`` entry points in ``pyproject.toml``.
"""
