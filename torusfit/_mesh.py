"""Triangle meshes of a torus or torus segment, for export and as an independent reference.

The mesh is the surface of revolution of a polygon inscribed in the
cross-section (every vertex lies exactly on the surface), revolved through
``major_sections`` planar steps. Each quad between two profile vertices and two
steps is a planar isosceles trapezoid, so the triangles add no error of their
own and the enclosed volume is exactly

    V_mesh = V_true * sinc(step) * sinc(profile step)     (sinc(x) = sin x / x)

for a ring torus, where ``step = 2 pi / major_sections`` (or ``sweep / n``) and the
profile step is ``2 pi / minor_sections`` in the ellipse's parametric angle. The
defaults (128 and 64) give ``V_mesh / V_true = 0.99800``, well inside the 0.5%
export promise; trimesh's own 32 x 32 torus is 1.3% short.

Every mesh point lies within :func:`sagitta` of the true surface (distance in
the meridian plane), which the Embree comparison uses as its error bound.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import trimesh

from ._torus import Torus

DEFAULT_MAJOR_SECTIONS = 128
DEFAULT_MINOR_SECTIONS = 64


def _scalar_torus(torus: Torus) -> dict:
    if torus.batch_shape != ():
        raise ValueError(
            f"a mesh needs a single torus, got a batch of shape {torus.batch_shape}"
        )
    f = {name: np.asarray(getattr(torus, name), dtype=np.float64) for name in
         ("center", "axis", "R", "r1", "r2")}
    f = {k: (v.item() if v.ndim == 0 else v) for k, v in f.items()}
    f["axis"] = f["axis"] / np.linalg.norm(f["axis"])
    if torus.is_segment:
        f["ref_dir"] = np.asarray(torus.ref_dir, dtype=np.float64)
        f["sweep"] = float(torus.sweep)
    else:
        f["ref_dir"], f["sweep"] = None, None
    return f


def _frame(axis: np.ndarray, ref_dir: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Unit ``e1`` (``ref_dir``, or any perpendicular) and ``e2 = axis x e1``."""
    if ref_dir is None:
        helper = np.eye(3)[np.argmin(np.abs(axis))]
        e1 = helper - (helper @ axis) * axis
    else:
        e1 = ref_dir - (ref_dir @ axis) * axis
    e1 = e1 / np.linalg.norm(e1)
    return e1, np.cross(axis, e1)


def _is_full(sweep: float | None) -> bool:
    return sweep is None or sweep >= 2 * math.pi * (1 - 1e-12)


def _sections(sweep: float | None, major_sections: int | None) -> int:
    n = DEFAULT_MAJOR_SECTIONS if major_sections is None else int(major_sections)
    if _is_full(sweep):
        if n < 3:
            raise ValueError(f"major_sections must be >= 3 for a full torus, got {n}")
        return n
    if major_sections is None:
        # the same angular step as the full torus, so the same accuracy
        return max(2, math.ceil(n * sweep / (2 * math.pi)))
    if n < 1:
        raise ValueError(f"major_sections must be >= 1, got {n}")
    return n


def _profile(R: float, r1: float, r2: float, m: int) -> tuple[np.ndarray, np.ndarray, bool]:
    """Profile polygon ``(rho, y)``, counter-clockwise; ``closed=False`` for an apple.

    For a spindle or horn torus (``r1 >= R``) the surface is the part of the
    ellipse at ``rho >= 0`` (the un-squared implicit), an arc whose ends lie on
    the axis; those two vertices become poles.
    """
    if r1 < R:
        phi = 2 * math.pi * np.arange(m) / m
        return R + r1 * np.cos(phi), r2 * np.sin(phi), True
    phi0 = math.acos(-R / r1)
    phi = np.linspace(-phi0, phi0, m + 1)
    rho = R + r1 * np.cos(phi)
    rho[0] = rho[-1] = 0.0
    return rho, r2 * np.sin(phi), False


def sagitta(
    torus: Torus, major_sections: int | None = None, minor_sections: int | None = None
) -> float:
    """A bound on the distance from any point of :func:`torus_mesh` to the true surface.

    The bound is ``(R + r1) (1 - cos(step / 2)) + max(r1, r2) (1 - cos(pstep / 2))``,
    the chord sagitta of the revolution (largest radius) plus that of the
    profile (an ellipse is the affine image of a circle, so its chord sagitta is
    at most the larger semi-axis times the circle's).
    """
    f = _scalar_torus(torus)
    n = _sections(f["sweep"], major_sections)
    m = DEFAULT_MINOR_SECTIONS if minor_sections is None else int(minor_sections)
    step = (2 * math.pi if _is_full(f["sweep"]) else f["sweep"]) / n
    if f["r1"] < f["R"]:
        pstep = 2 * math.pi / m
    else:
        pstep = 2 * math.acos(-f["R"] / f["r1"]) / m
    return (f["R"] + f["r1"]) * (1 - math.cos(step / 2)) + max(f["r1"], f["r2"]) * (
        1 - math.cos(pstep / 2)
    )


