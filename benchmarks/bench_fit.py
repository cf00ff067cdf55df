"""Fitting benchmark (issue 4): success rates, errors and seconds per fit on
synthetic scan families from ``data_synth``. A script that prints, never a
timed test::

    python benchmarks/bench_fit.py --n 10

The code lives in ``torusfit._bench.fit``; see ``--help``.
"""

from torusfit._bench.fit import main

if __name__ == "__main__":
    raise SystemExit(main())
