"""The depth residual of rays that miss the model (its continuation), against
a reference computed independently here: the ray's closest approach to the
tube by dense sampling in float64 NumPy, the half chord from the sampled
curvature there, the gap from the exact distance to a circular tube."""

import functools

import numpy as np
import pytest
import jax
import jax.numpy as jnp

import torusfit
from torusfit._fit._residuals import depth_residuals

# One worker runs the module (pyproject's --dist loadgroup): its tests
# compile the same residual programs.
pytestmark = pytest.mark.xdist_group("residuals")

R, r = 1.0, 0.3
TORUS = torusfit.Torus.circular([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], R, r)
# Rays along +x at height y above the equatorial plane, seen past the tube's
# top at the far side (x from -3): they graze the top at y = r and miss above it.
X0 = -3.0


def _rays(heights):
    o = np.stack([np.full_like(heights, X0), np.zeros_like(heights), heights], -1)
    d = np.tile([1.0, 0.0, 0.0], (heights.size, 1))
    return o, d


def _reference(height, depth):
    """The continuation from first principles: ``t_c`` minimises
    ``q = ((rho - R)^2 + y^2) / r^2`` along the ray (dense samples near the
    far tube, then a parabola through the best three); the half chord is
    ``h = sqrt(2 (q_min - 1) / q'')``, softened to ``sqrt(h^2 + s^2) - s``;
    the gap is ``|(rho - R, y)| - r``."""
    t = np.linspace(-X0 + 0.2, -X0 + 2.0, 200001)  # around the tube at x = +1
    rho = np.abs(X0 + t)
    q = ((rho - R) ** 2 + height**2) / r**2
    i = int(np.argmin(q))
    h = t[1] - t[0]
    q2 = (q[i + 1] - 2 * q[i] + q[i - 1]) / h**2
    t_c = t[i] - h * (q[i + 1] - q[i - 1]) / (2 * h * h * q2)
    rho_c = abs(X0 + t_c)
    q_min = ((rho_c - R) ** 2 + height**2) / r**2
    gap = np.hypot(rho_c - R, height) - r
    soft = 0.03 * r  # the softening (CHORD_SOFT tube radii; the rays have |d| = 1)
    chord = np.sqrt(2 * (q_min - 1) / q2 + soft**2) - soft
    e = t_c - depth
    return e + (max(chord, gap) if e >= 0 else gap)


def _residuals(heights, depth):
    o, d = _rays(heights)
    z = np.full(heights.shape, depth)
    return np.asarray(depth_residuals(TORUS, jnp.asarray(o), jnp.asarray(d), jnp.asarray(z),
                                      jnp.ones(heights.shape, bool)))


@pytest.mark.parametrize("offset", [-0.02, 0.02])
def test_a_missing_ray_scores_the_reference_continuation(offset):
    # The measured point before (offset < 0: the model has to come out to the
    # ray) or beyond (offset > 0: it has to recede) the closest approach,
    # which is at t = 4 (the tube's top at x = +1).
    depth = 4.0 + offset
    heights = r + np.array([1e-4, 1e-3, 1e-2, 0.05])
    got = _residuals(heights, depth)
    want = np.array([_reference(h, depth) for h in heights])
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-9)


def test_the_continuation_pulls_a_ray_measured_in_front_towards_the_surface():
    # A grazing ray's measured point 0.02 before the tube's top: the residual
    # falls all the way as the ray comes down to the top and then into the
    # tube (the hits), and joins the hits at tangency.
    depth = 3.98
    heights = r + np.array([0.05, 0.02, 1e-2, 1e-3, 1e-4, 1e-6, -1e-6, -1e-4, -1e-3, -1e-2])
    res = _residuals(heights, depth)
    assert np.all(np.diff(res) < 0), res
    # At tangency both sides tend to t_c - depth = 0.02, as the square root
    # of the distance from it on either side.
    assert abs(res[5] - 0.02) < 1e-2 and abs(res[6] - 0.02) < 1e-2
    assert abs(res[5] - res[6]) < 10 * np.sqrt(2e-6)
    # With the radial gap alone the miss side rises as the gap, 0.05 over
    # these heights; the half chord rises 3.6 times as much.
    assert res[0] - res[5] > 3 * 0.05


