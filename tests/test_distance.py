"""Signed point-to-torus distance: against independent references and as properties.

References never use torusfit: an mpmath polish of a dense angle grid for the
2-D ellipse, a float64 surface grid plus scipy polish in 3-D, the closed form
for circles, and float64 central differences for derivatives.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import mpmath as mp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.optimize import least_squares

from torusfit import Torus
from torusfit._distance import ellipse_signed_distance, signed_distance


# --------------------------------------------------------------------------- references


def mp_ellipse_signed_distance(u, y, a, b, n=4096, dps=40):
    """Dense float64 grid of the angle, then safeguarded mpmath Newton on the
    stationarity condition around each of the best grid minima."""
    mp.mp.dps = dps
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    h = 2 * np.pi / n
    out = np.empty(len(u))
    for i in range(len(u)):
        U, Y, A, B = (mp.mpf(float(v[i])) for v in (u, y, a, b))
        d2 = (a[i] * np.cos(th) - u[i]) ** 2 + (b[i] * np.sin(th) - y[i]) ** 2
        loc = np.where((d2 <= np.roll(d2, 1)) & (d2 <= np.roll(d2, -1)))[0]
        loc = loc[np.argsort(d2[loc])][:4]

        def dist2(t):
            return (A * mp.cos(t) - U) ** 2 + (B * mp.sin(t) - Y) ** 2

        def g(t):  # half the derivative of dist2
            return (B * B - A * A) * mp.sin(t) * mp.cos(t) + U * A * mp.sin(t) - Y * B * mp.cos(t)

        def dg(t):
            return (B * B - A * A) * mp.cos(2 * t) + U * A * mp.cos(t) + Y * B * mp.sin(t)

        best = None
        for j in loc:
            lo, hi, t = mp.mpf(th[j] - h), mp.mpf(th[j] + h), mp.mpf(th[j])
            if g(lo) <= 0 <= g(hi):
                for _ in range(200):
                    gt = g(t)
                    lo, hi = (t, hi) if gt < 0 else (lo, t)
                    dgt = dg(t)
                    tn = t - gt / dgt if dgt != 0 else (lo + hi) / 2
                    if not lo <= tn <= hi:
                        tn = (lo + hi) / 2
                    done = abs(tn - t) < mp.mpf(10) ** (5 - dps) * max(1, abs(t))
                    t = tn
                    if done:
                        break
            for tt in (t, mp.mpf(th[j])):
                v = dist2(tt)
                best = v if best is None or v < best else best
        inside = (U / A) ** 2 + (Y / B) ** 2 < 1
        out[i] = float(mp.sqrt(best) * (-1 if inside else 1))
    return out


def np_frame(axis):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    t = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(axis, t)
    e1 /= np.linalg.norm(e1)
    return axis, e1, np.cross(axis, e1)


def np_surface(center, axis, R, r1, r2, phi, theta):
    """Surface point and unit outward normal at angles (phi about the axis, theta in the tube)."""
    a, e1, e2 = np_frame(axis)
    radial = np.cos(phi)[..., None] * e1 + np.sin(phi)[..., None] * e2
    p = center + (R + r1 * np.cos(theta))[..., None] * radial + (r2 * np.sin(theta))[..., None] * a
    n = (np.cos(theta) / r1)[..., None] * radial + (np.sin(theta) / r2)[..., None] * a
    return p, n / np.linalg.norm(n, axis=-1, keepdims=True)


def np_implicit(center, axis, R, r1, r2, p):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    q = p - center
    y = q @ a
    rho = np.linalg.norm(q - y[:, None] * a, axis=1)
    return ((rho - R) / r1) ** 2 + (y / r2) ** 2 - 1


def brute_force_3d(center, axis, R, r1, r2, points, n=160):
    """float64 dense (phi, theta) surface grid, then a Levenberg-Marquardt polish of the best cell."""
    phi, theta = (g.ravel() for g in np.meshgrid(*2 * [np.linspace(0, 2 * np.pi, n, endpoint=False)]))
    surf, _ = np_surface(center, axis, R, r1, r2, phi, theta)
    out = np.empty(len(points))
    for i, p in enumerate(points):
        d2 = np.sum((surf - p) ** 2, axis=1)
        best = np.inf
        for j in np.argsort(d2)[:3]:
            r = least_squares(
                lambda x: np_surface(center, axis, R, r1, r2, np.array(x[0]), np.array(x[1]))[0] - p,
                [phi[j], theta[j]], method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15,
            )
            best = min(best, 2 * r.cost, d2[j])
        out[i] = np.sqrt(best)
    return out * np.sign(np_implicit(center, axis, R, r1, r2, points))


# --------------------------------------------------------------------------- cases


def ellipse_cases(n, seed):
    """Points of every kind: general, on either axis, at the centre, near the
    curve, near the evolute's cusps; eccentricities up to 100."""
    rng = np.random.default_rng(seed)
    a = 10 ** rng.uniform(-1, 1, n)
    b = a * 10 ** rng.uniform(-2, 2, n)
    big = np.maximum(a, b)
    scale = 10 ** rng.uniform(-6, 2, n) * big
    kind = np.arange(n) % 6
    u = rng.normal(size=n) * scale
    y = rng.normal(size=n) * scale
    u = np.where(kind == 1, 0, u)
    y = np.where(kind == 2, 0, y)
    u = np.where(kind == 3, 0, u)
    y = np.where(kind == 3, 0, y)
    th = rng.uniform(0, 2 * np.pi, n)
    eps = rng.normal(size=n) * 10 ** rng.uniform(-8, -1, n) * big
    u = np.where(kind == 4, (a + eps) * np.cos(th), u)
    y = np.where(kind == 4, (b + eps) * np.sin(th), y)
    # cusps of the evolute on the major axis: ((a^2 - b^2) / a, 0) for a > b
    cusp = (a**2 - b**2) / a
    off = rng.normal(size=(2, n)) * 10 ** rng.uniform(-6, 0, n) * np.minimum(a, b)
    u = np.where((kind == 5) & (a > b), cusp + off[0], u)
    y = np.where((kind == 5) & (a > b), off[1], y)
    u = np.where((kind == 5) & (a <= b), off[0], u)
    y = np.where((kind == 5) & (a <= b), (b**2 - a**2) / b + off[1], y)
    return u, y, a, b


