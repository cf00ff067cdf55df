"""Batch ray queries on arrays larger than one call should hold: chunked, streamed."""

from __future__ import annotations

import collections
import functools

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._arrays import float_dtype
from ._intersect import intersect
from ._programs import stored_jit
from ._sharding import ray_mesh, ray_spec
from ._threads import cores, submit
from ._torus import Torus


def _chunk_body(torus: Torus, o, d):
    h = intersect(torus, o, d)
    return h.t, h.hit, h.point, h.normal


@functools.cache
def _chunk_fn(mesh):
    """The jitted chunk kernel; over a mesh, each device runs it on its slice."""
    if mesh is None:  # kept on disk: a later process loads it (torusfit._programs)
        return stored_jit("raycast_chunk")(_chunk_body)
    rays, rays3 = ray_spec(1), ray_spec(2)
    return jax.jit(
        jax.shard_map(
            _chunk_body,
            mesh=mesh,
            in_specs=(jax.sharding.PartitionSpec(), rays3, rays3),
            out_specs=(rays, rays, rays3, rays3),
        )
    )


# Rays per chunk: large enough that copying a chunk in and out costs little
# next to intersecting it (measured 65536 -> 262144: 11 -> 12.7 Mray/s over
# two CPU devices), small enough to keep memory at a few tens of MB.
DEFAULT_CHUNK = 1 << 18


def raycast(
    torus: Torus,
    origins: np.ndarray,
    directions: np.ndarray,
    *,
    chunk: int = DEFAULT_CHUNK,
    dtype=None,
    progress: Callable[[int, int], None] | None = None,
    out: dict[str, np.ndarray] | None = None,
    devices: Sequence[jax.Device] | None = None,
) -> dict[str, np.ndarray]:
    """First hits of many rays, computed chunk by chunk into numpy arrays.

    For batches too large to pass through one :func:`torusfit.intersect` call
    (memory) or where throughput matters on CPU: every chunk has the same
    shape, so there is one compilation; on a single CPU device the chunks are
    computed and copied out from one thread per core, elsewhere dispatched
    ahead while the previous one is copied out; peak memory beyond the
    inputs and outputs is a few chunks per thread.

    Arguments:
        torus: an unbatched :class:`Torus`.
        origins, directions: ``(N, 3)`` arrays (numpy, memory-mapped or JAX).
        chunk: rays per chunk (default 262,144).
        dtype: working dtype (default: float32; float64 for float64 or
            integer inputs when x64 is enabled, as in :func:`intersect`).
        progress: called as ``progress(done, total)`` after each chunk.
        out: preallocated outputs to fill (e.g. ``np.lib.format.open_memmap``
            files for batches larger than memory): a dict with any of the
            keys ``t``, ``hit``, ``point``, ``normal``; missing keys are
            allocated.
        devices: the devices to split each chunk over (a 1-D
            ``jax.sharding`` mesh over rays, ``jax.shard_map``); default
            ``jax.devices()``: all GPUs, all hosts under
            ``jax.distributed``, the host CPU split by
            :func:`torusfit.use_cpu_devices`. The chunk
            is rounded up to a multiple of their count.

    Returns:
        ``dict(t=(N,), hit=(N,), point=(N, 3), normal=(N, 3))`` numpy arrays,
        as :class:`torusfit.Hit` defines them.
    """
    origins = np.asarray(origins) if not hasattr(origins, "shape") else origins
    directions = np.asarray(directions) if not hasattr(directions, "shape") else directions
    if origins.ndim != 2 or origins.shape[-1] != 3:
        raise ValueError(f"raycast: origins must have shape (N, 3), got {origins.shape}")
    if directions.shape != origins.shape:
        raise ValueError(
            f"raycast: directions must match origins' shape {origins.shape}, got {directions.shape}"
        )
    if torus.batch_shape != ():
        raise ValueError(f"raycast: expects one torus, got batch shape {torus.batch_shape}")
    if chunk < 1:
        raise ValueError(f"raycast: chunk must be positive, got {chunk}")
    if dtype is None:
        dtype = float_dtype("raycast", origins.dtype, directions.dtype)
    dtype = np.dtype(jax.dtypes.canonicalize_dtype(dtype))
    n = origins.shape[0]
    shapes = dict(t=((n,), dtype), hit=((n,), bool), point=((n, 3), dtype), normal=((n, 3), dtype))
    out = {} if out is None else dict(out)
    for key, (shape, dt) in shapes.items():
        if key not in out:
            out[key] = np.empty(shape, dt)
        elif out[key].shape != shape:
            raise ValueError(f"raycast: out[{key!r}] must have shape {shape}, got {out[key].shape}")
    torus = jax.tree.map(lambda x: jnp.asarray(x, dtype), torus)
    mesh = ray_mesh(devices)
    if mesh is not None:
        k = mesh.devices.size
        chunk = -(-chunk // k) * k
    kernel = _chunk_fn(mesh)

    def launch(start):
        stop = min(start + chunk, n)
        o = np.asarray(origins[start:stop], dtype)
        d = np.asarray(directions[start:stop], dtype)
        if stop - start < chunk:  # pad the tail so every chunk has one shape
            pad = chunk - (stop - start)
            o = np.concatenate([o, np.zeros((pad, 3), dtype)])
            d = np.concatenate([d, np.zeros((pad, 3), dtype)])
        return start, stop, kernel(torus, o, d)

    def copy_out(s0, s1, res):
        for key, arr in zip(("t", "hit", "point", "normal"), res):
            out[key][s0:s1] = np.asarray(arr)[: s1 - s0]
        return s1

    workers = 1 if mesh is not None else min(cores(), -(-n // chunk))
    if workers > 1:
        # XLA on CPU runs the kernel's loop over tiles on one core: chunks
        # computed and copied out from one thread per core run at once.
        def begin(start):
            return submit(workers, lambda: copy_out(*launch(start)))

        def finish(future):
            return future.result()
    else:
        # JAX dispatches asynchronously, so the CPU computes the next chunks
        # while this one is copied out.
        begin = launch

        def finish(launched):
            return copy_out(*launched)

    # A few chunks in flight; progress in order, from this thread.
    pending = collections.deque()

    def finish_first():
        done = finish(pending.popleft())
        if progress is not None:
            progress(done, n)

    for start in range(0, n, chunk):
        pending.append(begin(start))
        if len(pending) > 2 * workers:
            finish_first()
    while pending:
        finish_first()
    return out
