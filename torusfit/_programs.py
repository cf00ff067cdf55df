"""Compiled programs kept on disk, so that a new process skips tracing and compiling.

A torus fit is a few large programs (the normals, the automatic start, the
fitting core): a new process spends ~30 s tracing and compiling them; the
intersector's kernel on concrete rays (``intersect``, ``raycast``) takes
1.7-2 s. They are kept on disk as XLA executables
(``jax.experimental.serialize_executable``) and a later process with the same
inputs' shapes loads them in a fraction of a second. Where they are kept
(:func:`store_dir`):

- beside JAX's persistent compilation cache while that is on
  (``jax_compilation_cache_dir``, as the ``torusfit`` command sets it), in its
  ``torusfit-programs`` subdirectory;
- else in ``$TORUSFIT_PROGRAM_CACHE`` if that is set (``off``, ``0`` or an
  empty value turns the store off), by default
  ``$XDG_CACHE_HOME/torusfit/programs`` (``~/.cache/torusfit/programs``).

torusfit never changes JAX's own configuration for this. The directory is
trimmed to ``MAX_BYTES``, least recently used programs first.

A program is keyed by its name and static options, its arguments' tree,
shapes and dtypes, the backend and its version, the host's processor (XLA
compiles for the CPU it runs on), the JAX settings that change a traced
program (``jax_enable_x64``, ...: ``_CONFIGS``), ``$XLA_FLAGS``, the compiler options
and the versions of jax, jaxlib, equinox, lineax, optimistix and of
torusfit's own source (a hash of its files), so editing the code, upgrading
a library or moving to another machine never reuses a stale program. Only
calls whose arguments are all concrete arrays, in a process with a single
device, use the store; calls under a transformation (``jit``, ``vmap``,
``grad``), or where there are several devices, go straight to the jitted
function. Any failure to compile, write or read a stored program falls back
to the jitted function (a broken file is replaced on the next call); a
program read from the store is waited for when it first runs, and one that
fails there is compiled anew (with a warning) and replaces the file.
"""

from __future__ import annotations

import atexit
import functools
import hashlib
import importlib.metadata
import inspect
import json
import logging
import math
import os
import pickle
import platform
import sys
import tempfile
import threading
import time
import warnings
import weakref
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

_SUBDIR = "torusfit-programs"
_ENV = "TORUSFIT_PROGRAM_CACHE"
_LIBRARIES = ("jax", "jaxlib", "equinox", "lineax", "optimistix")
# JAX settings that change a traced program (part of its key).
_CONFIGS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_dtype_promotion",
            "jax_threefry_partitionable", "jax_default_prng_impl")
# Directories a program could not be written to (warned about once).
_UNWRITABLE: set[Path] = set()
# Compilations are logged at INFO (a fit's first call in a new process spends
# most of its ~30 s there): ``logging.getLogger("torusfit").setLevel(logging.INFO)``
# with a handler shows them.
_log = logging.getLogger("torusfit")
# Programs this process has read from the store or compiled (programs_made),
# counted under a lock of its own: programs are made in several threads.
_MADE = [0]
_MADE_LOCK = threading.Lock()
# The store is trimmed to this size (a fit's programs for one input size
# take about 10-40 MB).
MAX_BYTES = 2 << 30


def store_dir() -> Path | None:
    """Where programs are kept (see the module docstring), or ``None`` where the store is off."""
    base = jax.config.jax_compilation_cache_dir
    if base:
        return Path(base) / _SUBDIR
    env = os.environ.get(_ENV)
    if env is not None:
        return None if env.strip().lower() in ("", "0", "off", "false", "no") else Path(env).expanduser()
    try:
        home = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    except (RuntimeError, KeyError):  # no home directory to find: no store
        return None
    return Path(home).expanduser() / "torusfit" / "programs"


@functools.cache
def _versions() -> str:
    """The library versions and a hash of torusfit's source files."""
    digest = hashlib.sha256()
    root = Path(__file__).parent
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    libs = []
    for name in _LIBRARIES:
        try:
            libs.append(f"{name}={importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            libs.append(f"{name}=?")
    return ";".join(libs) + ";torusfit-source=" + digest.hexdigest()


@functools.cache
def _host() -> str:
    """The processor XLA compiles for: its architecture and, on Linux, its
    model and instruction-set flags (an executable made for one CPU may not
    run on another, e.g. a shared home directory on a cluster)."""
    parts = [platform.machine(), platform.processor()]
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                name = line.split(":", 1)[0].strip()
                if name in ("model name", "flags", "Features", "CPU part") and line not in parts:
                    parts.append(line)
                if not line.strip() and len(parts) > 2:
                    break  # the first processor's block
    except OSError:
        pass
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]


