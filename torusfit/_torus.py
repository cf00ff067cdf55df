"""The torus model: a pytree of centre, axis, radii and an optional angular segment."""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._arrays import as_float, is_concrete


def _check_finite(name: str, x) -> np.ndarray:
    v = np.asarray(x)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"Torus.{name} must be finite, got {v!r}")
    return v


def _check_vec3(name: str, x) -> None:
    if jnp.shape(x)[-1:] != (3,):
        raise ValueError(f"Torus.{name} must have shape (..., 3), got {jnp.shape(x)}")


class Torus(eqx.Module):
    """A torus with an elliptical cross-section, optionally cut to an angular segment.

    The surface is ``y**2 / r2**2 + (rho - R)**2 / r1**2 == 1`` with
    ``y = (P - center) . axis`` the height along the axis and ``rho`` the
    distance of ``P`` from the axis.

    Fields (each may carry the same leading batch shape ``S``):
        center: ``S + (3,)``, the centre ``C``.
        axis: ``S + (3,)``, the axis of revolution ``A`` (normalised by the
            constructor; :func:`torusfit.intersect` normalises it again, so a
            pytree rebuilt without ``__init__`` stays valid).
        R: ``S``, the major radius (centre to the middle of the tube).
        r1: ``S``, the radial semi-axis of the cross-section, in the
            equatorial plane.
        r2: ``S``, the axial semi-axis of the cross-section, along ``axis``.
            ``r1 == r2`` is the circular torus.
        ref_dir: ``S + (3,)`` or ``None``. For a segment, the direction
            (perpendicular to the axis) where the segment starts.
        sweep: ``S`` or ``None``. For a segment, its angle in radians in
            ``(0, 2 pi]``, counter-clockwise about ``axis`` (right-hand rule)
            from ``ref_dir``. ``None`` is the full torus.

    Spindle and horn tori (``r1 >= R``) are intersected exactly: hits are
    roots of the un-squared implicit function, so the inner-sheet ghost roots of
    the squared quartic are never reported.

    Concrete invalid values raise ``ValueError`` naming the field; traced values
    (inside ``jit``) are not checked.
    """

    center: Float[Array, "*S 3"]
    axis: Float[Array, "*S 3"]
    R: Float[Array, "*S"]
    r1: Float[Array, "*S"]
    r2: Float[Array, "*S"]
    ref_dir: Float[Array, "*S 3"] | None = None
    sweep: Float[Array, "*S"] | None = None

    def __init__(
        self,
        center: ArrayLike,
        axis: ArrayLike,
        R: ArrayLike,
        r1: ArrayLike,
        r2: ArrayLike,
        *,
        ref_dir: ArrayLike | None = None,
        sweep: ArrayLike | None = None,
    ):
        center, axis, R, r1, r2 = (as_float(x, f"Torus.{n}") for x, n in zip(
            (center, axis, R, r1, r2), ("center", "axis", "R", "r1", "r2")))
        _check_vec3("center", center)
        _check_vec3("axis", axis)
        if (ref_dir is None) != (sweep is None):
            raise ValueError("Torus.ref_dir and Torus.sweep must be given together")
        values = dict(center=center, axis=axis, R=R, r1=r1, r2=r2)
        if ref_dir is not None:
            ref_dir, sweep = as_float(ref_dir, "Torus.ref_dir"), as_float(sweep, "Torus.sweep")
            _check_vec3("ref_dir", ref_dir)
            values.update(ref_dir=ref_dir, sweep=sweep)
        for name, x in values.items():
            if is_concrete(x):
                _check_finite(name, x)
        for name in ("R", "r1", "r2"):
            x = values[name]
            if is_concrete(x) and np.any(np.asarray(x) <= 0):
                raise ValueError(f"Torus.{name} must be > 0, got {np.asarray(x)!r}")
        norm = jnp.linalg.norm(axis, axis=-1, keepdims=True)
        if is_concrete(norm) and np.any(np.asarray(norm) == 0):
            raise ValueError("Torus.axis must be non-zero")
        axis = axis / norm
        if ref_dir is not None:
            ref_dir = ref_dir - jnp.sum(ref_dir * axis, -1, keepdims=True) * axis
            rnorm = jnp.linalg.norm(ref_dir, axis=-1, keepdims=True)
            if is_concrete(rnorm) and np.any(np.asarray(rnorm) <= 1e-6 * np.max(
                np.linalg.norm(np.asarray(values["ref_dir"]), axis=-1)
            )):
                raise ValueError("Torus.ref_dir must be non-zero and not parallel to the axis")
            ref_dir = ref_dir / rnorm
            if is_concrete(sweep) and np.any(
                (np.asarray(sweep) <= 0) | (np.asarray(sweep) > 2 * math.pi + 1e-6)
            ):
                raise ValueError(f"Torus.sweep must be in (0, 2 pi], got {np.asarray(sweep)!r}")
        self.center, self.axis, self.R, self.r1, self.r2 = center, axis, R, r1, r2
        self.ref_dir, self.sweep = ref_dir, sweep

    @classmethod
    def circular(
        cls, center: ArrayLike, axis: ArrayLike, R: ArrayLike, r: ArrayLike, **segment
    ) -> "Torus":
        """A torus with a circular cross-section of radius ``r`` (``r1 = r2 = r``)."""
        return cls(center, axis, R, r, r, **segment)

    @property
    def is_segment(self) -> bool:
        """Whether this torus is cut to an angular range."""
        return self.sweep is not None

    @property
    def size(self) -> Array:
        """The torus's extent from its centre: ``R + max(r1, r2)``."""
        return self.R + jnp.maximum(self.r1, self.r2)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """The leading batch shape ``S`` shared by the fields."""
        return jnp.broadcast_shapes(
            self.center.shape[:-1], self.axis.shape[:-1], self.R.shape, self.r1.shape, self.r2.shape
        )

    def volume(self) -> Array:
        """Enclosed volume ``2 pi^2 R r1 r2``, times the swept fraction for a segment."""
        v = 2 * jnp.pi**2 * self.R * self.r1 * self.r2
        if self.sweep is not None:
            v = v * self.sweep / (2 * jnp.pi)
        return v
