"""File formats: depth scans, point clouds, fit results and mesh export.

Scans
-----
:func:`load_scan` reads three forms and returns a :class:`Scan`, with lengths
in metres unless ``unit=`` asks for another unit:

* ``.npz``, torusfit's own scan file (written by :func:`save_scan`), holding
  these arrays (``V`` is absent for one view; ``(V, ...)`` for several):

  ==============  ============================  ==========================================
  key             dtype, shape                  meaning
  ==============  ============================  ==========================================
  format          str                           ``"torusfit.scan"``
  version         int                           ``1``
  depth           float32 ``V + (H, W)``        depth, NaN = no return
  depth_kind      str                           ``"z"`` (along the optical axis) or
                                                ``"range"`` (from the optical centre)
  unit            str                           length unit of depth, pose, truth:
                                                ``m``, ``cm``, ``mm``, ``um``, ``in``, ``ft``
  K               float64 ``V + (3, 3)``        intrinsics ``[[fx,0,cx],[0,fy,cy],[0,0,1]]``,
                                                pixel-centre convention (OpenCV)
  pose            float64 ``V + (4, 4)``        world-from-camera (OpenCV camera axes)
  label           int8 ``V + (H, W)``           optional: what each pixel saw before noise:
                                                -1 nothing, 0 the torus, k the k-th occluder
  truth_center    float64 ``(3,)``              optional ground truth (all of ``truth_*``
  truth_axis      float64 ``(3,)``              or none): the :class:`~torusfit.Torus`
  truth_R         float64 ``()``                fields; ``truth_ref_dir`` and
  truth_r1        float64 ``()``                ``truth_sweep`` only for a segment
  truth_r2        float64 ``()``
  truth_ref_dir   float64 ``(3,)``
  truth_sweep     float64 ``()``
  noise           str                           optional: JSON list of the noise models
  seed            int64                         optional: the generator's seed
  meta            str                           optional: JSON object (preset, occluders...)
  ==============  ============================  ==========================================

* ``.npy`` depth (float: NaN or 0 = no return, in the JSON's ``unit``;
  ``uint16``: raw counts, ``depth / depth_scale`` metres) plus a JSON of
  intrinsics (``intrinsics=``, default the same name with ``.json``);
* ``.png``, a 16-bit single-channel depth image (0 = no return, counts of
  ``1 / depth_scale`` metres, millimetres by default) plus a JSON, the form
  RealSense and Azure Kinect tools ship.

The JSON follows Open3D's ``PinholeCameraIntrinsic`` layout (``width``,
``height``, ``intrinsic_matrix`` as 9 numbers, column-major) and may add
Open3D's ``extrinsic`` (16 numbers, column-major, camera-from-world, as in
``PinholeCameraParameters``, which is also accepted with its ``intrinsic``
object). It may also hold ``fx``, ``fy``, ``cx`` (or ``ppx``), ``cy``
(or ``ppy``) instead of the matrix, and torusfit's keys: ``depth_scale``
(counts per metre, default 1000), ``depth_kind`` (default ``"z"``), ``unit``
(of the extrinsic and truth, default ``"m"``), ``pose`` (world-from-camera,
row-major 4 x 4, instead of ``extrinsic``), ``truth``, ``noise`` and ``seed``.

Every loader checks what it reads: a missing key, wrong shape or dtype,
negative depth, missing intrinsics or a PNG that is not 16-bit raises
``ValueError`` naming the file and the field, and nothing half-loaded is
returned. Nothing is ever unpickled (``allow_pickle=False``), so a file from a
stranger cannot run code.

Other files
-----------
:func:`load_points` reads point clouds (PLY, XYZ, OBJ) through trimesh;
:func:`save_fit` / :func:`load_fit` keep fit results as JSON (:func:`fit_record`
is the same record as a dict; ``torusfit fit`` writes one per line of a ``.jsonl``);
:func:`export_mesh` writes a :class:`~torusfit.Torus` as a watertight
PLY/OBJ/STL/GLB mesh for MeshLab or Blender.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from ._camera import Camera
from ._mesh import torus_mesh
from ._torus import Torus

__all__ = [
    "Scan",
    "load_scan",
    "save_scan",
    "save_scan_png",
    "load_points",
    "save_fit",
    "fit_record",
    "load_fit",
    "load_fit_record",
    "export_mesh",
    "torus_to_dict",
    "torus_from_dict",
    "UNITS",
]

UNITS: dict[str, float] = {
    "m": 1.0,
    "cm": 0.01,
    "mm": 0.001,
    "um": 1e-6,
    "in": 0.0254,
    "ft": 0.3048,
}
"""Length units a file may declare, in metres."""

_FORMAT = "torusfit.scan"
_VERSION = 1
_TRUTH_FIELDS = ("center", "axis", "R", "r1", "r2")
_TRUTH_SHAPES = {
    "center": (3,), "axis": (3,), "R": (), "r1": (), "r2": (), "ref_dir": (3,), "sweep": (),
}


def _fail(path, field: str | None, message: str) -> ValueError:
    where = f"{path}" if field is None else f"{path}: field {field!r}"
    return ValueError(f"{where}: {message}")


def _check_unit(unit: str, path="unit", field="unit") -> float:
    if unit not in UNITS:
        raise _fail(path, field, f"unknown length unit {unit!r}; expected one of {sorted(UNITS)}")
    return UNITS[unit]


# ---------------------------------------------------------------------------- Torus <-> dict


def torus_to_dict(torus: Torus) -> dict[str, Any]:
    """The fields of a :class:`~torusfit.Torus` as plain lists and floats (JSON-ready)."""
    names = _TRUTH_FIELDS + (("ref_dir", "sweep") if torus.is_segment else ())
    return {name: np.asarray(getattr(torus, name), dtype=np.float64).tolist() for name in names}


def torus_from_dict(d: dict[str, Any], *, path="torus", prefix: str = "") -> Torus:
    """A :class:`~torusfit.Torus` from :func:`torus_to_dict`'s output.

    Errors name ``path`` and the field (``prefix + name``).
    """
    if not isinstance(d, dict):
        raise _fail(path, prefix.rstrip("_.") or "torus", "must be an object of torus fields")
    values = {}
    for name in _TRUTH_FIELDS + ("ref_dir", "sweep"):
        if name not in d or d[name] is None:
            if name in _TRUTH_FIELDS:
                raise _fail(path, prefix + name, "missing")
            continue
        try:
            v = np.asarray(d[name], dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise _fail(path, prefix + name, f"not numeric: {e}") from None
        values[name] = v
    if ("ref_dir" in values) != ("sweep" in values):
        raise _fail(path, prefix + "sweep", "ref_dir and sweep must be given together")
    try:
        return Torus(
            values["center"], values["axis"], values["R"], values["r1"], values["r2"],
            ref_dir=values.get("ref_dir"), sweep=values.get("sweep"),
        )
    except ValueError as e:
        raise _fail(path, prefix.rstrip("_.") or "torus", str(e)) from None


def _scale_torus(torus: Torus, s: float) -> Torus:
    if s == 1.0:
        return torus
    seg = dict(ref_dir=torus.ref_dir, sweep=torus.sweep) if torus.is_segment else {}
    return Torus(torus.center * s, torus.axis, torus.R * s, torus.r1 * s, torus.r2 * s, **seg)


# ---------------------------------------------------------------------------- Scan


@dataclasses.dataclass(frozen=True, eq=False)
class Scan:
    """A depth scan: one or several views of a depth camera, with its ground truth if known.

    Fields:
        depth: ``V + (H, W)`` float32 numpy array in ``unit``; NaN = no return.
        camera: the :class:`~torusfit.Camera` (batch shape ``V``).
        depth_kind: ``"z"`` (distance along the optical axis) or ``"range"``
            (distance from the optical centre).
        unit: the length unit of ``depth``, the camera translation and ``truth``.
        truth: the ground-truth :class:`~torusfit.Torus`, or ``None``.
        label: ``V + (H, W)`` int8, what each pixel saw before noise (-1
            nothing, 0 the torus, ``k`` the ``k``-th occluder), or ``None``.
        noise: the noise models applied, as dicts.
        seed: the generator's seed, or ``None``.
        meta: anything else (preset name, occluders...), JSON-ready.
    """

    depth: np.ndarray
    camera: Camera
    depth_kind: str = "z"
    unit: str = "m"
    truth: Torus | None = None
    label: np.ndarray | None = None
    noise: tuple = ()
    seed: int | None = None
    meta: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        _validate_scan_fields(self, "Scan")

    @property
    def num_views(self) -> int:
        """The number of views (1 for an unbatched camera)."""
        return int(np.prod(self.camera.batch_shape, dtype=np.int64))

    @property
    def valid(self) -> np.ndarray:
        """``V + (H, W)`` bool, the pixels with a return."""
        return np.isfinite(self.depth)

    def rays(self):
        """World rays ``(origins, directions)``, ``V + (H, W, 3)``, for which ``t`` is ``depth``."""
        return self.camera.rays(unit=self.depth_kind == "range")

    def valid_rays(self):
        """Rays and depths of the pixels with a return: ``(origins, directions, t)``, ``(N, ...)``.

        ``origins + t[:, None] * directions`` are the scan's points, in the world.
        """
        o, d = self.rays()
        m = self.valid
        return o[m], d[m], jnp.asarray(self.depth[m], o.dtype)

    def points(self):
        """``(N, 3)`` world points of the pixels with a return."""
        o, d, t = self.valid_rays()
        return o + t[:, None] * d

    def view(self, index: int) -> "Scan":
        """One view of a multi-view scan."""
        if self.camera.batch_shape == ():
            raise ValueError("Scan.view needs a multi-view scan")
        return dataclasses.replace(
            self,
            depth=self.depth[index],
            camera=self.camera.view(index),
            label=None if self.label is None else self.label[index],
        )

    def in_unit(self, unit: str) -> "Scan":
        """The same scan with every length in ``unit``."""
        s = _check_unit(self.unit, "Scan", "unit") / _check_unit(unit, "Scan", "unit")
        if s == 1.0:
            return dataclasses.replace(self, unit=unit)
        cam = self.camera
        camera = Camera(
            cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy,
            rotation=cam.rotation, translation=cam.translation * s,
        )
        return dataclasses.replace(
            self,
            depth=(self.depth.astype(np.float64) * s).astype(np.float32),
            camera=camera,
            unit=unit,
            truth=None if self.truth is None else _scale_torus(self.truth, s),
        )


def _validate_scan_fields(scan: Scan, path) -> None:
    """Check (and normalise in place) a Scan's fields; errors name ``path`` and the field."""
    set_ = lambda name, value: object.__setattr__(scan, name, value)  # noqa: E731
    if not isinstance(scan.camera, Camera):
        raise _fail(path, "camera", f"must be a torusfit.Camera, got {type(scan.camera).__name__}")
    if scan.depth_kind not in ("z", "range"):
        raise _fail(path, "depth_kind", f"must be 'z' or 'range', got {scan.depth_kind!r}")
    _check_unit(scan.unit, path)
    depth = np.asarray(scan.depth)
    if not np.issubdtype(depth.dtype, np.floating):
        raise _fail(path, "depth", f"must be a floating array, got dtype {depth.dtype}")
    cam = scan.camera
    want = cam.batch_shape + (cam.height, cam.width)
    if depth.shape != want:
        raise _fail(
            path, "depth", f"has shape {depth.shape}, but the camera gives {want} (views, H, W)"
        )
    with np.errstate(invalid="ignore"):
        if np.any(np.isinf(depth)):
            raise _fail(path, "depth", "holds infinite values (use NaN for no return)")
        if np.any(depth < 0):
            raise _fail(path, "depth", f"holds negative depths (min {np.nanmin(depth)!r})")
    depth = depth.astype(np.float32)
    depth.setflags(write=False)
    set_("depth", depth)
    if scan.label is not None:
        label = np.asarray(scan.label)
        if not np.issubdtype(label.dtype, np.integer) or label.shape != want:
            raise _fail(path, "label", f"must be an integer array of shape {want}, got "
                        f"{label.dtype} {label.shape}")
        label = label.astype(np.int8)
        label.setflags(write=False)
        set_("label", label)
    if scan.truth is not None and not isinstance(scan.truth, Torus):
        raise _fail(path, "truth", f"must be a torusfit.Torus, got {type(scan.truth).__name__}")
    set_("noise", tuple(scan.noise))
    if scan.seed is not None:
        set_("seed", int(scan.seed))


