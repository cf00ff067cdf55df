"""The automatic start: a torus from points and normals, without the truth.

1. **Axis from the normals.** Every normal line of a surface of revolution
   meets its axis (Pottmann & Randrup 1998). In Plücker coordinates a normal
   line through ``p`` along ``n`` is ``(n, p x n)``, and it meets the line
   ``(c, cbar)`` (direction ``c``, moment ``cbar``) when
   ``c . (p x n) + cbar . n = 0``: one linear equation per normal. The least
   squares solution with ``|c| = 1`` is the smallest generalised eigenvector
   of the 6x6 moment matrix; eliminating ``cbar`` leaves a 3x3 symmetric
   eigenproblem (a Schur complement). A line's residual is its distance to
   the axis times the sine of their angle. ``n_hypotheses - 1`` random
   subsets of ``sample_size`` normals and the set of all of them each give an
   axis, refined by Cauchy-reweighted least squares.
2. **Axis from the spine.** On a short arc of the ring (a 90-degree pipe
   elbow) nearly every normal line also meets the arc's chord, which then
   rivals the axis in the line-complex fit. But for a circular tube of radius
   ``r`` the points ``p - r n`` (normals facing out of the tube) lie on the
   spine circle, whose plane is normal to the axis and whose centre is the
   torus centre. For ``n_spine`` trial radii, and two orientations of the
   normals, a robust 3-D circle fit to ``p - t n`` gives an axis; each point
   may swap to ``p + t n`` when that is nearer the circle, so inner walls seen
   through a pipe's open end and wrongly oriented normals do not pull the
   fit.
3. **Meridian section.** For each axis, the points are mapped to the
   meridian half-plane ``(rho, y)``; an algebraic (Kåsa) circle fit and a few
   robust geometric Gauss-Newton steps give ``(R, h, r)``, and for the
   elliptical model an algebraic axis-aligned ellipse fit with the circle's
   robust weights gives ``(R, h, r1, r2)``; the torus centre is the axis
   point at height ``h``.
4. **Selection.** Each hypothesis is scored by the median absolute
   (closed-form circular, or Sampson elliptical) distance of a sample of the
   points (least median of squares: indifferent
   to up to half outliers), and the best is kept.
5. **Polish.** A few damped, Cauchy-reweighted Gauss-Newton steps on the
   geometric distance with the chosen model: 7 parameters circular, 8
   elliptical (``r1`` radial, ``r2`` axial; the best few hypotheses are
   polished from their circles, and for the elliptical model from their
   sections' ellipses too, the best of all kept: a partly seen section's
   radial semi-axis trades off against ``R``, and the circle is the better
   conditioned start, but a tube twice as tall as wide is no circle; the
   residual is the first-order (Sampson) distance, exact on the surface). The parameters are local: the shift of the spine point nearest
   the data, the axis tilt, the ring's curvature ``1/R`` and the tube radii.
   In (centre, ``R``) a short visible arc makes the problem so curved that
   full steps overshoot by far and damped ones crawl.
6. **Diagnostics.** The robust residual of the exact distance
   (:func:`torusfit._distance.signed_distance`), relative to the tube radius,
   is the score; a plane, a sphere and a cylinder are fitted to the same points, and
   the start is flagged degenerate where one of them does about as well.

Everything runs on a fixed-size random sample (with replacement) of the valid
points, in coordinates centred on its centroid and scaled by its RMS spread
(so float32 is enough), with masks instead of boolean indexing and fixed
numbers of hypotheses and iterations: the start is jittable, ``jax.vmap`` maps
it over scans, and it is a deterministic function of its ``key``. Medians are
found by bisection on counts, since a sort on XLA's CPU backend costs more
than the rest of the start.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, PRNGKeyArray

from .._distance import signed_distance
from .._programs import FEW_LOOPS, stored_jit
from .._torus import Torus

__all__ = ["initial_guess", "InitInfo"]

_MODELS = ("circular", "elliptical")


class InitInfo(eqx.Module):
    """How good the automatic start looks (all scalars; batch axes under vmap).

    Fields:
        score: ``residual / min(r1, r2)``: the robust spread of the geometric
            residuals relative to the tube radius; lower is better (a torus
            seen through noise of a few percent of ``r`` scores a few
            hundredths). Degenerate inputs score ``>= 2``, so a caller can
            threshold one number.
        residual: the robust (MAD) scale of the geometric residuals of the
            sample, in the input's length unit.
        inlier_fraction: the fraction of the sampled points with a residual
            within 3 ``residual``.
        simpler_margin: the robust residual of the best of a plane, a sphere
            and a cylinder fitted to the same points, over ``residual``. A
            torus seen well enough to be told from those scores >> 2.
        degenerate: the data do not pin down a torus: fewer than 8 valid
            points; a plane, sphere or cylinder fits within twice the
            torus's residual (``simpler_margin < 2``); a section that does
            not fit (``r1 >= 0.98 R``, or ``R`` beyond 20 times the data's
            extent); or a non-finite value (then the torus is a finite
            placeholder and ``score`` is 1e6).
        n_valid: the number of valid input points.
    """

    score: Float[Array, ""]
    residual: Float[Array, ""]
    inlier_fraction: Float[Array, ""]
    simpler_margin: Float[Array, ""]
    degenerate: Bool[Array, ""]
    n_valid: Array


# --------------------------------------------------------------------------- small helpers


def _safe_norm(x, axis=-1, keepdims=False):
    s = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    ok = s > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, s, 1)), 0)


def _normalize(x, axis=-1):
    n = _safe_norm(x, axis=axis, keepdims=True)
    return x / jnp.where(n > 0, n, 1)


def _perp_basis(a):
    """Two unit vectors completing the unit vector ``a`` to a right-handed basis."""
    t = jnp.where(jnp.abs(a[..., :1]) < 0.9, jnp.array([1.0, 0, 0], a.dtype), jnp.array([0, 1.0, 0], a.dtype))
    e1 = _normalize(jnp.cross(a, t))
    return e1, jnp.cross(a, e1)


def _weighted_median(x, w, n_steps=16):
    """Median of ``x >= 0`` along the last axis over the entries with ``w > 0``.

    By bisection on the count: XLA's CPU sort costs ~30x this. The bracket
    starts at ``[0, 2 mean]`` (Markov: at least half the entries are below
    twice the mean), so the answer is within ``mean / 2^(n_steps - 1)``.
    """
    x, w = jnp.broadcast_arrays(x, w)
    m = w > 0
    cnt = jnp.sum(m, axis=-1)
    half = 0.5 * cnt
    hi = 2 * jnp.sum(jnp.where(m, x, 0), axis=-1) / jnp.maximum(cnt, 1)
    lo = jnp.zeros_like(hi)

    def step(_, c):
        lo, hi = c
        mid = 0.5 * (lo + hi)
        below = jnp.sum(m & (x <= mid[..., None]), axis=-1) >= half
        return jnp.where(below, lo, mid), jnp.where(below, mid, hi)

    _, hi = jax.lax.fori_loop(0, n_steps, step, (lo, hi))
    return hi


def _cauchy(r, sigma):
    return 1 / (1 + (r / sigma) ** 2)


# --------------------------------------------------------------------------- axis


def _axis_from_lines(m, n, w):
    """Weighted line-complex fit: the axis ``(c, cbar)`` meeting the lines ``(n, m)``.

    Arguments: moments ``m`` and directions ``n``, ``(..., L, 3)``; weights
    ``(..., L)``. Returns unit ``c``, ``cbar`` perpendicular to it, and the
    three eigenvalues of the reduced problem (ascending), whose ratio tells
    how well the axis is determined.
    """
    M11 = jnp.einsum("...l,...li,...lj->...ij", w, m, m)
    M12 = jnp.einsum("...l,...li,...lj->...ij", w, m, n)
    M22 = jnp.einsum("...l,...li,...lj->...ij", w, n, n)
    tr = jnp.trace(M22, axis1=-2, axis2=-1)
    eps = jnp.finfo(m.dtype).eps
    M22r = M22 + (1e-6 * tr + eps)[..., None, None] * jnp.eye(3, dtype=m.dtype)
    K = jnp.linalg.solve(M22r, jnp.swapaxes(M12, -1, -2))  # M22^-1 M21
    S = M11 - M12 @ K
    S = 0.5 * (S + jnp.swapaxes(S, -1, -2))
    lam, vec = jnp.linalg.eigh(S)
    c = vec[..., :, 0]
    cbar = -jnp.einsum("...ij,...j->...i", K, c)
    # Pitch zero (a rotation, not a helical motion): cbar perpendicular to c.
    cbar = cbar - jnp.sum(cbar * c, -1, keepdims=True) * c
    return c, cbar, lam


def _line_residuals(c, cbar, m, n):
    return jnp.einsum("...i,...li->...l", c, m) + jnp.einsum("...i,...li->...l", cbar, n)


# --------------------------------------------------------------------------- spine


def _spine_hypotheses(X, N, w, offsets, n_steps):
    """Axes from the tube's spine: ``X - t N`` for each trial offset ``t``.

    For a circular tube of radius ``r`` and normals facing out of it,
    ``X - r N`` lies on the spine circle, whose plane is normal to the axis
    and whose centre is the torus centre. This pins the axis where the line
    complex cannot: on a short arc of the ring (a 90-degree elbow) nearly all
    normal lines meet the arc's chord, which rivals the axis in the
    line-complex fit. Each offset gives a robust 3-D circle fit (a weighted
    plane and a Kåsa circle in it), Cauchy-reweighted; at each reweighting
    every point also takes whichever of ``X -+ t N`` is nearer the circle,
    so normals that face into the tube (a pipe's inner wall seen through its
    open end, a wrong orientation) do not pull the fit. Negative offsets
    start from the opposite orientation.

    ``N`` is ``(M, 3)`` or, a set per offset, ``(T, M, 3)``. Returns the unit
    plane normals ``a`` and circle centres ``q``, ``(T, 3)``.
    """
    # Coordinates are kept as separate (T, M) arrays so that every reduction
    # runs along the minor axis (much faster on CPU).
    N = jnp.broadcast_to(N, offsets.shape + X.shape)
    t = offsets[:, None]
    Sp = [X[None, :, i] - t * N[..., i] for i in range(3)]
    Sm = [X[None, :, i] + t * N[..., i] for i in range(3)]
    ww = jnp.broadcast_to(w, Sp[0].shape)

    def circle(S, ww):
        sw = jnp.maximum(jnp.sum(ww, -1), jnp.finfo(X.dtype).tiny)
        mu = [jnp.sum(ww * c, -1) / sw for c in S]
        D = [c - m[:, None] for c, m in zip(S, mu)]
        C = jnp.stack([jnp.stack([jnp.sum(ww * D[i] * D[j], -1) for j in range(3)], -1) for i in range(3)], -2)
        _, vec = jnp.linalg.eigh(C)
        a, e1, e2 = vec[..., :, 0], vec[..., :, 2], vec[..., :, 1]
        u = sum(e1[:, i, None] * D[i] for i in range(3))
        v = sum(e2[:, i, None] * D[i] for i in range(3))
        A, b = _gram3(ww, 2 * u, 2 * v, jnp.ones_like(u), u * u + v * v)
        beta = _solve3(A, b)
        cu, cv = beta[:, 0], beta[:, 1]
        rad = jnp.sqrt(jnp.maximum(beta[:, 2] + cu * cu + cv * cv, 0))
        q = jnp.stack(mu, -1) + cu[:, None] * e1 + cv[:, None] * e2
        return a, q, rad

    def dist(S, a, q, rad):
        D = [c - q[:, i, None] for i, c in enumerate(S)]
        z = sum(a[:, i, None] * D[i] for i in range(3))
        inplane = jnp.sqrt(jnp.maximum(D[0] * D[0] + D[1] * D[1] + D[2] * D[2] - z * z, 0))
        return jnp.sqrt((inplane - rad[:, None]) ** 2 + z * z)

    def reweight(_, carry):
        a, q, rad = carry
        dp, dm = dist(Sp, a, q, rad), dist(Sm, a, q, rad)
        take_m = dm < dp
        res = jnp.minimum(dp, dm)
        S = [jnp.where(take_m, cm, cp) for cm, cp in zip(Sm, Sp)]
        sigma = jnp.maximum(1.4826 * _weighted_median(res, ww), 1e-6)
        return circle(S, ww * _cauchy(res, sigma[:, None]))

    # A loop rather than unrolled steps: the start compiles ~2 s faster.
    a, q, _ = jax.lax.fori_loop(0, n_steps, reweight, circle(Sp, ww))
    return a, q


# --------------------------------------------------------------------------- meridian circle


def _meridian(a, q, X):
    """``(rho, y)`` of points ``X (..., M, 3)`` about the axis through ``q`` along unit ``a``."""
    d = X - q[..., None, :]
    y = jnp.einsum("...i,...li->...l", a, d)
    rho = _safe_norm(jnp.cross(a[..., None, :], d))
    return rho, y


def _solve3(A, b):
    """Batched 3x3 solve by Cramer's rule, with a relative ridge; never NaN."""
    tr = A[..., 0, 0] + A[..., 1, 1] + A[..., 2, 2]
    A = A + (1e-7 * tr + jnp.finfo(A.dtype).tiny)[..., None, None] * jnp.eye(3, dtype=A.dtype)
    c0, c1, c2 = A[..., :, 0], A[..., :, 1], A[..., :, 2]
    det = jnp.sum(c0 * jnp.cross(c1, c2), -1)
    det = jnp.where(det != 0, det, 1)
    x0 = jnp.sum(b * jnp.cross(c1, c2), -1) / det
    x1 = jnp.sum(c0 * jnp.cross(b, c2), -1) / det
    x2 = jnp.sum(c0 * jnp.cross(c1, b), -1) / det
    return jnp.stack([x0, x1, x2], -1)