def torus_mesh(
    torus: Torus,
    *,
    major_sections: int | None = None,
    minor_sections: int | None = None,
    caps: bool = True,
) -> trimesh.Trimesh:
    """A triangle mesh of a single torus or torus segment, with outward-facing triangles.

    Args:
        torus: an unbatched :class:`~torusfit.Torus`.
        major_sections: steps around the axis for the full ring (default 128);
            a segment gets the same angular step, ``ceil(128 * sweep / 2 pi)``
            steps, unless this is given, when it is the segment's step count.
        minor_sections: edges of the cross-section polygon (default 64).
        caps: close a segment with its two planar end faces, so the mesh is
            watertight (``False`` leaves the tube open, as the intersector sees it).

    Returns:
        A ``trimesh.Trimesh`` in the torus's length unit. It is watertight for
        a full torus and for a capped segment.
    """
    f = _scalar_torus(torus)
    C, A, R, r1, r2, sweep = f["center"], f["axis"], f["R"], f["r1"], f["r2"], f["sweep"]
    m = DEFAULT_MINOR_SECTIONS if minor_sections is None else int(minor_sections)
    if m < 3:
        raise ValueError(f"minor_sections must be >= 3, got {m}")
    full = _is_full(sweep)
    n = _sections(sweep, major_sections)
    e1, e2 = _frame(A, f["ref_dir"])
    rho, y, closed = _profile(R, r1, r2, m)

    # Vertices: one ring of profile vertices per step; the apple's poles once each.
    n_rings = n if full else n + 1
    theta = (2 * math.pi if full else sweep) * np.arange(n_rings) / n
    radial = np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2  # (n_rings, 3)
    body = slice(None) if closed else slice(1, -1)
    rb, yb = rho[body], y[body]
    k = len(rb)
    verts = (C + rb[None, :, None] * radial[:, None, :] + yb[None, :, None] * A).reshape(-1, 3)
    vid = np.arange(n_rings * k).reshape(n_rings, k)
    faces = []
    i0 = np.arange(n)
    i1 = (i0 + 1) % n_rings
    # (a, b, c) with a -> b along the revolution and b -> c along the counter-clockwise
    # profile faces outward.
    j0 = np.arange(k if closed else k - 1)
    j1 = (j0 + 1) % k
    a, b = vid[i0][:, j0], vid[i1][:, j0]
    c, d = vid[i1][:, j1], vid[i0][:, j1]
    faces.append(np.stack([a, c, d], -1).reshape(-1, 3))
    faces.append(np.stack([a, b, c], -1).reshape(-1, 3))
    if not closed:
        south, north = len(verts), len(verts) + 1
        verts = np.vstack([verts, C + y[0] * A, C + y[-1] * A])
        first, last = vid[i0, 0], vid[i1, 0]
        faces.append(np.stack([np.full(n, south), last, first], -1))
        first, last = vid[i0, k - 1], vid[i1, k - 1]
        faces.append(np.stack([np.full(n, north), first, last], -1))
    if not full and caps:
        # Fan each end face from the profile centroid, which is inside the convex polygon.
        cap_rho, cap_y = rho.mean(), y.mean()
        for ring, theta_c, flip in ((0, 0.0, False), (n, sweep, True)):
            rad = math.cos(theta_c) * e1 + math.sin(theta_c) * e2
            centre = len(verts)
            verts = np.vstack([verts, C + cap_rho * rad + cap_y * A])
            loop = list(vid[ring])
            if not closed:
                pole_s, pole_n = n_rings * k, n_rings * k + 1
                loop = [pole_s] + loop + [pole_n]
            loop = np.asarray(loop)
            nxt = np.roll(loop, -1)
            fan = np.stack([np.full(len(loop), centre), loop, nxt], -1)
            faces.append(fan[:, ::-1] if flip else fan)
    import trimesh  # imported on use: it takes ~0.7 s, a third of ``import torusfit``

    mesh = trimesh.Trimesh(verts, np.vstack(faces), process=False)
    return mesh
