"""Accuracy sweep of ``torusfit.intersect`` against the 50-digit mpmath reference.

The same cases, reference and metrics as ``tests/test_accuracy.py`` (see its docstring
for the definitions and bars), over thousands of rays per category, printed as a
markdown table per dtype.  The reference costs a few ms per ray on one core::

    python benchmarks/bench_accuracy.py                 # 2000 rays per category
    python benchmarks/bench_accuracy.py --n 500 --categories near_tangent segments
    python benchmarks/bench_accuracy.py --save-failures /tmp/acc   # .npz of failing rays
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


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=2000, help="rays per category")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--categories", nargs="*", default=list(cases.CATEGORIES))
    ap.add_argument("--dtypes", nargs="*", default=["float32", "float64"])
    ap.add_argument("--save-failures", metavar="PREFIX", default=None,
                    help="write PREFIX_<category>_<dtype>.npz with the failing rays")
    args = ap.parse_args(argv)

    print(f"torusfit.intersect accuracy: {args.n} rays/category, seed {args.seed}, "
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
            case = cases.round_case(cases.generate(cat, args.n, args.seed), dtype)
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