def _gram3(w, f0, f1, f2, g):
    """``sum w f f^T`` and ``sum w f g`` over the last axis, for three features."""
    f = (f0, f1, f2)
    A = jnp.stack([jnp.stack([jnp.sum(w * fi * fj, -1) for fj in f], -1) for fi in f], -2)
    b = jnp.stack([jnp.sum(w * fi * g, -1) for fi in f], -1)
    return A, b


def _circle_fit(rho, y, w, n_steps):
    """Robust circle ``(R, h, r)`` through ``(rho, y)`` (last axis: points):
    weighted Kåsa, then Cauchy-reweighted geometric Gauss-Newton steps."""
    dtype = rho.dtype
    A, b = _gram3(w, 2 * rho, 2 * y, jnp.ones_like(rho), rho * rho + y * y)
    beta = _solve3(A, b)
    R, h, kappa = beta[..., 0], beta[..., 1], beta[..., 2]
    r = jnp.sqrt(jnp.maximum(kappa + R * R + h * h, jnp.finfo(dtype).eps))

    def step(_, carry):
        R, h, r = carry
        du, dy = rho - R[..., None], y - h[..., None]
        D = jnp.sqrt(du * du + dy * dy)
        e = D - r[..., None]
        sigma = jnp.maximum(1.4826 * _weighted_median(jnp.abs(e), w), 1e-6)
        ww = w * _cauchy(e, sigma[..., None])
        Ds = jnp.where(D > 0, D, 1)
        A, b = _gram3(ww, du / Ds, dy / Ds, jnp.ones_like(D), e)
        delta = _solve3(A, b)  # J = -(du/D, dy/D, 1), so -J^T e = +(...)^T e
        return R + delta[..., 0], h + delta[..., 1], jnp.abs(r + delta[..., 2])

    return jax.lax.fori_loop(0, n_steps, step, (R, h, r))


