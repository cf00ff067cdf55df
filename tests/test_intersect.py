"""torusfit.intersect: hand-computed cases, the API contract and bad input."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import torusfit
from torusfit import Torus, intersect

DTYPES = [np.float32, np.float64]
TOL = {np.float32: 2e-6, np.float64: 1e-13}


def _torus(dtype, R=1.0, r1=0.25, r2=None, **seg):
    r2 = r1 if r2 is None else r2
    return Torus(
        np.zeros(3, dtype), np.array([0, 0, 1], dtype), dtype(R), dtype(r1), dtype(r2), **seg
    )


@pytest.mark.parametrize("dtype", DTYPES)
def test_hand_computed_hits(dtype):
    T = _torus(dtype)
    o = np.array([[-5, 0, 0], [0, 0, 0], [1, 0, 5], [0, 0, 5], [-5, 0, 0.1]], dtype)
    d = np.array([[1, 0, 0], [1, 0, 0], [0, 0, -1], [0, 0, -1], [2, 0, 0]], dtype)
    h = intersect(T, o, d)
    assert h.t.dtype == dtype and h.point.dtype == dtype and h.normal.dtype == dtype
    # outer equator; inner equator from the centre; top of the tube; down the
    # hole (miss); off-centre at height 0.1 with |d| = 2 (t in units of |d|).
    xo = 1 + math.sqrt(0.25**2 - 0.1**2)
    expect = [3.75, 0.75, 4.75, math.inf, (5 - xo) / 2]
    np.testing.assert_allclose(np.asarray(h.t, np.float64), expect, rtol=TOL[dtype])
    np.testing.assert_array_equal(np.asarray(h.hit), [True, True, True, False, True])
    np.testing.assert_allclose(h.normal[0], [-1, 0, 0], atol=TOL[dtype])
    np.testing.assert_allclose(h.normal[1], [-1, 0, 0], atol=TOL[dtype])
    np.testing.assert_allclose(h.normal[2], [0, 0, 1], atol=TOL[dtype])
    np.testing.assert_array_equal(h.point[3], 0)
    np.testing.assert_array_equal(h.normal[3], 0)
    np.testing.assert_allclose(h.point[4], [-xo, 0, 0.1], atol=4 * TOL[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
def test_elliptical_section(dtype):
    # r1 radial 0.2, r2 axial 0.5: the top of the tube is at height r2, the
    # outer equator at R + r1.
    T = _torus(dtype, R=1.0, r1=0.2, r2=0.5)
    o = np.array([[1, 0, 3], [-4, 0, 0], [0, -4, 0.25]], dtype)
    d = np.array([[0, 0, -1], [1, 0, 0], [0, 1, 0]], dtype)
    h = intersect(T, o, d)
    y_at = 1 + 0.2 * math.sqrt(1 - (0.25 / 0.5) ** 2)
    np.testing.assert_allclose(np.asarray(h.t, np.float64), [2.5, 2.8, 4 - y_at], rtol=TOL[dtype])
    # Kahler's elliptical normal (x - R)/x D + y (r1/r2)^2 A at the third hit.
    n = np.array([0, -(y_at - 1), 0.25 * (0.2 / 0.5) ** 2])
    np.testing.assert_allclose(h.normal[2], n / np.linalg.norm(n), atol=10 * TOL[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
def test_t_range_selects_later_roots(dtype):
    T = _torus(dtype)
    o = np.array([-5, 0, 0], dtype)
    d = np.array([1, 0, 0], dtype)
    ts = [3.75, 4.25, 5.75, 6.25]
    for lo, want in zip([0, 4, 5, 6], ts):
        h = intersect(T, o, d, t_min=lo)
        np.testing.assert_allclose(float(h.t), want, rtol=TOL[dtype])
    assert not intersect(T, o, d, t_max=3.7).hit
    assert intersect(T, o, d, t_max=3.75).hit  # t <= t_max is inclusive
    assert not intersect(T, o, d, t_min=6.3).hit


def test_first_crossing_and_entries_only_against_the_reference():
    """``first_crossing`` is ``intersect``'s ``t``; with ``entries_only`` it is
    the first root after ``t_min`` where the ray enters
    the solid, by the mpmath reference's roots and the side each root leads
    to; rays start outside, inside the tube and inside the hole."""
    import reference

    from torusfit._intersect import first_crossing

    rng = np.random.default_rng(7)
    R, r1, r2 = 1.0, 0.3, 0.45
    T = Torus(np.zeros(3), np.array([0.2, -0.1, 1.0]), R, r1, r2)
    A = np.asarray(T.axis, np.float64)
    n = 120
    o = rng.normal(size=(n, 3)) * np.array([1.0, 1.0, 0.3])
    # Half start inside the tube: near its centre circle.
    phi = rng.uniform(0, 2 * np.pi, n // 2)
    e1 = np.cross(A, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(A, e1)
    o[: n // 2] = R * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2) + 0.1 * rng.normal(size=(n // 2, 3))
    d = rng.normal(size=(n, 3))
    d[: n // 4] = -o[: n // 4] + 0.2 * rng.normal(size=(n // 4, 3))  # across the hole
    t_min = np.where(rng.random(n) < 0.5, 0.0, rng.uniform(0, 1, n))
    o32, d32, tm32 = o.astype(np.float32), d.astype(np.float32), t_min.astype(np.float32)
    got = np.asarray(first_crossing(T, o32, d32, t_min=tm32, entries_only=True))
    np.testing.assert_array_equal(np.asarray(first_crossing(T, o32, d32, t_min=tm32)),
                                  np.asarray(intersect(T, o32, d32, t_min=tm32).t))

    def inside(p):
        y = p @ A
        rho = np.linalg.norm(p - y * A)
        return (rho - R) ** 2 / r1**2 + y**2 / r2**2 < 1

    entries = 0
    for i in range(n):
        o32, d32 = o[i].astype(np.float32).astype(float), d[i].astype(np.float32).astype(float)
        tm = float(np.float32(t_min[i]))
        ref = reference.first_hit(np.zeros(3), np.asarray(T.axis, float), R, r1, r2, o32, d32)
        roots = sorted(t for t in ref.all_roots if t > tm)
        state = inside(o32 + tm * d32)
        want = math.inf
        for t in roots:
            if not state:
                want = t
                break
            state = not state
        entries += math.isfinite(want) and want != (roots[0] if roots else None)
        if math.isinf(want):
            assert math.isinf(got[i]), i
        else:
            assert abs(got[i] - want) <= 2e-6 * (1 + abs(want) * np.linalg.norm(d32)), (i, got[i], want)
    assert entries >= 5  # rays whose first crossing is an exit were in the sample


@pytest.mark.parametrize("dtype", DTYPES)
def test_segment_returns_first_root_in_range(dtype):
    # Quarter torus in the first quadrant (from +x, 90 degrees about +z).
    seg = dict(ref_dir=np.array([1, 0, 0], dtype), sweep=dtype(math.pi / 2))
    T = _torus(dtype, **seg)
    o = np.array([[-5, 1, 0], [-5, -1, 0], [1, 5, 0]], dtype)
    d = np.array([[1, 0, 0], [1, 0, 0], [0, -1, 0]], dtype)
    h = intersect(T, o, d)
    # Row 0 enters at x = -0.75 (second quadrant: not in the segment) and
    # leaves at x = +0.75 (in it). Row 1 never enters the first quadrant.
    # Row 2 comes down the x = 1 line and enters at y = 0.75, inside the range.
    np.testing.assert_allclose(float(h.t[0]), 5.75, rtol=TOL[dtype])
    assert not bool(h.hit[1])
    np.testing.assert_allclose(float(h.t[2]), 4.25, rtol=TOL[dtype])
    # The full torus sees the entry point.
    np.testing.assert_allclose(float(intersect(_torus(dtype), o[0], d[0]).t), 4.25, rtol=TOL[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
def test_spindle_torus_has_no_ghost_roots(dtype):
    # R = 1, r = 1.5: at distance 0.2 from the axis the surface is at
    # |y| = sqrt(2.25 - 0.8^2); the squared quartic also has ghost roots at
    # |y| = sqrt(2.25 - 1.2^2) = 0.9 from the mirrored section.
    T = _torus(dtype, R=1.0, r1=1.5)
    y = math.sqrt(2.25 - 0.64)
    h = intersect(T, np.array([0.2, 0, 0], dtype), np.array([0, 0, 1], dtype))
    np.testing.assert_allclose(float(h.t), y, rtol=TOL[dtype])
    h = intersect(T, np.array([0.2, 0, 5], dtype), np.array([0, 0, -1], dtype))
    np.testing.assert_allclose(float(h.t), 5 - y, rtol=TOL[dtype])


def _grazing_tori(rng, n, segment=False):
    """Random ring tori (r1 / R 0.05-0.8; half elliptical, r2 / r1 0.1-10),
    posed anywhere: ``(C, A, R, r1, r2, size, rhat, seg)`` with ``rhat`` a
    random unit vector perpendicular to each axis and ``seg`` the
    ``Torus`` keywords of a segment (sweeps of 0.5-6 rad, ``rhat`` inside
    their range) or ``{}``."""
    R = 10 ** rng.uniform(-2, 2, n)
    r1 = R * 10 ** rng.uniform(np.log10(0.05), np.log10(0.8), n)
    r2 = r1 * np.where(rng.random(n) < 0.5, 1.0, 10 ** rng.uniform(-1, 1, n))
    size = R + np.maximum(r1, r2)
    A = rng.normal(size=(n, 3))
    A /= np.linalg.norm(A, axis=1, keepdims=True)
    C = rng.normal(size=(n, 3)) * (size * rng.uniform(0, 5, n))[:, None]
    e1 = np.cross(A, np.where(np.abs(A[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    seg = {}
    if segment:
        sweep = rng.uniform(0.5, 6.0, n)
        phi = rng.uniform(0.05, 0.95, n) * sweep
        seg = dict(ref_dir=e1, sweep=sweep)
    else:
        phi = rng.uniform(0, 2 * np.pi, n)
    rhat = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * np.cross(A, e1)
    return C, A, R, r1, r2, size, rhat, seg


def _distance_over_L(T, o, d, h, size):
    """Each hit point's distance from the surface over ``L = size + |d| t``,
    to first order (``|G| / |grad G|``), in float64 from the inputs as
    rounded; 0 on misses."""
    f64 = lambda x: np.asarray(x, np.float64)  # noqa: E731
    hit = np.asarray(h.hit)
    C, A, R, r1, r2 = f64(T.center), f64(T.axis), f64(T.R), f64(T.r1), f64(T.r2)
    A = A / np.linalg.norm(A, axis=1, keepdims=True)
    t = np.where(hit, f64(h.t), 0)
    P = f64(o) + t[:, None] * f64(d) - C
    y = np.sum(P * A, 1)
    w = np.linalg.norm(P - y[:, None] * A, axis=1) - R
    G = (w / r1) ** 2 + (y / r2) ** 2 - 1
    grad = 2 * np.hypot(w / r1**2, y / r2**2)
    return np.where(hit, np.abs(G) / grad / (size + np.linalg.norm(f64(d), axis=1) * t), 0)


# Rays within rounding of tangency (offsets 1e-1 .. 1e3 of the dtype's
# epsilon, times the size): hit or miss is a toss-up there, but a hit must
# lie on the surface. Before 4358d68 the polish could not settle there: a
# root the sign test found beyond the reach of g's extremum left it
# creeping towards the tangent point, and Newton steps on the rounding
# noise of g and g' sent it to the piece's far end (hits up to 4% of L off
# the surface, on 0.03-0.5% of such rays).


@pytest.mark.parametrize("dtype", DTYPES)
def test_hits_of_rays_grazing_an_equator_along_the_axis_lie_on_the_surface(dtype):
    rng = np.random.default_rng(5)
    n = 4000
    C, A, R, r1, r2, size, rhat, _ = _grazing_tori(rng, n)
    offset = np.finfo(dtype).eps * 10 ** rng.uniform(-1, 2, n) * size * rng.choice([-1, 1], n)
    rho = np.where(rng.random(n) < 0.5, R + r1, R - r1) + offset
    sign = rng.choice([-1.0, 1.0], n)
    o = (C + rho[:, None] * rhat - (sign * rng.uniform(2, 5, n) * size)[:, None] * A).astype(dtype)
    d = (sign[:, None] * A).astype(dtype)
    T = Torus(C.astype(dtype), A.astype(dtype), R.astype(dtype), r1.astype(dtype), r2.astype(dtype))
    h = intersect(T, o, d)
    hit = np.asarray(h.hit)
    assert 0.2 * n < hit.sum() < 0.8 * n  # both sides of tangency are sampled
    dist = _distance_over_L(T, o, d, h, size)
    assert dist.max() <= TOL[dtype], (dist.max(), int(np.sum(dist > TOL[dtype])))


@pytest.mark.parametrize("segment", [False, True], ids=["full", "segment"])
@pytest.mark.parametrize("dtype", DTYPES)
def test_hits_of_rays_tangent_anywhere_lie_on_the_surface(dtype, segment):
    # Tangent at a random surface point, in a random tangent direction, from
    # 0.5 to 1000 sizes away, with direction lengths 1e-3 .. 1e3; on a
    # segment (which polishes every piece), inside its angular range.
    rng = np.random.default_rng(6)
    n = 60000
    C, A, R, r1, r2, size, rhat, seg = _grazing_tori(rng, n, segment)
    seg = {k: v.astype(dtype) for k, v in seg.items()}
    th = rng.uniform(0, 2 * np.pi, n)
    P0 = C + (R + r1 * np.cos(th))[:, None] * rhat + (r2 * np.sin(th))[:, None] * A
    nrm = (np.cos(th) / r1)[:, None] * rhat + (np.sin(th) / r2)[:, None] * A
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    tang = rng.normal(size=(n, 3))
    tang -= np.sum(tang * nrm, 1)[:, None] * nrm
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    offset = np.finfo(dtype).eps * 10 ** rng.uniform(-1, 3, n) * size * rng.choice([-1, 1], n)
    o = P0 + offset[:, None] * nrm - (size * 10 ** rng.uniform(-0.3, 3, n))[:, None] * tang
    o, d = o.astype(dtype), (tang * 10 ** rng.uniform(-3, 3, n)[:, None]).astype(dtype)
    T = Torus(C.astype(dtype), A.astype(dtype), R.astype(dtype), r1.astype(dtype), r2.astype(dtype), **seg)
    h = intersect(T, o, d)
    assert 0.2 * n < np.sum(h.hit) < 0.9 * n
    dist = _distance_over_L(T, o, d, h, size)
    assert dist.max() <= TOL[dtype], (dist.max(), int(np.sum(dist > TOL[dtype])))


def test_default_dtype_is_float32_and_x64_untouched():
    T = Torus.circular(jnp.zeros(3, jnp.float32), jnp.array([0, 0, 1.0], jnp.float32), 1.0, 0.3)
    h = intersect(T, jnp.array([-5, 0, 0], jnp.float32), jnp.array([1, 0, 0], jnp.float32))
    assert h.t.dtype == jnp.float32
    assert jax.config.read("jax_enable_x64")  # conftest's choice, not the library's


@pytest.mark.parametrize(
    "ray",
    [
        ([np.nan, 0, 0], [1, 0, 0]),
        ([-5, 0, 0], [np.inf, 0, 0]),
        ([-5, 0, 0], [0, 0, 0]),
        ([np.inf, 0, 0], [1, 0, 0]),
        ([-5, 0, 0], [np.nan, 1, 0]),
    ],
)
@pytest.mark.parametrize("jit", [False, True])
def test_bad_rays_give_clean_misses(ray, jit):
    T = _torus(np.float64)
    f = jax.jit(intersect) if jit else intersect
    h = f(T, np.array(ray[0], float), np.array(ray[1], float))
    assert not bool(h.hit)
    assert float(h.t) == math.inf
    for leaf in (h.point, h.normal):
        assert np.all(np.asarray(leaf) == 0)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(center=[np.nan, 0, 0]), "center"),
        (dict(axis=[0, 0, 0]), "axis"),
        (dict(axis=[0, np.inf, 1]), "axis"),
        (dict(R=0.0), "R"),
        (dict(R=-1.0), "R"),
        (dict(r1=0.0), "r1"),
        (dict(r2=-0.1), "r2"),
        (dict(r2=np.nan), "r2"),
        (dict(ref_dir=[0, 0, 1], sweep=1.0), "ref_dir"),
        (dict(ref_dir=[1, 0, 0], sweep=0.0), "sweep"),
        (dict(ref_dir=[1, 0, 0], sweep=7.0), "sweep"),
        (dict(ref_dir=[1, 0, 0]), "sweep"),
    ],
)
def test_invalid_torus_raises_naming_the_field(kwargs, field):
    base = dict(center=[0, 0, 0], axis=[0, 0, 1], R=1.0, r1=0.2, r2=0.2)
    base.update(kwargs)
    with pytest.raises(ValueError, match=field):
        Torus(**{k: np.asarray(v, float) for k, v in base.items()})


def test_bad_shapes_raise():
    T = _torus(np.float64)
    with pytest.raises(ValueError, match="origins"):
        intersect(T, np.zeros((4, 2)), np.ones((4, 3)))
    with pytest.raises(ValueError, match="directions"):
        intersect(T, np.zeros((4, 3)), np.ones(3 * 4))
    with pytest.raises(ValueError, match="broadcast"):
        intersect(T, np.zeros((4, 3)), np.ones((5, 3)))
    with pytest.raises(ValueError, match="center"):
        Torus(np.zeros(2), np.array([0, 0, 1.0]), 1.0, 0.1, 0.1)


def test_complex_inputs_raise_rather_than_lose_their_imaginary_parts():
    T = _torus(np.float64)
    o, d = np.zeros((4, 3)), np.ones((4, 3))
    with pytest.raises(TypeError, match="intersect: inputs must be real"):
        intersect(T, o.astype(complex), d)
    with pytest.raises(TypeError, match="raycast: inputs must be real"):
        torusfit.raycast(T, o, d.astype(complex))
    with pytest.raises(TypeError, match="Torus.R"):
        Torus(np.zeros(3), np.array([0, 0, 1.0]), 1.0 + 0j, 0.1, 0.1)
    with pytest.raises(TypeError, match="Torus.r1 must be real numbers, got 'thin'"):
        Torus(np.zeros(3), np.array([0, 0, 1.0]), 1.0, "thin", 0.1)


def test_nested_lists_are_rays_too():
    T = _torus(np.float64)
    o, d = [[-5.0, 0.0, 0.0], [-5.0, 0.0, 2.0]], [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]
    h, ref = intersect(T, o, d), intersect(T, np.asarray(o), np.asarray(d))
    assert np.array_equal(np.asarray(h.t), np.asarray(ref.t)) and np.asarray(h.hit).tolist() == [True, False]
    with pytest.raises(ValueError, match="origins"):
        intersect(T, [[0.0, 0.0]], [[1.0, 0.0, 0.0]])


def test_traced_values_are_not_checked():
    # Under jit the constructor cannot inspect values and must not fail.
    @jax.jit
    def f(R):
        return intersect(Torus.circular(jnp.zeros(3), jnp.array([0, 0, 1.0]), R, 0.25),
                         jnp.array([-5.0, 0, 0]), jnp.array([1.0, 0, 0])).t

    np.testing.assert_allclose(float(f(1.0)), 3.75, rtol=1e-13)


def test_unnormalised_axis_in_rebuilt_pytree():
    # Equinox / optimistix rebuild modules without __init__: the axis may then
    # be of any length, and ref_dir need not be perpendicular.
    T = _torus(np.float64, ref_dir=np.array([1.0, 0, 0]), sweep=math.pi / 2)
    T2 = Torus.__new__(Torus)
    object.__setattr__(T2, "center", T.center)
    object.__setattr__(T2, "axis", T.axis * 7.0)
    for name in ("R", "r1", "r2", "sweep"):
        object.__setattr__(T2, name, getattr(T, name))
    object.__setattr__(T2, "ref_dir", T.ref_dir * 2 + T.axis * 0.5)
    o = np.array([[-5, 1, 0], [1, 5, 0.0]])
    d = np.array([[1, 0, 0], [0, -1, 0.0]])
    np.testing.assert_allclose(intersect(T2, o, d).t, intersect(T, o, d).t, rtol=1e-14)


def test_batched_tori_broadcast_and_vmap():
    rng = np.random.default_rng(1)
    S = 4
    C = rng.normal(size=(S, 3))
    A = rng.normal(size=(S, 3))
    R = rng.uniform(1, 2, S)
    r1 = rng.uniform(0.1, 0.5, S)
    r2 = rng.uniform(0.1, 0.5, S)
    tori = Torus(C, A, R, r1, r2)
    assert tori.batch_shape == (S,)
    o = C[:, None, :] + rng.normal(size=(S, 7, 3)) * 5
    d = C[:, None, :] - o + rng.normal(size=(S, 7, 3))
    # Fields of shape (S,) against rays (S, 7): broadcast with a new axis.
    expanded = jax.tree.map(lambda x: x[:, None] if x.ndim == 1 else x[:, None, :], tori)
    h = intersect(expanded, o, d)
    hv = jax.vmap(intersect)(tori, o, d)
    for i in range(S):
        hi = intersect(Torus(C[i], A[i], R[i], r1[i], r2[i]), o[i], d[i])
        np.testing.assert_allclose(h.t[i], hi.t, rtol=1e-13)
        np.testing.assert_allclose(hv.t[i], hi.t, rtol=1e-13)
        np.testing.assert_allclose(hv.normal[i], hi.normal, atol=1e-12)
    assert np.isfinite(np.asarray(h.t)).any()


def test_volume_and_size():
    T = _torus(np.float64, R=2.0, r1=0.5, r2=0.25)
    np.testing.assert_allclose(float(T.volume()), 2 * math.pi**2 * 2 * 0.5 * 0.25)
    np.testing.assert_allclose(float(T.size), 2.5)
    half = _torus(np.float64, R=2.0, r1=0.5, r2=0.25, ref_dir=np.array([1.0, 0, 0]), sweep=math.pi)
    np.testing.assert_allclose(float(half.volume()), math.pi**2 * 2 * 0.5 * 0.25)
    assert half.is_segment and not T.is_segment


def test_public_api():
    assert torusfit.Hit is not None and callable(torusfit.intersect)


@pytest.mark.parametrize("k", [2, 3])
def test_threaded_parts_match_one_loop(k):
    # Concrete batches on the CPU run as one part per core, each from its own
    # thread (the last part overlapping the one before), then joined: the
    # same hits, bit for bit, as one loop over the whole batch, here with a
    # shared origin broadcast to an image of rays.
    from torusfit import _intersect

    h, w = 211, 331  # 69,841 rays: the parts do not divide it
    rng = np.random.default_rng(5)
    T = _torus(np.float32, r1=0.3)
    o = np.array([0.3, -4.0, 1.5], np.float32)
    d = (rng.normal(size=(h, w, 3)) * 0.3 + [0.0, 1.0, -0.3]).astype(np.float32)
    args, shape, _ = _intersect._prepare(T, o, d, 0.0, math.inf, "test")
    n = h * w
    threaded = _intersect._threaded_hit(shape, n, k, args)
    one = _intersect._tiled_hit(shape, n, args)
    assert 0.1 < float(np.mean(one.hit)) < 0.9
    for name in ("t", "hit", "point", "normal"):
        a, b = np.asarray(getattr(threaded, name)), np.asarray(getattr(one, name))
        assert a.shape == b.shape == shape + ((3,) if name in ("point", "normal") else ())
        np.testing.assert_array_equal(a, b, err_msg=name)


@pytest.mark.parametrize("dtype", DTYPES)
def test_tiled_batches_match_the_single_pass_kernel(dtype):
    # Above two tiles, rays against one torus run in a loop over equal tiles
    # (each a multiple of the vector width, the last overlapping the one
    # before), from one thread per core; rays given
    # their own t_max take the single-pass kernel. Both must give the same hits.
    from torusfit._intersect import _TILE

    n = 2 * _TILE + 1234
    rng = np.random.default_rng(3)
    T = _torus(dtype, r1=0.3)
    o = (rng.normal(size=(n, 3)) * 2.5).astype(dtype)
    d = (rng.normal(size=(n, 3)) * 0.5 - 0.2 * o).astype(dtype)
    tiled = intersect(T, o, d)
    single = intersect(T, o, d, t_max=np.full(n, np.inf, dtype))
    assert 0.1 < float(np.mean(tiled.hit)) < 0.9
    np.testing.assert_array_equal(np.asarray(tiled.hit), np.asarray(single.hit))
    # The two programs round differently, and t of a grazing ray is
    # ill-conditioned: compare the forward error along the normal.
    h = np.asarray(single.hit)
    t1, t2 = (np.asarray(x.t, np.float64)[h] for x in (tiled, single))
    dn = np.linalg.norm(d[h].astype(np.float64), axis=-1)
    cos = np.abs(np.sum(np.asarray(single.normal, np.float64)[h] * d[h], -1)) / dn
    L = 1.3 + dn * t2
    fwd = np.abs(t1 - t2) * dn * cos / L
    assert fwd.max() <= 8 * np.finfo(dtype).eps, fwd.max()
    np.testing.assert_array_equal(np.asarray(tiled.point)[~h], 0)


def test_small_batches_of_other_sizes_share_one_compiled_kernel(monkeypatch):
    # Concrete batches of up to two tiles against one torus are padded to a
    # bucket (powers of two up to 8,192 rays, then quarters of one): batches
    # of 1,025-2,048 rays in any shape run one kernel,
    # whose hits and t are those of the kernel compiled for the batch's own
    # shape (to rounding).
    from torusfit import _intersect as I
    from torusfit._programs import store_dir

    # The test session keeps programs on disk (conftest), so the kernel is a
    # stored program: record which programs the calls ask the store for.
    assert store_dir() is not None
    keys = []
    key_of = I._hit_stored._key

    def spy(*a, **k):
        keys.append(key_of(*a, **k)[0])
        return key_of(*a, **k)

    monkeypatch.setattr(I._hit_stored, "_key", spy)

    T = _torus(np.float32, r1=0.3)
    rng = np.random.default_rng(4)
    rays = []
    for shape in [(1100,), (2, 33, 17), (1025,), (2048,), (40, 50)]:
        o = (rng.normal(size=shape + (3,)) * 2.5).astype(np.float32)
        rays.append((o, (rng.normal(size=shape + (3,)) * 0.5 - 0.2 * o).astype(np.float32)))
    hits = [intersect(T, o, d) for o, d in rays]
    assert len(keys) == 5 and len(set(keys)) == 1
    for (o, d), h in zip(rays, hits):
        assert h.t.shape == o.shape[:-1] and h.point.shape == o.shape
        if o.ndim != 4:  # the (2, 33, 17) batch only: each reference is a compilation
            continue
        args, shape, _ = I._prepare(T, o, d, 0.0, math.inf, "test")
        own = I._hit_jit(shape, *args)
        np.testing.assert_array_equal(np.asarray(h.hit), np.asarray(own.hit))
        hit = np.asarray(h.hit)
        assert 0.1 < hit.mean() < 0.9
        np.testing.assert_allclose(np.asarray(h.t)[hit], np.asarray(own.t)[hit], rtol=4e-6)
        np.testing.assert_array_equal(np.asarray(h.normal)[~hit], 0)
    sizes = (1, 1024, 1025, 2048, 2049, 8192, 8193, 33000, 65536)
    assert [I._bucket(n) for n in sizes] == [1024, 1024, 2048, 2048, 4096, 8192, 10240, 40960, 65536]
    assert len({I._bucket(n) for n in range(1, 2 * I._TILE + 1)}) == 16


def test_raycast_chunks_match_intersect_and_report_progress():
    # raycast computes chunks from one thread per core and copies each into
    # the numpy outputs; every ray must land where intersect puts it, given
    # outputs must be filled in place, and progress must count up to N.
    n, chunk = 20_288, 4096  # multiples of 64: XLA vectorises every ray alike
    rng = np.random.default_rng(11)
    T = _torus(np.float32, r1=0.3)
    o = (rng.normal(size=(n, 3)) * 0.2 + [0.0, -4.0, 1.0]).astype(np.float32)
    d = (rng.normal(size=(n, 3)) * 0.3 + [0.0, 1.0, -0.25]).astype(np.float32)
    seen = []
    t_out = np.full(n, -1.0, np.float32)
    res = torusfit.raycast(T, o, d, chunk=chunk, out={"t": t_out}, progress=lambda done, total: seen.append((done, total)))
    ref = jax.jit(intersect)(T, o, d)
    assert res["t"] is t_out
    assert 0.1 < float(np.mean(res["hit"])) < 0.9
    for name in ("t", "hit", "point", "normal"):
        np.testing.assert_array_equal(res[name], np.asarray(getattr(ref, name)), err_msg=name)
    assert [done for done, _ in seen] == [min(s + chunk, n) for s in range(0, n, chunk)]
    assert {total for _, total in seen} == {n}


@pytest.mark.parametrize("x64", [False, True])
def test_threaded_parts_follow_the_callers_x64_setting(x64):
    # The parts run from worker threads; a `with jax.enable_x64(...)` block
    # holds for its own thread only, and the workers must follow it: float64
    # rays stay float64 inside such a block, float32 outside.
    from torusfit import _intersect

    n = 2 * _intersect._TILE + 640
    rng = np.random.default_rng(8)
    o = rng.normal(size=(n, 3)) * 0.2 + [0.0, -4.0, 1.0]
    d = rng.normal(size=(n, 3)) * 0.3 + [0.0, 1.0, -0.25]
    before = jax.config.jax_enable_x64
    try:
        jax.config.update("jax_enable_x64", not x64)  # the process-wide setting, which the block overrides
        with jax.enable_x64(x64):
            T = torusfit.Torus.circular([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 1.0, 0.3)
            assert _intersect._parts(n, [o]) > 1 or torusfit._threads.cores() == 1
            h = intersect(T, o, d)
            ref = jax.jit(intersect)(T, o, d)
    finally:
        jax.config.update("jax_enable_x64", before)
    assert h.t.dtype == ref.t.dtype == (np.float64 if x64 else np.float32)
    np.testing.assert_array_equal(np.asarray(h.t), np.asarray(ref.t))
