"""Normals from depth images and clouds, and the automatic start, on scans made here.

The scans are ray cast in float64 NumPy (companion-matrix roots of the
quartic, kept when they solve the un-squared equation), independently of
torusfit and of data_synth: full views, a third of the ring, 90-degree elbow
segments whose open ends show the pipe's inner wall, Kinect-like noise
(sigma = k z^2, k = 1..5 mm/m^2), and outliers (wrong depths along rays).
A start "converges" when it is within what a local least-squares fit needs:
axis within 5 degrees, centre within 10% of the torus size, radii within 20%.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from torusfit import Torus
import torusfit
import torusfit._fit._api
from torusfit._fit._init import initial_guess
from torusfit._fit._normals import normals_at_pixels, normals_from_depth, normals_from_points

# The size of the automatic start's sample of an image's pixels (start_sample).
N_SAMPLE = torusfit._fit._api.N_NORMALS

# One worker runs the module (pyproject's --dist loadgroup), so each start
# program below compiles once: the scenarios share their shapes.
pytestmark = pytest.mark.xdist_group("init")

# --------------------------------------------------------------------------- synthetic scans


def frame(axis):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    t = np.array([1.0, 0, 0]) if abs(a[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(a, t)
    e1 /= np.linalg.norm(e1)
    return a, e1, np.cross(a, e1)


def camera_rays(W=160, H=120, fov_deg=57.0):
    """A pinhole at the origin looking along +z, directions with z = 1 (t = z-depth)."""
    f = 0.5 * W / np.tan(np.radians(fov_deg) / 2)
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d = np.stack([(u - W / 2) / f, (v - H / 2) / f, np.ones_like(u)], -1)
    return np.zeros_like(d), d


def ray_cast(o, d, center, axis, R, r1, r2, ref_dir=None, sweep=None):
    """First hit parameter of ``o + t d`` on the torus (or its segment); NaN for a miss."""
    shp = d.shape[:-1]
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    a, _, _ = frame(axis)
    size = R + max(r1, r2)
    Q = (o - center) / size
    dn = np.linalg.norm(d, axis=1)
    e = d / dn[:, None]
    Rs, r1s, r2s = R / size, r1 / size, r2 / size
    u, v = Q @ a, e @ a
    aa, bb, cc = 1 - v * v, 2 * (np.sum(Q * e, 1) - u * v), np.sum(Q * Q, 1) - u * u
    k = (r1s / r2s) ** 2
    p2, p1, p0 = aa + k * v * v, bb + 2 * k * u * v, cc + k * u * u + Rs**2 - r1s**2
    coeffs = np.stack(
        [p2 * p2, 2 * p2 * p1, p1 * p1 + 2 * p2 * p0 - 4 * Rs**2 * aa, 2 * p1 * p0 - 4 * Rs**2 * bb, p0 * p0 - 4 * Rs**2 * cc], 1
    )
    comp = np.zeros((len(e), 4, 4))
    comp[:, 0, :] = -coeffs[:, 1:] / coeffs[:, :1]
    comp[:, 1, 0] = comp[:, 2, 1] = comp[:, 3, 2] = 1
    roots = np.linalg.eigvals(comp)
    t = roots.real
    real = np.abs(roots.imag) < 1e-6 * (1 + np.abs(t))
    for _ in range(3):
        f = sum(coeffs[:, i : i + 1] * t ** (4 - i) for i in range(5))
        df = sum((4 - i) * coeffs[:, i : i + 1] * t ** (3 - i) for i in range(4))
        t = np.where(np.abs(df) > 1e-30, t - f / np.where(np.abs(df) > 1e-30, df, 1), t)
    pts = Q[:, None, :] + t[..., None] * e[:, None, :]
    y = pts @ a
    rho = np.linalg.norm(pts - y[..., None] * a, axis=-1)
    ok = real & (t > 0) & (np.abs(((rho - Rs) / r1s) ** 2 + (y / r2s) ** 2 - 1) < 1e-6)
    if sweep is not None:
        ref = np.asarray(ref_dir, float) - (np.asarray(ref_dir, float) @ a) * a
        ref /= np.linalg.norm(ref)
        phi = np.mod(np.arctan2(pts @ np.cross(a, ref), pts @ ref), 2 * np.pi)
        ok &= phi <= sweep
    t = np.where(ok, t, np.inf).min(1)
    return np.where(np.isfinite(t), t * size / dn, np.nan).reshape(shp)


def make_scan(rng, scenario, outliers=0.0, elliptical=False, noise=(1e-3, 5e-3), W=160, H=120):
    """One scan: ``(origins, directions, depth, truth)``.

    ``scenario``: "full" (the whole torus in view), "partial" (a third of the
    ring, the rest occluded) or "elbow" (a 90-degree segment, rays through
    the missing part go on). R in [0.1, 0.25] m, r in [0.2, 0.45] R.
    """
    R = rng.uniform(0.1, 0.25)
    r1 = R * rng.uniform(0.2, 0.45)
    r2 = min(r1 * rng.uniform(0.7, 1.4), 0.6 * R) if elliptical else r1
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    fov_v = np.radians(57.0) * H / W
    o, d = camera_rays(W, H)
    a, e1, e2 = frame(axis)
    look = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 1.0])
    look /= np.linalg.norm(look)
    ref_dir = sweep = None
    if scenario == "elbow":
        ref_dir, sweep = e1, np.pi / 2
        reach = R * np.sqrt(2) / 2 + max(r1, r2) + 0.2 * R
        center = reach / np.sin(fov_v / 2) * rng.uniform(1.0, 1.3) * look - 0.8 * R * (e1 + e2) / np.sqrt(2)
    else:
        center = (R + max(r1, r2)) / np.sin(fov_v / 2) * rng.uniform(1.0, 1.4) * look
    t = ray_cast(o, d, center, axis, R, r1, r2, ref_dir, sweep)
    if scenario == "partial":
        P = o + t[..., None] * d - center
        phi = np.arctan2(P @ e2, P @ e1)
        hits = np.isfinite(t)
        for _ in range(50):  # a third of the ring, holding at least a quarter of the hits
            keep = np.mod(phi - rng.uniform(-np.pi, np.pi), 2 * np.pi) < 2 * np.pi / 3
            if np.sum(keep & hits) >= 0.25 * np.sum(hits):
                break
        t = np.where(keep, t, np.nan)
    z = t * d[..., 2]
    k = rng.uniform(*noise)
    t = t + rng.normal(size=t.shape) * k * z**2 / d[..., 2]
    if outliers:
        bad = np.isfinite(t) & (rng.random(t.shape) < outliers)
        t = np.where(bad, t * rng.uniform(0.7, 1.3, t.shape), t)
    return o, d, t, dict(center=center, axis=axis, R=R, r1=r1, r2=r2, size=R + max(r1, r2))


def start_errors(torus, truth):
    a = np.asarray(torus.axis, float)
    return dict(
        axis_deg=float(np.degrees(np.arccos(min(1.0, abs(a @ truth["axis"]) / np.linalg.norm(a))))),
        center=float(np.linalg.norm(np.asarray(torus.center, float) - truth["center"]) / truth["size"]),
        R=abs(float(torus.R) - truth["R"]) / truth["R"],
        r1=abs(float(torus.r1) - truth["r1"]) / truth["r1"],
        r2=abs(float(torus.r2) - truth["r2"]) / truth["r2"],
    )


def close_enough(err):
    return err["axis_deg"] < 5 and err["center"] < 0.1 and max(err["R"], err["r1"], err["r2"]) < 0.2


def start_sample(o, d, t):
    """What :func:`torusfit.fit` gives its automatic start from one image:
    points and normals at its sample of the pixels with a return
    (``(points, normals, has_normal)``, 2,048 of each)."""
    o, d, t = torusfit._fit._api._rays(o, d, t)
    valid = torusfit._fit._api._valid(o, d, t)
    points = torusfit._fit._api._points(o, d, t, valid)
    depth_nan = np.where(valid, t, np.nan).astype(t.dtype)
    return torusfit._fit._api._image_sample(o, d, depth_nan, points, valid)[1:]


def fits_start(o, d, t, key, model="circular"):
    """The automatic start as :func:`torusfit.fit` makes it from one image:
    :func:`initial_guess` on :func:`start_sample` (the programs a fit of a
    scan of this dtype runs, which the fit tests make too)."""
    return initial_guess(*start_sample(o, d, t), model=model, key=key)


# --------------------------------------------------------------------------- normals


def sphere_depth(o, d, c, rad):
    e = d / np.linalg.norm(d, axis=-1, keepdims=True)
    b = e @ c
    disc = b * b - (c @ c - rad * rad)
    t = np.where(disc > 0, b - np.sqrt(np.maximum(disc, 0)), np.nan)
    return t / np.linalg.norm(d, axis=-1)


@pytest.mark.parametrize("dtype, tol_deg", [(np.float64, 1e-6), (np.float32, 0.05)])
def test_normals_of_a_plane_are_exact(dtype, tol_deg):
    o, d = camera_rays(64, 48)
    n = np.array([0.3, -0.2, 1.0])
    n /= np.linalg.norm(n)
    t = 1.2 * n[2] / (d @ n)  # the plane n.x = 1.2 n_z
    P, N, V = normals_from_depth(o.astype(dtype), d.astype(dtype), t.astype(dtype))
    assert P.dtype == N.dtype == dtype
    assert np.asarray(V)[3:-3, 3:-3].all()
    Nv = np.asarray(N)[np.asarray(V)]
    # a plane bends nowhere: "sensor" faces the origin, i.e. against +n here
    ang = np.degrees(np.arctan2(np.linalg.norm(np.cross(Nv, -n), axis=-1), Nv @ -n))
    assert ang.max() < tol_deg
    np.testing.assert_allclose(np.asarray(P), o + t[..., None] * d, rtol=1e-6 if dtype == np.float32 else 1e-14)


@pytest.mark.parametrize("orient", ["sensor", "convex"])
def test_normals_of_a_sphere(orient):
    o, d = camera_rays(96, 72)
    c, rad = np.array([0.05, -0.02, 1.0]), 0.3
    t = sphere_depth(o, d, c, rad)
    P, N, V = normals_from_depth(o, d, t, orient=orient)
    P, N, V = (np.asarray(x) for x in (P, N, V))
    truth = (P[V] - c) / rad
    cos = np.sum(N[V] * truth, -1)
    assert V.sum() > 0.8 * np.isfinite(t).sum()
    # Outward on both counts: the visible cap faces the sensor and is convex.
    # The regression's bias grows as (window / sphere radius)^2, and windows
    # cut by the silhouette are one-sided: a few tenths of a degree inside,
    # up to ~10 degrees at the rim.
    ang = np.degrees(np.arctan2(np.linalg.norm(np.cross(N[V], truth), axis=-1), cos))
    assert np.median(ang) < 0.5 and np.quantile(ang, 0.9) < 3
    assert np.all(cos > 0.97)
    assert np.all(np.isnan(N[~V])) and np.all(np.isnan(P[~np.isfinite(t)]))


def test_convex_orientation_sees_the_inside_of_a_pipe():
    """Looking into a torus segment through its open end: on the inner wall
    'sensor' normals face into the tube, 'convex' ones out of it."""
    o, d = camera_rays(120, 90)
    center, axis, R, r = np.array([0.0, -0.3, 0.35]), np.array([1.0, 0, 0]), 0.3, 0.12
    # the camera sits on the spine circle's tangent, looking along the pipe
    t = ray_cast(o, d, center, axis, R, r, r, ref_dir=[0, 1.0, 0], sweep=np.pi / 3)
    P, N_c, V = normals_from_depth(o, d, t, orient="convex", radius=3)
    _, N_s, _ = normals_from_depth(o, d, t, orient="sensor", radius=3)
    P, N_c, N_s, V = (np.asarray(x) for x in (P, N_c, N_s, V))
    torus = Torus(center, axis, R, r, r)
    from torusfit._distance import signed_distance

    outward = np.asarray(jax.vmap(jax.grad(lambda p: signed_distance(torus, p)))(jnp.asarray(P[V])))
    assert V.sum() > 1000
    assert np.mean(np.sum(N_s[V] * outward, -1) < 0) > 0.5  # mostly the inner wall is seen
    assert np.mean(np.sum(N_c[V] * outward, -1) > 0) > 0.95


def test_outlier_pixels_get_no_normal():
    rng = np.random.default_rng(0)
    o, d = camera_rays(96, 72)
    t = sphere_depth(o, d, np.array([0.0, 0, 1.0]), 0.35)
    bad = np.isfinite(t) & (rng.random(t.shape) < 0.2)
    t_out = np.where(bad, t * rng.uniform(0.7, 1.3, t.shape), t)
    _, N, V = normals_from_depth(o, d, t_out)
    V = np.asarray(V)
    assert V[bad].mean() < 0.1
    assert V[np.isfinite(t) & ~bad].mean() > 0.8
    # the kept normals are not tilted by the outliers among their neighbours
    P = o + t[..., None] * d
    truth = (P - [0.0, 0, 1.0]) / 0.35
    good = V & ~bad
    cos = np.sum(np.asarray(N)[good] * truth[good], -1)
    assert np.median(np.degrees(np.arccos(np.clip(cos, -1, 1)))) < 1


def test_missing_depth_and_shapes():
    o, d = camera_rays(32, 24)
    t = np.full((24, 32), np.nan)
    P, N, V = normals_from_depth(o, d, t)
    assert not np.asarray(V).any() and np.isnan(np.asarray(P)).all()
    # several views at once, and agreement with the per-pixel function
    t1 = sphere_depth(o, d, np.array([0.0, 0, 1.0]), 0.4)
    t2 = sphere_depth(o, d, np.array([0.1, 0, 1.2]), 0.4)
    ts = np.stack([t1, t2])
    Pv, Nv, Vv = normals_from_depth(np.stack([o, o]), np.stack([d, d]), ts)
    assert Pv.shape == (2, 24, 32, 3) and Vv.shape == (2, 24, 32)
    rows, cols = np.array([3, 12, 20]), np.array([5, 16, 30])
    P1, N1, V1 = normals_at_pixels(o, d, t2, rows, cols)
    np.testing.assert_allclose(np.asarray(N1), np.asarray(Nv)[1, rows, cols], rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(V1), np.asarray(Vv)[1, rows, cols])


def test_normals_from_points():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(3000, 3))
    X = 0.5 * X / np.linalg.norm(X, axis=1, keepdims=True) + [1.0, 2, 3]
    X[:30] += rng.normal(size=(30, 3))  # isolated outliers
    X[30] = np.nan
    N, V = normals_from_points(X)
    truth = (X - [1.0, 2, 3]) / 0.5
    good = np.arange(len(X)) >= 31
    cos = np.sum(N[V & good] * truth[V & good], -1)
    assert V[good].mean() > 0.95 and V[:31].mean() < 0.3
    assert np.all(cos > 0.99)  # and outward (convex) without a viewpoint
    N2, _ = normals_from_points(X, viewpoint=[1.0, 2, 3])
    assert np.all(np.sum(N2[V & good] * truth[V & good], -1) < -0.99)
    # At a sample (fit_points' start), with neighbours from the whole cloud.
    at = rng.choice(len(X), 500, replace=False)
    N3, V3 = normals_from_points(X, at=at)
    assert N3.shape == (500, 3) and V3.shape == (500,)
    both = V3 & V[at]
    assert np.mean(V3 == V[at]) > 0.98 and not V3[at == 30].any()
    np.testing.assert_allclose(N3[both], N[at][both], atol=1e-12)


# --------------------------------------------------------------------------- the start

SCENARIOS = [
    # (name, scenario, outliers, elliptical)
    ("full", "full", 0.0, False),
    ("partial", "partial", 0.0, False),
    ("elbow", "elbow", 0.0, False),
    ("full, 30% outliers", "full", 0.3, False),
    ("partial, 30% outliers", "partial", 0.3, False),
    ("elbow, 30% outliers", "elbow", 0.3, False),
    ("elliptical", "full", 0.0, True),
    ("elliptical elbow, 30% outliers", "elbow", 0.3, True),
]


@pytest.mark.parametrize("name, scenario, outliers, elliptical", SCENARIOS, ids=[s[0] for s in SCENARIOS])
def test_start_is_close_enough_for_a_local_fit(name, scenario, outliers, elliptical):
    # The start fit() makes (its pixel sample's normals, then initial_guess),
    # in float32. It lands in a local fit's basin on nearly every scan: on
    # these 36, all but the third "elbow, 30% outliers" scan, where each of
    # four keys gives the same wrong axis (the sample, not the key, decides; with
    # other normal windows or orientations one or two of the 24 circular
    # scans with elbows or outliers missed instead). There fit() itself must
    # still reach the truth (it draws a second start; with its restarts off
    # it got there too).
    rng = np.random.default_rng(sum(map(ord, name)))
    model = "elliptical" if elliptical else "circular"
    failures = []
    for i in range(6):
        o, d, t, truth = make_scan(rng, scenario, outliers=outliers, elliptical=elliptical)
        o, d, t = (x.astype(np.float32) for x in (o, d, t))
        torus, info = fits_start(o, d, t, jax.random.key(i), model)
        assert torus.center.dtype == jnp.float32
        assert np.isfinite(float(info.score))
        err = start_errors(torus, truth)
        if not close_enough(err) or bool(info.degenerate):
            failures.append((i, err, float(info.score)))
            fitted = start_errors(torusfit.fit(o, d, t, model=model).torus, truth)
            assert fitted["axis_deg"] < 1 and fitted["center"] < 0.01 and fitted["R"] < 0.02, (i, fitted)
    assert len(failures) <= 1, failures


def test_start_from_a_point_cloud():
    """Flat (N, 3) points with kNN normals, float64, through initial_guess."""
    rng = np.random.default_rng(7)
    o, d, t, truth = make_scan(rng, "partial", outliers=0.1)
    P = (o + t[..., None] * d).reshape(-1, 3)
    P = P[np.isfinite(P).all(1)]
    # 2,048 of the cloud's ~2,100 points: the size of an image's start sample
    # (test_rigid_motion_and_scale_equivariance's, also float64) and of the
    # point sets below, so that all share one compiled start
    P = P[np.sort(rng.choice(len(P), N_SAMPLE, replace=False))]
    N, V = normals_from_points(P)
    torus, info = initial_guess(P, N, V, key=jax.random.key(3))
    assert torus.center.dtype == jnp.float64
    assert close_enough(start_errors(torus, truth)), start_errors(torus, truth)
    assert not bool(info.degenerate) and float(info.score) < 0.2


def test_deterministic_given_key_and_vmappable():
    rng = np.random.default_rng(11)
    scans = [make_scan(rng, "elbow", outliers=0.2) for _ in range(3)]
    samples = [start_sample(*(x.astype(np.float32) for x in s[:3])) for s in scans]
    P, N, V = (jnp.asarray(np.stack([x[i] for x in samples])) for i in range(3))
    keys = jax.random.split(jax.random.key(5), 3)
    batched, binfo = jax.vmap(lambda p, n, v, k: initial_guess(p, n, v, key=k))(P, N, V, keys)
    for j in range(3):
        one, info = initial_guess(P[j], N[j], V[j], key=keys[j])
        again, _ = initial_guess(P[j], N[j], V[j], key=keys[j])
        for a, b, c in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(again), jax.tree_util.tree_leaves(batched)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
            np.testing.assert_allclose(np.asarray(c)[j], np.asarray(a), rtol=2e-4, atol=2e-5)
        assert close_enough(start_errors(one, scans[j][3]))


def rotation(q):
    q = np.asarray(q, float) / np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@settings(max_examples=4, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    quat=st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1),
    shift=st.lists(st.floats(-10, 10), min_size=3, max_size=3),
    k=st.floats(0.01, 100),
)
def test_rigid_motion_and_scale_equivariance(seed, quat, shift, k):
    """Moving and scaling camera and torus together leaves the depth image
    as it is (times k), so the same pixels are sampled; the start must move
    and scale with the scene. Not to round-off: the polish's tangent basis
    and damping depend on the frame, and it stops after a fixed number of
    steps, so agreement is to its convergence (~1e-4 of the size)."""
    rng = np.random.default_rng(seed)
    o, d, t, _ = make_scan(rng, "partial", outliers=0.1)
    Q, s = rotation(quat), np.asarray(shift)
    # (float64: a scene moved by up to 10 and scaled by 0.01 keeps its digits;
    # the same pixels have returns, so the start samples the same ones.)
    base, _ = fits_start(o, d, t, jax.random.key(0))
    moved, _ = fits_start(k * (o @ Q.T) + s, d @ Q.T, k * t, jax.random.key(0))
    size = float(base.R + base.r1)
    np.testing.assert_allclose(np.asarray(moved.center), k * (Q @ np.asarray(base.center)) + s, atol=2e-3 * k * size)
    cos = abs(float(np.asarray(moved.axis) @ (Q @ np.asarray(base.axis))))
    assert np.degrees(np.arccos(min(cos, 1.0))) < 0.1
    np.testing.assert_allclose([float(moved.R), float(moved.r1)], [k * float(base.R), k * float(base.r1)], rtol=2e-3)


# --------------------------------------------------------------------------- degenerate input


def cylinder_depth(o, d, c, a, rad):
    e = d / np.linalg.norm(d, axis=-1, keepdims=True)
    a = a / np.linalg.norm(a)
    ep = e - (e @ a)[..., None] * a
    op = -c - (-c @ a) * a
    A, B, C = np.sum(ep * ep, -1), 2 * ep @ op, op @ op - rad * rad
    disc = B * B - 4 * A * C
    t = np.where(disc > 0, (-B - np.sqrt(np.maximum(disc, 0))) / (2 * A), np.nan)
    return t / np.linalg.norm(d, axis=-1)


def degenerate_scans():
    rng = np.random.default_rng(2)
    o, d = camera_rays()
    n = np.array([0.3, 0, 1.0])
    n /= np.linalg.norm(n)
    noisy = lambda t: t + rng.normal(size=t.shape) * 0.002  # noqa: E731
    return {
        "plane": (o, d, noisy(n[2] / (d @ n))),
        "sphere": (o, d, noisy(sphere_depth(o, d, np.array([0.02, 0, 1.0]), 0.25))),
        "cylinder": (o, d, noisy(cylinder_depth(o, d, np.array([0, 0, 1.0]), np.array([1.0, 0.2, 0.1]), 0.08))),
    }


@pytest.mark.parametrize("name", list(degenerate_scans()))
def test_degenerate_scans_are_flagged(name):
    o, d, t = degenerate_scans()[name]
    torus, info = fits_start(*(x.astype(np.float32) for x in (o, d, t)), jax.random.key(0))
    leaves = jax.tree_util.tree_leaves((torus, info))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves)
    assert bool(info.degenerate) and float(info.score) >= 2
    assert float(torus.R) > 0 and float(torus.r1) > 0


def test_degenerate_point_sets_are_flagged():
    rng = np.random.default_rng(3)
    sphere = rng.normal(size=(N_SAMPLE, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    phi, z = rng.uniform(0, 2 * np.pi, N_SAMPLE), rng.uniform(-1, 1, N_SAMPLE)
    cyl_n = np.c_[np.cos(phi), np.sin(phi), 0 * z]
    plane = np.c_[rng.uniform(-1, 1, (N_SAMPLE, 2)), np.zeros(N_SAMPLE)]
    for P, N in [(sphere, sphere), (0.3 * cyl_n + np.c_[0 * z, 0 * z, z], cyl_n), (plane, np.tile([0, 0, 1.0], (N_SAMPLE, 1)))]:
        torus, info = initial_guess(P, N)
        assert bool(info.degenerate) and float(info.score) >= 2
        assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(torus))
    # (N_SAMPLE points, as above: one compiled start) None finite, or four
    # valid (fit() itself refuses so few returns before any start).
    torus, info = initial_guess(np.full((N_SAMPLE, 3), np.nan), np.full((N_SAMPLE, 3), np.nan))
    assert bool(info.degenerate) and np.isfinite(float(torus.R))
    torus, info = initial_guess(sphere, sphere, np.arange(N_SAMPLE) < 4)
    assert bool(info.degenerate) and float(info.score) >= 2
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(torus))


def test_bad_arguments():
    P = np.zeros((10, 3))
    with pytest.raises(ValueError, match="model"):
        initial_guess(P, P, model="square")
    with pytest.raises(ValueError, match="shape"):
        initial_guess(P, np.zeros((9, 3)))
    with pytest.raises(ValueError, match="valid"):
        initial_guess(P, P, np.ones(9, bool))
    with pytest.raises(ValueError, match="orient"):
        normals_at_pixels(np.zeros((4, 4, 3)), np.zeros((4, 4, 3)), np.zeros((4, 4)), [0], [0], orient="up")
