"""torusfit.fit: recovery of known tori, uncertainty, backends, bad input."""

import functools
import math
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import data_synth
import torusfit
from torusfit import Torus
from torusfit._bench.fit import make_case
from torusfit._fit import _solve
from torusfit._fit._result import FLAG_MISMATCH

# coarse= for fit_core: no coarse first pass, so both passes run in one loop
# and the solve is traced and compiled once (the test's time is compiling).
ONE_LOOP = 1 << 30


def _errors(result, truth):
    t = result.torus
    axis_deg = math.degrees(math.acos(min(1.0, abs(float(jnp.dot(t.axis, truth.axis))))))
    size = float(truth.R + max(truth.r1, truth.r2))
    return dict(
        center=float(jnp.linalg.norm(t.center - truth.center)) / size,
        axis_deg=axis_deg,
        R=abs(float(t.R / truth.R) - 1),
        r1=abs(float(t.r1 / truth.r1) - 1),
        r2=abs(float(t.r2 / truth.r2) - 1),
    )


# Tests fitting 80x60 float32 scans padded to fit()'s 3072-ray program run on
# one xdist worker, which compiles that program once (pyproject: loadgroup).
SHARED_F32 = pytest.mark.xdist_group("float32-80x60")


def _check_automatic_fit(res, scan, model):
    """What every automatic fit must get right: convergence, the truth
    within the benchmark's tolerances and the reported errors, and the
    conventions (float32 kept, the axis facing the camera, inliers in image
    shape, one name per parameter, the summary)."""
    assert res.torus.center.dtype == jnp.float32
    assert bool(res.converged), res.message
    err = _errors(res, scan.truth)
    assert err["center"] < 0.01 and err["axis_deg"] < 1 and err["R"] < 0.02
    assert err["r1"] < 0.03 and err["r2"] < 0.03, err
    # The reported uncertainty is consistent with the actual error.
    tr = scan.truth
    truth = np.array([*np.asarray(tr.center), float(tr.R), float(tr.r1)])
    got = np.array([*np.asarray(res.torus.center), float(res.torus.R), float(res.torus.r1)])
    z = (got - truth) / np.asarray(res.stderr)[[0, 1, 2, 5, 6]]
    assert np.all(np.abs(z) < 6), z
    # Conventions: the axis faces the camera; inliers are in image shape.
    cam = np.asarray(scan.rays()[0][0, 0])
    assert float(jnp.dot(res.torus.axis, jnp.asarray(cam) - res.torus.center)) >= 0
    assert res.inliers.shape == scan.depth.shape
    assert len(res.names) == len(res.stderr) == (8 if model == "elliptical" else 7)
    text = res.summary()
    assert "R" in text and "std. error" in text


# (The elliptical model's automatic fit is checked on the 120x90 scans of
# test_an_elliptical_fit_without_a_start_reaches_the_truth_started_optimum,
# whose program another test shares.)
@SHARED_F32
@pytest.mark.parametrize("speckles", [False, True])
def test_fit_recovers_a_random_scan_without_a_start(speckles):
    scan = data_synth.synth("random", seed=0)  # 80x60, Gaussian noise 1 mm
    assert not scan.truth.is_segment
    o, d = scan.rays()
    # float32, JAX's default (the test session has x64 on, so say it).
    res = torusfit.fit(o.astype(jnp.float32), d.astype(jnp.float32),
                       np.asarray(scan.depth, np.float32), remove_speckles=speckles)
    _check_automatic_fit(res, scan, "circular")


@SHARED_F32
def test_the_core_made_while_the_start_is_found_is_the_one_the_fit_calls(monkeypatch):
    # fit() makes the fitting core's program in a thread of its own while
    # it finds the start (the two compilations overlap in a new process):
    # that program must be the one the fit then calls, not a near miss
    # compiled in vain beside it.
    from torusfit._fit import _api

    core = _api.fit_core
    keys, preparing = {"made": [], "called": []}, []
    key_of, prepare = core._key, _api._prepare_core

    def spy(*a, **k):
        found = key_of(*a, **k)
        keys["made" if preparing else "called"].append(found[0])
        return found

    def prepare_spied(*a, **k):
        preparing.append(True)
        try:
            thread = prepare(*a, **k)
        finally:
            preparing.clear()
        if thread is not None:
            thread.join()
        return thread

    monkeypatch.setattr(core, "_key", spy)
    monkeypatch.setattr(_api, "_prepare_core", prepare_spied)
    scan = data_synth.synth("random", seed=0)
    o, d = scan.rays()
    res = torusfit.fit(o.astype(jnp.float32), d.astype(jnp.float32), np.asarray(scan.depth, np.float32))
    assert bool(res.converged), res.message
    assert len(keys["made"]) == 1 and keys["made"][0] in keys["called"], keys


@SHARED_F32
def test_not_a_torus_is_not_a_confident_fit():
    # A plane in front of the camera: the fit must not claim success.
    cam = torusfit.Camera.look_at([0.0, 0.0, 2.0], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], width=80,
                                  height=60, hfov=math.radians(50.0))
    o, d = (x.astype(jnp.float32) for x in cam.rays())
    t = (0.0 - o[..., 2]) / d[..., 2]
    rng = np.random.default_rng(0)
    depth = (np.asarray(t) + 0.001 * rng.normal(size=t.shape)).astype(np.float32)
    depth[:22] = np.nan  # 3040 returns: the 3072-ray program of the tests above and below
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = torusfit.fit(o, d, depth)
    assert not bool(res.converged)
    assert any(issubclass(w.category, torusfit.FitWarning) for w in caught)
    assert res.message


@pytest.mark.xdist_group("float32-elliptical-120x90")  # with test_planes' 160x120 elliptical scan
def test_a_tall_sections_automatic_fit_reaches_the_truth():
    # data_synth's elliptical scan 62, a tube 2.4 times as tall as wide
    # (1,846 returns): polished from their circular sections, the start's
    # hypotheses all became sections of r1 / R 0.99, degenerate, and the fit
    # from there was 88 degrees off. The start polishes the sections'
    # ellipses as well.
    scan = data_synth.synth("elliptical", seed=62)
    o, d = (np.asarray(x, np.float32) for x in scan.rays())
    res = torusfit.fit(o, d, np.asarray(scan.depth, np.float32), model="elliptical")
    assert bool(res.converged), res.message
    err = data_synth.errors(res.torus, scan.truth)
    assert err["center"] < 1e-3 and err["axis"] < 0.1 and max(abs(err[k]) for k in ("R", "r1", "r2")) < 5e-3, err


@pytest.mark.xdist_group("float32-elliptical-120x90")
def test_a_degenerate_starts_verdict_is_withdrawn_where_the_fit_explains_the_data(monkeypatch):
    # data_synth's elliptical scan 82 (a tube 2.2 times as tall as wide),
    # its start marked degenerate, as every start of such tubes was before
    # the start polished ellipses: the fit reaches the truth, its noise a
    # fifth of the simpler shapes' residual, and the verdict is withdrawn
    # (fit's SIMPLER_LIFT; test_a_cylinder_is_not_a_confident_fit is the
    # other side).
    from torusfit._fit import _api

    start = _api._start

    def degenerate(*args, **kwargs):
        torus, _, simpler = start(*args, **kwargs)
        return torus, True, simpler

    monkeypatch.setattr(_api, "_start", degenerate)
    scan = data_synth.synth("elliptical", seed=82)
    o, d = (np.asarray(x, np.float32) for x in scan.rays())
    res = torusfit.fit(o, d, np.asarray(scan.depth, np.float32), model="elliptical")
    err = data_synth.errors(res.torus, scan.truth)
    assert err["center"] < 1e-3 and max(abs(err[k]) for k in ("R", "r1", "r2")) < 5e-3, err
    assert bool(res.converged), res.message
    monkeypatch.setattr(_api, "SIMPLER_LIFT", math.inf)  # no withdrawal: flagged
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", torusfit.FitWarning)
        res = torusfit.fit(o, d, np.asarray(scan.depth, np.float32), model="elliptical")
    assert not bool(res.converged) and "the automatic start is degenerate" in res.message


