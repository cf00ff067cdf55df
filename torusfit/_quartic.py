"""Real-root isolation and polish for quartics on an interval: pure math, no torus.

Everything here is elementwise and branch-free, so it vectorises under ``vmap``
and fuses into one XLA loop. Candidates are computed for every lane and picked
with ``jnp.where``; divisions by zero only ever produce values that a ``where``
discards.
"""

from __future__ import annotations

from collections.abc import Callable

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

FloatArr = Float[Array, "..."]


def sorted_quadratic_roots(
    b: FloatArr, c: FloatArr
) -> tuple[FloatArr, FloatArr, Bool[Array, "..."]]:
    """Roots ``lo <= hi`` of the monic ``x**2 + b x + c``, without cancellation.

    Returns ``(lo, hi, real)``; where ``real`` is False the roots are set to
    the vertex ``-b/2``.
    """
    disc = 0.25 * b * b - c
    real = disc >= 0
    sq = jnp.sqrt(jnp.where(real, disc, 0))
    # The root of larger magnitude is formed without cancellation, the other
    # from Vieta's product c.
    big = -(0.5 * b + jnp.where(b >= 0, sq, -sq))
    small = jnp.where(big != 0, c / jnp.where(big != 0, big, 1), 0)
    lo, hi = jnp.minimum(big, small), jnp.maximum(big, small)
    vertex = -0.5 * b
    return jnp.where(real, lo, vertex), jnp.where(real, hi, vertex), real


def bracketed_newton(
    f_df: Callable[[FloatArr], tuple[FloatArr, FloatArr]],
    lo: FloatArr,
    hi: FloatArr,
    x: FloatArr,
    lo_negative: Bool[Array, "..."],
    n_iter: int,
) -> FloatArr:
    """Newton's method kept inside a shrinking sign-change bracket ``[lo, hi]``.

    ``lo_negative`` says which end has ``f < 0``. A Newton step that leaves the
    bracket (or is NaN) is replaced by bisection, so the iteration can never
    escape and converges quadratically once close. ``x`` is the start.
    """
    for _ in range(n_iter):
        f, df = f_df(x)
        right = (f < 0) == lo_negative  # the root lies to the right of x
        lo = jnp.where(right, x, lo)
        hi = jnp.where(right, hi, x)
        step = x - f / df
        x = jnp.where((step >= lo) & (step <= hi), step, 0.5 * (lo + hi))
    return x


def quartic_breakpoints(
    coeffs: tuple[FloatArr, FloatArr, FloatArr, FloatArr],
    lo: FloatArr,
    hi: FloatArr,
    n_iter: int,
) -> tuple[FloatArr, FloatArr, FloatArr]:
    """Points ``lo <= m1 <= m2 <= m3 <= hi`` that cut ``[lo, hi]`` into pieces on
    which the monic quartic ``x**4 + B x**3 + C x**2 + D x + E`` is monotone.

    ``coeffs`` is ``(B, C, D)`` and an unused slot (the constant term does not
    move critical points). The roots of the second derivative (closed form)
    split the interval into at most three pieces on which the derivative is
    monotone; the derivative's root in each piece (if it changes sign there) is
    found by bracketed Newton. A piece without a critical point gets its left
    end, which is harmless: it only splits a monotone piece in two.
    """
    B, C, D, _ = coeffs
    b3, c3, d3 = 0.75 * B, 0.5 * C, 0.25 * D  # F'/4 = x^3 + b3 x^2 + c3 x + d3

    def dcubic(x):
        f = ((x + b3) * x + c3) * x + d3
        df = (3 * x + 2 * b3) * x + c3
        return f, df

    # F''/12 = x^2 + (B/2) x + C/6
    i1, i2, _ = sorted_quadratic_roots(0.5 * B, C / 6)
    i1 = jnp.clip(i1, lo, hi)
    i2 = jnp.clip(i2, lo, hi)
    ends = (lo, i1, i2, hi)
    fvals = [dcubic(x)[0] for x in ends]
    mids = []
    for j in range(3):
        a, b = ends[j], ends[j + 1]
        fa, fb = fvals[j], fvals[j + 1]
        change = (fa < 0) != (fb < 0)
        # Start from the secant (regula falsi) point: on a monotone piece it
        # lies inside the bracket and is usually close.
        denom = fb - fa
        x0 = jnp.where(change & (denom != 0), a - fa * (b - a) / jnp.where(denom != 0, denom, 1), 0.5 * (a + b))
        x0 = jnp.clip(x0, a, b)
        m = bracketed_newton(dcubic, a, b, x0, fa < 0, n_iter)
        mids.append(jnp.where(change, m, a))
    return mids[0], mids[1], mids[2]
