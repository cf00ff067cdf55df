"""Fitting benchmark (issue 4): success, accuracy against the Cramer-Rao bound
and a truth-started fit, and speed, on synthetic scan families, with scipy and
CGAL measured on the same scans in the same run.

Run: ``python benchmarks/bench_fit.py [--n 25] [--quick] [--only NAME] [--no-peers]``
(a thin entry point over this module; ``torusfit bench fit ...`` calls
:func:`main`). Markdown tables are printed row by row.

Families (160 x 120 scans, seeds ``0 .. n-1`` past each family's offset, or
``K .. K+n-1`` with ``--seed K``, after skipping scans with fewer than 200
torus pixels; ``make_case(family, seed)`` rebuilds any scan):

* ``clean circular``: ``data_synth.random_scene`` full circular tori, Gaussian
  depth noise of 0.1% of the size (``R + max(r1, r2)``).
* ``elliptical``: the ``elliptical`` preset, Gaussian noise 0.2% of the size,
  fitted with ``model="elliptical"``.
* ``partial view``: ``clean circular`` tori behind a board that leaves a third
  of the torus's pixels visible (``data_synth.board_hiding``, as
  ``make_scene(visible=1/3)``; the board is in the scan, as data_synth renders
  it: most of the valid pixels), Gaussian 0.1% and 10% outliers.
* ``partial view, board removed``: the same scans with the board's own pixels
  given no return (the board hides the torus but is not in the data), so the
  torus is the only surface: partiality and outliers without a second object.
* ``full pipe elbow``: the ``pipe_elbow`` preset's dimensions as a full torus,
  the camera turned onto its centre and backed off until the ring is in view;
  Kinect noise, flying pixels, 1% dropout and 10-30% outliers.
* ``elbow segment``: the ``pipe_elbow`` preset (a 90-degree segment), noise as
  above.
* ``Embree mesh``: ``clean circular`` tori tessellated by
  :func:`torusfit._mesh.torus_mesh` (512 x 256 sections: sagitta below 1e-4 of
  the size) and cast by trimesh's Embree ray caster, Gaussian 0.1%.
* ``point cloud``: ``clean circular`` scans back-projected
  (``Camera.depth_to_points``, NaN rows for no return, so one compiled
  shape) and fitted by ``torusfit.fit_points``.

A scan succeeds when the centre error is < 1% of the size, the axis < 1 degree,
``R`` < 2%, ``r1`` and ``r2`` < 3%, each tolerance widened to 3 standard
deviations of the Cramer-Rao bound where that is larger (small, far elbows).

The Cramer-Rao bound is ``(J^T W J)^-1``, ``J`` the exact depth Jacobian of
``torusfit.intersect`` at the true torus (``jax.jacfwd``, in float32, in the
reporting basis of :class:`torusfit.FitResult`) over the rays that hit the
torus and whose measured depth lies within 5 sigma of the true one (so not the
outliers), ``W = 1 / sigma_i^2`` (Kinect: the model's axial sigma at the true
depth and the quantisation's ``q^2 / 12``); ``J^T W J`` and its inverse are
formed in float64 NumPy with the columns scaled. Fits all run in float32 (x64
is never switched on). For a point cloud the bound is that of the depths it
was made from (a bijection of the same data). The truth-started fit is
``torusfit.fit`` (``loss="linear"``: least squares is the maximum-likelihood
fit for Gaussian noise) started at the true torus, on the depths within 5 sigma
of the truth (an oracle's outlier rejection). "RMS / CRB" is the RMS over
successful scans and over the parameters of ``error / CRB standard
deviation``; "RMS / truth" is the RMS of the same normalised errors over that
of the truth-started fit on the same scans, overall and for the worst
parameter.

Warm timing: the first fit of each compiled configuration (model, loss,
input shape, padded number of measurements) is run once untimed; the timed
call is then measured with ``time.perf_counter``.

Peers on the same scans: ``scipy.optimize.least_squares`` (``trf``,
``loss="soft_l1"``, two passes with ``f_scale`` from the residuals' MAD) of
the point-to-surface distance (circular: the closed form with its analytic
Jacobian; elliptical: the Sampson distance to the meridian ellipse, with
2-point differences) from a centroid/PCA start; and CGAL's Efficient RANSAC
torus (``CGAL.CGAL_Shape_detection.efficient_RANSAC``, jet normals,
``epsilon`` 3 sigma (the true sigma), ``cluster_epsilon`` 3 point spacings) on
the circular-section families.

Then one 640 x 480 ``pipe_elbow`` scan (its preset noise: Kinect, flying
pixels, 0.5% outliers): warm ``fit_scan`` against the scipy fit of the same
scan (from the PCA start, and from torusfit's own automatic start, which
times the local solvers alone), and the time from a new Python process to
the first result, with an empty program store and with the one the first
process filled.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import os
import re
import subprocess
import sys
import tempfile
import time
import warnings
from typing import Callable

import numpy as np

import data_synth
import jax
import jax.numpy as jnp
import torusfit
from torusfit._fit._params import from_report, param_names, report_vector, tangent_basis
from torusfit._programs import programs_made
from torusfit._threads import cores

RES = (160, 120)
BIG_RES = (640, 480)
MIN_TORUS_PIXELS = 200
BASE_TOL = dict(center=0.01, axis=1.0, R=0.02, r1=0.03, r2=0.03)
INLIER_SIGMAS = 5.0

try:  # the fit pads its measurements to this size: one compilation per bucket
    from torusfit._fit._api import _bucket
except ImportError:  # pragma: no cover - keep the benchmark running if it moves
    def _bucket(n: int) -> int:
        return max(4096, 1 << max(n - 1, 0).bit_length())


# ---------------------------------------------------------------------------- scans


@jax.jit
def _torus_t(torus, o, d):
    return torusfit.intersect(torus, o, d).t


def _render_clean(scene):
    """``data_synth.render_clean`` with the torus cast under one ``jit``.

    (``data_synth.render_clean`` calls ``torusfit.intersect`` eagerly, and its
    tiled path compiles afresh on every call: ~3 s per 160 x 120 scan here.)
    """
    o, d = scene.camera.rays(unit=False)
    ts = [_torus_t(scene.torus, o, d)] + [occ.intersect(o, d) for occ in scene.occluders]
    t = jnp.stack(ts, 0)
    tmin = np.asarray(jnp.min(t, 0), np.float64)
    hit = np.isfinite(tmin)
    depth = np.where(hit, tmin, np.nan)
    label = np.where(hit, np.asarray(jnp.argmin(t, 0)), -1).astype(np.int8)
    return depth, label


def _scan(scene, depth, label, seed, extra_meta=None):
    """The scan ``data_synth.render`` makes from a clean z-depth image."""
    z = data_synth.apply_noise(scene.noise, depth, label, np.random.default_rng(seed))
    meta = {"preset": scene.name, "description": scene.description, **(extra_meta or {})}
    return torusfit.io.Scan(
        depth=z.astype(np.float32), camera=scene.camera, depth_kind="z", unit="m",
        truth=scene.torus, label=label, noise=tuple(n.to_dict() for n in scene.noise),
        seed=seed, meta=meta,
    )


@dataclasses.dataclass
class Case:
    """One benchmark scan: the data, the truth, and the noise it was made with."""

    family: str
    seed: int
    scan: torusfit.io.Scan
    sigma: Callable  # true z-depth -> per-ray noise standard deviation
    noise_sigma: float  # a typical sigma (CGAL's epsilon), metres
    points: np.ndarray | None = None  # (H*W, 3) for the point-cloud family


def _scene_rng(seed):
    return np.random.default_rng([int(seed), 1])  # data_synth.make_scene's scene stream


def _random_circular(rng):
    return data_synth.random_scene(rng, resolution=RES, segment_prob=0.0, elliptical_prob=0.0)


def _gaussian(scene, fraction, outliers=0.0):
    sigma = fraction * float(scene.torus.size)
    noise = (data_synth.GaussianNoise(sigma),)
    if outliers:
        noise += (data_synth.Outliers(outliers),)
    return scene.replace(noise=noise), (lambda z: np.full_like(z, sigma)), sigma


def _kinect_sigma(z):
    k = data_synth.KinectNoise()
    return np.sqrt(k.sigma(z) ** 2 + k.quantization**2 / 12)


def _elbow_noise(scene, rng):
    f = float(rng.uniform(0.10, 0.30))
    noise = (data_synth.FlyingPixels(0.5), data_synth.KinectNoise(), data_synth.Outliers(f),
             data_synth.Dropout(0.01))
    return scene.replace(noise=noise), f


def _full_elbow_scene(rng, resolution=RES):
    """The pipe elbow preset's torus made whole, the camera turned onto its centre."""
    scene = data_synth.pipe_elbow(rng, resolution=resolution)
    t = scene.torus
    full = torusfit.Torus.circular(t.center, t.axis, t.R, t.r1)
    cam = scene.camera
    rot = np.asarray(cam.rotation, np.float64)
    C = np.asarray(t.center, np.float64)
    forward, down = rot[:, 2], rot[:, 1]
    dist = float(np.linalg.norm(np.asarray(cam.translation, np.float64) - C))
    half_fov = math.atan(min(cam.width / float(cam.fx), cam.height / float(cam.fy)) / 2)
    dist = max(dist, 1.15 * float(full.size) / math.tan(half_fov))  # the ring fits the frame
    camera = torusfit.Camera.look_at(
        C - dist * forward, C, -down, width=cam.width, height=cam.height,
        fx=float(cam.fx), fy=float(cam.fy), cx=float(cam.cx), cy=float(cam.cy))
    return scene.replace(torus=full, camera=camera, name="pipe_elbow_full",
                         description=f"full pipe elbow torus, {dist:.2f} m")