def test_a_cylinder_is_not_a_confident_fit():
    # The start's tests' cylinder (radius 0.08, 1 m away, 3,861 returns): its
    # fit converges in the solver, to a torus of R = 9 whose tube is locally
    # the cylinder, and its residuals are the noise. Only the start's verdict,
    # that a simpler shape fits the data as well as a torus, keeps it from
    # claiming success; a fit that explains the data far better than the
    # simpler shapes withdraws that verdict (fit's SIMPLER_LIFT), and this
    # one must not.
    from test_init import degenerate_scans

    o, d, t = (np.asarray(x, np.float32) for x in degenerate_scans()["cylinder"])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = torusfit.fit(o, d, t)
    assert not bool(res.converged), res.message
    assert "the automatic start is degenerate" in res.message
    assert any(issubclass(w.category, torusfit.FitWarning) for w in caught)


@SHARED_F32
@pytest.mark.parametrize("restarts", [0, None])  # none, or the default number
def test_a_start_that_does_not_explain_the_data_is_replaced(monkeypatch, restarts):
    # The first automatic start lands in a wrong basin (here: forced, a
    # torus 20 times too large beside the real one). Its fit's residuals are
    # many times the depth noise between neighbouring pixels, so fresh
    # starts are drawn until one explains the data; without them the fit
    # reports that it failed.
    from torusfit._fit import _api

    scan = data_synth.synth("random", seed=0)
    o, d = (np.asarray(x, np.float32) for x in scan.rays())
    real, calls = _api.initial_guess, []

    def first_one_wrong(*args, **kwargs):
        guess, info = real(*args, **kwargs)
        calls.append(1)
        if len(calls) == 1:
            R = 20 * guess.R
            guess = Torus(guess.center - R * jnp.asarray([1.0, 0.0, 0.0], guess.R.dtype), guess.axis, R,
                          10 * guess.r1, 10 * guess.r2)
        return guess, info

    monkeypatch.setattr(_api, "initial_guess", first_one_wrong)
    if restarts is not None:
        monkeypatch.setattr(_api, "MISMATCH_RESTARTS", restarts)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", torusfit.FitWarning)
        res = torusfit.fit(o, d, np.asarray(scan.depth, np.float32))
    if restarts == 0:
        assert len(calls) == 1
        assert not bool(res.converged) and int(res.flags) & FLAG_MISMATCH, res.message
        return
    assert len(calls) >= 2
    assert bool(res.converged), res.message
    err = _errors(res, scan.truth)
    assert err["center"] < 0.01 and err["axis_deg"] < 1 and err["R"] < 0.02 and err["r1"] < 0.03, err


# Elliptical float32 fits at 120x90 (padded to 1536 rays), which compile once
# on one xdist worker; test_planes' flat-top test is in this group too.
ELLIPTICAL_120x90 = pytest.mark.xdist_group("float32-elliptical-120x90")


@ELLIPTICAL_120x90
@pytest.mark.parametrize("seed", [9, 24])
def test_an_elliptical_fit_without_a_start_reaches_the_truth_started_optimum(seed):
    # The benchmark's elliptical scans at 120x90: a ray grazing the flat top
    # of the tube, left missing by the fit, used to hold it in a false
    # minimum 1.3 (seed 9) and 1.7 (seed 24) Cramer-Rao sigmas from the
    # fit started at the truth (the continuation of missing rays had no pull
    # there; see torusfit._fit._residuals). Now the two agree.
    from torusfit._bench.fit import _full, crb, param_errors

    case = make_case("elliptical", seed, resolution=(120, 90))
    o, d = (np.asarray(x, np.float32) for x in case.scan.rays())
    depth = np.asarray(case.scan.depth, np.float32)
    auto = torusfit.fit(o, d, depth, model="elliptical")
    _check_automatic_fit(auto, case.scan, "elliptical")
    started = torusfit.fit(o, d, depth, model="elliptical", init=_full(case.scan.truth))
    assert bool(auto.converged) and bool(started.converged)
    cov, _ = crb(case, True)
    truth = case.scan.truth
    dz = (param_errors(auto.torus, truth, True) - param_errors(started.torus, truth, True)) / np.sqrt(np.diag(cov))
    assert np.all(np.abs(dz) < 0.3), dz


def test_bad_input_raises_before_tracing():
    o = np.zeros((20, 30, 3))
    d = np.ones((20, 30, 3))
    with pytest.raises(ValueError, match="no valid"):
        torusfit.fit(o, d, np.full((20, 30), np.nan))
    few = np.full((20, 30), np.nan)
    few[0, :10] = 1.0
    with pytest.raises(ValueError, match="at least 50"):
        torusfit.fit(o, d, few)
    with pytest.raises(ValueError, match="origins"):
        torusfit.fit(np.zeros((20, 31, 3)), d, np.ones((20, 30)))
    with pytest.raises(ValueError, match="directions"):
        torusfit.fit(o, np.ones((20, 30, 2)), np.ones((20, 30)))
    for kwargs, word in [(dict(model="square"), "model"), (dict(loss="l1"), "loss"),
                         (dict(solver="bfgs"), "solver"), (dict(backend="scipy"), "backend"),
                         (dict(backend="jaxopt", solver="dogleg"), "jaxopt"),
                         (dict(max_steps=0), "max_steps"), (dict(remove_planes="no"), "remove_planes"),
                         (dict(remove_speckles=1), "remove_speckles"), (dict(loss_scale=0.0), "loss_scale"),
                         (dict(loss_scale=-1.0), "loss_scale"), (dict(loss_scale=np.nan), "loss_scale"),
                         (dict(loss_scale="1"), "loss_scale"), (dict(key="seed"), "key"),
                         (dict(devices="cpu"), "devices")]:
        with pytest.raises(ValueError, match=word):
            torusfit.fit(o, d, np.ones((20, 30)), **kwargs)
    with pytest.raises(ValueError, match="loss_scale"):
        torusfit.fit_points(np.zeros((100, 3)), loss_scale=-1.0)
    # Nested lists reach the same checks as arrays.
    with pytest.raises(ValueError, match="at least 50"):
        torusfit.fit(o.tolist(), d.tolist(), few.tolist())
    with pytest.raises(TypeError, match="Scan"):
        torusfit.fit_scan(few)
    with pytest.raises(ValueError, match="init"):
        torusfit.fit(o, d, np.ones((20, 30)), init="torus")
    with pytest.raises(ValueError, match="points"):
        torusfit.fit_points(np.zeros((100, 2)))
    with pytest.raises(TypeError, match="fit: inputs must be real"):
        torusfit.fit(o, d, np.ones((20, 30), complex))
    with pytest.raises(TypeError, match="fit_points: inputs must be real"):
        torusfit.fit_points(np.zeros((100, 3), complex))
    cloud = np.random.default_rng(0).normal(size=(200, 3))
    with pytest.raises(ValueError, match="normals are finite"):
        torusfit.fit_points(cloud, normals=np.full((200, 3), np.nan))
    with pytest.raises(ValueError, match="coarse"):
        torusfit.fit_core((jnp.zeros((60, 3)), jnp.ones((60, 3)), jnp.ones(60)), jnp.ones(60, bool),
                          Torus.circular([0.0, 0, 0], [0, 0, 1.0], 1.0, 0.2), jax.random.key(0), coarse=0)
    with pytest.raises(ValueError, match="noise must be a scalar"):
        torusfit.fit_core((jnp.zeros((60, 3)), jnp.ones((60, 3)), jnp.ones(60)), jnp.ones(60, bool),
                          Torus.circular([0.0, 0, 0], [0, 0, 1.0], 1.0, 0.2), jax.random.key(0), noise=jnp.ones(3))


def test_an_int_key_is_a_seed():
    from torusfit._fit._api import _key

    same = lambda a, b: np.array_equal(jax.random.key_data(a), jax.random.key_data(b))  # noqa: E731
    assert same(_key(7), jax.random.key(7)) and same(_key(np.int64(7)), jax.random.key(7))
    assert same(_key(None), jax.random.key(0))
    k = jax.random.key(1)
    assert _key(k) is k
    with pytest.raises(ValueError, match="key"):
        _key(True)