# ---------------------------------------------------------------------------- .npz


def save_scan(path: str | os.PathLike, scan: Scan) -> Path:
    """Write ``scan`` as torusfit's ``.npz`` scan file (layout in the module docstring)."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    cam = scan.camera
    arrays: dict[str, np.ndarray] = {
        "format": np.array(_FORMAT),
        "version": np.array(_VERSION, dtype=np.int64),
        "depth": np.asarray(scan.depth, dtype=np.float32),
        "depth_kind": np.array(scan.depth_kind),
        "unit": np.array(scan.unit),
        "K": np.asarray(cam.K, dtype=np.float64),
        "pose": np.asarray(cam.pose, dtype=np.float64),
    }
    if scan.label is not None:
        arrays["label"] = np.asarray(scan.label, dtype=np.int8)
    if scan.truth is not None:
        for name, value in torus_to_dict(scan.truth).items():
            arrays[f"truth_{name}"] = np.asarray(value, dtype=np.float64)
    if scan.noise:
        arrays["noise"] = np.array(json.dumps(list(scan.noise)))
    if scan.seed is not None:
        arrays["seed"] = np.array(scan.seed, dtype=np.int64)
    if scan.meta:
        arrays["meta"] = np.array(json.dumps(scan.meta))
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)
    return path


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    """Every array of an ``.npz``, fully read (so corruption surfaces here), never unpickled."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise ValueError("not an .npz archive")
            return {k: np.array(z[k]) for k in z.files}
    except FileNotFoundError:
        raise
    except Exception as e:  # zipfile, zlib, format and pickle refusals all mean a bad file
        why = f"{type(e).__name__}: {e}"
        raise _fail(path, None, f"not a readable .npz scan file ({why})") from None


