"""Experiments: the twin run through the pipeline and scored against the truth.

- :mod:`experiments.run`: one scenario, simulate + process + score + report, as one unit
  (``lpguide run``);
- :mod:`experiments.demo`: the default scenario end to end with its summary (``lpguide demo``);
- :mod:`experiments.sweep`: many runs over axes of scenario keys, locally or on a Dask cluster
  (``lpguide sweep``);
- :mod:`experiments.bench`: the benchmark suite, each figure beside a baseline (``lpguide bench``).

This is the one package that imports both the twin (:mod:`sim`) and the pipeline
(:mod:`lpguide`); neither of them imports it, and it never imports the CLI (:mod:`lpguide_cli`),
which only parses arguments and calls in here (tests/test_layout.py checks the rules).
"""