def _small_problem(dtype, seed=3, noise=False):
    scan = data_synth.synth("random", seed=seed, noise=noise)
    o, d = scan.rays()
    depth = np.asarray(scan.depth, np.float64)
    valid = np.isfinite(depth)
    o = np.asarray(o, np.float64)[valid][::2]
    d = np.asarray(d, np.float64)[valid][::2]
    t = depth[valid][::2]
    tr = scan.truth
    truth = Torus(*(np.asarray(x, np.float64) for x in (tr.center, tr.axis, tr.R, tr.r1, tr.r2)))
    cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return cast(o), cast(d), cast(t), jax.tree.map(cast, truth)


def test_jaxopt_backend_agrees_with_optimistix():
    # The two backends solve the same problem (the same flat parameter
    # vector, residuals, passes and robust masks) and must reach the same
    # optimum. Point residuals keep it cheap: the backend does not depend on
    # the residuals' kind, and with depth residuals jaxopt's solve (whose
    # init and step each form the Jacobian) took 26 s of compiling.
    o, d, t, truth = _small_problem(jnp.float64)
    rng = np.random.default_rng(1)
    points = o + (t + 1e-3 * rng.normal(size=t.shape))[:, None] * d
    start = Torus(truth.center + 0.01, truth.axis + jnp.array([0.02, 0, 0]), truth.R * 1.03,
                  truth.r1 * 0.97, truth.r1 * 0.97)
    valid = jnp.ones(t.shape, bool)
    # The default (robust) loss: its passes and masks go through the backend too.
    fit = functools.partial(torusfit.fit_core, (points,), valid, start, jax.random.key(0), kind="points",
                            coarse=ONE_LOOP)
    a = fit()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="JAXopt is no longer maintained", category=DeprecationWarning)
        b = fit(backend="jaxopt")
    assert bool(a.converged) and bool(b.converged), (a.message, b.message)
    np.testing.assert_array_equal(np.asarray(a.inliers), np.asarray(b.inliers))
    for x, y in zip(jax.tree.leaves(a.torus), jax.tree.leaves(b.torus)):
        np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(np.asarray(a.stderr), np.asarray(b.stderr), rtol=1e-6)


@pytest.mark.parametrize("solver", ["levenberg-marquardt", "gauss-newton"])
def test_a_solve_returns_the_residuals_and_jacobian_at_its_solution(solver):
    # The uncertainty, the inliers and the next pass's masks read the raw
    # residuals and Jacobian a solve returns: they must be those at the
    # parameters it returns, not at the point before its last step
    # (optimistix's own auxiliary output lags by one accepted step).
    # Float64 and plain least squares from a start off the optimum, so the
    # last steps are small but not zero; point residuals keep it cheap.
    from torusfit._fit import _params
    from torusfit._fit._residuals import point_residuals
    from torusfit._intersect import _components

    o, d, t, truth = _small_problem(jnp.float64)
    points = o + t[:, None] * d
    start = Torus(truth.center + 0.01, truth.axis + jnp.array([0.02, 0, 0]), truth.R * 1.03,
                  truth.r1 * 0.97, truth.r1 * 0.97)
    valid = jnp.ones(t.shape, bool)
    data = (_components(points),)
    resid = functools.partial(point_residuals, circular=True)
    theta0 = _params.to_theta(start, False)
    theta, status, steps, (J, r, modelled) = _solve._solve(
        theta0, start.axis, data, valid, valid, jnp.asarray(1.0), jnp.asarray(1.0), kind="points",
        elliptical=False, loss="linear", solver=solver, backend="optimistix", max_steps=100)
    assert int(status) == 0 and int(steps) > 2
    at = lambda th: resid(_params.from_theta(th, start.axis, False), *data, valid)  # noqa: E731
    np.testing.assert_allclose(np.asarray(r), np.asarray(at(theta)), rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(J), np.asarray(jax.jacfwd(at)(theta)), rtol=0, atol=1e-11)
    assert bool(jnp.all(modelled))  # every point has a model distance


def test_grad_of_fitted_radius_wrt_depth_matches_finite_differences():
    # Noisy depths: at a noisy optimum the residuals are not zero, so the
    # implicit adjoint's second derivatives of the intersector (and the
    # continuation) count; on exact data they drop out.
    o, d, t, truth = _small_problem(jnp.float64, noise=True)
    valid = jnp.ones(t.shape, bool)
    key = jax.random.key(0)

    def R_of(depth):
        res = torusfit.fit_core((o, d, depth), valid, truth, key, loss="linear", coarse=ONE_LOOP)
        return res.torus.R

    # Jitted: one program for the fit and its adjoint (eagerly, JAX compiles
    # the linearised and transposed pieces one by one, 45 s against 37),
    # which the finite differences call too (rather than compiling the fit
    # alone as well).
    R_and_grad = jax.jit(jax.value_and_grad(R_of))
    _, g = R_and_grad(t)
    assert np.all(np.isfinite(np.asarray(g)))
    rng = np.random.default_rng(2)
    for _ in range(2):
        v = jnp.asarray(rng.normal(size=t.shape))
        h = 1e-6
        fd = (float(R_and_grad(t + h * v)[0]) - float(R_and_grad(t - h * v)[0])) / (2 * h)
        np.testing.assert_allclose(float(jnp.dot(g, v)), fd, rtol=1e-6, atol=1e-10)


