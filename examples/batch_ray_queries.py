"""Millions of exact ray-torus queries on the CPU, with the throughput printed.

Run: python examples/batch_ray_queries.py [--rays N]
"""

import argparse
import time

import numpy as np

import torusfit


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rays", type=int, default=2_000_000, help="number of rays (default 2M)")
    args = parser.parse_args(argv)

    # A tyre-like torus and a 45-degree camera 3 m away looking at it.
    torus = torusfit.Torus(center=[0.0, 0.0, 0.0], axis=[0.0, 0.3, 1.0], R=0.6, r1=0.2, r2=0.15)
    rng = np.random.default_rng(0)
    n = args.rays
    origins = np.tile(np.float32([0.5, -0.5, 3.0]), (n, 1))
    targets = rng.uniform(-0.9, 0.9, (n, 3)).astype(np.float32)
    directions = targets - origins

    torusfit.raycast(torus, origins[:65536], directions[:65536])  # compile once
    start = time.perf_counter()
    hits = torusfit.raycast(torus, origins, directions)
    seconds = time.perf_counter() - start

    print(f"{n:,} rays in {seconds:.3f} s: {n / seconds / 1e6:.1f} Mray/s (float32, CPU)")
    print(f"hit fraction {hits['hit'].mean():.3f}; mean depth {hits['t'][hits['hit']].mean():.4f}")
    # Every hit point is on the surface: check a few against the implicit equation.
    p = hits["point"][hits["hit"]][:5].astype(np.float64)
    a = np.asarray(torus.axis, np.float64)
    y = p @ a
    rho = np.linalg.norm(p - y[:, None] * a, axis=1)
    residual = (rho - 0.6) ** 2 / 0.2**2 + y**2 / 0.15**2 - 1
    print(f"implicit residual of the first hits: {np.abs(residual).max():.1e}")


if __name__ == "__main__":
    main()
