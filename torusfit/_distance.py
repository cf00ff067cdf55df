"""Signed geometric distance from points to a torus surface.

The torus is a surface of revolution, so the nearest surface point of ``P``
lies in the meridian half-plane through ``P``: with ``y`` the height along the
axis and ``rho`` the distance from it, the 3-D problem is the 2-D distance from
``(rho - R, y)`` to the ellipse ``u**2 / r1**2 + y**2 / r2**2 == 1``.

The 2-D problem is solved as in D. Eberly, "Distance from a point to an
ellipse, an ellipsoid, or a hyperellipsoid" (2013): reflect the point into the
first quadrant, order the semi-axes ``e0 >= e1``, and find the unique root of
the Lagrange-multiplier equation inside Eberly's bracket. Eberly bisects (up
to ~1000 steps); here a fixed, small number of bracket-shrinking steps suffice,
without branches:

* the unknown is ``v = t / e1**2 + 1`` (Eberly's ``s + 1``), so a root at
  ``v ~ 0`` (points near the major axis, inside the evolute) keeps its
  relative precision and the foot point ``c1 = z1 / v`` does not cancel;
* every step proposes a Newton step on ``h(v) = S(v)**-0.5 - 1`` from the
  left end (``S`` the normalised squared length of the candidate foot point;
  ``h`` is a concave power mean of two linear functions, exactly linear when
  one coordinate dominates), a Newton step on the convex cubic-like
  ``v**2 (1 - c0**2) - z1**2`` from the right end, and a fixed-point step
  holding ``c0`` (fast near the tip of the major axis, where the other two
  are slow). Each proposal is classified by the sign of ``h`` and shrinks
  the bracket, so a wrong guess costs an iteration, never correctness.

Measured against an mpmath reference on points spread over 8 decades of
distance, eccentricities up to 1000, on the axes and at the centre: 5 steps
reach float32 round-off and 6 float64 round-off; points at the evolute's cusp
(the worst case) need 6 and 11. The loop runs 7 (float32) or 12 (float64).

Derivatives do not go through the iterations. The distance is
``n . (p - x)`` with ``n`` the unit outward normal at the closest point
``x``; its first derivatives are those with ``x`` held fixed (the envelope
theorem: exact with respect to the point and every torus field, and smooth
on the surface, where ``|p - x|`` would give NaN gradients), and ``x``
itself moves by the implicit function theorem on its normality condition,
so that second derivatives (which the implicit derivative of a fit takes)
are exact too.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._arrays import float_dtype
from ._torus import Torus

__all__ = ["signed_distance", "ellipse_signed_distance"]


def _n_iter(dtype) -> int:
    # See the module docstring: worst cases need 6 (float32), 11 (float64).
    return 7 if jnp.finfo(dtype).bits <= 32 else 12


def _safe_div(num, den):
    """``num / den`` with ``0`` where ``den == 0``; never NaN, zero gradient there."""
    ok = den != 0
    return jnp.where(ok, num / jnp.where(ok, den, 1), 0)


# Jitted so that eager calls compile the loop once per shape, not per call.
@jax.jit
def _closest_first_quadrant(y0, y1, e0, e1):
    """Closest point of the ellipse ``(x0/e0)^2 + (x1/e1)^2 = 1`` to ``(y0, y1)``.

    Requires ``y0, y1 >= 0`` and ``e0 >= e1 > 0``. Returns the normalised
    coordinates ``(c0, c1) = (x0/e0, x1/e1)``, a unit vector with ``c >= 0``.
    Not differentiated (its caller :func:`_foot` has its own derivative rule).
    """
    dtype = y0.dtype
    tiny = jnp.finfo(dtype).tiny
    e1s = e1 * e1
    z1 = y1 / e1
    A = e0 * y0 / e1s  # Eberly's r0 * z0
    # d = r0 - 1 and A - d, written without cancellation (near-circles, and
    # points near the tip of the major axis, where the foot point is touchy).
    d = (e0 - e1) * (e0 + e1) / e1s
    Amd = (e0 * (y0 - e0) + e1s) / e1s

    # Unknown v = s + 1 > 0; foot point c0 = A / (v + d), c1 = z1 / v.
    def parts(v):
        vd = v + d
        c0 = _safe_div(A, vd)
        c1 = _safe_div(z1, v)
        om0 = _safe_div(v - Amd, vd)  # 1 - c0
        om1 = _safe_div(v - z1, v)  # 1 - c1
        return c0, c1, om0, om1, vd

    def h_and_dh(v):
        # h = S^-1/2 - 1 with S = c0^2 + c1^2: concave and increasing in v
        # (a power mean of two linear functions), so a Newton step from a
        # point left of the root stays left of it, and h is near linear
        # wherever one of c0, c1 dominates.
        c0, c1, om0, om1, vd = parts(v)
        Sm1 = jnp.where(c0 >= c1, c1 * c1 - om0 * (1 + c0), c0 * c0 - om1 * (1 + c1))
        S = jnp.maximum(1 + Sm1, tiny)
        rs = jax.lax.rsqrt(S)
        h = -Sm1 * rs / (1 + S * rs)
        dh = rs * rs * rs * (_safe_div(c0 * c0, vd) + _safe_div(c1 * c1, v))
        return h, dh

    def f_and_df(v):
        # f = v^2 (1 - c0^2) - z1^2, of the sign of h: near the tip of the
        # major axis (c0 ~ 1) f is a convex cubic where h is far from linear,
        # and Newton from the right on it converges in a few steps.
        c0, _, om0, _, vd = parts(v)
        k = om0 * (1 + c0)
        f = v * v * k - z1 * z1
        df = 2 * v * k + 2 * v * v * _safe_div(c0 * c0, vd)
        return f, df

    lo = jnp.maximum(jnp.maximum(z1, Amd), 0)
    hi = jnp.maximum(jnp.hypot(A, z1), lo)

    def classify(p, lo, hi):
        p = jnp.where(jnp.isfinite(p), jnp.clip(p, lo, hi), lo)
        hp, _ = h_and_dh(p)
        return jnp.where(hp <= 0, jnp.maximum(lo, p), lo), jnp.where(hp >= 0, jnp.minimum(hi, p), hi)

    def fixed_point(v):
        # Holding c0 at its value at v and solving c1 = sqrt(1 - c0^2) for v:
        # from a point left of the root this lands right of it, and close to
        # it when c0 ~ 1 varies slowly (where the Newton steps are slow).
        c0, _, om0, _, _ = parts(v)
        return _safe_div(z1, jnp.sqrt(jnp.maximum(om0 * (1 + c0), 0)))

    def step(_, state):
        lo, hi = state
        lo, hi = classify(fixed_point(lo), lo, hi)
        hl, dhl = h_and_dh(lo)
        lo, hi = classify(lo - _safe_div(hl, dhl), lo, hi)
        fh, dfh = f_and_df(hi)
        return classify(hi - _safe_div(fh, dfh), lo, hi)

    lo, hi = jax.lax.fori_loop(0, _n_iter(dtype), step, (lo, hi))
    hl = h_and_dh(lo)[0]
    hh = h_and_dh(hi)[0]
    v = jnp.where(jnp.abs(hl) <= jnp.abs(hh), lo, hi)

    c0, c1, _, _, _ = parts(v)
    c0 = jnp.clip(c0, 0, 1)
    c1 = jnp.clip(c1, 0, 1)
    # On the major axis the root is v = max(A - d, 0) and z1 / v is 0 / 0
    # inside the evolute; there the foot point follows in closed form
    # (Eberly's y1 = 0 case). Taking it from c0 via the constraint instead
    # would cancel: for e1 << e0 the normal is very sensitive to c1.
    on_axis = z1 <= tiny * 16
    inner = Amd < 0
    ca = jnp.where(inner, _safe_div(A, d), 1)
    c0 = jnp.where(on_axis, ca, c0)
    omca = _safe_div(-Amd, d)  # 1 - A / d
    c1 = jnp.where(on_axis, jnp.where(inner, jnp.sqrt(jnp.maximum(omca * (1 + ca), 0)), 0), c1)
    # At the exact centre of a circle every direction is a foot point.
    c1 = jnp.where(on_axis & (A == 0), 1, c1)
    norm = jnp.hypot(c0, c1)
    return c0 / norm, c1 / norm


def ellipse_signed_distance(
    u: Float[ArrayLike, "*batch"],
    y: Float[ArrayLike, "*batch"],
    a: Float[ArrayLike, "*batch"],
    b: Float[ArrayLike, "*batch"],
) -> Float[Array, "*batch"]:
    """Signed distance from ``(u, y)`` to the ellipse ``(u/a)^2 + (y/b)^2 = 1``.

    Arguments (broadcast together):
        u, y: the point's coordinates, ``u`` along the semi-axis ``a``.
        a, b: the semi-axes, ``> 0``.

    Returns:
        The Euclidean distance to the nearest ellipse point, negative inside.
        First derivatives with respect to every argument are exact (envelope
        theorem) and finite everywhere, including on the curve, at the centre
        and on the axes; second derivatives are exact too (the foot point's
        by the implicit function theorem), except where the foot point is
        not unique (the evolute, where they are unbounded).
    """
    u, y, a, b = jnp.broadcast_arrays(*(jnp.asarray(x) for x in (u, y, a, b)))
    dtype = jnp.result_type(u, y, a, b, float)
    return _ellipse_distance(*(x.astype(dtype) for x in (u, y, a, b)))


@jax.custom_jvp
def _foot(u, y, a, b):
    """``(cu, cy)``, a unit vector: the ellipse's point nearest ``(u, y)`` is
    ``(a cu, b cy)``. Differentiated, it moves as the implicit function
    theorem says, on the condition that ``(u, y)`` minus that point is
    normal to the ellipse."""
    swap = b > a
    e0 = jnp.maximum(a, b)
    e1 = jnp.minimum(a, b)
    au, ay = jnp.abs(u), jnp.abs(y)
    c0, c1 = _closest_first_quadrant(jnp.where(swap, ay, au), jnp.where(swap, au, ay), e0, e1)
    cu = jnp.where(swap, c1, c0) * jnp.where(u < 0, -1, 1).astype(u.dtype)
    cy = jnp.where(swap, c0, c1) * jnp.where(y < 0, -1, 1).astype(u.dtype)
    return cu, cy


@_foot.defjvp
def _foot_jvp(primals, tangents):
    u, y, a, b = primals
    du, dy, da, db = tangents
    cu, cy = _foot(u, y, a, b)
    # With (cu, cy) = (cos phi, sin phi) the foot point F = (a cu, b cy)
    # solves g = (p - F) . dF/dphi = b cu (y - b cy) - a cy (u - a cu) = 0;
    # dg/dphi = -|dF/dphi|^2 - (p - F) . F < 0 off the evolute.
    g_phi = -(a * a * cy * cy + b * b * cu * cu) - a * cu * (u - a * cu) - b * cy * (y - b * cy)
    dg = -a * cy * du + b * cu * dy + cy * (2 * a * cu - u) * da + cu * (y - 2 * b * cy) * db
    ok = g_phi < 0
    dphi = jnp.where(ok, -dg / jnp.where(ok, g_phi, -1), 0)
    return (cu, cy), (-cy * dphi, cu * dphi)


@jax.custom_jvp
def _ellipse_distance(u, y, a, b):
    return _distance_at_foot(u, y, a, b)[0]


@_ellipse_distance.defjvp
def _ellipse_distance_jvp(primals, tangents):
    # The envelope theorem: the foot point's own motion changes the distance
    # only to second order, so the first derivatives are those at a held
    # foot point (finite everywhere); differentiated again, the foot point
    # moves (_foot's rule) and gives the curvature.
    du, dy, da, db = tangents
    dist, (cu, cy), (nu, ny) = _distance_at_foot(*primals)
    return dist, nu * (du - cu * da) + ny * (dy - cy * db)


def _distance_at_foot(u, y, a, b):
    """The signed distance ``n . (p - F)``, the foot point's ``(cu, cy)``
    (``F = (a cu, b cy)``) and the outward unit normal ``n`` there (the
    gradient of the implicit form, normalised)."""
    cu, cy = _foot(u, y, a, b)
    nu, ny = cu / a, cy / b
    nn = jnp.hypot(nu, ny)
    nu, ny = nu / nn, ny / nn
    return nu * (u - a * cu) + ny * (y - b * cy), (cu, cy), (nu, ny)


def meridian_coordinates(
    torus: Torus, points: Float[ArrayLike, "*batch 3"]
) -> tuple[Float[Array, "*batch"], Float[Array, "*batch"]]:
    """Cylindrical coordinates ``(rho, y)`` of ``points`` about the torus axis.

    ``y = (P - center) . axis`` with the axis normalised here (a pytree rebuilt
    without ``Torus.__init__`` may carry an unnormalised axis); ``rho >= 0`` is
    the distance from the axis, with a zero (not NaN) gradient on the axis.
    """
    points = jnp.asarray(points)
    axis = torus.axis / jnp.linalg.norm(torus.axis, axis=-1, keepdims=True)
    q = points - torus.center
    y = jnp.sum(q * axis, axis=-1)
    w = jnp.cross(axis, q)
    rho2 = jnp.sum(w * w, axis=-1)
    pos = rho2 > 0
    rho = jnp.where(pos, jnp.sqrt(jnp.where(pos, rho2, 1)), 0)
    return rho, y


def signed_distance(torus: Torus, points: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch"]:
    """Signed Euclidean distance from ``points`` to the torus surface, negative inside.

    Exact for every cross-section: ``|(rho - R, y)| - r`` for a circular torus,
    the point-to-ellipse distance in the meridian plane for ``r1 != r2``
    (see the module docstring for the algorithm). A segment's ``ref_dir`` and
    ``sweep`` are ignored: the distance is to the full torus. For spindle tori
    (``r1 > R``) it is the distance to the revolved full meridian ellipse.

    Arguments:
        torus: the torus; its batch shape ``S`` broadcasts against ``*batch``.
        points: ``(*batch, 3)`` points, in the torus's units.

    Returns:
        ``broadcast(S, batch)`` distances, in the same units. Differentiable
        (``jax.grad``, ``jax.jacfwd``) with respect to the points and every
        torus field with exact, finite first derivatives, also on the surface,
        on the axis and on the tube's centre circle.
    """
    points = jnp.asarray(points)
    if points.shape[-1:] != (3,):
        raise ValueError(f"signed_distance: points must have shape (..., 3), got {points.shape}")
    float_dtype("signed_distance", points)  # complex points raise
    return _signed_distance(torus, points)


# Jitted so that a call outside jit compiles once per shape rather than
# running op by op.
@jax.jit
def _signed_distance(torus: Torus, points):
    rho, y = meridian_coordinates(torus, points)
    return ellipse_signed_distance(rho - torus.R, y, torus.r1, torus.r2)