def _embree_depth(scene, mesh):
    """z-depth of the first mesh hit of each pixel's ray (NaN on a miss), by Embree."""
    import trimesh.ray

    if not trimesh.ray.has_embree:
        raise RuntimeError("embreex is not installed: trimesh would use its numpy ray caster")
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    o, d = (np.asarray(x, np.float64).reshape(-1, 3) for x in scene.camera.rays(unit=False))
    forward = np.asarray(scene.camera.rotation, np.float64)[:, 2]
    loc, index_ray, _ = RayMeshIntersector(mesh).intersects_location(o, d, multiple_hits=False)
    z = np.full(len(o), np.nan)
    z[index_ray] = (loc - o[index_ray]) @ forward
    shape = (scene.camera.height, scene.camera.width)
    z = z.reshape(shape)
    return z, np.where(np.isfinite(z), 0, -1).astype(np.int8)


def make_case(family: str, seed: int, resolution=RES) -> Case:
    """The benchmark's scan ``seed`` of ``family`` (a key of :data:`FAMILIES`)."""
    rng = _scene_rng(seed)
    if family == "clean circular":
        scene, sig, s = _gaussian(_random_circular(rng), 0.001)
        depth, label = _render_clean(scene)
        return Case(family, seed, _scan(scene, depth, label, seed), sig, s)
    if family == "elliptical":
        scene, sig, s = _gaussian(data_synth.elliptical(rng, resolution=resolution), 0.002)
        depth, label = _render_clean(scene)
        return Case(family, seed, _scan(scene, depth, label, seed), sig, s)
    if family in ("partial view", "partial view, board removed"):
        scene = _random_circular(rng)
        side = str(rng.choice(["left", "right", "top", "bottom"]))
        _, label = _render_clean(scene)
        board = data_synth.board_hiding(scene, 1 / 3, label, side)
        scene = scene.replace(occluders=scene.occluders + (board,))
        scene, sig, s = _gaussian(scene, 0.001, outliers=0.10)
        depth, label = _render_clean(scene)
        if family != "partial view":  # the board hides, but gives no return itself
            depth = np.where(label == 1, np.nan, depth)
            label = np.where(label == 1, -1, label).astype(np.int8)
        return Case(family, seed, _scan(scene, depth, label, seed, {"side": side}), sig, s)
    if family in ("full pipe elbow", "elbow segment"):
        if family == "full pipe elbow":
            scene = _full_elbow_scene(rng, resolution)
        else:
            scene = data_synth.pipe_elbow(rng, resolution=resolution)
        scene, f = _elbow_noise(scene, rng)
        depth, label = _render_clean(scene)
        s = float(np.nanmedian(_kinect_sigma(depth[label == 0]))) if np.any(label == 0) else 2e-3
        return Case(family, seed, _scan(scene, depth, label, seed, {"outliers": f}),
                    _kinect_sigma, s)
    if family == "Embree mesh":
        from torusfit._mesh import torus_mesh

        scene, sig, s = _gaussian(_random_circular(rng), 0.001)
        mesh = torus_mesh(scene.torus, major_sections=512, minor_sections=256)
        depth, label = _embree_depth(scene, mesh)
        return Case(family, seed, _scan(scene, depth, label, seed, {"renderer": "embree"}), sig, s)
    if family == "point cloud":
        case = make_case("clean circular", seed)
        pts = case.scan.camera.depth_to_points(case.scan.depth).reshape(-1, 3)
        return dataclasses.replace(case, family=family, points=np.asarray(pts, np.float32))
    raise ValueError(f"unknown family {family!r}; expected one of {list(FAMILIES)}")


@dataclasses.dataclass(frozen=True)
class Family:
    model: str
    kind: str  # "depth" (fit_scan) or "points" (fit_points)
    gaussian: bool  # Gaussian noise: the CRB ratios and the truth-started fit
    cgal: bool  # a circular section, which CGAL's torus can represent
    seed0: int  # first seed, so families on the same preset see different tori
    label: str  # what the table's first column says