@pytest.fixture(scope="module")
def ellipse_table():
    u, y, a, b = ellipse_cases(180, seed=1)
    return u, y, a, b, mp_ellipse_signed_distance(u, y, a, b)


# --------------------------------------------------------------------------- accuracy


@pytest.mark.parametrize("dtype, tol", [(jnp.float64, 4e-15), (jnp.float32, 1e-6)])
def test_ellipse_distance_matches_mpmath(ellipse_table, dtype, tol):
    u, y, a, b, ref = ellipse_table
    args = [np.asarray(x, dtype) for x in (u, y, a, b)]
    # the reference sees exactly the rounded inputs the library sees
    ref = ref if dtype == jnp.float64 else mp_ellipse_signed_distance(*(x.astype(float) for x in args))
    got = np.asarray(jax.jit(ellipse_signed_distance)(*args))
    assert got.dtype == dtype
    scale = np.maximum(np.maximum(a, b), np.abs(ref))
    err = np.abs(got - ref) / scale
    assert np.all(np.isfinite(got))
    assert err.max() < tol, (err.max(), np.argmax(err))
    # the sign is right wherever the distance is resolvable
    clear = np.abs(ref) > 50 * tol * scale
    assert np.all(np.sign(got[clear]) == np.sign(ref[clear]))


def random_torus(rng, elliptical=True):
    R = 10 ** rng.uniform(-1, 1)
    r1 = R * rng.uniform(0.1, 0.7)
    r2 = r1 * (rng.uniform(0.4, 2.5) if elliptical else 1.0)
    axis = rng.normal(size=3)
    center = rng.normal(size=3) * R
    return center, axis, R, r1, r2


def test_torus_distance_matches_3d_brute_force():
    rng = np.random.default_rng(2)
    for _ in range(2):
        center, axis, R, r1, r2 = random_torus(rng)
        size = R + max(r1, r2)
        pts = center + rng.normal(size=(12, 3)) * size * rng.choice([0.2, 0.7, 1.5], size=(12, 1))
        ref = brute_force_3d(center, axis, R, r1, r2, pts)
        got = signed_distance(Torus(center, axis, R, r1, r2), pts)
        np.testing.assert_allclose(np.asarray(got), ref, rtol=0, atol=1e-9 * size)


def test_circular_matches_closed_form():
    rng = np.random.default_rng(3)
    center, axis, R, r, _ = random_torus(rng, elliptical=False)
    pts = center + rng.normal(size=(500, 3)) * 2 * R
    a = axis / np.linalg.norm(axis)
    q = pts - center
    y = q @ a
    rho = np.sqrt(np.sum(np.cross(a, q) ** 2, axis=1))
    ref = np.hypot(rho - R, y) - r
    for dtype, tol in ((np.float64, 1e-14), (np.float32, 1e-6)):
        t = Torus.circular(center.astype(dtype), axis.astype(dtype), dtype(R), dtype(r))
        got = np.asarray(signed_distance(t, pts.astype(dtype)))
        assert got.dtype == dtype
        np.testing.assert_allclose(got, ref, rtol=0, atol=tol * 3 * R)


