"""Whether a circular fit's data call for an elliptical section: a score test.

A circular model fitted to a torus whose section is elliptical converges to
the best circle, residuals near the noise, and its standard errors describe
that circle, not the torus: ``data_synth``'s ``random`` seed 111 (``r2/r1``
0.63, one side seen) came out with ``r`` 29% and 104% off the two semi-axes,
110 standard errors, ``converged=True``. The elliptical model nests the
circular one (``r2 = r1``), so the question is a Lagrange-multiplier (score)
test of that one restriction at the circular solution, which needs no
elliptical fit: the depth residuals ``e`` and the circular Jacobian ``J``
(7 columns), and the column ``j`` of the eighth parameter, ``log r2`` with
``r1`` held. With Cauchy's weights ``w`` at the fit's noise scale (its
default loss) and ``j_perp`` the part of ``j`` that ``J`` does not span
under them, the score is ``U = -sum(j_perp psi)`` with the loss's
influence ``psi = w e``, and ``z = U / sqrt(mean(psi^2) |j_perp|^2)`` is
standard normal under the circular model (the variance pooled over the
rows: the residuals' own spread, not the fit's scale, so a scan whose
inliers hold a few outliers is not rejected for them). One Gauss-Newton
step of the elliptical fit moves ``log(r2 / r1)`` by ``U / sum(w j_perp^2)``.

Everything here is closed-form geometry on the measured points, in float64
NumPy on the host (a millisecond at 160x120). A measured point lies at
signed distance ``g`` outside the fitted torus, at the foot of the meridian
angle ``phi`` with outward normal ``n = cos(phi) rho_hat + sin(phi) A``. A
parameter that moves the surface along ``n`` at the foot by ``v`` per unit
changes ``g`` by ``-v``; along a ray ``d`` the depth residual is
``-g / (n . d)`` and its derivative ``v / (n . d)`` (to first order, which
the residuals' size, the noise's, allows). ``v`` is ``n`` for the centre,
``(X - C) x n`` projected on two directions perpendicular to ``A`` for the
axis (a rotation about the centre), ``cos(phi)`` for ``R``, ``1`` for
``r``, and ``r sin(phi)^2`` for ``log r2`` (the section stretched along
``A``). For point clouds (:func:`torusfit.fit_points`) the residual is ``g``
itself.

Rays within 60 degrees of grazing the surface (``|cos| < 0.5`` of the
incidence) are left out: at the silhouette the depth is not linear in the
parameters, and flying pixels sit there. The rest is Cauchy's to weigh:
with the least-squares score at the fit's scale, flying pixels gave
circular donuts ``|z|`` up to 80; with this one, leaving the images'
speckles out as well changed no verdict. Measured at stop 48 on circular
truths: 25 scans of each circular family of the fitting benchmark (point
clouds included) gave ``|z|`` at most 3.2 (RMS 1.0-1.3 per family), 30
full elbows from seed 81000 4.1 (RMS 1.9: a fifth of their returns
outliers), and 30 each of ``data_synth``'s ``donut``, ``o_ring`` and
``random`` (its circular truths) presets 2.9; ``pipe_elbow`` 101 gave 5.6,
its circular fit itself 9% off in ``r``. Elliptical truths: the ``random``
preset's 7.7-42 (where the circular fit's ``r`` was 6-104% off) but 4.1
for a segment of 250 usable rows (``r2/r1`` 0.83, ``r2`` 30% off), every
one of 30 ``tyre`` scans (``r2/r1`` 1.3-1.8) 8.4-59.
"""

from __future__ import annotations

import math

import numpy as np

# |z| above which a circular fit is flagged (FLAG_NOT_CIRCULAR).
SECTION_Z = 6.0
# Cauchy's scale in noise sigmas (the fit's default loss and tuning).
CAUCHY_TUNING = 2.385
# Rays more grazing than this |cos(incidence)| are left out of the test.
SECTION_MIN_COS = 0.5
# The test reads at most this many rows (evenly strided): its power at
# 16,384 rows is far beyond what the threshold needs.
SECTION_MAX_ROWS = 16384
# Fewer usable rows than this: no test.
SECTION_MIN_ROWS = 20


