"""The compiled programs kept on disk (torusfit._programs): a program read
back from disk must give the jitted function's results, and anything unusual
must fall back to plain jit."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from torusfit import Torus
from torusfit._programs import StoredProgram, programs_made, store_dir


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


def test_where_programs_are_kept(monkeypatch, tmp_path):
    """Beside JAX's persistent cache while it is on, else torusfit's own
    directory (``$TORUSFIT_PROGRAM_CACHE``, default under ``$XDG_CACHE_HOME``),
    which ``off`` turns off; the store never changes JAX's configuration."""
    old = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    try:
        monkeypatch.delenv("TORUSFIT_PROGRAM_CACHE", raising=False)
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
        assert store_dir() == tmp_path / "xdg" / "torusfit" / "programs"
        monkeypatch.setenv("TORUSFIT_PROGRAM_CACHE", str(tmp_path / "mine"))
        assert store_dir() == tmp_path / "mine"
        prog = StoredProgram(_model, "model", ("power",))
        out, _ = prog(*_args(), power=2)
        assert out["y"].shape == (16,)
        assert len(list((tmp_path / "mine").glob("model-*.pkl"))) == 1
        assert jax.config.jax_compilation_cache_dir is None
        for off in ("off", "0", ""):
            monkeypatch.setenv("TORUSFIT_PROGRAM_CACHE", off)
            assert store_dir() is None
        out, _ = StoredProgram(_model, "model", ("power",))(*_args(), power=2)
        assert out["y"].shape == (16,)
    finally:
        jax.config.update("jax_compilation_cache_dir", old)
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "jax"))
    try:
        assert store_dir() == tmp_path / "jax" / "torusfit-programs"
    finally:
        jax.config.update("jax_compilation_cache_dir", old)


def test_an_unwritable_store_warns_once_and_still_runs(monkeypatch, tmp_path):
    import torusfit._programs as programs

    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    old = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    monkeypatch.setattr(programs, "_UNWRITABLE", set())
    monkeypatch.setenv("TORUSFIT_PROGRAM_CACHE", str(blocker / "programs"))
    try:
        prog = StoredProgram(_model, "model", ("power",))
        ref, _ = jax.jit(_model, static_argnames="power")(*_args(), power=2)
        with pytest.warns(RuntimeWarning, match="could not keep program"):
            out, _ = prog(*_args(), power=2)
        np.testing.assert_array_equal(out["y"], ref["y"])
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # the second program: no second warning
            out, _ = prog(*_args(), power=3)
    finally:
        jax.config.update("jax_compilation_cache_dir", old)


def test_the_store_is_trimmed_least_recently_used_first(cache_dir, monkeypatch):
    import torusfit._programs as programs

    prog = StoredProgram(_model, "model", ("power",))
    prog(*_args(), power=2)
    (first,) = (cache_dir / "torusfit-programs").glob("model-*.pkl")
    # Room for about one program: the next one written pushes the older out.
    monkeypatch.setattr(programs, "MAX_BYTES", int(first.stat().st_size * 1.5))
    prog(*_args(), power=3)
    files = list((cache_dir / "torusfit-programs").glob("model-*.pkl"))
    assert len(files) == 1 and files[0] != first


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


def test_compilations_are_logged_and_reads_are_not(cache_dir, caplog):
    """A compilation says so at INFO on the "torusfit" logger (a fit's first
    call spends tens of seconds there), with what it is compiled for and
    how long it took; a program read back from the store is silent."""
    import logging

    caplog.set_level(logging.INFO, logger="torusfit")
    StoredProgram(_model, "model", ("power",))(*_args(), power=2)
    lines = [r.getMessage() for r in caplog.records if r.name == "torusfit"]
    assert len(lines) == 2, lines
    assert "compiling model (largest input (16,), power=2)" in lines[0] and str(cache_dir) in lines[0]
    assert lines[1].startswith("torusfit: compiled model in ")
    caplog.clear()
    StoredProgram(_model, "model", ("power",))(*_args(), power=2)  # as a new process: read
    assert not [r for r in caplog.records if r.name == "torusfit"]


def test_programs_made_counts_the_programs_read_or_compiled(cache_dir):
    """programs_made() grows by one for each program a call reads or
    compiles, and not for calls that find theirs made (the benchmark retimes
    a warm call during which it grew)."""
    made = programs_made()
    program = StoredProgram(_model, "model", ("power",))
    program(*_args(), power=2)  # compiled
    program(*_args(), power=2)  # made already
    assert programs_made() == made + 1
    StoredProgram(_model, "model", ("power",))(*_args(), power=2)  # read, as a new process would
    assert programs_made() == made + 2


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


