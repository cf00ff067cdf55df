"""Synthesise a depth scan of a torus, fit it with no hand-given start, print the table.

Run: python examples/fit_depth_scan.py [--seed N] [--model circular|elliptical]
"""

import argparse
import logging

import numpy as np

import data_synth
import torusfit


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    parser.add_argument("--model", default="circular", choices=["circular", "elliptical"])
    args = parser.parse_args(argv)
    # Say when torusfit compiles its programs (the first run, or a new scan
    # size: up to a minute; later runs read them from disk).
    logging.basicConfig(format="%(message)s")
    logging.getLogger("torusfit").setLevel(logging.INFO)

    # An 80x60 depth image of a random torus 2.5-5 m away, 1 mm Gaussian noise.
    scan = data_synth.synth("random", seed=args.seed)
    print(scan.meta.get("description", "random scan") if hasattr(scan, "meta") else "random scan")
    print(f"{int(np.isfinite(scan.depth).sum())} pixels with a return")

    result = torusfit.fit_scan(scan, model=args.model)
    result.summary()

    print("errors against the truth:")
    print("  " + data_synth.format_errors(data_synth.errors(result.torus, scan.truth)))


if __name__ == "__main__":
    main()