def test_special_points_values():
    """On the axis (rho = 0), the tube's centre circle, the section's axes."""
    t = Torus([0.0, 0, 0], [0, 0, 1.0], 2.0, 0.5, 0.25)
    pts = jnp.array([[0, 0, 0], [0, 0, 3.0], [2.0, 0, 0], [2.0, 0, 0.1], [2.3, 0, 0], [0, 2.0, 0.25], [0, 3.0, 0]])
    got = np.asarray(signed_distance(t, pts))
    # nearest to the centre of the section: the ends of the axial semi-axis
    assert got[2] == pytest.approx(-0.25, abs=1e-14)
    assert got[3] == pytest.approx(-0.15, abs=1e-14)
    assert got[5] == pytest.approx(0.0, abs=1e-14)
    assert got[6] == pytest.approx(0.5, abs=1e-14)
    # on the radial semi-axis inside the evolute: Eberly's closed form
    x0 = 0.5**2 * 0.3 / (0.5**2 - 0.25**2)
    x1 = 0.25 * np.sqrt(1 - (x0 / 0.5) ** 2)
    assert got[4] == pytest.approx(-np.hypot(x0 - 0.3, x1), abs=1e-14)
    # on the axis every meridian plane is nearest; the 2-D reference decides
    ref = mp_ellipse_signed_distance(np.array([-2.0, -2.0]), np.array([0.0, 3.0]), np.array([0.5] * 2), np.array([0.25] * 2))
    np.testing.assert_allclose(got[:2], ref, atol=1e-14)


# --------------------------------------------------------------------------- properties

finite = dict(allow_nan=False, allow_infinity=False)


def rotation(q):
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


_sd = jax.jit(signed_distance)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    quat=st.lists(st.floats(-1, 1, **finite), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1),
    shift=st.lists(st.floats(-100, 100, **finite), min_size=3, max_size=3),
)
def test_rigid_motion_invariance(seed, quat, shift):
    rng = np.random.default_rng(seed)
    center, axis, R, r1, r2 = random_torus(rng)
    pts = center + rng.normal(size=(64, 3)) * 2 * R
    Q, s = rotation(quat), np.asarray(shift)
    d0 = _sd(Torus(center, axis, R, r1, r2), pts)
    d1 = _sd(Torus(Q @ center + s, Q @ axis, R, r1, r2), pts @ Q.T + s)
    scale = R + max(r1, r2) + np.abs(s).max()
    np.testing.assert_allclose(d1, d0, rtol=0, atol=1e-12 * scale)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), k=st.floats(1e-3, 1e3))
def test_scale_equivariance(seed, k):
    rng = np.random.default_rng(seed)
    center, axis, R, r1, r2 = random_torus(rng)
    pts = center + rng.normal(size=(64, 3)) * 2 * R
    d0 = _sd(Torus(center, axis, R, r1, r2), pts)
    d1 = _sd(Torus(k * center, axis, k * R, k * r1, k * r2), k * pts)
    np.testing.assert_allclose(d1, k * d0, rtol=1e-12, atol=1e-13 * k * R)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), frac=st.floats(-0.9, 0.9))
def test_offset_along_normal_is_the_distance(seed, frac):
    """A surface point moved by t along its normal is |t| away: for any t
    outside (the tube's section is convex; t is capped so the point stays on
    its side of the axis) and inside up to the section's least radius of
    curvature (Blaschke's rolling theorem)."""
    rng = np.random.default_rng(seed)
    center, axis, R, r1, r2 = random_torus(rng)
    phi, theta = rng.uniform(0, 2 * np.pi, (2, 32))
    p, n = np_surface(center, axis, R, r1, r2, phi, theta)
    reach = min(r1**2 / r2, r2**2 / r1) if frac < 0 else 0.4 * (R - r1)
    t = frac * reach
    for dtype, tol in ((np.float64, 1e-12), (np.float32, 3e-6)):
        torus = Torus(*(np.asarray(x, dtype) for x in (center, axis, R, r1, r2)))
        got = np.asarray(_sd(torus, (p + t * n).astype(dtype)))
        np.testing.assert_allclose(got, t, rtol=0, atol=tol * (R + max(r1, r2) + np.abs(center).max()))


