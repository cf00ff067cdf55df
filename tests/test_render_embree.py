"""The renderer against an independent one: Embree ray casting on a fine trimesh mesh.

The mesh is ``trimesh.creation.revolve`` of a polygon inscribed in the
cross-section ellipse (no torusfit code builds it). Every mesh point lies within
``eps`` (the two chord sagittas) of the true surface, so the mesh lies inside
the shell between a deflated and an inflated torus, ``E(r1 -+ delta, r2 -+ delta)``
with ``delta = 2 eps max(r1, r2) / min(r1, r2)`` (support-function bound for an
ellipse offset). Per pixel the shell's crossings along the ray (roots of its two
quartics, found here with numpy eigenvalues, and the segment's cut planes)
decide what both renderers must report:

* the ray never enters the shell: both miss;
* its first visit to the shell is a clean crossing (through both shell
  surfaces, from outside to inside or back, in the segment's angular range):
  both hit, with depths inside that visit, which is the tessellation's own
  error bound on the depth;
* anything else (a visit that leaves on the side it came in, or through a cut
  plane) is a ray within the sagitta of tangency and is excluded.
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
import trimesh.creation
import trimesh.ray

from data_synth import Scene, render_clean
from torusfit import Camera, Torus

MAJOR, MINOR = 360, 96
W, H = 80, 60


def _frame(torus):
    C = np.asarray(torus.center, np.float64)
    A = np.asarray(torus.axis, np.float64)
    A = A / np.linalg.norm(A)
    if torus.is_segment:
        e1 = np.asarray(torus.ref_dir, np.float64)
    else:
        e1 = np.cross(A, [0.3, 0.5, 0.7])
    e1 = e1 - (e1 @ A) * A
    e1 /= np.linalg.norm(e1)
    return C, A, e1, np.cross(A, e1)


def _fields(torus):
    return tuple(float(getattr(torus, n)) for n in ("R", "r1", "r2"))


def _sweep(torus):
    return float(torus.sweep) if torus.is_segment else 2 * math.pi


def _revolve_mesh(torus):
    """The reference mesh, and ``eps``, the bound on its distance from the true surface."""
    R, r1, r2 = _fields(torus)
    sweep = _sweep(torus)
    full = not torus.is_segment
    n = MAJOR if full else max(2, math.ceil(MAJOR * sweep / (2 * math.pi)))
    phi = np.linspace(0, 2 * math.pi, MINOR + 1)
    profile = np.stack([R + r1 * np.cos(phi), r2 * np.sin(phi)], 1)
    profile[-1] = profile[0]
    C, A, e1, e2 = _frame(torus)
    transform = np.eye(4)
    transform[:3, :3] = np.stack([e1, e2, A], 1)  # revolve's x, y, z -> ref_dir, A x ref_dir, A
    transform[:3, 3] = C
    mesh = trimesh.creation.revolve(
        profile, angle=None if full else sweep, sections=n, cap=False, transform=transform
    )
    eps = (R + r1) * (1 - math.cos(sweep / n / 2)) + max(r1, r2) * (1 - math.cos(math.pi / MINOR))
    return mesh, eps


def _embree_depth(mesh, o, d, forward):
    """z-depth of the first mesh hit of each ray (NaN on a miss), cast by Embree."""
    if not trimesh.ray.has_embree:
        pytest.fail("embreex is not installed: trimesh would fall back to its numpy ray caster")
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    caster = RayMeshIntersector(mesh)
    loc, index_ray, _ = caster.intersects_location(o, d, multiple_hits=False)
    z = np.full(len(o), np.nan)
    z[index_ray] = (loc - o[index_ray]) @ forward
    return z


def _quartic_roots(C, A, R, a, b, o, d):
    """All real-ish roots ``t`` of ray ``o + t d`` with torus ``(R, a, b)``; NaN-padded (N, 4)."""
    # shift to the ray's closest approach to the centre, for conditioning
    tc = -np.sum((o - C) * d, 1) / np.sum(d * d, 1)
    Q = o + tc[:, None] * d - C
    y0, e = Q @ A, d @ A
    Qp, dp = Q - y0[:, None] * A, d - e[:, None] * A
    alpha, beta, gamma = np.sum(dp * dp, 1), 2 * np.sum(Qp * dp, 1), np.sum(Qp * Qp, 1)
    k = (a / b) ** 2
    p2 = alpha + k * e**2
    p1 = beta + 2 * k * y0 * e
    p0 = gamma + k * y0**2 + R**2 - a**2
    # (p2 t^2 + p1 t + p0)^2 - 4 R^2 (alpha t^2 + beta t + gamma)
    c4 = p2**2
    c3 = 2 * p2 * p1
    c2 = p1**2 + 2 * p2 * p0 - 4 * R**2 * alpha
    c1 = 2 * p1 * p0 - 4 * R**2 * beta
    c0 = p0**2 - 4 * R**2 * gamma
    coeffs = np.stack([c3, c2, c1, c0], 1) / c4[:, None]
    comp = np.zeros((len(o), 4, 4))
    comp[:, 0, :] = -coeffs
    comp[:, 1, 0] = comp[:, 2, 1] = comp[:, 3, 2] = 1.0
    roots = np.linalg.eigvals(comp)
    scale = (R + max(a, b)) / np.sqrt(np.sum(d * d, 1))[:, None]
    # generous: a spurious event only splits an interval, the classifier decides
    real = np.abs(roots.imag) < 1e-3 * scale
    return np.where(real, roots.real + tc[:, None], np.nan)


def _region(P, C, A, e1, e2, R, r1, r2, sweep, delta):
    """0 outside the shell, 1 in it, 2 inside its inner surface (only in the angular range)."""
    Q = P - C
    y = Q @ A
    x1, x2 = Q @ e1, Q @ e2
    rho = np.hypot(x1, x2)
    theta = np.mod(np.arctan2(x2, x1), 2 * math.pi)
    in_range = theta <= sweep

    def inside(a, b):
        return ((rho - R) / a) ** 2 + (y / b) ** 2 < 1

    return in_range * (inside(r1 + delta, r2 + delta).astype(int)
                       + inside(r1 - delta, r2 - delta).astype(int))


def _expected(torus, o, d, delta):
    """Per ray: ``(kind, lo, hi)``, kind 0 miss, 1 hit with depth in [lo, hi], -1 excluded."""
    C, A, e1, e2 = _frame(torus)
    R, r1, r2 = _fields(torus)
    sweep = _sweep(torus)
    events = [_quartic_roots(C, A, R, r1 + delta, r2 + delta, o, d),
              _quartic_roots(C, A, R, r1 - delta, r2 - delta, o, d)]
    n_surface = 8
    if torus.is_segment:
        end = math.cos(sweep) * e1 + math.sin(sweep) * e2
        for n in (e2, np.cross(A, end)):
            den = d @ n
            with np.errstate(divide="ignore", invalid="ignore"):
                events.append((((C - o) @ n) / den)[:, None])
    ev = np.concatenate(events, 1)
    is_surface = np.arange(ev.shape[1]) < n_surface
    kind = np.zeros(len(o), int)
    lo = np.full(len(o), np.nan)
    hi = np.full(len(o), np.nan)
    far = 10 * (R + max(r1, r2)) + np.linalg.norm(C - o, axis=1).max()
    for i in range(len(o)):
        ok = np.isfinite(ev[i]) & (ev[i] > 0)
        order = np.argsort(ev[i][ok])
        ts, surf = ev[i][ok][order], is_surface[ok][order]
        if len(ts) == 0:
            continue
        bounds = np.concatenate([[0.0], ts, [ts[-1] + far]])
        mids = (bounds[:-1] + bounds[1:]) / 2
        reg = _region(o[i] + mids[:, None] * d[i], C, A, e1, e2, R, r1, r2, sweep, delta)
        # collapse runs of one region; keep the event where each run starts
        change = np.flatnonzero(np.diff(reg)) + 1
        runs = np.concatenate([[0], change])
        rreg = reg[runs]
        shell = np.flatnonzero(rreg == 1)
        if len(shell) == 0:
            continue  # never in the shell: a miss
        j = shell[0]
        start, end = runs[j], (runs[j + 1] if j + 1 < len(runs) else None)
        clean = (
            j > 0 and end is not None
            and rreg[j - 1] != rreg[j + 1] and rreg[j - 1] in (0, 2) and rreg[j + 1] in (0, 2)
            and surf[start - 1] and surf[end - 1]
        )
        if clean:
            kind[i], lo[i], hi[i] = 1, ts[start - 1], ts[end - 1]
        else:
            kind[i] = -1
    return kind, lo, hi


CASES = {
    "circular": (Torus.circular([0.1, -0.2, 0.3], [0.2, 1.0, 0.4], 0.2, 0.06), 52.0),
    "elliptical": (Torus([0.0, 0.1, 0.0], [1.0, 0.2, -0.3], 0.25, 0.05, 0.11), 35.0),
    "thick": (Torus.circular([0.0, 0.0, 0.0], [0.0, 0.3, 1.0], 0.15, 0.1), 70.0),
    "segment": (Torus.circular([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 0.2, 0.07,
                               ref_dir=[1.0, 0.0, 0.0], sweep=math.pi / 2), 40.0),
    "elliptical_segment": (Torus([0.05, 0.0, -0.1], [0.3, -0.2, 1.0], 0.22, 0.05, 0.09,
                                 ref_dir=[0.0, 1.0, 0.0], sweep=4.0), 30.0),
}


def _camera(torus, elevation_deg, dtype):
    C, A, e1, e2 = _frame(torus)
    el = math.radians(elevation_deg)
    sweep = _sweep(torus)
    # look obliquely onto the ring; a segment from outside its arc, at its centroid
    mid = math.cos(sweep / 2) * e1 + math.sin(sweep / 2) * e2
    view = -math.sin(el) * A - math.cos(el) * mid
    size = float(torus.R) + max(float(torus.r1), float(torus.r2))
    if torus.is_segment:
        target = C + float(torus.R) * math.sin(sweep / 2) / (sweep / 2) * mid
        dist = 2.0 * size
    else:
        target, dist = C, 3.0 * size
    up = np.cross(view, np.cross(A, view)) + 1e-3 * e1
    return Camera.look_at(jnp.asarray(target - dist * view, dtype), jnp.asarray(target, dtype),
                          jnp.asarray(up, dtype), width=W, height=H, hfov=math.radians(50))


def _cast(x, dtype):
    return jnp.asarray(np.asarray(x, np.float64), dtype)


@pytest.mark.parametrize(
    "name, dtype",
    [(n, jnp.float64) for n in CASES]
    + [("circular", jnp.float32), ("elliptical_segment", jnp.float32)],
)
def test_render_matches_embree(name, dtype):
    torus64, elevation = CASES[name]
    seg = dict(ref_dir=_cast(torus64.ref_dir, dtype), sweep=_cast(torus64.sweep, dtype)) if (
        torus64.is_segment) else {}
    torus = Torus(*(_cast(getattr(torus64, f), dtype) for f in ("center", "axis", "R", "r1", "r2")),
                  **seg)
    camera = _camera(torus64, elevation, dtype)
    depth, label = render_clean(Scene(torus=torus, camera=camera))
    assert depth.shape == (H, W)

    cam64 = _camera(torus64, elevation, jnp.float64)
    o, d = (np.asarray(x, np.float64).reshape(-1, 3) for x in cam64.rays())
    forward = np.asarray(cam64.rotation, np.float64)[:, 2]
    mesh, eps = _revolve_mesh(torus64)
    R, r1, r2 = _fields(torus64)
    delta = 2 * eps * max(r1, r2) / min(r1, r2)
    z_mesh = _embree_depth(mesh, o, d, forward)
    kind, lo, hi = _expected(torus64, o, d, delta)
    z_exact = depth.reshape(-1)

    # float rounding of the renderer (float32 or float64) and of Embree's float64 locations
    slack = (1e-5 if dtype == jnp.float32 else 1e-9) * np.nan_to_num(hi, nan=1.0) + 1e-7
    miss, hit = kind == 0, kind == 1
    assert hit.sum() > 400, "too few pixels compared for the test to mean anything"
    assert (kind == -1).sum() < 0.08 * hit.sum(), "too many rays excluded as near-tangent"
    np.testing.assert_array_equal(np.isnan(z_mesh[miss]), True, err_msg="Embree hit a shell miss")
    np.testing.assert_array_equal(np.isnan(z_exact[miss]), True,
                                  err_msg="renderer hit a shell miss")
    assert np.all(np.isfinite(z_mesh[hit])), "Embree missed a clean shell crossing"
    assert np.all(np.isfinite(z_exact[hit])), "renderer missed a clean shell crossing"
    for what, z in (("Embree", z_mesh), ("renderer", z_exact)):
        bad = hit & ~((z >= lo - slack) & (z <= hi + slack))
        assert not bad.any(), (
            f"{what} depth outside the tessellation bound at {np.flatnonzero(bad)[:5]}: "
            f"{z[bad][:5]} not in [{lo[bad][:5]}, {hi[bad][:5]}]"
        )
    # pixel by pixel: same hit/miss, depths within the shell's width on the ray
    both = hit | miss
    np.testing.assert_array_equal(np.isnan(z_mesh[both]), np.isnan(z_exact[both]))
    assert np.all(np.abs(z_mesh[hit] - z_exact[hit]) <= (hi - lo)[hit] + 2 * slack[hit])
    assert np.all(label.reshape(-1)[hit] == 0)
