"""File formats: round trips for every format, and bad files fail loudly, naming file and field."""

import dataclasses
import json
import math
import os
import tempfile
from pathlib import Path

import hypothesis.strategies as st
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from PIL import Image

from data_synth import synth
from torusfit import Camera, Torus
from torusfit._mesh import sagitta, torus_mesh
from torusfit.io import (
    Scan,
    export_mesh,
    load_fit,
    load_fit_record,
    load_points,
    load_scan,
    save_fit,
    save_scan,
    save_scan_png,
    torus_to_dict,
)

FIELDS = ("center", "axis", "R", "r1", "r2")


def assert_same_torus(a, b, **tol):
    tol = tol or dict(rtol=1e-12, atol=1e-15)
    assert a.is_segment == b.is_segment
    for name in FIELDS + (("ref_dir", "sweep") if a.is_segment else ()):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), **tol)


def assert_same_camera(a, b, atol=1e-12):
    assert (a.width, a.height) == (b.width, b.height)
    np.testing.assert_allclose(a.K, b.K, rtol=1e-12)
    np.testing.assert_allclose(a.pose, b.pose, atol=atol)


@pytest.fixture(scope="module")
def scan():
    return synth("random", 3)


@pytest.fixture(scope="module")
def segment_scan():
    s = synth("pipe_elbow", 0, resolution=(80, 60), background=True)
    assert s.truth.is_segment
    return s


# ---------------------------------------------------------------------------- .npz


@pytest.mark.parametrize("options", [{}, {"views": 3}, {"depth_kind": "range"}, {"visible": 0.5}])
def test_npz_round_trip(tmp_path, options):
    s = synth("random", 4, **options)
    path = save_scan(tmp_path / "s.npz", s)
    back = load_scan(path)
    np.testing.assert_array_equal(back.depth, s.depth)
    np.testing.assert_array_equal(back.label, s.label)
    assert_same_camera(back.camera, s.camera)
    assert_same_torus(back.truth, s.truth)
    assert (back.depth_kind, back.unit, back.seed) == (s.depth_kind, "m", s.seed)
    assert back.noise == s.noise and back.meta == s.meta
    # the scan's rays reproduce its points
    np.testing.assert_allclose(back.points(), s.points(), atol=1e-12)


def test_npz_round_trip_segment_truth(tmp_path, segment_scan):
    back = load_scan(save_scan(tmp_path / "seg.npz", segment_scan))
    assert_same_torus(back.truth, segment_scan.truth)
    assert back.meta["occluders"][0]["type"] == "plane"


def _in_mm(s):
    cam = s.camera
    camera = Camera(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy,
                    rotation=cam.rotation, translation=cam.translation * 1000)
    t = s.truth
    truth = Torus(t.center * 1000, t.axis, t.R * 1000, t.r1 * 1000, t.r2 * 1000)
    return dataclasses.replace(s, depth=s.depth.astype(np.float64) * 1000, camera=camera,
                               unit="mm", truth=truth)


def test_units_come_back_in_metres(tmp_path, scan):
    mm = _in_mm(scan)
    path = save_scan(tmp_path / "mm.npz", mm)
    back = load_scan(path)
    assert back.unit == "m"
    np.testing.assert_allclose(back.depth, scan.depth, rtol=1e-6)
    np.testing.assert_allclose(back.camera.translation, scan.camera.translation, rtol=1e-12)
    assert_same_torus(back.truth, scan.truth, rtol=1e-12, atol=1e-15)
    kept = load_scan(path, unit=None)
    assert kept.unit == "mm"
    np.testing.assert_array_equal(kept.depth, mm.depth)
    cm = load_scan(path, unit="cm")
    np.testing.assert_allclose(cm.depth, scan.depth * 100, rtol=1e-6)


# ---------------------------------------------------------------------------- PNG / NPY + JSON


