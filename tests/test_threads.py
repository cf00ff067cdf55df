"""torusfit._threads: NumPy's and SciPy's BLAS kept to the calling thread
during a fit (from the main thread), and the process's own settings given
back after."""

from __future__ import annotations

import threading

import numpy as np
import threadpoolctl

import data_synth
import torusfit
from torusfit import _threads


def _blas_threads() -> list[int]:
    # A controller of its own (not the module's), made after SciPy's LAPACK is loaded.
    import scipy.linalg.cython_lapack  # noqa: F401

    return [lib["num_threads"] for lib in threadpoolctl.ThreadpoolController().select(user_api="blas").info()]


def test_blas_runs_in_the_caller_inside_and_the_settings_come_back():
    import scipy.linalg.cython_lapack  # noqa: F401

    with threadpoolctl.threadpool_limits(2, user_api="blas"):  # a user's setting, above 1
        before = _blas_threads()
        assert len(before) >= 2 and all(n == 2 for n in before), before  # NumPy's and SciPy's
        with _threads.one_blas_thread():
            assert all(n == 1 for n in _blas_threads())
            with _threads.one_blas_thread():  # reentrant
                assert all(n == 1 for n in _blas_threads())
            assert all(n == 1 for n in _blas_threads())
        assert _blas_threads() == before
        # Another thread changes nothing.
        seen = []
        worker = threading.Thread(target=lambda: seen.append(_enter_and_read()))
        worker.start()
        worker.join()
        assert seen == [before] and _blas_threads() == before


def _enter_and_read():
    with _threads.one_blas_thread():
        return _blas_threads()


def test_a_fit_leaves_the_blas_settings_as_it_found_them():
    scan = data_synth.synth("random", seed=0)
    o, d = (np.asarray(x, np.float32) for x in scan.rays())
    with threadpoolctl.threadpool_limits(2, user_api="blas"):
        before = _blas_threads()

        res = torusfit.fit(o, d, np.asarray(scan.depth, np.float32))
        assert bool(res.converged), res.message
        assert _blas_threads() == before
