"""Scenes: a torus, a camera, occluders and a noise pipeline; occluders are cast analytically."""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from torusfit import Camera, Torus


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n == 0:
        raise ValueError(f"expected a non-zero finite vector, got {v!r}")
    return v / n


@dataclasses.dataclass(frozen=True)
class Plane:
    """An infinite plane through ``point`` with normal ``normal`` (a wall, a table, the floor)."""

    point: tuple
    normal: tuple

    def __post_init__(self):
        object.__setattr__(self, "point", tuple(np.asarray(self.point, np.float64).tolist()))
        object.__setattr__(self, "normal", tuple(_unit(self.normal).tolist()))

    def intersect(self, o, d):
        """Ray parameter of the hit (``inf`` on a miss or behind the origin)."""
        p = jnp.asarray(self.point, o.dtype)
        n = jnp.asarray(self.normal, o.dtype)
        den = jnp.sum(d * n, -1)
        num = jnp.sum((p - o) * n, -1)
        ok = jnp.abs(den) > 0
        t = num / jnp.where(ok, den, 1)
        return jnp.where(ok & (t > 0), t, jnp.inf)

    def to_dict(self) -> dict:
        return {"type": "plane", "point": list(self.point), "normal": list(self.normal)}


@dataclasses.dataclass(frozen=True)
class Box:
    """A box: ``center``, ``half_extents`` along the columns of ``rotation`` (world-from-box)."""

    center: tuple
    half_extents: tuple
    rotation: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

    def __post_init__(self):
        rot = np.asarray(self.rotation, np.float64)
        if rot.shape != (3, 3) or not np.allclose(rot.T @ rot, np.eye(3), atol=1e-4) or (
            np.linalg.det(rot) < 0
        ):
            raise ValueError("Box.rotation must be a 3 x 3 rotation")
        u, _, vt = np.linalg.svd(rot)  # the nearest rotation: float32 poses are a little off
        rot = u @ vt
        half = np.asarray(self.half_extents, np.float64)
        if half.shape != (3,) or np.any(half <= 0):
            raise ValueError(f"Box.half_extents must be three positive lengths, got {half!r}")
        object.__setattr__(self, "center", tuple(np.asarray(self.center, np.float64).tolist()))
        object.__setattr__(self, "half_extents", tuple(half.tolist()))
        object.__setattr__(self, "rotation", tuple(map(tuple, rot.tolist())))

    def intersect(self, o, d):
        """Ray parameter of the first hit (slab method; ``inf`` on a miss)."""
        rot = jnp.asarray(self.rotation, o.dtype)
        c = jnp.asarray(self.center, o.dtype)
        h = jnp.asarray(self.half_extents, o.dtype)
        ol = jnp.einsum("ji,...j->...i", rot, o - c)
        dl = jnp.einsum("ji,...j->...i", rot, d)
        safe = jnp.where(dl == 0, 1, dl)
        t1, t2 = (-h - ol) / safe, (h - ol) / safe
        lo = jnp.where(dl == 0, jnp.where(jnp.abs(ol) <= h, -jnp.inf, jnp.inf), jnp.minimum(t1, t2))
        hi = jnp.where(dl == 0, jnp.where(jnp.abs(ol) <= h, jnp.inf, -jnp.inf), jnp.maximum(t1, t2))
        t_in, t_out = jnp.max(lo, -1), jnp.min(hi, -1)
        t = jnp.where(t_in > 0, t_in, t_out)
        return jnp.where((t_in <= t_out) & (t > 0), t, jnp.inf)

    def to_dict(self) -> dict:
        return {
            "type": "box",
            "center": list(self.center),
            "half_extents": list(self.half_extents),
            "rotation": [list(r) for r in self.rotation],
        }


def occluder_from_dict(d: dict):
    """Rebuild an occluder from its ``to_dict()``."""
    kind = d.get("type")
    if kind == "plane":
        return Plane(d["point"], d["normal"])
    if kind == "box":
        return Box(d["center"], d["half_extents"], d["rotation"])
    raise ValueError(f"unknown occluder type {kind!r}")


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """What a scan sees and how the sensor corrupts it.

    Fields:
        torus: the :class:`~torusfit.Torus` (or segment), in metres.
        camera: the :class:`~torusfit.Camera`; a batch of cameras renders
            several views of the same scene.
        occluders: :class:`Plane` / :class:`Box` objects, cast analytically;
            the ``k``-th has label ``k + 1``.
        noise: noise models applied in order (see ``data_synth.noise``).
        depth_kind: ``"z"`` or ``"range"``, what the depth image stores.
        name: the preset's name.
        description: the preset's stated sensor and setting.
    """

    torus: Torus
    camera: Camera
    occluders: tuple = ()
    noise: tuple = ()
    depth_kind: str = "z"
    name: str = "custom"
    description: str = ""

    def replace(self, **changes) -> "Scene":
        return dataclasses.replace(self, **changes)


def board_hiding(
    scene: Scene,
    visible: float,
    clean_label: np.ndarray,
    side: str = "left",
) -> Box:
    """A thin board between camera and torus that hides all but ``visible`` of its pixels.

    Args:
        scene: a single-view scene.
        visible: the fraction of the torus's pixels left in view, in ``(0, 1)``.
        clean_label: the ``(H, W)`` label image of the scene without this board
            (0 marks the torus).
        side: the image side the board comes in from: ``left``, ``right``,
            ``top`` or ``bottom``.

    The board's edge is placed at the pixel-coordinate quantile of the torus's
    pixels, so the visible fraction is met to within a pixel column.
    """
    cam = scene.camera
    if cam.batch_shape != ():
        raise ValueError("board_hiding needs a single view")
    if not 0 < visible < 1:
        raise ValueError(f"visible must be in (0, 1), got {visible!r}")
    axis, sign = {"left": (0, 1), "right": (0, -1), "top": (1, 1), "bottom": (1, -1)}[side]
    vs, us = np.nonzero(clean_label == 0)
    if len(us) == 0:
        raise ValueError("the torus is not in view, nothing to hide")
    coord = (us, vs)[axis].astype(np.float64)
    q = np.quantile(coord, 1 - visible if sign > 0 else visible)
    q = math.floor(q) + 0.5 if sign > 0 else math.ceil(q) - 0.5  # between pixel centres
    f = float((cam.fx, cam.fy)[axis])
    c0 = float((cam.cx, cam.cy)[axis])
    rot = np.asarray(cam.rotation, np.float64)
    t = np.asarray(cam.translation, np.float64)
    # depth of the nearest torus point along this camera: bound by the torus's size
    centre_cam = rot.T @ (np.asarray(scene.torus.center, np.float64) - t)
    z_near = max(centre_cam[2] - float(scene.torus.size), 1e-3 * centre_cam[2])
    z_front, z_back = 0.5 * z_near, 0.52 * z_near
    # The board's edge runs along the ray plane of coordinate q at whichever face
    # projects furthest towards the uncovered side.
    z_edge = z_front if sign * (q - c0) > 0 else z_back
    edge = (q - c0) / f * z_edge
    big = 4 * max(cam.width, cam.height) / min(float(cam.fx), float(cam.fy)) * z_back
    lo, hi = (edge - big, edge) if sign > 0 else (edge, edge + big)
    centre = np.zeros(3)
    half = np.zeros(3)
    centre[axis], half[axis] = (lo + hi) / 2, (hi - lo) / 2
    other = 1 - axis
    centre[other], half[other] = 0.0, big
    centre[2], half[2] = (z_front + z_back) / 2, (z_back - z_front) / 2
    return Box(rot @ centre + t, half, rot)