def _circle_distance(rho, y, R, h, r):
    """Signed distance to the circular torus in meridian coordinates (closed
    form), with zero rather than NaN gradients on the tube's centre circle."""
    du, dy = rho - R, y - h
    D2 = du * du + dy * dy
    ok = D2 > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, D2, 1)), 0) - r


def _ellipse_fit(rho, y, w, R, h, r):
    """Axis-aligned ellipse ``(rho - R)^2 / r1^2 + (y - h)^2 / r2^2 = 1`` through
    ``(rho, y)`` with weights ``w``: the algebraic fit
    ``A rho^2 + (1 - A) y^2 + C rho + D y + E = 0``. Falls back to the circle
    ``(R, h, r)`` where the conic is not such an ellipse, and keeps the aspect
    within [1/3, 3]."""
    dtype = rho.dtype
    F = jnp.stack([rho * rho - y * y, rho, y, jnp.ones_like(rho)], -1)
    z = -y * y
    G = jnp.einsum("...l,...li,...lj->...ij", w, F, F)
    g = jnp.einsum("...l,...li,...l->...i", w, F, z)
    tr = jnp.trace(G, axis1=-2, axis2=-1)
    G = G + (1e-7 * tr + jnp.finfo(dtype).tiny)[..., None, None] * jnp.eye(4, dtype=dtype)
    A, C, D, E = jnp.moveaxis(jnp.linalg.solve(G, g[..., None])[..., 0], -1, 0)
    B = 1 - A
    ok = (A > 0) & (B > 0)
    As, Bs = jnp.where(ok, A, 1), jnp.where(ok, B, 1)
    Re, he = -C / (2 * As), -D / (2 * Bs)
    Fc = As * Re * Re + Bs * he * he - E
    ok = ok & (Fc > 0)
    Fs = jnp.where(ok, Fc, 1)
    r1, r2 = jnp.sqrt(Fs / As), jnp.sqrt(Fs / Bs)
    ok = ok & (r2 < 3 * r1) & (r1 < 3 * r2) & (r1 < 0.99 * Re) & jnp.isfinite(Re + he + r1 + r2)
    return (
        jnp.where(ok, Re, R),
        jnp.where(ok, he, h),
        jnp.where(ok, r1, r),
        jnp.where(ok, r2, r),
    )