def test_grad_of_a_robust_point_fit_matches_finite_differences():
    # The default robust loss with its scale estimated, on noisy points with
    # 5% outliers: the fitted R depends on the points through every pass's
    # solution (the implicit adjoint, which takes the residuals' second
    # derivatives: they are not zero at a noisy optimum) and through the
    # scales (MAD) of the residuals each pass starts from (the held
    # residuals' derivatives). Point residuals keep it cheap; the depth
    # fit's adjoint is the same code.
    rng = np.random.default_rng(5)
    C, A = np.array([0.1, -0.2, 0.3]), np.array([0.3, 0.1, 1.0]) / np.linalg.norm([0.3, 0.1, 1.0])
    u, v = rng.uniform(0, 2 * np.pi, (2, 600))
    e1 = np.cross(A, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    radial = np.cos(u)[:, None] * e1 + np.sin(u)[:, None] * np.cross(A, e1)
    pts = C + (0.4 + 0.12 * np.cos(v))[:, None] * radial + (0.12 * np.sin(v))[:, None] * A
    pts += 0.002 * rng.normal(size=pts.shape)
    pts[:30] += 0.05 * rng.normal(size=(30, 3))
    pts = jnp.asarray(pts)
    start = Torus(jnp.asarray(C + 0.01), jnp.asarray(A), jnp.asarray(0.408), jnp.asarray(0.1164), jnp.asarray(0.1164))

    def R_of(p):
        res = torusfit.fit_core((p,), jnp.ones(p.shape[0], bool), start, jax.random.key(0), kind="points")
        return res.torus.R

    R_and_grad = jax.jit(jax.value_and_grad(R_of))
    _, g = R_and_grad(pts)
    for k in range(3):
        v = jnp.asarray(np.random.default_rng(k).normal(size=pts.shape))
        h = 1e-7
        fd = (float(R_and_grad(pts + h * v)[0]) - float(R_and_grad(pts - h * v)[0])) / (2 * h)
        np.testing.assert_allclose(float(jnp.sum(g * v)), fd, rtol=1e-4)


def test_the_reused_uncertainty_jacobian_differentiates_as_the_direct_one():
    # The uncertainty's Jacobian is the last solve's, reused; differentiated
    # (jax.grad of a standard error), _report_jacobian must give the direct
    # jacfwd's derivatives, through the torus and the data alike. (Point
    # residuals keep it cheap; a float64 jacrev of a depth fit's standard
    # error of R matched central differences to 4e-5 at stop 33, which costs
    # a minute of compiling.)
    from torusfit._fit._solve import _report_jacobian, _report_jacobian_of, _residual_fn

    resid = _residual_fn("points", False)
    rng = np.random.default_rng(4)
    torus = Torus(jnp.array([0.1, -0.2, 3.0]), jnp.array([0.2, 0.1, 1.0]), jnp.asarray(0.5), jnp.asarray(0.12),
                  jnp.asarray(0.12))
    pts = (jnp.asarray(rng.normal(size=(64, 3)) * 0.3 + np.array([0.1, -0.2, 3.0])),)
    data = tuple(tuple(p[:, i] for i in range(3)) for p in pts)
    valid = jnp.asarray(rng.random(64) > 0.1)
    J, r, _ = _report_jacobian_of(resid, False, torus, data, valid)
    d_torus = jax.tree.map(lambda x: jnp.asarray(rng.normal(size=jnp.shape(x))), torus)
    d_data = jax.tree.map(lambda x: jnp.asarray(rng.normal(size=jnp.shape(x))), data)
    reused = jax.jvp(lambda t, x: _report_jacobian(resid, False, t, x, valid, J, r), (torus, data), (d_torus, d_data))
    direct = jax.jvp(lambda t, x: _report_jacobian_of(resid, False, t, x, valid)[:2], (torus, data),
                     (d_torus, d_data))
    for a, b in zip(jax.tree.leaves(reused), jax.tree.leaves(direct)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
    # And the tangents are not those of the J, r handed in (which carry none).
    assert float(jnp.max(jnp.abs(reused[1][0]))) > 0


def test_fit_points_recovers_a_sampled_torus():
    rng = np.random.default_rng(5)
    truth = Torus(np.array([0.1, -0.2, 0.3]), np.array([0.3, 0.1, 1.0]), 0.4, 0.12, 0.12)
    u, v = rng.uniform(0, 2 * np.pi, (2, 3000))
    e1 = np.cross(np.asarray(truth.axis), [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(np.asarray(truth.axis), e1)
    radial = np.cos(u)[:, None] * e1 + np.sin(u)[:, None] * e2
    pts = (np.asarray(truth.center) + (0.4 + 0.12 * np.cos(v))[:, None] * radial
           + (0.12 * np.sin(v))[:, None] * np.asarray(truth.axis))
    pts = pts + 0.0005 * rng.normal(size=pts.shape)
    res = torusfit.fit_points(pts.astype(np.float32))
    assert bool(res.converged), res.message
    err = _errors(res, truth)
    assert err["center"] < 0.005 and err["axis_deg"] < 0.5 and err["R"] < 0.01 and err["r1"] < 0.01


def test_covariance_covers_the_truth():
    # Over 200 noise draws of one Gaussian scan, the reported 95% intervals
    # must cover the truth 90-98% of the time for every parameter.
    o, d, t, truth = _small_problem(jnp.float64, seed=0)
    o, d, t = o[::3], d[::3], t[::3]
    sigma = 2e-3
    draws = 200
    noise = jnp.asarray(np.random.default_rng(7).normal(size=(draws,) + t.shape)) * sigma
    valid = jnp.ones(t.shape, bool)
    key = jax.random.key(0)
    # One draw after another (lax.map): a vmapped solve runs until its
    # slowest lane ends (128 steps against a median of 35 here), so batches
    # of 8 took 25 s to compile and run against 19 s, all 200 at once 3.7x
    # longer.
    fit = jax.jit(lambda z: jax.lax.map(lambda dt: torusfit.fit_core((o, d, t + dt), valid, truth, key), z))
    res = fit(noise)
    converged = np.asarray(res.converged)
    assert converged.mean() >= 0.98, np.asarray(res.status)
    # Errors in the reporting basis: centre, axis angles about the basis at
    # each fitted axis, radii.
    from torusfit._fit._params import tangent_basis

    def errors(tor):
        e1, e2 = tangent_basis(tor.axis)
        a = truth.axis * jnp.sign(jnp.dot(truth.axis, tor.axis))
        return jnp.concatenate([tor.center - truth.center,
                                jnp.stack([jnp.dot(a, e1), jnp.dot(a, e2)]) * -1,
                                jnp.stack([tor.R - truth.R, tor.r1 - truth.r1])])

    err = jax.vmap(errors)(res.torus)
    inside = np.abs(np.asarray(err)) <= 1.96 * np.asarray(res.stderr)
    coverage = inside[converged].mean(0)
    print("coverage per parameter:", np.round(coverage, 3))
    assert np.all(coverage >= 0.90) and np.all(coverage <= 0.98), coverage


def test_compiled_sizes_cover_the_rays_with_little_padding():
    from torusfit._fit._api import _bucket

    counts = range(1, 70_000, 37)
    sizes = [_bucket(n) for n in counts]
    assert all(b >= max(n, 512) for n, b in zip(counts, sizes))
    assert sizes == sorted(sizes)  # a larger scan never gets a smaller program
    # At most a third of a program's work is padding (a fifth above 8,192).
    assert all(3 * (b - n) <= b for n, b in zip(counts, sizes) if n > 384)
    assert all(5 * (b - n) <= b for n, b in zip(counts, sizes) if n > 8192)
    # Few distinct compilations: nine classes up to 8,192, the intersector's
    # twelve from there to 65,536, one above.
    assert len(set(sizes)) <= 22


@SHARED_F32
def test_a_robust_fit_of_gaussian_data_is_the_least_squares_fit():
    # Under Gaussian noise without outliers the maximum-likelihood fit is
    # least squares; Cauchy's loss at its default scale keeps 95%
    # efficiency, and before the polish (the measurements within
    # _solve.POLISH_BAND robust sigmas refitted at the wider scale
    # _solve.POLISH_SCALE: 99.4%) this scan's automatic fit lay 0.35
    # standard errors from the least-squares fit started at the truth (in
    # cx; 0.16 after).
    from torusfit._bench.fit import _full

    case = make_case("clean circular", 2, resolution=(120, 90))  # 1,178 rays
    o, d = (np.asarray(x, np.float32) for x in case.scan.rays())
    depth = np.asarray(case.scan.depth, np.float32)
    auto = torusfit.fit(o, d, depth)
    ls = torusfit.fit(o, d, depth, init=_full(case.scan.truth), loss="linear")
    assert bool(auto.converged) and bool(ls.converged)
    a, b = (np.asarray(torusfit._fit._params.report_vector(r.torus, False)) for r in (auto, ls))
    se = np.asarray(ls.stderr)
    assert np.all(np.abs(a - b)[[0, 1, 2, 5, 6]] < 0.25 * se[[0, 1, 2, 5, 6]]), (a - b) / se
    ax, bx = np.asarray(auto.torus.axis, np.float64), np.asarray(ls.torus.axis, np.float64)
    angle = math.atan2(np.linalg.norm(np.cross(ax, bx)), abs(float(ax @ bx)))
    assert angle < 0.25 * float(np.min(se[3:5])), angle


@SHARED_F32
def test_coarse_first_pass_reaches_the_full_data_answer():
    # A first pass on a strided subset (coarse to fine) must not change the
    # answer: the last pass (the polish) refits all measurements from there.
    scan = data_synth.synth("random", seed=0)  # Gaussian noise, ~2800 rays
    o, d = scan.rays()
    z = np.asarray(scan.depth, np.float32).reshape(-1)
    idx = np.flatnonzero(np.isfinite(z))
    o, d = np.asarray(o, np.float32).reshape(-1, 3), np.asarray(d, np.float32).reshape(-1, 3)
    tr = scan.truth
    start = Torus(jnp.asarray(tr.center, jnp.float32) + 0.01 * float(tr.R), jnp.asarray(tr.axis, jnp.float32),
                  1.03 * float(tr.R), 0.97 * float(tr.r1), 0.97 * float(tr.r1))
    start = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), start)
    # The full-data fit as fit() runs it (padded to 3072 rays and masked: the
    # program of the tests above); the coarse-first one on the valid rays
    # alone (padding would thin its strided subset).
    from torusfit._fit._api import _run_core

    full = _run_core((o, d, z), np.isfinite(z), start, jax.random.key(0), None, None, kind="depth",
                     model="circular", loss="cauchy", solver="levenberg-marquardt", backend="optimistix",
                     max_steps=100)
    coarse = torusfit.fit_core((jnp.asarray(o[idx]), jnp.asarray(d[idx]), jnp.asarray(z[idx])),
                               jnp.ones(idx.size, bool), start, jax.random.key(0), None, coarse=512)
    assert bool(full.converged) and bool(coarse.converged), (full.message, coarse.message)
    a = np.asarray(torusfit._fit._params.report_vector(full.torus, False))
    b = np.asarray(torusfit._fit._params.report_vector(coarse.torus, False))
    # Within the float32 solver's resolution: it ends on a rejected step of
    # less than 0.2 standard errors (_solve._settle); a pass that went
    # elsewhere would be off by whole standard errors.
    tol = 2 * _solve._settle(jnp.float32)
    assert np.all(np.abs(a - b)[[0, 1, 2, 5, 6]] < tol * np.asarray(full.stderr)[[0, 1, 2, 5, 6]]), (a, b)
    # (the report vectors give the axis as angles at their own axis: compare the axes)
    # (from the cross product in float64: acos of a float32 dot product near 1
    # resolves no angle below ~3e-4 rad)
    ax, bx = np.asarray(full.torus.axis, np.float64), np.asarray(coarse.torus.axis, np.float64)
    angle = math.atan2(np.linalg.norm(np.cross(ax, bx)), float(ax @ bx))
    assert angle < tol * float(jnp.min(full.stderr[3:5])), angle


def _damped_step_reference(J, r, step_size):
    """Levenberg-Marquardt's step for trust region ``step_size``: the float64
    least-squares solution of ``[J; sqrt(lambda + ridge) I] dy = -[r; 0]``
    (NumPy's SVD-based lstsq), the ridge ``RIDGE`` of the mean diagonal of
    ``J^T J + lambda I`` without the ``LONG_ROWS`` longest rows."""
    p = J.shape[1]
    lam = 1 / step_size
    rest = J[np.argsort(-np.sum(J * J, 1))[_solve.LONG_ROWS:]]
    ridge = _solve.RIDGE * (np.trace(rest.T @ rest) + p * lam) / p
    A = np.vstack([J, np.sqrt(lam + ridge) * np.eye(p)])
    return np.linalg.lstsq(A, -np.concatenate([r, np.zeros(p)]), rcond=None)[0]


def test_damped_step_solves_the_stacked_least_squares_problem():
    # Levenberg-Marquardt's step from the Gram matrix formed at the accepted
    # point is the least-squares solution of [J; sqrt(lambda + ridge) I] dy =
    # -[r; 0], here from NumPy's SVD-based lstsq in float64.
    import lineax as lx
    import optimistix as optx

    rng = np.random.default_rng(0)
    J = rng.normal(size=(300, 7)) * np.logspace(0, 2, 7)  # unequal column scales
    r = rng.normal(size=300)
    y = jnp.zeros(7, jnp.float64)
    descent = _solve.GramDampedNewtonDescent()
    f_info = optx.FunctionInfo.ResidualJac(jnp.asarray(r), lx.MatrixLinearOperator(jnp.asarray(J)))
    state = descent.query(y, f_info, descent.init(y, f_info))
    for step_size in (1e-4, 1.0, 1e4):
        dy, result = descent.step(jnp.asarray(step_size, jnp.float64), state)
        ref = _damped_step_reference(J, r, step_size)
        assert result == optx.RESULTS.successful
        np.testing.assert_allclose(np.asarray(dy), ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())
    # A vanishing trust region is a vanishing step, not NaN.
    dy, _ = descent.step(jnp.asarray(0.0, jnp.float64), state)
    assert np.all(np.asarray(dy) == 0)


def test_huge_jacobian_rows_do_not_stall_the_float32_step():
    # A ray within rounding of tangency has depth derivatives ~1 / sqrt of
    # its discriminant: on one benchmark scan a row a million times the
    # others' held all but 1e-7 of J^T J, float32 lost the rest, and the
    # steps came out 10^4 times too short (the fit stayed at its start).
    # The longest rows are added back exactly: the float32 step is the
    # float64 least-squares step of the whole stacked system.
    import lineax as lx
    import optimistix as optx

    rng = np.random.default_rng(1)
    J = rng.normal(size=(2000, 7))
    J[0] *= 1e6
    J[1] *= 3e4
    r = rng.normal(size=2000) * 1e-3
    r[:2] = 0.5
    y = jnp.zeros(7, jnp.float32)
    descent = _solve.GramDampedNewtonDescent()
    f_info = optx.FunctionInfo.ResidualJac(jnp.asarray(r, jnp.float32),
                                           lx.MatrixLinearOperator(jnp.asarray(J, jnp.float32)))
    state = descent.query(y, f_info, descent.init(y, f_info))
    for step_size in (1e-2, 1e6):
        dy, _ = descent.step(jnp.asarray(step_size, jnp.float32), state)
        ref = _damped_step_reference(J, r, step_size)
        np.testing.assert_allclose(np.asarray(dy), ref, rtol=0, atol=1e-3 * np.abs(ref).max())


def test_float32_solvers_reach_the_float64_optimum():
    # Each solver in float32, with the trust region that knows float32's
    # noise floor (LM, dogleg) or without one (Gauss-Newton), reaches the
    # optimum of a float64 solve of the same data, on a clean scan. (On a
    # scan of a few hundred rays the first pass's endpoint decides which
    # rays the second pass rejects, and one high-leverage ray moves the
    # optimum by a fraction of a stderr.)
    scan = make_case("clean circular", 0).scan  # the benchmark's: ~12k rays, Gaussian noise
    o, d = scan.rays()
    z = np.asarray(scan.depth, np.float32).reshape(-1)
    ok = np.isfinite(z)
    data = (np.asarray(o, np.float32).reshape(-1, 3)[ok], np.asarray(d, np.float32).reshape(-1, 3)[ok], z[ok])
    tr = scan.truth

    def start(dt):
        return Torus(jnp.asarray(tr.center, dt) - 0.01 * float(tr.R), jnp.asarray(tr.axis, dt),
                     jnp.asarray(0.98 * float(tr.R), dt), jnp.asarray(1.02 * float(tr.r1), dt),
                     jnp.asarray(1.02 * float(tr.r1), dt))

    valid = jnp.ones(z[ok].shape, bool)
    ref = torusfit.fit_core(tuple(jnp.asarray(x, jnp.float64) for x in data), valid, start(jnp.float64),
                            jax.random.key(0), coarse=ONE_LOOP)
    assert bool(ref.converged), ref.message
    a = np.asarray(torusfit._fit._params.report_vector(ref.torus, False))
    se = np.asarray(ref.stderr)
    for solver in ("levenberg-marquardt", "dogleg", "gauss-newton"):
        res = torusfit.fit_core(tuple(jnp.asarray(x) for x in data), valid, start(jnp.float32),
                                jax.random.key(0), solver=solver, coarse=ONE_LOOP)
        assert res.torus.R.dtype == jnp.float32
        assert bool(res.converged), (solver, res.message)
        t64 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), res.torus)
        b = np.asarray(torusfit._fit._params.report_vector(t64, False))
        assert np.all(np.abs(a - b)[[0, 1, 2, 5, 6]] < 0.05 * se[[0, 1, 2, 5, 6]]), (solver, (a - b) / se)
        ax, bx = np.asarray(ref.torus.axis, np.float64), np.asarray(res.torus.axis, np.float64)
        angle = math.atan2(np.linalg.norm(np.cross(ax, bx)), float(ax @ bx))
        assert angle < 0.05 * float(np.min(se[3:5])), (solver, angle)


