"""Speed of ``torusfit.intersect`` and ``torusfit.raycast`` (issue 2, section 7).

A script that prints markdown tables, never a timed test::

    python -m torusfit._bench.intersect --quick
    python -m torusfit._bench.intersect                     # 1M, 4M rays; 100M streamed
    python -m torusfit._bench.intersect --rays 1000000 --rays-stream 20000000

All figures come from one run on the same rays: a pinhole camera's bundle aimed
at a circular torus (``R = 1``, ``r = 0.35``, about half the rays hit), with
``z = 1`` camera-frame directions as depth cameras use. For each ray count
``N`` the rays are the pixels of a ``ceil(sqrt N)``-wide image of the same view.

What runs where (each JAX part in its own fresh Python process, so that
float64 (``jax_enable_x64``) never leaks into the float32 figures and "first
call" really is the first call in a process):

* ``jax32`` / ``jax64``: ``intersect`` (full ``Hit``, jit, warm, best of
  ``--repeats``) on device-resident arrays; ``raycast`` (chunked, numpy in and
  out, so host copies are included); a trivial XLA pass that reads 24 B and
  writes 16 B per ray (float32; twice that in float64); ``jacfwd`` of ``t``
  with respect to the torus's 9 scalars (centre 3, axis 3, ``R``, ``r1``,
  ``r2``) done several ways, checked against each other (and, in float64,
  against central differences).
* ``compile32`` / ``compile64``: the first ``jit(intersect)`` call in a fresh
  process, the first ``raycast`` call, the first ``jacfwd`` call, an AOT
  trace / lower / compile split on a fresh shape, and HLO op counts.
* trimesh + Embree ``intersects_location(multiple_hits=False)`` on
  ``trimesh.creation.torus`` meshes of 4,096 and 65,536 faces, in this process
  (which never initialises JAX), on unit float64 copies of the same rays
  (converted outside the timing); the scene (BVH) build is timed separately.
* ``stream``: ``--rays-stream`` rays written to memory-mapped ``.npy`` files
  (float32 by default) in a temporary directory and streamed through
  ``raycast``: (a) one call writing into memory-mapped ``.npy`` outputs
  (``out=``), and (b) one call with the outputs in RAM, as raycast allocates
  them. Peak memory is sampled from
  ``/proc/self/status`` (``RssAnon``: heap, not the file-backed pages of the
  memmaps) every 5 ms, in a fresh process each.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

# The scene: a circular torus at the origin about z, and a camera looking at it.
TORUS = dict(center=(0.0, 0.0, 0.0), axis=(0.0, 0.0, 1.0), R=1.0, r=0.35)
EYE = (0.3, -3.2, 1.8)
TARGET = (0.0, 0.0, 0.0)
HFOV = 0.72  # radians: about half the rays hit
MESH_SECTIONS = {4096: (64, 32), 65536: (256, 128)}  # faces = 2 * major * minor
RESULT_TAG = "@@BENCH-RESULT "


# --------------------------------------------------------------------------- rays


def image_size(n: int) -> tuple[int, int]:
    w = math.isqrt(n)
    if w * w < n:
        w += 1
    return w, -(-n // w)


def make_rays(n: int, start: int = 0, stop: int | None = None, dtype=np.float64):
    """Rays ``start:stop`` of the ``n``-ray camera bundle, as ``(origins, directions)``."""
    stop = n if stop is None else stop
    w, h = image_size(n)
    eye = np.asarray(EYE, np.float64)
    z = np.asarray(TARGET, np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    f = (w / 2) / math.tan(HFOV / 2)
    i = np.arange(start, stop, dtype=np.int64)
    u = (i % w - (w - 1) / 2) / f
    v = (i // w - (h - 1) / 2) / f
    d = np.empty((stop - start, 3), dtype)
    for k in range(3):
        d[:, k] = u * x[k] + v * y[k] + z[k]
    o = np.empty_like(d)
    o[:] = eye
    return o, d


# --------------------------------------------------------------------------- helpers


def _load() -> tuple[float, float, float]:
    return os.getloadavg()


LAST_CPU_UTIL = [float("nan")]
LAST_CPU_S = [float("nan")]


def best_of(fn, repeats: int) -> float:
    """Best wall time of ``repeats`` calls of ``fn`` (which must block).

    Also leaves in ``LAST_CPU_UTIL[0]`` the process's CPU time (all threads) over
    the wall time of all the repeats (about 2 when two cores were kept busy), and
    in ``LAST_CPU_S[0]`` the least CPU time of one call: on shared cores that is
    less disturbed by other users than the wall time.
    """
    best = math.inf
    cpu_best = math.inf
    c0, w0 = time.process_time(), time.perf_counter()
    for _ in range(repeats):
        a = time.process_time()
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
        cpu_best = min(cpu_best, time.process_time() - a)
    c1, w1 = time.process_time(), time.perf_counter()
    LAST_CPU_UTIL[0] = (c1 - c0) / max(w1 - w0, 1e-9)
    LAST_CPU_S[0] = cpu_best
    return best


def _cpu() -> dict:
    """The CPU figures of the last :func:`best_of`, for a result row."""
    return dict(cpu=LAST_CPU_UTIL[0], cpu_s=LAST_CPU_S[0])


def proc_status() -> dict[str, int]:
    """Memory fields of ``/proc/self/status`` in bytes (Linux)."""
    out = {}
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                key, _, val = line.partition(":")
                if key in ("VmRSS", "VmHWM", "RssAnon", "RssFile", "RssShmem"):
                    out[key] = int(val.split()[0]) * 1024
    except OSError:
        pass
    return out


class PeakSampler(threading.Thread):
    """Samples ``RssAnon`` every ``interval`` seconds; ``peak`` is the maximum seen."""

    def __init__(self, interval: float = 0.005):
        super().__init__(daemon=True)
        self.interval = interval
        self.peak = proc_status().get("RssAnon", 0)
        self._stop_evt = threading.Event()

    def run(self):
        while not self._stop_evt.is_set():
            self.peak = max(self.peak, proc_status().get("RssAnon", 0))
            self._stop_evt.wait(self.interval)

    def stop(self) -> int:
        self._stop_evt.set()
        self.join()
        self.peak = max(self.peak, proc_status().get("RssAnon", 0))
        return self.peak


def _gib(b: float) -> str:
    return f"{b / 2**30:.2f} GiB"


def _mib(b: float) -> str:
    return f"{b / 2**20:.0f} MiB"


def hlo_summary(text: str) -> dict:
    """Op counts in an optimised HLO module (``compiled.as_text()``).

    ``entry_fusions``: fusion (kernel) launches in the entry computation;
    ``loops``: while loops; the rest count instructions anywhere in the module,
    so an op that XLA duplicated into several fusions is counted each time.
    """
    entry = text[text.find("ENTRY"):]
    entry = entry[: entry.find("\n}")]
    ops = {}
    for op in ("sqrt", "rsqrt", "divide", "cbrt", "acos", "atan2", "cosine", "power", "exponential",
               "log"):
        ops[op] = len(re.findall(rf"= \S+ {op}\(", text))
    return dict(
        entry_fusions=len(re.findall(r" fusion\(", entry)),
        entry_instructions=sum(1 for ln in entry.splitlines() if " = " in ln),
        loops=len(re.findall(r" while\(", text)),
        ops=ops,
    )


def jaxpr_counts(jaxpr_text: str) -> dict:
    out = {}
    for op, name in (("sqrt", "sqrt"), ("rsqrt", "rsqrt"), ("divide", "div"), ("cbrt", "cbrt"),
                     ("acos", "acos"), ("atan2", "atan2")):
        out[op] = len(re.findall(rf"\b{name}\b", jaxpr_text))
    return out


# --------------------------------------------------------------------------- JAX side


def _jax_setup(x64: bool):
    import jax

    if x64:
        jax.config.update("jax_enable_x64", True)
    elif jax.config.jax_enable_x64:
        raise RuntimeError("the float32 worker must not run with jax_enable_x64")
    import torusfit

    dtype = np.float64 if x64 else np.float32
    torus = torusfit.Torus.circular(
        np.asarray(TORUS["center"], dtype), np.asarray(TORUS["axis"], dtype),
        np.asarray(TORUS["R"], dtype), np.asarray(TORUS["r"], dtype),
    )
    return jax, torusfit, torus, dtype


def _env_info(jax) -> dict:
    devs = jax.devices()
    try:
        n_cpu = len(jax.devices("cpu"))
    except RuntimeError:
        n_cpu = 0
    return dict(
        jax=jax.__version__,
        backend=jax.default_backend(),
        devices=[str(d) for d in devs],
        n_devices=len(devs),
        n_cpu_devices=n_cpu,
        x64=bool(jax.config.jax_enable_x64),
        xla_flags=os.environ.get("XLA_FLAGS", ""),
        compilation_cache_dir=jax.config.jax_compilation_cache_dir,
    )


def _intersect_fn(torusfit):
    def f(torus, o, d):
        return torusfit.intersect(torus, o, d)

    return f


def _trivial(o, d):
    """The peer: reads o, d (24 B per ray in float32), writes t and a point (16 B)."""
    ox, oy, oz = o[:, 0], o[:, 1], o[:, 2]
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    t = ox * dx + oy * dy + oz * dz
    import jax.numpy as jnp

    return t, jnp.stack([ox + t * dx, oy + t * dy, oz + t * dz], -1)


def _torus_from_flat(torusfit, p):
    return torusfit.Torus(p[0:3], p[3:6], p[6], p[7], p[8])


def _flat(torus, jnp):
    return jnp.concatenate([torus.center, torus.axis, jnp.stack([torus.R, torus.r1, torus.r2])])


def _jac_methods(jax, torusfit):
    """Ways of computing ``d t / d (9 torus scalars)`` for N rays; each returns (N, 9)."""
    import jax.numpy as jnp

    def t_of_torus(tor, o, d):
        return torusfit.intersect(tor, o, d).t

    def t_of_flat(p, o, d):
        return torusfit.intersect(_torus_from_flat(torusfit, p), o, d).t

    def pytree_to_mat(J):
        return jnp.concatenate([J.center, J.axis, J.R[:, None], J.r1[:, None], J.r2[:, None]], -1)

    def jacfwd_batch_pytree(tor, o, d):
        return pytree_to_mat(jax.jacfwd(t_of_torus)(tor, o, d))

    def jacfwd_batch_flat(tor, o, d):
        return jax.jacfwd(t_of_flat)(_flat(tor, jnp), o, d)

    def vmap_rays_jacfwd(tor, o, d):
        p = _flat(tor, jnp)
        return jax.vmap(lambda o1, d1: jax.jacfwd(t_of_flat)(p, o1, d1))(o, d)

    def vmap_tangents_jvp(tor, o, d):
        p = _flat(tor, jnp)
        eye = jnp.eye(9, dtype=p.dtype)
        dt = jax.vmap(lambda v: jax.jvp(lambda q: t_of_flat(q, o, d), (p,), (v,))[1])(eye)
        return dt.T

    def linearize_vmap(tor, o, d):
        p = _flat(tor, jnp)
        _, lin = jax.linearize(lambda q: t_of_flat(q, o, d), p)
        return jax.vmap(lin)(jnp.eye(9, dtype=p.dtype)).T

    def nine_jvps(tor, o, d):
        p = _flat(tor, jnp)
        eye = np.eye(9)
        cols = [jax.jvp(lambda q: t_of_flat(q, o, d), (p,), (jnp.asarray(eye[i], p.dtype),))[1]
                for i in range(9)]
        return jnp.stack(cols, -1)

    return {
        "jacfwd(t)(Torus), batched over rays": jacfwd_batch_pytree,
        "jacfwd(t)(flat 9-vector), batched": jacfwd_batch_flat,
        "vmap over rays of per-ray jacfwd": vmap_rays_jacfwd,
        "vmap over 9 tangents of jvp": vmap_tangents_jvp,
        "linearize + vmap over 9 tangents": linearize_vmap,
        "9 separate jvps in one jit": nine_jvps,
    }


def _tiled(jax, fn, tile: int):
    """``fn(torus, o, d)`` applied by ``lax.map`` to tiles of ``tile`` rays inside one jit.

    The tail is padded with zero directions (which miss). A user-side way of keeping
    the intermediates of XLA's many separate loops cache-resident.
    """
    import jax.numpy as jnp

    def f(tor, o, d):
        n = o.shape[0]
        m = -(-n // tile) * tile
        if m != n:
            o = jnp.concatenate([o, jnp.zeros((m - n, 3), o.dtype)])
            d = jnp.concatenate([d, jnp.zeros((m - n, 3), d.dtype)])
        out = jax.lax.map(lambda od: fn(tor, od[0], od[1]), (o.reshape(-1, tile, 3),
                                                            d.reshape(-1, tile, 3)))
        return jax.tree.map(lambda x: x.reshape((m,) + x.shape[2:])[:n], out)

    return f


def worker_jax(spec: dict) -> dict:
    x64 = spec["x64"]
    jax, torusfit, torus, dtype = _jax_setup(x64)
    import jax.numpy as jnp

    dname = np.dtype(dtype).name
    res = dict(env=_env_info(jax), rows=[], checks=[])
    rows = res["rows"]
    repeats = spec["repeats"]
    f_int = jax.jit(_intersect_fn(torusfit))
    f_triv = jax.jit(_trivial)

    for n in spec["rays"]:
        o_np, d_np = (a.astype(dtype) for a in make_rays(n))
        o, d = jax.device_put(o_np), jax.device_put(d_np)
        h = jax.block_until_ready(f_int(torus, o, d))
        assert h.t.dtype == dtype, h.t.dtype
        hit_frac = float(jnp.mean(h.hit))
        hit_np, t_np = np.asarray(h.hit), np.asarray(h.t)
        s = best_of(lambda: jax.block_until_ready(f_int(torus, o, d)), repeats)
        rows.append(dict(what="intersect, one jit call (device arrays)", dtype=dname, rays=n,
                         best_s=s, **_cpu(), hit_frac=hit_frac))
        if n == spec["save_n"] and spec.get("save_dir"):
            pre = os.path.join(spec["save_dir"], dname)
            np.save(pre + "_t.npy", np.asarray(h.t))
            np.save(pre + "_hit.npy", np.asarray(h.hit))
            np.save(pre + "_point.npy", np.asarray(h.point))
        del h

        # The call a user makes on concrete arrays: above two tiles the
        # library runs one part of the rays per core, each from its own thread.
        hc = jax.block_until_ready(torusfit.intersect(torus, o, d))
        same = bool(np.array_equal(np.asarray(hc.t), t_np)) and bool(np.array_equal(np.asarray(hc.hit), hit_np))
        s = best_of(lambda: jax.block_until_ready(torusfit.intersect(torus, o, d)), repeats)
        rows.append(dict(what="intersect on concrete arrays (device arrays; one part per core, in threads)",
                         dtype=dname, rays=n, best_s=s, **_cpu(), hit_frac=float(np.mean(hc.hit)),
                         note=f"bit-identical to one jit call: {same}"))
        del hc

        # raycast: numpy in, numpy out (the host copies are part of it).
        chunks = [spec["chunk"]] + (spec["chunk_sweep"] if n == max(spec["rays"]) else [])
        for chunk in chunks:
            torusfit.raycast(torus, o_np[: 2 * chunk], d_np[: 2 * chunk], chunk=chunk)  # compile
            out = {}

            def rc():
                out.update(torusfit.raycast(torus, o_np, d_np, chunk=chunk))

            s = best_of(rc, repeats)
            assert out["t"].dtype == dtype
            rows.append(dict(what=f"raycast, chunk={chunk} (numpy in/out)", dtype=dname, rays=n,
                             best_s=s, **_cpu(), hit_frac=float(out["hit"].mean())))
            del out

        # The same Hit, tiled inside the jit (diagnostic: not the library's default path).
        for tile in spec.get("tiles", []):
            ft = jax.jit(_tiled(jax, _intersect_fn(torusfit), tile))
            ht = jax.block_until_ready(ft(torus, o, d))
            same = bool(np.array_equal(np.asarray(ht.hit), hit_np)) and bool(
                np.array_equal(np.asarray(ht.t), t_np))
            s = best_of(lambda: jax.block_until_ready(ft(torus, o, d)), repeats)
            rows.append(dict(what=f"intersect in lax.map over tiles of {tile} rays, one jit",
                             dtype=dname, rays=n, best_s=s, cpu=LAST_CPU_UTIL[0],
                             cpu_s=LAST_CPU_S[0], hit_frac=float(np.mean(ht.hit)),
                             note=f"bit-identical to one call: {same}"))
            del ht

        jax.block_until_ready(f_triv(o, d))
        s = best_of(lambda: jax.block_until_ready(f_triv(o, d)), repeats)
        b = np.dtype(dtype).itemsize
        rows.append(dict(what=f"trivial XLA pass (reads {6 * b} B, writes {4 * b} B per ray)",
                         dtype=dname, rays=n, best_s=s, **_cpu()))
        del o, d

    # jacfwd of t with respect to the 9 torus scalars.
    n = spec["jac_rays"]
    o_np, d_np = (a.astype(dtype) for a in make_rays(n))
    o, d = jax.device_put(o_np), jax.device_put(d_np)
    methods = _jac_methods(jax, torusfit)
    if spec.get("jac_methods"):
        methods = {k: v for k, v in methods.items() if any(m in k for m in spec["jac_methods"])}
    ref = None
    hit = np.asarray(f_int(torus, o, d).hit)
    for name, fn in methods.items():
        jf = jax.jit(fn)
        t0 = time.perf_counter()
        J = np.asarray(jax.block_until_ready(jf(torus, o, d)))
        first = time.perf_counter() - t0
        s = best_of(lambda: jax.block_until_ready(jf(torus, o, d)), min(repeats, 3))
        assert J.shape == (n, 9), J.shape
        finite = bool(np.all(np.isfinite(J)))
        miss_zero = bool(np.all(J[~hit] == 0))
        if ref is None:
            ref = J
            diff = 0.0
        else:
            scale = np.maximum(np.abs(ref), 1.0)
            diff = float(np.max(np.abs(J - ref) / scale))
        rows.append(dict(what=f"jacobian d t / d torus (9): {name}", dtype=dname, rays=n,
                         best_s=s, **_cpu(), first_call_s=first,
                         note=f"finite={finite}, misses zero={miss_zero}, "
                              f"max rel diff vs first={diff:.1e}"))
        del J
    jac_rows = [r for r in rows if r["what"].startswith("jacobian")]
    if spec.get("tiles") and jac_rows:
        best = min(jac_rows, key=lambda r: r["best_s"])
        name = best["what"].split(": ", 1)[1]
        tile = spec["tiles"][0]
        jf = jax.jit(_tiled(jax, methods[name], tile))
        J = np.asarray(jax.block_until_ready(jf(torus, o, d)))
        diff = float(np.max(np.abs(J - ref) / np.maximum(np.abs(ref), 1.0)))
        s = best_of(lambda: jax.block_until_ready(jf(torus, o, d)), min(repeats, 3))
        rows.append(dict(what=f"jacobian d t / d torus (9): {name}, in lax.map over tiles of "
                              f"{tile} rays", dtype=dname, rays=n, best_s=s,
                         **_cpu(),
                         note=f"max rel diff vs first={diff:.1e}"))
        del J
    if x64:
        res["checks"].append(_fd_check(jax, torusfit, torus, methods, o_np, d_np, hit))
    res["load_end"] = _load()
    return res


def _fd_check(jax, torusfit, torus, methods, o_np, d_np, hit, m=20000) -> dict:
    """Float64 central differences of t against the first Jacobian method, non-grazing hits."""
    import jax.numpy as jnp

    f_int = jax.jit(lambda tor, o, d: torusfit.intersect(tor, o, d))
    idx = np.flatnonzero(hit)[:: max(1, int(hit.sum()) // m)][:m]
    o, d = jnp.asarray(o_np[idx]), jnp.asarray(d_np[idx])
    h = f_int(torus, o, d)
    n = np.asarray(h.normal)
    dn = d_np[idx] / np.linalg.norm(d_np[idx], axis=-1, keepdims=True)
    cos = np.abs(np.sum(n * dn, -1))
    keep = cos > 0.2  # non-grazing
    J = np.asarray(next(iter(methods.values()))(torus, o, d))
    p = np.asarray(_flat(torus, jnp))
    fd = np.empty_like(J)
    step = 1e-6
    for k in range(9):
        e = np.zeros(9)
        e[k] = step
        tp = np.asarray(f_int(_torus_from_flat(torusfit, jnp.asarray(p + e)), o, d).t)
        tm = np.asarray(f_int(_torus_from_flat(torusfit, jnp.asarray(p - e)), o, d).t)
        fd[:, k] = (tp - tm) / (2 * step)
    rel = np.max(np.abs(J - fd)[keep], -1) / np.maximum(np.max(np.abs(fd)[keep], -1), 1e-30)
    return dict(what="float64 jacobian vs central differences (step 1e-6), hits with cos>0.2",
                rays=int(keep.sum()), median=float(np.median(rel)),
                p99=float(np.quantile(rel, 0.99)),
                max=float(rel.max()))


def worker_compile(spec: dict) -> dict:
    """First calls in a fresh process."""
    t_proc = time.perf_counter()
    x64 = spec["x64"]
    import jax

    if x64:
        jax.config.update("jax_enable_x64", True)
    if spec.get("cache_dir"):
        # The persistent compilation cache, caching everything (the defaults skip
        # entries that compiled in under a second).
        jax.config.update("jax_compilation_cache_dir", spec["cache_dir"])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    t0 = time.perf_counter()
    jax.devices()
    backend_s = time.perf_counter() - t0
    jax, torusfit, torus, dtype = _jax_setup(x64)
    env = _env_info(jax)
    dname = np.dtype(dtype).name
    n = spec["n"]
    o_np, d_np = (a.astype(dtype) for a in make_rays(n))
    o, d = jax.device_put(o_np), jax.device_put(d_np)
    jax.block_until_ready((o, d))
    rows = []

    f = jax.jit(_intersect_fn(torusfit))
    t0 = time.perf_counter()
    jax.block_until_ready(f(torus, o, d))
    first = time.perf_counter() - t0
    warm = best_of(lambda: jax.block_until_ready(f(torus, o, d)), 3)
    rows.append(dict(what=f"jit(intersect) first call, {n} rays", dtype=dname, first_s=first,
                     warm_s=warm, overhead_s=first - warm))

    chunk = spec["chunk"]
    t0 = time.perf_counter()
    torusfit.raycast(torus, o_np[: 2 * chunk], d_np[: 2 * chunk], chunk=chunk)
    first = time.perf_counter() - t0
    warm = best_of(lambda: torusfit.raycast(torus, o_np[: 2 * chunk], d_np[: 2 * chunk],
                                            chunk=chunk), 3)
    rows.append(dict(what=f"raycast first call, {2 * chunk} rays (chunk={chunk})", dtype=dname,
                     first_s=first, warm_s=warm, overhead_s=first - warm))

    if spec.get("cache_dir") or spec.get("later"):
        rows.append(_eager_row(jax, torusfit, torus, o_np, d_np, spec["eager_n"], dname))
        return dict(env=env, rows=rows, backend_init_s=backend_s,
                    process_s=time.perf_counter() - t_proc)

    jac_name, jac_fn = next(iter(_jac_methods(jax, torusfit).items()))
    jf = jax.jit(jac_fn)
    t0 = time.perf_counter()
    jax.block_until_ready(jf(torus, o, d))
    first = time.perf_counter() - t0
    warm = best_of(lambda: jax.block_until_ready(jf(torus, o, d)), 2)
    rows.append(dict(what=f"jit({jac_name}) first call (after intersect), {n} rays", dtype=dname,
                     first_s=first, warm_s=warm, overhead_s=first - warm))

    # AOT split on a fresh shape (so nothing is cached; Python-level warm-up is done).
    m = n + 1
    o2, d2 = (jax.device_put(a.astype(dtype)) for a in make_rays(m))
    t0 = time.perf_counter()
    lowered = jax.jit(_intersect_fn(torusfit)).lower(torus, o2, d2)
    lower_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    rows.append(dict(what=f"AOT on a fresh shape ({m} rays): trace+lower / XLA compile",
                     dtype=dname, lower_s=lower_s, compile_s=compile_s))
    hlo = hlo_summary(compiled.as_text())
    jaxpr = jaxpr_counts(str(jax.make_jaxpr(_intersect_fn(torusfit))(torus, o2, d2)))

    rows.append(_eager_row(jax, torusfit, torus, o_np, d_np, spec["eager_n"], dname))
    return dict(env=env, rows=rows, backend_init_s=backend_s, hlo=hlo, jaxpr=jaxpr,
                process_s=time.perf_counter() - t_proc)


def _eager_row(jax, torusfit, torus, o_np, d_np, ne, dname) -> dict:
    """Un-jitted intersect on concrete arrays: what a notebook user gets first."""
    oe, de = jax.device_put(o_np[:ne]), jax.device_put(d_np[:ne])
    t0 = time.perf_counter()
    jax.block_until_ready(torusfit.intersect(torus, oe, de))
    first = time.perf_counter() - t0
    warm = best_of(lambda: jax.block_until_ready(torusfit.intersect(torus, oe, de)), 2)
    return dict(what=f"intersect un-jitted (eager), {ne} rays", dtype=dname, first_s=first,
                warm_s=warm, overhead_s=first - warm)


def worker_shard(spec: dict) -> dict:
    """intersect with rays sharded over the host's CPU devices vs on one device."""
    jax, torusfit, torus, dtype = _jax_setup(False)
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

    devs = jax.devices()
    n = spec["n"]
    n -= n % len(devs)
    o_np, d_np = (a.astype(dtype) for a in make_rays(n))
    f = jax.jit(_intersect_fn(torusfit))
    rows = []
    o, d = jax.device_put(o_np), jax.device_put(d_np)
    jax.block_until_ready(f(torus, o, d))
    s = best_of(lambda: jax.block_until_ready(f(torus, o, d)), spec["repeats"])
    rows.append(dict(what=f"intersect, one device of {len(devs)}", dtype="float32", rays=n,
                     best_s=s, **_cpu()))
    sh = NamedSharding(Mesh(np.array(devs), ("r",)), P("r", None))
    o, d = jax.device_put(o_np, sh), jax.device_put(d_np, sh)
    jax.block_until_ready(f(torus, o, d))
    s = best_of(lambda: jax.block_until_ready(f(torus, o, d)), spec["repeats"])
    rows.append(dict(what=f"intersect, rays sharded over {len(devs)} host devices (by hand)",
                     dtype="float32", rays=n, best_s=s, **_cpu()))
    # The library's own paths with several devices: intersect on concrete
    # arrays and raycast split the rays with shard_map by themselves.
    o, d = jax.device_put(o_np), jax.device_put(d_np)
    jax.block_until_ready(torusfit.intersect(torus, o, d))
    s = best_of(lambda: jax.block_until_ready(torusfit.intersect(torus, o, d)), spec["repeats"])
    rows.append(dict(what=f"intersect on concrete arrays, split over {len(devs)} CPU devices by the library",
                     dtype="float32", rays=n, best_s=s, **_cpu()))
    torusfit.raycast(torus, o_np, d_np)
    s = best_of(lambda: torusfit.raycast(torus, o_np, d_np), spec["repeats"])
    rows.append(dict(what=f"raycast (numpy in/out), split over {len(devs)} CPU devices by the library",
                     dtype="float32", rays=n, best_s=s, **_cpu()))
    return dict(env=_env_info(jax), rows=rows)


