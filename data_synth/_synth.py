"""One call from a preset name and a seed to a scan: views, partial occlusion, noise."""

from __future__ import annotations

import math

import numpy as np

from torusfit import Camera
from torusfit.io import Scan

from ._presets import PRESETS, _segment_centroid
from ._render import render, render_clean
from ._scene import Scene, board_hiding


def _rotate(v, axis, angle):
    """Rodrigues rotation of ``v`` about unit ``axis`` by ``angle``."""
    c, s = math.cos(angle), math.sin(angle)
    return v * c + np.cross(axis, v) * s + axis * (axis @ v) * (1 - c)


def multi_view(scene: Scene, views: int, rng, *, spread: float = 2 * math.pi) -> Scene:
    """The scene seen by ``views`` cameras spaced about the torus's axis.

    The cameras keep the scene camera's distance to its target, elevation and
    intrinsics; view ``k`` is the scene camera turned by ``k * spread / views``
    (plus up to 10 degrees of jitter) about the line through the target along
    the torus axis. View 0 is the scene's own camera.
    """
    cam = scene.camera
    if cam.batch_shape != ():
        raise ValueError("multi_view needs a single-view scene")
    if views < 1:
        raise ValueError(f"views must be >= 1, got {views}")
    rot = np.asarray(cam.rotation, np.float64)
    eye = np.asarray(cam.translation, np.float64)
    forward, down = rot[:, 2], rot[:, 1]
    axis = np.asarray(scene.torus.axis, np.float64)
    # the target: the point of the optical axis nearest the torus (segment) centroid
    c = _segment_centroid(scene.torus)
    target = eye + max((c - eye) @ forward, 1e-6) * forward
    eyes, targets, ups = [], [], []
    for k in range(views):
        angle = 0.0 if k == 0 else k * spread / views + math.radians(rng.uniform(-10, 10))
        eyes.append(target + _rotate(eye - target, axis, angle))
        ups.append(_rotate(-down, axis, angle))
        targets.append(target)
    camera = Camera.look_at(
        np.stack(eyes), np.stack(targets), np.stack(ups),
        width=cam.width, height=cam.height,
        fx=np.full(views, float(cam.fx)), fy=np.full(views, float(cam.fy)),
        cx=np.full(views, float(cam.cx)), cy=np.full(views, float(cam.cy)),
    )
    return scene.replace(camera=camera)


def make_scene(
    preset: str,
    seed: int = 0,
    *,
    views: int = 1,
    visible: float | None = None,
    side: str | None = None,
    background: bool = False,
    noise: bool = True,
    depth_kind: str = "z",
    resolution: tuple[int, int] | None = None,
) -> Scene:
    """Draw a preset scene from ``seed`` and dress it.

    Args:
        preset: a name in ``data_synth.PRESETS``.
        seed: draws the scene (and, in :func:`synth`, the noise).
        views: number of cameras (see :func:`multi_view`).
        visible: if given, a board hides all but this fraction of the torus's
            pixels (single view only), e.g. ``1/3`` for a partial view.
        side: where the board comes from (``left``/``right``/``top``/``bottom``;
            random by default).
        background: add the preset's supporting surface (table, floor, wall).
        noise: ``False`` renders the exact depth.
        depth_kind: ``"z"`` or ``"range"``.
        resolution: ``(width, height)`` instead of the preset sensor's, same FOV.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {sorted(PRESETS)}")
    if depth_kind not in ("z", "range"):
        raise ValueError(f"depth_kind must be 'z' or 'range', got {depth_kind!r}")
    rng = np.random.default_rng([int(seed), 1])  # the scene's stream; noise uses seed itself
    scene = PRESETS[preset](rng, background=background, resolution=resolution)
    if visible is not None:
        if views != 1:
            raise ValueError("visible= needs a single view")
        side = side or str(rng.choice(["left", "right", "top", "bottom"]))
        _, label = render_clean(scene)
        board = board_hiding(scene, visible, label, side)
        scene = scene.replace(occluders=scene.occluders + (board,))
    if views != 1:
        scene = multi_view(scene, views, rng)
    if not noise:
        scene = scene.replace(noise=())
    return scene.replace(depth_kind=depth_kind)


def synth(preset: str, seed: int = 0, **options) -> Scan:
    """Render a preset scene: ``render(make_scene(preset, seed, **options), seed)``.

    The same arguments give the same scan, bit for bit, on the same platform.
    """
    return render(make_scene(preset, seed, **options), seed)