def _get(arrays, path, key, *, kinds: str, shape=None, optional=False):
    if key not in arrays:
        if optional:
            return None
        raise _fail(path, key, "missing")
    a = arrays[key]
    if a.dtype.kind not in kinds:
        raise _fail(path, key, f"has dtype {a.dtype}, expected kind {kinds!r}")
    if shape is not None and a.shape != shape:
        raise _fail(path, key, f"has shape {a.shape}, expected {shape}")
    return a


def _get_str(arrays, path, key, optional=False) -> str | None:
    a = _get(arrays, path, key, kinds="U", shape=(), optional=optional)
    return None if a is None else str(a)


def _get_json(arrays, path, key, kind):
    s = _get_str(arrays, path, key, optional=True)
    if s is None:
        return None
    try:
        v = json.loads(s)
    except json.JSONDecodeError as e:
        raise _fail(path, key, f"not valid JSON: {e}") from None
    if not isinstance(v, kind):
        raise _fail(path, key, f"must hold a JSON {kind.__name__}")
    return v


def _nearest_rotation(pose: np.ndarray, path, field: str) -> np.ndarray:
    """``pose`` with its rotation block snapped to the nearest rotation.

    Files carry rotations rounded to float32 or to a few printed digits; up to
    1e-3 off orthonormal is accepted and projected (polar decomposition), more
    is an error.
    """
    pose = np.array(pose, dtype=np.float64)
    if not np.all(np.isfinite(pose)):
        raise _fail(path, field, "must be finite")
    rot = pose[..., :3, :3]
    gram = np.swapaxes(rot, -1, -2) @ rot
    if not np.allclose(gram, np.eye(3), atol=1e-3) or np.any(np.linalg.det(rot) <= 0):
        raise _fail(path, field, "rotation block is not a proper rotation (orthonormal, det +1)")
    u, _, vt = np.linalg.svd(rot)
    pose[..., :3, :3] = u @ vt
    return pose


