"""Residuals of a torus against measurements, and robust losses.

The measurement model of a depth sensor is depth along the ray, so the depth
residual is ``t_model(ray) - t_measured`` through :func:`torusfit.intersect`
and its implicit derivatives. A ray that misses the current model gets a
continuation ``(t_closest - t_measured) + c``: ``t_closest`` is where the ray
comes closest to the surface (the minimum of the normalised implicit function
``q`` along it) and ``c >= 0`` vanishes at tangency, where ``t_closest =
t_hit``, so the two pieces join and early iterates keep their data.

- Where the measured point lies before ``t_closest``, ``c`` is the mirror
  image of the hit's half chord: a hit enters at ``t_closest - sqrt(2 (1 -
  q_min) / q'')``, a miss scores ``t_closest + sqrt(2 (q_min - 1) / q'')``
  (or the gap, if larger), so coming out to the ray from outside lowers the
  residual as steeply as going in does. With the radial gap alone, a ray
  grazing a flat-topped tube scored the same however close the model came
  (``t_closest`` slides away along the ray as the gap closes): its pull
  vanished, and fits of elliptical scans stopped in a false minimum up to 2.1
  Cramer-Rao sigmas from the optimum, one such ray left missing.
- Where it lies beyond ``t_closest`` (the model bulges in front of the
  measured point), ``c`` is the radial ``gap / |d|`` from there to the
  surface: the model should recede. (With the chord there too, 2 of 25
  benchmark elbow-segment fits failed, against none.)

Between the two, over the first ``CHORD_BLEND`` (1%) of a tube radius
beyond ``t_closest``, the continuation passes linearly from one to the
other, so it is continuous everywhere (a switch at ``t_closest`` did as
well on the benchmark; a blend before it, taking part of the chord's pull
from the rays that need it, let some fits stop short again).

The model depth is that of the model's first crossing beyond one tube
radius in front of the measured point, not the first crossing of all: a
full-torus model of a torus segment then is not shadowed by its own missing
part, and the inner wall seen through a cut end (where the ray leaves the
model's solid) is explained. No NaN reaches the solver: invalid rays and
degenerate lanes give a zero residual with zero derivatives.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, Bool, Float

from .._distance import ellipse_signed_distance
from .._intersect import _axpy, _components, _dot, first_crossing
from .._torus import Torus
from ._normals import _cross

LOSSES = ("huber", "cauchy", "linear")
# Where a missing ray's measured point lies beyond its closest approach by
# less than this many tube radii, its continuation moves from the half chord
# to the radial gap (see the module docstring).
CHORD_BLEND = 0.01
# The half chord's softening length, in tube radii (see _half_chord).
CHORD_SOFT = 0.03
# With at least four times this many rays the continuation is evaluated on
# the missing rays only (see depth_residuals).
MISS_MIN = 4096
# Newton steps of the closest approach held fixed under differentiation.
CLOSEST_STEPS = 3


def _unit_axis(axis):
    """The unit axis's x/y/z components and the axis's length."""
    c = tuple(axis[..., i] for i in range(3))
    an = jnp.sqrt(_dot(c, c))
    return tuple(x / an for x in c), an


def _frame(torus: Torus, o, d):
    """The unit axis and ``Q = o - C`` as x/y/z components."""
    A = _unit_axis(torus.axis)[0]
    Q = tuple(o[i] - torus.center[..., i] for i in range(3))
    return A, Q


def _radial_gap(torus: Torus, A, P):
    """Distance from ``P`` (relative to the centre, components) to the surface
    along the meridian ray from the tube's centre circle,
    ``|(rho - R, y)| (1 - 1 / sqrt(q))``, and ``q = (rho - R)^2 / r1^2 + y^2 /
    r2^2`` there. The distance is exact for circular sections, a close and
    cheap stand-in for elliptical ones, and zero exactly on the surface."""
    y = _dot(P, A)
    Dp = _axpy(-y, A, P)
    rho2 = _dot(Dp, Dp)
    rho = jnp.sqrt(jnp.where(rho2 > 0, rho2, 1))
    a, b = rho - torus.R, y
    n2 = a * a + b * b
    pos = n2 > 0
    n = jnp.sqrt(jnp.where(pos, n2, 1))
    q = (a / torus.r1) ** 2 + (b / torus.r2) ** 2
    return jnp.where(pos, n * (1 - jax.lax.rsqrt(jnp.where(pos, q, 1))), -torus.r1), q


def _half_chord(q, q2, soft):
    """``sqrt(h^2 + soft^2) - soft`` with ``h = sqrt(2 (q - 1) / q'')``: at a
    miss's closest approach (``q > 1``, a minimum with ``q'' > 0``) how far
    along the ray the model's entry would lie before it, mirrored; 0
    elsewhere. The softening bounds its slope near tangency, where ``h``'s
    own is unbounded: a gross outlier just outside the silhouette then has
    a bounded pull under the robust loss, as with the gap."""
    x = 2 * (q - 1) / jnp.where(q2 > 0, q2, 1)
    ok = (q2 > 0) & (x > 0)
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 0) + soft * soft) - soft, 0)


class _Slope(NamedTuple):
    """``q`` along a ray at ``t`` (see :func:`_q_slope`) and the quantities
    it comes from (x/y/z components where vectors)."""

    v: Array  # d . A
    dp: tuple  # d - v A
    P: tuple  # the point, relative to the centre
    y: Array  # P . A
    Pp: tuple  # P - y A
    inv_rho: Array
    drho: Array  # rho' along the ray
    w: Array  # rho - R
    q1: Array
    q2: Array
    size: Array


def _q_parts(torus: Torus, A, Q, d, t, inv_dn) -> _Slope:
    """``(q', q'')`` of ``q = (rho - R)^2 / r1^2 + y^2 / r2^2`` along the ray
    at ``t``, in closed form, the step limit (the torus size in ``t``) and
    what they come from."""
    v = _dot(d, A)
    dp = _axpy(-v, A, d)
    a = _dot(dp, dp)
    k1, k2 = 1 / torus.r1**2, 1 / torus.r2**2
    P = _axpy(t, d, Q)
    y = _dot(P, A)
    Pp = _axpy(-y, A, P)
    rho2 = _dot(Pp, Pp)
    pos = rho2 > 0
    inv_rho = jnp.where(pos, jax.lax.rsqrt(jnp.where(pos, rho2, 1)), 0)
    rho = rho2 * inv_rho
    drho = _dot(Pp, dp) * inv_rho
    d2rho = (a - drho * drho) * inv_rho
    w = rho - torus.R
    q1 = 2 * (k1 * w * drho + k2 * y * v)
    q2 = 2 * (k1 * (drho * drho + w * d2rho) + k2 * v * v)
    size = (torus.R + jnp.maximum(torus.r1, torus.r2)) * inv_dn
    return _Slope(v, dp, P, y, Pp, inv_rho, drho, w, q1, q2, size)


def _q_slope(torus: Torus, A, Q, d, t, inv_dn):
    """``(q', q'', step limit)`` of :func:`_q_parts`."""
    s = _q_parts(torus, A, Q, d, t, inv_dn)
    return s.q1, s.q2, s.size


def _newton_step(q1, q2, size):
    ok = q2 > 0
    return jnp.clip(jnp.where(ok, -q1 / jnp.where(ok, q2, 1), 0), -size, size)


def _held_iterate(torus: Torus, o, d, t0, inv_dn, n_steps: int = CLOSEST_STEPS):
    """The closest approach's Newton iterates from ``t0``, held fixed under
    differentiation (see :func:`_closest_approach`)."""
    frozen, o0, d0 = jax.lax.stop_gradient((torus, o, d))
    A0, Q0 = _frame(frozen, o0, d0)
    t = jax.lax.stop_gradient(t0)
    for _ in range(n_steps):
        t = t + _newton_step(*_q_slope(frozen, A0, Q0, d0, t, inv_dn))
    return t


def _closest_approach(torus: Torus, o, d, t0, inv_dn, n_steps: int = CLOSEST_STEPS):
    """``t`` of the minimum of ``q`` along the ray near ``t0``: Newton on
    ``q'``, steps limited to the torus size; also returns the unit axis, the
    point there relative to the centre (components) and ``q''`` (held fixed
    under differentiation).

    The iterations run without derivatives; one last step, differentiated
    with ``q''`` held fixed, carries them: at the stationary point that is
    the implicit function theorem's ``dt = -dq'/dtheta / q''``, at the cost
    of one evaluation rather than ``n_steps`` (the Jacobian is built in
    forward mode, one tangent per parameter)."""
    t = _held_iterate(torus, o, d, t0, inv_dn, n_steps)
    A, Q = _frame(torus, o, d)
    q1, q2, size = _q_slope(torus, A, Q, d, t, inv_dn)
    q2 = jax.lax.stop_gradient(q2)
    t = t + _newton_step(q1, q2, jax.lax.stop_gradient(size))
    return t, A, _axpy(t, d, Q), q2


def depth_residuals(
    torus: Torus,
    origins: Float[Array, "N 3"] | tuple,
    directions: Float[Array, "N 3"] | tuple,
    depth: Float[Array, " N"],
    valid: Bool[Array, " N"],
) -> Float[Array, " N"]:
    """``t_model - depth`` per ray, continued across misses (see the
    module docstring); zero where ``valid`` is False. The rays may come as
    x/y/z component arrays (``torusfit._intersect._components``), which XLA on CPU
    runs faster."""
    return depth_residuals_and_hits(torus, origins, directions, depth, valid)[0]


def depth_residuals_and_hits(
    torus: Torus,
    origins: Float[Array, "N 3"] | tuple,
    directions: Float[Array, "N 3"] | tuple,
    depth: Float[Array, " N"],
    valid: Bool[Array, " N"],
) -> tuple[Float[Array, " N"], Bool[Array, " N"]]:
    """:func:`depth_residuals` and which valid rays the model crosses (where
    the residual is ``t_model - depth``, not the continuation's): the
    measurement model predicts a depth for those rays only, so only they
    enter a fit's covariance."""
    o, d = _components(origins), _components(directions)
    t_safe = jnp.where(valid, depth, 1)
    o = tuple(jnp.where(valid, x, 0) for x in o)
    d = tuple(jnp.where(valid, x, 1) for x in d)
    # The model's first crossing after a tube radius in front of the
    # measurement: parts of the model further in front (the missing part of
    # a segment's ring, seen through) do not shadow the measured surface.
    inv_dn = jax.lax.rsqrt(_dot(d, d))
    tube = jax.lax.stop_gradient(jnp.minimum(torus.r1, torus.r2)) * inv_dn
    t_min = jnp.maximum(t_safe - tube, 0)
    # Any crossing, not only entries into the solid: a measured point on the
    # inner wall of a pipe elbow, seen through its cut end, is where the ray
    # leaves the full-torus model (counting entries only cost that family
    # most of its successes; full elbows fit as well either way).
    t_hit = first_crossing(torus, o, d, t_min=t_min)
    hit = jnp.isfinite(t_hit)
    hit_res = jnp.where(hit, t_hit, t_safe) - t_safe
    miss = valid & ~hit
    n = t_safe.shape[0] if t_safe.ndim == 1 else 0
    if n < 4 * MISS_MIN:
        miss_res = _miss_residuals(torus, o, d, t_safe, inv_dn)
    else:
        # The continuation on the misses only (0-22% of a fit's rays at
        # its iterates), gathered in chunks of a quarter of the rays, the
        # first chunk the first misses, the next ones only where more miss
        # (so one copy of it is compiled, not one per case). Under vmap
        # over scans the predicate is batched and every chunk runs:
        # correct, not faster.
        m = -(-n // 4)
        (order,) = jnp.nonzero(miss, size=4 * m, fill_value=n)

        def chunk(out, idx):
            def fill(out):
                take = jnp.minimum(idx, n - 1)
                sub = jax.tree.map(lambda x: x[take], (o, d, t_safe, inv_dn))
                return out.at[idx].set(_miss_residuals(torus, *sub), mode="drop")

            return jax.lax.cond(idx[0] < n, fill, lambda out: out, out), None

        miss_res, _ = jax.lax.scan(chunk, jnp.zeros_like(t_safe), order.reshape(4, m))
    r = jnp.where(hit, hit_res, miss_res)
    ok = valid & jnp.isfinite(r)
    return jnp.where(ok, r, 0), ok & hit


def _miss_residuals(torus: Torus, o, d, t_safe, inv_dn):
    """The continuation of missing rays (see the module docstring); its
    derivatives in the torus's fields and the depth come in closed form
    (:func:`_miss_jvp`)."""
    return _miss(_Fields(torus.center, torus.axis, torus.R, torus.r1, torus.r2), tuple(o), tuple(d), t_safe, inv_dn)


class _Fields(NamedTuple):
    """A torus's fields as :func:`_miss` takes them (a pytree of arrays)."""

    center: Array
    axis: Array
    R: Array
    r1: Array
    r2: Array


def _miss_autodiff(torus, o, d, t_safe, inv_dn):
    """The continuation written plainly: :func:`_miss`'s primal, and its
    derivatives in the rays (by JAX's forward mode)."""
    tube = jax.lax.stop_gradient(jnp.minimum(torus.r1, torus.r2)) * inv_dn
    t_c, A, P_c, q2 = _closest_approach(torus, o, d, t_safe, inv_dn)
    gap, q = _radial_gap(torus, A, P_c)
    gap = gap * inv_dn
    # The mirrored half chord where the measured point lies before the
    # closest approach, the radial gap beyond it, and between the two over
    # CHORD_BLEND tube radii beyond it (see the module docstring).
    e = t_c - t_safe
    share = jnp.clip(1 + e / (CHORD_BLEND * tube), 0, 1)
    chord = _half_chord(q, q2, CHORD_SOFT * tube)
    return e + gap + jnp.maximum(chord - gap, 0) * share


def point_residuals(
    torus: Torus,
    points: Float[Array, "N 3"] | tuple,
    valid: Bool[Array, " N"],
    *,
    circular: bool = False,
) -> Float[Array, " N"]:
    """Signed geometric distance of each point to the surface
    (:func:`torusfit.signed_distance`); zero where invalid. The points may
    come as x/y/z component arrays, which XLA on CPU runs faster (a fit's
    residuals and Jacobian on 12k points: 0.24 ms against 4.4 ms on
    ``(N, 3)`` arrays). ``circular=True`` (``r1 == r2``, the circular
    model) takes the distance in closed form, ``|(rho - R, y)| - r``,
    rather than by the point-to-ellipse iteration."""
    p = tuple(jnp.where(valid, x, 0) for x in _components(points))
    A, Q = _frame(torus, p, None)
    y = _dot(Q, A)
    w = _cross(A, Q)
    rho2 = _dot(w, w)  # |A x Q|^2: no cancellation near the axis
    pos = rho2 > 0
    u = jnp.where(pos, jnp.sqrt(jnp.where(pos, rho2, 1)), 0) - torus.R
    if circular:
        # |(u, y)| - r: the distance, with exact derivatives of every order
        # (the implicit derivative of a fit takes second ones: holding the
        # direction of (u, y) fixed left them out, and jax.grad of a point
        # fit of noisy points 2-8% off finite differences); zero first
        # derivatives in u, y on the tube's centre circle, where the
        # direction is undefined.
        n2 = u * u + y * y
        ok = n2 > 0
        r = jnp.where(ok, jnp.sqrt(jnp.where(ok, n2, 1)), 0) - torus.r1
    else:
        r = ellipse_signed_distance(u, y, torus.r1, torus.r2)
    return jnp.where(valid & jnp.isfinite(r), r, 0)


def robust(r: Float[Array, " N"], loss: str, scale) -> Float[Array, " N"]:
    """Residuals transformed so that their half sum of squares is the robust
    cost: ``sign(r) s sqrt(2 rho(r / s))``.

    This is the re-weighting of iteratively reweighted least squares folded
    into the residual (Triggs et al., "Bundle adjustment", 2000, sec. 3.3):
    the minimiser is that of ``sum rho``, and Gauss-Newton steps on it are
    weighted steps. ``rho`` is Huber's (quadratic below ``s``, linear above)
    or Cauchy's (``log(1 + x^2) / 2``).
    """
    if loss == "linear":
        return r
    x = r / scale
    ax = jnp.abs(x)
    if loss == "huber":
        two_rho = jnp.where(ax <= 1, x * x, 2 * ax - 1)
    elif loss == "cauchy":
        two_rho = jnp.log1p(x * x)
    else:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    # sqrt(two_rho) ~ |x| near 0: keep the derivative finite there.
    small = ax < 1e-4
    root = jnp.sqrt(jnp.where(small, 1, two_rho))
    return scale * jnp.where(small, x, jnp.sign(x) * root)


def kth_smallest(a: Float[Array, " N"], k) -> Float[Array, ""]:
    """The ``k``-th smallest (0-based) of the non-negative ``a`` (``inf``
    allowed), exactly, without a sort: bisection on the bit patterns, which
    non-negative IEEE floats order as their values, so 31 (float32) or 63
    (float64) counting passes pin it down. (XLA's CPU sort of 16k values
    takes ~4 ms, ~10x this.) The derivative goes to that element, as a
    sort's would."""
    bits_t = jnp.int32 if a.dtype.itemsize == 4 else jnp.int64
    bits = jax.lax.bitcast_convert_type(a, bits_t)
    n_steps = 8 * a.dtype.itemsize - 1

    def step(_, c):
        lo, hi = c  # count(bits <= lo) <= k < count(bits <= hi)
        mid = lo + (hi - lo) // 2
        above = jnp.sum(bits <= mid) > k
        return jnp.where(above, lo, mid), jnp.where(above, mid, hi)

    lo0 = jnp.asarray(-1, bits_t)
    _, hi = jax.lax.fori_loop(0, n_steps, step, (lo0, jnp.max(bits)))
    value = jax.lax.bitcast_convert_type(hi, a.dtype)
    return jnp.max(jnp.where(a <= value, a, 0))


def mad_scale(r: Float[Array, " N"], valid: Bool[Array, " N"]):
    """Robust standard deviation ``1.4826 * median |r|`` over the valid
    entries (the lower median for an even count); 0 without any."""
    a = jnp.where(valid, jnp.abs(r), jnp.inf)
    n = jnp.sum(valid)
    med = jnp.where(n > 0, kth_smallest(a, jnp.maximum((n - 1) // 2, 0)), 0)
    return 1.4826 * med


@jax.custom_jvp
def _miss(torus: _Fields, o, d, t_safe, inv_dn):
    return _miss_autodiff(torus, o, d, t_safe, inv_dn)


def _miss_adjoints(torus: _Fields, o, d, t_safe, inv_dn):
    """The continuation and its derivatives in the unit axis, the centre,
    ``R``, ``r1``, ``r2`` and the depth, each an array like ``t_safe``: the
    chain rule of :func:`_miss_autodiff` run backwards by hand, through the
    last (differentiated) Newton step of the closest approach and the gap,
    half chord and blend (the earlier steps and ``q''`` held fixed, as
    there). The fit builds its Jacobian in forward mode, one tangent per
    parameter: with these the tangents cost a few products each, rather
    than a pass through the whole continuation (``jacfwd`` of the
    continuation on 8,192 rays, float32: 0.37-0.43 ms against 1.8-2.0; of
    a scan's residuals 1.5 ms against 2.8; a 640x480 elbow's whole fit 0.95x
    the time, 160x120 scans within the noise, where XLA fuses the tangents
    with the intersector's)."""
    R, r1, r2 = torus.R, torus.r1, torus.r2
    A, Q = _frame(torus, o, d)
    k1, k2 = 1 / (r1 * r1), 1 / (r2 * r2)

    # The closest approach (as _closest_approach): the iterations held fixed...
    t0 = _held_iterate(torus, o, d, t_safe, inv_dn)
    # ... and the last step, from t0 with q'' held fixed.
    last = _q_parts(torus, A, Q, d, t0, inv_dn)
    v, dp, P0, y0, Pp, inv_rho0, rp, w0, q1 = last[:9]  # (rp: rho' along the ray)
    q2, size = jax.lax.stop_gradient((last.q2, last.size))
    ok = q2 > 0
    q2s = jnp.where(ok, q2, 1)
    raw_step = jnp.where(ok, -q1 / q2s, 0)
    t_c = t0 + jnp.clip(raw_step, -size, size)
    inner = ok & (jnp.abs(raw_step) < size)  # where the clip passes derivatives

    # The radial gap at the closest approach (as _radial_gap).
    Pc = _axpy(t_c, d, Q)
    y = _dot(Pc, A)
    Dp = _axpy(-y, A, Pc)
    rho2c = _dot(Dp, Dp)
    posr = rho2c > 0
    rho = jnp.sqrt(jnp.where(posr, rho2c, 1))
    a, b = rho - R, y
    n2 = a * a + b * b
    pos = n2 > 0
    nn = jnp.sqrt(jnp.where(pos, n2, 1))
    q = a * a * k1 + b * b * k2
    iq = jax.lax.rsqrt(jnp.where(pos, q, 1))
    gap = jnp.where(pos, nn * (1 - iq), -r1) * inv_dn

    # The blend of the half chord and the gap (as _miss_autodiff).
    tube = jax.lax.stop_gradient(jnp.minimum(r1, r2)) * inv_dn
    e = t_c - t_safe
    z = 1 + e / (CHORD_BLEND * tube)
    share = jnp.clip(z, 0, 1)
    soft = CHORD_SOFT * tube
    x = 2 * (q - 1) / q2s
    okc = ok & (x > 0)
    root = jnp.sqrt(jnp.where(okc, x, 0) + soft * soft)
    chord = jnp.where(okc, root - soft, 0)
    m = jnp.maximum(chord - gap, 0)
    res = e + gap + m * share

    # Backwards: res = e + gap + m * share.
    pm = jnp.where(chord > gap, share, 0)
    e_bar = 1 + m * jnp.where((z > 0) & (z < 1), 1 / (CHORD_BLEND * tube), 0)
    gap_bar = (1 - pm) * inv_dn  # (onto the unscaled gap)
    q_bar = jnp.where(okc, pm / (q2s * root), 0)
    nn_bar = jnp.where(pos, gap_bar * (1 - iq), 0)
    q_bar = q_bar + jnp.where(pos, 0.5 * gap_bar * nn * iq * iq * iq, 0)
    r1_bar = jnp.where(pos, 0, -gap_bar) - 2 * q_bar * a * a * k1 / r1
    r2_bar = -2 * q_bar * b * b * k2 / r2
    inv_nn = jnp.where(pos, 1 / nn, 0)
    a_bar = 2 * q_bar * a * k1 + nn_bar * a * inv_nn
    y_bar = 2 * q_bar * b * k2 + nn_bar * b * inv_nn  # (b = y)
    R_bar = -a_bar
    Dp_bar = tuple(jnp.where(posr, a_bar / rho, 0) * x_ for x_ in Dp)  # rho = |Dp|
    y_bar = y_bar - _dot(Dp_bar, A)  # Dp = Pc - y A
    Pc_bar = _axpy(y_bar, A, Dp_bar)  # y = Pc . A
    A_bar = tuple(y_bar * pc - y * db for pc, db in zip(Pc, Dp_bar))
    tc_bar = _dot(Pc_bar, d) + e_bar  # Pc = Q + t_c d, e = t_c - t_s
    q1_bar = jnp.where(inner, -tc_bar / q2s, 0)
    # q1 = 2 (k1 w0 rho' + k2 y0 v)
    w0_bar = 2 * q1_bar * k1 * rp
    rp_bar = 2 * q1_bar * k1 * w0
    y0_bar = 2 * q1_bar * k2 * v
    v_bar = 2 * q1_bar * k2 * y0
    r1_bar = r1_bar - 4 * q1_bar * k1 * w0 * rp / r1
    r2_bar = r2_bar - 4 * q1_bar * k2 * y0 * v / r2
    R_bar = R_bar - w0_bar  # w0 = rho0 - R
    rho0_bar = w0_bar - rp_bar * rp * inv_rho0  # rho' = s / rho0
    s_bar = rp_bar * inv_rho0
    Pp_bar = tuple(s_bar * dpi + rho0_bar * inv_rho0 * ppi for dpi, ppi in zip(dp, Pp))  # s = Pp . dp, rho0 = |Pp|
    dp_bar = tuple(s_bar * ppi for ppi in Pp)
    y0_bar = y0_bar - _dot(Pp_bar, A)  # Pp = P0 - y0 A
    v_bar = v_bar - _dot(dp_bar, A)  # dp = d - v A
    P0_bar = _axpy(y0_bar, A, Pp_bar)  # y0 = P0 . A
    A_bar = tuple(
        ab - y0 * ppb + y0_bar * p0 - v * dpb + v_bar * di
        for ab, ppb, p0, dpb, di in zip(A_bar, Pp_bar, P0, dp_bar, d)
    )
    C_bar = tuple(-(pcb + p0b) for pcb, p0b in zip(Pc_bar, P0_bar))  # Pc, P0 = Q + ... d, Q = o - C
    return res, (C_bar, A_bar, R_bar, r1_bar, r2_bar, -e_bar)


def _miss_jvp(primals, tangents):
    """Tangents of the torus and the depth from :func:`_miss_adjoints`; of
    the rays (rare: a fit differentiates in its parameters and the depth) by
    forward mode through :func:`_miss_autodiff`."""
    torus, o, d, t_safe, inv_dn = primals
    dT, do, dd, dt, dinv = tangents
    res, (C_bar, A_bar, R_bar, r1_bar, r2_bar, t_bar) = _miss_adjoints(*primals)
    out = jnp.zeros_like(res)
    for bar, tan in ((R_bar, dT.R), (r1_bar, dT.r1), (r2_bar, dT.r2), (t_bar, dt)):
        if not _zero(tan):
            out = out + bar * tan
    if not _zero(dT.center):
        out = out + _dot(C_bar, tuple(dT.center[..., i] for i in range(3)))
    if not _zero(dT.axis):
        A, an = _unit_axis(torus.axis)
        dAr = tuple(dT.axis[..., i] for i in range(3))
        dA = tuple((x - _dot(A, dAr) * ai) / an for x, ai in zip(dAr, A))  # of the unit axis
        out = out + _dot(A_bar, dA)
    rays = (do, dd, dinv)
    if not all(_zero(x) for x in jax.tree.leaves(rays, is_leaf=_zero)):
        rays = jax.tree.map(lambda t, x: jnp.zeros_like(x) if _zero(t) else t, rays, (o, d, inv_dn), is_leaf=_zero)
        fixed = lambda o, d, inv_dn: _miss_autodiff(torus, o, d, t_safe, inv_dn)  # noqa: E731
        out = out + jax.jvp(fixed, (o, d, inv_dn), rays)[1]
    return res, out


def _zero(t) -> bool:
    return isinstance(t, SymbolicZero)


_miss.defjvp(_miss_jvp, symbolic_zeros=True)