def _is_key(x) -> bool:
    return isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _usable(x) -> bool:
    """A concrete array (or scalar) on at most one device."""
    if isinstance(x, jax.core.Tracer):
        return False
    if isinstance(x, jax.Array):
        return len(x.sharding.device_set) == 1
    return isinstance(x, (np.ndarray, np.generic, bool, int, float))


def _spec(x) -> jax.ShapeDtypeStruct:
    if _is_key(x):
        x = jax.random.key_data(x)
    if isinstance(x, jax.Array):
        return jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=x.weak_type)
    if isinstance(x, (bool, int, float)):  # Python scalars are weakly typed in JAX
        return jax.ShapeDtypeStruct((), jnp.asarray(x).dtype, weak_type=True)
    a = np.asarray(x)
    return jax.ShapeDtypeStruct(a.shape, a.dtype)


@functools.cache
def _lapack_ready() -> None:
    """Make jaxlib bind its LAPACK kernels (QR, SVD, eigh, Cholesky), which it
    does when it first lowers one: a loaded executable calls them without
    being lowered here, and unbound they crash the process. Lowering (not
    compiling) a 2x2 Cholesky binds them."""
    jax.jit(jnp.linalg.cholesky).lower(jax.ShapeDtypeStruct((2, 2), jnp.float32))


def _flat_trees(n_in: int, n_out: int):
    """The argument and result trees of a program on flat lists of arrays."""
    return jax.tree.structure((tuple(range(n_in)), {})), jax.tree.structure(list(range(n_out)))


class _Program:
    """One compiled program (made here or loaded from disk), ready to call on flat arrays."""

    def __init__(self, compiled: jax.stages.Compiled, template, read: bool = False):
        self.call = compiled
        self.out_tree = jax.tree.structure(template)
        # Read from the store and not yet run in this process (see __call__).
        self.unproven = read