def test_png_round_trip_and_open3d_layout(tmp_path, segment_scan):
    (png,) = save_scan_png(tmp_path / "d.png", segment_scan)
    raw = np.array(Image.open(png))
    assert raw.dtype == np.uint16
    np.testing.assert_array_equal(raw == 0, np.isnan(segment_scan.depth))
    meta = json.loads(png.with_suffix(".json").read_text())
    K = np.asarray(segment_scan.camera.K)
    assert (meta["width"], meta["height"]) == (80, 60)
    # Open3D PinholeCameraIntrinsic: 9 numbers, column-major
    np.testing.assert_allclose(meta["intrinsic_matrix"],
                               [K[0, 0], 0, 0, 0, K[1, 1], 0, K[0, 2], K[1, 2], 1])
    # Open3D extrinsic: column-major, camera-from-world
    ext = np.asarray(meta["extrinsic"]).reshape(4, 4).T
    p_world = np.asarray(segment_scan.truth.center)
    p_cam = ext @ np.append(p_world, 1.0)
    uv, z = segment_scan.camera.project(p_world)
    np.testing.assert_allclose(p_cam[2], z, rtol=1e-12)
    assert meta["depth_scale"] == 1000.0 and meta["depth_kind"] == "z"
    back = load_scan(png)
    assert_same_camera(back.camera, segment_scan.camera)
    assert_same_torus(back.truth, segment_scan.truth)
    np.testing.assert_allclose(back.depth, segment_scan.depth, atol=5.01e-4, equal_nan=True)
    assert back.noise == segment_scan.noise and back.seed == segment_scan.seed


def test_png_multi_view(tmp_path):
    s = synth("random", 2, views=2)
    paths = save_scan_png(tmp_path / "v.png", s)
    assert [p.name for p in paths] == ["v_0.png", "v_1.png"]
    for k, p in enumerate(paths):
        back = load_scan(p)
        assert_same_camera(back.camera, s.camera.view(k))
        np.testing.assert_allclose(back.depth, s.depth[k], atol=5.01e-4, equal_nan=True)


def _intrinsics_json(cam, **extra):
    K = np.asarray(cam.K)
    d = {"width": cam.width, "height": cam.height,
         "intrinsic_matrix": K.T.reshape(-1).tolist()}
    d.update(extra)
    return d


def test_npy_float_and_uint16(tmp_path, scan):
    cam = scan.camera
    pose = np.asarray(cam.pose).tolist()
    np.save(tmp_path / "f.npy", np.nan_to_num(scan.depth, nan=0.0))
    (tmp_path / "f.json").write_text(json.dumps(_intrinsics_json(cam, pose=pose)))
    back = load_scan(tmp_path / "f.npy")
    np.testing.assert_array_equal(back.depth, scan.depth)
    assert_same_camera(back.camera, cam)
    mm = np.round(np.nan_to_num(scan.depth, nan=0.0) * 1000).astype(np.uint16)
    np.save(tmp_path / "u.npy", mm)
    (tmp_path / "cam.json").write_text(json.dumps(_intrinsics_json(cam, pose=pose)))
    back = load_scan(tmp_path / "u.npy", intrinsics=tmp_path / "cam.json")
    np.testing.assert_allclose(back.depth, scan.depth, atol=5.01e-4, equal_nan=True)
    # float millimetres, with the unit stated (it also scales the pose's translation)
    pose_mm = np.asarray(cam.pose).copy()
    pose_mm[:3, 3] *= 1000
    np.save(tmp_path / "m.npy", np.nan_to_num(scan.depth.astype(np.float64) * 1000))
    (tmp_path / "m.json").write_text(json.dumps(_intrinsics_json(cam, pose=pose_mm.tolist(),
                                                                 unit="mm")))
    back = load_scan(tmp_path / "m.npy")
    np.testing.assert_allclose(back.depth, scan.depth, rtol=1e-6)
    assert_same_camera(back.camera, cam, atol=1e-12)