def test_unnormalised_axis_in_rebuilt_pytree():
    rng = np.random.default_rng(4)
    center, axis, R, r1, r2 = random_torus(rng)
    t = Torus(center, axis, R, r1, r2)
    t3 = eqx.tree_at(lambda m: m.axis, t, 3.7 * t.axis)
    pts = center + rng.normal(size=(50, 3)) * R
    np.testing.assert_allclose(signed_distance(t3, pts), signed_distance(t, pts), rtol=1e-13, atol=1e-14)


def test_batch_broadcasting_and_vmap():
    rng = np.random.default_rng(5)
    tori = [random_torus(rng) for _ in range(4)]
    stacked = Torus(*(np.stack([np.asarray(t[i], float) for t in tori]) for i in range(5)))
    pts = rng.normal(size=(7, 4, 3))
    got = signed_distance(stacked, pts)
    assert got.shape == (7, 4)
    for j, t in enumerate(tori):
        np.testing.assert_array_equal(got[:, j], signed_distance(Torus(*t), pts[:, j]))
    via_vmap = jax.vmap(signed_distance, in_axes=(0, 1), out_axes=1)(stacked, pts)
    np.testing.assert_allclose(via_vmap, got, rtol=1e-15, atol=1e-15)


# --------------------------------------------------------------------------- derivatives


def torus_from_vector(x):
    return Torus(x[0:3], x[3:6], x[6], x[7], x[8])


def test_bad_points_raise_naming_them():
    T = Torus([0.0, 0, 0], [0, 0, 1.0], 1.0, 0.3, 0.3)
    with pytest.raises(ValueError, match=r"points must have shape \(\.\.\., 3\), got \(5, 2\)"):
        signed_distance(T, np.zeros((5, 2)))
    with pytest.raises(TypeError, match="signed_distance: inputs must be real"):
        signed_distance(T, np.zeros((5, 3), complex))
    assert float(signed_distance(T, np.array([[2, 0, 0]]))[0]) == pytest.approx(0.7)  # integers are points


def test_gradients_match_finite_differences():
    rng = np.random.default_rng(6)
    center, axis, R, r1, r2 = random_torus(rng)
    axis = axis / np.linalg.norm(axis)
    x0 = np.concatenate([center, axis, [R, r1, r2]])
    pts = center + rng.normal(size=(20, 3)) * 1.5 * R

    def f(x, p):
        return signed_distance(torus_from_vector(x), p)

    f = jax.jit(f)
    J = np.asarray(jax.jacfwd(f)(x0, pts))
    Jr = np.asarray(jax.jacrev(f)(x0, pts))
    Jp = np.asarray(jax.vmap(jax.grad(lambda p: f(x0, p)))(pts))
    h = 1e-6 * R
    Jfd = np.stack([(np.asarray(f(x0 + h * e, pts)) - np.asarray(f(x0 - h * e, pts))) / (2 * h) for e in np.eye(9)], 1)
    Jpfd = np.stack(
        [(np.asarray(f(x0, pts + h * e)) - np.asarray(f(x0, pts - h * e))) / (2 * h) for e in np.eye(3)], 1
    )
    np.testing.assert_allclose(J, Jfd, atol=1e-7)
    np.testing.assert_allclose(Jr, J, atol=1e-14)
    np.testing.assert_allclose(Jp, Jpfd, atol=1e-7)
    # the gradient with respect to the point is the unit normal
    np.testing.assert_allclose(np.linalg.norm(Jp, axis=1), 1, atol=1e-12)