def _ellipse_sampson(rho, y, R, h, r1, r2):
    """First-order (Sampson) distance to the meridian ellipse: exact on the
    curve and for circles; cheap and smooth (zero, not NaN, gradients at the
    centre)."""
    su, sy = (rho - R) / r1, (y - h) / r2
    gu, gy = su / r1, sy / r2
    s2, g2 = su * su + sy * sy, gu * gu + gy * gy
    ok = (s2 > 0) & (g2 > 0)
    rs = jnp.sqrt(jnp.where(ok, s2, 1))
    return jnp.where(ok, (rs - 1) * rs / jnp.sqrt(jnp.where(ok, g2, 1)), -jnp.minimum(r1, r2))


# --------------------------------------------------------------------------- simpler models


def _simpler_models(X, N, w):
    """Robust residual scales (1.4826 MAD) of a plane, a sphere and a cylinder
    fitted to the points ``X`` (normals ``N``, weights ``w``).

    A torus start is only meaningful where these fit clearly worse: a patch
    too small to show the ring's curvature, a plane, a ball or a straight pipe
    would otherwise give a confident but arbitrary torus.
    """
    dtype = X.dtype
    sw = jnp.maximum(jnp.sum(w), 1)
    mu = jnp.sum(w[:, None] * X, 0) / sw
    D = X - mu
    C = jnp.einsum("m,mi,mj->ij", w, D, D)
    _, vec = jnp.linalg.eigh(C)
    plane = 1.4826 * _weighted_median(jnp.abs(D @ vec[:, 0]), w)

    # Sphere: algebraic fit |x|^2 = 2 c.x + k, then the geometric residual.
    F = jnp.concatenate([2 * X, jnp.ones((X.shape[0], 1), dtype)], 1)
    A = F.T @ (w[:, None] * F)
    b = F.T @ (w * jnp.sum(X * X, -1))
    beta = jnp.linalg.solve(A + (1e-9 * jnp.trace(A) + jnp.finfo(dtype).tiny) * jnp.eye(4, dtype=dtype), b)
    c = beta[:3]
    rad = jnp.sqrt(jnp.maximum(beta[3] + c @ c, 0))
    sphere = 1.4826 * _weighted_median(jnp.abs(_safe_norm(X - c) - rad), w)

    # Cylinder: the axis is perpendicular to all normals; a circle in the
    # plane across it.
    _, nvec = jnp.linalg.eigh(jnp.einsum("m,mi,mj->ij", w, N, N))
    ax = nvec[:, 0]
    e1, e2 = _perp_basis(ax)
    u, v = D @ e1, D @ e2
    A3, b3 = _gram3(w, 2 * u, 2 * v, jnp.ones_like(u), u * u + v * v)
    beta = _solve3(A3, b3)
    crad = jnp.sqrt(jnp.maximum(beta[2] + beta[0] ** 2 + beta[1] ** 2, 0))
    cyl = 1.4826 * _weighted_median(jnp.abs(jnp.sqrt((u - beta[0]) ** 2 + (v - beta[1]) ** 2) - crad), w)
    return plane, sphere, cyl


