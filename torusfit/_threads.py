"""Concrete work spread over the host's cores from threads.

XLA on CPU runs the kernels inside a loop (the intersector's loop over
tiles, the solver's iterations) on one core, and programs dispatched from
one thread run one after the other; programs started from separate threads
run at once. So independent programs on concrete arrays (the parts of a
large ray batch, the fits of several scans or from several starts) run
from a pool of one thread per core.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import functools
import os
import threading
import types
from collections.abc import Callable, Sequence

import jax
from threadpoolctl import ThreadpoolController

_PREFIX = "torusfit-worker"
_LOCK = threading.Lock()
_POOLS: dict[int, concurrent.futures.ThreadPoolExecutor] = {}


def cores() -> int:
    """Threads to split concrete CPU work over: one per core this process may
    use; 1 off the CPU (a GPU runs one program's kernels in parallel itself),
    and 1 in a thread of these pools (no nesting, which could deadlock)."""
    if threading.current_thread().name.startswith(_PREFIX) or jax.default_backend() != "cpu":
        return 1
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _pool(k: int) -> concurrent.futures.ThreadPoolExecutor:
    with _LOCK:
        if k not in _POOLS:
            _POOLS[k] = concurrent.futures.ThreadPoolExecutor(k, thread_name_prefix=f"{_PREFIX}-{k}")
        return _POOLS[k]


if hasattr(os, "register_at_fork"):  # a forked child has none of the parent's threads
    os.register_at_fork(after_in_child=_POOLS.clear)


def submit(k: int, fn: Callable, *args) -> concurrent.futures.Future:
    """``fn(*args)`` on a process-wide pool of ``k`` threads, under the
    caller's ``jax_enable_x64`` (a ``with jax.enable_x64(...)`` block holds
    for its own thread only: a worker would otherwise trace float64 arrays
    as float32)."""
    x64 = bool(jax.config.jax_enable_x64)

    def run():
        with jax.enable_x64(x64):
            return fn(*args)

    return _pool(k).submit(run)


def map_in_threads(fn: Callable, items: Sequence) -> list:
    """``[fn(x) for x in items]``, from :func:`cores` threads at once where
    there are several (the results in order; the first error is raised)."""
    k = min(cores(), len(items))
    if k <= 1:
        return [fn(x) for x in items]
    futures = [submit(k, fn, x) for x in items]
    return [f.result() for f in futures]


# How many main-thread callers are inside one_blas_thread, and the limiter
# that undoes the limit when the last one leaves.
_BLAS_HELD = types.SimpleNamespace(depth=0, limiter=None)


@functools.cache
def _blas() -> ThreadpoolController:
    import scipy.linalg.cython_lapack  # noqa: F401 - loads SciPy's OpenBLAS, which jaxlib calls

    return ThreadpoolController()


@contextlib.contextmanager
def one_blas_thread():
    """The BLAS libraries of NumPy and of SciPy (whose LAPACK jaxlib's CPU
    kernels call: the fit's QR, SVD, eigh and Cholesky) run in the calling
    thread alone while the main thread is inside (reentrant; the process's
    own settings come back when it leaves). OpenBLAS's worker threads spin
    after each call, and on a CPU that takes cores from XLA's programs: over
    20 clean 160x120 scans on 2 cores a fit took 0.040 s with two OpenBLAS
    threads and 0.028 s with one, its worker threads having spun for 5.4 s
    of CPU time in the 80 fits (stop 48). Other threads change nothing
    (OpenBLAS 0.3.31 ignored a limit set from one, measured at stop 48), so
    only the main thread touches the count: ``fit_many`` holds the limit
    there while its workers fit."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    if _BLAS_HELD.depth == 0:
        _BLAS_HELD.limiter = _blas().limit(limits=1, user_api="blas")
    _BLAS_HELD.depth += 1
    try:
        yield
    finally:
        _BLAS_HELD.depth -= 1
        if _BLAS_HELD.depth == 0:
            _BLAS_HELD.limiter.restore_original_limits()
            _BLAS_HELD.limiter = None


def blas_in_caller(fn: Callable) -> Callable:
    """``fn`` run inside :func:`one_blas_thread`."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with one_blas_thread():
            return fn(*args, **kwargs)

    return wrapper