def test_arc_coverage_and_bearing():
    # The short-arc test behind the extra starts of fit(): sectors of the
    # ring holding points, and the unit bearing of the arc's middle.
    from torusfit._fit._api import ARC_SECTORS, _arc

    torus = Torus(np.array([1.0, 2.0, 3.0]), np.array([0.0, 0.0, 1.0]), 2.0, 0.5, 0.5)
    rng = np.random.default_rng(0)

    def ring(lo, hi, n=2000):
        phi = rng.uniform(lo, hi, n)
        return np.c_[1 + 2 * np.cos(phi), 2 + 2 * np.sin(phi), 3 + 0.3 * rng.normal(size=n)]

    coverage, u = _arc(torus, ring(0.0, math.pi / 2))
    assert abs(coverage - 0.25) <= 2 / ARC_SECTORS, coverage
    np.testing.assert_allclose(u, [math.sqrt(0.5), math.sqrt(0.5), 0.0], atol=0.02)
    coverage, u = _arc(torus, ring(-math.pi, math.pi))
    assert coverage == 1.0 and np.linalg.norm(u) < 0.1


def test_dense_jacobian_has_the_residuals_derivatives():
    # The solver's residuals carry their Jacobian in u as a matrix; tangents
    # of the arguments (the data, under jax.grad of a fit) and reverse mode
    # must still give the plain function's derivatives, and the raw
    # residuals and their Jacobian ride along exactly.
    from torusfit._fit._solve import _dense_jacobian

    def raw(u, args):
        x, mask, s = args
        return jnp.sin(u[0] * x) + u[1] * x**2 * s, x < 0.9

    def finish(r, args):
        x, mask, s = args
        return jnp.where(mask, jnp.tanh(r) * s, 0.0)

    def f(u, args):
        return finish(raw(u, args)[0], args)

    x = jnp.linspace(0.1, 1.0, 7)
    args = (x, x > 0.3, jnp.asarray(1.5))
    u = jnp.array([0.7, -0.2])
    dense = lambda u, x, s: _dense_jacobian(raw, finish, u, (x, args[1], s))[0]  # noqa: E731
    plain = lambda u, x, s: f(u, (x, args[1], s))  # noqa: E731
    tangents = (jnp.array([0.3, 1.0]), jnp.cos(x), jnp.asarray(0.5))
    for fun_t in (jax.jvp(dense, (u, x, args[2]), tangents), jax.jvp(plain, (u, x, args[2]), tangents)):
        np.testing.assert_allclose(fun_t[0], f(u, args), rtol=1e-12)
    np.testing.assert_allclose(jax.jvp(dense, (u, x, args[2]), tangents)[1],
                               jax.jvp(plain, (u, x, args[2]), tangents)[1], rtol=1e-12)
    loss = lambda fun: lambda u, x, s: jnp.sum(fun(u, x, s) ** 2)  # noqa: E731
    for a, b in zip(jax.grad(loss(dense), argnums=(0, 1, 2))(u, x, args[2]),
                    jax.grad(loss(plain), argnums=(0, 1, 2))(u, x, args[2])):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)
    # Only u has a tangent (the solver's case).
    np.testing.assert_allclose(jax.jacfwd(dense)(u, x, args[2]), jax.jacfwd(plain)(u, x, args[2]), rtol=1e-12)
    # The auxiliary (J, r, modelled), in and out of a linearisation (as
    # optimistix takes it).
    J_ref = np.stack([x * np.cos(u[0] * x), x**2 * 1.5], -1)
    for (J, r, modelled) in (_dense_jacobian(raw, finish, u, args)[1],
                             jax.linearize(lambda v: _dense_jacobian(raw, finish, v, args), u)[0][1]):
        np.testing.assert_allclose(r, raw(u, args)[0], rtol=1e-12)
        np.testing.assert_allclose(J, J_ref, rtol=1e-12)
        np.testing.assert_array_equal(modelled, x < 0.9)