def _write(path: Path, payload: bytes) -> None:
    """``payload`` into ``path`` atomically, then the directory trimmed to ``MAX_BYTES``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    for p in path.parent.glob(".tmp-*"):  # left by a process that died while writing
        try:
            if p.stat().st_mtime < time.time() - 3600:
                p.unlink()
        except OSError:
            pass
    files = []
    for p in path.parent.glob("*.pkl"):
        try:
            st = p.stat()
        except OSError:
            continue
        files.append((st.st_mtime, st.st_size, p))
    total = sum(size for _, size, _ in files)
    for _, size, p in sorted(files, key=lambda f: f[0]):
        if total <= MAX_BYTES or p == path:
            continue
        p.unlink(missing_ok=True)
        total -= size


# Threads making programs in the background (StoredProgram.ready). A process
# that ends while one compiles (Ctrl-C during a first fit, an error before
# the fit needs its core) waits for it at exit: XLA's compiler cannot be
# stopped, and a thread returning from it into an interpreter that is being
# torn down aborted the process ("Fatal Python error: PyGILState_Release").
# The program is stored, so the next process loads it.
_BACKGROUND: weakref.WeakSet[threading.Thread] = weakref.WeakSet()


@atexit.register
def _wait_for_background_programs() -> None:
    """Join the threads still making programs, saying so on stderr (atexit
    runs before the interpreter's finalisation)."""
    for thread in list(_BACKGROUND):
        if thread.is_alive():
            name = thread.name.removeprefix("torusfit-compile-")
            print(f"torusfit: waiting for {name} to finish compiling before the process ends (its program "
                  f"is kept for the next process; interrupt again to abort)", file=sys.stderr, flush=True)
            thread.join()


class StoredProgram:
    """A jitted function whose compiled programs are kept on disk (see the
    module docstring). Calls, attributes (``lower``, ``trace``, ...) and
    transformations behave as the jitted function's."""

    def __init__(self, fun, name: str, static_argnames: tuple[str, ...] = (), compiler_options=None):
        self._fun = fun
        self._name = name
        self._static = tuple(static_argnames)
        self._options = compiler_options
        self._jit = tuned_jit(fun, compiler_options, static_argnames=self._static)
        # The static options' defaults, so that a call that leaves one out
        # and a call that spells it out share one program (and jit's cache).
        params = inspect.signature(fun).parameters
        self._defaults = {k: params[k].default for k in self._static
                          if k in params and params[k].default is not inspect.Parameter.empty}
        self._loaded: dict[str, _Program] = {}
        self._keys: dict[tuple, tuple[str, list, tuple, tuple]] = {}
        self._failed: set[str] = set()
        # Threads that call a key first at once (fit_many's) get one program,
        # read or compiled by one of them while the others wait.
        self._making = threading.Lock()
        functools.update_wrapper(self, fun)

    def __getattr__(self, attr):
        return getattr(self._jit, attr)

    def __call__(self, *args, **kwargs):
        static = self._static_of(kwargs)
        directory = self._directory()
        if directory is None:
            return self._jit(*args, **kwargs, **static)
        leaves, tree = jax.tree.flatten((args, kwargs))
        if not all(_usable(x) for x in leaves):
            return self._jit(*args, **kwargs, **static)
        key, specs, key_flags, impls = self._key(tree, leaves, static)
        if key in self._failed:
            return self._jit(*args, **kwargs, **static)
        program = self._loaded.get(key) or self._program(directory, key, tree, key_flags, impls, specs, static)
        if program is None:
            return self._jit(*args, **kwargs, **static)
        flat = [jax.random.key_data(x) if k else x for x, k in zip(leaves, key_flags)]
        try:
            out = program.call(*flat)
            if program.unproven:
                # A program read from the store runs here for the first time:
                # its results are waited for, so that one that loads but does
                # not run (seen once, in a test's new process: "NOT_FOUND:
                # Function bitcast_concatenate_fusion.2 not found") is
                # replaced here rather than failing the caller later.
                jax.block_until_ready(out)
                program.unproven = False
        except (TypeError, ValueError):  # a program that does not fit these arguments after all
            self._failed.add(key)
            self._loaded.pop(key, None)
            return self._jit(*args, **kwargs, **static)
        except jax.errors.JaxRuntimeError as err:
            if not program.unproven:
                raise
            warnings.warn(f"torusfit: stored program {self._name} did not run here ({err}); compiling it anew",
                          RuntimeWarning, stacklevel=2)
            with self._making:
                self._loaded.pop(key, None)
                self._path(directory, key).unlink(missing_ok=True)
            return self(*args, **kwargs, **static)
        return jax.tree.unflatten(program.out_tree, out)

    def ready(self, *args, background: bool = False, **kwargs) -> threading.Thread | None:
        """Read or compile (and store) the program for arguments of these
        shapes and dtypes (arrays, ``jax.ShapeDtypeStruct``s or keys)
        without running it, as ``jit(...).lower(...).compile()`` does for a
        jitted function, so that a later call finds it made.

        With ``background`` it is made in a thread of its own (returned; the
        caller goes on, and a call that needs the program meanwhile waits
        for it), and only where the store is on (the program is then shared
        with the call; without the store nothing is done). Nothing is done
        where the program is made already."""
        static = self._static_of(kwargs)
        directory = self._directory()
        if directory is None:
            if not background:
                self._jit.lower(*args, **kwargs, **static).compile()
            return None
        leaves, tree = jax.tree.flatten((args, kwargs))
        key, specs, flags, impls = self._key(tree, leaves, static)
        if key in self._loaded or key in self._failed:
            return None
        if not background:
            self._program(directory, key, tree, flags, impls, specs, static)
            return None
        x64 = bool(jax.config.jax_enable_x64)

        def make():
            with jax.enable_x64(x64):  # the caller's setting (it is per thread)
                try:
                    self._program(directory, key, tree, flags, impls, specs, static)
                except Exception:  # noqa: BLE001 - the call that needs it compiles it and says why
                    pass

        thread = threading.Thread(target=make, name=f"torusfit-compile-{self._name}", daemon=True)
        _BACKGROUND.add(thread)
        thread.start()
        return thread

    def _static_of(self, kwargs: dict) -> dict:
        """The static options (defaults filled in), taken out of ``kwargs``."""
        static = dict(self._defaults)
        static.update((k, kwargs.pop(k)) for k in list(kwargs) if k in self._static)
        return static

    @staticmethod
    def _directory() -> Path | None:
        """The store's directory, or ``None`` where the store does not serve
        calls: off, or several devices (a compiled program's results are
        committed to its one device, which would clash with arrays split over
        several, torusfit._sharding)."""
        directory = store_dir()
        return None if directory is None or jax.device_count() != 1 else directory

    def _key(self, tree, leaves, static) -> tuple[str, list, tuple, tuple]:
        """The program's key in the store (see the module docstring), its
        arguments' specs, which leaves are PRNG keys and their
        implementations. The key is kept per call signature, so repeated
        calls (small batches of rays) do not hash it again."""
        key_flags = tuple(_is_key(x) for x in leaves)
        impls = tuple(str(jax.random.key_impl(x)) if k else None for x, k in zip(leaves, key_flags))
        config = tuple(getattr(jax.config, name, None) for name in _CONFIGS)
        flags = os.environ.get("XLA_FLAGS", "")
        options = sorted((k, repr(v)) for k, v in static.items())
        signature = (tree, tuple(options), impls, config, flags,
                     tuple((type(x), getattr(x, "shape", None), getattr(x, "dtype", None),
                            getattr(x, "weak_type", None)) for x in leaves))
        try:
            return self._keys[signature]
        except KeyError:
            pass
        except TypeError:  # an unhashable part: key this call alone
            signature = None
        specs = [x if isinstance(x, jax.ShapeDtypeStruct) else _spec(x) for x in leaves]
        ident = json.dumps([
            self._name,
            options,
            str(tree),
            [(s.shape, str(s.dtype), bool(s.weak_type)) for s in specs],
            impls,
            jax.default_backend(),
            [(d.device_kind, d.client.platform_version) for d in jax.local_devices()[:1]],
            _host(),
            # Settings that change what is traced or how XLA compiles it.
            [str(c) for c in config],
            flags,
            sorted((self._options or {}).items()),
            _versions(),
        ])
        found = hashlib.sha256(ident.encode()).hexdigest()[:32], specs, key_flags, impls
        if signature is not None:
            self._keys[signature] = found
        return found

    def _program(self, directory, key, tree, key_flags, impls, specs, static) -> _Program | None:
        """The key's program, read from the store or else compiled (and
        stored), made by one thread at a time; ``None`` where it cannot be."""
        with self._making:
            program = self._loaded.get(key)  # made by another thread meanwhile
            if program is None:
                program = self._read(directory, key) or self._compile(
                    directory, key, tree, key_flags, impls, specs, static)
                if program is not None:
                    self._loaded[key] = program
                    with _MADE_LOCK:
                        _MADE[0] += 1
            return program

    def _path(self, directory: Path, key: str) -> Path:
        return directory / f"{self._name}-{key}.pkl"

    def _read(self, directory: Path, key: str) -> _Program | None:
        """The stored program, or ``None`` if there is none or it is broken (then compiled anew)."""
        from jax.experimental import serialize_executable

        path = self._path(directory, key)
        try:
            with open(path, "rb") as f:
                stored = pickle.load(f)
            # A truncated or altered executable must not reach the loader.
            if hashlib.sha256(stored["executable"]).hexdigest() != stored["sha256"]:
                return None
            in_tree, out_tree = _flat_trees(stored["n_in"], stored["n_out"])
            _lapack_ready()
            compiled = serialize_executable.deserialize_and_load(
                stored["executable"], in_tree, out_tree, execution_devices=jax.local_devices()[:1])
            program = _Program(compiled, stored["template"], read=True)
        except Exception:  # noqa: BLE001 - missing, truncated or foreign
            return None
        try:
            os.utime(path)  # recently used: trimmed last
        except OSError:
            pass
        return program

    def _compile(self, directory, key, tree, key_flags, impls, specs, static) -> _Program | None:
        from jax.experimental import serialize_executable

        out_trees = []

        def flat_fun(*xs):
            xs = [jax.random.wrap_key_data(x, impl=i) if k else x for x, k, i in zip(xs, key_flags, impls)]
            args, kwargs = jax.tree.unflatten(tree, xs)
            out_leaves, out_tree = jax.tree.flatten(self._fun(*args, **kwargs, **static))
            out_trees.append(out_tree)
            return out_leaves

        # With the one device's sharding spelt out, arguments committed to it
        # (results of other programs) and uncommitted ones (fresh arrays) both fit.
        one = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        largest = max((s.shape for s in specs), key=lambda sh: (math.prod(sh), len(sh)), default=())
        what = ", ".join([f"largest input {largest}"] + [f"{k}={v!r}" for k, v in sorted(static.items())])
        _log.info("torusfit: compiling %s (%s), once: later processes read it from %s", self._name, what, directory)
        began = time.perf_counter()
        try:
            jitted = jax.jit(flat_fun, in_shardings=one, compiler_options=self._options)
            compiled = jitted.lower(*specs).compile()
        except (ValueError, TypeError):
            # The function's own checks of its arguments: the jitted call
            # that follows raises them to the caller.
            self._failed.add(key)
            return None
        _log.info("torusfit: compiled %s in %.1f s", self._name, time.perf_counter() - began)
        template = jax.tree.unflatten(out_trees[0], [0] * out_trees[0].num_leaves)
        program = _Program(compiled, template)
        try:
            executable, in_tree, out_tree = serialize_executable.serialize(compiled)
            if (in_tree, out_tree) != _flat_trees(len(specs), out_trees[0].num_leaves):
                raise ValueError("unexpected argument or result structure")
            payload = pickle.dumps({
                "executable": executable, "sha256": hashlib.sha256(executable).hexdigest(),
                "n_in": len(specs), "n_out": out_trees[0].num_leaves, "template": template,
            })
        except Exception as err:  # noqa: BLE001 - not serialisable: still usable in this process
            warnings.warn(f"torusfit: not keeping program {self._name} ({type(err).__name__}: {err})",
                          RuntimeWarning, stacklevel=3)
            return program
        try:
            _write(self._path(directory, key), payload)
        except OSError as err:
            if directory not in _UNWRITABLE:  # once a directory, not once a program
                _UNWRITABLE.add(directory)
                warnings.warn(f"torusfit: could not keep program {self._name} in {directory} "
                              f"({type(err).__name__}: {err}); set TORUSFIT_PROGRAM_CACHE to another "
                              f"directory, or to off", RuntimeWarning, stacklevel=3)
        return program


class TunedJit:
    """``jax.jit(fun, compiler_options=...)`` where it is called on concrete
    arrays, and plain ``jax.jit(fun)`` where it is traced (inside another
    ``jit``, ``vmap``, ``grad``): JAX accepts compiler options only on the
    outermost ``jit``, and there the caller's options apply."""

    def __init__(self, fun, compiler_options: dict | None, **jit_kwargs):
        self._plain = jax.jit(fun, **jit_kwargs)
        self._tuned = jax.jit(fun, compiler_options=compiler_options, **jit_kwargs) if compiler_options else self._plain
        functools.update_wrapper(self, fun)

    def __call__(self, *args, **kwargs):
        traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((args, kwargs)))
        return (self._plain if traced else self._tuned)(*args, **kwargs)

    def __getattr__(self, attr):
        return getattr(self._tuned, attr)