def _camera_from_arrays(path, K, pose, width, height, *, K_field="K", pose_field="pose") -> Camera:
    if not np.all(np.isfinite(K)):
        raise _fail(path, K_field, "must be finite")
    pose = _nearest_rotation(pose, path, pose_field)
    try:
        return Camera.from_intrinsics(K, width, height, pose=pose)
    except ValueError as e:
        field = pose_field if ("pose" in str(e) or "rotation" in str(e)) else K_field
        raise _fail(path, field, str(e)) from None


def _load_npz(path: Path) -> Scan:
    arrays = _read_npz(path)
    fmt = _get_str(arrays, path, "format")
    if fmt != _FORMAT:
        raise _fail(path, "format", f"is {fmt!r}, expected {_FORMAT!r}")
    version = _get(arrays, path, "version", kinds="iu", shape=())
    if int(version) != _VERSION:
        raise _fail(path, "version", f"is {int(version)}, this torusfit reads version {_VERSION}")
    depth = _get(arrays, path, "depth", kinds="f")
    if depth.ndim not in (2, 3) or 0 in depth.shape:
        raise _fail(path, "depth", f"must have shape (H, W) or (V, H, W), got {depth.shape}")
    batch, (height, width) = depth.shape[:-2], depth.shape[-2:]
    K = _get(arrays, path, "K", kinds="f", shape=batch + (3, 3))
    pose = _get(arrays, path, "pose", kinds="f", shape=batch + (4, 4))
    depth_kind = _get_str(arrays, path, "depth_kind")
    unit = _get_str(arrays, path, "unit")
    _check_unit(unit, path)
    label = _get(arrays, path, "label", kinds="iu", shape=depth.shape, optional=True)
    truth = None
    present = [n for n in _TRUTH_SHAPES if f"truth_{n}" in arrays]
    if present:
        d = {}
        for name in present:
            d[name] = _get(arrays, path, f"truth_{name}", kinds="fiu", shape=_TRUTH_SHAPES[name])
        truth = torus_from_dict(d, path=path, prefix="truth_")
    noise = _get_json(arrays, path, "noise", list) or []
    meta = _get_json(arrays, path, "meta", dict) or {}
    seed = _get(arrays, path, "seed", kinds="iu", shape=(), optional=True)
    camera = _camera_from_arrays(path, K, pose, width, height)
    try:
        return Scan(
            depth=depth, camera=camera, depth_kind=depth_kind, unit=unit, truth=truth,
            label=label, noise=tuple(noise), seed=None if seed is None else int(seed), meta=meta,
        )
    except ValueError as e:
        raise ValueError(f"{path}: {str(e).removeprefix('Scan: ')}") from None


# ---------------------------------------------------------------------------- JSON sidecar


