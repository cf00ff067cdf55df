"""Speed of ``torusfit.intersect`` / ``torusfit.raycast`` against trimesh+Embree and
a trivial XLA pass (issue 2, section 7). A script that prints, never a timed test::

    python benchmarks/bench_intersect.py --quick
    python benchmarks/bench_intersect.py                    # 1M and 4M rays, 100M streamed
    python benchmarks/bench_intersect.py --rays 1000000 --rays-stream 20000000

The code lives in ``torusfit._bench.intersect``; see ``--help``.
"""

from torusfit._bench.intersect import main

if __name__ == "__main__":
    raise SystemExit(main())
