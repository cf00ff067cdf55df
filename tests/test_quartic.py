"""torusfit._quartic: the root-isolation helpers, against mpmath."""

import mpmath
import numpy as np
import pytest

from torusfit._quartic import cbrt_upper, quartic_breakpoints

DTYPES = [np.float32, np.float64]


@pytest.mark.parametrize("dtype", DTYPES)
def test_cbrt_upper_bounds_the_cube_root_within_a_third_of_a_percent(dtype):
    rng = np.random.default_rng(0)
    top = 30 if dtype == np.float32 else 300
    r = np.concatenate([[1.0, 8.0, 0.125, 3.0], 10.0 ** rng.uniform(-top, top, 2000)]).astype(dtype)
    u = np.asarray(cbrt_upper(r))
    assert u.dtype == dtype
    mpmath.mp.dps = 30
    rel = np.array([float((mpmath.mpf(float(ui)) - mpmath.cbrt(mpmath.mpf(float(ri)))) / mpmath.cbrt(mpmath.mpf(float(ri))))
                    for ri, ui in zip(r, u)])
    assert rel.min() >= 0, f"below the root at r = {r[np.argmin(rel)]!r} (rel {rel.min():.2e})"
    assert rel.max() <= 3e-3, f"loose at r = {r[np.argmax(rel)]!r} (rel {rel.max():.2e})"


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("C", [0.0, 1e-7, 1e-4])
def test_critical_point_of_a_cubic_flat_derivative(dtype, C):
    # F = x^4 + C x^2 - s x: F'' = 12 x^2 + 2 C has a double (C = 0) or no real
    # root, so F' = 4 x^3 + 2 C x - s is cubic-flat about 0 and its one root
    # lies far out of reach of a quadratic model there. A start from the
    # inflection point took a third of the way per Newton step and left the
    # critical point 3x off after five steps.
    s = 10.0 ** np.linspace(-6, 0, 13)
    n = len(s)
    lo, hi = np.full(n, -0.5, dtype), np.full(n, 3.0, dtype)
    z = np.zeros(n, dtype)
    m1, i1, m2, i2, m3 = (np.asarray(x, np.float64) for x in
                          quartic_breakpoints(z, np.full(n, C, dtype), (-s).astype(dtype), lo, hi, 5))
    mpmath.mp.dps = 30
    for j in range(n):
        # The real root of 4 x^3 + 2 C x - s (the function is increasing).
        root = float(mpmath.findroot(lambda x: 4 * x**3 + 2 * C * x - float(dtype(s[j])), 0.5 * float(s[j]) ** (1 / 3)))
        tol = 1e-5 if dtype == np.float32 else 1e-12
        assert abs(m3[j] - root) <= tol * root, (s[j], m3[j], root)
        # No critical point below the inflection: the pieces left of it are
        # empty or monotone.
        assert m1[j] <= i1[j] <= m2[j] <= i2[j] <= m3[j]
