"""The fit's parameter vector: no gauge freedom, unit axis, positive radii.

``theta = [cx, cy, cz, a1, a2, log R, log r1, (log r2)]``: 7 parameters for a
circular torus, 8 for an elliptical one. The axis is
``normalise(A0 + a1 e1 + a2 e2)`` in a tangent basis ``(e1, e2)`` at a
reference axis ``A0`` that the caller re-centres (the fit starts each solve
with ``a = 0`` at the current axis), so the update is well conditioned for
any axis direction.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from .._torus import Torus


def tangent_basis(axis: Float[Array, "3"]) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """An orthonormal basis ``(e1, e2)`` perpendicular to the unit ``axis``.

    ``e1`` is the normalised projection of whichever world axis (x, y or z)
    is least aligned with ``axis``, taken in that order of preference, so
    the basis is a deterministic, documented function of the axis; ``e2 =
    axis x e1``. The covariance of a fit reports the axis as the two angles
    about this basis at the fitted axis (small rotations towards ``e1`` and
    ``e2``, in radians).
    """
    eye = jnp.eye(3, dtype=axis.dtype)
    k = jnp.argmin(jnp.abs(axis))
    ref = eye[k]
    e1 = ref - jnp.dot(ref, axis) * axis
    e1 = e1 / jnp.linalg.norm(e1)
    e2 = jnp.cross(axis, e1)
    return e1, e2


def n_params(elliptical: bool) -> int:
    return 8 if elliptical else 7


def to_theta(torus: Torus, elliptical: bool) -> Float[Array, " P"]:
    """The parameter vector of ``torus`` with the tangent angles at zero."""
    radii = [jnp.log(torus.R), jnp.log(torus.r1)]
    if elliptical:
        radii.append(jnp.log(torus.r2))
    zero = jnp.zeros((2,), torus.center.dtype)
    return jnp.concatenate([torus.center, zero, jnp.stack(radii)])


def from_theta(theta: Float[Array, " P"], axis0: Float[Array, "3"], elliptical: bool) -> Torus:
    """The torus of a parameter vector, with tangent angles about ``axis0``."""
    e1, e2 = tangent_basis(axis0)
    axis = axis0 + theta[3] * e1 + theta[4] * e2
    axis = axis / jnp.linalg.norm(axis)
    R = jnp.exp(theta[5])
    r1 = jnp.exp(theta[6])
    r2 = jnp.exp(theta[7]) if elliptical else r1
    return Torus(theta[:3], axis, R, r1, r2)


def from_report(p: Float[Array, " P"], axis0: Float[Array, "3"], elliptical: bool) -> Torus:
    """The torus of a *reporting* vector ``[C, a1, a2, R, r1, (r2)]`` (radii
    not logged): the basis in which the covariance is given."""
    e1, e2 = tangent_basis(axis0)
    axis = axis0 + p[3] * e1 + p[4] * e2
    axis = axis / jnp.linalg.norm(axis)
    r2 = p[7] if elliptical else p[6]
    return Torus(p[:3], axis, p[5], p[6], r2)


def report_vector(torus: Torus, elliptical: bool) -> Float[Array, " P"]:
    radii = [torus.R, torus.r1] + ([torus.r2] if elliptical else [])
    zero = jnp.zeros((2,), torus.center.dtype)
    return jnp.concatenate([torus.center, zero, jnp.stack(radii)])


def param_names(elliptical: bool) -> tuple[str, ...]:
    """The names of :func:`report_vector`'s entries."""
    names = ("cx", "cy", "cz", "axis_e1", "axis_e2", "R", "r1")
    return names + ("r2",) if elliptical else names