def test_the_continuation_is_continuous_where_the_closest_approach_passes_the_measured_point():
    # A ray 0.01 above the tube's top (closest approach at t = 4), its
    # measured depth swept across t = 4: the half chord (0.08) before it
    # passes to the gap (0.01) over the first 1% of a tube radius beyond it,
    # rather than jumping by 0.07.
    depths = 4.0 + np.linspace(-0.006, 0.006, 241)  # steps of 5e-5
    heights = np.full(depths.shape, r + 0.01)
    o, d = _rays(heights)
    res = np.asarray(depth_residuals(TORUS, jnp.asarray(o), jnp.asarray(d), jnp.asarray(depths),
                                     jnp.ones(depths.shape, bool)))
    assert np.max(np.abs(np.diff(res))) < 0.01
    assert np.all(np.diff(res) < 0)  # a deeper measurement, a smaller residual
    np.testing.assert_allclose(res[[0, -1]], [_reference(heights[0], depths[0]), _reference(heights[-1], depths[-1])],
                               rtol=1e-6)


@jax.jit  # compiled once per size (16,387 rays, the 1,024-ray batches) for both cases
def _residuals_and_jacobian(theta, *rays):
    """``(J, r)``: the depth residuals of ``TORUS`` at the parameter vector
    ``theta`` along ``rays`` and their ``jacfwd`` Jacobian."""
    from torusfit._fit import _params

    def resid(th):
        r = depth_residuals(_params.from_theta(th, TORUS.axis, False), *rays)
        return r, r

    return jax.jacfwd(resid, has_aux=True)(theta)


@jax.jit  # (op by op, the gradient took most of the test's time; one program per size, as above)
def _depth_grad(o, d, z, v):
    """The gradient of a smooth function of the depth residuals of ``TORUS``, in the depths."""
    return jax.grad(lambda z: jnp.sum(jnp.sin(depth_residuals(TORUS, o, d, z, v))))(z)


# One worker runs both cases: they share their programs (one count of rays).
@pytest.mark.xdist_group("continuation")
@pytest.mark.parametrize("miss_share", [0.1, 0.6])
def test_the_continuation_on_the_missing_rays_alone_matches_all_rays(miss_share):
    """From 4 * MISS_MIN rays on, the continuation is evaluated on the missing
    rays gathered, in chunks of a quarter of the rays (one where few miss,
    three where 60% do; three more rays make the count not a multiple of
    four, so the last chunk is padded): the residuals, their Jacobian and
    their reverse-mode derivative with respect to the depths equal those of
    the same rays in small batches, which take the all-rays path."""
    from torusfit._fit import _params
    from torusfit._fit._residuals import MISS_MIN

    n = 4 * MISS_MIN + 3
    rng = np.random.default_rng(5)
    # Rays from a camera at z = 3 towards the torus; a share of them aimed
    # off the tube (misses), the rest at points of its top.
    phi = rng.uniform(0, 2 * np.pi, n)
    aim = np.stack([R * np.cos(phi), R * np.sin(phi), np.zeros(n)], -1)
    off = rng.random(n) < miss_share
    aim[off, :2] *= rng.choice([0.4, 1.6], off.sum())[:, None]
    o = np.tile([0.1, -0.2, 3.0], (n, 1))
    d = aim - o
    depth = rng.uniform(0.8, 1.0, n) * (1 - r / np.linalg.norm(d, axis=1))
    valid = np.ones(n, bool)
    theta = _params.to_theta(TORUS, False)

    def rays(k=None):
        """All rays, or the batch of 1,024 from ``k`` (the last one padded
        with invalid rays: one shape, one compilation)."""
        if k is None:
            return [jnp.asarray(x) for x in (o, d, depth, valid)]
        idx = np.minimum(np.arange(k, k + 1024), n - 1)
        return [jnp.asarray(x[idx]) for x in (o, d, depth)] + [jnp.asarray(k + np.arange(1024) < n)]

    def in_batches(f):
        """``f`` on each batch, cut back to the batch's own rays and joined."""
        out = [jax.tree.map(lambda x: np.asarray(x)[: n - k], f(*rays(k))) for k in range(0, n, 1024)]
        return jax.tree.map(lambda *xs: np.concatenate(xs), *out)

    J, res = _residuals_and_jacobian(theta, *rays())
    J_parts, r_parts = in_batches(lambda *a: _residuals_and_jacobian(theta, *a))
    hit = np.asarray(torusfit.intersect(TORUS, o, d).hit)
    assert 0.05 < 1 - hit.mean() < 0.7  # both regimes of the gathered path are exercised
    np.testing.assert_allclose(np.asarray(res), r_parts, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(J), J_parts, rtol=1e-4, atol=1e-5)

    g_parts = in_batches(_depth_grad)
    np.testing.assert_allclose(np.asarray(_depth_grad(*rays())), g_parts, rtol=1e-5, atol=1e-6)


