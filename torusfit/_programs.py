"""Traced programs kept on disk beside JAX's persistent compilation cache.

JAX's persistent cache (``jax_compilation_cache_dir``) lets a new process skip
XLA's compilation, but not the tracing and lowering that come first: for a
torus fit that is ~10 s of Python on each new process. When that cache is on,
the large programs of a fit are kept as well, as ``jax.export`` artefacts
(serialised StableHLO) in its ``torusfit-programs`` subdirectory. A new
process deserialises them instead of tracing, and XLA then finds their
compiled code in JAX's own cache.

An artefact is keyed by the program's name and static options, its
arguments' tree, shapes and dtypes, the backend, ``jax_enable_x64``, and the
versions of jax, jaxlib, equinox, lineax, optimistix and of torusfit's own
source (a hash of its files), so editing the code or upgrading a library
never reuses a stale program. Only calls whose arguments are all concrete
arrays, in a process with a single device, use the store; calls under a
transformation (``jit``, ``vmap``, ``grad``), or where there are several
devices, go straight to the jitted function, as does everything when the
cache is off. Any failure to export, write or read an artefact falls back to
the jitted function too (a broken file is replaced on the next call).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import inspect
import json
import os
import pickle
import re
import tempfile
import threading
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

_SUBDIR = "torusfit-programs"
_LIBRARIES = ("jax", "jaxlib", "equinox", "lineax", "optimistix")


def store_dir() -> Path | None:
    """Where artefacts are kept: ``<jax_compilation_cache_dir>/torusfit-programs``,
    or ``None`` while JAX's persistent cache is off."""
    base = jax.config.jax_compilation_cache_dir
    return Path(base) / _SUBDIR if base else None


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


_UNSTABLE_CALL = re.compile(r"custom_call @([A-Za-z0-9_.]+)")


def _export(fun, specs) -> jax.export.Exported:
    """``jax.export`` of ``jit(fun)``. Custom calls without a compatibility
    guarantee across jaxlib versions (LAPACK's QR, SVD, ...) are allowed: an
    artefact is only ever read back by the jaxlib version that wrote it."""
    checks = []
    for _ in range(3):
        try:
            return jax.export.export(jax.jit(fun), disabled_checks=checks)(*specs)
        except ValueError as err:
            if "custom calls whose targets have no compatibility" not in str(err):
                raise
            targets = sorted(set(_UNSTABLE_CALL.findall(str(err))))
            checks = checks + [jax.export.DisabledSafetyCheck.custom_call(t) for t in targets]
    raise RuntimeError("custom calls still refused after allowing them")


class _Program:
    """One deserialised (or freshly exported) program, ready to call."""

    def __init__(self, exported: jax.export.Exported, template, compiler_options=None):
        # With the one device's sharding spelt out, arguments committed to it
        # (results of other programs) and uncommitted ones (fresh arrays)
        # lower alike: one compilation, not one per mix of the two.
        self.call = jax.jit(exported.call, in_shardings=jax.sharding.SingleDeviceSharding(jax.devices()[0]),
                            compiler_options=compiler_options)
        self.out_tree = jax.tree.structure(template)