def test_json_variants(tmp_path, scan):
    cam = scan.camera
    K = np.asarray(cam.K)
    ext = np.linalg.inv(np.asarray(cam.pose))
    np.save(tmp_path / "d.npy", np.nan_to_num(scan.depth))
    params = {"class_name": "PinholeCameraParameters", "version_major": 1, "version_minor": 0,
              "intrinsic": _intrinsics_json(cam), "extrinsic": ext.T.reshape(-1).tolist()}
    (tmp_path / "o3d.json").write_text(json.dumps(params))
    assert_same_camera(load_scan(tmp_path / "d.npy", intrinsics=tmp_path / "o3d.json").camera, cam)
    rs = {"width": cam.width, "height": cam.height, "fx": K[0, 0], "fy": K[1, 1],
          "ppx": K[0, 2], "ppy": K[1, 2], "pose": np.asarray(cam.pose).tolist()}
    (tmp_path / "rs.json").write_text(json.dumps(rs))
    assert_same_camera(load_scan(tmp_path / "d.npy", intrinsics=tmp_path / "rs.json").camera, cam)


# ---------------------------------------------------------------------------- bad files

REQUIRED = ("format", "version", "depth", "depth_kind", "unit", "K", "pose")


def _arrays(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def good_npz(tmp_path_factory, segment_scan):
    return save_scan(tmp_path_factory.mktemp("good") / "good.npz", segment_scan)


@pytest.mark.parametrize("key", REQUIRED)
def test_missing_key_names_file_and_field(tmp_path, good_npz, key):
    a = _arrays(good_npz)
    del a[key]
    path = tmp_path / "bad.npz"
    np.savez(path, **a)
    with pytest.raises(ValueError, match=rf"bad\.npz.*'{key}'.*missing"):
        load_scan(path)


def _bad(a, key, value):
    a = dict(a)
    a[key] = value
    return a


@pytest.mark.parametrize(
    "change, field",
    [
        (lambda a: _bad(a, "depth", np.nan_to_num(a["depth"]).astype(np.int32)), "depth"),
        (lambda a: _bad(a, "depth", a["depth"][0]), "depth"),
        (lambda a: _bad(a, "depth", np.where(np.isnan(a["depth"]), -1.0, a["depth"])), "depth"),
        (lambda a: _bad(a, "depth", np.where(np.isnan(a["depth"]), np.inf, a["depth"])), "depth"),
        (lambda a: _bad(a, "K", a["K"][:2]), "K"),
        (lambda a: _bad(a, "K", np.full((3, 3), np.nan)), "K"),
        (lambda a: _bad(a, "pose", np.eye(4) * 2), "pose"),
        (lambda a: _bad(a, "pose", np.ones((4, 4))), "pose"),
        (lambda a: _bad(a, "unit", np.array("furlong")), "unit"),
        (lambda a: _bad(a, "depth_kind", np.array("disparity")), "depth_kind"),
        (lambda a: _bad(a, "format", np.array("something else")), "format"),
        (lambda a: _bad(a, "version", np.array(7)), "version"),
        (lambda a: _bad(a, "truth_R", np.array(-1.0)), "truth"),
        (lambda a: {k: v for k, v in a.items() if k != "truth_r2"}, "truth_r2"),
        (lambda a: {k: v for k, v in a.items() if k != "truth_sweep"}, "sweep"),
        (lambda a: _bad(a, "label", a["label"][:, :3]), "label"),
        (lambda a: _bad(a, "noise", np.array("{not json")), "noise"),
    ],
)
def test_bad_field_names_file_and_field(tmp_path, good_npz, change, field):
    path = tmp_path / "bad.npz"
    np.savez(path, **change(_arrays(good_npz)))
    with pytest.raises(ValueError, match=rf"bad\.npz.*{field}"):
        load_scan(path)


class _Payload:
    def __reduce__(self):
        return (os.mkdir, (str(Path(tempfile.gettempdir()) / "torusfit_pwned"),))


def test_loading_never_unpickles(tmp_path, good_npz):
    marker = Path(tempfile.gettempdir()) / "torusfit_pwned"
    if marker.exists():
        marker.rmdir()
    a = _arrays(good_npz)
    a["meta"] = np.array([_Payload()], dtype=object)
    path = tmp_path / "evil.npz"
    np.savez(path, **a)
    with pytest.raises(ValueError, match="evil.npz"):
        load_scan(path)
    np.save(tmp_path / "evil.npy", np.array([_Payload()], dtype=object))
    with pytest.raises(ValueError, match="evil.npy"):
        load_scan(tmp_path / "evil.npy")
    assert not marker.exists()


def test_bad_png_and_json(tmp_path, segment_scan):
    (png,) = save_scan_png(tmp_path / "d.png", segment_scan)
    Image.fromarray(np.zeros((60, 80), np.uint8)).save(tmp_path / "eight.png")
    (tmp_path / "eight.json").write_text(png.with_suffix(".json").read_text())
    with pytest.raises(ValueError, match=r"eight\.png.*'depth'.*16-bit"):
        load_scan(tmp_path / "eight.png")
    Image.fromarray(np.zeros((60, 80, 3), np.uint8)).save(tmp_path / "rgb.png")
    with pytest.raises(ValueError, match=r"rgb\.png.*16-bit"):
        load_scan(tmp_path / "rgb.png", intrinsics=png.with_suffix(".json"))
    # missing intrinsics
    (tmp_path / "lonely.png").write_bytes(png.read_bytes())
    with pytest.raises(ValueError, match=r"lonely\.json.*not found \(pass intrinsics=\)"):
        load_scan(tmp_path / "lonely.png")
    with pytest.raises(ValueError, match=r"other\.json: intrinsics JSON not found$"):
        load_scan(tmp_path / "lonely.png", intrinsics=tmp_path / "other.json")
    with pytest.raises(ValueError, match=r"nope\.json: fit JSON not found$"):
        load_fit_record(tmp_path / "nope.json")
    meta = json.loads(png.with_suffix(".json").read_text())
    for key in ("intrinsic_matrix", "width"):
        broken = {k: v for k, v in meta.items() if k != key}
        (tmp_path / "x.json").write_text(json.dumps(broken))
        with pytest.raises(ValueError, match=rf"x\.json.*{key}"):
            load_scan(png, intrinsics=tmp_path / "x.json")
    (tmp_path / "x.json").write_text(json.dumps({**meta, "width": 81}))
    with pytest.raises(ValueError, match=r"x\.json.*width"):
        load_scan(png, intrinsics=tmp_path / "x.json")
    (tmp_path / "x.json").write_text(json.dumps({**meta, "depth_scale": -1}))
    with pytest.raises(ValueError, match=r"x\.json.*depth_scale"):
        load_scan(png, intrinsics=tmp_path / "x.json")
    with pytest.raises(FileNotFoundError):
        load_scan(tmp_path / "absent.npz")
    with pytest.raises(ValueError, match="unknown scan format"):
        load_scan(png.with_suffix(".json"))


def _check_loaded_or_refused(path, **kw):
    try:
        s = load_scan(path, **kw)
    except ValueError as e:
        assert str(path.name) in str(e)
        return
    assert isinstance(s, Scan) and s.depth.dtype == np.float32
    assert not np.any(s.depth < 0) and not np.any(np.isinf(s.depth))


FIXTURES_OK = [HealthCheck.function_scoped_fixture]  # the fixtures are read-only


@settings(max_examples=60, deadline=None, suppress_health_check=FIXTURES_OK)
@given(data=st.data())
def test_truncated_or_corrupted_npz(good_npz, data):
    raw = good_npz.read_bytes()
    if data.draw(st.booleans()):
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    else:
        raw = bytearray(raw)
        for _ in range(data.draw(st.integers(1, 8))):
            raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
        raw = bytes(raw)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "fuzz.npz"
        path.write_bytes(raw)
        _check_loaded_or_refused(path)


@settings(max_examples=40, deadline=None, suppress_health_check=FIXTURES_OK)
@given(data=st.data(), target=st.sampled_from(["png", "json"]))
def test_truncated_or_corrupted_png_and_json(tmp_path_factory, segment_scan, data, target):
    base = tmp_path_factory.getbasetemp() / "pngfuzz"
    base.mkdir(exist_ok=True)
    if not (base / "d.png").exists():
        save_scan_png(base / "d.png", segment_scan)
    files = {"png": (base / "d.png").read_bytes(), "json": (base / "d.json").read_bytes()}
    raw = files[target]
    if data.draw(st.booleans()):
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    else:
        raw = bytearray(raw)
        for _ in range(data.draw(st.integers(1, 8))):
            raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
        raw = bytes(raw)
    files[target] = raw
    with tempfile.TemporaryDirectory() as d:
        for ext, content in files.items():
            (Path(d) / f"fuzz.{ext}").write_bytes(content)
        try:
            load_scan(Path(d) / "fuzz.png")
        except ValueError as e:
            assert "fuzz." in str(e)


# ---------------------------------------------------------------------------- point clouds


@pytest.mark.parametrize("fmt", ["ply", "xyz", "obj"])
def test_points_round_trip(tmp_path, fmt):
    pts = np.random.default_rng(0).normal(size=(50, 3))
    path = tmp_path / f"p.{fmt}"
    if fmt == "xyz":
        np.savetxt(path, pts, fmt="%.17g")
    elif fmt == "obj":
        path.write_text("".join("v %.9g %.9g %.9g\n" % tuple(p) for p in pts))
    else:
        trimesh.PointCloud(pts).export(path)
    # trimesh writes float32 PLY; the OBJ has 9 digits
    tol = dict(rtol=1e-12, atol=0) if fmt == "xyz" else dict(rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(load_points(path), pts, **tol)
    np.testing.assert_allclose(load_points(path, file_unit="mm"), pts / 1000, rtol=1e-6, atol=1e-9)


def test_bad_point_files(tmp_path):
    (tmp_path / "junk.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 9\n")
    with pytest.raises(ValueError, match=r"junk\.ply"):
        load_points(tmp_path / "junk.ply")
    (tmp_path / "empty.xyz").write_text("")
    with pytest.raises(ValueError, match=r"empty\.xyz"):
        load_points(tmp_path / "empty.xyz")
    with pytest.raises(ValueError, match="unknown point-cloud format"):
        load_points(tmp_path / "x.las")


# ---------------------------------------------------------------------------- fit results


@dataclasses.dataclass
class _FakeResult:
    torus: Torus
    stderr: dict
    converged: bool
    message: str
    num_steps: int
    cost: float


@pytest.mark.parametrize("segment", [False, True])
def test_fit_json_round_trip(tmp_path, segment):
    seg = dict(ref_dir=[0.0, 1.0, 0.0], sweep=1.2) if segment else {}
    t = Torus([0.1, 0.2, 0.3], [0.0, 0.6, 0.8], 0.3, 0.05, 0.07, **seg)
    path = save_fit(tmp_path / "fit.json", t)
    assert_same_torus(load_fit(path), t)
    res = _FakeResult(t, {"R": 1e-4, "center": [1e-4, 2e-4, 3e-4]}, True, "ok", 12,
                      jnp.asarray(3.5e-6))
    path = save_fit(tmp_path / "fit2.json", res, status={"preset": "x"})
    rec = load_fit_record(path)
    assert_same_torus(rec["torus"], t)
    assert rec["status"] == {"converged": True, "message": "ok", "num_steps": 12, "cost": 3.5e-6,
                             "preset": "x"}
    np.testing.assert_allclose(rec["stderr"]["center"], [1e-4, 2e-4, 3e-4])
    # lengths in another unit
    mm = load_fit_record(save_fit(tmp_path / "mm.json", res, unit="mm"))
    np.testing.assert_allclose(mm["torus"].R, 0.3e-3)
    np.testing.assert_allclose(mm["stderr"]["R"], 1e-7)


def test_bad_fit_json(tmp_path):
    good = {"format": "torusfit.fit", "version": 1, "unit": "m",
            "torus": torus_to_dict(Torus.circular([0.0, 0, 0], [0.0, 0, 1], 1.0, 0.2))}
    for broken, field in [
        ({**good, "torus": {**good["torus"], "R": -1.0}}, "torus"),
        ({**good, "torus": {k: v for k, v in good["torus"].items() if k != "r1"}}, "torus.r1"),
        ({k: v for k, v in good.items() if k != "torus"}, "torus"),
        ({**good, "format": "nope"}, "format"),
        ({**good, "unit": "parsec"}, "unit"),
    ]:
        (tmp_path / "f.json").write_text(json.dumps(broken))
        with pytest.raises(ValueError, match=rf"f\.json.*'{field}'"):
            load_fit(tmp_path / "f.json")


# ---------------------------------------------------------------------------- mesh export

MESH_TORI = {
    "circular": Torus.circular([0.1, 0.2, 0.3], [0.0, 0.0, 1.0], 0.2, 0.05),
    "elliptical": Torus([0.0, 0.0, 0.0], [1.0, 1.0, 0.0], 0.3, 0.06, 0.12),
    "fat": Torus.circular([0.0, 0.0, 0.0], [0.0, 1.0, 0.0], 1.0, 0.9),
    "elbow": Torus.circular([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 0.15, 0.05, ref_dir=[1.0, 0, 0],
                            sweep=math.pi / 2),
    "elliptical_segment": Torus([0.0, 0.0, 0.0], [0.2, 0.3, 1.0], 0.3, 0.1, 0.04,
                                ref_dir=[1.0, 0, 0], sweep=5.0),
}


@pytest.mark.parametrize("fmt", ["ply", "obj", "stl", "glb"])
@pytest.mark.parametrize("name", sorted(MESH_TORI))
def test_export_mesh_is_watertight_with_the_right_volume(tmp_path, name, fmt):
    t = MESH_TORI[name]
    path = tmp_path / f"m.{fmt}"
    export_mesh(t, path)
    mesh = trimesh.load(path, force="mesh")
    mesh.merge_vertices()
    expected = 2 * math.pi**2 * float(t.R * t.r1 * t.r2)
    if t.is_segment:
        expected *= float(t.sweep) / (2 * math.pi)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0
    assert abs(mesh.volume / expected - 1) < 0.005, mesh.volume / expected - 1


@settings(max_examples=25, deadline=None)
@given(
    R=st.floats(0.01, 10.0),
    ratio=st.floats(0.02, 0.95),
    ellipticity=st.floats(0.3, 3.0),
    sweep=st.one_of(st.none(), st.floats(0.05, 2 * math.pi)),
)
def test_mesh_volume_and_sagitta_bound(R, ratio, ellipticity, sweep):
    seg = {} if sweep is None else dict(ref_dir=[1.0, 0.0, 0.0], sweep=sweep)
    t = Torus([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], R, ratio * R, ratio * R * ellipticity, **seg)
    mesh = torus_mesh(t)
    assert mesh.is_watertight
    assert abs(mesh.volume / float(t.volume()) - 1) < 0.005
    # vertices on the surface, face centroids (of the tube, without caps) within the bound
    tube = torus_mesh(t, caps=False)
    R_, r1, r2 = R, ratio * R, ratio * R * ellipticity
    for P, tol in ((tube.vertices, 1e-9 * R), (tube.triangles_center, sagitta(t))):
        rho, y = np.hypot(P[:, 0], P[:, 1]), P[:, 2]
        F = ((rho - R_) / r1) ** 2 + (y / r2) ** 2 - 1
        dist = np.abs(F) / np.hypot(2 * (rho - R_) / r1**2, 2 * y / r2**2)
        assert np.all(dist <= tol * 1.01 + 1e-12)


@pytest.mark.parametrize("sweep", [None, 2.0])
def test_spindle_mesh_encloses_the_apple(sweep):
    """r1 > R: the surface is the outer ("apple") sheet; its mesh has poles on the axis."""
    R, r1, r2 = 1.0, 1.5, 0.8
    seg = {} if sweep is None else dict(ref_dir=[1.0, 0.0, 0.0], sweep=sweep)
    mesh = torus_mesh(Torus([0.0, 0, 0], [0.0, 0, 1], R, r1, r2, **seg))
    assert mesh.is_watertight and mesh.is_winding_consistent
    # volume of revolution of the part of the ellipse at rho >= 0 (midpoint rule)
    y = (np.arange(200_000) + 0.5) / 200_000 * 2 * r2 - r2
    half = r1 * np.sqrt(1 - (y / r2) ** 2)
    area = np.pi * ((R + half) ** 2 - np.maximum(R - half, 0) ** 2)
    volume = area.sum() * (2 * r2 / len(y)) * ((sweep or 2 * math.pi) / (2 * math.pi))
    assert abs(mesh.volume / volume - 1) < 0.005