def test_a_stored_program_that_fails_when_it_first_runs_is_compiled_anew(cache_dir, monkeypatch):
    """A program that loads from the store but fails when it first runs (as
    one did once in a new process: a fusion's function "not found") warns,
    gives the jitted results, and is replaced in the store by one compiled
    here."""
    ref, _ = StoredProgram(_model, "model", ("power",))(*_args(), power=2)
    (path,) = (cache_dir / "torusfit-programs").glob("model-*.pkl")
    path.write_bytes(path.read_bytes())  # (a new modification time)
    before = path.stat().st_mtime_ns
    fresh = StoredProgram(_model, "model", ("power",))
    read = fresh._read

    def broken(directory, key):
        program = read(directory, key)
        if program is not None:
            def fail(*flat):
                raise jax.errors.JaxRuntimeError("NOT_FOUND: Function bitcast_concatenate_fusion.2 not found")
            program.call = fail
        return program

    monkeypatch.setattr(fresh, "_read", broken)
    with pytest.warns(RuntimeWarning, match="stored program model did not run here"):
        out, _ = fresh(*_args(), power=2)
    np.testing.assert_array_equal(out["y"], ref["y"])
    (path,) = (cache_dir / "torusfit-programs").glob("model-*.pkl")
    assert path.stat().st_mtime_ns != before  # written again
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the new one runs, silently
        again, _ = StoredProgram(_model, "model", ("power",))(*_args(), power=2)
    np.testing.assert_array_equal(again["y"], ref["y"])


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
    one of them must compile a program while the others wait
    for it, not each make its own copy."""
    import threading
    import time

    def slow_to_trace(x):
        time.sleep(0.3)  # tracing; the threads all arrive inside this window
        return x * 2

    prog = StoredProgram(slow_to_trace, "slow")
    made = []
    compile_ = prog._compile
    prog._compile = lambda *a: made.append(1) or compile_(*a)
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


_LINALG_SCRIPT = """
import sys
import jax, jax.numpy as jnp, numpy as np
from torusfit._programs import StoredProgram, store_dir

def solve(x):
    q, r = jnp.linalg.qr(x)
    s = jnp.linalg.svd(x, compute_uv=False)
    w = jnp.linalg.eigh(x @ x.T)[0]
    c = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(x @ x.T + jnp.eye(3)), jnp.ones(3))
    return jnp.concatenate([r.ravel(), s, w, c])

prog = StoredProgram(solve, "linalg")
if sys.argv[1] == "read":
    prog._compile = None  # compiling now would fail: the program must be loaded
assert jax.config.jax_compilation_cache_dir is None and store_dir() is not None
x = np.arange(9.0, dtype=np.float32).reshape(3, 3) + np.eye(3, dtype=np.float32)
print(repr(np.asarray(prog(x)).tolist()))
"""


def _write_then_read(script: str, store) -> list[str]:
    """The last line ``script`` prints in a new process that fills the program
    store ``store`` (argument ``write``), then in one that reads it (``read``);
    JAX's own cache off, x64 as for a reader."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if "COMPILATION_CACHE" not in k and k != "JAX_ENABLE_X64"}
    env["TORUSFIT_PROGRAM_CACHE"] = str(store)
    outs = []
    for mode in ("write", "read"):
        proc = subprocess.run([sys.executable, "-c", script, mode], env=env, capture_output=True,
                              text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]
        outs.append(proc.stdout.strip().splitlines()[-1])
    return outs


@pytest.mark.xdist_group("fresh-processes")
def test_a_new_process_loads_programs_with_lapack_calls(tmp_path):
    """torusfit's own store (JAX's cache off): a new process loads the
    compiled program, LAPACK calls (QR, SVD, eigh, Cholesky) included,
    whose kernels jaxlib binds only when it lowers one (unbound, the loaded
    program crashed the process), and gets the same numbers."""
    outs = _write_then_read(_LINALG_SCRIPT, tmp_path)
    assert len(list(tmp_path.glob("linalg-*.pkl"))) == 1
    assert outs[0] == outs[1]
    x = np.arange(9.0).reshape(3, 3) + np.eye(3)
    s = np.linalg.svd(x, compute_uv=False)
    np.testing.assert_allclose(eval(outs[1])[9:12], s, rtol=1e-5)


def test_xla_flags_and_tracing_settings_are_part_of_the_key(cache_dir, monkeypatch):
    """A program made under other XLA flags or JAX settings that change the
    traced program is another program, never the stored one."""
    prog = StoredProgram(_model, "model", ("power",))
    store = cache_dir / "torusfit-programs"
    prog(*_args(), power=2)
    assert len(list(store.glob("model-*.pkl"))) == 1
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    prog(*_args(), power=2)
    assert len(list(store.glob("model-*.pkl"))) == 2
    old = jax.config.jax_default_matmul_precision
    jax.config.update("jax_default_matmul_precision", "highest")
    try:
        prog(*_args(), power=2)
    finally:
        jax.config.update("jax_default_matmul_precision", old)
    assert len(list(store.glob("model-*.pkl"))) == 3