FAMILIES = {
    "clean circular": Family("circular", "depth", True, True, 0,
                             "clean circular (Gaussian 0.1%)"),
    "elliptical": Family("elliptical", "depth", True, False, 0, "elliptical (Gaussian 0.2%)"),
    "partial view": Family("circular", "depth", True, True, 1000,
                           "partial view 1/3 (Gaussian 0.1%, 10% outliers)"),
    "partial view, board removed": Family("circular", "depth", True, True, 1000,
                                          "partial view 1/3, board pixels removed (same scans)"),
    "full pipe elbow": Family("circular", "depth", False, True, 0,
                              "full pipe elbow (Kinect, 10-30% outliers)"),
    "elbow segment": Family("circular", "depth", False, True, 1000,
                            "90-degree elbow segment (Kinect, 10-30% outliers)"),
    "Embree mesh": Family("circular", "depth", True, True, 2000,
                          "Embree mesh render (Gaussian 0.1%)"),
    "point cloud": Family("circular", "points", True, True, 3000,
                          "point cloud, fit_points (Gaussian 0.1%)"),
}


# ---------------------------------------------------------------------------- errors


def errors(fitted, truth) -> dict:
    """Relative errors (absolute values): :func:`data_synth.errors`."""
    return {k: abs(v) for k, v in data_synth.errors(fitted, truth).items()}


def _full(truth) -> torusfit.Torus:
    return torusfit.Torus(truth.center, truth.axis, truth.R, truth.r1, truth.r2)


def param_errors(fitted, truth, elliptical: bool) -> np.ndarray:
    """Signed errors in the reporting basis at the truth: centre, the two axis
    angles about ``tangent_basis(truth.axis)``, ``R``, ``r1`` (``r2``)."""
    A = np.asarray(truth.axis, np.float64)
    e1, e2 = (np.asarray(e, np.float64) for e in tangent_basis(jnp.asarray(truth.axis)))
    af = np.asarray(fitted.axis, np.float64)
    af = af if af @ A >= 0 else -af
    c = max(af @ A, 1e-12)
    e = [*(np.asarray(fitted.center, np.float64) - np.asarray(truth.center, np.float64)),
         (af @ e1) / c, (af @ e2) / c,
         float(fitted.R) - float(truth.R), float(fitted.r1) - float(truth.r1)]
    if elliptical:
        e.append(float(fitted.r2) - float(truth.r2))
    return np.asarray(e)


PARAM_NAMES = param_names(elliptical=True)


@functools.partial(jax.jit, static_argnames="elliptical")
def _depth_jacobian(p, axis0, o, d, *, elliptical):
    def t_of(q):
        return torusfit.intersect(from_report(q, axis0, elliptical), o, d).t

    return jax.jacfwd(t_of)(p)


def crb(case: Case, elliptical: bool):
    """The Cramer-Rao covariance at the truth and the mask of rays it uses
    (the truth-inliers: hit, and measured depth within 5 sigma of the truth)."""
    scan = case.scan
    truth = scan.truth
    model_truth = _full(truth)
    o, d = scan.rays()
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    z = np.asarray(scan.depth, np.float64).reshape(-1)
    t_model = np.asarray(_torus_t(model_truth, o, d), np.float64)
    use = np.isfinite(t_model) & np.isfinite(z)
    if truth.is_segment:  # only the rays whose first hit of the whole torus is on the segment
        t_seg = np.asarray(_torus_t(truth, o, d), np.float64)
        with np.errstate(invalid="ignore"):
            use &= np.abs(t_seg - t_model) <= 1e-6 * np.abs(t_model)
    sig = np.where(use, case.sigma(np.where(use, t_model, 1.0)), np.inf)
    use &= np.abs(z - t_model) < INLIER_SIGMAS * sig
    idx = np.flatnonzero(use)
    n = idx.size
    p = report_vector(model_truth, elliptical)
    if n < 100:
        return None, use
    take = np.concatenate([idx, np.full(_bucket(n) - n, idx[0])])
    J = _depth_jacobian(p, model_truth.axis, o[take], d[take], elliptical=elliptical)
    J = np.asarray(J, np.float64)[:n]
    w = 1.0 / sig[idx] ** 2
    F = (J * w[:, None]).T @ J
    s = np.sqrt(np.maximum(np.diag(F), np.finfo(float).tiny))
    try:
        cov = np.linalg.inv(F / s[:, None] / s[None, :]) / s[:, None] / s[None, :]
    except np.linalg.LinAlgError:
        return None, use
    return cov, use.reshape(z.shape)


def tolerances(cov, truth, elliptical) -> dict:
    """The success tolerances, each widened to 3 CRB standard deviations."""
    tol = dict(BASE_TOL)
    if cov is None:
        return tol
    sd = np.sqrt(np.maximum(np.diag(cov), 0))
    size = float(truth.R + max(truth.r1, truth.r2))
    tol["center"] = max(tol["center"], 3 * math.sqrt(float(np.sum(sd[:3] ** 2))) / size)
    tol["axis"] = max(tol["axis"], 3 * math.degrees(math.hypot(sd[3], sd[4])))
    tol["R"] = max(tol["R"], 3 * sd[5] / float(truth.R))
    tol["r1"] = max(tol["r1"], 3 * sd[6] / float(truth.r1))
    tol["r2"] = max(tol["r2"], 3 * sd[7 if elliptical else 6] / float(truth.r2))
    return tol


def success(e: dict, tol: dict | None = None) -> bool:
    tol = BASE_TOL if tol is None else tol
    return all(e[k] < tol[k] for k in BASE_TOL)


# ---------------------------------------------------------------------------- fits


_warm: set = set()
_compiles = [0]


def _count_compile(event: str, duration: float, **kwargs) -> None:
    if event == "/jax/core/compile/backend_compile_duration":
        _compiles[0] += 1


jax.monitoring.register_event_duration_secs_listener(_count_compile)


def _programs_made() -> int:
    """XLA compilations and torusfit's stored programs read or compiled so far."""
    return _compiles[0] + programs_made()


def _timed(key, call):
    """``call()`` and its wall time, warm: a configuration's first call runs
    once untimed, and a call during which a program was compiled or read
    from the store (a scan whose fit needed a size class or a retry that the
    configuration's first call did not) is timed again."""
    if key not in _warm:
        try:
            call()
        except ValueError:
            pass
        _warm.add(key)
    for _ in range(3):
        made = _programs_made()
        t0 = time.perf_counter()
        out = call()
        jax.block_until_ready(out)
        seconds = time.perf_counter() - t0
        if _programs_made() == made:
            break
    return out, seconds


def _n_valid_depth(depth) -> int:
    depth = np.asarray(depth)
    return int(np.sum(np.isfinite(depth) & (depth > 0)))