def programs_made() -> int:
    """How many stored programs this process has read or compiled so far: a
    call during which it grows paid for making one (a benchmark's warm
    timing retimes such a call)."""
    return _MADE[0]


def tuned_jit(fun=None, compiler_options: dict | None = None, **jit_kwargs):
    """:class:`TunedJit`; usable as a decorator factory
    (``@tuned_jit(compiler_options=..., static_argnames=...)``)."""
    if fun is None:
        return lambda f: TunedJit(f, compiler_options, **jit_kwargs)
    return TunedJit(fun, compiler_options, **jit_kwargs)


def stored_jit(name: str, static_argnames: tuple[str, ...] = (), compiler_options: dict | None = None):
    """Decorator: :class:`StoredProgram` (``jax.jit`` with the disk store;
    ``compiler_options``: XLA options for this program alone, as
    ``jax.jit``'s)."""
    return lambda fun: StoredProgram(fun, name, static_argnames, compiler_options)


# XLA's CPU fusion emitters (its MLIR code generator) make faster loops for
# the intersector, but a program made of many small reductions and 3x3
# solves (the automatic start) compiles 1.3-1.5x faster with the older
# emitter and runs as fast or faster (measured on 160x120 and 640x480 scans:
# the start's compilation 14-18 s -> 10-13 s; at stop 39 its warm calls 10.8
# against 13.7 ms). The normals at a sample of pixels, which once used it
# too, run 1.28x faster with the fusion emitters (stop 39).
# The option is part of the program's compilation-cache key. Traced inside
# another jit, these programs compile with that jit's options.
FEW_LOOPS = {"xla_cpu_use_fusion_emitters": False}
