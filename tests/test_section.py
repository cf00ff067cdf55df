"""The section test: a circular fit whose data call for an elliptical section
is flagged, not reported with standard errors that describe the wrong shape.

The statistic is checked on points sampled from the parametric surface of
known tori (not from the test's own foot points): standard normal under a
circular section, and its one-step estimate of ``r2 / r1`` on a slightly
elliptical one; then end to end, through ``fit`` and ``fit_points``.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

import data_synth
import torusfit
from torusfit import Torus
from torusfit._fit._result import FLAG_NOT_CIRCULAR
from torusfit._fit._section import SECTION_Z, section_test


def _pose(rng):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    e1 = np.cross(axis, rng.normal(size=3))
    e1 /= np.linalg.norm(e1)
    return rng.uniform(-1, 1, 3), axis, e1, np.cross(axis, e1)


def _surface(center, axis, e1, e2, R, r1, r2, n, rng):
    """Points of the torus's parametric surface, and their outward normals."""
    theta, phi = rng.uniform(0, 2 * np.pi, (2, n))
    radial = np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2
    X = center + (R + r1 * np.cos(phi))[:, None] * radial + (r2 * np.sin(phi))[:, None] * axis
    normal = (np.cos(phi) / r1)[:, None] * radial + (np.sin(phi) / r2)[:, None] * axis
    return X, normal / np.linalg.norm(normal, axis=1, keepdims=True)


def _measured(X, normal, sigma, rng, rays):
    """Noisy measurements of surface points ``X``: along rays from a camera
    (depth noise ``sigma`` in units of ``t``; directions of random length,
    facing the surface) or along the normals (point clouds)."""
    if not rays:
        return X + sigma * rng.normal(size=len(X))[:, None] * normal, None
    d = -normal + 0.6 * rng.normal(size=X.shape)  # incidence spread round the normal
    d *= rng.uniform(0.5, 2.0, (len(X), 1)) / np.linalg.norm(d, axis=1, keepdims=True)
    t = rng.uniform(1.0, 3.0, len(X))
    o = X - t[:, None] * d
    return o + (t + sigma * rng.normal(size=len(X)))[:, None] * d, d


@pytest.mark.parametrize("rays", [True, False], ids=["depth", "points"])
def test_the_score_is_standard_normal_for_a_circular_section(rays):
    # At the true circular torus (the test projects the circular parameters'
    # part out of the residuals, so it equals the one at the linearised
    # optimum), over 400 noise draws of 300 measurements each.
    rng = np.random.default_rng(11)
    z = []
    for _ in range(400):
        center, axis, e1, e2 = _pose(rng)
        R = rng.uniform(0.2, 1.0)
        r = R * rng.uniform(0.1, 0.6)
        X, normal = _surface(center, axis, e1, e2, R, r, r, 300, rng)
        sigma = 1e-3 * (R + r)
        P, d = _measured(X, normal, sigma, rng, rays)
        z.append(section_test(Torus(center, axis, R, r, r), P, np.ones(len(P), bool), sigma, d)[0])
    z = np.asarray(z)
    assert np.all(np.isfinite(z))
    # The mean's standard error is 0.05, the standard deviation's 0.035.
    assert abs(z.mean()) < 0.2 and 0.88 < z.std() < 1.12, (z.mean(), z.std())
    assert np.abs(z).max() < SECTION_Z


@pytest.mark.parametrize("rays", [True, False], ids=["depth", "points"])
@pytest.mark.parametrize("ratio", [0.98, 1.03])
def test_the_one_step_ratio_is_the_true_sections_and_the_score_rejects_a_circle(rays, ratio):
    # Elliptical truths (r2 = ratio * r1) seen from all sides with noise of
    # 1e-4 of the size, the test made at the circular torus of the same
    # centre, axis, R and r1: the surface lies r1 (ratio - 1) sin(phi)^2
    # beyond it along the normal, which one step of the elliptical model
    # undoes to first order in (ratio - 1).
    rng = np.random.default_rng(3)
    center, axis, e1, e2 = _pose(rng)
    R, r1 = 0.5, 0.15
    X, normal = _surface(center, axis, e1, e2, R, r1, ratio * r1, 2000, rng)
    sigma = 1e-4 * (R + r1)
    P, d = _measured(X, normal, sigma, rng, rays)
    # The noise scale a fit of the circle would report: its distances' RMS.
    y = (P - center) @ axis
    rho = np.linalg.norm(P - center - y[:, None] * axis, axis=1)
    scale = float(np.sqrt(np.mean((np.hypot(rho - R, y) - r1) ** 2)))
    z, got = section_test(Torus(center, axis, R, r1, r1), P, np.ones(len(P), bool), scale, d)
    assert abs(got - ratio) < 0.1 * abs(ratio - 1), (got, ratio)
    assert abs(z) > 2 * SECTION_Z and np.sign(z) == np.sign(ratio - 1), z


