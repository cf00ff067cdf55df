"""Seeded adversarial ray-torus cases, one generator per named category.

``generate(category, n, seed)`` returns a dict of float64 numpy arrays, one torus
per ray (so the library is called with per-ray tori):

    center (n, 3), axis (n, 3), R (n,), r1 (n,), r2 (n,),
    ref_dir (n, 3) or None, sweep (n,) or None,
    origins (n, 3), directions (n, 3), t_min (float), t_max (float)

``round_case(case, dtype)`` rounds every array to ``dtype`` and returns them as
float64 again (exactly), which is what both the library (after casting back to
``dtype``) and the reference (``tests/reference.py``) see.

Sizes: ``R`` is log-uniform in [1e-2, 1e2]; axes are uniform on the sphere;
centres are random within a few ``R`` of the world origin (except the
``far_from_world_origin`` category).
"""

from __future__ import annotations

import math
import zlib

import numpy as np

CATEGORIES = (
    "camera",
    "near_tangent",
    "along_tube",
    "far_origin",
    "thin",
    "inside_tube",
    "parallel_axis",
    "equatorial",
    "elliptical",
    "far_from_world_origin",
    "unnormalised",
    "spindle_horn",
    "segments",
)


# ------------------------------------------------------------------------------------
# small helpers


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _rand_unit(rng, n):
    return _unit(rng.normal(size=(n, 3)))


def _frame(axis, rng):
    """Orthonormal e1, e2 perpendicular to the (unit) axes, with a random azimuth."""
    n = len(axis)
    w = rng.normal(size=(n, 3))
    e1 = _unit(w - np.sum(w * axis, -1, keepdims=True) * axis)
    e2 = np.cross(axis, e1)
    return e1, e2


def _loguniform(rng, lo, hi, n):
    return 10.0 ** rng.uniform(math.log10(lo), math.log10(hi), n)


# The tube's shape where a category leaves it open: r1 / R, the fraction of
# elliptical sections and their r2 / r1 (generate's stresses change these).
_SECTION_DEFAULTS = dict(ratio=(0.05, 0.8), elliptic=0.5, ell_range=(10**-0.3, 10**0.3))
_SECTION = dict(_SECTION_DEFAULTS)


class _Tori:
    """A batch of tori plus helpers to place points on / in them."""

    def __init__(self, rng, n, *, ratio=None, elliptic=None, ell_range=None,
                 center_scale=3.0, R=None, r1=None, r2=None, center=None):
        # The section's defaults: the category's own, else those a stress
        # sets (see generate), else these.
        ratio = _SECTION["ratio"] if ratio is None else ratio
        elliptic = _SECTION["elliptic"] if elliptic is None else elliptic
        ell_range = _SECTION["ell_range"] if ell_range is None else ell_range
        self.rng = rng
        self.n = n
        self.A = _rand_unit(rng, n)
        self.R = _loguniform(rng, 1e-2, 1e2, n) if R is None else np.asarray(R, float)
        if r1 is None:
            r1 = self.R * _loguniform(rng, ratio[0], ratio[1], n)
        self.r1 = np.asarray(r1, float)
        if r2 is None:
            ell = rng.random(n) < elliptic
            r2 = np.where(ell, self.r1 * _loguniform(rng, ell_range[0], ell_range[1], n), self.r1)
        self.r2 = np.asarray(r2, float)
        if center is None:
            center = rng.normal(size=(n, 3)) * (self.R * rng.uniform(0, center_scale, n))[:, None]
        self.C = np.asarray(center, float)
        self.e1, self.e2 = _frame(self.A, rng)
        self.size = self.R + np.maximum(self.r1, self.r2)

    def rhat(self, phi):
        return np.cos(phi)[:, None] * self.e1 + np.sin(phi)[:, None] * self.e2

    def ephi(self, phi):
        return -np.sin(phi)[:, None] * self.e1 + np.cos(phi)[:, None] * self.e2

    def surface(self, theta, phi, lam=1.0):
        """Point at tube angle theta, azimuth phi, scaled tube radius lam (1: surface) and the
        outward unit normal there."""
        rh = self.rhat(phi)
        rho = self.R + lam * self.r1 * np.cos(theta)
        y = lam * self.r2 * np.sin(theta)
        P = self.C + rho[:, None] * rh + y[:, None] * self.A
        nrm = _unit((np.cos(theta) / self.r1)[:, None] * rh + (np.sin(theta) / self.r2)[:, None] * self.A)
        return P, nrm

    def inside_point(self, lam_max=0.95):
        n = self.n
        theta = self.rng.uniform(0, 2 * np.pi, n)
        phi = self.rng.uniform(0, 2 * np.pi, n)
        lam = lam_max * np.sqrt(self.rng.random(n))
        return self.surface(theta, phi, lam)[0]

    def ball_point(self, scale=1.3):
        n = self.n
        w = _rand_unit(self.rng, n) * (self.rng.random(n) ** (1 / 3))[:, None]
        return self.C + w * (scale * self.size)[:, None]

    def target(self, p_tube=0.5):
        """Aim points: inside the tube with probability p_tube, else in the bounding ball."""
        sel = self.rng.random(self.n) < p_tube
        return np.where(sel[:, None], self.inside_point(), self.ball_point())

    def case(self, origins, directions, *, ref_dir=None, sweep=None):
        return dict(
            center=self.C, axis=self.A, R=self.R, r1=self.r1, r2=self.r2,
            ref_dir=None if ref_dir is None else np.asarray(ref_dir, float),
            sweep=None if sweep is None else np.asarray(sweep, float),
            origins=np.asarray(origins, float), directions=np.asarray(directions, float),
            t_min=0.0, t_max=math.inf,
        )


