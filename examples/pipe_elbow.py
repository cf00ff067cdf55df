"""Fit a 90-degree pipe elbow seen by a noisy depth camera, and say how well it went.

The ``pipe_elbow`` preset of data_synth: a quarter of a circular torus
(R 0.10-0.25 m, pipe radius 0.2-0.45 R) seen by a 160 x 120, 45-degree camera
0.8-1.5 m away, with Kinect-like depth noise, flying pixels at the edges,
0.5% outliers and 1% dropout. Only a quarter of the ring and one side of the
pipe are seen, so the ring's axis is the hard part: the automatic start can
settle on a wrong one. The script prints the errors against the truth and does
not pretend otherwise when they are large.

Run: python examples/pipe_elbow.py [--seed N] [--report elbow.png]
"""

import argparse
import math
import warnings

import numpy as np

import data_synth
import torusfit


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="scene and noise seed (default 0)")
    parser.add_argument("--report", metavar="PNG", help="also write a fit report (torusfit.report)")
    args = parser.parse_args(argv)

    scan = data_synth.synth("pipe_elbow", seed=args.seed)
    truth = scan.truth
    valid = np.isfinite(scan.depth)
    print(scan.meta["description"])
    print(f"truth: R {float(truth.R):.4f} m, pipe radius {float(truth.r1):.4f} m, "
          f"{math.degrees(float(truth.sweep)):.0f}-degree segment; "
          f"{int(valid.sum())} of {valid.size} pixels have a return")

    # The fit is of a full torus; a failed fit warns (FitWarning) and says why in
    # result.message, which the summary prints, so the warning itself is muted here.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", torusfit.FitWarning)
        result = torusfit.fit_scan(scan)
    result.summary()

    fitted = result.torus
    size = float(truth.R + truth.r1)
    cos = abs(float(np.dot(np.asarray(fitted.axis), np.asarray(truth.axis))))
    axis_deg = math.degrees(math.acos(min(1.0, cos)))
    inliers = np.asarray(result.inliers) & valid
    print("errors against the truth:")
    print(f"  centre {float(np.linalg.norm(fitted.center - truth.center)) / size:.2e} of the size, "
          f"axis {axis_deg:.2f} deg, R {float(fitted.R / truth.R) - 1:+.2%}, "
          f"pipe radius {float(fitted.r1 / truth.r1) - 1:+.2%}")
    print(f"inliers: {inliers.sum()} of {valid.sum()} returns ({inliers.sum() / valid.sum():.1%})")
    # A plain verdict, by the same yardstick for every seed (not a test: nothing fails here).
    good = axis_deg < 5 and abs(float(fitted.R / truth.R) - 1) < 0.05
    print(f"verdict: {'recovered' if good else 'NOT recovered'} (axis within 5 deg and R within 5%)"
          f"; the fit says converged={bool(result.converged)}")

    if args.report:
        from torusfit.report import save_report

        print(f"report: {save_report(args.report, scan, result)}")


if __name__ == "__main__":
    main()