def _read_json(path: Path, what: str, hint: str = "") -> dict:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise _fail(path, None, f"{what} JSON not found{hint}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise _fail(path, None, f"cannot read {what} JSON: {e}") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise _fail(path, None, f"not valid JSON: {e}") from None
    if not isinstance(d, dict):
        raise _fail(path, None, "must hold a JSON object")
    return d


def _num(d, path, key, shape=(), field=None):
    field = field or key
    try:
        a = np.asarray(d[key], dtype=np.float64)
    except KeyError:
        raise _fail(path, field, "missing") from None
    except (TypeError, ValueError) as e:
        raise _fail(path, field, f"not numeric: {e}") from None
    if a.shape != shape:
        raise _fail(path, field, f"has shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise _fail(path, field, "must be finite")
    return a


def _int(d, path, key, field=None) -> int:
    field = field or key
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or v != int(v) or v <= 0:
        raise _fail(path, field, f"must be a positive integer, got {v!r}")
    return int(v)


def _camera_from_json(d: dict, path: Path, shape: tuple[int, int], unit_scale: float):
    """Camera (translation in metres) from an Open3D-style JSON; ``shape`` is the image's (H, W)."""
    intr, prefix = d, ""
    if d.get("class_name") == "PinholeCameraParameters" or isinstance(d.get("intrinsic"), dict):
        intr, prefix = d.get("intrinsic"), "intrinsic."
        if not isinstance(intr, dict):
            raise _fail(path, "intrinsic", "missing")
    width = _int(intr, path, "width", prefix + "width")
    height = _int(intr, path, "height", prefix + "height")
    if (height, width) != shape:
        raise _fail(path, prefix + "width", f"intrinsics are {width} x {height}, but the depth "
                    f"image is {shape[1]} x {shape[0]}")
    if "intrinsic_matrix" in intr:
        K = _num(intr, path, "intrinsic_matrix", (9,), prefix + "intrinsic_matrix")
        K = K.reshape(3, 3).T  # Open3D stores it column-major
    elif "fx" in intr:
        cx_key = "cx" if "cx" in intr else "ppx"
        cy_key = "cy" if "cy" in intr else "ppy"
        fx, fy, cx, cy = (
            _num(intr, path, key, field=prefix + key) for key in ("fx", "fy", cx_key, cy_key)
        )
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    else:
        raise _fail(path, prefix + "intrinsic_matrix", "missing (no intrinsics in the JSON)")
    if "pose" in d:
        pose = _num(d, path, "pose", (4, 4))
        pose_field = "pose"
    elif "extrinsic" in d:
        ext = _num(d, path, "extrinsic", (16,)).reshape(4, 4).T  # column-major, camera-from-world
        if not np.allclose(ext[3], [0, 0, 0, 1], atol=1e-6):
            raise _fail(path, "extrinsic", "last row must be [0, 0, 0, 1]")
        rot_cw, t_cw = ext[:3, :3], ext[:3, 3]
        pose = np.eye(4)
        pose[:3, :3] = rot_cw.T
        pose[:3, 3] = -rot_cw.T @ t_cw
        pose_field = "extrinsic"
    else:
        pose, pose_field = np.eye(4), "pose"
    pose = pose.copy()
    pose[:3, 3] *= unit_scale
    return _camera_from_arrays(path, K, pose, width, height, K_field=prefix + "intrinsic_matrix",
                               pose_field=pose_field)


def _sidecar_extras(d: dict, path: Path, unit_scale: float):
    depth_kind = d.get("depth_kind", "z")
    if depth_kind not in ("z", "range"):
        raise _fail(path, "depth_kind", f"must be 'z' or 'range', got {depth_kind!r}")
    truth = None
    if d.get("truth") is not None:
        truth = _scale_torus(torus_from_dict(d["truth"], path=path, prefix="truth."), unit_scale)
    noise = d.get("noise") or []
    if not isinstance(noise, list):
        raise _fail(path, "noise", "must be a JSON list")
    seed = d.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise _fail(path, "seed", f"must be an integer, got {seed!r}")
    meta = d.get("meta") or {}
    if not isinstance(meta, dict):
        raise _fail(path, "meta", "must be a JSON object")
    return dict(depth_kind=depth_kind, truth=truth, noise=tuple(noise), seed=seed, meta=meta)


def _depth_scale(d: dict, path: Path) -> float:
    if "depth_scale" not in d:
        return 1000.0
    s = _num(d, path, "depth_scale")
    if s <= 0:
        raise _fail(path, "depth_scale", f"must be > 0, got {float(s)!r}")
    return float(s)


def _scan_from_raw(depth_m: np.ndarray, json_path: Path, d: dict, image_path: Path) -> Scan:
    unit = d.get("unit", "m")
    if not isinstance(unit, str):
        raise _fail(json_path, "unit", f"must be a string, got {unit!r}")
    scale = _check_unit(unit, json_path)
    camera = _camera_from_json(d, json_path, depth_m.shape, scale)
    extras = _sidecar_extras(d, json_path, scale)
    try:
        return Scan(depth=depth_m, camera=camera, unit="m", **extras)
    except ValueError as e:
        raise ValueError(f"{image_path}: {str(e).removeprefix('Scan: ')}") from None


def _sidecar(path: Path, intrinsics) -> tuple[Path, dict]:
    json_path = Path(intrinsics) if intrinsics is not None else path.with_suffix(".json")
    hint = " (pass intrinsics=)" if intrinsics is None else ""
    return json_path, _read_json(json_path, "intrinsics", hint)


def _load_npy(path: Path, intrinsics) -> Scan:
    try:
        raw = np.load(path, allow_pickle=False)
        if not isinstance(raw, np.ndarray):
            raise ValueError("not a single .npy array")
    except FileNotFoundError:
        raise
    except Exception as e:
        why = f"{type(e).__name__}: {e}"
        raise _fail(path, None, f"not a readable .npy depth file ({why})") from None
    if raw.ndim != 2 or 0 in raw.shape:
        raise _fail(path, "depth", f"must be a 2-D (H, W) array, got shape {raw.shape}")
    json_path, d = _sidecar(path, intrinsics)
    if raw.dtype.kind == "f":
        unit = d.get("unit", "m")
        if not isinstance(unit, str):
            raise _fail(json_path, "unit", f"must be a string, got {unit!r}")
        depth = raw.astype(np.float64) * _check_unit(unit, json_path)
    elif raw.dtype.kind == "u" and raw.dtype.itemsize <= 2:
        depth = raw.astype(np.float64) / _depth_scale(d, json_path)
    else:
        raise _fail(path, "depth", f"must be float or uint16, got dtype {raw.dtype}")
    with np.errstate(invalid="ignore"):
        depth[depth == 0] = np.nan
    return _scan_from_raw(depth, json_path, d, path)


def _load_png(path: Path, intrinsics) -> Scan:
    try:
        from PIL import Image
    except ImportError as e:  # pragma: no cover - Pillow is a declared dependency
        raise ImportError("reading PNG depth needs Pillow: pip install pillow") from e
    try:
        with Image.open(path) as im:
            im.load()
            mode, fmt = im.mode, im.format
            raw = np.array(im)
    except FileNotFoundError:
        raise
    except Exception as e:
        raise _fail(path, None, f"not a readable PNG ({type(e).__name__}: {e})") from None
    if fmt != "PNG":
        raise _fail(path, "depth", f"is a {fmt} image, expected a 16-bit PNG")
    if mode not in ("I;16", "I;16B", "I;16L", "I") or raw.ndim != 2:
        raise _fail(path, "depth", f"must be a 16-bit single-channel PNG, got mode {mode!r}")
    if raw.size and (raw.min() < 0 or raw.max() > 65535):
        raise _fail(path, "depth", "values outside the 16-bit range")
    json_path, d = _sidecar(path, intrinsics)
    depth = raw.astype(np.float64) / _depth_scale(d, json_path)
    depth[raw == 0] = np.nan
    return _scan_from_raw(depth, json_path, d, path)


def load_scan(
    path: str | os.PathLike, *, intrinsics: str | os.PathLike | None = None, unit: str | None = "m"
) -> Scan:
    """Load a depth scan: torusfit ``.npz``, ``.npy`` + JSON, or 16-bit ``.png`` + JSON.

    Args:
        path: the scan file; its suffix picks the format.
        intrinsics: the JSON of intrinsics and pose for ``.npy`` and ``.png``
            (default: ``path`` with the suffix ``.json``).
        unit: the length unit of the returned scan (default metres); ``None``
            keeps the file's own unit (``.npz`` only; the other forms load in metres).

    Raises:
        ValueError: naming the file and field, for anything malformed.
        FileNotFoundError: if ``path`` does not exist.
    """
    path = Path(path)
    if unit is not None:
        _check_unit(unit)
    suffix = path.suffix.lower()
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such scan file")
    if suffix == ".npz":
        scan = _load_npz(path)
    elif suffix == ".npy":
        scan = _load_npy(path, intrinsics)
    elif suffix == ".png":
        scan = _load_png(path, intrinsics)
    else:
        raise _fail(
            path, None, "unknown scan format; expected .npz, .npy (+ .json) or .png (+ .json)"
        )
    return scan if unit is None else scan.in_unit(unit)


# ---------------------------------------------------------------------------- PNG + JSON


def _camera_json(camera: Camera, unit_scale: float) -> dict:
    K = np.asarray(camera.K, dtype=np.float64)
    pose = np.asarray(camera.pose, dtype=np.float64)
    rot, t = pose[:3, :3], pose[:3, 3] / unit_scale
    ext = np.eye(4)
    ext[:3, :3], ext[:3, 3] = rot.T, -rot.T @ t
    return {
        "width": camera.width,
        "height": camera.height,
        "intrinsic_matrix": K.T.reshape(-1).tolist(),
        "extrinsic": ext.T.reshape(-1).tolist(),
    }


def save_scan_png(
    path: str | os.PathLike, scan: Scan, *, depth_scale: float = 1000.0
) -> list[Path]:
    """Write ``scan`` as 16-bit PNG depth (0 = no return) plus JSON of intrinsics and pose.

    Depths are stored as ``round(depth_metres * depth_scale)`` counts (millimetres
    by default). A multi-view scan writes one ``stem_<k>.png`` / ``.json`` pair
    per view. Returns the PNG paths.
    """
    from PIL import Image

    path = Path(path)
    if path.suffix.lower() != ".png":
        path = path.with_name(path.name + ".png")
    scan_m = scan.in_unit("m")
    views = [scan_m] if scan_m.camera.batch_shape == () else [
        scan_m.view(k) for k in range(scan_m.depth.shape[0])
    ]
    if scan_m.depth.ndim > 3:
        raise ValueError("save_scan_png writes one or a flat batch of views")
    out = []
    path.parent.mkdir(parents=True, exist_ok=True)
    for k, v in enumerate(views):
        p = path if len(views) == 1 else path.with_name(f"{path.stem}_{k}.png")
        counts = np.round(np.nan_to_num(v.depth.astype(np.float64), nan=0.0) * depth_scale)
        if counts.max(initial=0) > 65535:
            raise ValueError(f"{p}: depths beyond {65535 / depth_scale} m overflow 16 bits; "
                             "lower depth_scale")
        counts[np.isfinite(v.depth) & (counts == 0)] = 1  # a return must not read as none
        Image.fromarray(counts.astype(np.uint16)).save(p, format="PNG")
        meta = _camera_json(v.camera, 1.0)
        meta.update(depth_scale=depth_scale, depth_kind=v.depth_kind, unit="m")
        if v.truth is not None:
            meta["truth"] = torus_to_dict(v.truth)
        if v.noise:
            meta["noise"] = list(v.noise)
        if v.seed is not None:
            meta["seed"] = v.seed
        if v.meta:
            meta["meta"] = v.meta
        p.with_suffix(".json").write_text(json.dumps(meta, indent=1))
        out.append(p)
    return out


# ---------------------------------------------------------------------------- point clouds


def load_points(
    path: str | os.PathLike, *, file_unit: str = "m", unit: str = "m"
) -> np.ndarray:
    """``(N, 3)`` float64 points from a PLY, XYZ or OBJ file.

    A mesh file gives its vertices (for OBJ, trimesh keeps those the faces use).

    Args:
        path: the file; read through trimesh.
        file_unit: the length unit the file's coordinates are in (these
            formats do not say; default metres).
        unit: the unit of the returned points.
    """
    import trimesh

    path = Path(path)
    scale = _check_unit(file_unit, path, "file_unit") / _check_unit(unit, path, "unit")
    suffix = path.suffix.lower().lstrip(".")
    if suffix not in ("ply", "xyz", "obj"):
        raise _fail(path, None, "unknown point-cloud format; expected .ply, .xyz or .obj")
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such point-cloud file")
    try:
        geom = trimesh.load(path, file_type=suffix, process=False)
    except Exception as e:
        why = f"{type(e).__name__}: {e}"
        raise _fail(path, None, f"not a readable {suffix.upper()} file ({why})") from None
    if isinstance(geom, trimesh.Scene):
        parts = [np.asarray(g.vertices) for g in geom.geometry.values() if hasattr(g, "vertices")]
        pts = np.vstack(parts) if parts else np.zeros((0, 3))
    else:
        pts = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))))
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise _fail(path, "vertices", f"no (N, 3) points in the file (got shape {pts.shape})")
    if not np.all(np.isfinite(pts)):
        raise _fail(path, "vertices", "holds non-finite coordinates")
    return pts * scale


