"""The fitting entry points: fit, fit_many, fit_scan, fit_points.

These validate the input (before any tracing), build the automatic start and
call the jittable :func:`torusfit._fit._solve.fit_core`.
"""

from __future__ import annotations

import functools
import math
import time
import warnings
from statistics import NormalDist

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._arrays import float_dtype
from .._intersect import _bucket as _ray_bucket
from .._sharding import padded_size, ray_mesh, shard_rays
from .._threads import blas_in_caller, map_in_threads
from .._programs import stored_jit
from .._torus import Torus
from ._init import initial_guess
from ._normals import normals_at_pixels, normals_from_depth, normals_from_points
from ._planes import plane_pixels
from ._residuals import LOSSES, depth_residuals
from ._result import FLAG_AMBIGUOUS, FLAG_DEGENERATE_START, FLAG_MISMATCH, FLAG_NOT_CIRCULAR, FitResult
from ._section import SECTION_Z, section_test
from ._solve import BACKENDS, MIN_VALID, REJECT, SOLVERS, fit_core

MODELS = ("circular", "elliptical")


class FitWarning(UserWarning):
    """A fit finished without converging (the result says why)."""


def _check_options(model, loss, solver, backend, max_steps, remove_planes=True, remove_speckles=False,
                   loss_scale=None):
    for name, value, allowed in (
        ("model", model, MODELS),
        ("loss", loss, LOSSES),
        ("solver", solver, SOLVERS),
        ("backend", backend, BACKENDS),
    ):
        if value not in allowed:
            raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
    if backend == "jaxopt" and solver != "levenberg-marquardt":
        raise ValueError("the jaxopt backend has only solver='levenberg-marquardt'")
    if not (isinstance(max_steps, int) and max_steps > 0):
        raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
    for name, value in (("remove_planes", remove_planes), ("remove_speckles", remove_speckles)):
        if not isinstance(value, bool):
            raise ValueError(f"{name} must be True or False, got {value!r}")
    if loss_scale is not None:
        try:
            number = not isinstance(loss_scale, (str, bytes, bool)) and np.ndim(loss_scale) == 0
            scale = float(loss_scale) if number else math.nan
        except (TypeError, ValueError):
            scale = math.nan
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"loss_scale must be a positive, finite number or None, got {loss_scale!r}")


def _key(key):
    """A ``jax.random`` key from ``key``: the key itself, an int seed, or
    ``None`` for ``jax.random.key(0)``."""
    if key is None:
        return jax.random.key(0)
    if isinstance(key, (int, np.integer)) and not isinstance(key, bool):
        return jax.random.key(int(key))
    if not hasattr(key, "dtype"):
        raise ValueError(f"key must be a jax.random key, an int seed or None, got {key!r}")
    return key


def _array(x):
    """``x`` if it is an array (NumPy, JAX), else ``np.asarray(x)``: nested
    lists too, which JAX's type promotion (:func:`float_dtype`) does not take."""
    return x if hasattr(x, "dtype") else np.asarray(x)


def _rays(origins, directions, depth):
    """The rays and depths as host (NumPy) arrays of one floating dtype,
    broadcast to ``depth.shape + (3,)``. The preparation before the jitted
    stages runs in NumPy: as eager JAX operations it would compile dozens of
    small programs in a new process and dispatch each one in every fit."""
    origins, directions, depth = map(_array, (origins, directions, depth))
    dt = np.dtype(float_dtype("fit", origins, directions, depth))
    depth = np.asarray(depth, dt)
    o, d = np.asarray(origins, dt), np.asarray(directions, dt)
    for name, x in (("origins", o), ("directions", d)):
        if x.shape[-1:] != (3,):
            raise ValueError(f"fit: {name} must have shape (..., 3), got {x.shape}")
        try:
            shape = np.broadcast_shapes(x.shape, depth.shape + (3,))
        except ValueError:
            shape = None
        if shape != depth.shape + (3,):
            raise ValueError(
                f"fit: {name} of shape {x.shape} do not match depth of shape {depth.shape} "
                f"(expected {depth.shape + (3,)})"
            )
    o = np.broadcast_to(o, depth.shape + (3,))
    d = np.broadcast_to(d, depth.shape + (3,))
    return o, d, depth


def _finite3(x):
    """``np.all(np.isfinite(x), -1)`` for ``(..., 3)``, by components (NumPy's
    reductions over a last axis of 3 are slow: 4.3 against 0.5 ms at 640x480)."""
    return np.isfinite(x[..., 0]) & np.isfinite(x[..., 1]) & np.isfinite(x[..., 2])


def _norm3(x):
    """``np.linalg.norm(x, axis=-1)`` for ``(..., 3)``, by components."""
    return np.sqrt(x[..., 0] * x[..., 0] + x[..., 1] * x[..., 1] + x[..., 2] * x[..., 2])


def _at_valid(valid, values, fill, dtype=None):
    """An array shaped like ``valid`` (plus the trailing shape of what
    ``values`` gives), ``values(i)`` at the flat indices ``i`` of its valid
    entries and ``fill`` elsewhere: the per-measurement arithmetic on the
    valid ones only (a sixth of a 640x480 scan of a pipe elbow: 1 against
    6 ms for its points)."""
    idx = np.flatnonzero(valid)
    v = np.asarray(values(idx))
    out = np.full((valid.size,) + v.shape[1:], fill, dtype or v.dtype)
    out[idx] = v
    return out.reshape(valid.shape + v.shape[1:])


def _points(o, d, depth, valid):
    """The measured points ``o + depth * d``, NaN where not ``valid``."""
    o3, d3, z = o.reshape(-1, 3), d.reshape(-1, 3), depth.reshape(-1)
    return _at_valid(valid, lambda i: o3[i] + z[i, None] * d3[i], np.nan, depth.dtype)


def _valid(o, d, depth, what="depth"):
    with np.errstate(invalid="ignore", over="ignore"):
        valid = np.isfinite(depth) & (depth > 0)
        # The rays only where there is a depth (a sixth of a 640x480 elbow scan).
        idx = np.flatnonzero(valid)
        o3, d3 = o.reshape(-1, 3)[idx], d.reshape(-1, 3)[idx]
        valid.reshape(-1)[idx] = _finite3(o3) & _finite3(d3) & (_norm3(d3) > 0)
    n = int(np.sum(valid))
    if n == 0:
        raise ValueError(f"fit: no valid {what} (all NaN, non-positive or with bad rays)")
    if n < MIN_VALID:
        raise ValueError(f"fit: only {n} valid {what} values; at least {MIN_VALID} are needed")
    return valid


# Automatic starts tried (fresh samples each) while they look degenerate.
START_TRIES = 4


