"""Synthetic scans: points on the surface, noise statistics, segments, occlusion, seeds, CLI."""

import math
from pathlib import Path

import hypothesis.strategies as st
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings

import data_synth
from data_synth import (
    Dropout,
    FlyingPixels,
    GaussianNoise,
    KinectNoise,
    Outliers,
    Plane,
    Scene,
    make_scene,
    render,
    render_clean,
    synth,
)
from torusfit import Camera, Torus, intersect
from torusfit.io import load_scan

RES = (80, 60)  # keep renders small; the presets' own cameras are checked without rendering
EPS32 = 2.0**-24


def _local(torus, P):
    C = np.asarray(torus.center, np.float64)
    A = np.asarray(torus.axis, np.float64)
    A = A / np.linalg.norm(A)
    Q = P - C
    y = Q @ A
    rho = np.linalg.norm(Q - y[..., None] * A, axis=-1)
    return rho, y


def surface_distance(torus, P):
    """First-order distance ``|F| / |grad F|`` of points ``P`` (N, 3) from the torus surface."""
    R, r1, r2 = (float(getattr(torus, n)) for n in ("R", "r1", "r2"))
    rho, y = _local(torus, np.asarray(P, np.float64))
    F = ((rho - R) / r1) ** 2 + (y / r2) ** 2 - 1
    grad = np.hypot(2 * (rho - R) / r1**2, 2 * y / r2**2)
    return np.abs(F) / grad


def segment_angle(torus, P):
    A = np.asarray(torus.axis, np.float64)
    A = A / np.linalg.norm(A)
    e1 = np.asarray(torus.ref_dir, np.float64)
    e2 = np.cross(A, e1)
    Q = np.asarray(P, np.float64) - np.asarray(torus.center, np.float64)
    return np.mod(np.arctan2(Q @ e2, Q @ e1), 2 * math.pi)


def _torus_points(scan):
    """World points (float64 arithmetic on the float32 depths) of the torus pixels."""
    cam = scan.camera
    o, d = (np.asarray(x, np.float64) for x in cam.rays(unit=scan.depth_kind == "range"))
    m = (scan.label == 0) & np.isfinite(scan.depth)
    z = scan.depth.astype(np.float64)[m]
    return o[m] + z[:, None] * d[m], z, np.linalg.norm(d[m], axis=-1), m


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 10_000), kind=st.sampled_from(["z", "range"]))
def test_depth_to_points_lands_on_surface_without_noise(seed, kind):
    scan = synth("random", seed, noise=False, depth_kind=kind)
    assert scan.depth.dtype == np.float32
    P, z, dn, m = _torus_points(scan)
    assert m.sum() > 20
    # the only error left is rounding the depth to float32: |dz| <= z eps32 / 2 along d
    dist = surface_distance(scan.truth, P)
    tol = z * dn * EPS32 + 1e-12
    assert np.all(dist <= tol), (dist / tol).max()
    # and Camera.depth_to_points (in the camera's dtype) agrees
    P2 = np.asarray(scan.camera.depth_to_points(scan.depth, kind=kind))[m]
    np.testing.assert_allclose(P2, P, rtol=0, atol=1e-12)
    if scan.truth.is_segment:
        assert np.all(segment_angle(scan.truth, P) <= float(scan.truth.sweep) + 1e-9)


def test_points_on_surface_float32_rendering():
    """The library default (float32 everywhere): points within a few float32 ulps of the size."""
    scene = make_scene("random", 7, noise=False)
    t = scene.torus
    f32 = lambda x: jnp.asarray(np.asarray(x, np.float64), jnp.float32)  # noqa: E731
    seg = dict(ref_dir=f32(t.ref_dir), sweep=f32(t.sweep)) if t.is_segment else {}
    torus = Torus(f32(t.center), f32(t.axis), f32(t.R), f32(t.r1), f32(t.r2), **seg)
    c = scene.camera
    cam = Camera(c.width, c.height, f32(c.fx), f32(c.fy), f32(c.cx), f32(c.cy),
                 rotation=f32(c.rotation), translation=f32(c.translation))
    scan = render(scene.replace(torus=torus, camera=cam), 0)
    assert cam.rays()[1].dtype == jnp.float32
    P, z, dn, m = _torus_points(scan)
    dist = surface_distance(t, P)
    size = float(t.size) + np.linalg.norm(np.asarray(t.center) - np.asarray(c.translation))
    assert np.all(dist <= 64 * EPS32 * size), dist.max() / (EPS32 * size)