def _fake_result(torus, rms, stderr, n_in=400):
    """A FitResult with chosen fit statistics (for the short-arc selection)."""
    from torusfit._fit._result import FitResult

    p = len(stderr)
    return FitResult(
        torus=torus, covariance=jnp.diag(jnp.asarray(stderr) ** 2), stderr=jnp.asarray(stderr),
        converged=jnp.asarray(True), status=jnp.asarray(0), flags=jnp.asarray(0), iterations=jnp.asarray(10),
        rms=jnp.asarray(rms), scale=jnp.asarray(rms), inliers=jnp.arange(500) < n_in,
        seconds=jnp.asarray(jnp.nan), model="circular" if p == 7 else "elliptical",
    )


@pytest.mark.parametrize("other_R, other_rms, ambiguous", [
    (2.2, 1.0, True),  # far away (20 standard errors in R), equal cost: ambiguous
    (2.2, 1.2, False),  # far away, but a cost 176 higher (chi-square 99% at 7: 18.5)
    (2.002, 1.0, False),  # as good, but within the standard errors: the same minimum
])
def test_short_arc_refits_flag_another_minimum_that_fits_as_well(other_R, other_rms, ambiguous):
    # On a short arc fit() refits from more starts and keeps the least
    # robust cost; a rival as good but far away makes the kept fit ambiguous
    # (not converged, with the reason in the message).
    from torusfit._fit import _api

    ring = Torus(np.zeros(3), np.array([0.0, 0.0, 1.0]), 2.0, 0.5, 0.5)
    phi = np.linspace(0, math.pi / 2, 500)  # a quarter of the ring
    points = np.c_[2 * np.cos(phi), 2 * np.sin(phi), np.zeros(500)] + np.array([0.0, 0.0, 0.5])
    se = np.full(7, 1e-2)
    first = _fake_result(ring, 1.01, se)
    other = _fake_result(Torus(np.zeros(3), np.array([0.0, 0.0, 1.0]), other_R, 0.5, 0.5), other_rms, se)
    starts = []

    def run(start):
        starts.append(start)
        return other

    out = _api._other_basins(first, points, np.ones(500, bool), run)
    assert len(starts) == len(_api.ARC_RADII)
    winner = other if other_rms < 1.01 else first  # the least robust cost
    assert float(out.torus.R) == float(winner.torus.R)
    assert bool(out.converged) is not ambiguous
    assert ("ambiguous" in out.message) is ambiguous


@pytest.mark.parametrize("first_rms, refit_rms, n_valid, kept", [
    (1.1, 1.0, 500, "refit"),  # a cost 84 lower (chi-square 99% at 7: 18.5)
    (1.01, 1.0, 500, "first"),  # 8 lower: both explain the data
    (1.1, None, 500, "first"),  # the refit does not converge
    (1.1, 1.0, 1001, "first"),  # a scan above THIN_REFIT_MAX: no refit
])
def test_a_small_scans_fit_is_refitted_from_a_thinner_tube(first_rms, refit_rms, n_valid, kept):
    # A fit of a small scan is repeated from its own torus with a thinner
    # tube, and the refit kept only where its robust cost is clearly lower.
    from torusfit._fit import _api

    assert _api.THIN_REFIT_MAX == 1000
    se = np.full(7, 1e-2)
    first = _fake_result(Torus(np.zeros(3), np.array([0.0, 0.0, 1.0]), 2.0, 0.55, 0.55), first_rms, se)
    refit = _fake_result(Torus(np.zeros(3), np.array([0.0, 0.0, 1.0]), 2.0, 0.5, 0.5), refit_rms or 1.0, se)
    if refit_rms is None:
        refit = eqx.tree_at(lambda r: r.converged, refit, jnp.asarray(False))
    starts = []

    def run(start):
        starts.append(start)
        return refit

    out = _api._thinner_refit(first, np.arange(1200) < n_valid, run)
    assert out is (refit if kept == "refit" else first)
    if n_valid > _api.THIN_REFIT_MAX:
        assert not starts
    else:
        (start,) = starts
        np.testing.assert_allclose([float(start.r1), float(start.r2)], [_api.THIN_REFIT * 0.55] * 2)
        np.testing.assert_allclose(float(start.R), 2.0)


