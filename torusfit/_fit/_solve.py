"""The jittable fitting core: robust least squares from a start, then uncertainty.

Stages (all inside one ``jit``, fixed shapes, ``vmap``-able over scans):

1. A robust solve from the start, with the noise scale from the start's
   residuals (MAD). In this and every later pass that scale is at most the
   measurements' noise where the caller gives it (``noise``: the depth
   noise seen between neighbouring pixels).
2. The same solve again, with the axis basis re-centred at that solution,
   without the gross outliers of that solution (beyond ``REJECT`` robust
   standard deviations) and the scale re-estimated from the rest.
3. With a robust loss and an estimated scale, the polish: the measurements within ``POLISH_BAND``
   robust standard deviations of that solution, refitted with the loss's
   scale at ``POLISH_SCALE`` of them (99.4% efficiency under Gaussian noise
   rather than the default scale's 95%).
4. Uncertainty: the exact Jacobian of the raw residuals over the inliers at
   the solution, in the reporting basis (see :class:`FitResult`): the last
   solve's own, from its last accepted step, carried to that basis by the
   chain rule (:func:`_report_jacobian`), not a third copy of the residuals'
   derivatives.

With more than ``coarse`` measurements every pass but the last runs on an
evenly strided subset of ``coarse`` of them (coarse to fine), the last and
the uncertainty on all. Passes on the same measurements run in one
``fori_loop``, so each solver is compiled once, and each pass reads the
residuals at its start (for its masks and scale) from the solve before it,
or, for the first pass of a loop, from an iteration that only evaluates
them: the residuals are compiled once per loop, inside the solver's
Jacobian. (The last pass after a coarse loop, on all measurements, and the
jaxopt backend evaluate them alone.)
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jax.custom_derivatives import SymbolicZero

from .._programs import stored_jit
from .._torus import Torus
from . import _params
from .._intersect import _components
from ._residuals import depth_residuals_and_hits, mad_scale, point_residuals, robust
from ._result import (
    FLAG_FEW_INLIERS,
    FLAG_ILL_CONDITIONED,
    FLAG_NOT_FINITE,
    FLAG_TOO_FEW,
    FitResult,
)

SOLVERS = ("levenberg-marquardt", "dogleg", "gauss-newton")
BACKENDS = ("optimistix", "jaxopt")
MIN_VALID = 50
# The second pass keeps the residuals within this many robust standard
# deviations, as do the reported inliers.
REJECT = 3.0
# With a robust loss a third pass (the polish) refits the residuals within
# this many robust standard deviations of the second's solution ...
POLISH_BAND = 5.0
# ... with the loss's scale at this many robust standard deviations (Cauchy's
# default is 2.385): 99.4% efficiency under Gaussian noise rather than 95%,
# and one compiled solver serves all three passes.
POLISH_SCALE = 5.0
# The parameters count as determined while the column-scaled Jacobian's
# smallest singular value exceeds this many machine epsilons of its largest
# (the covariance is then accurate to about 1%).
COND_LIMIT = 100.0
# Above this many measurements the first pass runs on this many of them.
COARSE = 8192
# The ridge of the Levenberg-Marquardt normal equations, relative to their
# mean diagonal (see GramDampedNewtonDescent): ~100 float32 epsilons.
RIDGE = 1e-5
# The Levenberg-Marquardt step keeps this many of the Jacobian's longest rows
# out of its Gram matrix and adds them back exactly (see
# GramDampedNewtonDescent).
LONG_ROWS = 4
# The noise cap (``noise`` of fit_core): the MAD of the residuals at a
# pass's start holds the start's own error as well as the noise, and the
# wider loss it gives lets the outliers pull the fit. On a full pipe elbow
# (Kinect noise, a fifth of the returns outliers) a start with r1 5% off
# had a MAD of 0.0051 where the noise is 0.0035 (the truth-started fit's),
# and the first pass walked 36 steps to a tube 31% too fat, where the later
# passes (MAD 0.0050 there) stayed; capped at the depth noise between
# neighbouring pixels (0.0030; the second differences also see the
# surface's curvature, so the estimate errs high on smooth surfaces) it
# ends 2% off. Over 200 benchmark scans of each Kinect family (fresh
# seeds) the cap in every pass took the full elbows from 192 to 197
# successes and the segments from 188 to 190 (on 100 of each: in pass 1
# alone 99 and 94, against 98 and 94 uncapped and 99 and 95 capped in
# every pass; at 0.8 and 1.25 times the noise 98 and 93, 99 and 93); on
# the five Gaussian families (their noise estimate above their MAD) it
# changed no success in 200.

# Huber's and Cauchy's tuning constants (95% efficiency at the normal).
_TUNING = {"huber": 1.345, "cauchy": 2.385, "linear": 1.0}


def _tolerances(dtype):
    """``(rtol, atol)`` of the scaled problem (see :func:`_solve`): steps below
    ``atol`` of the torus size and residual changes below ``atol`` of the
    measurement scale end a solve. In float32 the depth itself is exact to
    about 1.3e-7 of that scale, so a smaller ``atol`` waits on rounding noise."""
    return (1e-5, 5e-7) if jnp.finfo(dtype).bits <= 32 else (1e-8, 1e-11)


def _settle(dtype) -> float:
    """A float32 trust-region solve also ends on a rejected step that would
    move the parameters by less than this many standard errors (see
    :class:`NoiseFloorTrustRegion`); float64 solves run to the Cauchy test
    (they are the reference, and ``jax.grad`` of a fit assumes the optimum)."""
    return 0.2 if jnp.finfo(dtype).bits <= 32 else 0.0


class _FloorState(eqx.Module):
    inner: eqx.Module
    floor: jax.Array


class NoiseFloorTrustRegion(optx.AbstractSearch):
    """optimistix's classical trust region, made aware that float32 rounding
    limits how well the loss itself can be compared.

    In float32 the depth of each ray is exact to a few ulps, so near the
    optimum the loss of a proposed step differs from the current one by
    rounding alone. The classical test then rejects an (accurate)
    Gauss-Newton step and shrinks the trust region until a step is tiny
    enough to leave the loss bit-identical: 10-15 wasted steps a solve, each
    with a Jacobian, ending where the first rejection was. Here a rejected
    step is accepted anyway

    - when both it and the change of the residuals it predicts (``J dy``)
      pass the solver's Cauchy test: the test then ends the solve; or
    - when both its actual and its predicted change of the loss are within
      the rounding noise of the loss (``eps sqrt(N)`` of it, N residuals):
      the step is then the last one (``floor`` is set, and the solvers
      below end on it). The Gauss-Newton step averages the residuals'
      rounding over all of them, so it is better than the loss can tell.

    Rejections because the model is wrong (a larger change of the loss) are
    unaffected.

    With ``settle > 0`` a rejected step also ends the solve (and is not
    taken) when it is statistically negligible: the change of the residuals
    it predicts, ``|J dy|^2``, is below ``settle^2`` times the residuals'
    mean square ``|r|^2 / n`` (n nonzero residuals), i.e. it moves the
    parameters by less than ``settle`` standard errors in the metric of
    ``J^T J``. Near the optimum of a robust depth fit the loss is rough at
    that scale (rays switching between crossings, inliers near the loss's
    bend): the classical test rejects such steps, shrinks the region and
    creeps on with tiny accepted steps (10-40 steps on a pipe elbow).
    Accepted steps, however small, go on: a creep that lowers the loss
    reaches the minimum that the short-arc refits compare (ending on small
    accepted steps too left one of them 3 standard errors short of it,
    flagged as another minimum). With ``settle_accepted`` (the passes before
    the last, whose end the next pass starts from, and the fine pass after
    a coarse one, which starts near its optimum) an accepted step below
    ``settle`` also ends the solve, after it is taken.
    """

    rtol: float
    atol: float
    norm: Callable
    eps: float
    settle: float = 0.0
    settle_accepted: bool = False
    inner: optx.ClassicalTrustRegion = optx.ClassicalTrustRegion()

    def init(self, y, f_info_struct):
        return _FloorState(self.inner.init(y, f_info_struct), jnp.array(False))

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state):
        step_size, accept, result, inner = self.inner.step(first_step, y, y_eval, f_info, f_eval_info, state.inner)
        # The Cauchy test of optimistix's Gauss-Newton solvers (``y`` and the
        # residuals are single arrays here), on the step and its predicted change.
        dy = y_eval - y
        r, j_dy = f_info.residual, f_info.jac.mv(dy)
        y_scale = self.atol + self.rtol * jnp.abs(y_eval)
        f_scale = self.atol + self.rtol * jnp.abs(r)
        small = (self.norm(dy / y_scale) < 1) & (self.norm(j_dy / f_scale) < 1)
        # Changes of the loss 0.5 |r|^2: the predicted one without the
        # cancellation of 0.5 (|r + J dy|^2 - |r|^2).
        loss = 0.5 * jnp.sum(r * r)
        actual = 0.5 * jnp.sum(f_eval_info.residual**2) - loss
        predicted = jnp.sum(r * j_dy) + 0.5 * jnp.sum(j_dy * j_dy)
        noise = self.eps * r.size**0.5 * loss
        floor = ~accept & ~first_step & (jnp.abs(actual) <= noise) & (jnp.abs(predicted) <= noise)
        n = jnp.maximum(jnp.sum(r != 0), 1)
        settled = (~accept | self.settle_accepted) & ~first_step & (jnp.sum(j_dy * j_dy) * n <= self.settle**2 * 2 * loss)
        return step_size, accept | small | floor, result, _FloorState(inner, floor | settled)


class _GramState(eqx.Module):
    gram: jax.Array  # J^T J without the long rows
    grad: jax.Array  # J^T r without them
    long: jax.Array  # the long rows, (P, LONG_ROWS)
    long_r: jax.Array  # their residuals


class GramDampedNewtonDescent(optx.AbstractDescent):
    """Levenberg-Marquardt's damped Gauss-Newton step, ``(J^T J + lambda I
    + ridge I) dy = -J^T r``, from ``J^T J`` and ``J^T r`` formed once at each
    accepted point, and a 7x7 (8x8) Cholesky solve for each trial step.
    (optimistix's ``DampedNewtonDescent`` with ``lx.Normal(lx.Cholesky())``
    forms them for every trial step, by applying the linearised residuals to
    the identity and transposing. Solves alone ran as fast either way, whole
    fitting cores 3-4% faster this way, with the same steps and results.)
    A vanishing trust region gives a zero step.

    The ridge, ``RIDGE`` of the damped matrix's mean diagonal, lets the
    factorisation exist in float32 however small the damping (and keeps the
    step finite on degenerate data). The normal equations square the
    condition number of ``J``; in the scaled parameters of :func:`_solve` it
    was at most 90 at the benchmark's solutions (all families), so the step
    is accurate to about 5e-4 in float32, and a solve's end point (``J^T r =
    0``) does not depend on how the steps are solved. (Householder QR of the
    stacked system took about 40% of a step on the 640x480 scan.)

    The ``LONG_ROWS`` longest rows of ``J`` (measurements) stay out of the
    Gram matrix and its ridge and come back exactly, by the Woodbury
    identity, as a rank-``LONG_ROWS`` update of the 7x7 solve. A ray within
    rounding of tangency has depth derivatives of ~1 / sqrt of its
    discriminant: on one benchmark scan a row a million times the others'
    held all but 1e-7 of ``J^T J``, which float32 then no longer resolved,
    and the ridge on that inflated diagonal made every step some 10^4 times
    too short, so the solve stalled at its start. On the benchmark's fits
    the longest row often held over half of the trace.
    """

    def init(self, y, f_info_struct):
        p = y.shape[0]
        k = min(LONG_ROWS, f_info_struct.residual.shape[0])
        return _GramState(jnp.zeros((p, p), y.dtype), jnp.zeros_like(y), jnp.zeros((p, k), y.dtype),
                          jnp.zeros((k,), y.dtype))

    def query(self, y, f_info, state):
        del state
        p = y.shape[0]
        # The Jacobian's columns, (P, N), from the linearised residuals.
        cols = jax.vmap(f_info.jac.mv)(jnp.eye(p, dtype=y.dtype))
        r = f_info.residual
        k = min(LONG_ROWS, r.shape[0])
        _, top = jax.lax.top_k(jnp.sum(cols * cols, 0), k)
        rest = cols.at[:, top].set(0)
        return _GramState(rest @ rest.T, rest @ r, cols[:, top], r[top])

    def step(self, step_size, state):
        dtype = state.gram.dtype
        p = state.gram.shape[0]
        finite = step_size > jnp.finfo(dtype).eps
        damping = 1 / jnp.where(finite, step_size, 1)
        eye = jnp.eye(p, dtype=dtype)
        A = state.gram + damping * eye
        A = A + (RIDGE * jnp.trace(A) / p + jnp.finfo(dtype).tiny) * eye
        # (A + B B^T) dy = g + B r_B, with x = A^-1 g, W = A^-1 B and
        # S = I + B^T W: dy = x + W S^-1 (r_B - B^T x).
        A_f = jax.scipy.linalg.cho_factor(A)
        B = state.long
        x = jax.scipy.linalg.cho_solve(A_f, state.grad)
        W = jax.scipy.linalg.cho_solve(A_f, B)
        S = jnp.eye(B.shape[1], dtype=dtype) + B.T @ W
        dy = x + W @ jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(S), state.long_r - B.T @ x)
        return jnp.where(finite, -dy, 0), optx.RESULTS.successful


def _ends_early(cls):
    """``cls`` (an optimistix Gauss-Newton solver) that also ends on a step
    its :class:`NoiseFloorTrustRegion` took at the noise floor or found
    negligible (``floor``), and, with ``args.evaluate``, right after its
    first step, which evaluates the residuals and their Jacobian at the
    start and accepts it: the solve then returns the start, with that
    evaluation as its auxiliary output (see :func:`fit_core`'s passes)."""

    class Solver(cls):
        def terminate(self, fn, y, args, options, state, tags):
            done, result = super().terminate(fn, y, args, options, state, tags)
            floor = getattr(state.search_state, "floor", False)
            return done | floor | (args.evaluate & ~state.first_step), result

    Solver.__name__ = Solver.__qualname__ = cls.__name__
    return Solver


_LevenbergMarquardt = _ends_early(optx.LevenbergMarquardt)
_Dogleg = _ends_early(optx.Dogleg)
_GaussNewton = _ends_early(optx.GaussNewton)


def _solver(name: str, dtype, settle_accepted: bool = False):
    # The Cauchy test on the RMS, not the largest, change: a few grazing
    # rays, whose depth moves 1/cos(incidence) times faster, and rays that
    # switch between crossings kept float32 solves stepping at rounding noise
    # (25-45 steps a fit rather than 10-20, for the same answer).
    rtol, atol = _tolerances(dtype)
    trust_region = {"levenberg-marquardt": _LevenbergMarquardt, "dogleg": _Dogleg}
    if name in trust_region:
        search = NoiseFloorTrustRegion(rtol, atol, optx.rms_norm, float(jnp.finfo(dtype).eps), _settle(dtype),
                                       settle_accepted)
        solver = trust_region[name](rtol=rtol, atol=atol, norm=optx.rms_norm)
        solver = eqx.tree_at(lambda s: s.search, solver, search)
        # Levenberg-Marquardt's damped system by its normal equations (see
        # GramDampedNewtonDescent); Dogleg's undamped Gauss-Newton point keeps QR.
        if name == "levenberg-marquardt":
            solver = eqx.tree_at(lambda s: s.descent, solver, GramDampedNewtonDescent())
        return solver
    if name == "gauss-newton":
        return _GaussNewton(rtol=rtol, atol=atol, norm=optx.rms_norm, linear_solver=lx.QR())
    raise ValueError(f"solver must be one of {SOLVERS}, got {name!r}")


def _residual_fn(kind: str, elliptical: bool):
    """``resid(torus, *data, valid) -> (r, modelled)``: the raw residuals and
    the measurements the model predicts (the rays it crosses; every valid
    point), the rows of the covariance."""
    if kind == "depth":
        return depth_residuals_and_hits

    def points(torus, p, valid):
        return point_residuals(torus, p, valid, circular=not elliptical), valid

    return points


class _SolveArgs(NamedTuple):
    """What a solve's residual function reads besides the step (see
    :func:`_solve`); ``evaluate`` makes the solve end after its first
    evaluation, at the start (see :func:`_ends_early`)."""

    data: tuple
    valid: jax.Array
    mask: jax.Array
    delta: jax.Array
    theta0: jax.Array
    S: jax.Array
    axis0: jax.Array
    extent: jax.Array
    evaluate: jax.Array


def _raw_residuals(u, args, *, resid, elliptical):
    """The raw residuals of every valid measurement at the scaled step ``u``
    (see :func:`_solve`), and which the model predicts (``_residual_fn``)."""
    dtype = jax.tree.leaves(args.data)[-1].dtype
    torus = _params.from_theta((args.theta0 + args.S * u).astype(dtype), args.axis0, elliptical)
    return resid(torus, *args.data, args.valid)


def _finish(r, args, *, loss):
    """The residuals optimistix sees, from the raw ones: robust, over the
    pass's mask, divided by the extent (elementwise in ``r``)."""
    return jnp.where(args.mask, robust(r, loss, args.delta) / args.extent, 0)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _dense_jacobian(raw, finish, u, args):
    """``(finish(r), (J, r, modelled))`` with ``r, modelled = raw(u, args)``
    and ``J`` the Jacobian of ``r`` in ``u``; the linearisation in ``u`` is
    the dense ``(N, P)`` matrix ``finish'(r) J``, formed once, by ``jacfwd``,
    beside the value.

    optimistix applies the linearisation of the residuals several times a
    step (the damped system's materialisation, the trust region's predicted
    reduction, the gradient by its transpose): with ``jax.linearize``'s
    function each of those is another pass through the intersector's
    derivative code (and another copy of it to compile); with the matrix
    they are products with ``J``. ``(J, r, modelled)`` rides along as the
    solve's auxiliary output, so the uncertainty at the solution reuses them
    rather than compiling a third copy of the residuals' derivatives. Tangents of
    ``args`` (the data, under ``jax.grad`` of a fit) take the ordinary
    forward-mode route; ``J``'s own tangent is zero (:func:`_report_jacobian`
    differentiates the uncertainty exactly)."""
    J, (r, modelled) = _jacobian(raw, u, args)
    return finish(r, args).astype(u.dtype), (J, r, modelled)


def _jacobian(raw, u, args):
    """``J, (r, modelled)``: the Jacobian in ``u`` of ``raw``'s residuals,
    beside its value."""

    def value(v):
        r, modelled = raw(v, args)
        return r, (r, modelled)

    return jax.jacfwd(value, has_aux=True)(u)


def _dense_jacobian_jvp(raw, finish, primals, tangents):
    u, args = primals
    du, dargs = tangents
    J, (r, modelled) = _jacobian(raw, u, args)
    # (optimistix sees the residuals in u's dtype, the default float one;
    # J and r stay in the data's.)
    f, slope = jax.jvp(lambda q: finish(q, args), (r,), (jnp.ones_like(r),))
    dr = jnp.zeros_like(r) if isinstance(du, SymbolicZero) else (J @ du).astype(r.dtype)
    out = slope * dr
    zero = lambda t: isinstance(t, SymbolicZero)  # noqa: E731
    if not all(map(zero, jax.tree.leaves(dargs, is_leaf=zero))):
        dargs = jax.tree.map(lambda t, x: _zero_tangent(x) if zero(t) else t, dargs, args, is_leaf=zero)
        # The chain rule: raw's tangent in the data once, then finish's own
        # in its arguments (scale, extent) at fixed r.
        dr_args = jax.jvp(lambda a: raw(u, a)[0], (args,), (dargs,))[1]
        out = out + slope * dr_args + jax.jvp(lambda a: finish(r, a), (args,), (dargs,))[1]
        dr = dr + dr_args
    aux_tangent = (jnp.zeros_like(J), dr, _zero_tangent(modelled))
    return (f.astype(u.dtype), (J, r, modelled)), (out.astype(u.dtype), aux_tangent)


_dense_jacobian.defjvp(_dense_jacobian_jvp, symbolic_zeros=True)


def _zero_tangent(x):
    if jnp.issubdtype(jnp.result_type(x), jnp.inexact):
        return jnp.zeros_like(x)
    return np.zeros(jnp.shape(x), jax.dtypes.float0)


def _solve(theta0, axis0, data, valid, mask, delta, extent, evaluate=False, *, kind, elliptical, loss, solver,
           backend, max_steps, settle_accepted=False):
    """One robust least-squares solve; returns ``(theta, status, steps,
    at_solution)``, the last ``(J, r, modelled)``: the raw residuals of
    every valid measurement at ``theta``, their Jacobian in ``theta`` and
    which measurements the model predicts (``None`` from the jaxopt
    backend). With ``evaluate`` (optimistix only) it ends after
    the first evaluation: ``theta`` is then ``theta0`` and ``at_solution``
    the residuals and Jacobian there.

    optimistix sees a scaled problem: the step ``u = (theta - theta0) / S``
    with ``S`` the torus size for the centre and 1 for the angles and log
    radii, and the residuals divided by ``extent`` (the size of the
    measurements' coordinates). Both are then dimensionless, so one
    ``atol`` means the same in metres or millimetres, and the residual
    criterion sits above float32's rounding of the depth."""
    resid = _residual_fn(kind, elliptical)
    dtype = theta0.dtype
    # optimistix makes its damping and step-size scalars with jnp.array(1.0),
    # which is float64 under x64: keep the parameter vector in that default
    # dtype too (and the residuals in the data's), or its linear solves see
    # mixed structures. The residuals are computed in the data's dtype.
    wide = jnp.result_type(float)
    size = jnp.exp(theta0[5]) + jnp.exp(theta0[6])
    S = jnp.ones_like(theta0).at[:3].set(size).astype(wide)
    theta0 = theta0.astype(wide)

    raw = functools.partial(_raw_residuals, resid=resid, elliptical=elliptical)
    finish = functools.partial(_finish, loss=loss)

    def fn(u, args):
        return _dense_jacobian(raw, finish, u, args)

    args = _SolveArgs(data, valid, mask, delta, theta0, S, axis0, extent, jnp.asarray(evaluate))
    u0 = jnp.zeros_like(theta0)
    if backend == "jaxopt":
        from ._jaxopt import least_squares

        u, ok, steps = least_squares(lambda u, a: fn(u, a)[0], u0, args, max_steps=max_steps)
        status = jnp.where(ok, optx.RESULTS.successful._value, optx.RESULTS.max_steps_reached._value)
        return (theta0 + S * u).astype(dtype), status, steps, None
    sol = optx.least_squares(
        fn, _solver(solver, dtype, settle_accepted), u0, args, has_aux=True, max_steps=max_steps, throw=False
    )
    # The raw residuals and their Jacobian in theta at the solution (the
    # last accepted step's evaluation), from the solver's final state:
    # ``sol.aux`` is what the last step returned, which after an accepted
    # step is still the evaluation at the point before it.
    J, r, modelled = sol.state.aux
    J = (J / S).astype(r.dtype)
    return (theta0 + S * sol.value).astype(dtype), sol.result._value, sol.stats["num_steps"], (J, r, modelled)


def _canonical_sign(torus: Torus, toward) -> Torus:
    """``A`` or ``-A``, whichever points towards ``toward`` (or, with
    ``toward=None``, has a positive largest-magnitude component)."""
    if toward is None:
        flip = torus.axis[jnp.argmax(jnp.abs(torus.axis))] < 0
    else:
        flip = jnp.dot(torus.axis, toward - torus.center) < 0
    axis = jnp.where(flip, -torus.axis, torus.axis)
    return Torus(torus.center, axis, torus.R, torus.r1, torus.r2)


def _report_jacobian_of(resid, elliptical, torus, data, valid):
    """``(J, r, modelled)``: the raw residuals at ``torus``, their Jacobian
    in the reporting vector (:func:`torusfit._fit._params.report_vector`),
    by ``jacfwd``, and which measurements the model predicts."""

    def report_resid(q):
        r, modelled = resid(_params.from_report(q, torus.axis, elliptical), *data, valid)
        return r, (r, modelled)

    J, (r, modelled) = jax.jacfwd(report_resid, has_aux=True)(_params.report_vector(torus, elliptical))
    return J, r, modelled


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1))
def _report_jacobian(resid, elliptical, torus, data, valid, J, r):
    """``(J, r)``, the last solve's residuals and their Jacobian carried to
    the reporting vector, as the uncertainty's: the same values as
    :func:`_report_jacobian_of` (the same residuals at the same torus, by
    the chain rule), without compiling the residuals' derivatives a third
    time. Differentiated (``jax.grad`` of a fit's standard errors, say), it
    is :func:`_report_jacobian_of`'s, exactly."""
    return J, r


