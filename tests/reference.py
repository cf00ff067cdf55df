"""An independent 50-digit mpmath reference for the first ray-torus hit.

Nothing here uses :mod:`torusfit`; the only inputs are plain floats.  The
floats are taken to be the exact values the library sees (i.e. already rounded
to the working dtype) and are converted exactly to ``mpmath.mpf``; everything
after that is done with ``DPS = 50`` significant digits.

Geometry (same conventions as ``torusfit.Torus``): the surface is
``y^2/r2^2 + (rho - R)^2/r1^2 = 1`` with ``y = (P - C).A`` (``A`` the axis
normalised at high precision) and ``rho`` the distance of ``P`` from the axis.
A segment keeps the points whose angle about ``A`` (right-hand rule), measured
from ``ref_dir`` projected perpendicular to ``A``, lies in ``[0, sweep]``.

Method
------
The ray is re-parametrised as ``t = t_c + tau * size / |d|`` where ``t_c`` is
the parameter of the point closest to the centre and ``size = R + max(r1, r2)``,
and lengths are divided by ``size``.  Every real root then has ``|tau| <= 1``
and the quartic coefficients are O(1), whatever the distance of the origin and
the length of ``d``.  With ``Q = o - C`` (in these units), ``u = A.Q``,
``v = A.e`` (``e = d/|d|``), ``a = e.e - v^2``, ``b = 2(Q.e - u v)``,
``c = Q.Q - u^2`` (so ``rho^2 = a tau^2 + b tau + c``), ``k = (r1/r2)^2``,
``p = a + k v^2``, ``q = b + 2 k u v``, ``s = c + k u^2 + R^2 - r1^2``::

    g(tau) = p tau^2 + q tau + s - 2 R rho(tau)          (= r1^2 * F, un-squared)
    f(tau) = (p tau^2 + q tau + s)^2 - 4 R^2 rho(tau)^2  (the squared quartic)

All roots of ``f`` are found with ``mpmath.polyroots`` (Durand-Kerner, started
from float64 ``numpy.roots`` estimates, with a cold-start fallback), roots with
``|Im| < 1e-20`` are taken as real, polished by Newton on ``g`` and kept only if
``|g|`` is below ``1e-30`` of the size of its terms.  This rejects the ghost
roots of spindle tori (``p tau^2 + q tau + s = -2 R rho``, the mirrored inner
"lemon" sheet).

Ambiguity ("tangency") margin
-----------------------------
``margin`` is an absolute length: how far the input is from a configuration
where the first-hit decision changes.  It is the minimum of

* ``tangency_margin``: with the distance-like function
  ``h(tau) = sqrt((rho - R)^2/r1^2 + y^2/r2^2) - 1`` (for points near the surface
  ``|h| * min(r1, r2)`` is a lower bound on the Euclidean distance to it, and equal to
  it for circular sections), the minimum, times ``min(r1, r2)``, of

  - ``|h|`` at the critical points of ``h`` on ``(t_min, t_end)`` (``t_end`` = the
    first hit, or ``t_max`` for a miss): how close the ray grazes the surface
    before its first hit (a near miss, from outside or from inside the tube).
    Local maxima of ``|h|`` are included too (conservative: such a value is small
    only if the ray hugs the surface); critical points inside a crossing of the
    cut-away part of a segment are skipped (the cut edges are ``edge_margin``);
  - the largest ``|h|`` between the first hit and each neighbouring root of the
    full torus: the penetration depth of a near-double root pair (near-double
    roots count as tangency).

  Critical points of ``h`` along the ray are the roots of
  ``G = (p tau + q/2) rho - R (a tau + b/2)`` (``G = rho dH/dtau`` up to a
  constant factor); they are found as the real roots of the quartic ``G * G~`` (``G~`` the
  same with ``+R``), found in float64 and classified by ``|G| <= |G~|`` or ``|G|``
  negligible (a root of both, as on a ray parallel to the axis; h is
  stationary there, so the margin is insensitive to their position).  The axis
  crossing (a kink of ``rho``) is added when the ray meets the axis.  Coincident
  root pairs on the axis (the poles of a spindle torus, where the true sheet and
  the ghost sheet of the squared quartic meet) are one crossing, not a tangency.
* ``edge_margin`` (segments only): the distance of each full-torus root on
  ``(t_min, t_end]`` from the two cut half-planes; a root that close to a cut
  could be inside or outside the segment.
* ``range_margin``: ``|d| |t - t_min|`` (and ``t_max`` if finite) over the
  in-segment roots: a hit this close to the range end is ambiguous.

Tests treat a ray as ambiguous when ``margin < 12 eps L``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mpmath
import numpy as np
from mpmath import mp, mpf

DPS = 50
_IM_TOL = mpf("1e-20")
_RES_TOL = mpf("1e-30")
# |G| below this (sizes^2; the float64 candidates' own error is ~1e-16) is a
# critical point whatever |G~| is.
_G_TOL = mpf("1e-12")
_TAU_KEEP = 8  # critical points farther than this (in sizes) from closest approach are irrelevant


def _v(x) -> tuple:
    return tuple(mpf(float(c)) for c in np.asarray(x, dtype=np.float64).reshape(3))


def _dot(x, y):
    return x[0] * y[0] + x[1] * y[1] + x[2] * y[2]


def _sub(x, y):
    return (x[0] - y[0], x[1] - y[1], x[2] - y[2])


def _add(x, y):
    return (x[0] + y[0], x[1] + y[1], x[2] + y[2])


def _mul(x, s):
    return (x[0] * s, x[1] * s, x[2] * s)


def _cross(x, y):
    return (
        x[1] * y[2] - x[2] * y[1],
        x[2] * y[0] - x[0] * y[2],
        x[0] * y[1] - x[1] * y[0],
    )


def _norm(x):
    return mp.sqrt(_dot(x, x))


def _polyroots(coeffs_asc):
    """All complex roots of a polynomial given in ascending order (leading != 0), and the
    relative residual tolerance they support (1e-30, or 1e-15 after the low-accuracy fallback
    that is only needed for exactly multiple roots)."""
    deg = len(coeffs_asc) - 1
    if deg <= 0:
        return [], _RES_TOL
    if deg == 1:
        return [-coeffs_asc[0] / coeffs_asc[1]], _RES_TOL
    init = None
    try:
        c64 = np.array([float(c) for c in coeffs_asc[::-1]], dtype=np.float64)
        if np.all(np.isfinite(c64)) and c64[0] != 0:
            r0 = np.roots(c64)
            if len(r0) == deg and np.all(np.isfinite(r0)):
                # Nudge so that no two starting points coincide (exact double roots).
                init = [
                    mpmath.mpc(complex(z)) + mpmath.mpc(0, 1e-9 * (j + 1) * (1 + abs(z)))
                    for j, z in enumerate(r0)
                ]
    except (OverflowError, ValueError, np.linalg.LinAlgError):
        init = None
    if init is not None:
        try:
            return (mp.polyroots(coeffs_asc, maxsteps=80, extraprec=40, roots_init=init, asc=True),
                    _RES_TOL)
        except mp.NoConvergence:
            pass
    try:
        return mp.polyroots(coeffs_asc, maxsteps=800, extraprec=120, asc=True), _RES_TOL
    except mp.NoConvergence:
        # Exact multiple roots converge linearly; accept a lower accuracy.
        with mp.workdps(25):
            return (mp.polyroots(coeffs_asc, maxsteps=2000, extraprec=200, asc=True),
                    mpf("1e-15"))


def _strip(coeffs_asc, rel=mpf("1e-30")):
    m = max(abs(c) for c in coeffs_asc)
    if m == 0:
        return []
    c = list(coeffs_asc)
    while len(c) > 1 and abs(c[-1]) <= rel * m:
        c.pop()
    return c


@dataclass
class RefHit:
    """The reference answer for one ray.  Lengths are absolute (input units)."""

    hit: bool
    t: float  # first hit parameter (inf on a miss)
    t_mp: object  # the same at DPS digits (None on a miss)
    normal: np.ndarray  # outward unit normal at the true hit (zeros on a miss)
    cos_inc: float  # |n . d| / |d| at the true hit (0 on a miss)
    # hit near the conical point where a spindle/horn torus meets its axis: the parallel
    # curvature radius rho/|n.e_rho| is below min(r1, r2)/10, so the normal is ill-conditioned
    # (undefined at the apex itself)
    singular: bool
    L: float  # size + |d| |t| (t: the hit, or the clipped closest approach for a miss)
    size: float
    margin: float  # min of the three margins below
    tangency_margin: float
    edge_margin: float
    range_margin: float
    roots: list = field(default_factory=list)  # valid roots (in range and segment), t, floats
    all_roots: list = field(default_factory=list)  # un-squared roots of the full torus, t, floats
    _ctx: object = None  # the RayTorus it came from (for distance/normal evaluation)


class RayTorus:
    """One ray against one torus, converted exactly to mpmath."""

    def __init__(self, center, axis, R, r1, r2, origin, direction, t_min=0.0, t_max=math.inf,
                 ref_dir=None, sweep=None):
        with mp.workdps(DPS):
            self.C = _v(center)
            a_raw = _v(axis)
            self.A = _mul(a_raw, 1 / _norm(a_raw))
            self.R, self.r1, self.r2 = mpf(float(R)), mpf(float(r1)), mpf(float(r2))
            self.o, self.d = _v(origin), _v(direction)
            self.t_min = mpf(float(t_min))
            self.t_max = mpf(float(t_max)) if math.isfinite(float(t_max)) else None
            self.size = self.R + max(self.r1, self.r2)
            self.dd = _dot(self.d, self.d)
            self.dn = mp.sqrt(self.dd)
            Q = _sub(self.o, self.C)
            self.Q = Q
            self.tc = -_dot(Q, self.d) / self.dd
            self.sc = self.size / self.dn  # t = tc + tau * sc
            S = self.size
            self.X0 = _mul(_add(Q, _mul(self.d, self.tc)), 1 / S)  # closest approach, in sizes
            self.e = _mul(self.d, 1 / self.dn)
            self.Rn, self.r1n, self.r2n = self.R / S, self.r1 / S, self.r2 / S
            A, X0, e = self.A, self.X0, self.e
            u, v = _dot(A, X0), _dot(A, e)
            a = _dot(e, e) - v * v
            if a < 0:
                a = mpf(0)
            b = 2 * (_dot(X0, e) - u * v)
            c = _dot(X0, X0) - u * u
            if c < 0:
                c = mpf(0)
            k = (self.r1 / self.r2) ** 2
            self.u, self.v, self.a, self.b, self.c, self.k = u, v, a, b, c, k
            self.p = a + k * v * v
            self.q = b + 2 * k * u * v
            self.s = c + k * u * u + self.Rn ** 2 - self.r1n ** 2
            self.segment = sweep is not None and float(sweep) < 2 * math.pi
            if self.segment:
                rd = _v(ref_dir)
                rp = _sub(rd, _mul(A, _dot(rd, A)))
                self.e1 = _mul(rp, 1 / _norm(rp))
                self.e2 = _cross(A, self.e1)
                self.sweep = mpf(float(sweep))
                self.cs, self.ss = mp.cos(self.sweep), mp.sin(self.sweep)

    # --- functions of tau (all in size units) ---------------------------------
    def rho(self, tau):
        r2 = (self.a * tau + self.b) * tau + self.c
        return mp.sqrt(r2) if r2 > 0 else mpf(0)

    def g(self, tau):
        return (self.p * tau + self.q) * tau + self.s - 2 * self.Rn * self.rho(tau)

    def g_scale(self, tau):
        return abs(self.p * tau * tau) + abs(self.q * tau) + abs(self.s) + 2 * self.Rn * self.rho(tau)

    def h(self, tau):
        y = self.u + self.v * tau
        rho = self.rho(tau)
        return mp.sqrt((rho - self.Rn) ** 2 / self.r1n ** 2 + y * y / self.r2n ** 2) - 1

    def t_of(self, tau):
        return self.tc + tau * self.sc

    def tau_of(self, t):
        return (t - self.tc) / self.sc

    def point(self, tau):  # relative to C, in sizes
        return _add(self.X0, _mul(self.e, tau))

    def in_segment(self, tau):
        if not self.segment:
            return True
        X = self.point(tau)
        phi = mp.atan2(_dot(X, self.e2), _dot(X, self.e1))
        if phi < 0:
            phi += 2 * mp.pi
        return phi <= self.sweep

    def edge_distance(self, tau):
        """Distance (sizes) from the point to the nearer cut half-plane."""
        X = self.point(tau)
        x1, x2 = _dot(X, self.e1), _dot(X, self.e2)

        def half_plane(z1, z2):
            return abs(z2) if z1 >= 0 else mp.sqrt(z1 * z1 + z2 * z2)

        return min(half_plane(x1, x2),
                   half_plane(x1 * self.cs + x2 * self.ss, -x1 * self.ss + x2 * self.cs))

    # --- roots -------------------------------------------------------------------
    def quartic(self):
        p, q, s, a, b, c, R2 = self.p, self.q, self.s, self.a, self.b, self.c, self.Rn ** 2
        return [s * s - 4 * R2 * c, 2 * q * s - 4 * R2 * b, q * q + 2 * p * s - 4 * R2 * a,
                2 * p * q, p * p]

    def critical_quartic(self):
        p, q, a, b, c, R2 = self.p, self.q, self.a, self.b, self.c, self.Rn ** 2
        q4 = q * q / 4
        return [q4 * c - R2 * b * b / 4,
                p * q * c + q4 * b - R2 * a * b,
                p * p * c + p * q * b + q4 * a - R2 * a * a,
                p * p * b + p * q * a,
                p * p * a]

    def _polish(self, tau):
        gv = self.g(tau)
        for _ in range(4):
            rho = self.rho(tau)
            if rho == 0:
                break
            dg = 2 * self.p * tau + self.q - self.Rn * (2 * self.a * tau + self.b) / rho
            if dg == 0:
                break
            step = gv / dg
            if abs(step) > mpf("1e-25") * max(1, abs(tau)):
                break  # a refinement, never a jump (e.g. from a ghost root onto a true one)
            nt = tau - step
            ng = self.g(nt)
            if abs(ng) < abs(gv):
                tau, gv = nt, ng
            else:
                break
        return tau, gv

    def torus_roots(self):
        """Sorted real roots (tau) of the un-squared implicit function, full torus."""
        out = []
        zs, res_tol = _polyroots(self.quartic())
        for z in zs:
            z = mpmath.mpc(z)
            if abs(z.imag) > _IM_TOL * max(1, abs(z.real)):
                continue
            tau, gv = self._polish(z.real)
            if abs(gv) <= res_tol * (self.g_scale(tau) + mpf("1e-300")):
                out.append(tau)
        out.sort()
        # On the axis (the poles of a spindle/horn torus) a true root and a ghost root of the
        # squared quartic coincide: that is one crossing, not a tangency.
        merged = []
        for tau in out:
            if merged and abs(tau - merged[-1]) <= mpf("1e-22") and self.rho(tau) <= mpf("1e-15"):
                continue
            merged.append(tau)
        return merged

    def critical_points(self):
        """True critical points (tau) of h along the ray.

        Candidates are the float64 ``numpy.roots`` of the critical quartic
        ``((p tau + q/2) rho)^2 - (R (a tau + b/2))^2 = G(tau) * G~(tau)``; a candidate is a true
        critical point (not a ghost of the squaring) when ``|G| <= |G~|`` with
        ``G = (p tau + q/2) rho - R (a tau + b/2)`` (proportional to dH/dtau).  Positions need
        not be accurate: h is stationary there, so an error dtau changes h by O(dtau^2) (or less
        for the multiple critical points of tangency along a parabolic line).  The axis crossing
        (a kink of rho) is added when the ray meets the axis."""
        out = []
        coeffs = _strip(self.critical_quartic())
        if len(coeffs) >= 2:
            c64 = np.array([float(c) for c in coeffs[::-1]])
            try:
                r0 = np.roots(c64)
            except np.linalg.LinAlgError:
                r0 = np.array([])
            for z in r0:
                if not np.isfinite(z) or abs(z.imag) > 1e-5 * max(1.0, abs(z.real)):
                    continue
                tau = mpf(float(z.real))
                if abs(tau) > _TAU_KEEP:
                    continue
                rho = self.rho(tau)
                t1 = (self.p * tau + self.q / 2) * rho
                t2 = self.Rn * (self.a * tau + self.b / 2)
                # Where t2 vanishes too, G and G~ share the root (a ray parallel to the
                # axis, at y = 0) and their signs are rounding noise: keep it.
                if abs(t1 - t2) <= abs(t1 + t2) or abs(t1 - t2) <= _G_TOL:
                    out.append(tau)
        if self.a > 0:
            tk = -self.b / (2 * self.a)
            if abs(tk) <= _TAU_KEEP and self.rho(tk) <= mpf("1e-20"):
                out.append(tk)
        if self.v != 0:
            ty = -self.u / self.v
            if abs(ty) <= _TAU_KEEP and self.rho(ty) <= mpf("1e-20"):
                out.append(ty)  # a ray along the axis: rho == 0, h stationary at y == 0
        return sorted(out)

    # --- evaluation of a library answer ------------------------------------------
    def normal_at_tau(self, tau):
        X = self.point(tau)
        y = _dot(X, self.A)
        rad = _sub(X, _mul(self.A, y))
        rho = _norm(rad)
        if rho == 0:
            n = _mul(self.A, 1 if y >= 0 else -1)
        else:
            n = _add(_mul(rad, (rho - self.Rn) / (self.r1n ** 2 * rho)), _mul(self.A, y / self.r2n ** 2))
        return _mul(n, 1 / _norm(n))

    def surface_distance(self, t):
        """First-order distance |F|/|grad F| (absolute units) from o + t d (t exact) to the
        full torus surface, evaluated at DPS digits.  Accurate to relative O(dist/min(r1,r2))."""
        with mp.workdps(DPS):
            t = mpf(float(t))
            X = _add(self.Q, _mul(self.d, t))
            y = _dot(X, self.A)
            rad = _sub(X, _mul(self.A, y))
            rho = _norm(rad)
            xr = rho - self.R
            F = xr * xr / self.r1 ** 2 + y * y / self.r2 ** 2 - 1
            gn = 2 * mp.sqrt(xr * xr / self.r1 ** 4 + y * y / self.r2 ** 4)
            if gn == 0:
                return math.inf
            return float(abs(F) / gn)

    def normal_angle(self, n_lib, tau_hit):
        """Angle (radians) between a library normal and the true normal at the true hit."""
        with mp.workdps(DPS):
            nl = _v(n_lib)
            nn = _norm(nl)
            if not (nn > 0) or not all(mp.isfinite(c) for c in nl):
                return math.inf
            nr = self.normal_at_tau(tau_hit)
            return float(mp.atan2(_norm(_cross(nl, nr)), _dot(nl, nr)))

    # --- the reference answer ---------------------------------------------------
    def solve(self) -> RefHit:
        with mp.workdps(DPS):
            roots = self.torus_roots()
            tau_min = self.tau_of(self.t_min)
            tau_max = self.tau_of(self.t_max) if self.t_max is not None else None

            def in_range(tau):
                return tau > tau_min and (tau_max is None or tau <= tau_max)

            in_seg = [self.in_segment(x) for x in roots]
            valid = [x for x, ok in zip(roots, in_seg) if ok and in_range(x)]
            hit = bool(valid)
            tau1 = valid[0] if hit else None
            tau_end = tau1 if hit else tau_max  # None: unbounded

            # tangency margin
            cands = self.critical_points()
            inner = [x for x in roots if x > tau_min and (tau_end is None or x < tau_end)]
            m1 = mp.inf
            for x in cands:
                if not (x > tau_min and (tau_end is None or x < tau_end)):
                    continue
                # between two roots that both precede the first hit: a crossing of the cut-away
                # part of a segment; it cannot change the first hit (edge_margin covers its ends)
                if any(r0 < x < r1_ for r0, r1_ in zip(inner, inner[1:])):
                    continue
                m1 = min(m1, abs(self.h(x)))
            m2 = mp.inf
            if hit:
                i = roots.index(tau1)
                for j in (i - 1, i + 1):
                    if 0 <= j < len(roots):
                        lo, hi = sorted((roots[i], roots[j]))
                        depth = abs(self.h((lo + hi) / 2))
                        for x in cands:
                            if lo < x < hi:
                                depth = max(depth, abs(self.h(x)))
                        m2 = min(m2, depth)
            tang = min(m1, m2) * min(self.r1n, self.r2n) * self.size

            edge = mp.inf
            if self.segment:
                for x in roots:
                    if x > tau_min and (tau_end is None or x <= tau_end):
                        edge = min(edge, self.edge_distance(x) * self.size)
            rng = mp.inf
            for x, ok in zip(roots, in_seg):
                if ok:
                    rng = min(rng, abs(x - tau_min) * self.sc * self.dn)
                    if tau_max is not None:
                        rng = min(rng, abs(x - tau_max) * self.sc * self.dn)

            if hit:
                t_mp = self.t_of(tau1)
                n = self.normal_at_tau(tau1)
                normal = np.array([float(c) for c in n])
                cos_inc = float(abs(_dot(n, self.e)))
                singular = False
                if self.r1 >= self.R:
                    X = self.point(tau1)
                    y = _dot(X, self.A)
                    rad = _sub(X, _mul(self.A, y))
                    rho = _norm(rad)
                    n_rho = abs(_dot(n, rad)) / rho if rho > 0 else mpf(0)
                    singular = bool(rho < n_rho * min(self.r1n, self.r2n) / 10) or rho == 0
                L = self.size + self.dn * abs(t_mp)
            else:
                t_mp = None
                normal = np.zeros(3)
                cos_inc = 0.0
                singular = False
                tcl = self.tc
                if tcl < self.t_min:
                    tcl = self.t_min
                if self.t_max is not None and tcl > self.t_max:
                    tcl = self.t_max
                L = self.size + self.dn * abs(tcl)
            margin = min(tang, edge, rng)
            return RefHit(
                hit=hit,
                t=float(t_mp) if hit else math.inf,
                t_mp=t_mp,
                normal=normal,
                cos_inc=cos_inc,
                singular=singular,
                L=float(L),
                size=float(self.size),
                margin=float(margin),
                tangency_margin=float(tang),
                edge_margin=float(edge),
                range_margin=float(rng),
                roots=[float(self.t_of(x)) for x in valid],
                all_roots=[float(self.t_of(x)) for x in roots],
                _ctx=self,
            )


def first_hit(center, axis, R, r1, r2, origin, direction, t_min=0.0, t_max=math.inf,
              ref_dir=None, sweep=None) -> RefHit:
    """Reference first hit of one ray (floats in, exactly converted) with one torus."""
    return RayTorus(center, axis, R, r1, r2, origin, direction, t_min, t_max, ref_dir, sweep).solve()


# ---------------------------------------------------------------------------------------
# Scoring a library answer against the reference.


def reference_batch(case: dict) -> list[RefHit]:
    """Reference answers for every ray of a case dict (see ``cases.py``); float64 arrays,
    already rounded to the working dtype."""
    n = len(case["R"])
    seg = case.get("sweep") is not None
    out = []
    for i in range(n):
        out.append(first_hit(
            case["center"][i], case["axis"][i], case["R"][i], case["r1"][i], case["r2"][i],
            case["origins"][i], case["directions"][i],
            case.get("t_min", 0.0), case.get("t_max", math.inf),
            case["ref_dir"][i] if seg else None, case["sweep"][i] if seg else None,
        ))
    return out


def score(refs: list[RefHit], t, hit, normal, eps: float, tangency_factor: float = 12.0) -> dict:
    """Compare a library answer (float64 numpy arrays t (N,), hit (N,), normal (N,3)) with the
    reference.  Returns per-ray metric arrays (NaN where not applicable) and counts.

    * ``ambiguous``: reference margin < tangency_factor * eps * L.
    * ``decision_error``: hit flag differs and the ray is not ambiguous.
    * ``wrong_root``: both hit, not ambiguous, and the library ``t`` is nearer another valid
      reference root than the first one, or ``|dt| |d| > 1e-2 L``.
    * ``fwd``: ``|dt| |d| cos(incidence) / L`` (both hit, excluding ambiguous wrong roots).
    * ``dist``: distance of ``o + t d`` (t as returned, exact arithmetic) from the surface / L
      (all rays where both hit).
    * ``nrm``: normal angle error * min(r1, r2) / L (as ``fwd``, but not at ``singular`` hits:
      near the apex of a spindle/horn torus, where the normal is ill-conditioned, and not at
      ambiguous hits, which go to ``nrm_ambiguous``). Within ``12 eps L`` of tangency the
      root's position along the ray is conditioned like ``1 / cos(incidence)``, so a rounding
      of ``eps`` in evaluating the surface moves the hit along the surface by ``eps L / cos``
      and turns the normal by that over the tube radius: no backward-stable method does better
      there, just as the decision itself is undecidable there.
    """
    n = len(refs)
    t = np.asarray(t, dtype=np.float64)
    hit = np.asarray(hit, dtype=bool)
    normal = np.asarray(normal, dtype=np.float64)
    ambiguous = np.zeros(n, bool)
    decision_error = np.zeros(n, bool)
    wrong_root = np.zeros(n, bool)
    fwd = np.full(n, np.nan)
    dist = np.full(n, np.nan)
    nrm = np.full(n, np.nan)
    nrm_ambiguous = np.full(n, np.nan)
    ref_hit = np.array([r.hit for r in refs], bool)
    singular = np.array([r.singular for r in refs], bool)
    margin_rel = np.array([r.margin / r.L for r in refs])
    for i, r in enumerate(refs):
        ctx = r._ctx
        amb = r.margin < tangency_factor * eps * r.L
        ambiguous[i] = amb
        lib_hit = bool(hit[i]) and np.isfinite(t[i])
        if lib_hit != r.hit and not amb:  # a 'hit' with a non-finite t counts as a miss
            decision_error[i] = True
        if not (r.hit and lib_hit):
            continue
        with mp.workdps(DPS):
            tl = mpf(float(t[i]))
            dt = abs(tl - r.t_mp)
            near = min(range(len(r.roots)), key=lambda j: abs(tl - mpf(r.roots[j])))
            wrong = (near != 0 and r.roots[near] != r.roots[0]) or \
                float(dt * ctx.dn) > 1e-2 * r.L
            if wrong and not amb:
                wrong_root[i] = True
            dist[i] = ctx.surface_distance(t[i]) / r.L
            if wrong and amb:
                continue
            fwd[i] = float(dt * ctx.dn) * r.cos_inc / r.L
            if r.singular:
                continue
            ang = ctx.normal_angle(normal[i], ctx.tau_of(r.t_mp))
            (nrm_ambiguous if amb else nrm)[i] = ang * float(min(ctx.r1, ctx.r2)) / r.L
    return dict(
        n=n, n_ref_hit=int(ref_hit.sum()), n_lib_hit=int(hit.sum()),
        ambiguous=ambiguous, decision_error=decision_error, wrong_root=wrong_root,
        fwd=fwd, dist=dist, nrm=nrm, nrm_ambiguous=nrm_ambiguous, margin_rel=margin_rel,
        ref_hit=ref_hit, singular=singular,
    )


def _pct(x, q):
    x = x[~np.isnan(x)]
    x = np.minimum(x, 1e300)  # keep percentiles of infinite errors finite and huge
    if x.size == 0:
        return float("nan")
    return float(np.percentile(x, q)) if q < 100 else float(np.max(x))


def summarize(sc: dict) -> dict:
    """Scalar summary of :func:`score` output."""
    return dict(
        n=sc["n"], ref_hits=sc["n_ref_hit"], lib_hits=sc["n_lib_hit"],
        ambiguous=int(sc["ambiguous"].sum()),
        singular=int(sc["singular"].sum()),
        decision_errors=int(sc["decision_error"].sum()),
        wrong_roots=int(sc["wrong_root"].sum()),
        fwd_p99=_pct(sc["fwd"], 99), fwd_max=_pct(sc["fwd"], 100),
        dist_p99=_pct(sc["dist"], 99), dist_max=_pct(sc["dist"], 100),
        nrm_p99=_pct(sc["nrm"], 99), nrm_max=_pct(sc["nrm"], 100),
        nrm_ambiguous_max=_pct(sc["nrm_ambiguous"], 100),
    )