@SHARED_F32
def test_the_start_sees_each_pixel_of_a_small_scan_once(monkeypatch):
    # A scan with fewer returns than the start's fixed pixel sample pads the
    # sample with repeats; they must not reach the start (a few hundred
    # normals seen a dozen times each made it fail on small, far elbows).
    # float32, as the group's other fits of this scan: fit() has begun making
    # its fitting core (in a thread) when the start raises, and in float64
    # that was a program no test calls (20 s of two busy cores).
    from torusfit._fit import _api

    class Seen(Exception):
        pass

    def capture(points, normals, nvalid, **kwargs):
        pts = np.asarray(points)[np.asarray(nvalid)]
        assert pts.shape[0] > 0
        assert np.unique(pts, axis=0).shape[0] == pts.shape[0], "repeated pixels reached the start"
        raise Seen

    monkeypatch.setattr(_api, "initial_guess", capture)
    scan = data_synth.synth("random", seed=0)
    depth = np.asarray(scan.depth, np.float32)
    # A sample larger than the returns: it has repeats.
    monkeypatch.setattr(_api, "N_NORMALS", int(np.isfinite(depth).sum()) + 1000)
    o, d = (x.astype(jnp.float32) for x in scan.rays())
    with pytest.raises(Seen):
        torusfit.fit(o, d, depth)


def _naive_second_differences(depth, mask):
    """second_differences' definition, pixel by pixel: ``|z0 - 2 z1 + z2|``
    over three masked neighbours along the rows and columns of each image,
    where finite."""
    z = np.asarray(depth, np.float64).reshape((-1,) + depth.shape[-2:])
    m = np.asarray(mask).reshape(z.shape)
    d2 = []
    for img, ok in zip(z, m):
        H, W = img.shape
        for i in range(H):
            for j in range(W):
                for di, dj in ((0, 1), (1, 0)):
                    k = [(i + s * di, j + s * dj) for s in (-1, 0, 1)]
                    if all(0 <= a < H and 0 <= b < W and ok[a, b] for a, b in k):
                        v = img[k[0]] - 2 * img[k[1]] + img[k[2]]
                        if np.isfinite(v):
                            d2.append(abs(v))
    return np.sort(d2)


@pytest.mark.parametrize("shape", [(9, 13), (2, 7, 6), (4, 4)])
def test_depth_noise_is_the_robust_scale_of_its_second_differences(shape):
    from torusfit._fit._api import depth_noise, robust_noise_scale, second_differences

    rng = np.random.default_rng(sum(shape))
    depth = (2 + 0.01 * rng.normal(size=shape)).astype(np.float32)
    depth[rng.random(shape) < 0.1] = np.nan
    depth.flat[0] = np.inf
    mask = rng.random(shape) < 0.8
    want = _naive_second_differences(depth, mask)
    with np.errstate(invalid="ignore"):
        got = second_differences(depth, mask)
        noise = depth_noise(depth, mask)
    np.testing.assert_array_equal(np.sort(got), want)
    if want.size < 30:  # (4, 4): under 30 triples
        assert math.isnan(noise)
    else:
        assert noise == robust_noise_scale(want)
    assert math.isnan(depth_noise(depth.reshape(-1), mask.reshape(-1)))  # flat rays: no images


@pytest.mark.parametrize("outliers", [0.0, 0.5, 0.75])
def test_the_depth_noise_is_that_of_the_clean_second_differences_among_outliers(outliers):
    # Second differences of Gaussian noise (sigma 0.003) and, for a fraction
    # of them, of an outlier (up to +-1 m: a return at 0.5-1.5 times a depth
    # of 1 m). A triple holds one with 21% of the returns outlying half the
    # time, with 37% three times in four (1 - 0.63 ** 3); the plain MAD was
    # then 3.3 and 70 times the noise.
    from torusfit._fit._api import robust_noise_scale

    rng = np.random.default_rng(7)
    n, sigma = 4000, 0.003
    d2 = math.sqrt(6) * sigma * rng.normal(size=n)
    bad = rng.random(n) < outliers
    d2[bad] = rng.uniform(-1.0, 1.0, bad.sum())
    got = robust_noise_scale(d2)
    assert got == pytest.approx(sigma, rel=0.1), got
    mad = 1.4826 * np.median(np.abs(d2)) / math.sqrt(6)
    if outliers:
        assert mad > 3 * sigma  # what the check saw before
    # Quantised depths (steps of sigma): a tenth of the values exactly zero.
    q = np.round(d2 / sigma) * sigma
    assert robust_noise_scale(q) == pytest.approx(sigma, rel=0.35)
    assert math.isnan(robust_noise_scale(np.zeros(100)))
    assert math.isnan(robust_noise_scale(d2[:29]))


def test_a_wrong_fit_that_takes_the_outliers_as_inliers_does_not_explain_the_data():
    # The pipe elbow preset (Kinect noise, flying pixels, outliers) with 30%
    # more of the returns at a wrong depth. A wrong fit whose residual scale is 10 times the noise, with
    # every return an inlier, is flagged (the benchmark's segment seed
    # 40007: a torus 5 times too fat, scale 0.07 m, noise 0.0024 m, which
    # the plain MAD of the second differences put at 0.09 m); one with
    # 1.5 times the noise is not.
    from types import SimpleNamespace

    from torusfit._fit._api import MISMATCH_RATIO, _mismatched, depth_noise

    scene = data_synth.make_scene("pipe_elbow", 0)
    clean = np.asarray(data_synth.render(scene.replace(noise=()), 0).depth)
    scene = scene.replace(noise=tuple(scene.noise) + (data_synth.Outliers(0.3),))
    depth = np.asarray(data_synth.render(scene, 0).depth)
    valid = np.isfinite(depth)
    good = valid & (np.abs(depth - clean) < 0.02 * clean)
    assert np.sum(valid & ~good) > 0.25 * np.sum(valid)
    noise = depth_noise(depth, good)
    assert depth_noise(depth, valid) == pytest.approx(noise, rel=0.2)
    for ratio, flagged in ((10.0, True), (1.5, False)):
        fit = SimpleNamespace(inliers=valid, scale=ratio * noise)
        assert _mismatched(fit, depth) == flagged, (ratio, MISMATCH_RATIO)


# The benchmark's 160x120 Kinect scans fitted in float32 share the image's
# normals and start programs on one worker.
KINECT_160x120 = pytest.mark.xdist_group("float32-kinect-160x120")


@KINECT_160x120
def test_the_covariance_rests_on_the_rays_the_model_crosses():
    # Elbow segment 172006 of the benchmark's fresh seeds (412 returns): its
    # automatic fit leaves four inlier rays just missing the model, one of
    # them grazing it with a residual near zero and a continuation row 9
    # times longer than the next. The covariance must be the measurement
    # model's: the exact float64 Jacobian of the depth (the first crossing,
    # through the intersector) over the inliers whose rays the fitted model
    # crosses. With the grazing miss's row in it, axis_e2's standard error
    # was 0.0018 rad against 0.011 (cy 0.00026 against 0.0015).
    from torusfit._fit._params import from_report, report_vector
    from torusfit._intersect import _components, first_crossing

    scan = make_case("elbow segment", 172006).scan
    o, d = (np.asarray(x, np.float32) for x in scan.rays())
    depth = np.asarray(scan.depth, np.float32)
    res = torusfit.fit(o, d, depth)
    inl = np.asarray(res.inliers).reshape(-1)
    o64, d64 = (np.asarray(x, np.float64).reshape(-1, 3)[inl] for x in (o, d))
    z64 = np.asarray(depth, np.float64).reshape(-1)[inl]
    torus = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), res.torus)
    tube = float(min(torus.r1, torus.r2)) / np.linalg.norm(d64, axis=-1)
    t_min = jnp.asarray(np.maximum(z64 - tube, 0))

    def t_of(q):
        return first_crossing(from_report(q, torus.axis, False), _components(jnp.asarray(o64)),
                              _components(jnp.asarray(d64)), t_min=t_min)

    q = report_vector(torus, False)
    crossed = np.isfinite(np.asarray(t_of(q)))
    assert 0 < np.sum(~crossed) < 10  # the case this test is about: inliers the model misses
    J = np.asarray(jax.jacfwd(t_of)(q))[crossed]
    reference = float(res.scale) * np.sqrt(np.diag(np.linalg.inv(J.T @ J)))
    np.testing.assert_allclose(np.asarray(res.stderr), reference, rtol=0.05)