# --------------------------------------------------------------------------- polish


def _params_to_torus(base: Torus, theta, elliptical):
    """Torus at local coordinates ``theta`` around ``base``.

    ``theta``: a shift of the spine point nearest the origin (the data's
    centroid) (3), the axis tilt in a tangent basis (2), the change of the
    ring's curvature ``1/R``, of ``r1`` and (elliptical) of ``r2``. Anchoring
    the ring at the data rather than at the torus centre keeps the problem
    nearly linear on a short visible arc, where a change of ``R`` at fixed
    centre would swing the arc through the data: Gauss-Newton steps in
    (centre, R) overshoot there by far, and crawl when damped.
    """
    a = base.axis
    e1, e2 = _perp_basis(a)
    v = -base.center
    v = v - jnp.sum(v * a) * a
    nv = _safe_norm(v)
    radial = jnp.where(nv > 0, v / jnp.where(nv > 0, nv, 1), e1)
    spine = base.center + base.R * radial
    axis = _normalize(a + theta[3] * e1 + theta[4] * e2)
    kappa = 1 / base.R + theta[5]
    r1 = base.r1 + theta[6]
    r2 = base.r2 + (theta[7] if elliptical else theta[6])
    ok = (kappa > 0) & (r1 > 0) & (r2 > 0) & (kappa * jnp.maximum(r1, r2) < 1)
    # Inadmissible values are replaced by the base's, so that no Torus with
    # R <= 0 is ever built (it would raise outside jit); callers see `ok`.
    R = jnp.where(ok, 1 / jnp.where(ok, kappa, 1), base.R)
    r1, r2 = jnp.where(ok, r1, base.r1), jnp.where(ok, r2, base.r2)
    radial = _normalize(radial - jnp.sum(radial * axis) * axis)
    center = spine + theta[:3] - R * radial
    return Torus(center, axis, R, r1, r2), ok


def _distance(torus: Torus, X, elliptical):
    """The polish's residual: the signed distance in closed form for a circular
    model (``r1 == r2`` by construction there); for an elliptical one its
    first-order (Sampson) approximation ``g / |grad g|`` with
    ``g = sqrt((u/r1)^2 + (y/r2)^2) - 1`` in the meridian plane, which is
    exact on the surface and for circles and ~10x cheaper than the exact
    point-to-ellipse distance (which the final fit uses)."""
    rho, y = _meridian(torus.axis, torus.center, X)
    if not elliptical:
        return _circle_distance(rho, y, torus.R, 0, torus.r1)
    return _ellipse_sampson(rho, y, torus.R, 0, torus.r1, torus.r2)


def _polish(torus: Torus, X, w, n_steps, elliptical):
    """Damped (Levenberg-Marquardt), Cauchy-reweighted Gauss-Newton on the
    signed distance of the points ``X`` (weights ``w``)."""
    n_par = 8 if elliptical else 7
    dtype = X.dtype
    zero = jnp.zeros(n_par, dtype)

    def resid(theta, base):
        e = _distance(_params_to_torus(base, theta, elliptical)[0], X, elliptical)
        return e, e

    def robust_cost(e, sigma):
        return jnp.sum(w * jnp.log1p((e / sigma) ** 2))

    def step(k, carry):
        base, lam = carry
        J, e = jax.jacfwd(resid, has_aux=True)(zero, base)
        # Cauchy at 2.385 MADs: 95% efficiency at the normal distribution.
        sigma = 2.385 * jnp.maximum(1.4826 * _weighted_median(jnp.abs(e), w), 1e-6)
        ww = w * _cauchy(e, sigma)
        JtJ = J.T @ (ww[:, None] * J)
        Jte = J.T @ (ww * e)
        damp = lam * (jnp.diag(JtJ) + 1e-9 * jnp.trace(JtJ)) + jnp.finfo(dtype).tiny
        delta = -jnp.linalg.solve(JtJ + jnp.diag(damp), Jte)
        delta = jnp.where(jnp.all(jnp.isfinite(delta)), delta, zero)
        new, admissible = _params_to_torus(base, delta, elliptical)
        e_new = _distance(new, X, elliptical)
        # A step that does not lower the robust cost, or leaves
        # R > max(r1, r2) > 0, is refused (and the damping raised).
        ok = robust_cost(e_new, sigma) < robust_cost(e, sigma)
        ok = ok & admissible & jnp.all(jnp.isfinite(e_new))
        base = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, base)
        return base, jnp.where(ok, lam * 0.3, lam * 10)

    torus, _ = jax.lax.fori_loop(0, n_steps, step, (torus, jnp.asarray(1e-3, dtype)))
    return torus