def test_second_derivatives_match_the_reference():
    # A fit's implicit derivative takes the residuals' second derivatives:
    # the Hessian in (u, y, a, b) against central second differences of the
    # mpmath distance, at points off the evolute (outside, and inside by up
    # to half the smallest radius of curvature), eccentricities up to 5.
    rng = np.random.default_rng(8)
    a, b = rng.uniform(0.2, 1.0, (2, 6))
    a[:2] = 5 * b[:2]  # flat ones
    phi = rng.uniform(0, 2 * np.pi, 6)
    foot = np.stack([a * np.cos(phi), b * np.sin(phi)], 1)
    normal = np.stack([b * np.cos(phi), a * np.sin(phi)], 1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    rho_min = np.minimum(a, b) ** 2 / np.maximum(a, b)
    offset = np.concatenate([[-0.5, 0.8], rng.uniform(-0.5, 2.0, 4)]) * np.where(np.arange(6) < 2, rho_min, 1)
    x = np.concatenate([foot + offset[:, None] * normal, a[:, None], b[:, None]], 1)  # (u, y, a, b) per row

    hess = np.asarray(jax.vmap(jax.hessian(lambda v: ellipse_signed_distance(*v)))(jnp.asarray(x)))
    h = 1e-4
    eye = np.eye(4) * h
    for k in range(len(x)):
        def f(*shifts):
            v = x[k] + sum(shifts, np.zeros(4))
            return mp_ellipse_signed_distance(*(np.array([c]) for c in v))[0]

        ref = np.empty((4, 4))
        for i in range(4):
            for j in range(i, 4):
                ref[i, j] = ref[j, i] = (f(eye[i], eye[j]) - f(eye[i], -eye[j]) - f(-eye[i], eye[j])
                                         + f(-eye[i], -eye[j])) / (4 * h * h)
        np.testing.assert_allclose(hess[k], ref, atol=2e-5 * max(1.0, np.abs(ref).max()), err_msg=str(x[k]))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
@pytest.mark.parametrize("r2", [0.5, 0.25, 0.8])
def test_gradients_finite_at_special_points(dtype, r2):
    t = Torus(*(jnp.asarray(x, dtype) for x in ([0.0, 0, 0], [0, 0, 1.0], 2.0, 0.5, r2)))
    pts = jnp.asarray(
        [
            [0, 0, 0],  # on the axis, at the centre
            [0, 0, 1.0],  # on the axis
            [2.0, 0, 0],  # the tube's centre circle (ellipse centre)
            [2.5, 0, 0],  # on the surface, on the radial semi-axis
            [0, 2.0, r2],  # on the surface, on the axial semi-axis
            [2.2, 0, 0],  # on the radial axis, inside
            [2.0, 0, 0.1],  # on the axial axis, inside
            [2.0 + 0.5 * np.cos(1.0), 0, r2 * np.sin(1.0)],  # on the surface, generic
        ],
        dtype,
    )
    grads = jax.vmap(jax.grad(signed_distance, argnums=(0, 1)), in_axes=(None, 0))(t, pts)
    for leaf in jax.tree_util.tree_leaves(grads):
        assert leaf.dtype == dtype
        assert np.all(np.isfinite(np.asarray(leaf)))
    jac = jax.jacfwd(signed_distance)(t, pts)
    for leaf in jax.tree_util.tree_leaves(jac):
        assert np.all(np.isfinite(np.asarray(leaf)))


# --------------------------------------------------------------------------- the point fit's residuals


@pytest.mark.parametrize("circular", [True, False])
def test_point_fit_residuals_match_the_references(circular):
    # fit_points' residuals take the points as x/y/z components and, for the
    # circular model, the distance in closed form: the same references.
    from torusfit._fit._residuals import point_residuals

    rng = np.random.default_rng(11)
    center, axis, R, r1, r2 = random_torus(rng, elliptical=not circular)
    if circular:
        r2 = r1
    size = R + max(r1, r2)
    pts = center + rng.normal(size=(40, 3)) * size * rng.choice([0.2, 0.7, 1.5], size=(40, 1))
    valid = np.arange(40) % 7 != 3
    pts[~valid] = np.nan  # never reach the result
    t = Torus(center, axis, R, r1, r2)
    got = np.asarray(point_residuals(t, tuple(jnp.asarray(pts.T)), jnp.asarray(valid), circular=circular))
    ref = brute_force_3d(center, axis, R, r1, r2, pts[valid])
    np.testing.assert_array_equal(got[~valid], 0)
    np.testing.assert_allclose(got[valid], ref, rtol=0, atol=1e-9 * size)

    # Derivatives with respect to every field: float64 central differences,
    # and finite on the tube's centre circle and on the axis.
    x0 = np.concatenate([center, axis / np.linalg.norm(axis), [R, r1, r2]])

    def f(x, p):
        tx = torus_from_vector(x)
        if circular:
            tx = Torus(tx.center, tx.axis, tx.R, tx.r1, tx.r1)
        return point_residuals(tx, tuple(p.T), jnp.ones(p.shape[0], bool), circular=circular)

    p = jnp.asarray(pts[valid][:12])
    J = np.asarray(jax.jacfwd(f)(x0, p))
    h = 1e-6 * R
    Jfd = np.stack([(np.asarray(f(x0 + h * e, p)) - np.asarray(f(x0 - h * e, p))) / (2 * h) for e in np.eye(9)], 1)
    np.testing.assert_allclose(J, Jfd, atol=1e-7)
    a = axis / np.linalg.norm(axis)
    e1 = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
    special = jnp.asarray(np.stack([center + R * e1 / np.linalg.norm(e1), center, center + r2 * a]))
    assert np.all(np.isfinite(np.asarray(jax.jacfwd(f)(x0, special))))
