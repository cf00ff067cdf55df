"""Points and surface normals from depth images and from point clouds.

Depth images: the neighbours of a pixel in the image are its neighbours on the
surface, so a normal comes from a small local fit over a ``(2k+1)^2`` pixel
window, with no search. The fit regresses the 3-D points on their pixel
offsets, ``p(du, dv) ~ p0 + du Tu + dv Tv``, and the normal is ``Tu x Tv``;
written with the adjugate of the 3x3 Gram matrix the direction needs no
division. It is robust in three steps:

* a gate: a neighbour farther from the centre point than ``gate`` times the
  distance between adjacent rays at that depth (per pixel of offset) is
  another surface, or an outlier, and is left out. A pixel whose own depth is
  an outlier has few neighbours within the gate, or lies off the plane of its
  neighbours by more than 3 robust sigmas, and gets no normal: that is how
  most outliers of a scan are kept out of the automatic start;
* iteratively reweighted refits, with Tukey weights on the distance from the
  plane at a scale of 4.7 MADs (medians by bisection: XLA's CPU sort is slow);
* a regression of the height over the plane on the squared pixel radius,
  whose sign is that of the mean curvature, for ``orient="convex"``.

The window arrays are laid out ``(pixels, offsets)`` per coordinate, so every
reduction runs along the minor axis (on CPU XLA, reducing a non-minor axis
costs ~50x more). :func:`normals_at_pixels` fits at chosen pixels (the
automatic start uses a few thousand), :func:`normals_from_depth` at all.

Point clouds: :func:`normals_from_points` uses k nearest neighbours from
``scipy.spatial.cKDTree`` and a PCA of each neighbourhood. It runs in NumPy
outside ``jit``.
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .._programs import FEW_LOOPS, tuned_jit

__all__ = ["normals_at_pixels", "normals_from_depth", "normals_from_points"]

_ORIENT = ("sensor", "convex")


def _offsets(radius):
    return np.array([(di, dj) for di in range(-radius, radius + 1) for dj in range(-radius, radius + 1)], float)


def _median(x, w, n_steps=8):
    """Median of ``x >= 0`` along the last axis over the ``w > 0`` entries, by
    bisection on ``[0, 2 mean]`` (within ``mean / 2^(n_steps - 1)``)."""
    m = w > 0
    cnt = jnp.sum(m, -1)
    half = 0.5 * cnt
    # Markov: at least half the entries are below twice the mean.
    hi = 2 * jnp.sum(jnp.where(m, x, 0), -1) / jnp.maximum(cnt, 1)
    lo = jnp.zeros_like(hi)

    def step(_, c):
        lo, hi = c
        mid = 0.5 * (lo + hi)
        below = jnp.sum(m & (x <= mid[..., None]), -1) >= half
        return jnp.where(below, lo, mid), jnp.where(below, mid, hi)

    return jax.lax.fori_loop(0, n_steps, step, (lo, hi))[1]


def _plane(du, dv, w, d):
    """Weighted regression ``d ~ p0 + du Tu + dv Tv`` along the last axis.

    ``du, dv``: ``(K,)`` pixel offsets; ``w``: ``(M, K)``; ``d``: three
    ``(M, K)`` coordinate arrays. Uses rows of ``adj(G)`` instead of ``G^-1``
    (``G`` the 3x3 Gram matrix): returns ``det(G) p0``, ``det(G) Tu``,
    ``det(G) Tv``, ``det(G)`` and the weight sum.
    """
    S, Su, Sv = jnp.sum(w, -1), w @ du, w @ dv
    Suu, Svv, Suv = w @ (du * du), w @ (dv * dv), w @ (du * dv)
    b0 = [jnp.sum(w * c, -1) for c in d]
    bu = [jnp.sum(w * c * du, -1) for c in d]
    bv = [jnp.sum(w * c * dv, -1) for c in d]
    a00 = Suu * Svv - Suv * Suv
    a01 = Suv * Sv - Su * Svv
    a02 = Su * Suv - Suu * Sv
    a11 = S * Svv - Sv * Sv
    a12 = Su * Sv - S * Suv
    a22 = S * Suu - Su * Su
    p0 = [a00 * x + a01 * y + a02 * z for x, y, z in zip(b0, bu, bv)]
    Tu = [a01 * x + a11 * y + a12 * z for x, y, z in zip(b0, bu, bv)]
    Tv = [a02 * x + a12 * y + a22 * z for x, y, z in zip(b0, bu, bv)]
    det = S * a00 + Su * a01 + Sv * a02
    return p0, Tu, Tv, det, S


def _cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _unit(v, tiny):
    inv = 1 / jnp.maximum(jnp.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]), tiny)
    return [c * inv for c in v]


def _local_fit(d, ok, spacing, radius, gate, n_irls, min_fraction):
    """Robust plane fit of the windows ``d`` (three ``(M, K)`` arrays, points
    relative to the window centre; ``ok`` which exist).

    Returns the unit normal (three ``(M,)``; arbitrary sign), the slope of
    the height over the plane against the squared pixel radius (negative
    where the surface bends away from the normal), and validity.
    """
    dtype = d[0].dtype
    tiny = jnp.finfo(dtype).tiny
    offs = _offsets(radius)
    dv = jnp.asarray(offs[:, 0], dtype)
    du = jnp.asarray(offs[:, 1], dtype)
    q = du * du + dv * dv
    ring = jnp.asarray(np.max(np.abs(offs), 1), dtype)
    dist2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    ok = ok & (dist2 <= (gate * ring * spacing[:, None]) ** 2)
    w = ok.astype(dtype)

    def fit(w):
        p0, Tu, Tv, det, S = _plane(du, dv, w, d)
        n = _unit(_cross(Tu, Tv), tiny)
        detd = jnp.where(det != 0, det, 1)
        # signed distances from the fitted plane
        h = sum((c - (p / detd)[:, None]) * nc[:, None] for c, p, nc in zip(d, p0, n))
        return n, h, det, S

    n, h, det, S = fit(w)
    for _ in range(n_irls):
        sigma = 1.4826 * _median(jnp.abs(h), w)
        # Floor: a noiseless plane must not divide by zero; 1% of a pixel.
        sigma = jnp.maximum(sigma, 0.01 * spacing + tiny)
        u = h / (4.685 * sigma[:, None])
        w = jnp.where(ok & (jnp.abs(u) < 1), (1 - u * u) ** 2, 0).astype(dtype)
        n, h, det, S = fit(w)

    # The centre's own point must lie on its plane: a pixel whose depth is
    # an outlier, but not so far off that the gate isolates it, fails here.
    centre = len(offs) // 2
    sigma = jnp.maximum(1.4826 * _median(jnp.abs(h), w), 0.05 * spacing + tiny)
    on_plane = jnp.abs(h[:, centre]) <= 3 * sigma

    # Curvature sign: weighted slope of h against q.
    Sq, Sh = w @ q, jnp.sum(w * h, -1)
    slope = S * jnp.sum(w * h * q, -1) - Sh * Sq

    # The full window's det(G) / S^3 is the largest; ask for a fair part of it.
    X = np.stack([np.ones(len(offs)), offs[:, 1], offs[:, 0]], 1)
    full = float(np.linalg.det(X.T @ X) / len(offs) ** 3)
    count = jnp.sum(ok, -1)
    valid = (count >= min_fraction * len(offs)) & (det >= 0.1 * full * jnp.maximum(S, 1) ** 3) & (S > 0) & on_plane
    return n, slope, valid


def _windows(points, has, rows, cols, radius):
    """Neighbour points relative to the centre, ``(M, K)`` per coordinate, of
    the pixels ``(rows, cols)`` of one ``(H, W, 3)`` image."""
    offs = _offsets(radius).astype(int)
    H, W = has.shape
    r = rows[:, None] + offs[None, :, 0]
    c = cols[:, None] + offs[None, :, 1]
    inside = (r >= 0) & (r < H) & (c >= 0) & (c < W)
    r, c = jnp.clip(r, 0, H - 1), jnp.clip(c, 0, W - 1)
    ok = inside & has[r, c] & has[rows, cols][:, None]
    centre = points[rows, cols]
    nb = points[r, c]
    d = [jnp.where(ok, nb[..., i] - centre[:, None, i], 0) for i in range(3)]
    return d, ok


def _ray_spacing(directions, rows, cols):
    """``|d(pixel) - d(adjacent pixel)|``, the larger of the two image axes:
    the lateral distance between neighbouring samples per unit ray parameter."""
    H, W = directions.shape[:2]
    d0 = directions[rows, cols]
    rn = jnp.where(rows + 1 < H, rows + 1, rows - 1)
    cn = jnp.where(cols + 1 < W, cols + 1, cols - 1)
    sr = jnp.linalg.norm(directions[rn, cols] - d0, axis=-1)
    sc = jnp.linalg.norm(directions[rows, cn] - d0, axis=-1)
    return jnp.maximum(sr, sc)


def normals_at_pixels(
    origins: Float[ArrayLike, "H W 3"],
    directions: Float[ArrayLike, "H W 3"],
    depth: Float[ArrayLike, "H W"],
    rows: Int[ArrayLike, " M"],
    cols: Int[ArrayLike, " M"],
    *,
    radius: int = 2,
    gate: float = 5.0,
    n_irls: int = 2,
    min_fraction: float = 0.5,
    orient: str = "sensor",
) -> tuple[Float[Array, "M 3"], Float[Array, "M 3"], Bool[Array, " M"]]:
    """Points and unit normals of one depth image at the pixels ``(rows, cols)``.

    Arguments:
        origins, directions: ``(H, W, 3)`` rays, as ``Camera.rays()`` gives
            them (any direction length; ``t = depth``); broadcast against
            ``depth[..., None]``.
        depth: ``(H, W)`` ray parameters, NaN (or ``<= 0``) where the sensor
            gave no return.
        rows, cols: ``(M,)`` pixel indices.
        radius: the window is ``(2 radius + 1)^2`` pixels. Larger windows
            average more noise (the normal noise falls roughly as
            ``radius^-2``) but blur the curvature and reach across silhouettes.
        gate: a neighbour ``m`` pixels away is used only if its point lies
            within ``gate * m`` adjacent-ray spacings of the centre point
            (5 admits surfaces up to ~78 degrees from fronto-parallel).
        n_irls: Tukey-reweighted refits after the gated fit.
        min_fraction: the fraction of the window that must pass the gate.
        orient: ``"sensor"``: normals face the ray origins. ``"convex"``:
            normals face the side the surface bends away to (the sign of the
            window's mean curvature). On a torus with ``r1 < R/2`` that is out
            of the tube everywhere, also on the inner wall of a pipe seen
            through its open end, which the spine hypotheses of the automatic
            start rely on. Where the curvature is below the noise, the sign is
            a coin toss.

    Returns:
        ``(points, normals, valid)``, ``(M, 3)``, ``(M, 3)``, ``(M,)``: points
        (NaN without a return), unit normals (NaN where invalid) and where
        both exist. Jittable; ``radius``, ``n_irls`` and ``orient`` are static.
    """
    if orient not in _ORIENT:
        raise ValueError(f"orient must be one of {_ORIENT}, got {orient!r}")
    depth = jnp.asarray(depth)
    dtype = jnp.result_type(depth, float)
    depth = depth.astype(dtype)
    shape = depth.shape + (3,)
    origins = jnp.broadcast_to(jnp.asarray(origins, dtype), shape)
    directions = jnp.broadcast_to(jnp.asarray(directions, dtype), shape)
    rows, cols = jnp.asarray(rows), jnp.asarray(cols)

    has = jnp.isfinite(depth) & (depth > 0)
    t = jnp.where(has, depth, 0)
    points = origins + t[..., None] * directions
    d, ok = _windows(points, has, rows, cols, radius)
    p = points[rows, cols]
    spacing = t[rows, cols] * _ray_spacing(directions, rows, cols)
    # A floor so that a degenerate ray grid (all directions equal) still works.
    spacing = jnp.maximum(spacing, jnp.finfo(dtype).eps * jnp.linalg.norm(p, axis=-1))
    n, slope, valid = _local_fit(d, ok, spacing, radius, gate, n_irls, min_fraction)
    n = jnp.stack(n, -1)
    if orient == "sensor":
        flip = jnp.sum(n * directions[rows, cols], -1) > 0
    else:
        flip = slope > 0
    n = jnp.where(flip[:, None], -n, n)
    has_p = has[rows, cols]
    valid = valid & has_p
    return (
        jnp.where(has_p[:, None], p, jnp.nan),
        jnp.where(valid[:, None], n, jnp.nan),
        valid,
    )


def _image_windows(points, has, radius):
    """All windows of one ``(H, W, 3)`` image as ``(H*W, K)`` per coordinate,
    by slicing a padded copy (a stencil) rather than a gather, which is ~3x
    faster here; stacked along the minor axis, where reductions are cheap."""
    H, W = has.shape
    k = radius
    pts = jnp.pad(points, ((k, k), (k, k), (0, 0)))
    hp = jnp.pad(has, ((k, k), (k, k)))
    offs = _offsets(radius).astype(int)
    sl = lambda x, di, dj: x[k + di : k + di + H, k + dj : k + dj + W]  # noqa: E731
    ok = jnp.stack([sl(hp, di, dj) for di, dj in offs], -1).reshape(H * W, -1) & has.reshape(-1, 1)
    d = []
    for i in range(3):
        c = jnp.stack([sl(pts[..., i], di, dj) for di, dj in offs], -1).reshape(H * W, -1)
        d.append(jnp.where(ok, c - points[..., i].reshape(-1, 1), 0))
    return d, ok


@tuned_jit(compiler_options=FEW_LOOPS, static_argnames=("radius", "n_irls", "orient"))
def normals_from_depth(
    origins: Float[ArrayLike, "*V H W 3"],
    directions: Float[ArrayLike, "*V H W 3"],
    depth: Float[ArrayLike, "*V H W"],
    *,
    radius: int = 2,
    gate: float = 5.0,
    n_irls: int = 2,
    min_fraction: float = 0.5,
    orient: str = "sensor",
) -> tuple[Float[Array, "*V H W 3"], Float[Array, "*V H W 3"], Bool[Array, "*V H W"]]:
    """Points ``o + depth * d`` and unit normals at every pixel of depth images.

    The fit of :func:`normals_at_pixels` (same keywords) at all pixels, mapped
    over any leading view axes ``V``. Returns ``(points, normals, valid)`` of
    shapes ``(*V, H, W, 3)``, ``(*V, H, W, 3)``, ``(*V, H, W)``. Jittable.
    A 160x120 image costs ~10x the ~2000 pixels the automatic start samples.
    """
    if orient not in _ORIENT:
        raise ValueError(f"orient must be one of {_ORIENT}, got {orient!r}")
    depth = jnp.asarray(depth)
    dtype = jnp.result_type(depth, float)
    depth = depth.astype(dtype)
    shape = depth.shape + (3,)
    origins = jnp.broadcast_to(jnp.asarray(origins, dtype), shape)
    directions = jnp.broadcast_to(jnp.asarray(directions, dtype), shape)
    H, W = depth.shape[-2:]

    def one(o, dirs, t):
        has = jnp.isfinite(t) & (t > 0)
        tt = jnp.where(has, t, 0)
        points = o + tt[..., None] * dirs
        d, ok = _image_windows(points, has, radius)
        rows, cols = (x.reshape(-1) for x in jnp.meshgrid(jnp.arange(H), jnp.arange(W), indexing="ij"))
        p = points.reshape(-1, 3)
        spacing = tt.reshape(-1) * _ray_spacing(dirs, rows, cols)
        spacing = jnp.maximum(spacing, jnp.finfo(dtype).eps * jnp.linalg.norm(p, axis=-1))
        n, slope, valid = _local_fit(d, ok, spacing, radius, gate, n_irls, min_fraction)
        n = jnp.stack(n, -1)
        flip = jnp.sum(n * dirs.reshape(-1, 3), -1) > 0 if orient == "sensor" else slope > 0
        n = jnp.where(flip[:, None], -n, n)
        hv = has.reshape(-1)
        valid = valid & hv
        return (
            jnp.where(hv[:, None], p, jnp.nan).reshape(H, W, 3),
            jnp.where(valid[:, None], n, jnp.nan).reshape(H, W, 3),
            valid.reshape(H, W),
        )

    lead = depth.shape[:-2]
    if not lead:
        return one(origins, directions, depth)
    flat = [x.reshape((-1,) + x.shape[len(lead):]) for x in (origins, directions, depth)]
    p, n, v = jax.vmap(one)(*flat)
    return tuple(x.reshape(lead + x.shape[1:]) for x in (p, n, v))


def normals_from_points(
    points: Float[ArrayLike, "N 3"],
    *,
    k: int = 16,
    viewpoint: Float[ArrayLike, "3"] | None = None,
    max_variation: float = 0.2,
    at: ArrayLike | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals of a flat point cloud by PCA of its k nearest neighbours.

    NumPy and ``scipy.spatial.cKDTree``: not jittable (call it before ``jit``).

    Arguments:
        points: ``(N, 3)`` points; non-finite rows are ignored.
        k: neighbours per point, itself included.
        viewpoint: if given, normals face it; otherwise they face the side
            the surface bends away to (the sign of the neighbourhood's mean
            curvature: the "convex" orientation of :func:`normals_at_pixels`).
        max_variation: a neighbourhood is a surface patch when its smallest
            covariance eigenvalue is below this fraction of the trace
            (Pauly's "surface variation"; 1/3 is an isotropic blob).
        at: ``(M,)`` indices of the points to give normals at (their
            neighbours are sought among all points); default all of them.

    Returns:
        ``(normals, valid)``: ``(N, 3)`` (or ``(M, 3)``) normals (NaN where
        invalid) and a mask of the same length: a finite point, a
        surface-like neighbourhood, and one not much wider than is typical
        for the cloud (isolated outliers fail).
    """
    from scipy.spatial import cKDTree

    P0 = np.asarray(points)
    dtype = P0.dtype if np.issubdtype(P0.dtype, np.floating) else np.float64
    P = P0.astype(np.float64)
    finite = np.all(np.isfinite(P), axis=1)
    at = np.arange(P.shape[0]) if at is None else np.asarray(at)
    normals = np.full((at.size, 3), np.nan)
    valid = np.zeros(at.size, bool)
    cloud = P[finite]
    k = int(min(k, cloud.shape[0]))
    idx = np.flatnonzero(finite[at])
    if k < 4 or idx.size == 0:
        return normals.astype(dtype), valid
    Q = P[at[idx]]
    dist, nb = cKDTree(cloud).query(Q, k=k)
    nb = cloud[nb]
    D = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", D, D) / k
    lam, vec = np.linalg.eigh(cov)
    n = vec[:, :, 0]
    variation = lam[:, 0] / np.maximum(lam.sum(axis=1), np.finfo(float).tiny)
    reach = dist[:, -1]
    ok = (variation <= max_variation) & (reach <= 3 * np.median(reach)) & (lam.sum(axis=1) > 0)
    if viewpoint is not None:
        flip = np.sum(n * (np.asarray(viewpoint, float) - Q), axis=1) < 0
    else:
        # Height over the tangent plane against the squared tangential
        # distance: a negative slope means the surface bends away from n.
        rel = nb - Q[:, None]
        hgt = np.einsum("nki,ni->nk", rel, n)
        q = np.sum(rel * rel, -1) - hgt * hgt
        hc = hgt - hgt.mean(1, keepdims=True)
        flip = np.sum(hc * (q - q.mean(1, keepdims=True)), 1) > 0
    n = np.where(flip[:, None], -n, n)
    normals[idx] = np.where(ok[:, None], n, np.nan)
    valid[idx] = ok
    return normals.astype(dtype), valid