# --------------------------------------------------------------------------- the whole start


_STATIC = ("elliptical", "n_hypotheses", "n_spine", "sample_size", "n_score", "n_irls", "n_polish", "n_refine")


def _core(
    P, Nrm, V, n_valid, key, *, elliptical, n_hypotheses, n_spine, sample_size, n_score, n_irls, n_polish, n_refine
):
    """The start from a fixed-size random sample ``P, Nrm`` (``(M, 3)``) with
    mask ``V``; ``n_valid``, the number of valid points it was drawn from,
    is reported, and below 8 flags the start degenerate. The spine
    hypotheses try the normals as given and reversed."""
    dtype = P.dtype
    finfo = jnp.finfo(dtype)
    V = V & jnp.all(jnp.isfinite(P), -1) & jnp.all(jnp.isfinite(Nrm), -1)
    V = V & (_safe_norm(jnp.where(V[:, None], Nrm, 0)) > 0)
    P = jnp.where(V[:, None], P, 0)
    Nrm = _normalize(jnp.where(V[:, None], Nrm, 0))
    ws = V.astype(dtype)
    cnt = jnp.maximum(jnp.sum(ws), 1)

    # Centre and scale: float32 then keeps its digits for the small numbers.
    mu = jnp.sum(ws[:, None] * P, 0) / cnt
    s = jnp.sqrt(jnp.sum(ws * jnp.sum((P - mu) ** 2, -1)) / cnt)
    s = jnp.where(s > 0, s, 1)
    Xs = jnp.where(V[:, None], (P - mu) / s, 0)
    Ns = Nrm
    ms = jnp.cross(Xs, Ns)
    # The hypotheses are refined and scored on the first n_score of them.
    Xh, Nh, mh, wh = Xs[:n_score], Ns[:n_score], ms[:n_score], ws[:n_score]

    # Axis hypotheses: line-complex fits to random subsets and to all normals.
    ph = jnp.where(jnp.sum(wh) > 0, wh / jnp.maximum(jnp.sum(wh), 1), 1 / n_score)
    sub = jax.random.choice(key, n_score, (n_hypotheses - 1, sample_size), p=ph)
    c_sub, cb_sub, _ = _axis_from_lines(mh[sub], Nh[sub], jnp.ones(sub.shape, dtype))
    c_all, cb_all, _ = _axis_from_lines(ms, Ns, ws)
    c = jnp.concatenate([c_all[None], c_sub])
    cb = jnp.concatenate([cb_all[None], cb_sub])

    def irls(_, carry):
        c, cb = carry
        res = _line_residuals(c, cb, mh[None], Nh[None])
        sigma = jnp.maximum(1.4826 * _weighted_median(jnp.abs(res), wh[None]), 1e-6)
        c, cb, _ = _axis_from_lines(mh[None], Nh[None], wh[None] * _cauchy(res, sigma[:, None]))
        return c, cb

    c, cb = jax.lax.fori_loop(0, n_irls, irls, (c, cb))
    a = _normalize(c)
    q = jnp.cross(a, cb)  # the axis point nearest the centroid

    # Spine hypotheses for trial tube radii (from 1/40 to 2 RMS spreads of
    # the data), for normals facing out of and into the tube.
    if n_spine > 0:
        t = jnp.exp(jnp.linspace(jnp.log(0.025), jnp.log(2.0), n_spine)).astype(dtype)
        Nsp = jnp.concatenate([jnp.broadcast_to(Nh, (n_spine,) + Nh.shape), jnp.broadcast_to(-Nh, (n_spine,) + Nh.shape)])
        a_sp, q_sp = _spine_hypotheses(Xh, Nsp, wh, jnp.concatenate([t, t]), 4)
        a = jnp.concatenate([a, a_sp])
        q = jnp.concatenate([q, q_sp])

    # Meridian sections, and the least-median score of each hypothesis.
    rho, y = _meridian(a, q, Xh[None])
    R, h, r = _circle_fit(rho, y, wh[None], n_irls)
    r = jnp.clip(r, finfo.eps, 0.99 * jnp.abs(R))
    R = jnp.maximum(jnp.abs(R), finfo.eps)
    d = _circle_distance(rho, y, R[:, None], h[:, None], r[:, None])
    if elliptical:
        # Scored with the section's ellipse, weighted as the circle fit left
        # the points; the best are polished from the circle (the radial
        # semi-axis of a partly seen section trades off against R, and the
        # circle is the better-conditioned start) and from the ellipse.
        sigma = jnp.maximum(1.4826 * _weighted_median(jnp.abs(d), wh[None]), 1e-6)
        Re, he, r1, r2 = _ellipse_fit(rho, y, wh[None] * _cauchy(d, 2.385 * sigma[:, None]), R, h, r)
        d = _ellipse_sampson(rho, y, Re[:, None], he[:, None], r1[:, None], r2[:, None])
    score = _weighted_median(jnp.abs(d), wh[None])
    score = jnp.where(jnp.isfinite(score) & jnp.isfinite(R) & jnp.isfinite(h), score, finfo.max)
    # Local optimisation of the few best (LO-RANSAC): a hypothesis a few
    # degrees off can score worse than a wrong one that fits a fat tube
    # around the chord of a short arc, until a few Gauss-Newton steps.
    k = min(n_refine, score.shape[0])
    _, top = jax.lax.top_k(-score, k)
    cand = Torus(q[top] + h[top, None] * a[top], a[top], R[top], r[top], r[top])
    if elliptical:
        # ... and from the section's ellipse too: a tube twice as tall as
        # wide is no circle, and polished from one it stays a fat ring.
        ell = Torus(q[top] + he[top, None] * a[top], a[top], Re[top], r1[top], r2[top])
        cand = jax.tree_util.tree_map(lambda x, y: jnp.concatenate([x, y]), cand, ell)
    cand = jax.vmap(lambda t: _polish(t, Xh, wh, 3, elliptical))(cand)
    e_c = jax.vmap(lambda t: _distance(t, Xh, elliptical))(cand)
    score_c = _weighted_median(jnp.abs(e_c), wh[None])
    score_c = jnp.where(jnp.isfinite(score_c), score_c, finfo.max)
    torus = jax.tree_util.tree_map(lambda x: x[jnp.argmin(score_c)], cand)
    torus = _polish(torus, Xs, ws, n_polish, elliptical)

    # Diagnostics of the polished torus.
    e = signed_distance(torus, Xs) if elliptical else _distance(torus, Xs, False)
    resid = 1.4826 * _weighted_median(jnp.abs(e), ws)
    inl = jnp.sum(ws * (jnp.abs(e) <= 3 * resid)) / jnp.maximum(jnp.sum(ws), 1)
    extent = jnp.sqrt(jnp.max(jnp.where(ws > 0, jnp.sum((Xs - torus.center) ** 2, -1), 0)))
    simpler = jnp.min(jnp.stack(_simpler_models(Xs, Ns, ws)))
    margin = simpler / jnp.maximum(resid, finfo.tiny)
    # (Fewer than 8 distinct points: the sample repeats them, and a torus
    # through them says nothing.)
    empty = (jnp.sum(ws) < 8) | (n_valid < 8)
    degenerate = (
        empty
        | (margin < 2)
        | (torus.r1 >= 0.98 * torus.R)
        | (torus.R > 20 * jnp.maximum(extent, finfo.eps))
        | ~jnp.isfinite(resid)
    )
    rmin = jnp.minimum(torus.r1, torus.r2)
    rel = resid / jnp.maximum(rmin, finfo.tiny)
    rel = jnp.where(degenerate, jnp.maximum(rel, 1.0) + 1.0, rel)
    rel = jnp.where(jnp.isfinite(rel) & ~empty, jnp.minimum(rel, 1e6), 1e6)

    # Without data, a finite placeholder (R = the data's RMS spread, at their
    # centroid) rather than zeros or NaN.
    fallback = Torus(jnp.zeros(3, dtype), jnp.array([0, 0, 1], dtype), jnp.asarray(1, dtype), 0.25, 0.25)
    bad = empty | ~jnp.all(jnp.isfinite(jnp.stack([torus.R, torus.r1, torus.r2, *torus.center, *torus.axis])))
    torus = jax.tree_util.tree_map(lambda f, t: jnp.where(bad, f, t), fallback, torus)

    # Back to the input's units; the axis sign faces the normals (the sensor).
    a = torus.axis
    a = jnp.where(jnp.sum(a * jnp.sum(ws[:, None] * Nrm, 0)) < 0, -a, a)
    out = Torus(mu + s * torus.center, a, s * torus.R, s * torus.r1, s * torus.r2)
    info = InitInfo(
        score=rel.astype(dtype),
        residual=(s * jnp.where(bad, 0, resid)).astype(dtype),
        inlier_fraction=inl.astype(dtype),
        simpler_margin=jnp.where(bad, 0, jnp.minimum(margin, 1e6)).astype(dtype),
        degenerate=degenerate | bad,
        n_valid=n_valid,
    )
    return out, info