def _missing_rays(n, seed, center, axis, R, r1, r2):
    """Rays past an elliptical torus off the origin (most miss it, some graze
    or cross it), with unnormalised directions, and depths within a few
    percent of a tube radius before or beyond where each ray comes closest
    to the tube (the minimum of ``q = (rho - R)^2 / r1^2 + y^2 / r2^2``
    along it, found by dense sampling in NumPy): float64 components."""
    rng = np.random.default_rng(seed)
    o = rng.normal(size=(n, 3)) * 0.3 + [0.0, -3.0, 1.0]
    d = rng.normal(size=(n, 3)) * 0.8 - o
    d *= rng.uniform(0.5, 2.0, (n, 1))
    axis = np.asarray(axis) / np.linalg.norm(axis)
    t = np.linspace(0, 2, 4001) / np.linalg.norm(d, axis=1)[:, None]
    P = o[:, None] - center + t[..., None] * d[:, None]
    y = P @ axis
    rho = np.linalg.norm(P - y[..., None] * axis, axis=-1)
    q = (rho - R) ** 2 / r1**2 + y**2 / r2**2
    t_c = t[np.arange(n), np.argmin(q, axis=1)]
    inv_dn = 1 / np.linalg.norm(d, axis=1)
    depth = t_c + rng.uniform(-0.05, 0.05, n) * min(r1, r2) * inv_dn
    return tuple(o.T), tuple(d.T), depth, inv_dn


def _q_slope_np(C, A, R, r1, r2, o, d, t, inv_dn):
    """q' and q'' along the rays at t (A unit), and the step limit, in NumPy."""
    v = d @ A
    dp = d - v[:, None] * A
    P = o - C + t[:, None] * d
    y = P @ A
    Pp = P - y[:, None] * A
    rho = np.linalg.norm(Pp, axis=1)
    drho = np.sum(Pp * dp, 1) / rho
    d2rho = (np.sum(dp * dp, 1) - drho**2) / rho
    w = rho - R
    q1 = 2 * (w * drho / r1**2 + y * v / r2**2)
    q2 = 2 * ((drho**2 + w * d2rho) / r1**2 + v**2 / r2**2)
    return q1, q2, (R + max(r1, r2)) * inv_dn


def _continuation_np(fields, frozen, o, d, depth, inv_dn):
    """The continuation of the module docstring, in NumPy, with what the
    library holds fixed under differentiation given (``frozen``: the closest
    approach's first Newton iterates, ``q''`` there, the step limit and the
    tube radius, from the unperturbed torus), so that its central differences
    are the derivative the fit's Jacobian should carry."""
    C, A, R, r1, r2 = fields
    A = A / np.linalg.norm(A)
    t0, q2, size, tube = frozen
    q1 = _q_slope_np(C, A, R, r1, r2, o, d, t0, inv_dn)[0]
    t_c = t0 + np.clip(np.where(q2 > 0, -q1 / q2, 0), -size, size)
    P = o - C + t_c[:, None] * d
    y = P @ A
    a = np.linalg.norm(P - y[:, None] * A, axis=1) - R
    q = a**2 / r1**2 + y**2 / r2**2
    gap = np.hypot(a, y) * (1 - q**-0.5) * inv_dn
    e = t_c - depth
    share = np.clip(1 + e / (0.01 * tube), 0, 1)
    soft = 0.03 * tube
    x = 2 * (q - 1) / q2
    chord = np.where((q2 > 0) & (x > 0), np.sqrt(np.maximum(x, 0) + soft**2) - soft, 0)
    return e + gap + np.maximum(chord - gap, 0) * share