_INTERSECT_SCRIPT = """
import sys
import numpy as np
import torusfit
from torusfit._programs import StoredProgram

if sys.argv[1] == "read":  # everything must come from the store
    def refuse(self, *args, **kwargs):
        raise AssertionError(f"compiled {self._name} again")
    StoredProgram._compile = refuse
T = torusfit.Torus.circular([0.1, 0.0, 0.2], [0.1, 0.2, 1.0], 1.0, 0.3)
rng = np.random.default_rng(0)
o = (rng.normal(size=(70_001, 3)) * 0.2 + [0, 0, 3]).astype(np.float32)
d = (rng.normal(size=(70_001, 3)) * 0.3 + [0, 0, -1]).astype(np.float32)
small = torusfit.intersect(T, o[:1000].reshape(20, 50, 3), d[:1000].reshape(20, 50, 3))  # pad, kernel, crop
large = torusfit.intersect(T, o, d)  # parts from threads, joined
cast = torusfit.raycast(T, o, d, chunk=16384)
print(int(np.asarray(large.hit).sum()), float(np.asarray(small.t)[np.isfinite(np.asarray(small.t))].sum()),
      bool(np.array_equal(cast["t"], np.asarray(large.t))), float(np.asarray(large.normal).sum()))
"""


@pytest.mark.xdist_group("fresh-processes")
def test_a_new_process_loads_the_intersectors_kernels(tmp_path):
    """intersect and raycast on concrete rays keep their kernels (the small-
    batch kernel with its pad and crop, the threaded parts and their join,
    raycast's chunk) on disk: a later process reads them all, compiles
    none, and gets the same numbers."""
    outs = _write_then_read(_INTERSECT_SCRIPT, tmp_path)
    names = sorted(p.name.rsplit("-", 1)[0] for p in tmp_path.glob("*.pkl"))
    assert names == ["intersect", "intersect_crop", "intersect_join", "intersect_pad", "intersect_part",
                     "raycast_chunk"], names
    assert outs[0] == outs[1]
    hits, _, same, _ = outs[1].split()
    assert int(hits) > 1000 and same == "True"



# A program that takes seconds to compile (a long unrolled chain: 3,000 steps
# trace and lower in about 1.5 s, then XLA compiles for about 4), made in the
# background; the main thread is interrupted while XLA compiles.
_INTERRUPTED = """
import functools, os, signal, sys, time
import jax, jax.numpy as jnp
from torusfit._programs import StoredProgram

def chain(x):
    return functools.reduce(lambda a, i: jnp.sin(a) * 1.0001 + i * jnp.cos(a), range(%d), x)

thread = StoredProgram(chain, "chain").ready(jax.ShapeDtypeStruct((1000,), jnp.float32), background=True)
assert thread is not None
time.sleep(%.1f)  # the thread is compiling
os.kill(os.getpid(), signal.SIGINT)
time.sleep(60)
print("not interrupted")
"""


@pytest.mark.xdist_group("fresh-processes")
def test_an_interrupt_while_a_program_compiles_in_the_background_ends_the_process_cleanly(tmp_path):
    """A first fit compiles its core in a thread of its own while the main
    thread finds the start. Ctrl-C then (or any error that ends the process)
    must end it with Python's KeyboardInterrupt, after waiting for the
    compile, which is kept: a thread returning from XLA's compiler into an
    interpreter being torn down aborted the process (SIGABRT, "Fatal Python
    error: PyGILState_Release"). (On a fit, by hand at stop 34: the process
    ended 11 s after Ctrl-C, its core stored.)"""
    import os
    import pickle
    import subprocess
    import sys

    env = dict(os.environ, TORUSFIT_PROGRAM_CACHE=str(tmp_path))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)  # the store itself, not beside JAX's cache
    proc = subprocess.run([sys.executable, "-c", _INTERRUPTED % (3000, 3.0)], env=env, capture_output=True,
                          text=True, timeout=300)
    assert "KeyboardInterrupt" in proc.stderr and "not interrupted" not in proc.stdout, proc.stderr[-3000:]
    assert "Fatal Python error" not in proc.stderr, proc.stderr[-3000:]
    assert proc.returncode in (1, 130, -2), (proc.returncode, proc.stderr[-3000:])
    assert "waiting for chain to finish compiling" in proc.stderr
    # The program was finished and stored whole (written to a temporary
    # file, then renamed): it reads back.
    (stored,) = tmp_path.glob("chain-*.pkl")
    with stored.open("rb") as f:
        pickle.load(f)

