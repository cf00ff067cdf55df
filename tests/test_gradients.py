"""Implicit derivatives of hits against float64 central differences."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from torusfit import Torus, intersect

FIELDS = ("center", "axis", "R", "r1", "r2", "origins", "directions")

# name -> (center, axis, R, r1, r2, origin, direction); all non-grazing hits.
CASES = {
    "circular": ([0.1, -0.2, 0.3], [0.1, 0.2, 1.0], 1.2, 0.3, 0.3, [3.0, 0.5, 0.4], [-1.0, 0.0, 0.0]),
    "elliptical": ([0.1, -0.2, 0.3], [0.1, 0.2, 1.0], 1.2, 0.3, 0.45, [0.1, 0.1, 5.0], [0.3, 1.0, -5.0]),
    "far_origin": ([0.0, 0.0, 0.0], [0.0, 0.3, 1.0], 1.0, 0.4, 0.25, [1e3, 2e2, 1.0], [-1e3, -2e2, -1.0]),
    "thin": ([0.5, 0.0, 0.0], [0.0, 0.0, 1.0], 1.0, 1e-3, 1e-3, [0.5, 3.0, 0.0003], [0.0, -1.0, 0.0]),
    "inner_sheet": ([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], 2.0, 0.5, 0.7, [0.3, 0.0, 0.0], [0.0, 0.0, 1.0]),
}


def _outputs(fields):
    C, A, R, r1, r2, o, d = fields
    h = intersect(Torus(C, A, R, r1, r2), o, d)
    return jnp.concatenate([h.t[None], h.point, h.normal])


def _fields(case):
    return tuple(jnp.asarray(x, jnp.float64) for x in CASES[case])


def _central_difference(fields, i, h):
    """Central differences of every output with respect to every component of
    field i, Richardson-extrapolated twice (error O(h^6)), so that a step
    large enough to keep rounding noise small is still accurate."""
    base = [np.asarray(x, np.float64) for x in fields]
    cols = []
    for j in range(base[i].size):
        def at(step):
            p = [x.copy() for x in base]
            p[i].reshape(-1)[j] += step
            return np.asarray(_outputs(tuple(jnp.asarray(x) for x in p)))

        d = [(at(h / 2**n) - at(-h / 2**n)) / (2 * h / 2**n) for n in range(3)]
        r1 = [(4 * d[n + 1] - d[n]) / 3 for n in range(2)]
        cols.append((16 * r1[1] - r1[0]) / 15)
    return np.stack(cols, -1).reshape((-1,) + base[i].shape)


@pytest.mark.parametrize("case", sorted(CASES))
def test_jacfwd_matches_central_differences(case):
    fields = _fields(case)
    out = np.asarray(_outputs(fields))
    assert np.isfinite(out[0])
    J = jax.jacfwd(_outputs)(fields)
    scale = min(CASES[case][3], CASES[case][4])
    for i, name in enumerate(FIELDS):
        # Steps well inside the region where the hit stays a smooth function.
        h = 3e-2 * scale if name != "directions" else 3e-2 * scale / max(1.0, float(out[0]))
        fd = _central_difference(fields, i, h)
        Ji = np.asarray(J[i]).reshape(fd.shape)
        err = np.abs(Ji - fd).max() / max(np.abs(fd).max(), 1e-300)
        # The differences' own rounding floor: the normal moves 1/r times
        # faster than the point, whose rounding is eps |P| (thin tori).
        floor = np.finfo(np.float64).eps * np.abs(out).max() / (h * scale)
        assert err < 1e-8 + floor, (name, err, floor)


@pytest.mark.parametrize("case", ["circular", "elliptical", "far_origin"])
def test_jvp_grad_and_jacfwd_agree(case):
    fields = _fields(case)
    J = jax.jacfwd(_outputs)(fields)
    Jr = jax.jacrev(_outputs)(fields)
    rng = np.random.default_rng(0)
    tangents = tuple(jnp.asarray(rng.normal(size=np.shape(x))) for x in fields)
    _, jv = jax.jvp(_outputs, (fields,), (tangents,))
    lin = sum(np.tensordot(np.asarray(J[i]), np.asarray(tangents[i]), axes=np.ndim(tangents[i]))
              for i in range(len(fields)))
    np.testing.assert_allclose(jv, lin, rtol=1e-10, atol=1e-12)
    for a, b in zip(J, Jr):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)
    g = jax.grad(lambda f: _outputs(f)[0])(fields)
    for a, b in zip(g, J):
        np.testing.assert_allclose(a, np.asarray(b)[0], rtol=1e-10, atol=1e-12)


def test_misses_have_zero_finite_gradients():
    C, A, R, r1, r2 = (jnp.zeros(3), jnp.array([0, 0, 1.0]), jnp.array(1.0), jnp.array(0.25), jnp.array(0.25))
    o = jnp.array([[0, 0, 5.0], [-5, 0, 0], [jnp.nan, 0, 0], [-5, 0, 0]])
    d = jnp.array([[0, 0, -1.0], [1, 0, 0], [1, 0, 0], [0, 0, 0]])

    def loss(params, o, d):
        h = intersect(Torus(*params), o, d)
        t = jnp.where(h.hit, h.t, 0)
        return jnp.sum(t) + jnp.sum(h.point) + jnp.sum(h.normal)

    params = (C, A, R, r1, r2)
    for grad in (jax.grad(loss, argnums=(0, 1, 2)), jax.jacfwd(loss, argnums=(0, 1, 2))):
        g = grad(params, o, d)
        for leaf in jax.tree.leaves(g):
            assert np.all(np.isfinite(np.asarray(leaf)))
    # Rows that miss contribute exactly zero. (Four of them, one twice: the
    # shape of the rays above, whose gradient program is compiled already.)
    rows = np.array([0, 2, 3, 0])
    g_miss = jax.grad(loss, argnums=(0, 1, 2))(params, o[rows], d[rows])
    for leaf in jax.tree.leaves(g_miss):
        assert np.all(np.asarray(leaf) == 0)


def test_float32_derivatives_are_finite_and_close():
    fields32 = tuple(jnp.asarray(x, jnp.float32) for x in CASES["elliptical"])
    fields64 = _fields("elliptical")
    J32 = jax.jacfwd(_outputs)(fields32)
    J64 = jax.jacfwd(_outputs)(fields64)
    for a, b in zip(J32, J64):
        assert a.dtype == jnp.float32
        np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-4 * math.sqrt(np.abs(np.asarray(b)).max() + 1))


def test_segment_derivatives():
    # Angles do not move the root: a segment's hit has the full torus's derivative.
    C, A, R, r1, r2, o, d = _fields("circular")
    ref = jnp.cross(A, jnp.array([1.0, 0, 0]))
    full = jax.jacfwd(lambda R: intersect(Torus(C, A, R, r1, r2), o, d).t)(R)
    T = lambda R: Torus(C, A, R, r1, r2, ref_dir=ref, sweep=jnp.asarray(2 * math.pi))  # noqa: E731
    seg = jax.jacfwd(lambda R: intersect(T(R), o, d).t)(R)
    np.testing.assert_allclose(seg, full, rtol=1e-12)
