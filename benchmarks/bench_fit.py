"""Fitting benchmark (issue 4): success rates, accuracy against the Cramer-Rao
bound and a truth-started fit, and seconds per fit on synthetic scan families
from ``data_synth``, with scipy and CGAL peers on the same scans and a
640 x 480 timing. A script that prints, never a timed test::

    python benchmarks/bench_fit.py              # 25 scans x 8 families (~26 min on 2 cores)
    python benchmarks/bench_fit.py --quick      # 3 scans per family, no 640 x 480 (~7 min)
    python benchmarks/bench_fit.py --only 640   # the 640 x 480 section alone

The code lives in ``torusfit._bench.fit``; see ``--help``.
"""

from torusfit._bench.fit import main

if __name__ == "__main__":
    raise SystemExit(main())