def test_gaussian_noise_is_along_the_ray_with_its_sigma():
    sigma = 0.002
    scene = make_scene("random", 0).replace(noise=(GaussianNoise(sigma),))
    clean, label = render_clean(scene)
    scan = render(scene, seed=5)
    m = (label == 0) & np.isfinite(scan.depth)
    dz = scan.depth[m].astype(np.float64) - clean[m]
    assert m.sum() > 300
    assert abs(dz.std() / sigma - 1) < 0.15 and abs(dz.mean()) < 4 * sigma / math.sqrt(m.sum())
    P, z, dn, _ = _torus_points(scan)
    dist = surface_distance(scan.truth, P)
    assert np.sqrt(np.mean(dist**2)) <= 1.1 * sigma * np.sqrt(np.mean(dn**2))


def test_kinect_model_sigma_and_quantisation():
    k = KinectNoise()
    assert k.sigma(0.4) == pytest.approx(0.0012)
    assert k.sigma(1.4) == pytest.approx(0.0012 + 0.0019)
    z = np.full((400, 500), 2.0)
    out = k.apply(z, None, np.random.default_rng(0))
    np.testing.assert_allclose(out / 0.001, np.round(out / 0.001), atol=1e-9)
    expected = math.sqrt(k.sigma(2.0) ** 2 + 0.001**2 / 12)
    assert abs(out.std() / expected - 1) < 0.02


def test_dropout_and_outliers_fractions():
    rng = np.random.default_rng(1)
    z = np.full((300, 300), 1.5)
    z[:10] = np.nan
    out = Dropout(0.1).apply(z, None, rng)
    frac = np.isnan(out[10:]).mean()
    assert abs(frac - 0.1) < 0.01
    out = Outliers(0.05, 0.5, 1.5).apply(z, None, rng)
    moved = np.isfinite(out) & (out != z)
    assert abs(moved[10:].mean() - 0.05) < 0.008
    # wrong depths stay on their ray: z-depth scaled within [low, high]
    ratio = out[moved] / z[moved]
    assert ratio.min() >= 0.5 and ratio.max() <= 1.5
    assert np.all(np.isnan(out[:10]))


def test_flying_pixels_only_at_depth_edges():
    z = np.full((40, 60), 1.0)
    z[:, 30:] = 2.0
    z[:5] = np.nan
    out = FlyingPixels(fraction=1.0).apply(z, None, np.random.default_rng(2))
    changed = ~((out == z) | (np.isnan(out) & np.isnan(z)))
    rows, cols = np.nonzero(changed)
    near_step = (cols >= 29) & (cols <= 30)
    near_hole = rows <= 5
    assert changed.any() and np.all(near_step | near_hole)
    # mixed pixels lie between the two sides of the step
    step = changed & ~np.isnan(z) & (np.arange(40)[:, None] > 5)
    assert np.all((out[step] >= 1.0) & (out[step] <= 2.0))


def test_seeded_scans_are_reproducible():
    for preset in ("pipe_elbow", "tyre"):
        a = synth(preset, 11, resolution=RES)
        b = synth(preset, 11, resolution=RES)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.label, b.label)
        assert a.seed == 11 and a.noise == b.noise and a.noise
        c = synth(preset, 12, resolution=RES)
        assert not np.array_equal(np.nan_to_num(a.depth), np.nan_to_num(c.depth))


@pytest.mark.parametrize("seed", range(5))
def test_pipe_elbow_preset_is_as_stated(seed):
    scene = make_scene("pipe_elbow", seed)
    cam, t = scene.camera, scene.torus
    assert (cam.width, cam.height) == (160, 120)
    assert float(cam.fx) == pytest.approx(80 / math.tan(math.radians(22.5)))
    assert t.is_segment and float(t.sweep) == pytest.approx(math.pi / 2)
    R, r = float(t.R), float(t.r1)
    assert 0.10 <= R <= 0.25 and 0.2 * R <= r <= 0.45 * R and float(t.r2) == r
    centroid = data_synth._presets._segment_centroid(t)
    dist = np.linalg.norm(centroid - np.asarray(cam.translation))
    assert 0.8 - 1e-9 <= dist <= 1.5 + 1e-9


@pytest.mark.parametrize("preset", sorted(data_synth.PRESETS))
def test_presets_state_their_camera(preset):
    scene = make_scene(preset, 0)
    assert scene.name == preset
    assert f"{scene.camera.width}x{scene.camera.height}" in scene.description
    assert "HFOV" in scene.description and " m" in scene.description
    elliptic = preset in ("tyre", "elliptical")
    t = scene.torus
    assert (abs(float(t.r1) / float(t.r2) - 1) > 0.1) == elliptic
    assert float(t.r1) < float(t.R)


