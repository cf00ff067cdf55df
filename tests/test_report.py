"""torusfit.report.save_report: a legible PNG for a real fit, one row per view, clear errors."""

import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

import data_synth
import optimistix as optx
import torusfit
from torusfit import Torus
from torusfit._fit._result import FLAG_ILL_CONDITIONED
from torusfit.io import Scan
from torusfit.report import DPI, MAX_VIEWS, WIDTH_PX, report_height_px, save_report


def _result(scan, torus, *, converged=True, flags=0):
    """A FitResult for ``torus`` on ``scan``, as fit_scan would return it.

    Made by hand rather than by torusfit.fit: compiling the fitter alone takes
    about a minute on two cores, and test_fit tests the fitter. The report only
    reads the result's fields, which are filled here as the solver fills them.
    """
    o, d = scan.rays()
    hit = torusfit.intersect(torus, o, d)
    r = np.where(np.asarray(hit.hit), np.asarray(scan.depth) - np.asarray(hit.t), np.nan)
    valid = np.isfinite(r)
    inliers = valid & (np.abs(np.where(valid, r, 0)) < 0.003)
    rms = float(np.sqrt(np.mean(r[inliers] ** 2)))
    stderr = jnp.asarray([1e-4, 2e-4, 1e-4, 1e-3, 1e-3, 2e-4, 1e-4])
    return torusfit.FitResult(
        torus=Torus(torus.center, torus.axis, torus.R, torus.r1, torus.r1),
        covariance=jnp.diag(stderr**2),
        stderr=stderr,
        converged=jnp.asarray(converged),
        status=jnp.asarray(optx.RESULTS.successful._value, jnp.int32),
        flags=jnp.asarray(flags, jnp.int32),
        iterations=jnp.asarray(14, jnp.int32),
        rms=jnp.asarray(rms),
        scale=jnp.asarray(rms),
        inliers=jnp.asarray(inliers),
        seconds=jnp.asarray(0.5),
    )


@pytest.fixture(scope="module")
def fitted():
    scan = data_synth.synth("random", seed=0)  # 80x60, 1 mm noise, a full circular torus
    t = scan.truth
    # a slightly wrong radius, so the residual has structure
    near = Torus(t.center, t.axis, t.R * 1.01, t.r1, t.r1)
    return scan, _result(scan, near)


def _pixels(path):
    with Image.open(path) as im:
        return im.size, np.asarray(im.convert("L"), np.float64)


def _has_colour(path, rgb, n=200):
    """At least ``n`` pixels of (nearly) this colour: the status badge is drawn."""
    with Image.open(path) as im:
        px = np.asarray(im.convert("RGB"), np.int64)
    return int(np.sum(np.all(np.abs(px - np.asarray(rgb)) < 6, -1))) >= n


def test_report_is_a_png_of_the_promised_size_and_not_blank(fitted, tmp_path, capsys):
    scan, res = fitted
    pyplot_before = "matplotlib.pyplot" in sys.modules
    path = save_report(tmp_path / "sub" / "fit", scan, res, title="random torus, seed 0")
    assert path == tmp_path / "sub" / "fit.png" and path.is_file()
    size, grey = _pixels(path)
    assert size == (WIDTH_PX, report_height_px(1))
    # Drawn, not blank: varied pixels, and a good part of the page is not background.
    assert grey.std() > 20
    assert np.mean(grey < 245) > 0.15
    # No console output (the summary table is drawn, not printed) and no pyplot,
    # so the caller's backend and figures are untouched.
    assert capsys.readouterr().out == ""
    assert ("matplotlib.pyplot" in sys.modules) == pyplot_before
    assert _has_colour(path, (0x1A, 0x96, 0x41))  # green "CONVERGED"
    assert not _has_colour(path, (0xD7, 0x19, 0x1C))


def test_a_failed_fit_says_so(tmp_path):
    # A plane seen head-on, and a "fit" far off it: most pixels are missed by the model.
    scan = data_synth.synth("random", seed=0)
    plane = Scan(depth=np.full(scan.depth.shape, 2.0, np.float32), camera=scan.camera,
                 meta={"description": "a plane"})
    t = scan.truth
    res = _result(plane, t, converged=False, flags=FLAG_ILL_CONDITIONED)
    path = save_report(tmp_path / "plane.png", plane, res)
    size, grey = _pixels(path)
    assert size == (WIDTH_PX, report_height_px(1)) and grey.std() > 20
    assert _has_colour(path, (0xD7, 0x19, 0x1C))  # red "NOT CONVERGED"


def test_multi_view_report_has_a_row_per_view(fitted, tmp_path):
    scan1, res1 = fitted
    scan = data_synth.synth("random", seed=0, views=2)
    # The same torus seen twice: the single-view fit's torus, inliers in (V, H, W).
    res = eqx.tree_at(lambda r: r.inliers, res1, jnp.asarray(np.isfinite(scan.depth)))
    path = save_report(tmp_path / "two.png", scan, res)
    size, grey = _pixels(path)
    assert size == (WIDTH_PX, report_height_px(2)) and size[1] > report_height_px(1)
    assert grey.std() > 20
    assert report_height_px(MAX_VIEWS + 3) == report_height_px(MAX_VIEWS)
    assert WIDTH_PX % DPI == 0


def test_bad_input_is_a_clear_value_error(fitted, tmp_path):
    scan, res = fitted
    # a result from another scan: inliers (60, 80) against a (2, 60, 80) depth
    two = data_synth.synth("random", seed=0, views=2)
    with pytest.raises(ValueError, match=r"inliers has shape \(60, 80\).*\(2, 60, 80\)"):
        save_report(tmp_path / "x.png", two, res)
    # a result of a flat (points) fit
    flat = eqx.tree_at(lambda r: r.inliers, res, res.inliers.reshape(-1))
    with pytest.raises(ValueError, match="inliers has shape"):
        save_report(tmp_path / "x.png", scan, flat)
    with pytest.raises(ValueError, match="torusfit.io.Scan"):
        save_report(tmp_path / "x.png", np.asarray(scan.depth), res)
    with pytest.raises(ValueError, match="FitResult"):
        save_report(tmp_path / "x.png", scan, res.torus)
    batched = jax.tree.map(lambda x: jnp.stack([x, x]), res)  # as fit_many gives
    with pytest.raises(ValueError, match="single fit"):
        save_report(tmp_path / "x.png", scan, batched)
    assert not (tmp_path / "x.png").exists()


def test_import_torusfit_does_not_import_matplotlib():
    code = "import sys, torusfit, torusfit.report; assert 'matplotlib' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
