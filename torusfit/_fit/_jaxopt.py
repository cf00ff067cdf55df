"""The jaxopt backend: jaxopt's Levenberg-Marquardt on a flat parameter vector.

jaxopt is unmaintained (it warns so at import) and is kept as a second,
independent solver because the design names it. It is imported here only,
lazily, when ``backend="jaxopt"`` is asked for. Its solver is broken on
pytree parameters (jaxopt issue #505), so it is given the flat vector that
the optimistix backend uses too.
"""

from __future__ import annotations

import jax.numpy as jnp


def least_squares(fn, theta0, args, *, max_steps: int):
    """Minimise ``0.5 |fn(theta, args)|^2``; returns ``(theta, converged, steps)``.

    ``theta`` is a dimensionless step that starts at 0. jaxopt's step test,
    ``|delta| <= xtol (|theta| - xtol)``, is relative to ``|theta|`` and so
    never holds near 0: the solver sees ``theta + 1`` instead, which makes
    the test an absolute one. (Without it a solve started at the optimum
    could stop only on its gradient test, which rounding of the residuals
    can keep just above ``gtol`` in float64.)
    """
    import jaxopt  # noqa: PLC0415  (lazy on purpose: see the module docstring)

    tol = 1e-5 if jnp.finfo(theta0.dtype).bits <= 32 else 1e-10
    shift = jnp.ones_like(theta0)
    solver = jaxopt.LevenbergMarquardt(
        residual_fun=lambda w, a: fn(w - shift, a),
        maxiter=max_steps,
        tol=tol,
        xtol=tol,
        gtol=tol,
        stop_criterion="madsen-nielsen",
        solver="cholesky",
        materialize_jac=True,
        implicit_diff=False,
        jit=True,
    )
    w, state = solver.run(theta0 + shift, args)
    converged = state.iter_num < max_steps
    return w - shift, converged, state.iter_num