def section_test(torus, points, mask, scale, directions=None) -> tuple[float, float]:
    """``(z, ratio)``: the score statistic of an elliptical section at the
    circular ``torus`` (a fit's), and the one-step estimate of ``r2 / r1``,
    from the measured ``points`` (``(N, 3)``) where ``mask``, with the fit's
    noise ``scale``; ``directions`` (``(N, 3)``, the rays) for depth
    residuals, ``None`` for distances (point clouds). ``(nan, nan)`` where
    the test cannot be made (too few rows, a section the data do not
    resolve)."""
    if not (np.isfinite(scale) and scale > 0):
        return math.nan, math.nan
    idx = np.flatnonzero(np.asarray(mask, bool).reshape(-1))
    if idx.size > SECTION_MAX_ROWS:
        idx = idx[:: -(-idx.size // SECTION_MAX_ROWS)]
    # (The rows read, then widened: not all of a 640x480 scan's.)
    P = np.asarray(points).reshape(-1, 3)[idx].astype(np.float64)
    C = np.asarray(torus.center, np.float64)
    A = np.asarray(torus.axis, np.float64)
    A = A / np.linalg.norm(A)
    R, r = float(torus.R), float(torus.r1)
    Q = P - C
    y = Q @ A
    radial = Q - y[:, None] * A
    rho = np.sqrt(np.einsum("ij,ij->i", radial, radial))
    u = rho - R
    dist = np.hypot(u, y)
    ok = (rho > 0) & (dist > 0)
    rho_hat = radial / np.where(ok, rho, 1.0)[:, None]
    c, s = u / np.where(ok, dist, 1.0), y / np.where(ok, dist, 1.0)
    n = c[:, None] * rho_hat + s[:, None] * A
    gap = dist - r
    foot = R * rho_hat + r * n  # the foot point relative to the centre
    # (Any basis perpendicular to A spans the axis's two rotations; this is
    # _params.tangent_basis's, in NumPy.)
    e1 = np.eye(3)[int(np.argmin(np.abs(A)))]
    e1 = e1 - (e1 @ A) * A
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(A, e1)
    turn = np.cross(foot, n)
    v = np.stack([n[:, 0], n[:, 1], n[:, 2], turn @ e1, turn @ e2, c, np.ones_like(c), r * s * s], 1)
    if directions is None:
        rows, resid = -v, gap
    else:
        D = np.asarray(directions).reshape(-1, 3)[idx].astype(np.float64)
        nd = np.einsum("ij,ij->i", n, D)
        ok &= np.abs(nd) >= SECTION_MIN_COS * np.sqrt(np.einsum("ij,ij->i", D, D))
        nd = np.where(ok, nd, 1.0)
        rows, resid = v / nd[:, None], -gap / nd
    rows, resid = rows[ok], resid[ok]
    if resid.size < SECTION_MIN_ROWS:
        return math.nan, math.nan
    J, j = rows[:, :7], rows[:, 7]
    # Cauchy's weights at the fit's scale, as its loss has them; j and the
    # residuals less what the circular parameters explain under those
    # weights (the residuals are already so at an exact optimum).
    w = 1.0 / (1.0 + (resid / (CAUCHY_TUNING * float(scale))) ** 2)
    root = np.sqrt(w)[:, None]
    both = np.stack([j, resid], 1)
    fit, *_ = np.linalg.lstsq(J * root, both * root, rcond=None)
    j_perp, e_perp = (both - J @ fit).T
    size = float(np.sum(w * j_perp * j_perp))
    psi = w * e_perp  # the loss's influence
    spread = float(np.mean(psi * psi)) * float(j_perp @ j_perp)
    if not (size > 1e-12 * float(j @ j) and spread > 0):
        return math.nan, math.nan
    score = -float(np.sum(j_perp * psi))
    return score / math.sqrt(spread), math.exp(score / size)