def fit_case(case: Case, model: str):
    """torusfit's own fit of a case (``fit_scan`` or ``fit_points``), warm-timed."""
    if case.points is not None:
        n = int(np.sum(np.all(np.isfinite(case.points), -1)))
        key = ("points", model, "cauchy", case.points.shape, _bucket(n))
        return _timed(key, lambda: torusfit.fit_points(case.points, model=model))
    depth = case.scan.depth
    key = ("depth", model, "cauchy", depth.shape, _bucket(_n_valid_depth(depth)))
    return _timed(key, lambda: torusfit.fit_scan(case.scan, model=model))


def truth_fit(case: Case, model: str, inliers):
    """The maximum-likelihood (least-squares) depth fit from the truth, on the
    truth-inliers only."""
    o, d = case.scan.rays()
    depth = np.where(inliers.reshape(case.scan.depth.shape), case.scan.depth, np.nan)
    init = _full(case.scan.truth)
    key = ("depth", model, "linear", depth.shape, _bucket(_n_valid_depth(depth)), "init")
    return _timed(key, lambda: torusfit.fit(o, d, depth, model=model, init=init, loss="linear"))


def truth_point_fit(case: Case, model: str, inliers):
    """``fit_points`` (least squares, point-to-surface) from the truth on the
    truth-inliers' points: the best the point fit's own estimator does,
    without the rays that the maximum-likelihood depth fit uses."""
    pts = np.where(inliers.reshape(-1)[:, None], case.points, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", torusfit.FitWarning)
        return torusfit.fit_points(pts, model=model, init=_full(case.scan.truth), loss="linear")


def start_of(case: Case, model: str):
    """The automatic start torusfit's fit began from (as ``torusfit.fit`` builds it)."""
    from torusfit._fit._normals import normals_from_depth, normals_from_points

    k_init, _ = jax.random.split(jax.random.key(0))
    if case.points is not None:
        pts = jnp.asarray(case.points)
        valid = jnp.all(jnp.isfinite(pts), -1)
        nrm, nv = normals_from_points(np.asarray(pts))
        return torusfit.initial_guess(pts, jnp.asarray(nrm, pts.dtype), jnp.asarray(nv) & valid,
                                      model=model, key=k_init)
    o, d = case.scan.rays()
    depth = jnp.asarray(case.scan.depth)
    valid = jnp.isfinite(depth) & (depth > 0)
    pts, nrm, nv = normals_from_depth(o, d, jnp.where(valid, depth, jnp.nan))
    return torusfit.initial_guess(pts, nrm, nv & valid, model=model, key=k_init)


# ------------------------------------------------------------------ scipy peer


def _pca_start(P):
    """Centroid, smallest-variance PCA axis, mean radial distance, radial/axial spread."""
    c = P.mean(0)
    X = P - c
    _, vecs = np.linalg.eigh(X.T @ X / len(X))
    A = vecs[:, 0]
    y = X @ A
    rho = np.linalg.norm(X - y[:, None] * A, axis=1)
    R = float(np.mean(rho))
    r = float(np.sqrt(np.mean((rho - R) ** 2 + y**2)))
    return c, A, R, max(r, 1e-3 * R)


def _axis(A0, e1, e2, a):
    n = A0 + a[0] * e1 + a[1] * e2
    norm = np.linalg.norm(n)
    return n / norm, norm


def _meridian(x, P, A0, e1, e2):
    """Meridian coordinates ``(rho, y)`` of the points and their derivatives
    with respect to the centre and the two axis angles, ``(N, 5)`` each."""
    A, norm = _axis(A0, e1, e2, x[3:5])
    q = P - x[:3]
    y = q @ A
    rho = np.maximum(np.sqrt(np.maximum(np.sum(q * q, 1) - y * y, 0)), 1e-12)
    dy = np.empty((len(P), 5))
    dy[:, :3] = -A
    # A = n / |n| with dn / da_k = e_k
    for k, e in enumerate((e1, e2)):
        dy[:, 3 + k] = (q @ e - y * (A @ e)) / norm
    drho = np.empty_like(dy)
    drho[:, :3] = -(q - y[:, None] * A) / rho[:, None]
    drho[:, 3:] = -(y / rho)[:, None] * dy[:, 3:]
    return rho, y, drho, dy


def _circular(x, P, A0, e1, e2, jac=False):
    """The exact distance to a circular torus, ``sqrt((rho - R)^2 + y^2) - r``."""
    rho, y, drho, dy = _meridian(x, P, A0, e1, e2)
    u = rho - x[5]
    s = np.maximum(np.sqrt(u * u + y * y), 1e-12)
    if not jac:
        return s - x[6]
    J = np.empty((len(P), 7))
    J[:, :5] = (u / s)[:, None] * drho + (y / s)[:, None] * dy
    J[:, 5] = -u / s
    J[:, 6] = -1.0
    return J


def _elliptical(x, P, A0, e1, e2, jac=False):
    """The Sampson distance to the meridian ellipse ``(u / r1)^2 + (y / r2)^2 = 1``,
    ``u = rho - R``: ``f / |grad f|``, first-order exact near the surface."""
    rho, y, drho, dy = _meridian(x, P, A0, e1, e2)
    u = rho - x[5]
    a, b = x[6], x[7]
    f = u * u / a**2 + y * y / b**2 - 1
    G = np.maximum(np.sqrt(u * u / a**4 + y * y / b**4), 1e-30)
    if not jac:
        return f / (2 * G)

    def d(f_t, G_t):  # derivative of f / (2 G) from those of f and G
        return f_t / (2 * G) - f * G_t / (2 * G * G)

    du = d(2 * u / a**2, u / (a**4 * G))
    dyy = d(2 * y / b**2, y / (b**4 * G))
    J = np.empty((len(P), 8))
    J[:, :5] = du[:, None] * drho + dyy[:, None] * dy
    J[:, 5] = -du
    J[:, 6] = d(-2 * u * u / a**3, -2 * u * u / (a**5 * G))
    J[:, 7] = d(-2 * y * y / b**3, -2 * y * y / (b**5 * G))
    return J


def scipy_fit(points, elliptical: bool, start=None):
    """The scipy peer: point-to-surface soft_l1 least squares from a PCA start
    (or from ``start``, a :class:`torusfit.Torus`)."""
    from scipy.optimize import least_squares

    P = np.asarray(points, np.float64)
    P = P[np.all(np.isfinite(P), 1)]
    if start is None:
        c, A0, R, r = _pca_start(P)
    else:
        c, A0 = np.asarray(start.center, np.float64), np.asarray(start.axis, np.float64)
        R, r = float(start.R), float(start.r1)
    e1 = np.cross(A0, np.eye(3)[np.argmin(np.abs(A0))])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(A0, e1)
    args = (P, A0, e1, e2)
    x = np.array([*c, 0, 0, R, r] + ([r] if elliptical else []))
    fun = _elliptical if elliptical else _circular
    jac = functools.partial(fun, jac=True)
    lo = np.array([-np.inf] * 5 + [1e-9] * (len(x) - 5))
    for _ in range(2):  # f_scale from the residuals' MAD, re-estimated once
        res = fun(x, *args)
        f_scale = max(1.345 * 1.4826 * float(np.median(np.abs(res - np.median(res)))), 1e-9 * R)
        sol = least_squares(fun, x, jac=jac, args=args, loss="soft_l1", f_scale=f_scale,
                            method="trf", x_scale="jac", bounds=(lo, np.inf))
        x = sol.x
    A, _ = _axis(A0, e1, e2, x[3:5])
    r2 = x[7] if elliptical else x[6]
    return torusfit.Torus(x[:3], A, x[5], x[6], r2), bool(sol.success)


# ------------------------------------------------------------------ CGAL peer


_CGAL_TORUS = re.compile(
    r"torus center\(([^)]*)\) axis\(([^)]*)\) major radius = (\S+) minor radius = (\S+) #Pts: (\d+)")


def cgal_available() -> str | None:
    """``None`` if CGAL's Efficient RANSAC can detect tori here, else why not."""
    try:
        from CGAL.CGAL_Point_set_3 import Point_set_3  # noqa: F401
        from CGAL.CGAL_Point_set_processing_3 import jet_estimate_normals  # noqa: F401
        from CGAL.CGAL_Shape_detection import efficient_RANSAC
    except ImportError as err:
        return f"the cgal bindings do not import ({err})"
    import inspect

    if "tori" not in inspect.signature(efficient_RANSAC).parameters:
        return "these cgal bindings' efficient_RANSAC has no tori= option"
    return None


def cgal_fit(points, sigma: float):
    """CGAL's Efficient RANSAC torus (the one with the most points), or None."""
    from CGAL.CGAL_Point_set_3 import Point_set_3
    from CGAL.CGAL_Point_set_processing_3 import jet_estimate_normals
    from CGAL.CGAL_Shape_detection import efficient_RANSAC
    from scipy.spatial import cKDTree

    P = np.asarray(points, np.float64)
    P = P[np.all(np.isfinite(P), 1)]
    spacing = float(np.median(cKDTree(P).query(P, k=2)[0][:, 1]))
    ps = Point_set_3()
    ps.insert_range(P.ravel().tolist())
    ps.add_normal_map()
    jet_estimate_normals(ps, 12)
    shapes = efficient_RANSAC(
        ps, ps.add_int_map("shape"), min_points=max(50, len(P) // 20), epsilon=3 * sigma,
        cluster_epsilon=3 * spacing, normal_threshold=0.9, probability=0.01,
        planes=False, tori=True)
    best = None
    for s in shapes:
        m = _CGAL_TORUS.search(s)
        if m and (best is None or int(m.group(5)) > int(best.group(5))):
            best = m
    if best is None:
        return None
    vec = lambda g: [float(v) for v in g.split(",")]  # noqa: E731
    R, r = float(best.group(3)), float(best.group(4))
    if not (R > 0 and r > 0):
        return None
    return torusfit.Torus.circular(vec(best.group(1)), vec(best.group(2)), R, r)


# ---------------------------------------------------------------------------- tables


def _fmt(x, spec=".2e"):
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def _row(cells):
    print("| " + " | ".join(str(c) for c in cells) + " |", flush=True)


def _header(cols):
    _row(cols)
    _row(["---"] * len(cols))


def _med(rows, k):
    vals = [r[k] for r in rows if r is not None]
    return float(np.median(vals)) if vals else float("nan")


def _rms_ratio(z_fit, z_ref):
    """Overall and worst-parameter ratio of RMS normalised errors, and its name."""
    if not z_fit:
        return None, None, None
    a, b = np.asarray(z_fit), np.asarray(z_ref)
    ra = np.sqrt(np.mean(a**2, 0))
    rb = np.sqrt(np.mean(b**2, 0)) if b.size else np.ones_like(ra)
    per = ra / rb
    overall = float(np.sqrt(np.mean(a**2)) / (np.sqrt(np.mean(b**2)) if b.size else 1.0))
    k = int(np.argmax(per))
    return overall, float(per[k]), PARAM_NAMES[k]


def _ratio_cell(r):
    overall, worst, name = r
    return "-" if overall is None else f"{overall:.2f} (worst {worst:.2f} {name})"


# ---------------------------------------------------------------------------- the run


@dataclasses.dataclass
class Record:
    """What one family collected, per method."""

    errs: dict = dataclasses.field(default_factory=lambda: {"torusfit": [], "scipy": [], "cgal": []})
    ok: dict = dataclasses.field(default_factory=lambda: {"torusfit": [], "scipy": [], "cgal": []})
    secs: dict = dataclasses.field(default_factory=lambda: {"torusfit": [], "scipy": [], "cgal": []})
    z: dict = dataclasses.field(default_factory=lambda: {"torusfit": [], "scipy": [], "cgal": []})
    z_truth: dict = dataclasses.field(default_factory=lambda: {"torusfit": [], "scipy": [], "cgal": []})
    converged: list = dataclasses.field(default_factory=list)
    # Point clouds: torusfit's z and that of the point fit started at the
    # truth (the same estimator), paired.
    z_points: list = dataclasses.field(default_factory=list)
    z_points_truth: list = dataclasses.field(default_factory=list)
    widened: int = 0
    skipped: int = 0
    failures: list = dataclasses.field(default_factory=list)
    scans: list = dataclasses.field(default_factory=list)  # the depth scans fitted, for fit_many


def run_family(name, fam: Family, n: int, peers: bool, cgal_ok: bool, log, first: int = 0) -> Record:
    """Fits ``n`` scans of ``fam``, from seed ``fam.seed0 + first`` on."""
    rec = Record()
    elliptical = fam.model == "elliptical"
    seed = fam.seed0 + first
    while len(rec.converged) < n and seed < fam.seed0 + first + 20 * n + 20:
        case = make_case(name, seed)
        seed += 1
        label = case.scan.label
        if label is None or np.sum(label == 0) < MIN_TORUS_PIXELS or _n_valid_depth(
                case.scan.depth) < 2 * MIN_TORUS_PIXELS:
            rec.skipped += 1
            continue
        truth = case.scan.truth
        cov, inl = crb(case, elliptical)
        tol = tolerances(cov, truth, elliptical)
        rec.widened += tol != BASE_TOL
        sd = None if cov is None else np.sqrt(np.maximum(np.diag(cov), 0))
        z_ts = None
        if fam.gaussian and cov is not None:
            try:
                ts, _ = truth_fit(case, fam.model, inl)
                z_ts = param_errors(ts.torus, truth, elliptical) / sd
            except ValueError:
                pass
        z_tp = None
        if fam.gaussian and cov is not None and case.points is not None:
            z_tp = param_errors(truth_point_fit(case, fam.model, inl).torus, truth, elliptical) / sd
        if case.points is None:
            rec.scans.append(case.scan)
        try:
            res, secs = fit_case(case, fam.model)
            fitted, conv = res.torus, bool(res.converged)
            msg = res.message
        except ValueError as err:
            res, secs, fitted, conv, msg = None, float("nan"), None, False, str(err)
        e = errors(fitted, truth) if fitted is not None else None
        good = e is not None and success(e, tol)
        rec.errs["torusfit"].append(e)
        rec.ok["torusfit"].append(good)
        rec.secs["torusfit"].append(secs)
        rec.converged.append(conv)
        if good and sd is not None:
            rec.z["torusfit"].append(param_errors(fitted, truth, elliptical) / sd)
            if z_ts is not None:
                rec.z_truth["torusfit"].append(z_ts)
            if z_tp is not None:
                rec.z_points.append(rec.z["torusfit"][-1])
                rec.z_points_truth.append(z_tp)
        if not good:
            start = None
            try:
                guess, info = start_of(case, fam.model)
                start = errors(guess, truth)
            except Exception as err:  # a diagnostic only
                start = {"error": repr(err)}
            rec.failures.append(dict(family=name, seed=case.seed, err=e, tol=tol, converged=conv,
                                     message=msg, start=start,
                                     iterations=None if res is None else int(res.iterations),
                                     n_valid=_n_valid_depth(case.scan.depth),
                                     meta=case.scan.meta.get("description", "")))
        if peers:
            pts = case.points if case.points is not None else np.asarray(case.scan.points())
            t0 = time.perf_counter()
            try:
                sp, _ = scipy_fit(pts, elliptical)
            except Exception:  # noqa: BLE001 - a failed peer fit is a failure, not a crash
                sp = None
            _peer(rec, "scipy", sp, time.perf_counter() - t0, truth, tol, sd, z_ts, elliptical)
            if fam.cgal and cgal_ok:
                t0 = time.perf_counter()
                try:
                    cg = cgal_fit(pts, case.noise_sigma)
                except Exception:  # noqa: BLE001
                    cg = None
                _peer(rec, "cgal", cg, time.perf_counter() - t0, truth, tol, sd, z_ts, elliptical)
        log(f"{name} seed {case.seed}: {'ok' if good else 'FAIL'} {secs:.2f} s")
    return rec


def _peer(rec, who, fitted, secs, truth, tol, sd, z_ts, elliptical):
    e = errors(fitted, truth) if fitted is not None else None
    good = e is not None and success(e, tol)
    rec.errs[who].append(e)
    rec.ok[who].append(good)
    rec.secs[who].append(secs)
    if good and sd is not None:
        rec.z[who].append(param_errors(fitted, truth, elliptical) / sd)
        if z_ts is not None:
            rec.z_truth[who].append(z_ts)


def _print_family_row(fam: Family, rec: Record):
    e = rec.errs["torusfit"]
    ok = rec.ok["torusfit"]
    rms_crb = _rms_ratio(rec.z["torusfit"], [])
    crb_cell = _ratio_cell(rms_crb) + ("" if fam.gaussian else " (Kinect, approx.)")
    _row([fam.label, len(ok), f"{np.mean(ok):.0%}", f"{np.mean(rec.converged):.0%}",
          _fmt(_med(e, "center")), _fmt(_med(e, "axis")), _fmt(_med(e, "R")),
          _fmt(_med(e, "r1")), _fmt(_med(e, "r2")) if fam.model == "elliptical" else "=r1",
          _fmt(float(np.nanmedian(rec.secs["torusfit"])), ".3f"), crb_cell,
          _ratio_cell(_rms_ratio(rec.z["torusfit"], rec.z_truth["torusfit"]))
          if fam.gaussian else "-",
          rec.widened])


def _print_peer_rows(fam: Family, rec: Record, cgal_reason):
    tf_secs = float(np.nanmedian(rec.secs["torusfit"]))
    for who, what in (("scipy", "scipy least_squares soft_l1 (PCA start)"),
                      ("cgal", "CGAL Efficient RANSAC torus")):
        if who == "cgal" and not fam.cgal:
            continue
        if who == "cgal" and cgal_reason:
            _row([fam.label, what, f"not available: {cgal_reason}"] + [""] * 8)
            continue
        e, ok = rec.errs[who], rec.ok[who]
        if not ok:
            continue
        secs = float(np.median(rec.secs[who]))
        _row([fam.label, what, len(ok), f"{np.mean(ok):.0%}", _fmt(_med(e, "center")),
              _fmt(_med(e, "axis")), _fmt(_med(e, "R")), _fmt(_med(e, "r1")),
              _fmt(secs, ".3f"), f"{secs / tf_secs:.2f}",
              _ratio_cell(_rms_ratio(rec.z[who], rec.z_truth[who])) if fam.gaussian else "-"])


def big_scan(seed: int = 0):
    """The 640 x 480 pipe elbow scan (the preset's noise), rendered as the families are."""
    scene = data_synth.pipe_elbow(_scene_rng(seed), resolution=BIG_RES)
    depth, label = _render_clean(scene)
    return _scan(scene, depth, label, seed)


_CHILD = """\
import time
t0 = time.perf_counter()
import warnings
import torusfit
warnings.simplefilter("ignore")
scan = torusfit.io.load_scan({path!r})
r = torusfit.fit_scan(scan)
print("@@R", float(r.torus.R), time.perf_counter() - t0, time.time(), flush=True)
"""


def _child_seconds(path: str, env: dict) -> dict:
    """A new Python process that loads the scan at ``path`` and fits it:
    seconds from its start to the result line it prints (``result``, from
    the wall-clock time it prints there), to its exit (``exit``: after the
    interpreter's teardown, which the user does not wait for), and its own
    clock from its first line to the result (``child``)."""
    t0, wall0 = time.perf_counter(), time.time()
    out = subprocess.run([sys.executable, "-c", _CHILD.format(path=path)], env=env,
                         capture_output=True, text=True, timeout=900)
    exit_s = time.perf_counter() - t0
    m = re.search(r"@@R (\S+) (\S+) (\S+)", out.stdout)
    if out.returncode != 0 or not m:
        raise RuntimeError(f"the child fit failed: {out.stderr[-2000:]}")
    return dict(result=float(m.group(3)) - wall0, exit=exit_s, child=float(m.group(2)))


# New processes timed with a filled program store (the median is reported:
# the machine is shared and one start can be a second slower than the next).
CACHED_STARTS = 3


def first_result_seconds(scan) -> dict:
    """Seconds from starting a new Python process to its first ``fit_scan``
    result (:func:`_child_seconds`): with an empty program store and no JAX
    compilation cache (the first process on a machine, or with the store
    off), and in new processes that find the programs the first one
    compiled in torusfit's program store (:mod:`torusfit._programs`, on by
    default: ``$TORUSFIT_PROGRAM_CACHE``, here a new directory, filled by the
    first process, then ``CACHED_STARTS`` timed)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "big.npz")
        torusfit.io.save_scan(path, scan)
        env = {k: v for k, v in os.environ.items() if "COMPILATION_CACHE" not in k}
        env["TORUSFIT_PROGRAM_CACHE"] = os.path.join(tmp, "programs")
        cold = _child_seconds(path, env)  # fills the store
        warm = [_child_seconds(path, env) for _ in range(CACHED_STARTS)]
    return dict(cold=cold, cached={k: float(np.median([w[k] for w in warm])) for k in warm[0]},
                cached_all=[w["result"] for w in warm])


def run_big(peers: bool, repeats: int, log):
    print("\n## 640 x 480 pipe elbow (307,200 rays, Kinect noise)\n", flush=True)
    scan = big_scan(0)
    n_valid = _n_valid_depth(scan.depth)
    first = first_result_seconds(scan)
    log("640x480 fresh processes done")
    res, _ = fit_case(Case("big", 0, scan, _kinect_sigma, 2e-3), "circular")
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = torusfit.fit_scan(scan)
        times.append(time.perf_counter() - t0)
    e = errors(res.torus, scan.truth)
    _header(["method", "valid rays", "warm s (median)", "warm s (best)", "centre/size", "axis deg",
             "R", "r1", "success", "speed-up"])
    tf = float(np.median(times))
    rows = [("torusfit.fit_scan", times, e, success(e))]
    if peers:
        pts = np.asarray(scan.points())
        scipy_fit(pts, False)  # warm-up: imports, caches
        auto, _ = start_of(Case("big", 0, scan, _kinect_sigma, 2e-3), "circular")
        for what, start in (("scipy least_squares soft_l1 (PCA start)", None),
                            ("scipy least_squares soft_l1 (torusfit's automatic start)", auto)):
            st = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                sp, _ = scipy_fit(pts, False, start)
                st.append(time.perf_counter() - t0)
            es = errors(sp, scan.truth)
            rows.append((what, st, es, success(es)))
    for what, ts, ee, good in rows:
        med = float(np.median(ts))
        _row([what, n_valid, f"{med:.3f}", f"{min(ts):.3f}", _fmt(ee["center"]),
              _fmt(ee["axis"]), _fmt(ee["R"]), _fmt(ee["r1"]), "yes" if good else "no",
              f"{med / tf:.2f}x" if what != rows[0][0] else "1x"])
    cold, cached = first["cold"], first["cached"]
    print(f"\n- new process to the first result (python start, imports, load, compile, fit; an "
          f"empty program store, no compilation cache): **{cold['result']:.1f} s** (the child's own clock: {cold['child']:.1f} s; "
          f"to its exit {cold['exit']:.1f} s); converged {bool(res.converged)}", flush=True)
    each = ", ".join(f"{x:.2f}" for x in first["cached_all"])
    print(f"- new processes that load the programs the first compiled from torusfit's program "
          f"store (on by default), median of {CACHED_STARTS}: "
          f"**{cached['result']:.2f} s** to the result ({each}; the child's own clock "
          f"{cached['child']:.2f} s; to its exit, after the interpreter's teardown, {cached['exit']:.2f} s)",
          flush=True)
    scipy = {what: float(np.median(ts)) for what, ts, _, _ in rows[1:]}
    return dict(warm=tf, scipy=scipy, first=cold["result"], cached=cached["result"])


def _describe_failure(f) -> str:
    e = f["err"]
    err = "no result" if e is None else ", ".join(
        f"{k} {e[k]:.3g}{'*' if e[k] >= f['tol'][k] else ''}" for k in BASE_TOL)
    s = f["start"]
    start = "-" if s is None else (s.get("error") or ", ".join(
        f"{k} {s[k]:.3g}" for k in ("center", "axis", "R", "r1")))
    return (f"- {f['family']} seed {f['seed']}: {err} (* over tolerance); converged "
            f"{f['converged']} ({f['message']}), {f['iterations']} steps, {f['n_valid']} valid; "
            f"automatic start: {start}")


def fit_many_seconds(scans, model: str, repeats: int = 2) -> float | None:
    """Warm wall seconds per scan of one ``torusfit.fit_many`` call over
    ``scans`` (which fits them from one thread per core), best of
    ``repeats``; ``None`` without two scans to fit. Their programs are
    compiled by the single fits before."""
    if len(scans) < 2:
        return None
    rays = [sc.rays() for sc in scans]
    o = np.stack([np.asarray(r[0], np.float32) for r in rays])
    d = np.stack([np.asarray(r[1], np.float32) for r in rays])
    depth = np.stack([np.asarray(sc.depth, np.float32) for sc in scans])
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        try:
            jax.block_until_ready(torusfit.fit_many(o, d, depth, model=model))
        except ValueError:
            return None
        best = min(best, time.perf_counter() - t0)
    return best / len(scans)


def _source_state() -> str:
    """The commit, and which of the fitter's files differ from it (results move with them)."""
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, text=True,
                              capture_output=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "torusfit", "data_synth"],
                               cwd=root, text=True, capture_output=True, timeout=10).stdout.split("\n")
    except (OSError, subprocess.SubprocessError):
        return "unknown (no git)"
    dirty = [line[3:] for line in dirty if line.strip()]
    return f"{head or 'unknown'}" + (f", uncommitted: {', '.join(dirty)}" if dirty else "")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=None,
                        help="scans per family (default 25: 200 scans; --quick: 3)")
    parser.add_argument("--quick", action="store_true",
                        help="3 scans per family and no 640 x 480 section")
    parser.add_argument("--only", default=None,
                        help="run only families whose name contains this ('640' for the "
                             "640 x 480 section alone)")
    parser.add_argument("--no-peers", action="store_true", help="skip the scipy and CGAL peers")
    parser.add_argument("--no-big", action="store_true", help="skip the 640 x 480 section")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs of the 640 x 480 fits")
    parser.add_argument("--verbose", action="store_true", help="one stderr line per scan")
    parser.add_argument("--seed", type=int, default=0,
                        help="first seed of each family, after its own offset (default 0: the "
                             "scans quoted in the README; another value draws other scans)")
    args = parser.parse_args(argv)
    if args.seed < 0:
        parser.error(f"--seed must be >= 0 (seeds of numpy's generator), got {args.seed}")
    n = args.n if args.n is not None else (3 if args.quick else 25)
    peers = not args.no_peers
    t_start = time.perf_counter()
    warnings.simplefilter("ignore", torusfit.FitWarning)

    def log(msg):
        if args.verbose:
            print(f"[bench fit {time.perf_counter() - t_start:6.0f} s] {msg}", file=sys.stderr,
                  flush=True)

    cgal_reason = cgal_available() if peers else "skipped (--no-peers)"
    print("# torusfit fitting benchmark\n")
    print(f"- machine: {os.cpu_count()} CPUs (affinity {len(os.sched_getaffinity(0))}), "
          f"load average {os.getloadavg()[0]:.1f}; jax {jax.__version__}, backend "
          f"`{jax.default_backend()}`, {len(jax.devices())} device(s); fits in float32 "
          f"(x64 off)")
    print(f"- source: torusfit commit {_source_state()}")
    print("- Cramer-Rao bound: J = jax.jacfwd of intersect(...).t at the truth in float32; "
          "J^T W J and its inverse in float64 NumPy with scaled columns")
    print(f"- {n} scans per family at {RES[0]} x {RES[1]}, from seed {args.seed} past each "
          f"family's offset; warm: each compiled configuration's first fit untimed, "
          "a fit that compiled or read a program timed again; errors are medians; "
          "success tolerances widened to 3 CRB sigma where larger (count in 'widened')")
    print(f"- peers: scipy {'on' if peers else 'off'}; CGAL: "
          f"{'on (circular-section families)' if not cgal_reason else cgal_reason}\n", flush=True)

    selected = {k: v for k, v in FAMILIES.items() if not args.only or args.only in k}
    if selected:
        # data_synth.render of one scan against this benchmark's renderer
        c = make_case(next(iter(k for k in selected if k != "Embree mesh"), "clean circular"),
                      next(iter(selected.values())).seed0 + args.seed)
        ref_depth, ref_label = data_synth.render_clean(
            data_synth.Scene(torus=c.scan.truth, camera=c.scan.camera))
        own_depth, _ = _render_clean(data_synth.Scene(torus=c.scan.truth, camera=c.scan.camera))
        same = np.array_equal(np.isnan(ref_depth), np.isnan(own_depth))
        dz = float(np.nanmax(np.abs(ref_depth - own_depth)))
        print(f"- renderer check (jit vs data_synth.render_clean, one scan): hit masks "
              f"{'identical' if same else 'DIFFER'}, max |dz| {dz:.2e} m\n")
        if peers:
            scipy_fit(np.asarray(c.scan.points()), False)  # imports and caches outside timing
        print("## torusfit\n")
        _header(["family", "scans", "success", "converged", "centre/size", "axis deg", "R", "r1",
                 "r2", "s/fit (warm)", "RMS / CRB", "RMS / truth-start", "widened"])
    records = {}
    for name, fam in selected.items():
        rec = run_family(name, fam, n, peers, cgal_reason is None, log, args.seed)
        records[name] = rec
        _print_family_row(fam, rec)

    many = {}
    for name, rec in records.items():
        many[name] = fit_many_seconds(rec.scans, FAMILIES[name].model)
    if any(v is not None for v in many.values()):
        print(f"\n## fit_many: the same scans in one call, from one thread per core "
              f"({cores()} here)\n")
        _header(["family", "scans", "s/scan (fit_many, warm)", "median s/fit alone", "ratio"])
        for name, v in many.items():
            if v is not None:
                alone = float(np.nanmedian(records[name].secs["torusfit"]))
                print(f"| {FAMILIES[name].label} | {len(records[name].scans)} | {v:.3f} | {alone:.3f} | "
                      f"{v / alone:.2f} |")

    all_ok = [ok for rec in records.values() for ok in rec.ok["torusfit"]]
    if records and peers:
        print("\n## Peers, on the same scans\n")
        _header(["family", "method", "scans", "success", "centre/size", "axis deg", "R", "r",
                 "s/fit", "s/fit / torusfit's", "RMS / truth-start"])
        for name, rec in records.items():
            _print_peer_rows(FAMILIES[name], rec, cgal_reason)

    big = None
    if not args.quick and not args.no_big and (not args.only or "640" in args.only):
        big = run_big(peers, args.repeats, log)

    print("\n## Targets\n")
    if records:
        total = len(all_ok)
        print(f"- success overall {np.mean(all_ok):.1%} of {total} scans (target >= 97%): "
              f"{'met' if np.mean(all_ok) >= 0.97 else 'MISSED'}")
        for name, rec in records.items():
            fam = FAMILIES[name]
            if fam.gaussian:
                r = _rms_ratio(rec.z["torusfit"], rec.z_truth["torusfit"])
                if r[0] is not None:
                    print(f"- {fam.label}: RMS / truth-start {r[0]:.2f}, worst {r[1]:.2f} "
                          f"({r[2]}) (target <= 1.2): {'met' if r[1] <= 1.2 else 'MISSED'}")
                r = _rms_ratio(rec.z_points, rec.z_points_truth)
                if rec.z_points and r[0] is not None:
                    print(f"  - against the point-to-surface fit started at the truth (the same "
                          f"estimator, without the rays): {r[0]:.2f}, worst {r[1]:.2f} ({r[2]})")
        secs = [s for rec in records.values() for s in rec.secs["torusfit"] if math.isfinite(s)]
        med = float(np.median(secs))
        worst = max((float(np.nanmedian(rec.secs["torusfit"])), FAMILIES[k].label)
                    for k, rec in records.items())
        print(f"- median s/fit (warm, 160 x 120) {med:.3f} s over all families, slowest family "
              f"{worst[0]:.3f} s ({worst[1]}) (target <= 0.05): "
              f"{'met' if worst[0] <= 0.05 else 'MISSED'}")
    done = {k: v for k, v in many.items() if v is not None}
    if done:
        slow = max((v, FAMILIES[k].label) for k, v in done.items())
        print(f"- through fit_many (several scans at once, one thread per core): slowest family "
              f"{slow[0]:.3f} s per scan ({slow[1]}) (target <= 0.05 per scan): "
              f"{'met' if slow[0] <= 0.05 else 'MISSED'}")
    if big is not None:
        print(f"- 640 x 480 warm {big['warm']:.3f} s (target <= 0.15): "
              f"{'met' if big['warm'] <= 0.15 else 'MISSED'}")
        for what, secs in big["scipy"].items():
            sp = secs / big["warm"]
            print(f"- 640 x 480 vs {what}: {sp:.2f}x faster (scipy {secs:.3f} s; target "
                  f">= 3x): {'met' if sp >= 3 else 'MISSED'}")
        print(f"- new process to first result {big['first']:.1f} s (target <= 6 s): "
              f"{'met' if big['first'] <= 6 else 'MISSED'}; later processes (the program "
              f"store) {big['cached']:.1f} s: {'met' if big['cached'] <= 6 else 'MISSED'}")

    failures = [f for rec in records.values() for f in rec.failures]
    if failures:
        print("\n## torusfit failures\n")
        for f in failures:
            print(_describe_failure(f))
    skipped = sum(rec.skipped for rec in records.values())
    if skipped:
        print(f"\n- seeds skipped (fewer than {MIN_TORUS_PIXELS} torus pixels): {skipped}")
    print(f"\n(total benchmark wall time {time.perf_counter() - t_start:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
