"""Rendering: exact first hits of camera rays with the torus (torusfit.intersect) and occluders."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np

from torusfit import intersect
from torusfit.io import Scan

from ._noise import apply_noise
from ._scene import Scene


def render_clean(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free z-depth and label images of a scene.

    Returns:
        ``(depth, label)``, each ``V + (H, W)``: ``depth`` float64 z-depth
        (NaN where nothing is hit), computed in the camera's dtype; ``label``
        int8: -1 nothing, 0 the torus, ``k`` the ``k``-th occluder (1-based).

    A segment is cast with the intersector's angular range, so a ray through
    the missing part of the ring goes on to whatever lies behind it.
    """
    o, d = scene.camera.rays(unit=False)  # t is the z-depth
    ts = [intersect(scene.torus, o, d).t]
    ts += [occ.intersect(o, d) for occ in scene.occluders]
    t = jnp.stack(ts, 0)
    first = jnp.argmin(t, 0)
    tmin = jnp.min(t, 0)
    hit = jnp.isfinite(tmin)
    depth = np.where(np.asarray(hit), np.asarray(tmin, np.float64), np.nan)
    label = np.where(np.asarray(hit), np.asarray(first), -1).astype(np.int8)
    return depth, label


def _z_to_range(scene: Scene, z: np.ndarray) -> np.ndarray:
    d = np.asarray(scene.camera.pixel_directions(unit=False), np.float64)
    return z * np.linalg.norm(d, axis=-1)


def render(scene: Scene, seed: int | None = 0) -> Scan:
    """Render a scene to a :class:`torusfit.io.Scan`, with its noise, reproducibly from ``seed``.

    The clean z-depth is computed exactly, the scene's noise models are applied
    in order (drawing from ``numpy.random.default_rng(seed)``), and the result
    is converted to range if ``scene.depth_kind == "range"``. The scan holds
    the truth, the label image (before noise), the noise settings and the seed.
    """
    depth, label = render_clean(scene)
    rng = np.random.default_rng(seed)
    depth = apply_noise(scene.noise, depth, label, rng)
    if scene.depth_kind == "range":
        depth = _z_to_range(scene, depth)
    meta = {
        "preset": scene.name,
        "description": scene.description,
        "occluders": [occ.to_dict() for occ in scene.occluders],
    }
    json.dumps(meta)  # fail here, not at save time, if anything is not JSON-ready
    return Scan(
        depth=depth.astype(np.float32),
        camera=scene.camera,
        depth_kind=scene.depth_kind,
        unit="m",
        truth=scene.torus,
        label=label,
        noise=tuple(n.to_dict() for n in scene.noise),
        seed=seed,
        meta=meta,
    )

