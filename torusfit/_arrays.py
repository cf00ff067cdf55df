"""Inputs as arrays of the floating dtype torusfit computes in."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array


def is_concrete(x) -> bool:
    """Whether ``x`` has values now (not a tracer inside ``jit``, ``vmap``, ...)."""
    return not isinstance(x, jax.core.Tracer)


def float_dtype(caller: str, *xs):
    """The floating dtype ``xs`` promote to: float32 at least, JAX's default
    float for integers and bools. Complex values raise a ``TypeError`` naming
    ``caller`` (casting would drop their imaginary parts)."""
    dtype = jnp.result_type(*xs, jnp.float32)
    if jnp.issubdtype(dtype, jnp.complexfloating):
        raise TypeError(f"{caller}: inputs must be real, got {dtype} values")
    return dtype if jnp.issubdtype(dtype, jnp.floating) else jnp.result_type(float)


def as_float(x, name: str) -> Array:
    """``x`` as a JAX array: floating values as they are (a Python float
    stays weakly typed), integers and bools as JAX's default float; complex
    values, and values that are not numbers, raise a ``TypeError`` naming
    ``name``."""
    try:
        x = jnp.asarray(x)
    except TypeError as err:
        raise TypeError(f"{name} must be real numbers, got {x!r:.80}") from err
    float_dtype(name, x)  # complex values raise
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))