@stored_jit("initial_guess", static_argnames=_STATIC + ("n_points",), compiler_options=FEW_LOOPS)
def _from_points(points, normals, valid, key, *, n_points, **static):
    P = points.reshape(-1, 3)
    Nrm = normals.reshape(-1, 3)
    V = valid.reshape(-1) & jnp.all(jnp.isfinite(P), -1) & jnp.all(jnp.isfinite(Nrm), -1)
    n_valid = jnp.sum(V)
    k_sub, k_core = jax.random.split(key)
    Vf = V.astype(P.dtype)
    p = jnp.where(n_valid > 0, Vf / jnp.maximum(jnp.sum(Vf), 1), 1 / Vf.shape[0])
    # A fixed-size random sample of the valid points (with replacement).
    idx = jax.random.choice(k_sub, Vf.shape[0], (n_points,), p=p)
    return _core(P[idx], Nrm[idx], V[idx], n_valid, k_core, **static)


def _check_options(model, n_hypotheses, sample_size, n_points, n_score):
    if model not in _MODELS:
        raise ValueError(f"model must be one of {_MODELS}, got {model!r}")
    if n_hypotheses < 1 or sample_size < 5 or not 8 <= n_score <= n_points:
        raise ValueError("need n_hypotheses >= 1, sample_size >= 5 and 8 <= n_score <= n_points")