def test_segment_gap_shows_what_is_behind():
    """Rays through the missing part of the ring reach the inner wall or the wall behind."""
    full = Torus.circular([0.0, 0, 0], [0.0, 0, 1], 0.2, 0.07)
    seg = Torus.circular([0.0, 0, 0], [0.0, 0, 1], 0.2, 0.07, ref_dir=[1.0, 0, 0],
                         sweep=3 * math.pi / 2)
    cam = Camera.look_at([0.6, -0.5, 0.6], [0.0, 0, 0], [0.0, 0, 1], width=80, height=60,
                         hfov=math.radians(60))
    wall = Plane([0.0, 0.0, -0.3], [0.0, 0.0, 1.0])
    depth, label = render_clean(Scene(torus=seg, camera=cam, occluders=(wall,)))
    o, d = cam.rays()
    h_full = intersect(full, o, d)
    h_seg = intersect(seg, o, d)
    t_wall = np.asarray(wall.intersect(o, d))
    # the renderer takes the segment's own hits, else the wall
    np.testing.assert_array_equal(label == 0, np.asarray(h_seg.hit))
    np.testing.assert_allclose(depth[label == 0], np.asarray(h_seg.t)[label == 0], rtol=1e-12)
    np.testing.assert_allclose(depth[label == 1], t_wall[label == 1], rtol=1e-12)
    ang = segment_angle(seg, np.asarray(h_full.point))
    gap = np.asarray(h_full.hit) & (ang > 3 * math.pi / 2)
    sees_wall = gap & (label == 1)
    sees_inside = gap & (label == 0) & (np.asarray(h_seg.t) > np.asarray(h_full.t) + 1e-6)
    assert sees_wall.sum() > 20 and sees_inside.sum() > 5


@pytest.mark.parametrize("side", ["left", "right", "top", "bottom"])
def test_board_leaves_a_third_in_view(side):
    clean = make_scene("elliptical", 4, noise=False, resolution=RES)
    _, label0 = render_clean(clean)
    scene = make_scene("elliptical", 4, noise=False, resolution=RES, visible=1 / 3, side=side)
    _, label = render_clean(scene)
    seen = (label == 0).sum() / (label0 == 0).sum()
    assert abs(seen - 1 / 3) < 0.06, seen
    assert np.all(label0[label == 0] == 0)  # the board only hides
    assert (label == 1).any()


def test_views_render_like_single_cameras():
    scene = make_scene("elliptical", 2, views=3, noise=False, resolution=RES)
    assert scene.camera.batch_shape == (3,)
    depth, label = render_clean(scene)
    assert depth.shape == (3, 60, 80)
    poses = np.asarray(scene.camera.pose)
    assert not np.allclose(poses[0], poses[1])
    for k in range(3):
        dk, lk = render_clean(scene.replace(camera=scene.camera.view(k)))
        np.testing.assert_array_equal(lk, label[k])
        np.testing.assert_allclose(dk, depth[k], rtol=1e-12)
        assert (lk == 0).sum() > 100


def test_cli_render_and_list(tmp_path, capsys):
    out = tmp_path / "a.npz"
    assert data_synth.main(["render", "random", "--seed", "2", "-o", str(out), "--png",
                            "--resolution", "80x60"]) == 0
    assert out.exists() and (tmp_path / "a.png").exists() and (tmp_path / "a.json").exists()
    scan = load_scan(out)
    ref = synth("random", 2, resolution=RES)
    np.testing.assert_array_equal(scan.depth, ref.depth)
    png = load_scan(tmp_path / "a.png")
    np.testing.assert_allclose(png.depth, ref.depth, atol=5.01e-4, equal_nan=True)
    assert data_synth.main(["list"]) == 0
    listed = capsys.readouterr().out
    assert all(name in listed for name in data_synth.PRESETS)
    assert data_synth.main(["render", "random", "--count", "2", "--seed", "5", "-o",
                            str(tmp_path / "many"), "--resolution", "80x60", "--no-noise"]) == 0
    assert sorted(p.name for p in (tmp_path / "many").iterdir()) == [
        "random_s5.npz", "random_s6.npz"]


def test_committed_samples_load():
    samples = Path(data_synth.__file__).parent / "samples"
    files = sorted(samples.glob("*.npz")) + sorted(samples.glob("*.png"))
    assert len(files) >= 5
    assert sum(f.stat().st_size for f in samples.iterdir()) < 5 * 2**20
    for f in files:
        scan = load_scan(f)
        assert scan.truth is not None and scan.seed is not None and scan.noise
        assert np.isfinite(scan.depth).mean() > 0.01