class StoredProgram:
    """A jitted function whose traced programs are kept on disk while JAX's
    persistent compilation cache is on (see the module docstring). Calls,
    attributes (``lower``, ``trace``, ...) and transformations behave as the
    jitted function's."""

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
        self._failed: set[str] = set()
        # Threads that call a key first at once (fit_many's) get one program
        # object, read or exported by one of them (tracing holds the GIL
        # anyway), and its jit then compiles it once for all of them.
        self._making = threading.Lock()
        functools.update_wrapper(self, fun)

    def __getattr__(self, attr):
        return getattr(self._jit, attr)

    def __call__(self, *args, **kwargs):
        static = dict(self._defaults)
        static.update((k, kwargs.pop(k)) for k in list(kwargs) if k in self._static)
        directory = store_dir()
        # An exported program's results are committed to its one device,
        # which would clash with arrays split over several (torusfit._sharding).
        if directory is None or jax.device_count() != 1:
            return self._jit(*args, **kwargs, **static)
        leaves, tree = jax.tree.flatten((args, kwargs))
        if not all(_usable(x) for x in leaves):
            return self._jit(*args, **kwargs, **static)
        key_flags = tuple(_is_key(x) for x in leaves)
        impls = tuple(str(jax.random.key_impl(x)) if k else None for x, k in zip(leaves, key_flags))
        specs = [_spec(x) for x in leaves]
        ident = json.dumps([
            self._name,
            sorted((k, repr(v)) for k, v in static.items()),
            str(tree),
            [(s.shape, str(s.dtype), bool(s.weak_type)) for s in specs],
            impls,
            jax.default_backend(),
            [d.device_kind for d in jax.local_devices()[:1]],
            bool(jax.config.jax_enable_x64),
            _versions(),
        ])
        key = hashlib.sha256(ident.encode()).hexdigest()[:32]
        if key in self._failed:
            return self._jit(*args, **kwargs, **static)
        program = self._loaded.get(key) or self._program(directory, key, tree, key_flags, impls, specs, static)
        if program is None:
            return self._jit(*args, **kwargs, **static)
        flat = [jax.random.key_data(x) if k else x for x, k in zip(leaves, key_flags)]
        try:
            out = program.call(*flat)
        except (TypeError, ValueError):  # an artefact that does not fit these arguments after all
            self._failed.add(key)
            self._loaded.pop(key, None)
            return self._jit(*args, **kwargs, **static)
        return jax.tree.unflatten(program.out_tree, out)

    def _program(self, directory, key, tree, key_flags, impls, specs, static) -> _Program | None:
        """The key's program, read from the store or else exported (and
        stored), made by one thread at a time; ``None`` where it cannot be."""
        with self._making:
            program = self._loaded.get(key)  # made by another thread meanwhile
            if program is None:
                program = self._read(directory, key) or self._export(
                    directory, key, tree, key_flags, impls, specs, static)
                if program is not None:
                    self._loaded[key] = program
            return program

    def _path(self, directory: Path, key: str) -> Path:
        return directory / f"{self._name}-{key}.pkl"

    def _read(self, directory: Path, key: str) -> _Program | None:
        """The stored program, or ``None`` if there is none or it is broken (then exported anew)."""
        try:
            with open(self._path(directory, key), "rb") as f:
                stored = pickle.load(f)
            return _Program(jax.export.deserialize(bytearray(stored["exported"])), stored["template"], self._options)
        except Exception:  # noqa: BLE001 - missing, truncated or foreign
            return None

    def _export(self, directory, key, tree, key_flags, impls, specs, static) -> _Program | None:
        out_trees = []

        def flat_fun(*xs):
            xs = [jax.random.wrap_key_data(x, impl=i) if k else x for x, k, i in zip(xs, key_flags, impls)]
            args, kwargs = jax.tree.unflatten(tree, xs)
            out_leaves, out_tree = jax.tree.flatten(self._fun(*args, **kwargs, **static))
            out_trees.append(out_tree)
            return out_leaves

        try:
            exported = _export(flat_fun, specs)
        except (ValueError, TypeError):
            # The function's own checks of its arguments: the jitted call
            # that follows raises them to the caller.
            self._failed.add(key)
            return None
        except Exception as err:  # noqa: BLE001 - not exportable: plain jit from now on
            warnings.warn(f"torusfit: not keeping program {self._name} ({type(err).__name__}: {err})",
                          RuntimeWarning, stacklevel=3)
            self._failed.add(key)
            return None
        template = jax.tree.unflatten(out_trees[0], [0] * out_trees[0].num_leaves)
        try:
            payload = pickle.dumps({"exported": bytes(exported.serialize()), "template": template})
            directory.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=directory, prefix=".tmp-")
            with os.fdopen(fd, "wb") as f:
                f.write(payload)
            os.replace(tmp, self._path(directory, key))
        except (OSError, ImportError, pickle.PicklingError) as err:
            warnings.warn(f"torusfit: could not keep program {self._name} in {directory}: {err}",
                          RuntimeWarning, stacklevel=3)
        return _Program(exported, template, self._options)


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
# the intersector, but programs made of many small reductions and 3x3
# solves (the automatic start, the normals) compile 1.3-1.5x faster with the
# older emitter and run as fast (measured on 160x120 and 640x480 scans: the
# start's compilation 14-18 s -> 10-13 s, the normals' 2.3-3.6 s -> 1.9-2.1 s).
# The option is part of the program's compilation-cache key. Traced inside
# another jit, these programs compile with that jit's options.
FEW_LOOPS = {"xla_cpu_use_fusion_emitters": False}
