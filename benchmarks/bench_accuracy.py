"""Accuracy sweep of ``torusfit.intersect`` against the 50-digit mpmath reference.

The same cases, reference and metrics as ``tests/test_accuracy.py`` (see its docstring
for the definitions and bars), over thousands of rays per category, printed as a
markdown table per dtype.  The reference costs a few ms per ray on one core::

    python benchmarks/bench_accuracy.py                 # 2000 rays per category
    python benchmarks/bench_accuracy.py --n 500 --categories near_tangent segments
    python benchmarks/bench_accuracy.py --save-failures /tmp/acc   # .npz of failing rays
    python benchmarks/bench_accuracy.py --derivatives --n 200       # jacfwd against differences
    python benchmarks/bench_accuracy.py --stress thin --n 500       # every category on thin tori

``--stress`` lays one of issue 2's categories over all the others (every section
elliptical, thin tori, far origins, far from the world origin, unnormalised
directions; ``tests/cases.py``'s ``STRESSES``) where the category leaves that choice open.

``--derivatives`` checks instead, in float64, ``jax.jacfwd`` of each hit's ``t``,
``point`` and ``normal`` with respect to every torus field, the origin and the
direction against central differences (Richardson-extrapolated twice, as
``tests/test_gradients.py`` does, at whichever of three steps agrees best: 3%, 0.4%
and 0.05% of the tube's smaller radius, each cut to an eighth of the ray's reference
margin, so that no step changes which root comes first), on the categories'
non-grazing hits (``cos(incidence) > 0.2``; not at a spindle torus's apex; on segments
0.2 rad or more from the cuts). The bar (issue 2, section 5) is ``1e-8`` relative
plus the differences' own rounding floor.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import cases  # noqa: E402
import reference  # noqa: E402

BARS = {
    "float32": dict(fwd_p99=5e-7, dist_max=2e-6, nrm_p99=5e-6),
    "float64": dict(fwd_p99=1e-14, dist_max=2e-13, nrm_p99=None),
}
TANGENCY_FACTOR = 12.0


def _fmt(x, bar=None):
    if not np.isfinite(x):
        return "—" if np.isnan(x) else "inf"
    s = f"{x:.1e}"
    if bar is not None and x > bar:
        s = f"**{s}** ✗"
    return s


FIELDS = ("center", "axis", "R", "r1", "r2", "origins", "directions")
GRAZING_COS = 0.2
CUT_CLEARANCE = 0.2  # radians from a segment's cut
STEPS = (1.0, 1 / 8, 1 / 64)  # of the base step (see derivative_sweep)


def _outputs(fields, segment):
    """``[t, point, normal]`` (7 per ray) of the rays against their tori."""
    import jax.numpy as jnp

    import torusfit

    C, A, R, r1, r2, o, d = fields
    h = torusfit.intersect(torusfit.Torus(C, A, R, r1, r2, **segment), o, d)
    return jnp.concatenate([h.t[..., None], h.point, h.normal], axis=-1)


def _fields(case, idx=slice(None)):
    """The rays ``idx`` of ``case`` as float64 JAX arrays: the torus's and rays'
    fields (in :data:`FIELDS`' order) and the segment's keywords (``{}`` for full tori)."""
    import jax.numpy as jnp

    fields = tuple(jnp.asarray(case[k][idx], jnp.float64) for k in ("center", "axis", "R", "r1", "r2",
                                                                     "origins", "directions"))
    segment = {}
    if case.get("sweep") is not None:
        segment = dict(ref_dir=jnp.asarray(case["ref_dir"][idx]), sweep=jnp.asarray(case["sweep"][idx]))
    return fields, segment


def _differences(fields, segment, i, steps):
    """Central differences of the 7 outputs of every ray with respect to each
    component of field ``i``, ``steps`` per ray, Richardson-extrapolated twice
    (error O(h^6)); ``(N, 7, components)``."""
    import jax.numpy as jnp

    base = [np.asarray(x, np.float64) for x in fields]
    comps = 1 if base[i].ndim == 1 else base[i].shape[1]
    cols = []
    for j in range(comps):
        def at(step):
            p = [x.copy() for x in base]
            if p[i].ndim == 1:
                p[i] = p[i] + step
            else:
                p[i][:, j] += step
            return np.asarray(_outputs(tuple(jnp.asarray(x) for x in p), segment))

        with np.errstate(invalid="ignore"):  # a step across a miss: inf - inf, not used
            d = [(at(steps / 2**n) - at(-steps / 2**n)) / (2 * steps / 2**n)[:, None] for n in range(3)]
            r1 = [(4 * d[n + 1] - d[n]) / 3 for n in range(2)]
            cols.append((16 * r1[1] - r1[0]) / 15)
    return np.stack(cols, -1)


def _checked_hits(case, n):
    """Indices of at most ``n`` hits of ``case`` whose derivatives the
    differences can check: not grazing (``cos(incidence) > GRAZING_COS``), not
    at a spindle torus's apex (a parallel curvature radius below a tenth of the
    tube's, where the normal is undefined, as the accuracy metric has it), on
    segments ``CUT_CLEARANCE`` from the cuts; and the reference margins (how
    far each ray is from a change of its first root) of those."""
    fields, segment = _fields(case)
    out = np.asarray(_outputs(fields, segment))
    d = np.asarray(case["directions"])
    cos = np.abs(np.sum(out[:, 4:] * d, -1)) / np.linalg.norm(d, axis=-1)
    A = np.asarray(case["axis"]) / np.linalg.norm(case["axis"], axis=-1, keepdims=True)
    rel = out[:, 1:4] - np.asarray(case["center"])
    rad = rel - np.sum(rel * A, -1, keepdims=True) * A
    rho = np.linalg.norm(rad, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        curvature_radius = rho / np.abs(np.sum(out[:, 4:] * rad, -1) / rho)
        keep = np.isfinite(out[:, 0]) & (cos > GRAZING_COS)
        keep &= ~(curvature_radius < np.minimum(case["r1"], case["r2"]) / 10)
        if segment:
            e1 = np.asarray(case["ref_dir"]) - np.sum(case["ref_dir"] * A, -1, keepdims=True) * A
            e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
            phi = np.mod(np.arctan2(np.sum(rad * np.cross(A, e1), -1), np.sum(rad * e1, -1)), 2 * np.pi)
            keep &= np.minimum(phi, case["sweep"] - phi) > CUT_CLEARANCE
    idx = np.flatnonzero(keep)[:n]
    sub = {k: (v[idx] if isinstance(v, np.ndarray) else v) for k, v in case.items()}
    margins = np.array([r.margin for r in reference.reference_batch(sub)])
    return idx, margins


def _stress_note(args) -> str:
    return f", stress {args.stress} ({cases.STRESSES[args.stress]})" if args.stress else ""


def derivative_sweep(args):
    """``--derivatives``: jacfwd against central differences (see the module docstring)."""
    eps = float(np.finfo(np.float64).eps)
    print(f"torusfit.intersect derivatives (float64): up to {args.n} checkable hits/category, "
          f"seed {args.seed}{_stress_note(args)}; error = max |jacfwd - differences| over t, point and normal, "
          f"relative to the largest of those differences (or, for a field the hit barely "
          f"depends on, to the hit's sensitivity to a unit length); per ray and field the "
          f"step of least error; bar 1e-8 + the differences' rounding floor\n")
    print("| category | hits checked | over the bar | median error | worst error | its field |")
    print("|---|---|---|---|---|---|")
    for cat in args.categories:
        case = cases.generate(cat, 4 * args.n, args.seed, args.stress)
        idx, margin = _checked_hits(case, args.n)
        if idx.size == 0:
            print(f"| {cat} | 0 | | | | |", flush=True)
            continue
        sel, seg = _fields(case, idx)
        J = jax.vmap(jax.jacfwd(_outputs))(sel, seg)
        out = np.asarray(_outputs(sel, seg))
        scale = np.minimum(np.asarray(sel[3]), np.asarray(sel[4]))
        big = np.maximum(np.abs(out).max(-1), np.abs(np.asarray(sel[5])).max(-1))
        # How far the surface moves against the ray per unit step of a field:
        # 1 for lengths, the hit's distance from the centre (plus the size) for
        # the axis, t for the direction. Base steps keep that movement within
        # 3% of the tube and an eighth of the margin.
        reach = np.linalg.norm(out[:, 1:4] - np.asarray(sel[0]), axis=-1) + np.asarray(sel[2]) + scale
        moves = {"axis": reach, "directions": np.maximum(1.0, out[:, 0])}
        fds = {}
        for i, name in enumerate(FIELDS):
            base = np.minimum(3e-2 * scale, margin / 8) / moves.get(name, 1.0)
            fds[name] = [(f * base, _differences(sel, seg, i, f * base)) for f in STEPS]
        # The hit's sensitivity to a unit length (the lengths' largest difference).
        unit = np.max([np.abs(fd).max((1, 2)) for name in ("center", "R", "r1", "r2", "origins")
                       for _, fd in fds[name][:1]], axis=0)
        err_at = np.full((idx.size, len(FIELDS)), np.nan)
        ratio_at = np.full((idx.size, len(FIELDS)), np.nan)
        for i, name in enumerate(FIELDS):
            Ji = np.asarray(J[i]).reshape(idx.size, 7, -1)
            for h, fd in fds[name]:
                with np.errstate(invalid="ignore", divide="ignore"):
                    err = np.abs(Ji - fd).max((1, 2)) / np.maximum(np.abs(fd).max((1, 2)),
                                                                    unit * moves.get(name, 1.0))
                    ratio = err / (1e-8 + eps * big / (h * scale))
                better = np.isfinite(err) & ~(err >= err_at[:, i])  # the step of least error
                ratio_at[:, i] = np.where(better, ratio, ratio_at[:, i])
                err_at[:, i] = np.where(better, err, err_at[:, i])
        worst = np.nanmax(err_at, axis=0)
        i = int(np.nanargmax(worst))
        over = int(np.sum(np.any(ratio_at > 1, axis=1) | np.any(np.isnan(err_at), axis=1)))
        print(f"| {cat} | {idx.size} | {over} | {np.nanmedian(err_at):.1e} | {worst[i]:.1e} | "
              f"{FIELDS[i]} |", flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=2000, help="rays per category")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--categories", nargs="*", default=list(cases.CATEGORIES))
    ap.add_argument("--dtypes", nargs="*", default=["float32", "float64"])
    ap.add_argument("--stress", choices=sorted(cases.STRESSES), default=None,
                    help="lay another category over each: " + "; ".join(f"{k}: {v}" for k, v in cases.STRESSES.items()))
    ap.add_argument("--save-failures", metavar="PREFIX", default=None,
                    help="write PREFIX_<category>_<dtype>.npz with the failing rays")
    ap.add_argument("--derivatives", action="store_true",
                    help="check jacfwd against central differences instead (float64; see above)")
    args = ap.parse_args(argv)
    if args.derivatives:
        derivative_sweep(args)
        return

    print(f"torusfit.intersect accuracy: {args.n} rays/category, seed {args.seed}{_stress_note(args)}, "
          f"ambiguous = margin < {TANGENCY_FACTOR:g} eps L\n")
    for dtype in args.dtypes:
        eps = float(np.finfo(dtype).eps)
        bars = BARS[dtype]
        print(f"### {dtype} (bars: fwd p99 <= {bars['fwd_p99']:.0e}, dist max <= {bars['dist_max']:.0e}"
              + (f", nrm p99 <= {bars['nrm_p99']:.0e}" if bars["nrm_p99"] else ", nrm reported") + ")\n")
        print("| category | rays | ref hits | ambiguous | apex | decision err | wrong root | fwd p99 | fwd max "
              "| dist p99 | dist max | nrm p99 | nrm max | ref s |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for cat in args.categories:
            case = cases.round_case(cases.generate(cat, args.n, args.seed, args.stress), dtype)
            t, hit, normal = cases.run_intersect(case, dtype)
            t0 = time.perf_counter()
            refs = reference.reference_batch(case)
            t_ref = time.perf_counter() - t0
            sc = reference.score(refs, t, hit, normal, eps, TANGENCY_FACTOR)
            s = reference.summarize(sc)
            de = s["decision_errors"]
            wr = s["wrong_roots"]
            print(f"| {cat} | {s['n']} | {s['ref_hits']} | {s['ambiguous']} | {s['singular']} | "
                  f"{f'**{de}** ✗' if de else 0} | {f'**{wr}** ✗' if wr else 0} | "
                  f"{_fmt(s['fwd_p99'], bars['fwd_p99'])} | {_fmt(s['fwd_max'])} | "
                  f"{_fmt(s['dist_p99'])} | {_fmt(s['dist_max'], bars['dist_max'])} | "
                  f"{_fmt(s['nrm_p99'], bars['nrm_p99'])} | {_fmt(s['nrm_max'])} | {t_ref:.1f} |",
                  flush=True)
            if args.save_failures:
                bad = sc["decision_error"] | sc["wrong_root"]
                with np.errstate(invalid="ignore"):
                    bad |= sc["dist"] > bars["dist_max"]
                    bad |= sc["fwd"] > bars["fwd_p99"]
                    if bars["nrm_p99"]:
                        bad |= sc["nrm"] > bars["nrm_p99"]
                idx = np.flatnonzero(bad)[:200]
                if idx.size:
                    data = {k: v[idx] for k, v in case.items() if isinstance(v, np.ndarray)}
                    data.update(index=idx, lib_t=t[idx], lib_hit=hit[idx], lib_normal=normal[idx],
                                ref_t=np.array([refs[i].t for i in idx]),
                                ref_hit=np.array([refs[i].hit for i in idx]),
                                ref_margin_over_L=sc["margin_rel"][idx],
                                fwd=sc["fwd"][idx], dist=sc["dist"][idx], nrm=sc["nrm"][idx])
                    np.savez(f"{args.save_failures}_{cat}_{dtype}.npz", **data)
        print()


if __name__ == "__main__":
    main()