def _start(points, normals, nvalid, model, key, init):
    """The start (``init``, or the best of up to :data:`START_TRIES`
    automatic ones), whether it is degenerate, and the robust residual of the
    simpler shapes fitted to the same sample (``None`` for ``init``)."""
    if init is not None:
        if not isinstance(init, Torus):
            raise ValueError(f"fit: init must be a torusfit.Torus, got {type(init).__name__}")
        if init.batch_shape != () or init.is_segment:
            raise ValueError("fit: init must be a single, full torus")
        r2 = init.r2 if model == "elliptical" else init.r1
        return Torus(init.center, init.axis, init.R, init.r1, r2), False, None
    # A start that looks degenerate may just have drawn poor samples (a small
    # torus beside many outliers): draw again, and keep the best score.
    best = None
    for i in range(START_TRIES):
        if i == 1:  # fresh keys only when a retry needs them
            retry_keys = jax.random.split(key, START_TRIES - 1)
        k = key if i == 0 else retry_keys[i - 1]
        guess, info = initial_guess(points, normals, nvalid, model=model, key=k)
        if best is None or float(info.score) < float(best[1].score):
            best = guess, info
        if not bool(info.degenerate):
            break
    # (The robust residual of the best of a plane, a sphere and a cylinder,
    # in the input's units: see _finish.)
    simpler = float(best[1].simpler_margin) * float(best[1].residual)
    return best[0], bool(best[1].degenerate), simpler


# A plane set aside whose returns the fitted torus explains, more than this
# fraction of them within the inlier band, was the torus's own surface (the
# flat top of a flat-sectioned torus seen from above passes the plane tests
# over 40% of the returns): the fit is repeated with them, from its own end
# and, after an automatic start, from a fresh start on all the returns (the
# sample before the planes were set aside; see _refit_with_plane). Fitted
# without its flat top, an elliptical preset's torus (r2 / r1 = 0.4, 2,673
# returns) came out with r2 15% short, and the refit from there stopped in a
# minimum 13% short (94 standard errors off, 373 above the robust cost of the
# truth's minimum, which the fresh start reaches).
PLANE_EXPLAINED = 0.5
PLANE_CHECK = 1024


@stored_jit("explained")
def _explained(torus: Torus, scale, o, d, depth, mask):
    """Which rays (of ``mask``) the ``torus`` explains: the fit's own depth
    residual within ``REJECT * scale``."""
    return mask & (jnp.abs(depth_residuals(torus, o, d, depth, mask)) <= REJECT * scale)