def initial_guess(
    points: Float[ArrayLike, "*P 3"],
    normals: Float[ArrayLike, "*P 3"],
    valid: Bool[ArrayLike, "*P"] | None = None,
    *,
    model: str = "circular",
    key: PRNGKeyArray | None = None,
    n_hypotheses: int = 24,
    n_spine: int = 16,
    sample_size: int = 12,
    n_points: int = 2048,
    n_score: int = 256,
    n_irls: int = 4,
    n_polish: int = 6,
) -> tuple[Torus, InitInfo]:
    """A starting torus for a fit, from points and their normals.

    See the module docstring for the method. Jittable and vmappable (the
    keyword options other than ``key`` are static).

    Arguments:
        points, normals: ``(*P, 3)``; all leading axes are points (an image,
            several views, a flat cloud). The line-complex hypotheses ignore
            the normals' signs; the spine hypotheses work best with normals
            facing out of the tube (``orient="convex"`` in
            :func:`~torusfit._fit._normals.normals_at_pixels`), cope with
            normals facing the sensor, and lose nothing but time with random
            signs.
        valid: ``(*P,)``, which points to use; non-finite points or normals
            are left out anyway.
        model: ``"circular"`` (``r1 == r2``) or ``"elliptical"`` (``r1``
            radial, ``r2`` axial).
        key: a ``jax.random`` key for the samples; the result is a
            deterministic function of it (default ``jax.random.key(0)``).
        n_hypotheses: line-complex axis hypotheses (one from all normals, the
            rest from random subsets).
        n_spine: trial tube radii for the spine hypotheses (each with both
            normal orientations, so ``2 n_spine`` hypotheses); 0 turns them off.
        sample_size: normals per random subset.
        n_points: the size of the random sample (with replacement, of the valid
            points) that the polish uses.
        n_score: the first ``n_score`` of those refine and score the
            hypotheses.
        n_irls: reweighting steps for each axis and each section fit.
        n_polish: robust Gauss-Newton steps on the geometric distance (an
            elliptical start first takes half as many with a circle).

    Returns:
        ``(torus, info)``: the start, in the input's units and dtype, with
        ``R > r1``; and an :class:`InitInfo` with its score. Never NaN: on
        degenerate input (too few points, a plane, a sphere, a cylinder) the
        torus is finite and ``info.degenerate`` is set.
    """
    _check_options(model, n_hypotheses, sample_size, n_points, n_score)
    points = jnp.asarray(points)
    dtype = jnp.result_type(points, float)
    points = points.astype(dtype)
    normals = jnp.asarray(normals, dtype)
    if points.shape[-1:] != (3,) or normals.shape != points.shape:
        raise ValueError(
            f"points and normals must both have shape (..., 3); got {points.shape} and {normals.shape}"
        )
    if valid is None:
        valid = jnp.ones(points.shape[:-1], bool)
    valid = jnp.asarray(valid)
    if valid.shape != points.shape[:-1]:
        raise ValueError(f"valid must have shape {points.shape[:-1]}, got {valid.shape}")
    return _from_points(
        points,
        normals,
        valid.astype(bool),
        jax.random.key(0) if key is None else key,
        n_points=n_points,
        **_static(model, n_hypotheses, n_spine, sample_size, n_score, n_irls, n_polish),
    )


def _static(model, n_hypotheses, n_spine, sample_size, n_score, n_irls, n_polish, n_refine=4):
    return dict(
        n_refine=n_refine,
        elliptical=model == "elliptical",
        n_hypotheses=n_hypotheses,
        n_spine=n_spine,
        sample_size=sample_size,
        n_score=n_score,
        n_irls=n_irls,
        n_polish=n_polish,
    )
