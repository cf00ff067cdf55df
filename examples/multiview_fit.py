"""Fit one torus seen by several depth cameras at once, and compare with the truth.

data_synth's multi-view scenes place ``V`` cameras around the torus's axis
(same distance, elevation and intrinsics, about ``360 / V`` degrees apart).
Their depth images stack as ``(V, H, W)`` and their rays as ``(V, H, W, 3)``;
``torusfit.fit`` takes them as they are and fits one torus to all views, in
one world frame.

Run: python examples/multiview_fit.py [--seed N] [--views V]
"""

import argparse

import numpy as np

import data_synth
import torusfit


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    parser.add_argument("--views", type=int, default=3, help="number of cameras (default 3)")
    args = parser.parse_args(argv)

    # An elliptical-section torus, 1 mm Gaussian noise; 96 x 72 pixels per view
    # (the preset's field of view) keeps the example quick.
    scan = data_synth.synth("elliptical", seed=args.seed, views=args.views, resolution=(96, 72))
    truth = scan.truth
    print(f"{scan.meta['description']}, {args.views} views")
    print(f"truth: R {float(truth.R):.4f} m, r1 {float(truth.r1):.4f} m (radial), "
          f"r2 {float(truth.r2):.4f} m (axial)")
    eyes = np.asarray(scan.camera.translation)
    for v in range(scan.num_views):
        print(f"  view {v}: camera at ({', '.join(f'{x:+.2f}' for x in eyes[v])}) m, "
              f"{int(np.isfinite(scan.depth[v]).sum())} pixels with a return")

    o, d = scan.rays()  # (V, H, W, 3) each
    print(f"fitting depth {scan.depth.shape} with rays {o.shape}")
    result = torusfit.fit(o, d, scan.depth, model="elliptical")
    result.summary()

    print("errors against the truth:")
    print("  " + data_synth.format_errors(data_synth.errors(result.torus, scan.truth)))
    inliers = np.asarray(result.inliers)  # (V, H, W), like the depth
    for v in range(scan.num_views):
        n = int(np.isfinite(scan.depth[v]).sum())
        print(f"  view {v}: {int(inliers[v].sum())} inliers of {n} returns")


if __name__ == "__main__":
    main()