def worker_stream(spec: dict) -> dict:
    """Stream memory-mapped rays through raycast; peak heap from /proc/self/status."""
    import gc

    jax, torusfit, torus, _ = _jax_setup(False)
    dtype = np.dtype(spec["dtype"])
    chunk = spec["chunk"]
    o_mm = np.load(spec["origins"], mmap_mode="r")
    d_mm = np.load(spec["directions"], mmap_mode="r")
    n = o_mm.shape[0]
    # Warm up (compile) on the chunk shape, outside the measurement.
    torusfit.raycast(torus, np.asarray(o_mm[:chunk]), np.asarray(d_mm[:chunk]), chunk=chunk,
                     dtype=dtype)
    gc.collect()
    base = proc_status()
    out_bytes = n * (7 * dtype.itemsize + 1)  # t, point (3), normal (3), hit
    sampler = PeakSampler()
    sampler.start()
    mode = spec["mode"]
    res = dict(mode=mode, rays=n, chunk=chunk, dtype=dtype.name, load_start=_load())
    if mode == "memmap":
        d = spec["out_dir"]
        from numpy.lib.format import open_memmap

        out = dict(
            t=open_memmap(os.path.join(d, "t.npy"), "w+", dtype, (n,)),
            hit=open_memmap(os.path.join(d, "hit.npy"), "w+", np.bool_, (n,)),
            point=open_memmap(os.path.join(d, "point.npy"), "w+", dtype, (n, 3)),
            normal=open_memmap(os.path.join(d, "normal.npy"), "w+", dtype, (n, 3)),
        )
        t0 = time.perf_counter()
        torusfit.raycast(torus, o_mm, d_mm, chunk=chunk, dtype=dtype, out=out)
        res["seconds"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        for v in out.values():
            v.flush()
        res["flush_s"] = time.perf_counter() - t0
    else:
        t0 = time.perf_counter()
        out = torusfit.raycast(torus, o_mm, d_mm, chunk=chunk, dtype=dtype)
        res["seconds"] = time.perf_counter() - t0
    peak = sampler.stop()
    end = proc_status()
    res.update(
        base_anon=base.get("RssAnon", 0), peak_anon=peak, out_bytes=out_bytes,
        in_bytes=int(o_mm.nbytes + d_mm.nbytes), vm_hwm=end.get("VmHWM", 0),
        rss_file_end=end.get("RssFile", 0) + end.get("RssShmem", 0),
        hit_frac=float(np.mean(out["hit"][:: max(1, n // 1_000_000)])),
    )
    # Spot check against direct intersect calls.
    rng = np.random.default_rng(0)
    idx = np.sort(rng.choice(n, size=min(n, 4096), replace=False))
    h = torusfit.intersect(torus, np.asarray(o_mm[idx], dtype), np.asarray(d_mm[idx], dtype))
    same_hit = np.asarray(h.hit) == out["hit"][idx]
    tt = np.asarray(h.t)
    both = np.asarray(h.hit) & out["hit"][idx]
    res["spot_check"] = dict(
        rays=len(idx), hit_agree=float(same_hit.mean()),
        t_max_rel=float(np.max(np.abs(tt[both] - out["t"][idx][both]) / np.abs(tt[both])))
        if both.any() else 0.0,
    )
    res["load_end"] = _load()
    return res


WORKERS = dict(jax=worker_jax, compile=worker_compile, shard=worker_shard, stream=worker_stream)


def run_worker(name: str, spec: dict, env_extra: dict | None = None) -> dict:
    env = dict(os.environ)
    env.pop("JAX_ENABLE_X64", None)  # x64 only where the spec asks for it
    env.update(env_extra or {})
    cmd = [sys.executable, "-m", "torusfit._bench.intersect", "--_worker", name, "--_spec",
           json.dumps(spec)]
    p = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if p.returncode != 0:
        sys.stderr.write(p.stderr)
        raise RuntimeError(f"benchmark worker {name!r} failed (exit {p.returncode})")
    for line in reversed(p.stdout.splitlines()):
        if line.startswith(RESULT_TAG):
            return json.loads(line[len(RESULT_TAG):])
    sys.stderr.write(p.stdout + p.stderr)
    raise RuntimeError(f"benchmark worker {name!r} printed no result")


# --------------------------------------------------------------------------- Embree


def bench_embree(rays: list[int], repeats: int, save_dir: str | None, save_n: int) -> dict:
    import trimesh
    import trimesh.ray

    if not trimesh.ray.has_embree:
        raise RuntimeError(
            "trimesh.ray.has_embree is False: trimesh would silently fall back to its pure-numpy "
            "ray caster. Install embreex (pip install embreex) to run this benchmark."
        )
    out = dict(trimesh=trimesh.__version__, rows=[], checks=[])
    ref = None
    if save_dir and os.path.exists(os.path.join(save_dir, "float32_hit.npy")):
        ref = {k: np.load(os.path.join(save_dir, f"float32_{k}.npy")) for k in ("hit", "point")}
    for faces, (major, minor) in MESH_SECTIONS.items():
        mesh = trimesh.creation.torus(TORUS["R"], TORUS["r"], major_sections=major,
                                      minor_sections=minor)
        assert len(mesh.faces) == faces, len(mesh.faces)
        intersector = mesh.ray
        if type(intersector).__module__.split(".")[-1] != "ray_pyembree":
            raise RuntimeError(f"trimesh gave {type(intersector)}, not its Embree intersector")
        o1, d1 = make_rays(1024)
        d1 /= np.linalg.norm(d1, axis=-1, keepdims=True)
        t0 = time.perf_counter()
        intersector.intersects_location(o1, d1, multiple_hits=False)  # builds the scene
        build_s = time.perf_counter() - t0
        for n in rays:
            o, d = make_rays(n)
            d /= np.linalg.norm(d, axis=-1, keepdims=True)
            o, d = np.ascontiguousarray(o), np.ascontiguousarray(d)
            res = {}

            def run():
                res["r"] = intersector.intersects_location(o, d, multiple_hits=False)

            s = best_of(run, repeats if n <= 1_000_000 else max(1, min(repeats, 2)))
            loc, index_ray, _ = res["r"]
            hit = np.zeros(n, bool)
            hit[index_ray] = True
            row = dict(what=f"trimesh+Embree intersects_location, {faces} faces", dtype="float64",
                       rays=n, best_s=s, **_cpu(), hit_frac=float(hit.mean()), faces=faces,
                       build_s=build_s)
            out["rows"].append(row)
            if ref is not None and n == save_n:
                both = hit & ref["hit"]
                pts = np.zeros((n, 3))
                pts[index_ray] = loc
                dist = np.linalg.norm(pts[both] - ref["point"][both], axis=-1)
                out["checks"].append(dict(
                    what=f"Embree ({faces} faces) vs intersect float32, {n} rays",
                    hit_agree=float(np.mean(hit == ref["hit"])),
                    point_dist_median=float(np.median(dist)),
                    point_dist_p99=float(np.quantile(dist, 0.99)),
                ))
    return out


# --------------------------------------------------------------------------- stream driver


def bench_stream(args, note) -> list[dict]:
    dtype = np.dtype(args.stream_dtype)
    n = args.rays_stream
    base_dir = args.tmpdir or tempfile.gettempdir()
    free = shutil.disk_usage(base_dir).free
    per_ray = 6 * dtype.itemsize + (7 * dtype.itemsize + 1)  # inputs + memmapped outputs
    margin = 2 * 2**30
    if n * per_ray + margin > free:
        n_fit = max(0, int((free - margin) // per_ray))
        n_fit -= n_fit % args.chunk
        note(f"stream: only {_gib(free)} free under {base_dir}; {n:,} rays need "
             f"{_gib(n * per_ray)}: streaming {n_fit:,} rays instead")
        n = n_fit
    if n <= 0:
        return []
    results = []
    tmp = tempfile.mkdtemp(prefix="torusfit-bench-", dir=base_dir)
    try:
        from numpy.lib.format import open_memmap

        po, pd = os.path.join(tmp, "origins.npy"), os.path.join(tmp, "directions.npy")
        t0 = time.perf_counter()
        o_mm = open_memmap(po, "w+", dtype, (n, 3))
        d_mm = open_memmap(pd, "w+", dtype, (n, 3))
        block = 1 << 22
        for s in range(0, n, block):
            e = min(s + block, n)
            o, d = make_rays(n, s, e)
            o_mm[s:e], d_mm[s:e] = o, d
        o_mm.flush()
        d_mm.flush()
        del o_mm, d_mm
        write_s = time.perf_counter() - t0
        spec = dict(origins=po, directions=pd, chunk=args.chunk, dtype=dtype.name, out_dir=tmp)
        r = run_worker("stream", dict(spec, mode="memmap"))
        r["write_inputs_s"] = write_s
        results.append(r)
        for k in ("t", "hit", "point", "normal"):
            os.remove(os.path.join(tmp, f"{k}.npy"))
        avail = _meminfo().get("MemAvailable", 0)
        if n * (7 * dtype.itemsize + 1) + margin < avail:
            results.append(run_worker("stream", dict(spec, mode="ram")))
        else:
            note(f"stream: skipped the one-call raycast over the memmap (outputs in RAM need "
                 f"{_gib(n * (7 * dtype.itemsize + 1))}, {_gib(avail)} available)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return results


def _meminfo() -> dict[str, int]:
    out = {}
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                key, _, val = line.partition(":")
                out[key] = int(val.split()[0]) * 1024
    except OSError:
        pass
    return out


# --------------------------------------------------------------------------- report


def _rate(row) -> float:
    return row["rays"] / row["best_s"] / 1e6


def _cpu_rate(row) -> str:
    c = row.get("cpu_s", float("nan"))
    return f"{row['rays'] / c / 1e6:.2f}" if c and np.isfinite(c) and c > 0 else ""


def _table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rays", type=int, nargs="+", default=None,
                    help="ray counts for intersect / raycast / Embree (default 1000000 4000000)")
    ap.add_argument("--quick", action="store_true",
                    help="a fast check that everything runs: 1M rays, fewer repeats, 10M streamed")
    ap.add_argument("--repeats", type=int, default=None,
                    help="timed repeats, best kept (default 5; 2 with --quick)")
    ap.add_argument("--jac-rays", type=int, default=1_000_000)
    # raycast's DEFAULT_CHUNK (this process does not import torusfit).
    ap.add_argument("--chunk", type=int, default=1 << 18, help="raycast chunk (its default)")
    ap.add_argument("--chunk-sweep", type=int, nargs="*", default=None,
                    help="extra raycast chunks timed on the largest ray count, float32 "
                         "(default 4096 16384 262144 1048576; none with --quick)")
    ap.add_argument("--tiles", type=int, nargs="*", default=None,
                    help="also time intersect inside lax.map over tiles of these many rays "
                         "(default 2048 8192; 2048 with --quick)")
    ap.add_argument("--rays-stream", type=int, default=None,
                    help="rays streamed from memmapped files (default 100000000; 10M with --quick; "
                         "0 skips)")
    ap.add_argument("--stream-dtype", default="float32", choices=["float32", "float64"],
                    help="dtype of the streamed input files and of the computation")
    ap.add_argument("--tmpdir", default=None, help="where the stream's files go (default: $TMPDIR)")
    ap.add_argument("--host-devices", type=int, default=len(os.sched_getaffinity(0)),
                    help="also time intersect and raycast with the rays split over this many "
                         "host CPU devices (torusfit.use_cpu_devices; "
                         "--xla_force_host_platform_device_count), in its own process "
                         "(default: one per core; 0 or 1: skip)")
    ap.add_argument("--no-embree", action="store_true")
    ap.add_argument("--no-cache-check", action="store_true",
                    help="skip the first calls in later processes (torusfit's program store; "
                         "JAX's persistent compilation cache)")
    ap.add_argument("--no-float64", action="store_true")
    ap.add_argument("--_worker", help=argparse.SUPPRESS)
    ap.add_argument("--_spec", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args._worker:
        res = WORKERS[args._worker](json.loads(args._spec))
        print(RESULT_TAG + json.dumps(res), flush=True)
        return 0

    rays = args.rays or ([1_000_000] if args.quick else [1_000_000, 4_000_000])
    repeats = args.repeats or (2 if args.quick else 5)
    if args.chunk_sweep is None:
        args.chunk_sweep = [] if args.quick else [1 << 12, 1 << 14, 1 << 18, 1 << 20]
    if args.tiles is None:
        args.tiles = [2048] if args.quick else [2048, 8192]
    if args.rays_stream is None:
        args.rays_stream = 10_000_000 if args.quick else 100_000_000
    notes: list[str] = []

    def note(msg):
        notes.append(msg)
        print(f"[bench] note: {msg}", file=sys.stderr, flush=True)

    def status(msg):
        print(f"[bench] {time.strftime('%H:%M:%S')} load {_load()[0]:.2f}: {msg}", file=sys.stderr,
              flush=True)

    t_start = time.perf_counter()
    load_start = _load()
    save_dir = tempfile.mkdtemp(prefix="torusfit-bench-hits-")
    save_n = min(rays)
    try:
        spec = dict(rays=rays, repeats=repeats, chunk=args.chunk, chunk_sweep=args.chunk_sweep,
                    jac_rays=args.jac_rays, save_dir=save_dir, save_n=save_n, tiles=args.tiles)
        status("compile (fresh processes)")
        dtypes = (("float32", False),) + ((("float64", True),) if not args.no_float64 else ())
        comp = {}
        for dt, x64 in dtypes:
            # An empty program store: the user's (~/.cache/torusfit/programs)
            # may hold the kernels from an earlier run, and a first call would
            # then read them instead of compiling.
            store = tempfile.mkdtemp(prefix="torusfit-bench-store-")
            try:
                comp[dt] = run_worker("compile", dict(x64=x64, n=min(rays), chunk=args.chunk,
                                                      eager_n=1 << 16),
                                      env_extra={"TORUSFIT_PROGRAM_CACHE": store})
                if not args.no_cache_check:
                    # A later process: torusfit's store holds the kernels of
                    # intersect (concrete rays) and raycast; JAX's cache is off.
                    comp[dt]["later"] = run_worker(
                        "compile", dict(x64=x64, n=min(rays), chunk=args.chunk, eager_n=1 << 16,
                                        later=True), env_extra={"TORUSFIT_PROGRAM_CACHE": store})
            finally:
                shutil.rmtree(store, ignore_errors=True)
        if not args.no_cache_check:
            status("first calls with a persistent compilation cache (fill, then reuse)")
            cache_dir = tempfile.mkdtemp(prefix="torusfit-bench-jaxcache-")
            try:
                for dt, x64 in dtypes:
                    cspec = dict(x64=x64, n=min(rays), chunk=args.chunk, cache_dir=cache_dir,
                                 eager_n=1 << 16)
                    run_worker("compile", cspec)  # fills the cache
                    comp[dt]["cached"] = run_worker("compile", cspec)
            finally:
                shutil.rmtree(cache_dir, ignore_errors=True)
        status("float32: intersect, raycast, trivial pass, jacobians")
        j32 = run_worker("jax", dict(spec, x64=False))
        j64 = None
        if not args.no_float64:
            status("float64: the same, in a process with jax_enable_x64")
            j64 = run_worker("jax", dict(spec, x64=True))
        shard = None
        if args.host_devices > 1:
            status(f"sharding over {args.host_devices} host devices")
            flags = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count="
                     f"{args.host_devices}").strip()
            shard = run_worker("shard", dict(n=max(rays), repeats=repeats), {"XLA_FLAGS": flags})
        emb = None
        if not args.no_embree:
            status("trimesh + Embree")
            emb = bench_embree(rays, max(2, min(repeats, 3)), save_dir, save_n)
        stream = []
        if args.rays_stream > 0:
            status(f"stream {args.rays_stream:,} rays through raycast from memmaps")
            stream = bench_stream(args, note)
        # Cross-check float32 against float64 on the saved rays.
        xcheck = None
        if j64 is not None:
            t32, h32 = (np.load(os.path.join(save_dir, f"float32_{k}.npy")) for k in ("t", "hit"))
            t64, h64 = (np.load(os.path.join(save_dir, f"float64_{k}.npy")) for k in ("t", "hit"))
            both = h32 & h64
            rel = np.abs(t32[both] - t64[both]) / np.abs(t64[both])
            xcheck = dict(rays=len(t32), hit_disagree=int(np.sum(h32 != h64)),
                          t_rel_p99=float(np.quantile(rel, 0.99)), t_rel_max=float(rel.max()))
    finally:
        shutil.rmtree(save_dir, ignore_errors=True)
    load_end = _load()

    # ------------------------------------------------------------------ print
    env = j32["env"]
    print("# torusfit.intersect speed\n")
    print(f"- JAX {env['jax']}, backend `{env['backend']}`, jax.devices() = {env['devices']} "
          f"({env['n_devices']} device(s); host CPU devices: {env['n_cpu_devices']})")
    if env["n_devices"] > 1:
        print(f"- **note: {env['n_devices']} devices visible**; jitted intersect runs on the "
              "first unless its inputs are sharded; eager intersect and raycast split the rays")
    if env["xla_flags"]:
        print(f"- XLA_FLAGS = `{env['xla_flags']}`")
    print(f"- host: {os.cpu_count()} CPUs (affinity {len(os.sched_getaffinity(0))}), load average "
          f"{load_start[0]:.2f} / {load_start[1]:.2f} / {load_start[2]:.2f} at start, "
          f"{load_end[0]:.2f} / {load_end[1]:.2f} / {load_end[2]:.2f} at end "
          "(other users share the cores: figures are lower bounds)")
    print(f"- scene: torus R={TORUS['R']}, r={TORUS['r']}; camera at {EYE} looking at {TARGET}, "
          f"hfov {HFOV} rad; N rays = pixels of a ceil(sqrt N)-wide image; "
          f"best of {repeats} warm repeats")
    print(f"- Embree rays: the same rays as unit float64 arrays (converted outside the timing)\n")

    allrows = j32["rows"] + (j64["rows"] if j64 else []) + (emb["rows"] if emb else [])
    print("## Throughput\n")
    table = []
    for r in allrows:
        table.append([r["what"], r["dtype"], f"{r['rays']:,}", f"{_rate(r):.2f}",
                      f"{r['best_s'] * 1e3:.1f}", f"{r.get('cpu', float('nan')):.1f}", _cpu_rate(r),
                      f"{r['hit_frac']:.3f}" if "hit_frac" in r else "",
                      r.get("note", "") + (f"scene build {r['build_s'] * 1e3:.0f} ms"
                                           if "build_s" in r else "")
                      + (f"; first call {r['first_call_s']:.2f} s" if "first_call_s" in r else "")])
    if shard:
        for r in shard["rows"]:
            table.append([r["what"], r["dtype"], f"{r['rays']:,}", f"{_rate(r):.2f}",
                          f"{r['best_s'] * 1e3:.1f}", f"{r.get('cpu', float('nan')):.1f}",
                          _cpu_rate(r), "", f"devices: {shard['env']['n_devices']}"])
    print(_table(["what", "dtype", "rays", "Mray/s", "best ms", "CPU util", "Mray/CPU-s",
                  "hit frac", "notes"], table))

    # Ratios.
    def find(pred):
        return [r for r in allrows if pred(r)]

    print("\n## Ratios (same rays, same N; wall-clock rates)\n")
    ratio_rows = []
    for n in rays:
        for dt in ("float32", "float64"):
            mine = find(lambda r: r["dtype"] == dt and r["rays"] == n
                        and r["what"].startswith(("intersect", "raycast")))
            one = [r for r in mine if r["what"].startswith("intersect, one")]
            if not one:
                continue
            rc = [r for r in mine if r["what"].startswith(f"raycast, chunk={args.chunk} ")]
            best = max(mine, key=_rate)
            conc = [r for r in mine if r["what"].startswith("intersect on concrete")]
            ways = [("intersect, one jit call", one[0])]
            if conc:
                ways.append(("intersect on concrete arrays (threads)", conc[0]))
            if rc:
                ways.append((f"raycast (default chunk {args.chunk})", rc[0]))
            if all(best is not r for _, r in ways):
                ways.append((f"fastest way here: {best['what']}", best))
            tv = find(lambda r: r["what"].startswith("trivial") and r["dtype"] == dt
                      and r["rays"] == n)
            for label, r in ways:
                ri = _rate(r)
                cells = [dt, f"{n:,}", label, f"{ri:.2f}"]
                for faces in MESH_SECTIONS:
                    e = find(lambda r: r.get("faces") == faces and r["rays"] == n)
                    cells.append(f"{ri / _rate(e[0]):.2f}x" if e else "")
                cells.append(f"{ri / _rate(tv[0]):.3f} (trivial {_rate(tv[0]):.0f} Mray/s)"
                             if tv else "")
                ratio_rows.append(cells)
    for r in (shard["rows"] if shard else []):
        if "by the library" not in r["what"]:
            continue
        ri = _rate(r)
        cells = [r["dtype"], f"{r['rays']:,}", r["what"], f"{ri:.2f}"]
        for faces in MESH_SECTIONS:
            e = find(lambda e: e.get("faces") == faces and e["rays"] == r["rays"])
            cells.append(f"{ri / _rate(e[0]):.2f}x" if e else "")
        tv = find(lambda e: e["what"].startswith("trivial") and e["dtype"] == "float32"
                  and e["rays"] == r["rays"])
        cells.append(f"{ri / _rate(tv[0]):.3f}" if tv else "")
        ratio_rows.append(cells)
    print(_table(["dtype", "rays", "how", "Mray/s", "/ Embree 4096 faces", "/ Embree 65536 faces",
                  "/ trivial XLA pass"], ratio_rows))
    jac = find(lambda r: r["what"].startswith("jacobian"))
    for dt in ("float32", "float64"):
        js = [r for r in jac if r["dtype"] == dt]
        if js:
            best = max(js, key=_rate)
            base = find(lambda r: r["what"].startswith("intersect, one") and r["dtype"] == dt
                        and r["rays"] == best["rays"])
            extra = f" ({_rate(best) / _rate(base[0]):.2f}x the primal intersect)" if base else ""
            print(f"\n- fastest {dt} jacobian: {best['what'].split(': ', 1)[1]}, "
                  f"{_rate(best):.2f} Mray/s{extra}")

    print("\n## First calls (each dtype in a fresh process)\n")
    crow = []
    for dt, c in comp.items():
        crow.append(["backend init (jax.devices())", dt, f"{c['backend_init_s']:.2f}", "", ""])
        for r in c["rows"]:
            if "lower_s" in r:
                crow.append([r["what"], dt, f"{r['lower_s'] + r['compile_s']:.2f}",
                             f"trace+lower {r['lower_s']:.2f}", f"compile {r['compile_s']:.2f}"])
            else:
                crow.append([r["what"], dt, f"{r['first_s']:.2f}", f"warm {r['warm_s']:.3f}",
                             f"first - warm {r['overhead_s']:.2f}"])
        for tag, label in (("later", "**a later process** (torusfit's program store; JAX's cache off)"),
                           ("cached", "**warm persistent compilation cache** (and torusfit's store beside it)")):
            for r in c.get(tag, {}).get("rows", []):
                crow.append([f"{r['what']}, {label}", dt, f"{r['first_s']:.2f}", f"warm {r['warm_s']:.3f}",
                             f"first - warm {r['overhead_s']:.2f}"])
    print(_table(["what", "dtype", "seconds", "", ""], crow))
    for dt, c in comp.items():
        h = c["hlo"]
        ops = ", ".join(f"{k} {v}" for k, v in h["ops"].items() if v)
        jx = ", ".join(f"{k} {v}" for k, v in c["jaxpr"].items() if v)
        print(f"\n- {dt} compiled HLO of jit(intersect): {h['entry_fusions']} fusions launched "
              f"from {h['entry_instructions']} entry instructions, {h['loops']} while loops; "
              f"op instances after fusion (duplicates counted): {ops}; in the jaxpr: {jx}")

    if stream:
        print("\n## Streaming from memory-mapped .npy files\n")
        srow = []
        for s in stream:
            beyond = s["peak_anon"] - (s["out_bytes"] if s["mode"] == "ram" else 0)
            what = ("one raycast call into memmapped outputs (out=)"
                    if s["mode"] == "memmap"
                    else "one raycast call over the memmaps (outputs in RAM)")
            srow.append([
                what, s["dtype"], f"{s['rays']:,}", f"{s['rays'] / s['seconds'] / 1e6:.2f}",
                f"{s['seconds']:.1f}"
                + (f" (+ flush {s['flush_s']:.1f})" if "flush_s" in s else ""),
                _mib(s["base_anon"]), _mib(s["peak_anon"]), _mib(beyond - s["base_anon"]),
                _gib(s["vm_hwm"]),
                f"{s['spot_check']['hit_agree']:.4f} / {s['spot_check']['t_max_rel']:.1e}",
            ])
        print(_table(["how", "dtype", "rays", "Mray/s", "seconds", "heap before", "peak heap",
                      "peak heap - before (- RAM outputs)", "VmHWM (incl. file pages)",
                      "spot check: hit agree / max rel dt"], srow))
        s0 = stream[0]
        print(f"\n- inputs: {_gib(s0['in_bytes'])} ({s0['dtype']}) written in "
              f"{s0['write_inputs_s']:.1f} s, read back from the page cache (not cold disk); "
              f"outputs {_gib(s0['out_bytes'])}; chunk {s0['chunk']:,}; "
              "'peak heap' is RssAnon sampled every 5 ms (the memmaps' pages are file-backed and "
              "not in it; for the one-call run the in-RAM outputs are subtracted)")

    checks = (j64["checks"] if j64 else []) + (emb["checks"] if emb else [])
    if checks or xcheck:
        print("\n## Sanity checks\n")
        if xcheck:
            print(f"- float32 vs float64 intersect on {xcheck['rays']:,} rays: "
                  f"{xcheck['hit_disagree']} hit/miss disagreements; |dt|/t p99 "
                  f"{xcheck['t_rel_p99']:.1e}, max {xcheck['t_rel_max']:.1e}")
        for c in checks:
            if "hit_agree" in c:
                print(f"- {c['what']}: hit/miss agree on {c['hit_agree']:.4f} of rays (faceting, "
                      f"silhouettes); hit-point distance median {c['point_dist_median']:.1e}, "
                      f"p99 {c['point_dist_p99']:.1e} (torus size {TORUS['R'] + TORUS['r']})")
            else:
                print(f"- {c['what']}, {c['rays']:,} rays: max relative error per ray median "
                      f"{c['median']:.1e}, p99 {c['p99']:.1e}, max {c['max']:.1e}")
    if notes:
        print("\n## Notes\n")
        for n_ in notes:
            print(f"- {n_}")
    print(f"\n(total benchmark wall time {time.perf_counter() - t_start:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
