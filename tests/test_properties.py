"""Properties of ``torusfit.intersect``, checked with hypothesis over random tori and rays.

Each test is named after the axiom it checks (jaxlie style). The references
never use torusfit: the implicit function

    G(P) = (rho - R)^2 / r1^2 + y^2 / r2^2 - 1,   y = (P - C).A,  rho = |P - C - y A|,

its gradient and ``G / |grad G|`` (the signed distance to first order) are
evaluated in numpy float64 at the points the library returns. Tori and rays
are rounded to the working dtype first, so library and reference see the same
numbers.

Tolerances are small multiples of ``eps * (L + W)``: ``L = R + max(r1, r2) +
|d| t`` is the problem's length scale and ``W = |C|`` (plus ``|o|`` where the
rays are re-rounded) the magnitude of the world coordinates, whose own
rounding no implementation can avoid. Along the ray a root is
ill-conditioned by ``1 / cos(incidence)``, so ``t`` and points are compared
within that tolerance divided by ``cos``. A ray that grazes the surface within
rounding may legitimately hit or miss (a near-double root); properties that
need a well-conditioned root skip hits with ``cos < sqrt(GRAZE * tol /
rho_min)``, ``rho_min`` being half the torus's reach (smallest radius of
curvature of the section, or the hole's radius ``R - r1``).

Every example has 32 rays so each jitted signature compiles once. A failing
example's inputs are saved to ``/tmp/prop_fail_<property>.npz``.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest
from hypothesis import Phase, example, given, settings, strategies as st

import torusfit

N_RAYS = 32
DTYPES = [np.float64, np.float32]
EXAMPLES = 40

SURFACE = 4  # bound on the library's errors, in units of eps * (L + W) (observed: < 1)
GRAZE = 64  # hits with cos(incidence)^2 < GRAZE * tol / rho_min are grazing

_intersect = jax.jit(torusfit.intersect)
_intersect_tori = jax.jit(jax.vmap(torusfit.intersect, in_axes=(0, None, None)))


# --------------------------------------------------------------------------- geometry


class Geom:
    """A full torus as float64 numpy values (unit axis)."""

    def __init__(self, center, axis, R, r1, r2):
        self.center = np.asarray(center, np.float64)
        axis = np.asarray(axis, np.float64)
        self.axis = axis / np.linalg.norm(axis)
        self.R, self.r1, self.r2 = float(R), float(r1), float(r2)

    def __repr__(self):
        c, a = (", ".join(repr(float(x)) for x in v) for v in (self.center, self.axis))
        return f"Geom([{c}], [{a}], {self.R!r}, {self.r1!r}, {self.r2!r})"

    def rounded(self, dtype) -> "Geom":
        """The values the library sees in ``dtype``, as float64 again."""
        r = lambda x: np.asarray(x, dtype).astype(np.float64)  # noqa: E731
        return Geom(r(self.center), r(self.axis), r(self.R), r(self.r1), r(self.r2))

    def exact(self, s=1.0, flip=False) -> "Geom":
        """Every length times ``s`` and (``flip``) the axis negated, bit-for-bit:
        ``__init__`` would normalise the axis again, which can move it by an ulp."""
        out = Geom(self.center, self.axis, self.R, self.r1, self.r2)
        out.axis = -self.axis if flip else self.axis.copy()
        out.center, out.R, out.r1, out.r2 = s * self.center, s * self.R, s * self.r1, s * self.r2
        return out

    def torus(self, dtype) -> torusfit.Torus:
        c = lambda x: np.asarray(x, dtype)  # noqa: E731
        return torusfit.Torus(c(self.center), c(self.axis), c(self.R), c(self.r1), c(self.r2))

    @property
    def size(self) -> float:
        return self.R + max(self.r1, self.r2)

    @property
    def rho_min(self) -> float:
        """Half the reach: balls of this radius tangent to the surface stay on one side."""
        r1, r2 = self.r1, self.r2
        return 0.5 * min(r1 * r1 / r2, r2 * r2 / r1, self.R - r1)

    def frame(self, rng):
        """Two unit vectors completing the axis to a right-handed orthonormal frame."""
        w = rng.normal(size=3)
        e1 = w - (w @ self.axis) * self.axis
        e1 /= np.linalg.norm(e1)
        return e1, np.cross(self.axis, e1)


def implicit(g: Geom, P):
    """``G`` and its gradient at points ``P`` (..., 3), in float64."""
    Q = np.asarray(P, np.float64) - g.center
    y = Q @ g.axis
    D = Q - y[..., None] * g.axis
    rho = np.linalg.norm(D, axis=-1)
    G = (rho - g.R) ** 2 / g.r1**2 + (y / g.r2) ** 2 - 1
    D_hat = D / np.where(rho > 0, rho, 1)[..., None]
    grad = (2 * (rho - g.R) / g.r1**2)[..., None] * D_hat + (2 * y / g.r2**2)[..., None] * g.axis
    return G, grad


def signed_distance(g: Geom, P):
    """``G / |grad G|``: the signed distance (positive outside) to first order."""
    G, grad = implicit(g, P)
    n = np.linalg.norm(grad, axis=-1)
    return np.divide(G, n, out=np.copysign(np.inf, G), where=n > 0)  # grad = 0 only at the centre


def norm(x):
    return np.linalg.norm(np.asarray(x, np.float64), axis=-1)


def eps(dtype) -> float:
    return float(np.finfo(dtype).eps)


# --------------------------------------------------------------------------- strategies


def _vec3(lo, hi):
    return st.tuples(*[st.floats(lo, hi)] * 3).map(np.array)


unit_vectors = _vec3(-1, 1).filter(lambda v: np.linalg.norm(v) > 0.1).map(
    lambda v: v / np.linalg.norm(v)
)
seeds = st.integers(0, 2**32 - 1)


@st.composite
def tori(draw):
    R = draw(st.floats(0.1, 10))
    r1 = R * draw(st.floats(0.05, 0.9))
    r2 = R * draw(st.floats(0.05, 0.9))
    return Geom(draw(_vec3(-10, 10)), draw(unit_vectors), R, r1, r2)


@st.composite
def rotations(draw):
    """A rotation matrix from a random unit quaternion."""
    q = draw(st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: np.linalg.norm(q) > 0.1))
    w, x, y, z = np.asarray(q) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def surface_points(g: Geom, rng, n):
    e1, e2 = g.frame(rng)
    th, ph = rng.uniform(0, 2 * np.pi, (2, n))
    rad = g.R + g.r1 * np.cos(ph)
    return g.center + rad[:, None] * (np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2) + (
        g.r2 * np.sin(ph)
    )[:, None] * g.axis


def rays(g: Geom, seed, dtype, n=N_RAYS):
    """Rays that often hit, rounded to ``dtype``: half from outside aimed near
    surface points, a quarter from anywhere in the bounding box, a quarter from
    outside aimed anywhere in the box. Direction lengths are log-uniform in
    [1/4, 4]."""
    rng = np.random.default_rng(seed)
    s = g.size
    far = g.center + s * rng.uniform(1.2, 4, n)[:, None] * _unit(rng.normal(size=(n, 3)))
    near_surface = surface_points(g, rng, n) + 0.05 * s * rng.normal(size=(n, 3))
    in_box = g.center + s * rng.uniform(-1.2, 1.2, (n, 3))
    kind = rng.integers(0, 4, n)
    o = np.where((kind == 1)[:, None], in_box, far)
    anywhere = g.center + s * rng.uniform(-1.2, 1.2, (n, 3))
    target = np.where((kind <= 1)[:, None], near_surface, anywhere)
    d = np.where((kind == 1)[:, None], _unit(rng.normal(size=(n, 3))), _unit(target - o))
    d = d * np.exp(rng.uniform(np.log(0.25), np.log(4), n))[:, None]
    return np.asarray(o, dtype), np.asarray(d, dtype)


# --------------------------------------------------------------------------- calling the library


class H:
    """A Hit as numpy arrays, plus float64 copies for reference arithmetic."""

    def __init__(self, hit, dtype):
        self.t, self.hit, self.point, self.normal = map(np.asarray, (hit.t, hit.hit, hit.point, hit.normal))
        for x in (self.t, self.point, self.normal):
            assert x.dtype == dtype and not np.isnan(x).any()  # nothing in a Hit is NaN
        assert self.hit.dtype == np.bool_
        self.t64 = self.t.astype(np.float64)
        self.p64 = self.point.astype(np.float64)
        self.n64 = self.normal.astype(np.float64)
        self.t0 = np.where(self.hit, self.t64, 0.0)  # t with misses at 0, for length scales


def run(g: Geom, o, d, dtype, **kw) -> H:
    return H(_intersect(g.torus(dtype), o, d, **kw), dtype)


def tolerance(g: Geom, o, d, h: H, dtype, k=SURFACE, world_o=False):
    """``k eps (L + W)`` per ray (lengths)."""
    L = g.size + norm(d) * h.t0
    W = norm(g.center) + (norm(o) if world_o else 0.0)
    return k * eps(dtype) * (L + W)


def cos_incidence(g: Geom, P, d):
    """``|cos|`` of the angle between ``d`` and the surface normal at ``P`` (0 where undefined)."""
    _, grad = implicit(g, P)
    den = norm(grad) * norm(d)
    return np.abs(np.sum(grad * d, -1)) / np.where(den > 0, den, np.inf)


def graze_cos(g: Geom, tol):
    return np.sqrt(GRAZE * tol / g.rho_min)


def assert_same_first_hits(t1, t2, graze1, graze2, tol_t, what):
    """Rays hit in both or neither (``t`` finite), at ``t`` within ``tol_t``,
    except where the earlier hit grazes (``graze*``: bool per ray). Returns the
    rays that hit in both, agree, and are well-conditioned."""
    hit1, hit2 = np.isfinite(t1), np.isfinite(t2)
    both = hit1 & hit2
    g1, g2 = hit1 & graze1, hit2 & graze2
    differ = both & ~(np.abs(np.subtract(t1, t2, out=np.zeros_like(t1), where=both)) <= tol_t)
    earlier_grazes = np.where(t1 <= t2, g1, g2)
    bad = (hit1 & ~hit2 & ~g1) | (hit2 & ~hit1 & ~g2) | (differ & ~earlier_grazes)
    assert not bad.any(), (
        f"{what}: rays {np.flatnonzero(bad)}: t {t1[bad]} vs {t2[bad]} (tol {tol_t[bad]})"
    )
    return both & ~differ & ~g1 & ~g2


def _save_failure(name, g: Geom, **arrays):
    np.savez(
        f"/tmp/prop_fail_{name}.npz", center=g.center, axis=g.axis, R=g.R, r1=g.r1, r2=g.r2, **arrays
    )


# --------------------------------------------------------------------------- properties


@pytest.mark.parametrize("dtype", DTYPES)
@settings(max_examples=EXAMPLES, deadline=None)
@given(torus=tori(), seed=seeds)
def test_hit_point_lies_on_the_surface_and_on_the_ray(dtype, torus, seed):
    g = torus.rounded(dtype)
    o, d = rays(g, seed, dtype)
    h = run(g, o, d, dtype)
    o64, d64 = o.astype(np.float64), d.astype(np.float64)
    assert np.all(h.hit == np.isfinite(h.t))
    assert np.all(h.t[h.hit] > 0)
    # Surface: |G| / |grad G| is the distance to first order.
    dist = np.abs(signed_distance(g, h.p64))
    tol = tolerance(g, o, d, h, dtype) + SURFACE * eps(dtype) * norm(h.p64)
    bad = h.hit & ~(dist <= tol)
    if bad.any():
        _save_failure("surface", g, o=o, d=d, t=h.t)
    assert not bad.any(), f"off the surface by {dist[bad]} > {tol[bad]}"
    # Ray: point == o + t d (to the rounding of the sum).
    on_ray = o64 + h.t0[:, None] * d64
    err = norm(h.p64 - on_ray)
    assert np.all(err[h.hit] <= 4 * eps(dtype) * (norm(o64) + norm(d64) * h.t0)[h.hit])
    # Misses: t = inf, point and normal zero.
    assert np.all(np.isinf(h.t[~h.hit])) and not h.point[~h.hit].any() and not h.normal[~h.hit].any()


@pytest.mark.parametrize("dtype", DTYPES)
@settings(max_examples=EXAMPLES, deadline=None)
@given(torus=tori(), seed=seeds)
def test_normal_is_unit_outward_and_orthogonal_to_the_tangent_plane(dtype, torus, seed):
    g = torus.rounded(dtype)
    o, d = rays(g, seed, dtype)
    h = run(g, o, d, dtype)
    n, hit = h.n64, h.hit
    assert np.all(np.abs(norm(n[hit]) - 1) <= 4 * eps(dtype))
    _, grad = implicit(g, h.p64)
    grad_hat = grad / np.where(hit, norm(grad), 1)[:, None]  # misses sit at 0, maybe the centre
    # Parallel to the gradient, same sense (outward). The library works from
    # P - C before rounding to world coordinates; the reference from the
    # rounded world point, which is off by eps |P|, turning the normal by that
    # over the radius of curvature.
    tol_n = SURFACE * eps(dtype) * (1 + (g.size + norm(h.p64)) / g.rho_min)
    err = norm(n - grad_hat)
    assert np.all(err[hit] <= tol_n[hit]), f"normal off by {err[hit].max()} > {tol_n[hit].min()}"
    # Entering from outside, exiting from inside: sign(n . d) = -sign(G(o)),
    # for origins off the surface and rays that do not graze.
    tol = tolerance(g, o, d, h, dtype)
    side = signed_distance(g, o.astype(np.float64))
    cos = np.sum(n * d, -1) / norm(d)
    clear = hit & (np.abs(side) > tol) & (np.abs(cos) > graze_cos(g, tol))
    bad = clear & (np.sign(cos) != -np.sign(side))
    assert not bad.any(), f"rays {np.flatnonzero(bad)}: n.d/|d| = {cos[bad]}, origin side {side[bad]}"


@pytest.mark.parametrize("dtype", DTYPES)
@settings(max_examples=EXAMPLES, deadline=None)
@given(torus=tori(), seed=seeds, Q=rotations(), b=_vec3(-10, 10))
def test_rigid_motion_invariance(dtype, torus, seed, Q, b):
    g1 = torus.rounded(dtype)
    o1, d1 = rays(g1, seed, dtype)
    o64, d64 = o1.astype(np.float64), d1.astype(np.float64)
    g2 = Geom(Q @ g1.center + b, Q @ g1.axis, g1.R, g1.r1, g1.r2).rounded(dtype)
    o2, d2 = np.asarray(o64 @ Q.T + b, dtype), np.asarray(d64 @ Q.T, dtype)
    h1, h2 = run(g1, o1, d1, dtype), run(g2, o2, d2, dtype)

    # Both frames' inputs are rounded world coordinates: W holds |C| and |o| of both.
    tol = np.maximum(
        tolerance(g1, o1, d1, h1, dtype, world_o=True), tolerance(g2, o2, d2, h2, dtype, world_o=True)
    )
    graze_c = graze_cos(g1, tol)
    cos1, cos2 = cos_incidence(g1, h1.p64, d64), cos_incidence(g2, h2.p64, d2.astype(np.float64))
    tol_t = tol / (norm(d64) * np.maximum(np.maximum(cos1, cos2), graze_c))
    same = assert_same_first_hits(h1.t64, h2.t64, cos1 < graze_c, cos2 < graze_c, tol_t, "rigid motion")

    p_err = norm(h1.p64 @ Q.T + b - h2.p64)
    tol_p = tol / np.maximum(cos1, graze_c) + SURFACE * eps(dtype) * (norm(h1.p64) + norm(h2.p64))
    assert np.all(p_err[same] <= tol_p[same]), f"points: {p_err[same].max()}"
    n_err = norm(h1.n64 @ Q.T - h2.n64)
    tol_n = SURFACE * eps(dtype) + tol_p / g1.rho_min
    assert np.all(n_err[same] <= tol_n[same]), f"normals: {n_err[same].max()}"


@pytest.mark.parametrize("dtype", DTYPES)
@settings(max_examples=EXAMPLES, deadline=None)
@given(torus=tori(), seed=seeds, k=st.integers(-3, 3))
def test_scale_covariance_is_exact_for_powers_of_two(dtype, torus, seed, k):
    # Scaling every length by 2^k is exact in floating point, and the
    # algorithm is homogeneous: results must be bit-for-bit the same (scaled).
    s = 2.0**k
    g = torus.rounded(dtype)
    o, d = rays(g, seed, dtype)
    gs = g.exact(s)
    h = run(g, o, d, dtype)
    # Directions scaled too: t unchanged, points scale, normals unchanged.
    hs = run(gs, o * dtype(s), d * dtype(s), dtype)
    np.testing.assert_array_equal(hs.t, h.t)
    np.testing.assert_array_equal(hs.hit, h.hit)
    np.testing.assert_array_equal(hs.point, h.point * dtype(s))
    np.testing.assert_array_equal(hs.normal, h.normal)
    # Directions unchanged: t scales.
    hs = run(gs, o * dtype(s), d, dtype)
    np.testing.assert_array_equal(hs.t, h.t * dtype(s))
    np.testing.assert_array_equal(hs.point, h.point * dtype(s))


@pytest.mark.parametrize("dtype", DTYPES)
@settings(max_examples=EXAMPLES, deadline=None)
@given(torus=tori(), seed=seeds, s=st.floats(0.125, 8))
def test_scale_covariance(dtype, torus, seed, s):
    g = torus.rounded(dtype)
    o, d = rays(g, seed, dtype)
    o64, d64 = o.astype(np.float64), d.astype(np.float64)
    gs = Geom(s * g.center, g.axis, s * g.R, s * g.r1, s * g.r2).rounded(dtype)
    h = run(g, o, d, dtype)
    tol = tolerance(g, o, d, h, dtype, world_o=True)
    cos = cos_incidence(g, h.p64, d64)
    graze_c = graze_cos(g, tol)
    for scale_d in (True, False):
        os_, ds = np.asarray(s * o64, dtype), np.asarray(s * d64 if scale_d else d64, dtype)
        hs = run(gs, os_, ds, dtype)
        cos_s = cos_incidence(gs, hs.p64, ds.astype(np.float64))
        tol_s = np.maximum(s * tol, tolerance(gs, os_, ds, hs, dtype, world_o=True))
        graze_s = graze_cos(gs, tol_s)
        tol_t = tol_s / (norm(ds) * np.maximum(np.maximum(cos, cos_s), graze_s))
        t_expect = h.t64 * (1 if scale_d else s)
        same = assert_same_first_hits(t_expect, hs.t64, cos < graze_c, cos_s < graze_s, tol_t, f"scale {s}")
        p_err = norm(s * h.p64 - hs.p64)
        tol_p = tol_s / np.maximum(cos, graze_s) + SURFACE * eps(dtype) * norm(hs.p64)
        assert np.all(p_err[same] <= tol_p[same]), f"points: {p_err[same].max()}"
        n_err = norm(h.n64 - hs.n64)
        assert np.all(n_err[same] <= (SURFACE * eps(dtype) + tol_p / gs.rho_min)[same])


@pytest.mark.parametrize("dtype", DTYPES)
@settings(max_examples=EXAMPLES, deadline=None)
@given(torus=tori(), seed=seeds, range_seed=seeds)
def test_hits_satisfy_t_min_lt_t_le_t_max_and_are_the_first_in_range(dtype, torus, seed, range_seed):
    g = torus.rounded(dtype)
    o, d = rays(g, seed, dtype)
    rng = np.random.default_rng(range_seed)
    t_far = (norm(o.astype(np.float64) - g.center) + g.size) / norm(d)
    t_min = np.asarray(rng.uniform(0, 1, N_RAYS) * t_far, dtype)
    t_max = np.asarray(t_min + rng.uniform(0, 1, N_RAYS) * t_far, dtype)
    t_max[rng.random(N_RAYS) < 0.25] = np.inf
    h = run(g, o, d, dtype, t_min=t_min, t_max=t_max)
    assert np.all(h.t[h.hit] > t_min[h.hit]) and np.all(h.t[h.hit] <= t_max[h.hit])

    # The first root in range: a free hit inside (t_min, t_max], clear of both
    # ends, is the answer; a ranged hit can never precede the free one.
    free = run(g, o, d, dtype)
    d64 = d.astype(np.float64)
    tol = np.maximum(tolerance(g, o, d, h, dtype), tolerance(g, o, d, free, dtype))
    cos, cos_f = cos_incidence(g, h.p64, d64), cos_incidence(g, free.p64, d64)
    graze_c = graze_cos(g, tol)
    tol_t = tol / (norm(d64) * np.maximum(np.maximum(cos, cos_f), graze_c))
    inside = free.hit & (free.t64 > t_min + tol_t) & (free.t64 < t_max - tol_t) & (cos_f >= graze_c)
    both = h.hit & free.hit
    ok = both & (np.abs(np.subtract(h.t64, free.t64, out=np.zeros(N_RAYS), where=both)) <= tol_t)
    lost = inside & ~ok
    assert not lost.any(), f"rays {np.flatnonzero(lost)}: {h.t[lost]}, free {free.t[lost]}"
    early = h.hit & (cos >= graze_c) & ~(np.where(free.hit, free.t64, np.inf) <= h.t64 + tol_t)
    assert not early.any(), f"rays {np.flatnonzero(early)}: ranged {h.t[early]}, free {free.t[early]}"


@pytest.mark.parametrize("dtype", DTYPES)
@settings(max_examples=EXAMPLES, deadline=None, phases=[Phase.explicit, Phase.reuse, Phase.generate])
@example(torus=Geom([0, 0, 0], [0, 0, 1], 9.0, 4.5, 3.9375), seed=0)  # float64: ray 20 is lost
# float64, ray 30: its root came out 9e-15 above t_max (|d| = 0.29, R = 5.3),
# past room that did not scale with R / |d|.
@example(
    torus=Geom([1.9960191848356228, 6.579813815722449, -4.609037806292292], [0.0, 0.0, 1.0],
               5.304602767205924, 2.4514955500161975, 3.421881145424241),
    seed=403403,
)
@given(torus=tori(), seed=seeds)
def test_t_max_is_inclusive(dtype, torus, seed):
    # t_max set to the free hit's own t keeps that hit (t <= t_max is inclusive).
    # On a near-grazing ray t itself is only determined to SURFACE eps L /
    # (|d| cos) (the accuracy bar: a normal offset of the point moves t by
    # 1/cos), and the program with t_max arrays rounds differently from the
    # free one: such rays get that much room (found by hypothesis: cos 0.026,
    # t differing by 5e-6 relative between the two programs).
    g = torus.rounded(dtype)
    o, d = rays(g, seed, dtype)
    free = run(g, o, d, dtype)
    cos = cos_incidence(g, free.p64, d.astype(np.float64))
    L = g.size + norm(d) * free.t0
    room = np.where(cos >= 0.1, 0.0, SURFACE * eps(dtype) * L / (norm(d) * np.maximum(cos, 1e-12)))
    t_max = np.where(free.hit, free.t + room, np.inf).astype(dtype)
    h = run(g, o, d, dtype, t_min=np.zeros(N_RAYS, dtype), t_max=t_max)
    lost = free.hit & ~h.hit
    assert not lost.any(), f"rays {np.flatnonzero(lost)} with t_max = their t {free.t[lost]} miss"


def rays_outside_bounds(g: Geom, seed, dtype, which, n=N_RAYS):
    """Lines that miss the bounding cylinder ``rho <= R + r1`` or the slab
    ``|y| <= r2``, by a relative margin log-uniform in [1e-3, 3]."""
    rng = np.random.default_rng(seed)
    e1, e2 = g.frame(rng)
    A, s = g.axis, g.size
    th = rng.uniform(0, 2 * np.pi, n)
    radial = np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2
    tangential = np.cross(A, radial)
    margin = np.exp(rng.uniform(np.log(1e-3), np.log(3), n))
    y0 = s * rng.uniform(-3, 3, n)
    scale = np.exp(rng.uniform(np.log(0.25), np.log(4), n))[:, None]
    if which == "parallel_axis":
        # Parallel to the axis, outside the cylinder, either way along it.
        o = g.center + ((g.R + g.r1) * (1 + margin))[:, None] * radial + y0[:, None] * A
        d = np.sign(rng.normal(size=n))[:, None] * A
    elif which == "above_slab":
        # In a plane |y| = h > r2 perpendicular to the axis, any direction in it.
        h = np.sign(rng.normal(size=n)) * g.r2 * (1 + margin)
        o = g.center + h[:, None] * A + (s * rng.uniform(-3, 3, n))[:, None] * radial
        phi = rng.uniform(0, 2 * np.pi, n)[:, None]
        d = np.cos(phi) * radial + np.sin(phi) * tangential
    else:
        # Skew lines whose common normal with the axis is longer than R + r1:
        # the closest point is D * radial + y0 A, the line runs perpendicular to radial.
        D = (g.R + g.r1) * (1 + margin)
        alpha = rng.uniform(0, np.pi, n)[:, None]
        d = np.cos(alpha) * A + np.sin(alpha) * tangential
        back = (s * rng.uniform(-5, 5, n))[:, None]
        o = g.center + D[:, None] * radial + y0[:, None] * A - back * d
    return np.asarray(o, dtype), np.asarray(d * scale, dtype)


@pytest.mark.parametrize("dtype", DTYPES)
@settings(max_examples=EXAMPLES, deadline=None)
@given(torus=tori(), seed=seeds, which=st.sampled_from(["parallel_axis", "above_slab", "skew"]))
def test_no_hit_outside_the_bounding_cylinder_or_slab(dtype, torus, seed, which):
    g = torus.rounded(dtype)
    o, d = rays_outside_bounds(g, seed, dtype, which)
    # The construction, checked independently: a sampled line stays outside.
    t = np.linspace(-20, 20, 4001)[:, None, None] * g.size / norm(d)[:, None]
    P = o.astype(np.float64) + t * d.astype(np.float64)
    G, _ = implicit(g, P)
    assert np.all(G > 0)
    h = run(g, o, d, dtype)
    assert not h.hit.any(), f"{which}: rays {np.flatnonzero(h.hit)} hit at t {h.t[h.hit]}"
    assert np.all(np.isinf(h.t)) and not h.point.any() and not h.normal.any()


@pytest.mark.parametrize("dtype", DTYPES)
@settings(max_examples=EXAMPLES, deadline=None)
@given(torus=tori(), seed=seeds)
def test_axis_and_its_negation_give_identical_results(dtype, torus, seed):
    g = torus.rounded(dtype)
    o, d = rays(g, seed, dtype)
    flipped = g.exact(flip=True)
    h, hf = run(g, o, d, dtype), run(flipped, o, d, dtype)
    # y -> -y only flips signs, which is exact: bit-for-bit equal.
    for field in ("t", "hit", "point", "normal"):
        np.testing.assert_array_equal(getattr(hf, field), getattr(h, field), err_msg=field)


@pytest.mark.parametrize("dtype", DTYPES)
@settings(max_examples=EXAMPLES // 2, deadline=None)
@given(batch=st.lists(tori(), min_size=3, max_size=3), seed=seeds)
def test_vmap_over_tori_equals_a_python_loop(dtype, batch, seed):
    # A batch of tori through jax.vmap, and as leading dimensions on the
    # fields, against one call per torus. The programs differ, so XLA may
    # round differently (a few ulps): compared as in the invariance tests.
    gs = [g.rounded(dtype) for g in batch]
    o, d = rays(gs[0], seed, dtype)
    for i, g in enumerate(gs):  # a third of the rays aimed at each torus
        oi, di = rays(g, seed + i, dtype)
        o[i::3], d[i::3] = oi[i::3], di[i::3]
    fields = [np.asarray([getattr(g, f) for g in gs], dtype) for f in ("center", "axis", "R", "r1", "r2")]
    hv = H(_intersect_tori(torusfit.Torus(*fields), o, d), dtype)
    hb = H(_intersect(torusfit.Torus(*[f[:, None] for f in fields]), o, d), dtype)
    d64 = d.astype(np.float64)
    for i, g in enumerate(gs):
        h = run(g, o, d, dtype)
        tol = tolerance(g, o, d, h, dtype)
        cos = cos_incidence(g, h.p64, d64)
        graze_c = graze_cos(g, tol)
        tol_t = tol / (norm(d64) * np.maximum(cos, graze_c))
        tol_p = tol / np.maximum(cos, graze_c) + SURFACE * eps(dtype) * norm(h.p64)
        for name, hx in (("vmap", hv), ("broadcast", hb)):
            t = hx.t64[i]
            cos_x = cos_incidence(g, hx.p64[i], d64)
            same = assert_same_first_hits(h.t64, t, cos < graze_c, cos_x < graze_c, tol_t, f"{name} torus {i}")
            assert np.all(norm(hx.p64[i] - h.p64)[same] <= tol_p[same]), name
            tol_n = SURFACE * eps(dtype) + tol_p / g.rho_min
            assert np.all(norm(hx.n64[i] - h.n64)[same] <= tol_n[same]), name


@pytest.mark.parametrize("dtype", DTYPES)
@settings(max_examples=EXAMPLES, deadline=None)
@given(torus=tori(), seed=seeds)
def test_hit_is_a_crossing_into_or_out_of_the_solid(dtype, torus, seed):
    # Just past a (non-grazing) first hit the ray is inside the solid if it
    # started outside, outside if it started inside: the hit is a real
    # crossing, not a tangency or a ghost root of the squared quartic.
    # The probe is the midpoint of [t, t + delta] with |d| delta = rho_min cos:
    # a ball of radius rho_min tangent at the hit lies on one side of the
    # surface, and the probe sits ~rho_min cos^2 / 4 deep in it, far beyond
    # the hit's error (cos^2 >= GRAZE tol / rho_min).
    g = torus.rounded(dtype)
    o, d = rays(g, seed, dtype)
    h = run(g, o, d, dtype)
    o64, d64 = o.astype(np.float64), d.astype(np.float64)
    tol = tolerance(g, o, d, h, dtype) + SURFACE * eps(dtype) * norm(h.p64)
    cos = cos_incidence(g, h.p64, d64)
    side = signed_distance(g, o64)
    clear = h.hit & (cos >= graze_cos(g, tol)) & (np.abs(side) > tol)
    delta = g.rho_min * cos / norm(d64)
    probe = o64 + (h.t0 + 0.5 * delta)[:, None] * d64
    past = signed_distance(g, probe)
    bad = clear & (np.sign(past) != -np.sign(side))
    if bad.any():
        _save_failure("crossing", g, o=o, d=d, t=h.t)
    assert not bad.any(), f"rays {np.flatnonzero(bad)}: origin side {side[bad]}, just past the hit {past[bad]}"


@pytest.mark.parametrize("dtype", DTYPES)
@settings(max_examples=EXAMPLES, deadline=None)
@given(torus=tori(), seed=seeds)
def test_first_hit_precedes_every_definite_crossing(dtype, torus, seed):
    # Sample G densely along each ray: the first sample that is definitely on
    # the other side of the surface from the origin (by more than the
    # library's error) must come after the reported hit. This catches missed
    # roots and missed hits; crossings thinner than the sampling go unseen,
    # which only weakens the test.
    g = torus.rounded(dtype)
    o, d = rays(g, seed, dtype)
    h = run(g, o, d, dtype)
    o64, d64 = o.astype(np.float64), d.astype(np.float64)
    t_far = (norm(o64 - g.center) + g.size) / norm(d64)
    ts = np.linspace(0, 1, 2049)[:, None] * t_far  # (samples, rays)
    sd = signed_distance(g, o64 + ts[..., None] * d64)
    tol = 4 * SURFACE * eps(dtype) * (g.size + norm(d64) * ts + norm(g.center) + norm(o64))
    side = np.sign(sd[0])
    definite = np.abs(sd[0]) > tol[0]
    crossed = (np.sign(sd) == -side) & (np.abs(sd) > tol)
    first = np.where(crossed.any(0), ts[np.argmax(crossed, 0), np.arange(N_RAYS)], np.inf)
    bad = definite & np.isfinite(first) & ~(h.hit & (h.t64 < first))
    if bad.any():
        _save_failure("first_crossing", g, o=o, d=d, t=h.t)
    assert not bad.any(), (
        f"rays {np.flatnonzero(bad)}: hit {h.hit[bad]} at {h.t[bad]}, definite crossing by {first[bad]}"
    )
