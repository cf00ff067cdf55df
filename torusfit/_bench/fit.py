"""Fitting benchmark (first part of issue 4's): success rates, median errors and
seconds per fit on synthetic scan families from data_synth.

Run: python benchmarks/bench_fit.py [--n 10]  (thin entry point over this module)

A scan succeeds when the centre error is < 1% of the size, the axis < 1 degree,
R < 2%, r1 and r2 < 3%. Not yet here: the Cramer-Rao and truth-started
comparisons, the scipy and CGAL peers, and the 640x480 timing.
"""

import argparse
import math
import time
import warnings

import numpy as np

import data_synth
import torusfit

FAMILIES = {
    # name: (preset, model, options)
    "random full circular (Gaussian 1 mm)": ("random", "circular", {}),
    "random full elliptical (Gaussian 1 mm)": ("random", "elliptical", {}),
    "o-ring (Kinect)": ("o_ring", "circular", {}),
    "tyre, elliptical section (Kinect)": ("tyre", "elliptical", {}),
    "pipe elbow segment (Kinect, outliers)": ("pipe_elbow", "circular", {}),
}


def errors(fitted, truth):
    size = float(truth.R + max(truth.r1, truth.r2))
    cos = abs(float(np.dot(np.asarray(fitted.axis), np.asarray(truth.axis))))
    return dict(
        center=float(np.linalg.norm(np.asarray(fitted.center) - np.asarray(truth.center))) / size,
        axis=math.degrees(math.acos(min(1.0, cos))),
        R=abs(float(fitted.R / truth.R) - 1),
        r1=abs(float(fitted.r1 / truth.r1) - 1),
        r2=abs(float(fitted.r2 / truth.r2) - 1),
    )


def success(e):
    return e["center"] < 0.01 and e["axis"] < 1 and e["R"] < 0.02 and e["r1"] < 0.03 and e["r2"] < 0.03


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=10, help="scans per family")
    parser.add_argument("--only", default=None, help="run only families whose name contains this")
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore", torusfit.FitWarning)
    print("| family | scans | success | converged | median centre/size | median axis deg | "
          "median R | median r1 | median s/fit (warm) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, (preset, model, opts) in FAMILIES.items():
        if args.only and args.only not in name:
            continue
        rows, secs, conv = [], [], []
        seed = 0
        while len(rows) < args.n and seed < 50 * args.n:
            scan = data_synth.synth(preset, seed=seed, **opts)
            seed += 1
            truth = scan.truth
            elliptical_truth = abs(float(truth.r1 - truth.r2)) > 1e-9
            if preset == "random" and (truth.is_segment or elliptical_truth != (model == "elliptical")):
                continue
            torusfit.fit_scan(scan, model=model) if not rows else None  # compile outside timing
            t0 = time.perf_counter()
            res = torusfit.fit_scan(scan, model=model)
            secs.append(time.perf_counter() - t0)
            rows.append(errors(res.torus, truth))
            conv.append(bool(res.converged))
        ok = [success(e) for e in rows]
        med = {k: float(np.median([e[k] for e in rows])) for k in rows[0]}
        print(f"| {name} | {len(rows)} | {np.mean(ok):.0%} | {np.mean(conv):.0%} | {med['center']:.2e} | "
              f"{med['axis']:.3f} | {med['R']:.2e} | {med['r1']:.2e} | {np.median(secs):.2f} |",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
