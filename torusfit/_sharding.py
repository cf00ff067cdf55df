"""Rays spread over devices with JAX's own engine (``jax.sharding``).

One idea: a 1-D device mesh whose single axis, ``"rays"``, splits the ray
(measurement) axis. Every per-ray computation in torusfit is independent
across rays, so

- :func:`torusfit.raycast` runs each chunk under ``jax.shard_map`` over the
  mesh (each device intersects its slice with the kernel it would use alone);
- :func:`torusfit.fit` places the flat rays, depths and mask with a
  ``NamedSharding`` over the mesh, and XLA's partitioner (GSPMD) splits the
  residuals and Jacobians inside the jitted fitting core; the few reductions
  (normal equations, robust scale) become all-reduces.

By default the mesh spans ``jax.devices()``: one CPU (nothing changes), all
GPUs of a host, or, after ``jax.distributed.initialize()``, every device of a
multi-host job. With a single device no mesh is made and the single-device
code runs unchanged.

On a CPU, JAX makes one device, and XLA runs a loop (the intersector's loop
over tiles of rays) on one core of it. Without a mesh, ``intersect`` on
concrete rays and ``raycast`` therefore run one part of the rays per core,
each from its own thread. :func:`use_cpu_devices` (before any JAX
computation; ``torusfit raycast`` does it) splits the host into one device
per core instead, which also splits a fit's rays. It changes JAX's
process-wide configuration, which is why importing torusfit does not do it.
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` does the same from
the environment.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "rays"


def use_cpu_devices(n: int | None = None) -> int:
    """Make JAX's CPU platform ``n`` devices (default: one per core this
    process may run on), so that torusfit's per-ray work runs on all cores.

    Call it before any JAX computation (JAX fixes the device count when its
    backend starts). Returns ``n``.

    Raises:
        ValueError: ``n`` < 1.
        RuntimeError: JAX's backend has already started with another number
            of CPU devices.
    """
    if n is None:
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    if isinstance(n, bool) or not (isinstance(n, int) and n >= 1):
        raise ValueError(f"use_cpu_devices: n must be a positive int, got {n!r}")
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError as err:
        have = len(jax.devices("cpu"))
        if have == n:
            return n
        raise RuntimeError(
            f"use_cpu_devices: JAX has already started with {have} CPU device(s); call "
            "torusfit.use_cpu_devices() before any JAX computation, or set "
            f"XLA_FLAGS=--xla_force_host_platform_device_count={n} before starting Python"
        ) from err
    return n


def ray_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh | None:
    """A 1-D mesh ``("rays",)`` over ``devices`` (default ``jax.devices()``),
    or ``None`` for a single device."""
    # (A string or a single device is not a sequence of them, though list() takes it.)
    listed = None if isinstance(devices, (str, jax.Device)) else list(jax.devices() if devices is None else devices)
    if listed is None or not all(isinstance(x, jax.Device) for x in listed):
        raise ValueError(f"devices must be a sequence of jax.Device, got {devices!r}")
    if not listed:
        raise ValueError("ray_mesh: no devices given")
    devices = listed
    if len(devices) == 1:
        return None
    return Mesh(np.asarray(devices), (AXIS,))


def ray_spec(ndim: int) -> PartitionSpec:
    """Split the leading (ray) axis of an ``ndim``-dimensional array."""
    return PartitionSpec(AXIS, *([None] * (ndim - 1)))


def padded_size(n: int, mesh: Mesh | None) -> int:
    """``n`` rounded up to a multiple of the mesh's device count."""
    k = 1 if mesh is None else mesh.devices.size
    return -(-n // k) * k


def shard_rays(x, mesh: Mesh | None, fill=None):
    """Pad the leading axis of ``x`` to :func:`padded_size` and place it split
    over ``mesh`` (``x`` unchanged for ``mesh=None``). The padding repeats the
    last row (a valid ray stays a valid ray), or is ``fill`` if given (use
    ``False`` for masks, so padded rays are ignored)."""
    if mesh is None:
        return x
    x = jax.numpy.asarray(x)
    pad = padded_size(x.shape[0], mesh) - x.shape[0]
    if pad:
        widths = [(0, pad)] + [(0, 0)] * (x.ndim - 1)
        if fill is None:
            x = jax.numpy.pad(x, widths, mode="edge")
        else:
            x = jax.numpy.pad(x, widths, constant_values=fill)
    return jax.device_put(x, NamedSharding(mesh, ray_spec(x.ndim)))