# ---------------------------------------------------------------------------- fit results


def _jsonable(x):
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    try:
        a = np.asarray(x)
    except Exception:
        return str(x)
    if a.dtype.kind in "biuf":
        v = a.tolist()
        return v
    return str(x)


_STATUS_ATTRS = ("converged", "message", "result", "num_steps", "steps", "iterations", "cost",
                 "loss", "rms", "num_points")


def _stderr_fields(result, stderr) -> dict | None:
    """Standard errors as a dict of Torus field names (see :func:`fit_record`)."""
    if stderr is None or isinstance(stderr, dict):
        return stderr
    names = getattr(result, "names", None)
    values = np.asarray(stderr) if names is not None else None
    if values is not None and values.ndim == 1 and len(values) == len(names):
        # a FitResult's basis: cx, cy, cz, axis_e1, axis_e2, R, r1[, r2]
        out: dict[str, list] = {}
        for name, v in zip(names, values.tolist()):
            field = "center" if name in ("cx", "cy", "cz") else (
                "axis" if name.startswith("axis_") else name)
            out.setdefault(field, []).append(v)
        return {k: v if k in ("center", "axis") else v[0] for k, v in out.items()}
    return {n: getattr(stderr, n) for n in _TRUTH_SHAPES if getattr(stderr, n, None) is not None}


