"""Large planes set aside before a fit: tables, walls, occluding boards.

The scans come from data_synth, whose label image says which pixels are the
torus (0) and which another surface (1), so the mask is checked pixel by
pixel against the scene, not against the detector's own output.
"""

from __future__ import annotations

import math
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

import data_synth
import torusfit
from torusfit._fit._api import N_NORMALS, _normals_at_pixels, _pixel_sample
from torusfit._fit._planes import plane_pixels


def _mask(scan, **kwargs):
    # As fit() calls it: normals at a sample of N_NORMALS pixels, distances at all.
    o, d = (jnp.asarray(x, jnp.float32) for x in scan.rays())
    depth = np.asarray(scan.depth, np.float32)
    valid = np.isfinite(depth)
    sample, first = _pixel_sample(valid, min(N_NORMALS, valid.size))
    rows, cols = np.divmod(sample, depth.shape[1])
    _, N, has_n = _normals_at_pixels(o, d, jnp.asarray(depth), rows, cols)
    has_n = np.asarray(has_n) & first
    P = np.asarray(o) + np.where(valid, depth, 0)[..., None] * np.asarray(d)
    ranges = np.where(valid, depth * np.linalg.norm(np.asarray(d), axis=-1), 0)
    mask, planes = plane_pixels(P, valid, sample, np.asarray(N), np.asarray(has_n), ranges=ranges,
                                image=True, **kwargs)
    label = np.asarray(scan.label)
    return mask, planes, valid & (label == 0), valid & (label > 0)


@pytest.mark.parametrize(
    "preset, seed, options",
    [
        ("o_ring", 0, dict(background=True)),  # a table filling 98% of the image, close range
        ("tyre", 1, dict(background=True)),  # a floor to the horizon, Kinect noise growing as z^2
        ("pipe_elbow", 0, dict(background=True)),  # a wall behind
        ("random", 3, dict(visible=1 / 3)),  # a board in front, hiding two thirds of the torus
    ],
)
def test_planes_are_found_and_the_torus_is_spared(preset, seed, options):
    scan = data_synth.synth(preset, seed=seed, **options)
    mask, planes, torus, other = _mask(scan)
    assert 1 <= len(planes) <= 2
    assert np.sum(mask & other) >= 0.98 * np.sum(other), (np.sum(mask & other), np.sum(other))
    # Where a torus rests on the plane, its pixels within the plane's noise
    # of it go too (1% of the tyre's, at 2.7 m with Kinect noise).
    assert np.sum(mask & torus) <= 0.02 * np.sum(torus), (np.sum(mask & torus), np.sum(torus))


def test_a_boards_outlier_returns_go_with_it():
    # 30% of all returns, the board's too, at a wrong depth along their ray
    # (0.5-1.5 times the true one): the board's outliers are set aside with
    # it (the neighbour rule, repeated), or beside a small torus they
    # outnumber it and the start has a majority of outliers.
    scene = data_synth.make_scene("random", 3, visible=1 / 3)
    scene = scene.replace(noise=tuple(scene.noise) + (data_synth.Outliers(0.3),))
    scan = data_synth.render(scene, 3)
    mask, planes, torus, other = _mask(scan)
    assert 1 <= len(planes) <= 2
    assert np.sum(other & ~mask) <= 0.02 * np.sum(other), (np.sum(other & ~mask), np.sum(other))
    assert np.sum(mask & torus) <= 0.02 * np.sum(torus), (np.sum(mask & torus), np.sum(torus))


@pytest.mark.parametrize(
    "preset, seed",
    [
        ("o_ring", 1),  # a thin tube seen from above: at this noise most of it is within noise of a plane
        ("tyre", 0),
        ("random", 0),
        ("elliptical", 0),
        ("pipe_elbow", 1),
    ],
)
def test_a_torus_alone_is_not_a_plane(preset, seed):
    scan = data_synth.synth(preset, seed=seed)
    mask, planes, torus, other = _mask(scan)
    assert not np.any(other)
    assert planes == [] and not np.any(mask)


