"""Adversarial accuracy of ``torusfit.intersect`` against the 50-digit mpmath reference.

Every category of ``tests/cases.py`` is run in float32 and float64, and the hardest
three under each of its stresses (another category laid over them).  The inputs are
rounded to the working dtype first, and the reference (``tests/reference.py``, which
does not use torusfit) is evaluated on exactly those rounded values.  With
``L = size + |d| t`` (``size = R + max(r1, r2)``) and ``eps`` the working dtype's
machine epsilon, the bars are:

* no wrong hit/miss decision, except for rays within ``12 eps L`` of an ambiguous
  configuration (a tangency before the first hit or a near-double first root, a cut
  edge of a segment, the ends of the ``t`` range: ``RefHit.margin``);
* no wrong root (the library hits, but not at the first root) for the same rays;
* forward error along the normal ``|dt| |d| cos(incidence) / L``, 99th percentile:
  5e-7 (float32), 1e-14 (float64);
* the hit point ``o + t d`` (``t`` as returned; the point is formed exactly, so that
  the rounding of forming it in float64 is not charged to the library) lies within
  2e-6 L (float32), 2e-13 L (float64) of the surface, on every ray both hit;
* normal angle error * min(r1, r2) / L, 99th percentile: 5e-6 (float32); float64 is
  reported only.  Hits near the apex where a spindle/horn torus meets its axis (parallel
  curvature radius < min(r1, r2)/10; the normal is undefined at the apex) are left out of
  this metric only (``apex=`` in the printout).

``pytest -s`` prints the per-category numbers.  Failing rays are saved to
``/tmp/torusfit_accuracy_<category>_<dtype>.npz``.  ``TORUSFIT_ACC_N`` overrides the
number of rays per category (default 150).
"""

from __future__ import annotations

import os

import numpy as np
import pytest

import cases
import reference

N_RAYS = int(os.environ.get("TORUSFIT_ACC_N", "150"))
SEED = 20240601
TANGENCY_FACTOR = 12.0

BARS = {
    "float32": dict(fwd_p99=5e-7, dist_max=2e-6, nrm_p99=5e-6),
    "float64": dict(fwd_p99=1e-14, dist_max=2e-13, nrm_p99=None),
}

_REF_CACHE: dict = {}


def _references(category, dtype, case):
    key = (category, dtype, N_RAYS, SEED)
    if key not in _REF_CACHE:
        _REF_CACHE[key] = reference.reference_batch(case)
    return _REF_CACHE[key]


def _fmt(x):
    return "nan" if not np.isfinite(x) else f"{x:.2e}"


def _save_failures(category, dtype, case, t, hit, normal, refs, sc, mask):
    idx = np.flatnonzero(mask)[:50]
    if idx.size == 0:
        return None
    path = f"/tmp/torusfit_accuracy_{category}_{dtype}.npz"
    data = {k: v[idx] for k, v in case.items() if isinstance(v, np.ndarray)}
    data.update(
        index=idx, dtype=np.array(dtype),
        lib_t=t[idx], lib_hit=hit[idx], lib_normal=normal[idx],
        ref_t=np.array([refs[i].t for i in idx]), ref_hit=np.array([refs[i].hit for i in idx]),
        ref_normal=np.array([refs[i].normal for i in idx]),
        ref_margin_over_L=np.array([refs[i].margin / refs[i].L for i in idx]),
        fwd=sc["fwd"][idx], dist=sc["dist"][idx], nrm=sc["nrm"][idx],
    )
    np.savez(path, **data)
    return path


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("category", cases.CATEGORIES)
def test_accuracy(category, dtype):
    case = cases.round_case(cases.generate(category, N_RAYS, SEED), dtype)
    _check(category, dtype, case, _references(category, dtype, case))


# The categories whose first root is hardest to isolate, a third of the rays
# each, under each stress (tests/cases.py's STRESSES): issue 2's categories
# combined, as users' rays combine them.
STRESSED = ("near_tangent", "along_tube", "parallel_axis")


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("stress", sorted(cases.STRESSES))
def test_accuracy_under_stress(stress, dtype):
    n = N_RAYS // len(STRESSED)
    parts = [cases.generate(cat, n, SEED, stress) for cat in STRESSED]
    case = {k: (np.concatenate([p[k] for p in parts]) if isinstance(v, np.ndarray) else v)
            for k, v in parts[0].items()}
    case = cases.round_case(case, dtype)
    _check(f"{stress} stress", dtype, case, reference.reference_batch(case))


def _check(category, dtype, case, refs):
    eps = float(np.finfo(dtype).eps)
    t, hit, normal = cases.run_intersect(case, dtype)
    sc = reference.score(refs, t, hit, normal, eps, TANGENCY_FACTOR)
    s = reference.summarize(sc)
    print(
        f"\n[{category:22s} {dtype}] n={s['n']} ref_hits={s['ref_hits']} lib_hits={s['lib_hits']} "
        f"ambiguous={s['ambiguous']} apex={s['singular']} decision_err={s['decision_errors']} "
        f"wrong_root={s['wrong_roots']} | fwd p99={_fmt(s['fwd_p99'])} max={_fmt(s['fwd_max'])} "
        f"| dist p99={_fmt(s['dist_p99'])} max={_fmt(s['dist_max'])} "
        f"| nrm p99={_fmt(s['nrm_p99'])} max={_fmt(s['nrm_max'])} "
            f"(ambiguous max={_fmt(s['nrm_ambiguous_max'])})"
    )
    bars = BARS[dtype]
    failures = []
    bad = sc["decision_error"] | sc["wrong_root"]
    if s["decision_errors"]:
        failures.append(f"{s['decision_errors']} wrong hit/miss decisions")
    if s["wrong_roots"]:
        failures.append(f"{s['wrong_roots']} hits at a wrong root")
    for name, key in (("fwd_p99", "fwd"), ("dist_max", "dist"), ("nrm_p99", "nrm")):
        bar = bars[name]
        if bar is None:
            continue
        val = s[name]
        # NaN means no ray both hit; a library NaN/inf on a hit shows up as inf here
        if np.isfinite(val) and val <= bar or np.isnan(val):
            continue
        failures.append(f"{name} = {_fmt(val)} > {bar:.0e}")
        with np.errstate(invalid="ignore"):
            bad |= ~(sc[key] <= bar) & ~np.isnan(sc[key])
    if failures:
        path = _save_failures(category.replace(" ", "_"), dtype, case, t, hit, normal, refs, sc, bad)
        pytest.fail(f"{category}/{dtype}: " + "; ".join(failures) + f" (cases saved to {path})")
