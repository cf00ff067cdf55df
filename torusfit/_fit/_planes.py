"""Large planes in a scan (a table, a floor, a wall, an occluding board), set
aside before the fit.

A torus seen beside a plane that fills most of the image is a small minority
of the returns: the least-median scores of the automatic start need a torus
majority, and the robust scale of the least-squares stages would be the
plane's. So the pixels of a dominant plane are found first and left out of
both.

* **Hypotheses.** A RANSAC on oriented points: every sampled point with a
  normal is a plane hypothesis (a one-point minimal set); its consensus is
  the sampled points within a loose tolerance (2% of the sample's spread)
  whose normals agree within :data:`MAX_ANGLE_DEG` (points without a normal
  count on distance alone).
* **Refinement.** The best is refitted to its consensus (PCA) twice, with
  the tolerance set to :data:`N_SIGMA` robust standard deviations of the
  consensus's distances; given the sensor's range to each point, in range
  bins, interpolated and extrapolated along the last slope (sensor noise
  grows with range, as its square for Kinect-like sensors).
* **The mask.** Every valid point within the tolerance is on the plane,
  and in an image so is a pixel 5 of whose 8 neighbours are, applied
  :data:`NEIGHBOUR_PASSES` times (an outlier return among a board's pixels
  is no torus evidence either). Normals are
  needed only at the sample: at a few thousand pixels they cost a fraction
  of a full image's.
* **Acceptance.** A plane is set aside only if it holds at least
  :data:`MIN_FRACTION` of the remaining returns and half that of all of
  them; if at least :data:`MIN_AGREE` of its sampled pixels with normals agree with
  it, so a curved surface's band does not pass (a thin tube seen from above
  lies within noise of a plane over most of its width, but its normals tilt
  across the band); and if at least :data:`MIN_REMAINING` pixels with
  normals are left beside it (else the scan *is* the plane, and the start's
  degeneracy test must see it).

Where a torus rests on the plane, its pixels within the plane's tolerance of
it go with the plane (about 1% of a tyre's at 2.7 m with Kinect noise).
This runs in NumPy, outside ``jit``, on the valid points only.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["plane_pixels"]

MIN_FRACTION = 0.4
MIN_REMAINING = 100
MAX_ANGLE_DEG = 12.0
MIN_AGREE = 0.6
N_SIGMA = 3.5
N_HYPOTHESES = 64
N_SAMPLE = 4096
SCORE_BLOCK = 512  # sample points per block of the hypotheses' scoring
N_BINS = 8  # range bins of the tolerance
NEIGHBOUR_PASSES = 3  # of the rule that a pixel 5 of whose 8 neighbours are on the plane is on it


def _refit(P, w):
    """The least-squares plane ``(n, c)`` (``n . x = c``) of the points ``P[w]``."""
    X = P[w]
    mu = X.mean(0)
    _, _, vt = np.linalg.svd(X - mu, full_matrices=False)
    n = vt[-1]
    return n, float(n @ mu)


class _Tolerance:
    """``N_SIGMA`` robust standard deviations of a plane's residuals ``d``
    (at ``ranges``), as a function of the range: the MAD in range quantile
    bins, interpolated (sensor noise grows with range, as the square for
    Kinect-like sensors). Without ranges, one constant."""

    def __init__(self, d, ranges, floor):
        d = np.abs(d)
        self.at, self.value = None, max(N_SIGMA * 1.4826 * float(np.median(d)), floor)
        n_bins = 1 if ranges is None else int(np.clip(d.size // 200, 1, N_BINS))
        if n_bins == 1:
            return
        # In range order each bin is one run of the points: its median range
        # is read off the sorted ranges (as np.median gives it), and only
        # the residuals' medians are computed.
        order = np.argsort(ranges, kind="stable")
        r_sorted, d_sorted = ranges[order], d[order]
        edges = np.quantile(r_sorted, np.linspace(0, 1, n_bins + 1))
        which = np.clip(np.searchsorted(edges, r_sorted, side="right") - 1, 0, n_bins - 1)
        bounds = np.searchsorted(which, np.arange(n_bins + 1))
        centres, sig = [], []
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            if hi - lo >= 20:
                mid = (lo + hi) // 2
                centres.append(float(r_sorted[mid] if (hi - lo) % 2 else (r_sorted[mid - 1] + r_sorted[mid]) / 2))
                sig.append(max(N_SIGMA * 1.4826 * float(np.median(d_sorted[lo:hi])), floor))
        if len(centres) >= 2:
            self.at, self.value = np.array(centres), np.array(sig)

    def __call__(self, ranges):
        if self.at is None:
            return self.value
        # Linear within the bins, and beyond the last one along its slope
        # (if it rises): the farthest returns are the noisiest.
        slope = max((self.value[-1] - self.value[-2]) / max(self.at[-1] - self.at[-2], 1e-300), 0.0)
        beyond = self.value[-1] + slope * np.maximum(ranges - self.at[-1], 0)
        return np.where(ranges > self.at[-1], beyond, np.interp(ranges, self.at, self.value))


def _consensus(P, N, has_n, n, c, tau, cos_max):
    agree = np.where(has_n, np.abs(N @ n) >= cos_max, True)
    return (np.abs(P @ n - c) <= tau) & agree


def _best_plane(P, N, has_n, ranges, rng):
    """The dominant plane ``(n, c, tolerance)`` of a sample, or ``None``."""
    cos_max = math.cos(math.radians(MAX_ANGLE_DEG))
    cand = np.flatnonzero(has_n)
    if cand.size == 0:
        return None
    hyp = rng.choice(cand, min(N_HYPOTHESES, cand.size), replace=False)
    n_h = N[hyp]
    c_h = np.sum(n_h * P[hyp], -1)
    # A loose first tolerance: 2% of the sample's RMS spread.
    spread = math.sqrt(np.mean(np.sum((P - P.mean(0)) ** 2, -1)))
    tau = 0.02 * spread
    # Each hypothesis's consensus, counted over blocks of SCORE_BLOCK points:
    # the (points, hypotheses) matrices of a whole 2,048-point sample (1 MB
    # each in float64) fall out of the cache, and took 4-5x as long.
    votes = np.zeros(n_h.shape[0], np.intp)
    for s in range(0, P.shape[0], SCORE_BLOCK):
        b = slice(s, s + SCORE_BLOCK)
        agree = (np.abs(P[b] @ n_h.T - c_h) <= tau) & ((np.abs(N[b] @ n_h.T) >= cos_max) | ~has_n[b, None])
        votes += np.count_nonzero(agree, 0)
    k = int(np.argmax(votes))
    n, c = n_h[k], c_h[k]
    for _ in range(2):
        w = _consensus(P, N, has_n, n, c, tau, cos_max)
        if np.sum(w) < 3:
            return None
        n, c = _refit(P, w)
        tol = _Tolerance(P[w] @ n - c, None if ranges is None else ranges[w], 1e-6 * spread)
        tau = tol(ranges)
    return n, c, tol


def _neighbour_count(mask):
    """How many of the 8 image neighbours of each pixel are in ``mask`` (over
    the last two axes; outside the image counts as not)."""
    m = np.pad(mask, [(0, 0)] * (mask.ndim - 2) + [(1, 1), (1, 1)]).astype(np.int8)
    H, W = mask.shape[-2:]
    count = np.zeros(mask.shape, np.int8)
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            if dv or du:
                count += m[..., 1 + dv : 1 + dv + H, 1 + du : 1 + du + W]
    return count


def plane_pixels(points, valid, sample, normals, has_normal, *, ranges=None, image: bool, max_planes: int = 2,
                 seed: int = 0):
    """Which measurements lie on large planes (see the module docstring).

    Arguments:
        points: ``(..., 3)``, every measurement; ``valid``: ``(...)`` which.
        sample: ``(K,)`` flat indices of valid measurements whose normals
            are known (repeats allowed): the planes are hypothesised and
            judged on them, then applied to all points.
        normals, has_normal: ``(K, 3)`` and ``(K,)`` at ``sample``.
        ranges: ``(...)`` the sensor's distance to each point, if known: the
            tolerance may then grow with it (sensor noise does).
        image: the last two axes are image rows and columns (then a pixel
            5 of whose 8 neighbours are on the plane is on it too).
        max_planes: at most this many planes, largest first.
        seed: the sampling's seed (the result is deterministic).

    Returns:
        ``(mask, planes)``: a boolean mask shaped like ``valid``, and the
        planes set aside as ``(normal, offset, n_pixels)``.
    """
    valid = np.asarray(valid, bool)
    points = np.asarray(points).reshape(-1, 3)
    vf = valid.reshape(-1)
    # Everything below is over the valid measurements only (a sixth of a
    # 640x480 scan of a pipe elbow); ``Sv`` are the sample's positions among them.
    vidx = np.flatnonzero(vf)
    if vidx.size == 0:
        return np.zeros(valid.shape, bool), []
    S = np.asarray(sample, np.int64).reshape(-1)
    s_ok = vf[S]
    Sv = np.where(s_ok, np.searchsorted(vidx, S), 0)
    Pv = None  # the valid points in float64, made once a plane passes the sample's test
    Ns = np.asarray(normals, np.float64).reshape(-1, 3)
    hs = np.asarray(has_normal, bool).reshape(-1) & s_ok & np.all(np.isfinite(Ns), -1)
    Ns = np.where(hs[:, None], Ns, 0.0)
    rv = None if ranges is None else np.asarray(ranges, np.float64).reshape(-1)[vidx]
    rng = np.random.default_rng(seed)
    cos_max = math.cos(math.radians(MAX_ANGLE_DEG))
    removed = np.zeros(vidx.shape, bool)
    planes = []
    for _ in range(max_planes):
        left = ~removed
        s_left = left[Sv] & s_ok
        cand = np.flatnonzero(s_left)
        if np.sum(left) < MIN_REMAINING or cand.size == 0:
            break
        pick = rng.choice(cand, min(N_SAMPLE, cand.size), replace=False)
        Ps, rs = points[S[pick]].astype(np.float64), None if rv is None else rv[Sv[pick]]
        best = _best_plane(Ps, Ns[pick], hs[pick], rs, rng)
        if best is None:
            break
        n, c, tol = best
        # A plane holding under half the size limit in the sample is not
        # measured on every point (the scans without a plane, most of them).
        if np.sum(np.abs(Ps @ n - c) <= tol(rs)) < 0.5 * MIN_FRACTION * pick.size:
            break
        if Pv is None:
            Pv = points[vidx].astype(np.float64)
        on = left & (np.abs(Pv @ n - c) <= tol(rv))
        if image and valid.ndim >= 2:
            # Repeated: with 30% outliers on a board, one pass left a fifth
            # of them (those with four or more outlier neighbours), and
            # beside a small torus they outnumbered it; each further pass
            # takes most of those left (213, 76, 37 of a board's 3,360
            # pixels after one, two, three), while a torus's edge pixels
            # along the board keep at most three board neighbours.
            for _ in range(NEIGHBOUR_PASSES):
                on_img = np.zeros(vf.shape, bool)
                on_img[vidx[on]] = True
                more = left & ~on & (_neighbour_count(on_img.reshape(valid.shape)).reshape(-1)[vidx] >= 5)
                if not more.any():
                    break
                on |= more
        if np.sum(on) < MIN_FRACTION * np.sum(left) or np.sum(on) < MIN_FRACTION / 2 * vidx.size:
            break
        s_on = on[Sv] & hs
        if np.sum(s_on & (np.abs(Ns @ n) >= cos_max)) < MIN_AGREE * np.sum(s_on):
            break  # a curved surface's band (normals tilting across it), not a plane
        rest = np.sum(hs & s_left & ~on[Sv]) / max(np.sum(s_left), 1) * np.sum(left)
        if rest < MIN_REMAINING:
            break  # the scan is this plane: nothing to set it aside for
        removed |= on
        planes.append((n, c, int(np.sum(on))))
    mask = np.zeros(vf.shape, bool)
    mask[vidx[removed]] = True
    return mask.reshape(valid.shape), planes