def test_a_scan_of_only_a_plane_keeps_it():
    # Nothing would be left to fit: the plane stays, for the start's degeneracy test.
    W, H, f = 120, 90, 100.0
    u, v = np.meshgrid(np.arange(W) - W / 2, np.arange(H) - H / 2)
    d = np.stack([u / f, v / f, np.ones_like(u)], -1)
    n = np.array([0.2, -0.3, 1.0]) / math.sqrt(1.13)
    depth = 1.5 / (d @ n) + np.random.default_rng(0).normal(0, 1e-3, u.shape)
    P = d * depth[..., None]
    sample = np.arange(u.size)
    mask, planes = plane_pixels(P, np.ones(u.shape, bool), sample, np.tile(n, (u.size, 1)),
                                np.ones(u.size, bool), image=True)
    assert planes == [] and not np.any(mask)


def test_fit_through_an_occluding_board():
    # Two thirds of the torus behind a board that is in the data (90% of the
    # returns, with 2% outliers): the board is set aside, the torus fitted.
    scan = data_synth.synth("random", seed=3, visible=1 / 3)
    o, d = (x.astype(jnp.float32) for x in scan.rays())
    depth = np.asarray(scan.depth, np.float32)
    label = np.asarray(scan.label)
    assert np.sum(label == 1) > 4 * np.sum(label == 0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", torusfit.FitWarning)
        res = torusfit.fit(o, d, depth)
    assert bool(res.converged), res.message
    t, tr = res.torus, scan.truth
    size = float(tr.R + tr.r1)
    assert float(jnp.linalg.norm(t.center - tr.center)) < 0.01 * size
    assert math.degrees(math.acos(min(1.0, abs(float(jnp.dot(t.axis, tr.axis)))))) < 1
    assert abs(float(t.R / tr.R) - 1) < 0.02 and abs(float(t.r1 / tr.r1) - 1) < 0.03
    inl = np.asarray(res.inliers)
    assert not np.any(inl & (label == 1))
    assert np.sum(inl & (label == 0)) > 0.8 * np.sum(np.isfinite(depth) & (label == 0))


@pytest.mark.xdist_group("float32-elliptical-120x90")  # shares its program with test_fit's
def test_a_flat_tubes_top_taken_for_a_plane_is_fitted_after_all():
    # The benchmark's elliptical scan 8 (r2/r1 = 0.68, seen from above at
    # 0.6 m), here at 120x90 in float32 (compiling a third of the time of
    # 160x120 in float64): the tube's flat top passes the plane tests
    # (41% of the returns). The torus fitted to the rest explains those
    # returns, so the fit is repeated with them; without that it used 59%
    # of the returns (and at 160x120 missed the truth-started fit's optimum
    # by up to 6 Cramer-Rao sigmas).
    from torusfit._bench.fit import crb, make_case, param_errors

    case = make_case("elliptical", 8, resolution=(120, 90))
    mask, _, torus_px, _ = _mask(case.scan)
    assert np.sum(mask & torus_px) > 0.3 * np.sum(torus_px)  # the case this test is about
    o, d = case.scan.rays()
    depth = np.asarray(case.scan.depth, np.float32)
    res = torusfit.fit(np.asarray(o, np.float32), np.asarray(d, np.float32), depth, model="elliptical")
    assert bool(res.converged), res.message
    valid = np.isfinite(depth)
    assert np.sum(np.asarray(res.inliers) & valid) > 0.95 * np.sum(valid)
    cov, _ = crb(case, True)
    z = param_errors(res.torus, case.scan.truth, True) / np.sqrt(np.diag(cov))
    assert np.all(np.abs(z) < 4), z


@pytest.mark.xdist_group("float32-elliptical-120x90")
def test_a_reclaimed_top_refits_from_a_fresh_start_too():
    # data_synth's elliptical scan 103 (r2/r1 = 0.4, 160x120): its flat top is
    # set aside as a plane, and the torus fitted to the rest has r2 15% short.
    # Refitted with the top from there, it stopped in a minimum 13% short, 94
    # standard errors off; a fit from a fresh start on all the returns
    # reaches the truth's minimum at a lower robust cost, and is kept.
    scan = data_synth.synth("elliptical", seed=103)
    mask, _, _, _ = _mask(scan)
    assert mask.any()  # a plane is set aside: the case this test is about
    o, d = scan.rays()
    res = torusfit.fit(np.asarray(o, np.float32), np.asarray(d, np.float32),
                       np.asarray(scan.depth, np.float32), model="elliptical")
    assert bool(res.converged), res.message
    err = data_synth.errors(res.torus, scan.truth)
    assert abs(err["r2"]) < 0.01 and abs(err["r1"]) < 0.01 and err["center"] < 0.002, err
