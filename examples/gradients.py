"""Derivatives of ray-torus hits with respect to the torus, checked by finite differences.

``torusfit.intersect`` differentiates its roots by the implicit function
theorem (a ``custom_jvp``), so ``jax.jacfwd``, ``jax.grad`` and ``jax.jvp``
give exact derivatives of hit points, normals and depths with respect to the
torus's centre, axis and radii. This script compares them with float64 central
finite differences on the rays of a small camera and exits non-zero if any
relative error exceeds the bound.

Run: python examples/gradients.py [--bound 1e-6] [--step 1e-6]
"""

import jax

# float64 for the comparison; an example may switch it on, the library never does.
jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import torusfit  # noqa: E402

NAMES = ("cx", "cy", "cz", "ax", "ay", "az", "R", "r1", "r2")


def torus_of(p):
    """The torus of a parameter vector ``[cx, cy, cz, ax, ay, az, R, r1, r2]`` (axis unnormalised)."""
    return torusfit.Torus(p[:3], p[3:6], p[6], p[7], p[8])


def rel_err(got, want):
    """max |got - want| / max |want|: the error relative to the derivative's size."""
    return float(jnp.max(jnp.abs(got - want)) / jnp.maximum(jnp.max(jnp.abs(want)), 1e-300))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bound", type=float, default=1e-6, help="largest relative error allowed")
    parser.add_argument("--step", type=float, default=1e-6,
                        help="finite-difference step in m (the differences' error goes as its square)")
    args = parser.parse_args(argv)

    # An elliptical-section torus (r1 radial, r2 axial) with a tilted axis, so
    # every one of the nine parameters moves the hits.
    p0 = jnp.array([0.1, -0.2, 0.3, 0.3, 0.2, 1.0, 0.5, 0.15, 0.2])
    cam = torusfit.Camera.look_at([1.2, -1.6, 1.4], [0.1, -0.2, 0.3], [0.0, 0.0, 1.0],
                                  width=32, height=24, hfov=math.radians(50.0))
    o, d = (x.reshape(-1, 3) for x in cam.rays())

    # Keep rays that hit well away from grazing and away from the silhouette,
    # where a finite step could jump to another sheet of the surface.
    h = torusfit.intersect(torus_of(p0), o, d)
    cos = -jnp.sum(h.normal * d, -1) / jnp.linalg.norm(d, axis=-1)
    min_cos = 0.5
    keep = np.asarray(h.hit & (cos > min_cos))
    o, d = o[keep], d[keep]
    print(f"float64, {int(keep.sum())} of {keep.size} camera rays hit at least "
          f"{90 - math.degrees(math.acos(min_cos)):.0f} deg from grazing")

    @jax.jit
    def hits(p):
        hit = torusfit.intersect(torus_of(p), o, d)
        return hit.point, hit.normal, hit.t, hit.hit

    def point_normal(p):
        point, normal, _, _ = hits(p)
        return point, normal

    def mean_depth(p):
        return jnp.mean(hits(p)[2])

    # Exact derivatives, three ways.
    J_point, J_normal = jax.jacfwd(point_normal)(p0)  # (N, 3, 9) each
    g = jax.grad(mean_depth)(p0)  # (9,)
    v = jax.random.normal(jax.random.key(0), (9,))
    _, (jvp_point, jvp_normal) = jax.jvp(point_normal, (p0,), (v,))

    # Central differences, parameter by parameter.
    step = args.step
    still_hit = True

    def central(direction):
        nonlocal still_hit
        plus, minus = hits(p0 + step * direction), hits(p0 - step * direction)
        still_hit = still_hit and bool(jnp.all(plus[3]) and jnp.all(minus[3]))
        return [(a - b) / (2 * step) for a, b in zip(plus[:3], minus[:3])]

    rows, worst = [], 0.0
    print(f"\nmax relative error of the derivative, against central differences (step {step:g} m)")
    print(f"  {'parameter':<10}{'d point (jacfwd)':>18}{'d normal (jacfwd)':>19}"
          f"{'d mean depth (grad)':>21}")
    for k, name in enumerate(NAMES):
        fd_point, fd_normal, fd_t = central(jnp.eye(9)[k])
        errs = (rel_err(J_point[..., k], fd_point), rel_err(J_normal[..., k], fd_normal),
                rel_err(g[k], jnp.mean(fd_t)))
        rows.append(errs)
        worst = max(worst, *errs)
        print(f"  {name:<10}{errs[0]:>18.2e}{errs[1]:>19.2e}{errs[2]:>21.2e}")
    fd_point, fd_normal, _ = central(v)
    errs = (rel_err(jvp_point, fd_point), rel_err(jvp_normal, fd_normal))
    worst = max(worst, *errs)
    print(f"  {'jvp, random direction':<28}{errs[0]:.2e} (points), {errs[1]:.2e} (normals)")

    if not still_hit:
        print("a finite step lost a hit: the comparison is not valid", file=sys.stderr)
        return 1
    if worst > args.bound:
        print(f"FAILED: largest relative error {worst:.2e} exceeds {args.bound:g}", file=sys.stderr)
        return 1
    print(f"\nall derivatives agree with finite differences to {worst:.1e} (bound {args.bound:g})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