@_report_jacobian.defjvp
def _report_jacobian_jvp(resid, elliptical, primals, tangents):
    torus, data, valid, J, r = primals
    d_torus, d_data = tangents[:2]

    def exact(t, x):
        return _report_jacobian_of(resid, elliptical, t, x, valid)[:2]

    _, (dJ, dr) = jax.jvp(exact, (torus, data), (d_torus, d_data))
    return (J, r), (dJ, dr)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _held_residuals(resid, r, torus, data, valid):
    """``r``: the raw residuals at ``torus``, as a solve's last evaluation
    there returned them (optimistix's auxiliary output, which optimistix
    does not differentiate), for the next pass's masks and scale without
    evaluating them again. Differentiated, they are ``resid(torus, *data,
    valid)``'s."""
    return r


@_held_residuals.defjvp
def _held_residuals_jvp(resid, primals, tangents):
    r, torus, data, valid = primals
    _, dr = jax.jvp(lambda t, d: resid(t, *d, valid)[0], (torus, data), tuple(tangents[1:3]))
    return r, dr


def _theta_of_report_jacobian(torus, solved_axis, axis0, elliptical):
    """``d theta / d q``: how the last solve's parameters (tangent angles
    about ``axis0``, log radii) move with the reporting vector ``q`` at
    ``torus`` (angles about its axis, which may be the solve's ``-A``: the
    residuals do not change with the axis's sign). A P x P matrix, by
    ``jacfwd`` of the parameter maps alone."""
    sign = jnp.where(jnp.dot(torus.axis, solved_axis) < 0, -1, 1).astype(torus.axis.dtype)
    e1, e2 = _params.tangent_basis(axis0)

    def theta_of(q):
        t = _params.from_report(q, torus.axis, elliptical)
        A = sign * t.axis
        c = jnp.dot(A, axis0)  # axis0 + a1 e1 + a2 e2 is A / c
        radii = [jnp.log(t.R), jnp.log(t.r1)] + ([jnp.log(t.r2)] if elliptical else [])
        return jnp.concatenate([t.center, jnp.stack([jnp.dot(A, e1) / c, jnp.dot(A, e2) / c]), jnp.stack(radii)])

    return jax.jacfwd(theta_of)(_params.report_vector(torus, elliptical))