def test_the_continuations_closed_form_derivatives_match_finite_differences():
    """The missing rays' continuation differentiates in closed form
    (``_miss_adjoints``, a ``custom_jvp``): its values and its Jacobian in
    the torus's nine fields match the continuation written again here in
    NumPy, by float64 central differences with the closest approach's
    iterates and curvature held where the library holds them, and JAX's own
    forward mode through the library's plain formula (``_miss_autodiff``);
    the depths' and the rays' tangents, and reverse mode, match that too."""
    from torusfit._fit._residuals import _Fields, _miss, _miss_autodiff

    torus = (np.array([0.1, -0.2, 0.3]), np.array([0.2, 0.1, 1.0]), 1.0, 0.3, 0.2)
    rays = _missing_rays(400, 11, *torus)
    o, d = (np.stack(x, 1) for x in rays[:2])
    depth, inv_dn = rays[2:]
    # The held quantities, from the unperturbed torus, in NumPy: three
    # Newton steps of the closest approach from the depth (as the library).
    C, A = torus[0], torus[1] / np.linalg.norm(torus[1])
    t0 = depth.copy()
    for _ in range(3):
        q1, q2, size = _q_slope_np(C, A, *torus[2:], o, d, t0, inv_dn)
        t0 = t0 + np.clip(np.where(q2 > 0, -q1 / q2, 0), -size, size)
    frozen = (t0, *_q_slope_np(C, A, *torus[2:], o, d, t0, inv_dn)[1:], min(torus[3:]) * inv_dn)

    with jax.enable_x64(True):
        jrays = jax.tree.map(jnp.asarray, rays)
        fields = _Fields(*map(jnp.asarray, torus))
        flat, unflatten = jax.flatten_util.ravel_pytree(fields)

        @functools.partial(jax.jit, static_argnums=1)
        def of_fields(p, fn=_miss):
            return fn(unflatten(p), *jrays)

        np.testing.assert_allclose(of_fields(flat), _continuation_np(torus, frozen, o, d, depth, inv_dn),
                                   rtol=1e-9, atol=1e-12)
        J = np.asarray(jax.jacfwd(of_fields)(flat))
        np.testing.assert_allclose(J, jax.jacfwd(lambda p: of_fields(p, _miss_autodiff))(flat), rtol=1e-10, atol=1e-12)

        def numpy_of(p):
            f = (p[:3], p[3:6], *p[6:])
            return _continuation_np(f, frozen, o, d, depth, inv_dn)

        h = 1e-6
        J_fd = np.stack([(numpy_of(np.asarray(flat) + h * e) - numpy_of(np.asarray(flat) - h * e)) / (2 * h)
                         for e in np.eye(flat.size)], -1)
        # (A ray whose step h crosses a kink of the blend or the clip differs: few.)
        close = np.all(np.abs(J_fd - J) <= 1e-6 * (1 + np.abs(J)), axis=1)
        assert close.mean() >= 0.97, close.mean()
        # The depths and the rays at once (the rays' by forward mode through the plain formula).
        args = [unflatten(flat), *jrays]
        ts = [jax.tree.map(jnp.zeros_like, args[0])] + [jax.tree.map(lambda x: 0.5 * jnp.ones_like(x), a)
                                                         for a in args[1:]]
        jvp = jax.jit(lambda f, a, t: jax.jvp(f, a, t)[1], static_argnums=0)
        np.testing.assert_allclose(jvp(_miss, args, ts), jvp(_miss_autodiff, args, ts), rtol=1e-10, atol=1e-12)
        # Reverse mode (a fit's adjoint) through the same rule.
        grad = jax.jit(lambda p, fn: jax.grad(lambda p: jnp.sum(jnp.sin(of_fields(p, fn))))(p), static_argnums=1)
        g, g_plain = grad(flat, _miss), grad(flat, _miss_autodiff)
        np.testing.assert_allclose(g, g_plain, rtol=1e-10, atol=1e-12)
