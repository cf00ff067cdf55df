"""Test configuration: enable float64 in JAX for the whole test session (never in the library)."""

import jax

jax.config.update("jax_enable_x64", True)