@stored_jit("fit_core", static_argnames=("kind", "model", "loss", "solver", "backend", "max_steps", "coarse"))
def fit_core(
    data: tuple,
    valid,
    init: Torus,
    key,
    loss_scale=None,
    noise=None,
    *,
    kind: str = "depth",
    model: str = "circular",
    loss: str = "cauchy",
    solver: str = "levenberg-marquardt",
    backend: str = "optimistix",
    max_steps: int = 100,
    coarse: int = COARSE,
) -> FitResult:
    """Fit a torus to flat measurements, starting from ``init``.

    Arguments:
        data: ``(origins (N, 3), directions (N, 3), depth (N,))`` for
            ``kind="depth"``, or ``(points (N, 3),)`` for ``kind="points"``.
        valid: ``(N,)`` which measurements to use.
        init: the starting torus.
        key: a ``jax.random`` key (reserved for randomised stages; the
            current stages are deterministic).
        loss_scale: where the robust loss turns from quadratic to robust, in
            residual units, in every pass; ``None`` estimates it (MAD of the
            residuals) and adds the polish (stage 3).
        noise: the measurements' noise, estimated independently of any
            model (for images, ``torusfit._fit._api.depth_noise`` of the
            returns fitted, which :func:`torusfit.fit` passes), or ``None``.
            Each pass's robust standard deviation is at most this (the
            module's note on the noise cap); ``None``, a NaN or a
            non-positive value caps nothing. Ignored with a given
            ``loss_scale``.
        kind, model, loss, solver, backend, max_steps: as :func:`torusfit.fit`.
        coarse: with more than this many measurements every pass but the
            last runs on this many of them, evenly strided (coarse to fine);
            the last pass and the uncertainty always use all of them.

    Returns:
        A :class:`FitResult` (``inliers`` of shape ``(N,)``, ``seconds`` NaN).
        Never raises on data: too few valid measurements or a failed solve
        give ``converged=False`` and a message.
    """
    if not (isinstance(coarse, int) and coarse > 0):
        raise ValueError(f"fit_core: coarse must be a positive int, got {coarse!r}")
    if noise is not None and jnp.ndim(noise) != 0:
        raise ValueError(f"fit_core: noise must be a scalar (or None), got shape {jnp.shape(noise)}")
    elliptical = model == "elliptical"
    dtype = init.center.dtype
    n_valid = jnp.sum(valid)
    resid = _residual_fn(kind, elliptical)
    first = data[0][jnp.argmax(valid)]  # a ray origin (or point) of the first measurement
    # Split the rays (points) into x/y/z components once, not in every step.
    if kind == "depth":
        data = (_components(data[0]), _components(data[1]), data[2])
    else:
        data = (_components(data[0]),)

    def robust_sigma(torus, r, mask):
        """MAD scale of the residuals ``r`` over ``mask``, floored at 1e-7 of the size."""
        return jnp.maximum(mad_scale(r, mask), 1e-7 * (torus.R + torus.r1))

    def scale_of(torus, r, mask, tuning=_TUNING[loss]):
        if loss_scale is not None:
            return jnp.asarray(loss_scale, dtype)
        sigma = robust_sigma(torus, r, mask)
        if noise is not None:
            # At most the measurements' own noise (the noise cap; a NaN or
            # non-positive ``noise`` caps nothing), never below robust_sigma's floor.
            given = jnp.asarray(noise, sigma.dtype)
            cap = jnp.maximum(given, 1e-7 * (torus.R + torus.r1))
            sigma = jnp.where((given > 0) & (cap < sigma), cap, sigma)
        return tuning * sigma

    solve = functools.partial(
        _solve, kind=kind, elliptical=elliptical, loss=loss, solver=solver, backend=backend,
        max_steps=max_steps,
    )

    # 1-3. Passes of one robust solve: the first from the start, with the
    # noise scale of the start's residuals; the second with the axis basis
    # re-centred at the first's solution and the scale re-estimated there;
    # with a robust loss, the polish. Above ``coarse`` measurements all but
    # the last run on an evenly strided subset of them (coarse to fine: they
    # take most of the steps, the last starts near the answer); else all run
    # on all of them in one loop (traced and compiled once).
    #
    # Each pass reads the residuals at its start from the carry: the
    # optimistix solves return those at their solution (their last
    # evaluation, which the uncertainty reads too), and the first pass on
    # each set of measurements is preceded by an iteration that only
    # evaluates them (a solve that ends after its first evaluation, at the
    # start). The program then holds one copy of the residuals, inside the
    # solver's Jacobian, rather than that and another to evaluate them alone
    # (the jaxopt backend, whose solve returns no residuals, evaluates them,
    # as does the last pass after a coarse loop: see below).
    held = backend != "jaxopt"

    def one_pass(i, carry, data=data, valid=valid, settle_accepted=False, evaluation=None, fresh=not held):
        current, _, steps = carry[:3]
        if fresh:
            r = resid(current, *data, valid)[0]
        else:
            r = _held_residuals(resid, jax.lax.stop_gradient(carry[3][1]), current, data, valid)
        if loss == "linear":
            # Plain least squares: it keeps every measurement.
            mask = valid
            delta = scale_of(current, r, mask)
        else:
            # The second pass drops gross outliers (beyond REJECT robust
            # standard deviations of the first pass's solution): Huber's
            # loss gives them a constant pull, which biases a fit with 10-30%
            # of them. The third (the polish) refits what lies within
            # POLISH_BAND of the second's with the loss's scale widened to
            # POLISH_SCALE: the robust loss has told the outliers apart, and
            # under Gaussian noise its default scale keeps 95% efficiency (on
            # 20 Gaussian scans per family the second pass's parameters lay
            # 0.2-0.4 standard errors RMS from a truth-started least-squares
            # fit). Least squares over the band (a scale of 1000) came
            # closer still, but it let the Kinect scans' flying pixels pull
            # two small, far elbow segments out of tolerance.
            # (The fit is then piecewise smooth in the data.)
            polish = i == 2
            sigma = robust_sigma(current, r, valid)
            keep = jnp.abs(r) <= jnp.where(polish, POLISH_BAND, REJECT) * sigma
            mask = jnp.where(i <= 0, valid, valid & keep)
            delta = scale_of(current, r, mask, jnp.where(polish, POLISH_SCALE, _TUNING[loss]))
        extent = current.R + current.r1 + jnp.linalg.norm(current.center - first)
        evaluate = False if evaluation is None else i == evaluation
        # A pass before the last also ends on an accepted step below the
        # settle size: the next pass starts from where it ends.
        settle = jnp.asarray(settle_accepted) | (i < n_passes - 1)
        theta, status, k, at_solution = solve(
            _params.to_theta(current, elliptical), current.axis, data, valid, mask, delta,
            jax.lax.stop_gradient(extent), evaluate, settle_accepted=settle,
        )
        new = _params.from_theta(theta, current.axis, elliptical)
        # (An evaluation keeps the torus as it was, and its tangents: the
        # solve's implicit derivative assumes a solution.)
        new = jax.tree.map(lambda a, b: jnp.where(evaluate, a, b), current, new)
        out = (new, jnp.asarray(status, jnp.int32), steps + jnp.where(evaluate, 0, jnp.asarray(k, jnp.int32)))
        # The residuals and Jacobian (in theta about its axis) at the
        # solution, for the next pass and the uncertainty.
        return (*out, at_solution, current.axis) if held else out

    def initial(torus, n):
        # The carry of a loop of passes: with held residuals, room for the
        # residuals, Jacobian and modelled mask at the solution (and the axis
        # they are about).
        carry = (torus, jnp.asarray(0, jnp.int32), jnp.asarray(0, jnp.int32))
        if not held:
            return carry
        p = _params.n_params(elliptical)
        rdtype = jax.tree.leaves(data)[-1].dtype
        at_solution = (jnp.zeros((n, p), rdtype), jnp.zeros((n,), rdtype), jnp.zeros((n,), bool))
        return (*carry, at_solution, torus.axis)

    def passes(first, stop, carry, **kwargs):
        # Passes first .. stop - 1 in one loop, with held residuals after an
        # evaluation (iteration first - 1).
        lo = first - 1 if held else first
        body = functools.partial(one_pass, evaluation=lo if held else None, **kwargs)
        return jax.lax.fori_loop(lo, stop, body, carry)

    # (A given loss_scale is kept in every pass: no polish then.)
    n_passes = 2 if loss == "linear" or loss_scale is not None else 3
    start = _params.from_theta(_params.to_theta(init, elliptical), init.axis, elliptical)
    n = valid.shape[0]
    if n > coarse:
        # All passes but the last on the subset (one loop: one compiled
        # solver), the last on all measurements. It starts within a few
        # standard errors of its optimum, where the robust Gauss-Newton
        # steps converge linearly (each ~1/4 of the last): it also ends on
        # an accepted step below the settle size (what is left is ~1/4 of
        # that).
        sub = jnp.arange(coarse) * (n // coarse)
        carry = passes(0, n_passes - 1, initial(start, coarse), data=jax.tree_util.tree_map(lambda x: x[sub], data),
                       valid=valid[sub])
        # (The last pass evaluates the residuals on all measurements alone:
        # an evaluation with the Jacobian there, which its solve's first step
        # repeats, took a 640x480 elbow's fit 1.11x as long.) A fresh pass
        # reads only the torus, status and steps of its carry.
        last = one_pass(n_passes - 1, carry[:3], settle_accepted=True, fresh=True)
    else:
        last = passes(0, n_passes, initial(start, n))
    torus, status, steps = last[:3]
    solved = torus
    torus = _canonical_sign(torus, first if kind == "depth" else None)

    # 4. Inliers, noise scale, covariance in the reporting basis: the
    # residuals and their exact Jacobian from the last solve's evaluation at
    # the solution (each row depends on its own measurement only, so the
    # other rows are zeroed afterwards).
    rep0 = _params.report_vector(torus, elliptical)

    if backend == "jaxopt":
        J, r, modelled = _report_jacobian_of(resid, elliptical, torus, data, valid)
    else:
        (J_theta, r, modelled), axis0 = last[3:]
        J = J_theta @ _theta_of_report_jacobian(torus, solved.axis, axis0, elliptical)
        J, r = _report_jacobian(resid, elliptical, torus, data, valid, J, r)
    inliers = valid & (jnp.abs(r) <= REJECT * robust_sigma(torus, r, valid))
    if loss == "linear":
        inliers = valid
    # The covariance's rows: the inliers the model predicts. A ray the
    # fitted model misses has the continuation's residual, a device that
    # keeps early iterates' data, not a measurement model: near tangency
    # its slope grows without bound, and one such row (residual near zero,
    # 7-9 times the next longest) made elbow segments' standard errors 2-7
    # times too small (docs/fitting.md, "The covariance's rows").
    rows = inliers & modelled
    J = jnp.where(rows[:, None], J, 0)
    n_in = jnp.sum(inliers)
    p = _params.n_params(elliptical)
    # (The noise scale is that of all the inliers, the continued ones too:
    # it also measures how well the model explains the data.)
    var = jnp.sum(jnp.where(inliers, r * r, 0)) / jnp.maximum(n_in - p, 1)
    # (J^T J)^-1 from the singular values of J itself, with unit columns
    # (centre in metres, angles in radians): forming J^T J would square the
    # condition number, which float32 cannot afford on a partly seen torus.
    d = jnp.sqrt(jnp.maximum(jnp.sum(J * J, 0), jnp.finfo(dtype).tiny))
    _, sv, vt = jnp.linalg.svd(jnp.linalg.qr(J / d, mode="r"))
    cond_ok = sv[-1] > COND_LIMIT * jnp.finfo(dtype).eps * sv[0]
    cov = var * ((vt.T / jnp.maximum(sv, jnp.finfo(dtype).tiny) ** 2) @ vt) / d[:, None] / d[None, :]
    stderr = jnp.sqrt(jnp.maximum(jnp.diag(cov), 0))

    flags = jnp.asarray(0, jnp.int32)
    flags |= jnp.where(n_valid < MIN_VALID, FLAG_TOO_FEW, 0)
    rel = stderr[5:] / jnp.abs(rep0[5:])
    ill = ~cond_ok | jnp.any(rel > 0.25) | jnp.any(stderr[:3] > 0.5 * torus.R)
    flags |= jnp.where(ill, FLAG_ILL_CONDITIONED, 0)
    flags |= jnp.where(n_in < 0.5 * n_valid, FLAG_FEW_INLIERS, 0)
    finite = jnp.all(jnp.isfinite(rep0)) & jnp.all(jnp.isfinite(cov))
    flags |= jnp.where(finite, 0, FLAG_NOT_FINITE)
    converged = (status == optx.RESULTS.successful._value) & (flags == 0)
    rms = jnp.sqrt(jnp.sum(jnp.where(inliers, r * r, 0)) / jnp.maximum(n_in, 1))
    return FitResult(
        torus=torus,
        covariance=cov,
        stderr=stderr,
        converged=converged,
        status=jnp.asarray(status, jnp.int32),
        flags=flags,
        iterations=steps,
        rms=rms,
        scale=jnp.sqrt(var),
        inliers=inliers,
        seconds=jnp.asarray(jnp.nan, dtype),
        model=model,
    )