def fit_record(result, *, stderr=None, status: dict | None = None, unit: str = "m") -> dict:
    """A fit result as the JSON-ready dict :func:`save_fit` writes (and
    ``torusfit fit`` writes one per line).

    Arguments as :func:`save_fit`. A :class:`~torusfit.FitResult`'s
    ``stderr`` (in its ``names`` basis) is recorded by field: ``center``
    (3 lengths), ``axis`` (the two small rotation angles, radians), ``R``,
    ``r1`` and, for the elliptical model, ``r2``.
    """
    _check_unit(unit, "fit record")
    torus = result if isinstance(result, Torus) else getattr(result, "torus", None)
    if not isinstance(torus, Torus):
        raise TypeError("save_fit needs a Torus or a result with a .torus attribute")
    if stderr is None:
        stderr = getattr(result, "stderr", None) if not isinstance(result, Torus) else None
    stderr = _stderr_fields(result, stderr)
    st = {}
    if not isinstance(result, Torus):
        for name in _STATUS_ATTRS:
            v = getattr(result, name, None)
            if v is not None and not callable(v):
                st[name] = _jsonable(v)
    st.update(_jsonable(status or {}))
    return {
        "format": "torusfit.fit",
        "version": 1,
        "unit": unit,
        "torus": torus_to_dict(torus),
        "stderr": None if stderr is None else _jsonable(stderr),
        "status": st,
    }