def test_the_score_is_the_same_for_a_moved_scaled_torus_and_its_flipped_axis():
    rng = np.random.default_rng(5)
    center, axis, e1, e2 = _pose(rng)
    X, normal = _surface(center, axis, e1, e2, 0.4, 0.1, 0.104, 500, rng)
    P, d = _measured(X, normal, 1e-3, rng, True)
    z, ratio = section_test(Torus(center, axis, 0.4, 0.1, 0.1), P, np.ones(500, bool), 1e-3, d)
    # A rotation, a translation and a scale of 7 (the noise with it), and -A.
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    shift, k = rng.normal(size=3) * 100, 7.0
    moved = Torus(k * (q @ center) + shift, -(q @ axis), 0.4 * k, 0.1 * k, 0.1 * k)
    z2, ratio2 = section_test(moved, k * P @ q.T + shift, np.ones(500, bool), 7e-3, d @ q.T)
    assert z2 == pytest.approx(z, rel=1e-6) and ratio2 == pytest.approx(ratio, rel=1e-9)


def test_too_few_rows_give_no_verdict():
    t = Torus([0.0, 0, 0], [0.0, 0, 1], 1.0, 0.3, 0.3)
    P = np.array([[1.3, 0.0, 0.0]] * 10)
    assert all(math.isnan(x) for x in section_test(t, P, np.ones(10, bool), 1e-3))
    assert all(math.isnan(x) for x in section_test(t, P, np.ones(10, bool), 0.0))


@pytest.mark.xdist_group("float32-80x60")  # fit()'s 3072-ray program, as test_fit's 80x60 scans
def test_a_circular_fit_of_an_elliptical_scan_is_flagged():
    # data_synth's random scan 209: r2 / r1 = 1.28, 2,436 returns, Gaussian
    # noise of 1 mm. The circular fit converges in the solver to the best
    # circle, its residuals near the noise (the mismatch test passes).
    scan = data_synth.synth("random", seed=209)
    o, d = (np.asarray(x, np.float32) for x in scan.rays())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = torusfit.fit(o, d, np.asarray(scan.depth, np.float32))
    assert not bool(res.converged)
    assert int(res.flags) == FLAG_NOT_CIRCULAR, res.message
    assert "model='elliptical'" in res.message
    texts = [str(w.message) for w in caught if issubclass(w.category, torusfit.FitWarning)]
    assert len(texts) == 1 and "r2/r1 = " in texts[0], texts
    ratio = float(texts[0].split("r2/r1 = ")[1].split(",")[0])
    assert abs(ratio - float(scan.truth.r2 / scan.truth.r1)) < 0.1, ratio


def test_fit_points_flags_a_circular_fit_of_an_elliptical_cloud_and_not_of_a_circular_one():
    # As test_fit_points_recovers_a_sampled_torus (3,000 float32 points,
    # noise 0.5 mm): the same cloud with r2 = 1.1 r1, and r2 = r1.
    rng = np.random.default_rng(5)
    center, axis, e1, e2 = np.array([0.1, -0.2, 0.3]), np.array([0.0, 0.0, 1.0]), np.eye(3)[0], np.eye(3)[1]
    for r2, flagged in ((0.132, True), (0.12, False)):
        X, normal = _surface(center, axis, e1, e2, 0.4, 0.12, r2, 3000, rng)
        P, _ = _measured(X, normal, 5e-4, rng, rays=False)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", torusfit.FitWarning)
            res = torusfit.fit_points(P.astype(np.float32))
        assert bool(int(res.flags) & FLAG_NOT_CIRCULAR) == flagged, res.message
        assert bool(res.converged) == (not flagged), res.message