def _camera_rays(T: _Tori, rng, dist=(2.0, 5.0), group=10):
    """Pinhole rays from a camera dist sizes away looking at the centre; `group` rays share a
    camera (the tori are per ray, so a group's tori are made identical)."""
    n = T.n
    ng = -(-n // group)
    idx = np.repeat(np.arange(ng), group)[:n]
    for name in ("A", "R", "r1", "r2", "C", "e1", "e2", "size"):
        v = getattr(T, name)
        setattr(T, name, v[idx])
    D = rng.uniform(*dist, ng)[idx] * T.size
    w = _rand_unit(rng, ng)[idx]
    cam = T.C + D[:, None] * w
    fwd = -w
    up0 = _rand_unit(rng, ng)[idx]
    right = _unit(np.cross(fwd, up0))
    up = np.cross(right, fwd)
    half = np.arcsin(np.minimum(1.0, T.size / D)) * 0.85
    f = np.tan(half)
    x = rng.uniform(-1, 1, n) * f
    y = rng.uniform(-1, 1, n) * f
    d = _unit(fwd + x[:, None] * right + y[:, None] * up)
    return cam, d


def _aimed_rays(T: _Tori, rng, dist=(2.0, 5.0), p_tube=0.5):
    target = T.target(p_tube)
    D = rng.uniform(*dist, T.n) * T.size
    o = target + _rand_unit(rng, T.n) * D[:, None]
    return o, _unit(target - o)


# ------------------------------------------------------------------------------------
# categories


def _camera(rng, n):
    T = _Tori(rng, n)
    o, d = _camera_rays(T, rng)
    return T.case(o, d)


def _near_tangent(rng, n):
    T = _Tori(rng, n)
    kind = np.arange(n) % 4  # 0 outer equator, 1 inner equator, 2 top, 3 generic
    side = np.where((np.arange(n) // 4) % 2 == 0, 1.0, -1.0)  # + outside (near miss), - inside
    delta = _loguniform(rng, 1e-7, 1e-2, n) * T.size
    phi = rng.uniform(0, 2 * np.pi, n)
    theta = np.select([kind == 0, kind == 1, kind == 2], [0.0, np.pi, np.pi / 2],
                      rng.uniform(0, 2 * np.pi, n))
    top = rng.random(n) < 0.5
    theta = np.where((kind == 2) & ~top, -np.pi / 2, theta)  # top or bottom
    P, nrm = T.surface(theta, phi)
    rh, ep = T.rhat(phi), T.ephi(phi)
    beta = rng.uniform(-np.pi, np.pi, n)
    # outer equator: any direction in span(e_phi, A) (supporting plane)
    d_outer = np.cos(beta)[:, None] * ep + np.sin(beta)[:, None] * T.A
    # inner equator (saddle): directions where the line stays in the hole locally
    kphi = 1.0 / (T.R - T.r1)
    kmer = T.r1 / T.r2**2
    b0 = np.arctan(np.sqrt(2.0 * kphi / kmer))
    bi = rng.uniform(np.minimum(b0, np.pi / 2), np.pi / 2) * np.where(rng.random(n) < 0.5, 1, -1)
    d_inner = np.cos(bi)[:, None] * ep + np.sin(bi)[:, None] * T.A
    # top/bottom: any horizontal direction (supporting plane)
    d_top = np.cos(beta)[:, None] * rh + np.sin(beta)[:, None] * ep
    # generic: random tangent direction at a random point
    w = rng.normal(size=(n, 3))
    d_gen = _unit(w - np.sum(w * nrm, -1, keepdims=True) * nrm)
    d = np.select([kind[:, None] == 0, kind[:, None] == 1, kind[:, None] == 2],
                  [d_outer, d_inner, d_top], d_gen)
    d = _unit(d)
    through = P + (side * delta)[:, None] * nrm
    D = rng.uniform(2.0, 5.0, n) * T.size
    o = through - D[:, None] * d
    return T.case(o, d)


def _along_tube(rng, n):
    """Rays that run along a parallel circle of the tube, just inside or outside
    its wall (mostly inside): tangent to the surface along the circle's
    direction, so that the roots cluster. Grazing the top or bottom ridge from
    inside, the implicit function is quartic-flat over a long stretch of the
    ray, and its first root lies far from both ends of the monotone piece that
    holds it."""
    T = _Tori(rng, n, ratio=(0.01, 0.95))
    theta = np.where(rng.random(n) < 0.5, np.where(rng.random(n) < 0.5, 0.5, -0.5) * np.pi,
                     rng.uniform(0, 2 * np.pi, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    P, nrm = T.surface(theta, phi)
    side = np.where(rng.random(n) < 0.8, -1.0, 1.0)
    delta = _loguniform(rng, 1e-7, 1e-2, n) * T.size
    tilt = rng.normal(size=(n, 3)) * _loguniform(rng, 1e-7, 1e-1, n)[:, None]
    d = _unit(T.ephi(phi) + tilt)
    through = P + (side * delta)[:, None] * nrm
    D = rng.uniform(0.5, 5.0, n) * T.size
    return T.case(through - D[:, None] * d, d)


def _far_origin(rng, n):
    T = _Tori(rng, n)
    target = T.target(0.5)
    D = _loguniform(rng, 1e2, 1e4, n) * T.size
    o = T.C + _rand_unit(rng, n) * D[:, None]
    return T.case(o, _unit(target - o))


def _thin(rng, n):
    R = _loguniform(rng, 1e-2, 1e2, n)
    T = _Tori(rng, n, R=R, r1=1e-3 * R, elliptic=0.3)
    phi = rng.uniform(0, 2 * np.pi, n)
    core = T.C + T.R[:, None] * T.rhat(phi)
    target = core + _rand_unit(rng, n) * (rng.uniform(0, 3, n) * T.r1)[:, None]
    D = rng.uniform(2.0, 5.0, n) * T.size
    o = target + _rand_unit(rng, n) * D[:, None]
    return T.case(o, _unit(target - o))


def _inside_tube(rng, n):
    T = _Tori(rng, n)
    return T.case(T.inside_point(0.98), _rand_unit(rng, n))


def _parallel_axis(rng, n):
    spindle = rng.random(n) < 0.2
    R = _loguniform(rng, 1e-2, 1e2, n)
    r1 = np.where(spindle, R * rng.uniform(1.0, 2.0, n), R * _loguniform(rng, 0.05, 0.8, n))
    T = _Tori(rng, n, R=R, r1=r1)
    phi = rng.uniform(0, 2 * np.pi, n)
    mode = rng.integers(0, 4, n)
    dl = _loguniform(rng, 1e-7, 1e-2, n) * T.size * np.where(rng.random(n) < 0.5, 1, -1)
    rho = np.select(
        [mode == 0, mode == 1, mode == 2],
        [rng.uniform(0, 1.2, n) * T.size,  # anywhere
         T.R + T.r1 + dl,  # grazing the outer equator
         np.abs(T.R - T.r1 + dl)],  # grazing the inner equator (or near the axis: spindle)
        T.R + rng.uniform(-1, 1, n) * T.r1,  # through the tube
    )
    rho = np.where(rng.random(n) < 0.05, 0.0, rho)  # along the axis
    sgn = np.where(rng.random(n) < 0.5, 1.0, -1.0)
    D = rng.uniform(2.0, 5.0, n) * T.size
    o = T.C + rho[:, None] * T.rhat(phi) - (sgn * D)[:, None] * T.A
    return T.case(o, sgn[:, None] * T.A)


def _equatorial(rng, n):
    T = _Tori(rng, n)
    a = rng.uniform(0, 2 * np.pi, n)
    inner = rng.random(n) < 0.2
    D = np.where(inner, rng.uniform(0, 1.0, n), rng.uniform(1.5, 5.0, n)) * T.size
    o = T.C + D[:, None] * T.rhat(a)
    b = rng.uniform(0, 2 * np.pi, n)
    target = T.C + (rng.uniform(0, 1.2, n) * T.size)[:, None] * T.rhat(b)
    d = target - o
    bad = np.linalg.norm(d, axis=-1) < 1e-3 * T.size
    d[bad] = T.e1[bad]
    return T.case(o, _unit(d))


def _elliptical(rng, n):
    R = _loguniform(rng, 1e-2, 1e2, n)
    r1 = R * rng.uniform(0.05, 0.8, n)
    r2 = r1 * _loguniform(rng, 0.1, 10.0, n)
    T = _Tori(rng, n, R=R, r1=r1, r2=r2)
    half = n // 2
    o1, d1 = _aimed_rays(T, rng)
    T2 = _Tori(rng, n, R=R, r1=r1, r2=r2)
    o2, d2 = _camera_rays(T2, rng)
    sel = (np.arange(n) < half)[:, None]
    for name in ("A", "R", "r1", "r2", "C"):
        v1, v2 = getattr(T, name), getattr(T2, name)
        setattr(T, name, np.where(sel if v1.ndim == 2 else sel[:, 0], v1, v2))
    return T.case(np.where(sel, o1, o2), np.where(sel, d1, d2))


def _far_from_world_origin(rng, n):
    C = _rand_unit(rng, n) * rng.uniform(0.9e3, 1.1e3, n)[:, None]
    T = _Tori(rng, n, center=C)
    o1, d1 = _camera_rays(T, rng)
    o2, d2 = _aimed_rays(T, rng)
    sel = (np.arange(n) % 2 == 0)[:, None]
    return T.case(np.where(sel, o1, o2), np.where(sel, d1, d2))


def _unnormalised(rng, n):
    T = _Tori(rng, n)
    o1, d1 = _camera_rays(T, rng)
    o2, d2 = _aimed_rays(T, rng)
    sel = (np.arange(n) % 2 == 0)[:, None]
    d = np.where(sel, d1, d2) * _loguniform(rng, 1e-3, 1e3, n)[:, None]
    return T.case(np.where(sel, o1, o2), d)


def _spindle_horn(rng, n):
    R = _loguniform(rng, 1e-2, 1e2, n)
    horn = rng.random(n) < 0.2
    r1 = np.where(horn, R, R * rng.uniform(1.0, 3.0, n))
    T = _Tori(rng, n, R=R, r1=r1, elliptic=0.4)
    mode = np.arange(n) % 3
    o_cam, d_cam = _camera_rays(T, rng)
    # aimed near the axis (poles / dimples / centre)
    y = rng.uniform(-1.2, 1.2, n) * T.r2
    off = _rand_unit(rng, n) * (rng.uniform(0, 0.3, n) * T.R)[:, None]
    target = T.C + y[:, None] * T.A + off - np.sum(off * T.A, -1, keepdims=True) * T.A
    D = rng.uniform(2.0, 5.0, n) * T.size
    o_ax = target + _rand_unit(rng, n) * D[:, None]
    d_ax = _unit(target - o_ax)
    # origins inside the apple (rejection sampling in the bounding box)
    o_in = np.empty((n, 3))
    for i in range(n):
        while True:
            rho = rng.uniform(0, T.R[i] + T.r1[i])
            yy = rng.uniform(-T.r2[i], T.r2[i])
            if (rho - T.R[i]) ** 2 / T.r1[i] ** 2 + yy**2 / T.r2[i] ** 2 < 0.95:
                break
        ph = rng.uniform(0, 2 * np.pi)
        o_in[i] = T.C[i] + rho * (np.cos(ph) * T.e1[i] + np.sin(ph) * T.e2[i]) + yy * T.A[i]
    d_in = _rand_unit(rng, n)
    o = np.select([mode[:, None] == 0, mode[:, None] == 1], [o_cam, o_ax], o_in)
    d = np.select([mode[:, None] == 0, mode[:, None] == 1], [d_cam, d_ax], d_in)
    return T.case(o, d)


def _segments(rng, n):
    T = _Tori(rng, n)
    k = rng.integers(0, 3, n)
    sweep = np.select([k == 0, k == 1], [np.pi / 2, np.pi], rng.uniform(0.2, 2 * np.pi, n))
    # arbitrary, unnormalised ref_dir, not too close to the axis
    w = rng.normal(size=(n, 3))
    w = w - 0.9 * np.sum(w * T.A, -1, keepdims=True) * T.A
    ref = w * _loguniform(rng, 0.1, 10.0, n)[:, None]
    rp = _unit(ref - np.sum(ref * T.A, -1, keepdims=True) * T.A)
    # rebuild the frame so that e1 is the reference direction (angle 0)
    T.e1, T.e2 = rp, np.cross(T.A, rp)
    mode = np.arange(n) % 2
    o_cam, d_cam = _camera_rays(T, rng, group=1)
    # aimed at points near the cut edges (angle 0 or sweep), on or near the tube
    edge_phi = np.where(rng.random(n) < 0.5, 0.0, sweep)
    edge_phi = edge_phi + _loguniform(rng, 1e-8, 1e-1, n) * np.where(rng.random(n) < 0.5, 1, -1)
    theta = rng.uniform(0, 2 * np.pi, n)
    P, _ = T.surface(theta, edge_phi, rng.uniform(0.5, 1.05, n))
    D = rng.uniform(2.0, 5.0, n) * T.size
    o_edge = P + _rand_unit(rng, n) * D[:, None]
    d_edge = _unit(P - o_edge)
    sel = (mode == 0)[:, None]
    return T.case(np.where(sel, o_cam, o_edge), np.where(sel, d_cam, d_edge), ref_dir=ref, sweep=sweep)


_GENERATORS = {
    "camera": _camera,
    "near_tangent": _near_tangent,
    "along_tube": _along_tube,
    "far_origin": _far_origin,
    "thin": _thin,
    "inside_tube": _inside_tube,
    "parallel_axis": _parallel_axis,
    "equatorial": _equatorial,
    "elliptical": _elliptical,
    "far_from_world_origin": _far_from_world_origin,
    "unnormalised": _unnormalised,
    "spindle_horn": _spindle_horn,
    "segments": _segments,
}
assert tuple(_GENERATORS) == CATEGORIES


# Stresses laid over a category (generate's ``stress``): issue 2's other
# categories combined with it. Section stresses set the tube's shape where
# the category leaves it open; the others move the rays or the scene.
STRESSES = {
    "elliptical": "every section elliptical, r2 / r1 log-uniform in [0.1, 10]",
    "thin": "r1 / R log-uniform in [1e-3, 1e-2], every section elliptical as above",
    "far": "origins moved back along the ray by 1e2 to 1e4 torus sizes",
    "world": "torus and rays moved 1e3 from the world origin",
    "unnormalised": "directions scaled by 1e-3 to 1e3",
}


def _stressed(case: dict, stress: str, rng) -> dict:
    n = len(case["R"])
    if stress == "far":
        size = case["R"] + np.maximum(case["r1"], case["r2"])
        d = _unit(case["directions"])
        case["origins"] = case["origins"] - (_loguniform(rng, 1e2, 1e4, n) * size)[:, None] * d
    elif stress == "world":
        shift = _rand_unit(rng, 1)[0] * 1e3
        case["center"] = case["center"] + shift
        case["origins"] = case["origins"] + shift
    elif stress == "unnormalised":
        case["directions"] = case["directions"] * _loguniform(rng, 1e-3, 1e3, n)[:, None]
    return case


def generate(category: str, n: int, seed: int = 0, stress: str | None = None) -> dict:
    """``n`` rays (each with its own torus) of one category, float64, reproducible;
    ``stress`` (a key of :data:`STRESSES`) lays another category over it."""
    if stress is not None and stress not in STRESSES:
        raise ValueError(f"unknown stress {stress!r}; expected one of {sorted(STRESSES)}")
    rng = np.random.default_rng([seed, zlib.crc32(category.encode())])
    if stress in ("elliptical", "thin"):
        _SECTION.update(elliptic=1.0, ell_range=(0.1, 10.0))
        if stress == "thin":
            _SECTION.update(ratio=(1e-3, 1e-2))
    try:
        case = _GENERATORS[category](rng, n)
    finally:
        _SECTION.update(_SECTION_DEFAULTS)
    if stress is not None:
        case = _stressed(case, stress, np.random.default_rng([seed, zlib.crc32(stress.encode()), 1]))
    for key in ("center", "axis", "origins", "directions"):
        assert case[key].shape == (n, 3), (category, key, case[key].shape)
        assert np.all(np.isfinite(case[key]))
    return case


def round_case(case: dict, dtype) -> dict:
    """Round every array to ``dtype`` (float32 / float64) and return float64 copies."""
    dtype = np.dtype(dtype)
    out = {}
    for k, v in case.items():
        if isinstance(v, np.ndarray):
            out[k] = v.astype(dtype).astype(np.float64)
        else:
            out[k] = v
    if out.get("sweep") is not None:
        # keep sweep inside (0, 2 pi] after rounding (float32(2 pi) > 2 pi)
        out["sweep"] = np.minimum(out["sweep"], np.float64(np.array(2 * np.pi, dtype)))
    return out


def run_intersect(case: dict, dtype):
    """Call ``torusfit.intersect`` on a (rounded) case in ``dtype``; per-ray tori.

    Returns float64 numpy ``t`` (N,), bool ``hit`` (N,), float64 ``normal`` (N, 3).
    """
    import jax.numpy as jnp

    import torusfit

    def arr(key):
        return jnp.asarray(np.asarray(case[key]).astype(dtype))

    seg = {}
    if case.get("sweep") is not None:
        seg = dict(ref_dir=arr("ref_dir"), sweep=arr("sweep"))
    T = torusfit.Torus(arr("center"), arr("axis"), arr("R"), arr("r1"), arr("r2"), **seg)
    kw = {}
    if case.get("t_min", 0.0) != 0.0:
        kw["t_min"] = case["t_min"]
    if math.isfinite(case.get("t_max", math.inf)):
        kw["t_max"] = case["t_max"]
    res = torusfit.intersect(T, arr("origins"), arr("directions"), **kw)
    return (np.asarray(res.t, dtype=np.float64), np.asarray(res.hit, dtype=bool),
            np.asarray(res.normal, dtype=np.float64))