def save_fit(
    path: str | os.PathLike,
    result,
    *,
    stderr=None,
    status: dict | None = None,
    unit: str = "m",
) -> Path:
    """Write a fit result as JSON: parameters, standard errors and status.

    Args:
        path: the ``.json`` file.
        result: a :class:`~torusfit.Torus`, or a fit result with a ``torus``
            attribute; its ``stderr`` (a Torus-like object, dict of field
            errors, or a FitResult's array) and status attributes
            (``converged``, ``message``, ``num_steps``, ``cost``...) are
            recorded when present.
        stderr: standard errors, overriding ``result.stderr``: a dict of field
            name to value(s), or an object with the Torus field names.
        status: extra status entries (JSON-ready), merged over the result's.
        unit: the length unit of the parameters.
    """
    _check_unit(unit, path)
    record = fit_record(result, stderr=stderr, status=status, unit=unit)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=1, allow_nan=True))
    return path


def _read_jsonl_line(path: Path, index: int | None) -> tuple[dict, str]:
    """Line ``index`` (0-based, blank lines not counted) of a JSON-lines file."""
    try:
        lines = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
    except FileNotFoundError:
        raise _fail(path, None, "fit JSON lines file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise _fail(path, None, f"cannot read fit JSON lines: {e}") from None
    if index is None:
        if len(lines) != 1:
            raise _fail(path, None, f"holds {len(lines)} fits, one a line; choose one by its "
                        "0-based index (index=; --index on the command line)")
        index = 0
    if not -len(lines) <= index < len(lines):
        raise _fail(path, None, f"has {len(lines)} fits; no index {index}")
    where = f"{path}:{index % len(lines) + 1}"  # file:line, as editors count
    try:
        d = json.loads(lines[index])
    except json.JSONDecodeError as e:
        raise _fail(where, None, f"not valid JSON: {e}") from None
    if not isinstance(d, dict):
        raise _fail(where, None, "must hold a JSON object")
    return d, where


def load_fit_record(
    path: str | os.PathLike, *, unit: str = "m", index: int | None = None
) -> dict:
    """A fit JSON as a dict of ``torus`` (a :class:`~torusfit.Torus` in ``unit``), ``stderr``,
    ``status`` and ``unit``.

    A ``.jsonl`` file (``torusfit fit``'s output, one fit per line) gives its
    line ``index`` (0-based; may be omitted when it holds one fit).
    """
    path = Path(path)
    if path.suffix.lower() == ".jsonl":
        d, path = _read_jsonl_line(path, index)
    elif index not in (None, 0):
        raise _fail(path, None, f"index={index} needs a .jsonl file of fits")
    else:
        d = _read_json(path, "fit")
    if d.get("format") != "torusfit.fit":
        raise _fail(path, "format", f"is {d.get('format')!r}, expected 'torusfit.fit'")
    if d.get("version") != 1:
        raise _fail(path, "version", f"is {d.get('version')!r}, this torusfit reads version 1")
    file_unit = d.get("unit", "m")
    if not isinstance(file_unit, str):
        raise _fail(path, "unit", f"must be a string, got {file_unit!r}")
    s = _check_unit(file_unit, path) / _check_unit(unit, path)
    if "torus" not in d:
        raise _fail(path, "torus", "missing")
    torus = _scale_torus(torus_from_dict(d["torus"], path=path, prefix="torus."), s)
    stderr = d.get("stderr")
    if stderr is not None:
        if not isinstance(stderr, dict):
            raise _fail(path, "stderr", "must be an object")
        stderr = {
            k: (np.asarray(v, dtype=np.float64) * (1.0 if k in ("axis", "ref_dir", "sweep") else s))
            for k, v in stderr.items()
        }
    status = d.get("status") or {}
    if not isinstance(status, dict):
        raise _fail(path, "status", "must be an object")
    return {"torus": torus, "stderr": stderr, "status": status, "unit": unit}


def load_fit(path: str | os.PathLike, *, unit: str = "m", index: int | None = None) -> Torus:
    """The fitted :class:`~torusfit.Torus` from a JSON written by :func:`save_fit`
    (or line ``index`` of a ``.jsonl``, see :func:`load_fit_record`)."""
    return load_fit_record(path, unit=unit, index=index)["torus"]


# ---------------------------------------------------------------------------- mesh export

_MESH_FORMATS = ("ply", "obj", "stl", "glb")


def export_mesh(
    torus: Torus,
    path: str | os.PathLike,
    *,
    major_sections: int | None = None,
    minor_sections: int | None = None,
):
    """Write a torus (or segment) as a watertight triangle mesh: PLY, OBJ, STL or GLB.

    At the default resolution (128 x 64) the enclosed volume is within 0.2% of
    ``2 pi^2 R r1 r2`` (times the swept fraction for a segment, which is closed
    with planar end caps). Returns the ``trimesh.Trimesh`` written.
    """
    path = Path(path)
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in _MESH_FORMATS:
        raise ValueError(f"{path}: unknown mesh format; expected one of {_MESH_FORMATS}")
    mesh = torus_mesh(
        torus, major_sections=major_sections, minor_sections=minor_sections, caps=True
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(path, file_type=fmt)
    return mesh