def _explained_fraction(torus: Torus, scale, o, d, depth) -> float:
    """The fraction of the rays whose measured ``depth`` the ``torus``
    explains (:func:`_explained`), on at most ``PLANE_CHECK`` evenly spaced
    ones (padded to that size: one compiled program)."""
    n = min(depth.size, PLANE_CHECK)
    take = np.concatenate([np.arange(n) * depth.size // n, np.zeros(PLANE_CHECK - n, np.int64)])
    ok = _explained(torus, scale, o[take], d[take], depth[take], np.arange(PLANE_CHECK) < n)
    return float(np.sum(np.asarray(ok))) / n


def _set_planes_aside(points, valid, sample, normals, has_normal, ranges=None, image=False):
    """``valid`` and the sample's ``has_normal`` without the measurements on
    large planes (:func:`torusfit._fit._planes.plane_pixels`)."""
    on_plane, _ = plane_pixels(points, valid, sample, normals, has_normal, ranges=ranges, image=image)
    if not on_plane.any():
        return valid, has_normal
    keep = ~on_plane
    return valid & keep, np.asarray(has_normal) & keep.reshape(-1)[sample]


# A return is a speckle where it lies off the straight line through each
# complete pair of its opposite neighbours (along the row, the column and
# both diagonals) by more than SPECKLE_SIGMAS times the noise of that
# distance, or where it has no complete pair: an isolated wrong depth, a
# flying pixel beyond a silhouette. On full pipe elbows (Kinect noise,
# flying pixels, 10-30% outliers) the flying pixels behind the silhouette
# drew the fit to a tube up to 13% too wide (5 of 120 fresh scans failed on
# r1; 2 with them left out: fit(remove_speckles=True)). The pairs keep a
# line of returns one pixel wide (the pair along it) and steep surfaces (a
# pair's midpoint follows the slope). If fewer than SPECKLE_KEEP of an
# image's returns would stay (sparse returns), only those off every
# complete pair go.
SPECKLE_SIGMAS = 6.0
SPECKLE_KEEP = 0.25
_PAIRS = ((0, 1), (1, 0), (1, 1), (1, -1))  # (row, column) steps


def speckles(depth, valid) -> np.ndarray:
    """Which of the ``valid`` returns of images ``depth`` (``(..., H, W)``)
    are speckles (see :data:`SPECKLE_SIGMAS`), with the noise of each image
    that :func:`depth_noise` gives over its returns; none of an image whose
    noise cannot be told."""
    z = np.where(valid, depth, np.nan).astype(np.float64)
    v = np.asarray(valid, bool)
    out = np.zeros(v.shape, bool)
    images, masks, flags = (x.reshape((-1,) + v.shape[-2:]) for x in (z, v, out))
    for img, ok, flag in zip(images, masks, flags):
        rows, cols = np.nonzero(ok)
        if rows.size == 0:
            continue
        box = (slice(rows.min(), rows.max() + 1), slice(cols.min(), cols.max() + 1))
        zp = np.pad(img[box], 1, constant_values=np.nan)
        H, W = zp.shape[0] - 2, zp.shape[1] - 2
        mid = zp[1:-1, 1:-1]
        # z - (z_before + z_after) / 2 = -d2 / 2: spread sqrt(6) / 2 sigma.
        off = np.stack([mid - 0.5 * (zp[1 - dr : 1 - dr + H, 1 - dc : 1 - dc + W]
                                     + zp[1 + dr : 1 + dr + H, 1 + dc : 1 + dc + W]) for dr, dc in _PAIRS])
        complete = np.isfinite(off)
        # The row and column pairs are depth_noise's triples.
        noise = robust_noise_scale(2 * off[:2][complete[:2]])
        if not np.isfinite(noise):
            continue
        on_line = complete & (np.abs(np.where(complete, off, 0)) <= SPECKLE_SIGMAS * 0.5 * math.sqrt(6) * noise)
        here = ok[box]
        off_line = here & complete.any(0) & ~on_line.any(0)
        unchecked = here & ~complete.any(0)
        bad = off_line | unchecked
        if np.sum(here & ~bad) < SPECKLE_KEEP * np.sum(here):
            bad = off_line
        flag[box] = bad
    return out


# Pixels of an image at which the automatic start and the plane finder get
# normals (all of them in smaller images): a sample costs a fraction of the
# whole image (0.5 s at 640x480). 2048 of them fit 160x120 scans in half the
# time of 8192 (median 60-67 against 100-136 ms over 56 scans of the depth
# families, alternating on the same scans), with the same successes: the
# start only has to land in the solver's basin.
N_NORMALS = 2048


def _pixel_sample(valid: np.ndarray, size: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``size`` flat indices of ``valid`` pixels, and which entries are a
    pixel's first: distinct while there are that many, else all of them and
    random repeats that pad the sample to its fixed size (a fixed size is one
    compiled program; the repeats are to be left out of what the sample feeds)."""
    idx = np.flatnonzero(valid)
    rng = np.random.default_rng(seed)
    if idx.size >= size:
        return np.sort(rng.choice(idx, size, replace=False)), np.ones(size, bool)
    return np.concatenate([idx, rng.choice(idx, size - idx.size)]), np.arange(size) < idx.size


def _image_sample(o, d, depth_nan, points, valid):
    """Normals at a sample of ``N_NORMALS`` of one image's ``valid`` pixels
    (all of them in smaller images; :func:`_pixel_sample`), from image
    neighbours: ``(sample, points, normals, has_normal)``, the points NaN
    at the sample's repeats."""
    sample, first = _pixel_sample(valid, min(N_NORMALS, valid.size))
    rows, cols = np.divmod(sample, depth_nan.shape[1])
    _, normals, nvalid = _normals_at_pixels(o, d, depth_nan, rows, cols)
    # Each pixel once: the repeats padding a small scan's sample are left
    # out (a few hundred normals seen a dozen times each made the start
    # fail on small scans).
    nvalid = np.asarray(nvalid) & first
    sampled = np.where(first[:, None], points.reshape(-1, 3)[sample], np.nan)
    return sample, sampled, np.asarray(normals), nvalid


# Where the planes set aside took more than half of the sample's normals
# (a board filling most of the image, a small torus beside it), the sample
# is drawn again from the measurements that remain: a torus of 1,079 pixels
# beside a board of 10,720 kept 153 of 2,048 normals, and the start failed.
RESAMPLE = 0.5


def _undersampled(has_normal, valid) -> bool:
    """Whether the sample keeps normals at fewer than :data:`RESAMPLE` of
    the measurements in ``valid`` it could hold (at most ``N_NORMALS``)."""
    return int(np.sum(has_normal)) < RESAMPLE * min(N_NORMALS, int(np.sum(valid)))


def _cloud_sample(points, valid, normals=None):
    """A sample of ``N_NORMALS`` of a point cloud's valid points (all of
    them in smaller clouds; :func:`_pixel_sample`) with their normals:
    ``(sample, points, normals, has_normal)``, the points NaN at the
    sample's repeats. ``normals`` given, or else from the points' nearest
    neighbours among the whole cloud (:func:`normals_from_points`)."""
    sample, first = _pixel_sample(valid, min(N_NORMALS, valid.size))
    if normals is None:
        nrm, has_normal = normals_from_points(points, at=sample)
    else:
        nrm = normals[sample]
        has_normal = _finite3(nrm)
    sampled = np.where(first[:, None], points[sample], np.nan).astype(points.dtype)
    return sample, sampled, nrm.astype(points.dtype), np.asarray(has_normal) & first


# (With XLA's fusion emitters, unlike the start: the older emitter
# (FEW_LOOPS) compiled this program in 1.50-1.57 s against 1.66 s, but it
# ran 1.28x as long, 3.0 against 2.35 ms at 2,048 pixels.)
_normals_at_pixels = stored_jit("normals_at_pixels", ("radius", "n_irls", "orient"))(normals_at_pixels)


def _bucket(n: int) -> int:
    """The padded number of measurements the core is compiled for, so that
    scans of similar sizes share one compilation: up to 8,192 the powers of
    two and three quarters of them from 512 (512, 768, 1024, 1536, ...,
    6144, 8192), so padding wastes at most a third of the work rather than
    half; above that the intersector's classes
    (:func:`torusfit._intersect._bucket`: a multiple of a quarter of the
    power of two below, 20480 for 19200 rays). A solver step costs about
    its padded size: fits of scans of 1,025-1,536, 2,049-3,072 and
    4,097-6,144 returns took 0.86, 0.88 and 0.86 times as long as on the
    next power of two, those of at most 768 returns 0.82 times as long as
    on 1,024 (20 benchmark scans each, alternated: the same steps and
    fits)."""
    if n > 8192:
        return _ray_bucket(n)
    power = max(512, 1 << (n - 1).bit_length())
    return 3 * power // 4 if power > 512 and 4 * n <= 3 * power else power


def _prepare_core(data, valid, key, loss_scale, devices, noise=math.nan, **static):
    """Start making :func:`fit_core`'s program for these measurements (as
    :func:`_run_core` will call it, from any full start) in a thread of its
    own, so that its compilation overlaps the start's: a new process with an
    empty program store then waits for the longer of the two, not for their
    sum (a 640x480 elbow: 27.7-28.3 s against 29.6-30.2 s; XLA's compiler
    already keeps about 1.3 of two cores busy). Only on one device with the
    program store on (else the call compiles it as before). ``noise`` is
    taken for :func:`_run_core`'s signature; only its dtype (the depth's)
    matters here."""
    if ray_mesh(devices) is not None:
        return None
    m = _bucket(int(np.count_nonzero(valid)))
    specs = tuple(jax.ShapeDtypeStruct((m,) + np.shape(x)[1:], np.asarray(x).dtype) for x in data)
    return fit_core.ready(specs, jax.ShapeDtypeStruct((m,), np.dtype(bool)), _any_start(np.dtype(data[2].dtype)),
                          key, loss_scale, jax.ShapeDtypeStruct((), np.dtype(data[2].dtype)), background=True, **static)


@functools.cache
def _any_start(dtype) -> Torus:
    """A full torus of ``dtype`` as the fit's starts are (only its structure,
    shapes and dtypes matter to :func:`_prepare_core`); made once, not in
    every warm fit."""
    return jax.tree.map(lambda x: jnp.asarray(x, dtype), Torus(np.zeros(3), np.array([0.0, 0.0, 1.0]), 1.0, 0.25, 0.25))


def _run_core(data, valid, start, key, loss_scale, devices, noise=math.nan, **static) -> FitResult:
    """:func:`fit_core` on the valid measurements only, gathered and padded
    to :func:`_bucket` (padding masked out) and split over ``devices``' mesh;
    the inliers come back in the input's (flat) shape. ``noise`` is
    fit_core's (NaN: none known, as for flat rays and points)."""
    valid = np.asarray(valid)
    idx = np.flatnonzero(valid)
    mesh = ray_mesh(devices)
    m = padded_size(_bucket(idx.size), mesh)
    take = np.concatenate([idx, np.full(m - idx.size, idx[-1])])
    data = tuple(shard_rays(np.asarray(x)[take], mesh) for x in data)
    mask = shard_rays(np.arange(m) < idx.size, mesh)
    result = fit_core(data, mask, start, key, loss_scale, jnp.asarray(noise, data[-1].dtype), **static)
    inliers = np.zeros(valid.shape, bool)
    inliers[idx] = np.asarray(result.inliers)[: idx.size]
    return eqx.tree_at(lambda r: r.inliers, result, jnp.asarray(inliers))


# Below this fraction of the ring seen (36 sectors of 10 degrees around the
# fitted axis holding inliers: a pipe-elbow segment, a partial view), the fit
# is repeated from more starts (see _other_basins).
ARC_RETRY = 0.5
ARC_SECTORS = 36
# ... unless the first fit pins R down to better than this (its standard
# error over R): on a large scan of an arc the extra fits cost their time and
# changed nothing.
ARC_RETRY_STDERR = 2e-3
# The other starts' major radii, as multiples of the first fit's: the data's
# arc is kept, so the centre moves along the arc's mid-radius. (1.0 refits
# from the first fit itself, with its noise scale and inliers: on small
# scans of short arcs that alone lowered the cost.)
ARC_RADII = (0.8, 1.0, 1.25)
# Two fits whose robust costs differ by less than the 99% point of
# chi-square with as many degrees of freedom as parameters both explain the
# data (a likelihood-ratio test at 1%); if they are more than AMBIGUOUS_SIGMAS
# of the best fit's standard errors apart, the best fit is flagged ambiguous.
AMBIGUOUS_CHI2 = {7: 18.48, 8: 20.09}
AMBIGUOUS_SIGMAS = 3.0


def _arc(torus: Torus, points):
    """The fraction of ``ARC_SECTORS`` sectors around the axis that hold a
    point, and the unit radial direction (perpendicular to the axis) towards
    the points' mean bearing (zeros where their mean resultant length is
    below 0.1: they surround the axis)."""
    A = np.asarray(torus.axis, np.float64)
    rel = np.asarray(points, np.float64) - np.asarray(torus.center, np.float64)
    rel = rel - np.outer(rel @ A, A)
    rad = np.linalg.norm(rel, axis=-1)
    rel = rel[rad > 0] / rad[rad > 0, None]
    if rel.shape[0] == 0:
        return 1.0, np.zeros(3)
    e1 = np.cross(A, [1.0, 0, 0] if abs(A[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(A, e1)
    sector = np.floor((np.arctan2(rel @ e2, rel @ e1) + np.pi) / (2 * np.pi) * ARC_SECTORS).astype(int)
    coverage = np.unique(np.clip(sector, 0, ARC_SECTORS - 1)).size / ARC_SECTORS
    mean = rel.mean(0)
    norm = np.linalg.norm(mean)
    return coverage, (mean / norm if norm > 0.1 else np.zeros(3))


def _robust_cost(result: FitResult, scale: float, n_valid: int) -> float:
    """A truncated-quadratic (MSAC) cost of a fit at a common noise
    ``scale``: its inliers' squared residuals in units of ``scale``, and
    ``REJECT**2`` for each other valid measurement (from the fit's own rms and
    inlier count, so without evaluating the residuals again)."""
    n_in = int(np.sum(np.asarray(result.inliers)))
    return n_in * (float(result.rms) / scale) ** 2 + (n_valid - n_in) * REJECT**2


def _stderr_distance(a: FitResult, b: FitResult) -> float:
    """The largest difference between the parameters of ``b`` and ``a`` in
    ``a``'s standard errors: the centre's components, ``R``, ``r1`` (``r2``)
    and the angle between the axes over the two axis angles' combined error."""
    se = np.asarray(a.stderr, np.float64)
    ta, tb = a.torus, b.torus
    Aa, Ab = (np.asarray(t.axis, np.float64) / np.linalg.norm(np.asarray(t.axis, np.float64)) for t in (ta, tb))
    angle = math.acos(min(abs(float(Aa @ Ab)), 1.0))
    radii = ("R", "r1", "r2") if a.model == "elliptical" else ("R", "r1")
    diffs = np.array([*(np.asarray(tb.center, np.float64) - np.asarray(ta.center, np.float64)), angle,
                      *(float(getattr(tb, k)) - float(getattr(ta, k)) for k in radii)])
    scales = np.array([*se[:3], math.hypot(se[3], se[4]), *se[5:]])
    with np.errstate(divide="ignore", invalid="ignore"):  # a zero error: inf; NaN: never ambiguous
        return float(np.max(np.abs(diffs / scales)))


# On a short arc a fat torus seen near its hole mimics a thin tube: its
# ring curves like the tube's section (radius R - r1 there) and its section
# like the tube's bend, so with the axis some 80 degrees off it fits the
# patch nearly as well. With speckles left out, fits of pipe-elbow segments
# 3 to 6 times too fat (r1 / R 0.81-0.87; pipe elbows have 0.2-0.5) passed
# at 1.6 times the noise, and fresh starts found the same. Where a fit has
# FAT_RATIO R < r1 < R and its inliers lie to one side of its axis, it is
# repeated from the thin torus with the two curvatures swapped
# (:func:`_swapped`), and the one of least robust cost kept.
FAT_RATIO = 0.6


def _swapped(torus: Torus, u) -> Torus:
    """The thin torus whose inner side curves as a fat ``torus`` does about
    its hole towards the unit radial direction ``u``, the two curvatures
    swapped: its spine is the fat section's circle there, widened by the
    hole (centre ``C + R u``, axis ``A x u``, radius ``R``), and its tube
    radius the hole's, ``R - r1`` (the fat ring's radius of curvature at its
    inner equator)."""
    C, A = (np.asarray(x, np.float64) for x in (torus.center, torus.axis))
    axis = np.cross(A / np.linalg.norm(A), u)
    R, r = float(torus.R), float(torus.R) - float(torus.r1)
    return Torus(C + R * u, axis / np.linalg.norm(axis), R, r, r)


def _other_basins(result: FitResult, points, valid, run, swapped=False) -> FitResult:
    """On a short arc of the ring the robust cost has several minima along
    the ring's curvature (``R`` against the centre's distance from the arc).
    Where the inliers cover less than ``ARC_RETRY`` of the ring and the
    standard error of ``R`` exceeds ``ARC_RETRY_STDERR`` of it, refit from
    the arc-preserving starts with ``R`` scaled by ``ARC_RADII`` and keep the
    fit of least :func:`_robust_cost` (at the smallest of their noise
    scales) among the first and the converged ones. If another of them
    explains the data about as well (:data:`AMBIGUOUS_CHI2`) but lies far
    from it (:data:`AMBIGUOUS_SIGMAS`), the kept fit is flagged
    ``FLAG_AMBIGUOUS`` and does not count as converged: its standard errors
    describe one minimum, not the data's ambiguity. Before that, a fit
    with ``FAT_RATIO R < r1 < R`` gives way to the fit from its
    :func:`_swapped` start where that one converges at a lower robust cost
    (``swapped``: ``result`` came from such a start). ``run(start)`` fits
    from a start; ``points`` are the measurements' 3-D points and ``valid``
    which of them were fitted (flat)."""
    torus = result.torus
    inl = np.asarray(result.inliers).reshape(-1)
    if not bool(np.all(np.isfinite(np.asarray(torus.center)))) or inl.sum() < MIN_VALID:
        return result
    dtype = np.asarray(torus.R).dtype
    if not swapped and FAT_RATIO * float(torus.R) < float(torus.r1) < float(torus.R):
        # (Not only on short arcs: the patch about a fat torus's narrow hole
        # spans most of the sectors around its axis.)
        _, u = _arc(torus, points[inl])
        if np.any(u):
            thin = run(jax.tree.map(lambda x: jnp.asarray(x, dtype), _swapped(torus, u)))
            scale = min(float(result.scale), float(thin.scale))
            n_valid = int(np.sum(valid))
            if (bool(thin.converged) and np.isfinite(scale) and scale > 0
                    and _robust_cost(thin, scale, n_valid) < _robust_cost(result, scale, n_valid)):
                return _other_basins(thin, points, valid, run, swapped=True)
    se_R = float(result.stderr[result.names.index("R")])
    if not se_R > ARC_RETRY_STDERR * float(torus.R):  # (a NaN error: no retry either)
        return result
    coverage, u = _arc(torus, points[inl])
    if coverage >= ARC_RETRY or not np.any(u):
        return result
    C, R = np.asarray(torus.center, np.float64), float(torus.R)
    spine = C + R * u
    starts = [Torus(spine - f * R * u, torus.axis, f * R, torus.r1, torus.r2) for f in ARC_RADII]
    # (Independent fits: from one thread per core at once.)
    candidates = [result, *map_in_threads(run, [jax.tree.map(lambda x: jnp.asarray(x, dtype), s) for s in starts])]
    candidates = [c for c in candidates if c is result or bool(c.converged)]
    scale = min(float(c.scale) for c in candidates)
    if not (np.isfinite(scale) and scale > 0):
        return result
    n_valid = int(np.sum(valid))
    costs = [_robust_cost(c, scale, n_valid) for c in candidates]
    i = int(np.argmin(costs))
    best, limit = candidates[i], costs[i] + AMBIGUOUS_CHI2[len(result.names)]
    if any(k <= limit and _stderr_distance(best, c) > AMBIGUOUS_SIGMAS for c, k in zip(candidates, costs)):
        best = eqx.tree_at(lambda r: (r.flags, r.converged), best,
                           (jnp.asarray(np.asarray(best.flags) | FLAG_AMBIGUOUS), jnp.asarray(False)))
    return best


# A fit of at most THIN_REFIT_MAX measurements (a small or distant scan) is
# repeated from its own end with the tube THIN_REFIT times as thick. Over so
# few returns the robust float32 loss is rough at the scale of the standard
# errors, and fits of two fresh-seed full pipe elbows (552 and 718 returns,
# Kinect noise) ended with the tube 10.8% and 2.4% too fat, 156 and 78 above
# the robust cost of the truth's minimum, which the refit from the thinner
# tube reaches (a refit from the end itself stays there).
THIN_REFIT_MAX = 1000
THIN_REFIT = 0.9


def _thinner_refit(result: FitResult, valid, run) -> FitResult:
    """``result``, or the fit from its torus with both tube radii scaled by
    :data:`THIN_REFIT` where ``valid`` (flat: the fitted measurements) holds
    at most :data:`THIN_REFIT_MAX` and that fit is :func:`_clearly_better`.
    ``run(start)`` fits from a start."""
    torus = result.torus
    n_valid = int(np.sum(valid))
    if n_valid > THIN_REFIT_MAX or not all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(torus)):
        return result
    start = Torus(torus.center, torus.axis, torus.R, THIN_REFIT * torus.r1, THIN_REFIT * torus.r2)
    refit = run(jax.tree.map(lambda x: jnp.asarray(x, np.asarray(torus.R).dtype), start))
    return refit if _clearly_better(refit, result, n_valid) else result


def _clearly_better(new: FitResult, old: FitResult, n_valid: int) -> bool:
    """Whether ``new`` converged at a :func:`_robust_cost` (at the smaller of
    the two noise scales, over ``n_valid`` measurements) lower than ``old``'s
    by more than :data:`AMBIGUOUS_CHI2`: a likelihood-ratio test at 1%, so that
    a refit does not move a fit among minima that explain the data equally
    well."""
    scale = min(float(old.scale), float(new.scale))
    if not (bool(new.converged) and np.isfinite(scale) and scale > 0):
        return False
    gain = _robust_cost(old, scale, n_valid) - _robust_cost(new, scale, n_valid)
    return gain > AMBIGUOUS_CHI2[len(old.names)]


# A fit whose residual scale exceeds this many times the depth noise seen
# between neighbouring inlier pixels does not explain the data.
MISMATCH_RATIO = 3.0


# depth_noise's robust scale: it starts from the NOISE_QUANTILE quantile of
# the second differences' magnitudes and then takes the MAD of those within
# NOISE_CUT of its estimate (but never fewer than the NOISE_FLOOR smallest),
# until it settles. A MAD of all of them is the outliers' spread once most
# triples hold one: with 30% of the returns at a wrong depth only a third
# of the triples are clean (0.7 ** 3), and a wrong fit to a pipe elbow's
# segment, which took nearly all returns as inliers, saw a "noise" of
# 0.09 m where it is 0.0024 m, so its residual scale of 0.07 m passed for
# one that explains the data. (The floor: quantised depths put a tenth of
# the second differences at exactly zero, and without it the window
# closed in on them.)
NOISE_QUANTILE = 0.1
NOISE_FLOOR = 0.2
NOISE_CUT = 3.5
NOISE_MIN_TRIPLES = 30
NOISE_MAX_TRIPLES = 16384


def second_differences(depth, mask) -> np.ndarray:
    """``|z[i-1] - 2 z[i] + z[i+1]|`` along the rows and the columns of images
    ``depth`` (``(..., H, W)``), over the triples of ``mask``ed pixels whose
    depths are finite (float64; empty for flat rays, which have no images)."""
    m = np.asarray(mask, bool)
    z = np.asarray(depth)
    if z.ndim < 2:
        return np.zeros(0)
    parts = []
    for axis in (-1, -2):
        a, b = np.moveaxis(z, axis, -1), np.moveaxis(m, axis, -1)
        # Only the triples of masked pixels (a sixth of a 640x480 elbow scan's).
        ok = b[..., :-2] & b[..., 1:-1] & b[..., 2:]
        lo, mid, hi = (a[..., k : a.shape[-1] - 2 + k][ok].astype(np.float64) for k in range(3))
        d2 = lo - 2 * mid + hi
        parts.append(np.abs(d2[np.isfinite(d2)]))
    return np.concatenate(parts)


def robust_noise_scale(d2) -> float:
    """The standard deviation ``sigma`` of the Gaussian noise behind second
    differences ``d2`` (each ``N(0, 6 sigma^2)``) among outliers spread far
    wider: from the :data:`NOISE_QUANTILE` quantile of ``|d2|``, then the MAD
    of the ``|d2|`` within :data:`NOISE_CUT` estimates (or the
    :data:`NOISE_FLOOR` smallest, if more), until it changes by under 0.1%.
    On clean data that is the MAD; it holds while the clean values
    outnumber the outliers' near zero. ``nan`` with fewer than
    :data:`NOISE_MIN_TRIPLES` values or a zero estimate."""
    a = np.abs(np.asarray(d2, np.float64))
    if a.size < NOISE_MIN_TRIPLES:
        return math.nan
    # An evenly strided subset of a large image's: 1.0 against 5.4 ms on
    # 90k values (a 640x480 elbow's), the scale within 1%.
    # Sorted once: each step's median of the values below a cut is then
    # read off the sorted prefix (as np.median of them would give it).
    a = np.sort(a[:: -(-a.size // NOISE_MAX_TRIPLES)])
    unit = math.sqrt(6)  # the spread of z[i-1] - 2 z[i] + z[i+1] over sigma
    floor = float(np.quantile(a, NOISE_FLOOR))
    # |N(0, 1)|'s NOISE_QUANTILE quantile is Phi^-1((1 + q) / 2).
    s = float(np.quantile(a, NOISE_QUANTILE)) / (unit * NormalDist().inv_cdf(0.5 + NOISE_QUANTILE / 2))
    for _ in range(100):
        last = s
        m = int(np.searchsorted(a, max(NOISE_CUT * unit * s, floor), side="right"))
        median = a[m // 2] if m % 2 else (a[m // 2 - 1] + a[m // 2]) / 2
        s = 1.4826 * float(median) / unit
        if abs(s - last) <= 1e-3 * last:
            break
    return s if s > 0 else math.nan


def depth_noise(depth, mask) -> float:
    """The depth noise of images, independent of any model: the
    :func:`robust_noise_scale` of the :func:`second_differences` over triples
    of ``mask``ed pixels. A smooth surface adds its curvature at the pixel
    scale, so this errs high. ``nan`` with fewer than 30 triples."""
    return robust_noise_scale(second_differences(depth, mask))


def _mismatched(result: FitResult, depth) -> bool:
    """Whether the fit's residual scale exceeds :data:`MISMATCH_RATIO` times
    the depth noise between neighbouring inlier pixels of the images ``depth``."""
    noise = depth_noise(depth, np.asarray(result.inliers).reshape(depth.shape))
    return bool(np.isfinite(noise) and float(result.scale) > MISMATCH_RATIO * noise)


# Fresh automatic starts (new keys) tried after a fit from the first start
# that does not explain the data (:func:`_mismatched`): its start drew no
# hypothesis near the torus. On small tori which draw does is luck: a fat
# torus of 1,079 pixels seen from one side gave, with one key, only tori
# some 20 times too large that fit the patch within 1% of its size, and
# three of four other keys found it; a thin one of 285 pixels beside a
# board, one key in six.
MISMATCH_RESTARTS = 6


def _restarts(result: FitResult, degenerate, depth, valid, run, samples, model, key):
    """``(result, degenerate, mismatched)``, or those of the first fit from up to
    :data:`MISMATCH_RESTARTS` fresh starts that explains the data where
    ``result`` does not; failing that, the fit of least :func:`_robust_cost`
    among them all. ``samples`` are :func:`initial_guess`'s points, normals
    and mask: the start's, and the sample drawn before the planes were set
    aside where the start's was drawn again after (:data:`RESAMPLE`); the
    restarts take them in turn, the other one first. ``run(start)`` fits
    from a start."""
    if not _mismatched(result, depth):
        return result, degenerate, False
    dtype = np.asarray(result.torus.R).dtype
    tried = [(result, degenerate, True)]
    for i, k in enumerate(jax.random.split(key, MISMATCH_RESTARTS)):
        guess, info = initial_guess(*samples[(i + 1) % len(samples)], model=model, key=k)
        fitted = run(jax.tree.map(lambda x: jnp.asarray(x, dtype), guess))
        tried.append((fitted, bool(info.degenerate), _mismatched(fitted, depth)))
        if not tried[-1][2]:
            return tried[-1]
    scale = min(float(r.scale) for r, _, _ in tried)
    if not (np.isfinite(scale) and scale > 0):
        return tried[0]
    n_valid = int(np.sum(valid))
    return min(tried, key=lambda rdm: _robust_cost(rdm[0], scale, n_valid))


def _refit_with_plane(result: FitResult, degenerate, sample, valid, run, model, key):
    """The fit repeated on ``valid`` (flat: the measurements with the plane's)
    from ``result``'s end, as ``(result, degenerate)``; with ``sample``
    (:func:`initial_guess`'s points, normals and mask on all the returns;
    ``None`` after a given start) also from a fresh automatic start, the two
    fits from one thread per core at once, the fresh one kept where it is
    :func:`_clearly_better` (see :data:`PLANE_EXPLAINED`). ``run(start)``
    fits from a start."""
    if sample is None:
        return run(result.torus), degenerate
    guess, info = initial_guess(*sample, model=model, key=key)
    dtype = np.asarray(result.torus.R).dtype
    refit, fresh = map_in_threads(run, [result.torus, jax.tree.map(lambda x: jnp.asarray(x, dtype), guess)])
    if _clearly_better(fresh, refit, int(np.sum(valid))):
        return fresh, bool(info.degenerate)
    return refit, degenerate


# A degenerate start's verdict (a plane, sphere or cylinder fits the sample
# about as well as the start's torus) is withdrawn where the fit itself
# explains the data and its noise scale is below the simpler shapes' robust
# residual by this factor: the data are then no such shape, only the start
# was poor. (Tall sections, r2 / r1 above 2, gave degenerate starts from
# every key until the start polished ellipses too (stop 48), sections of
# r1 / R 0.99 with residuals of a quarter of R, yet fits within 0.02% of
# the truth, their noise a fifth of the simpler shapes', flagged all the
# same.) A fitted plane, sphere or cylinder has the
# noise of the simpler shape that fits it, so keeps the verdict. Images only
# (flat rays have no mismatch test).
SIMPLER_LIFT = 3.0


def _finish(result: FitResult, degenerate, start_time, shape, depth=None, mismatch=None,
            simpler=None, section=None) -> FitResult:
    """The result with the start's, the mismatch check's and the section
    test's verdicts folded in; ``mismatch`` is :func:`_mismatched` of this
    result against the images ``depth`` where already known (``None``:
    checked here); ``simpler`` is the simpler shapes' robust residual on the
    start's sample (see :data:`SIMPLER_LIFT`; ``None``: the start's verdict
    stands); ``section``, ``(points, directions)`` (flat; the directions
    ``None`` for distances), is what a converged circular fit's
    :func:`section_test` reads (``None``: no test)."""
    jax.block_until_ready(result)  # ``seconds`` is the wall time of the finished fit
    if mismatch is None:
        mismatch = depth is not None and _mismatched(result, depth)
    scale = float(result.scale)
    if (degenerate and simpler is not None and bool(result.converged) and not mismatch
            and np.isfinite(scale) and scale > 0 and simpler > SIMPLER_LIFT * scale):
        degenerate = False
    flags = np.asarray(result.flags) | (FLAG_DEGENERATE_START if degenerate else 0) | (FLAG_MISMATCH if mismatch else 0)
    converged = bool(result.converged) and not degenerate and not mismatch
    detail = ""
    if section is not None and converged and result.model == "circular":
        points, directions = section
        z, ratio = section_test(result.torus, points, np.asarray(result.inliers).reshape(-1), scale, directions)
        if abs(z) > SECTION_Z:
            flags, converged = flags | FLAG_NOT_CIRCULAR, False
            detail = f" (one step of the elliptical model gives r2/r1 = {ratio:.3g}, {abs(z):.0f} standard errors from 1)"
    result = eqx.tree_at(
        lambda r: (r.flags, r.converged, r.seconds, r.inliers),
        result,
        (
            jnp.asarray(flags),
            jnp.asarray(converged),
            jnp.asarray(time.perf_counter() - start_time, result.seconds.dtype),
            jnp.asarray(np.asarray(result.inliers).reshape(shape)),
        ),
    )
    if not converged:
        warnings.warn(f"torusfit fit did not converge: {result.message}{detail}", FitWarning, stacklevel=3)
    return result


@blas_in_caller
def fit(
    origins,
    directions,
    depth,
    *,
    model: str = "circular",
    init: Torus | None = None,
    loss: str = "cauchy",
    loss_scale: float | None = None,
    solver: str = "levenberg-marquardt",
    backend: str = "optimistix",
    max_steps: int = 100,
    key=None,
    devices=None,
    remove_planes: bool = True,
    remove_speckles: bool = False,
) -> FitResult:
    """Fit a torus to depth measurements along rays.

    Arguments:
        origins, directions: ray origins and directions, as ``Camera.rays()``
            gives them (``o + depth * d`` is the measured point). Shapes
            ``(H, W, 3)`` (one image: normals for the automatic start come
            from image neighbours), ``(V, H, W, 3)`` (V views of the same
            torus) or ``(N, 3)`` (flat: normals from nearest neighbours);
            they broadcast against ``depth[..., None]``.
        depth: ``(H, W)``, ``(V, H, W)`` or ``(N,)``; NaN (or <= 0) where the
            sensor gave no return.
        model: ``"circular"`` (7 parameters) or ``"elliptical"`` (8: ``r1``
            radial, ``r2`` axial).
        init: a starting :class:`Torus`; ``None`` finds one automatically
            (and, where the fit's inliers cover less than half of the ring
            and leave ``R`` uncertain by more than 0.2%, refits from three
            more starts along the ring's curvature and keeps the best; if
            another of them fits about as well but far from it, the result
            is flagged ambiguous and ``converged`` is False:
            :data:`ARC_RETRY`). For images, a fit from the automatic start
            whose residuals are several times the depth noise between
            neighbouring pixels is repeated from up to
            :data:`MISMATCH_RESTARTS` fresh starts. A fit of at most
            :data:`THIN_REFIT_MAX` measurements is repeated once from a
            thinner tube and the repeat kept where its robust cost is
            clearly lower (:func:`_thinner_refit`).
        loss: ``"cauchy"`` (default), ``"huber"`` or ``"linear"``. Cauchy's
            loss is redescending: it ignores gross outliers (returns from
            behind, flying pixels, the rays past the end of a pipe-elbow
            segment) where Huber's still pulls at them with a constant
            force; both are 95% efficient for Gaussian noise.
        loss_scale: where the loss turns robust, in depth units (a positive
            number), kept as given; ``None`` estimates it from the residuals
            (MAD) and ends with the polish (a refit of the residuals within 5
            robust sigmas at a scale of 5 of them: see docs/fitting.md).
        solver: ``"levenberg-marquardt"``, ``"dogleg"`` or ``"gauss-newton"``
            (optimistix).
        backend: ``"optimistix"`` or ``"jaxopt"`` (Levenberg-Marquardt only;
            jaxopt is unmaintained).
        max_steps: solver steps per stage.
        key: a ``jax.random`` key or an int seed (subsamples of the start and
            of the coarse stage); default ``jax.random.key(0)``: results are
            reproducible.
        devices: the devices the rays are split over for the least-squares
            stages (a 1-D ``jax.sharding`` mesh; default ``jax.devices()``,
            see :mod:`torusfit._sharding`); results equal the single-device
            run up to the order of floating-point sums.
        remove_planes: set aside the returns of large planes (a table, a
            wall, an occluding board: at least 40% of the returns, with at
            least 100 other pixels beside them; see
            :mod:`torusfit._fit._planes`) before the start and the fit; their
            ``inliers`` are False. A torus alone is never taken for a plane.
        remove_speckles: leave out of the fits the returns of images
            (``(H, W)`` or ``(V, H, W)`` depth) that lie off the surface
            through their neighbours (:func:`speckles`: isolated wrong
            depths, flying pixels at a silhouette); their ``inliers`` are
            False. Off by default: it also drops returns at the silhouette,
            which carry the tube radius (on clean scans the errors grew to
            1.5-2.2 times the Cramer-Rao bound), but with flying pixels it
            keeps them from widening the tube.

    Returns:
        A :class:`FitResult`, in the units of the input. If the fit does not
        converge (``result.converged`` False, with the reason in
        ``result.message``) a :class:`FitWarning` is issued too; that
        includes a circular fit whose residuals show an elliptical section
        (:func:`torusfit._fit._section.section_test`).

    Raises:
        ValueError: bad options, mismatched shapes, all-NaN depth or fewer
            than 50 valid values (checked before any tracing).
    """
    start_time = time.perf_counter()
    _check_options(model, loss, solver, backend, max_steps, remove_planes, remove_speckles, loss_scale)
    ray_mesh(devices)  # (a bad ``devices`` fails here, before any tracing)
    o, d, depth = _rays(origins, directions, depth)
    valid = _valid(o, d, depth)
    # The start and the plane finder see every return; the fits leave out
    # the speckles (without those of a small torus, the start failed).
    speckle = speckles(depth, valid) if remove_speckles and depth.ndim >= 2 else None

    def fitted(valid):
        """The returns the least-squares stages fit: ``valid`` without the
        speckles (all of ``valid`` where too few would remain)."""
        if speckle is None:
            return valid
        kept = valid & ~speckle
        return kept if kept.sum() >= MIN_VALID else valid

    key = _key(key)
    k_init, k_fit = jax.random.split(key)
    # Normals (for the start and the plane finder) at a sample of the pixels
    # of one image, at all pixels of several views, from neighbours for flat rays.
    # (Every array keeps a size fixed by the input's shape, so a new scan of
    # the same size compiles nothing.)
    points = _points(o, d, depth, valid)
    depth_nan = np.where(valid, depth, np.nan).astype(depth.dtype)
    def draw(valid):
        """A sample of one image's pixels, or of a flat cloud's points, with normals."""
        if depth.ndim == 2:
            return _image_sample(o, d, depth_nan, points, valid)
        sample, sampled, normals, nvalid = _cloud_sample(points, valid)
        return sample, sampled, np.asarray(normals), np.asarray(nvalid)

    if depth.ndim > 2:
        sample = np.arange(valid.size)
        _, normals, nvalid = normals_from_depth(o, d, depth_nan)
        normals, nvalid, sampled = np.asarray(normals).reshape(-1, 3), np.asarray(nvalid).reshape(-1), points.reshape(-1, 3)
    else:
        sample, sampled, normals, nvalid = draw(valid)
    all_valid, first_sample = valid, None
    all_sample = (sampled, normals, nvalid)  # (the sample of all returns)
    if remove_planes:
        ranges = _at_valid(valid, lambda i: depth.reshape(-1)[i] * _norm3(d.reshape(-1, 3)[i]), 0)
        valid, nvalid = _set_planes_aside(points, valid, sample, normals, nvalid, ranges, image=depth.ndim >= 2)
        # (Several views have a normal at every pixel already.)
        if depth.ndim <= 2 and _undersampled(nvalid, valid):
            first_sample = (sampled, normals, nvalid)
            sample, sampled, normals, nvalid = draw(valid)
    flat = (o.reshape(-1, 3), d.reshape(-1, 3), depth.reshape(-1))
    fit_valid = fitted(valid)
    # The depth noise between neighbouring pixels caps the fit's noise scale
    # (fit_core's ``noise``: a start's own error inflates its residuals').
    noise = depth_noise(depth, fit_valid) if depth.ndim >= 2 else math.nan
    run = functools.partial(
        _run_core, flat, fit_valid.reshape(-1), key=k_fit, loss_scale=loss_scale, devices=devices, noise=noise,
        kind="depth", model=model, loss=loss, solver=solver, backend=backend, max_steps=max_steps,
    )
    if init is None:  # the core's program is made while the start is found (where not made yet)
        _prepare_core(*run.args, **run.keywords)
    start, degenerate, simpler = _start(sampled, normals, nvalid, model, k_init, init)
    start = jax.tree.map(lambda x: jnp.asarray(x, depth.dtype), start)
    result = run(start)
    image = depth if depth.ndim >= 2 else None
    if init is None and image is not None:  # an automatic start that does not explain the data: others
        samples = [(sampled, normals, nvalid)] + ([first_sample] if first_sample is not None else [])
        result, degenerate, mismatch = _restarts(result, degenerate, depth, fit_valid, run, samples, model,
                                                 jax.random.fold_in(k_init, 1))
    else:
        mismatch = image is not None and _mismatched(result, image)
    checked = result  # the fit that ``mismatch`` describes
    aside = (all_valid & ~valid).reshape(-1)
    # Only a fit that stands on its own reclaims a plane it explains: a wrong
    # one, bent to the scattered returns beside a board, explained the board
    # and was then fitted to it.
    sound = bool(result.converged) and not degenerate and not mismatch
    if (aside.any() and sound
            and _explained_fraction(result.torus, result.scale, *(x[aside] for x in flat)) > PLANE_EXPLAINED):
        fit_valid = fitted(all_valid)
        run = functools.partial(run.func, flat, fit_valid.reshape(-1), **run.keywords)
        first_steps = result.iterations
        result, degenerate = _refit_with_plane(result, degenerate, all_sample if init is None else None,
                                               fit_valid, run, model, jax.random.fold_in(k_init, 2))
        result = eqx.tree_at(lambda r: r.iterations, result, result.iterations + first_steps)
    if init is None:  # an automatic start: on a short arc, three more; on a small scan, one more
        result = _other_basins(result, points.reshape(-1, 3), fit_valid.reshape(-1), run)
        result = _thinner_refit(result, fit_valid.reshape(-1), run)
    # (The start's verdict can be withdrawn only where the mismatch test can
    # say that the fit explains the data: images.)
    return _finish(result, degenerate, start_time, depth.shape, image, mismatch if result is checked else None,
                   simpler if image is not None else None, (points.reshape(-1, 3), flat[1]))


@blas_in_caller
def fit_points(
    points,
    normals=None,
    *,
    model: str = "circular",
    init: Torus | None = None,
    loss: str = "cauchy",
    loss_scale: float | None = None,
    solver: str = "levenberg-marquardt",
    backend: str = "optimistix",
    max_steps: int = 100,
    key=None,
    devices=None,
    remove_planes: bool = True,
) -> FitResult:
    """Fit a torus to a point cloud (laser scanners) by the geometric
    point-to-surface distance: exact for circular tori, the point-to-ellipse
    distance in the meridian plane for elliptical ones.

    Arguments:
        points: ``(N, 3)``; non-finite rows are ignored.
        normals: ``(N, 3)`` or ``None`` (estimated from nearest neighbours).
        Other arguments as :func:`fit` (``remove_planes`` without the image
            neighbours); ``loss_scale`` is in length units.

    Returns:
        A :class:`FitResult`; the axis sign is the one whose largest
        component is positive (there is no camera to face). A circular fit
        whose distances show an elliptical section is flagged as in
        :func:`fit`.

    Raises:
        ValueError: points not ``(N, 3)``, fewer than 50 finite points,
            ``normals`` of another shape, or (without ``init``) fewer than
            50 finite normals at finite points; bad options.
    """
    start_time = time.perf_counter()
    _check_options(model, loss, solver, backend, max_steps, remove_planes, loss_scale=loss_scale)
    ray_mesh(devices)
    points = _array(points)
    pts = np.asarray(points, np.dtype(float_dtype("fit_points", points)))
    if pts.ndim != 2 or pts.shape[-1] != 3:
        raise ValueError(f"fit_points: points must have shape (N, 3), got {pts.shape}")
    valid = _finite3(pts)
    n = int(np.sum(valid))
    if n < MIN_VALID:
        raise ValueError(f"fit_points: only {n} finite points; at least {MIN_VALID} are needed")
    if normals is not None:
        normals = np.asarray(normals, pts.dtype)
        if normals.shape != pts.shape:
            raise ValueError(f"fit_points: normals of shape {normals.shape} do not match points {pts.shape}")
        n_normals = int(np.sum(valid & _finite3(normals)))
        if init is None and n_normals < MIN_VALID:
            raise ValueError(
                f"fit_points: only {n_normals} of the given normals are finite at finite points; the automatic "
                f"start needs at least {MIN_VALID} (pass normals=None to estimate them, or an init)"
            )
    sample, sampled, nrm, nvalid = _cloud_sample(pts, valid, normals)
    if remove_planes:
        valid, nvalid = _set_planes_aside(pts, np.asarray(valid), sample, nrm, nvalid)
        if _undersampled(nvalid, valid):
            sample, sampled, nrm, nvalid = _cloud_sample(pts, valid, normals)
    key = _key(key)
    k_init, k_fit = jax.random.split(key)
    start, degenerate, _ = _start(sampled, nrm, nvalid, model, k_init, init)
    start = jax.tree.map(lambda x: jnp.asarray(x, pts.dtype), start)
    result = _run_core(
        (np.where(valid[:, None], pts, 0),), valid, start, k_fit, loss_scale, devices,
        kind="points", model=model, loss=loss, solver=solver, backend=backend, max_steps=max_steps,
    )
    return _finish(result, degenerate, start_time, valid.shape, section=(pts, None))


def fit_scan(scan, **kwargs) -> FitResult:
    """Fit a loaded scan (:func:`torusfit.io.load_scan`): its rays and depth,
    z-depth or range as the file says. Keyword arguments as :func:`fit`."""
    if not (hasattr(scan, "rays") and hasattr(scan, "depth")):
        raise TypeError(f"fit_scan: expected a torusfit.io.Scan (from torusfit.io.load_scan), got {type(scan).__name__}")
    o, d = scan.rays()
    return fit(o, d, scan.depth, **kwargs)


@blas_in_caller
def fit_many(origins, directions, depth, **kwargs) -> list[FitResult]:
    """Fit several separate scans (the leading axis of each argument), one
    :class:`FitResult` each, in order, with :func:`fit`'s keyword arguments.
    On a CPU the scans are fitted from one thread per core at once (XLA runs
    one fit's solver loop on one core); each result is the one :func:`fit`
    gives that scan alone, and its ``seconds`` its own wall time. For one
    compiled, vmapped call over many scans use ``jax.vmap`` over
    :func:`torusfit.fit_core` with starts from :func:`torusfit.initial_guess`.

    Raises:
        ValueError: as :func:`fit`, naming the first scan (in order) that
            raised it.
    """
    depth = np.asarray(depth)
    n = depth.shape[0]
    o = np.broadcast_to(np.asarray(origins), depth.shape + (3,))
    d = np.broadcast_to(np.asarray(directions), depth.shape + (3,))

    def one(i):
        try:
            return fit(o[i], d[i], depth[i], **kwargs)
        except ValueError as err:
            raise ValueError(f"fit_many: scan {i}: {err}") from err

    return map_in_threads(one, range(n))