@KINECT_160x120
def test_the_depth_noise_caps_a_starts_inflated_noise_scale(monkeypatch):
    # The benchmark's full pipe elbow 81007 (Kinect noise, flying pixels, a
    # fifth of the 2,019 returns outliers): its automatic start (r1 5% off)
    # has residuals with a MAD of 0.0051 where the depth noise between
    # neighbouring pixels is 0.0030, and a fit whose robust loss takes its
    # scale from that MAD lets the outliers pull the tube 31% too fat. With
    # the noise cap the fit lands within the benchmark's tolerances; with the
    # noise unknown (NaN: as for flat rays) the same fit is the fat tube.
    from torusfit._fit import _api

    case = make_case("full pipe elbow", 81007)
    truth = case.scan.truth
    noise = _api.depth_noise(case.scan.depth, np.isfinite(case.scan.depth))
    assert 0.0025 < noise < 0.0040
    # float32, as the benchmark fits it (the test session has x64 on).
    o, d = (np.asarray(x, np.float32) for x in case.scan.rays())
    depth = np.asarray(case.scan.depth, np.float32)
    err = _errors(torusfit.fit(o, d, depth), truth)
    assert err["center"] < 0.01 and err["R"] < 0.02 and err["r1"] < 0.03, err
    monkeypatch.setattr(_api, "depth_noise", lambda depth, mask: math.nan)
    uncapped = _errors(torusfit.fit(o, d, depth), truth)
    assert uncapped["r1"] > 0.2, uncapped


def test_speckles_are_the_returns_off_their_neighbours_lines():
    # A tilted, curved surface (its depth changes by 30 noise sigmas a
    # pixel, so only the pairs' midpoints follow it), a line of returns one
    # pixel wide beside it, and 30% of the surface's returns at a wrong depth
    # (0.5-1.5 times the true one).
    from torusfit._fit._api import speckles

    rng = np.random.default_rng(5)
    H, W, sigma = 60, 80, 0.001
    rows, cols = np.mgrid[:H, :W]
    depth = 1.0 + 0.03 * cols + 2e-5 * (rows - 30) ** 2 + sigma * rng.normal(size=(H, W))
    depth[:, 60:] = np.nan
    depth[10:50, 70] = 2.0 + 0.01 * np.arange(40)  # the line, alone in the no-return part
    surface = np.isfinite(depth) & (cols < 60)
    clean = depth.copy()
    bad = surface & (rng.random((H, W)) < 0.3)
    depth[bad] *= rng.uniform(0.5, 1.5, bad.sum())
    valid = np.isfinite(depth)
    got = speckles(depth, valid)
    assert not np.any(got & ~valid)
    assert np.sum(got & bad) >= 0.95 * np.sum(bad), (np.sum(got & bad), np.sum(bad))
    # Good returns go only where no pair of their neighbours is good: a
    # sixth of them at 30% outliers (0.51 ** 4 inside, more at the edges).
    good = surface & ~bad
    assert np.sum(got & good) <= 0.15 * np.sum(good), (np.sum(got & good), np.sum(good))
    assert not np.any(got[11:49, 70])  # the line's inner returns stay
    # Without the outliers almost nothing goes (the 1% at 6 sigma from all
    # pairs: none here); a stack of several views is checked image by image.
    assert np.sum(speckles(clean, np.isfinite(clean))) <= 0.01 * np.sum(surface)
    two = np.stack([depth, clean])
    np.testing.assert_array_equal(speckles(two, np.isfinite(two)), np.stack([got, speckles(clean, np.isfinite(clean))]))


@pytest.mark.parametrize("seed", [0, 1])
def test_the_swapped_torus_passes_through_a_fat_toruss_patch_by_its_hole(seed):
    # A fat torus (r1 / R 0.85) seen about its hole curves like a thin one
    # seen from its inner side, the two curvatures swapped (the pipe-elbow
    # segments fitted 3 to 6 times too fat): the swapped torus meets that
    # patch (+-25 degrees around the axis, +-30 around the inner equator)
    # within a fraction of the hole's radius, at any pose.
    from torusfit._fit._api import _swapped

    rng = np.random.default_rng(seed)
    Rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    shift = rng.normal(size=3)
    R, r = 1.0, 0.85
    phi, v = np.meshgrid(np.radians(np.linspace(-25, 25, 21)), np.pi + np.radians(np.linspace(-30, 30, 21)))
    rho = R + r * np.cos(v)
    local = np.stack([rho * np.cos(phi), rho * np.sin(phi), r * np.sin(v)], -1).reshape(-1, 3)
    P = local @ Rot.T + shift
    fat = Torus(shift, Rot[:, 2], R, r, r)
    thin = _swapped(fat, Rot[:, 0])
    C, A = np.asarray(thin.center), np.asarray(thin.axis)
    rel = P - C
    y = rel @ A
    dist = np.hypot(np.linalg.norm(rel - np.outer(y, A), axis=1) - float(thin.R), y) - float(thin.r1)
    hole = R - r
    assert np.median(np.abs(dist)) < 0.01 * hole and np.max(np.abs(dist)) < 0.15 * hole
    assert float(thin.r1) < 0.25 * float(thin.R)  # thin indeed
    np.testing.assert_allclose(abs(A @ Rot[:, 1]), 1, atol=1e-6)  # the axis: A x u


def test_valid_measurements_need_a_positive_depth_and_a_finite_nonzero_ray():
    from torusfit._fit._api import _points, _valid

    rng = np.random.default_rng(3)
    n = 400
    o, d = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    depth = rng.uniform(-0.5, 2, n)
    depth[rng.random(n) < 0.1] = np.nan
    o[rng.random(n) < 0.05, rng.integers(0, 3)] = np.inf
    d[rng.random(n) < 0.05, rng.integers(0, 3)] = np.nan
    d[rng.random(n) < 0.05] = 0
    want = np.array([bool(np.isfinite(z) and z > 0 and np.all(np.isfinite(a)) and np.all(np.isfinite(b))
                          and np.any(b != 0)) for a, b, z in zip(o, d, depth)])
    got = _valid(o, d, depth)
    np.testing.assert_array_equal(got, want)
    pts = _points(o, d, depth, got)
    np.testing.assert_array_equal(pts[got], o[got] + depth[got, None] * d[got])
    assert np.all(np.isnan(pts[~got]))


@SHARED_F32  # (80x60 float32 scans: the programs of the tests above)
def test_fit_many_gives_each_scans_own_fit_in_order():
    # fit_many fits the scans from one thread per core: each result must be
    # the one fit gives that scan alone, in the scans' order, and a scan that
    # cannot be fitted must be named.
    scans = [data_synth.synth("random", seed=s) for s in (0, 36)]  # 2,798 and 3,069 returns: one program
    o = np.stack([np.asarray(sc.rays()[0], np.float32) for sc in scans])
    d = np.stack([np.asarray(sc.rays()[1], np.float32) for sc in scans])
    depth = np.stack([np.asarray(sc.depth, np.float32) for sc in scans])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", torusfit.FitWarning)
        many = torusfit.fit_many(o, d, depth)
        alone = [torusfit.fit(o[i], d[i], depth[i]) for i in range(2)]
    assert len(many) == 2
    for a, b, sc in zip(many, alone, scans):
        np.testing.assert_array_equal(np.asarray(a.torus.R), np.asarray(b.torus.R))
        np.testing.assert_array_equal(np.asarray(a.torus.center), np.asarray(b.torus.center))
        assert bool(a.converged) == bool(b.converged)
        assert abs(float(a.torus.R) - float(sc.truth.R)) < 0.02 * float(sc.truth.R)
    bad = depth.copy()
    bad[1] = np.nan
    with pytest.raises(ValueError, match="fit_many: scan 1"):
        torusfit.fit_many(o, d, bad)
