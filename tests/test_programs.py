"""The traced programs kept beside JAX's persistent compilation cache
(torusfit._programs): a program read back from disk must give the jitted
function's results, and anything unusual must fall back to plain jit."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from torusfit import Torus
from torusfit._programs import StoredProgram, store_dir


def _model(torus, x, key, *, power):
    """A small program with a pytree argument and output, a key and a static option."""
    noise = jax.random.normal(key, x.shape, x.dtype)
    return {"y": torus.R * x**power + noise, "sum": jnp.sum(x)}, torus


@pytest.fixture
def cache_dir(tmp_path):
    old = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(tmp_path))
    try:
        yield tmp_path
    finally:
        jax.config.update("jax_compilation_cache_dir", old)


def _args():
    torus = Torus(center=jnp.zeros(3), axis=jnp.array([0.0, 0.0, 1.0]), R=2.0, r1=0.5, r2=0.5)
    return torus, jnp.linspace(0.0, 1.0, 16), jax.random.key(3)


def test_off_without_the_compilation_cache():
    old = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    try:
        assert store_dir() is None
        prog = StoredProgram(_model, "model")
        out, _ = prog(*_args(), power=2)
        assert out["y"].shape == (16,)
    finally:
        jax.config.update("jax_compilation_cache_dir", old)


def test_a_program_read_back_gives_the_jitted_results(cache_dir):
    ref, ref_torus = jax.jit(_model, static_argnames="power")(*_args(), power=2)
    first = StoredProgram(_model, "model", ("power",))
    out1, _ = first(*_args(), power=2)
    files = sorted((cache_dir / "torusfit-programs").glob("model-*.pkl"))
    assert len(files) == 1
    # A fresh instance (as in a new process) reads the file instead of tracing.
    second = StoredProgram(_model, "model", ("power",))
    second._fun = None  # tracing it now would fail
    out2, torus2 = second(*_args(), power=2)
    for out in (out1, out2):
        np.testing.assert_array_equal(out["y"], ref["y"])
        np.testing.assert_array_equal(out["sum"], ref["sum"])
    assert isinstance(torus2, Torus) and float(torus2.R) == float(ref_torus.R)
    # Another static option, shape or dtype is another program.
    second._fun = _model
    second(*_args(), power=3)
    torus, x, key = _args()
    second(torus, x[:8], key, power=2)
    assert len(list((cache_dir / "torusfit-programs").glob("model-*.pkl"))) == 3


def test_traced_calls_and_broken_files_fall_back_to_jit(cache_dir):
    prog = StoredProgram(_model, "model", ("power",))
    torus, x, key = _args()
    # Under a transformation nothing is stored, and gradients work.
    g = jax.grad(lambda x: prog(torus, x, key, power=2)[0]["sum"])(x)
    np.testing.assert_allclose(g, np.ones(16))
    assert not (cache_dir / "torusfit-programs").exists()
    ref, _ = prog(torus, x, key, power=2)
    (path,) = (cache_dir / "torusfit-programs").glob("model-*.pkl")
    path.write_bytes(b"not a program")
    fresh = StoredProgram(_model, "model", ("power",))
    out, _ = fresh(torus, x, key, power=2)
    np.testing.assert_array_equal(out["y"], ref["y"])
    assert path.read_bytes() != b"not a program"  # replaced by a good one


def test_option_errors_reach_the_caller(cache_dir):
    def checked(x, *, n):
        if n < 0:
            raise ValueError("n must be >= 0")
        return x * n

    prog = StoredProgram(checked, "checked", ("n",))
    with pytest.raises(ValueError, match="n must be"):
        prog(jnp.ones(3), n=-1)
    np.testing.assert_array_equal(prog(jnp.ones(3), n=2), 2 * np.ones(3))


def test_a_default_left_out_or_spelled_out_is_one_program(cache_dir):
    def scaled(x, *, power=2):
        return x**power

    prog = StoredProgram(scaled, "scaled", ("power",))
    x = jnp.linspace(0.0, 1.0, 8)
    np.testing.assert_array_equal(prog(x), prog(x, power=2))
    assert len(list((cache_dir / "torusfit-programs").glob("scaled-*.pkl"))) == 1
    np.testing.assert_array_equal(prog(x, power=3), x**3)
    assert len(list((cache_dir / "torusfit-programs").glob("scaled-*.pkl"))) == 2


def test_programs_with_compiler_options_also_run_inside_jit_and_vmap(cache_dir):
    """JAX takes compiler options only on the outermost jit: a program that
    has them (the automatic start) must still work when traced by the caller's
    jit, vmap or grad, with the same results."""
    from torusfit._programs import FEW_LOOPS, tuned_jit

    prog = StoredProgram(_model, "tuned", ("power",), compiler_options=FEW_LOOPS)
    direct, _ = prog(*_args(), power=2)
    ref, _ = jax.jit(_model, static_argnames="power")(*_args(), power=2)
    np.testing.assert_allclose(direct["y"], ref["y"], rtol=1e-6)
    inside, _ = jax.jit(lambda *a: prog(*a, power=2))(*_args())
    np.testing.assert_allclose(inside["y"], ref["y"], rtol=1e-6)
    torus, x, key = _args()
    batched, _ = jax.vmap(lambda x: prog(torus, x, key, power=2))(jnp.stack([x, 2 * x]))
    np.testing.assert_allclose(batched["y"][0], ref["y"], rtol=1e-6)

    square = tuned_jit(lambda x: jnp.sum(x**2), FEW_LOOPS)
    assert float(square(jnp.arange(3.0))) == 5.0
    np.testing.assert_allclose(jax.grad(square)(jnp.arange(3.0)), [0.0, 2.0, 4.0])
    assert float(jax.jit(square)(jnp.arange(3.0))) == 5.0


def test_threads_calling_a_program_first_at_once_make_it_once(cache_dir):
    """fit_many's threads call the fit's programs for the first time together:
    one of them must export (and compile) a program while the others wait
    for it, not each make its own copy."""
    import threading
    import time

    def slow_to_trace(x):
        time.sleep(0.3)  # tracing; the threads all arrive inside this window
        return x * 2

    prog = StoredProgram(slow_to_trace, "slow")
    made = []
    export = prog._export
    prog._export = lambda *a: made.append(1) or export(*a)
    start = threading.Barrier(3)
    outs = [None] * 3

    def call(i):
        start.wait()
        outs[i] = prog(jnp.full(4, float(i)))

    threads = [threading.Thread(target=call, args=(i,)) for i in range(3)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert len(made) == 1
    for i, out in enumerate(outs):
        np.testing.assert_array_equal(out, np.full(4, 2.0 * i))
