"""Self-checks of the mpmath reference (tests/reference.py); torusfit is not used here."""

from __future__ import annotations

import math

import numpy as np
import pytest
from mpmath import mp, mpf

import cases
import reference
from reference import first_hit

Z = [0.0, 0.0, 1.0]
O3 = [0.0, 0.0, 0.0]


def test_ray_along_x_axis():
    R, r, D = 2.0, 0.5, 10.0
    h = first_hit(O3, Z, R, r, r, [D, 0, 0], [-1, 0, 0])
    assert h.hit and h.t == D - (R + r)
    assert h.all_roots == pytest.approx([D - R - r, D - R + r, D + R - r, D + R + r], abs=1e-14)
    np.testing.assert_allclose(h.normal, [1, 0, 0], atol=1e-15)
    assert h.cos_inc == pytest.approx(1.0)
    assert h.L == pytest.approx(R + r + h.t)


def test_unnormalised_direction_and_offset_centre():
    C = np.array([1.0, -2.0, 3.0])
    R, r1, r2 = 3.0, 0.5, 1.25
    D = 10.0
    h = first_hit(C, [0, 0, 2.0], R, r1, r2, C + [R, 0, D], [0, 0, -3.0])
    assert h.hit and h.t == pytest.approx((D - r2) / 3, rel=1e-15)
    np.testing.assert_allclose(h.normal, [0, 0, 1], atol=1e-15)


def test_miss_along_axis_of_ring_torus():
    R, r = 2.0, 0.5
    h = first_hit(O3, Z, R, r, r, [0, 0, 10.0], [0, 0, -1])
    assert not h.hit and h.all_roots == []
    # closest approach to the surface: the inner equator, at distance R - r
    assert h.tangency_margin == pytest.approx(R - r, rel=1e-12)


def test_spindle_along_axis_hits_the_pole():
    R, r1, r2, D = 1.0, 2.0, 1.5, 10.0
    h = first_hit(O3, Z, R, r1, r2, [0, 0, D], [0, 0, -1])
    assert h.hit and h.t == pytest.approx(D - r2 * math.sqrt(1 - R**2 / r1**2), rel=1e-15)
    assert len(h.all_roots) == 2  # the coincident ghost roots at the poles are merged


def test_spindle_ghost_roots_rejected():
    R, r1, r2, D = 1.0, 2.0, 1.5, 10.0
    h = first_hit(O3, Z, R, r1, r2, [D, 0, 0], [-1, 0, 0])
    # the squared quartic also has roots at |x| = r1 - R (the inner "lemon"): not surface
    assert h.hit and h.t == D - (R + r1)
    assert h.all_roots == pytest.approx([D - R - r1, D + R + r1], abs=1e-14)


def test_horn_torus():
    R = r = 1.0
    h = first_hit(O3, Z, R, r, r, [5.0, 0, 0.5], [-1, 0, 0])
    # at height 0.5 the section is rho = 1 +- sqrt(0.75)
    assert h.hit and h.t == pytest.approx(5.0 - (1 + math.sqrt(0.75)), rel=1e-15)


def test_segments():
    R, r, D = 2.0, 0.5, 10.0
    yq = math.sqrt((R + r) ** 2 - R**2)
    h = first_hit(O3, Z, R, r, r, [R, D, 0], [0, -1, 0], ref_dir=[1, 0, 0], sweep=math.pi / 2)
    assert h.hit and h.t == pytest.approx(D - yq, rel=1e-15)
    assert h.edge_margin == pytest.approx(yq)  # distance of (R, yq) from the half-plane y=0, x>0
    h = first_hit(O3, Z, R, r, r, [R, D, 0], [0, -1, 0], ref_dir=[0, 5.0, 1.0], sweep=math.pi / 2)
    assert not h.hit and len(h.all_roots) == 2
    # the second root (R, -yq) is at angle 270 deg from +x: inside [0, 3pi/2 + 0.1]
    h = first_hit(O3, Z, R, r, r, [R, D, 0], [0, -1, 0], ref_dir=[1, 0, 0], sweep=1.5 * math.pi + 0.1)
    assert h.hit and h.t == pytest.approx(D - yq)
    # (R, -yq) is atan(R / yq) = 53.1 deg counter-clockwise from -y
    h = first_hit(O3, Z, R, r, r, [R, D, 0], [0, -1, 0], ref_dir=[0, -1, 0], sweep=0.9)
    assert not h.hit
    h = first_hit(O3, Z, R, r, r, [R, D, 0], [0, -1, 0], ref_dir=[0, -1, 0], sweep=1.0)
    assert h.hit and h.t == pytest.approx(D + yq)
    # right-hand rule: with the axis flipped, the angles run the other way
    h = first_hit(O3, [0, 0, -1], R, r, r, [R, D, 0], [0, -1, 0], ref_dir=[0, -1, 0], sweep=1.0)
    assert not h.hit


@pytest.mark.parametrize("delta", [1e-3, 1e-6, 1e-9])
@pytest.mark.parametrize("side", [1, -1])
def test_tangency_margin_top(delta, side):
    R, r, D = 2.0, 0.5, 10.0
    h = first_hit(O3, Z, R, r, r, [R, D, r + side * delta], [0, -1, 0])
    assert h.hit == (side < 0)
    assert h.tangency_margin == pytest.approx(delta, rel=1e-6)


@pytest.mark.parametrize("delta", [1e-4, 1e-8])
@pytest.mark.parametrize("side", [1, -1])
def test_tangency_margin_outer_equator(delta, side):
    R, r1, r2 = 2.0, 0.5, 0.8
    h = first_hit(O3, Z, R, r1, r2, [R + r1 + side * delta, 0, 10.0], [0, 0, -1])
    assert h.hit == (side < 0)
    assert h.tangency_margin == pytest.approx(delta, rel=1e-6)


@pytest.mark.parametrize("delta", [1e-5, 1e-8])
@pytest.mark.parametrize("side", [1, -1])
@pytest.mark.parametrize("equator", ["outer", "inner"])
def test_tangency_margin_of_rays_parallel_to_a_tilted_axis(delta, side, equator):
    # Rays parallel to axes that are not coordinate axes: at 50 digits the
    # direction's radial part is rounding noise (~1e-51), not zero, and G and
    # G~ then share the critical point at y = 0 with signs of that noise. (A
    # fresh-seed sweep counted such a float32 near miss, 4e-9 L outside the
    # outer equator, as a wrong decision: its margin had come out infinite.)
    R, r1, r2 = 2.44666004, 0.18666361, 0.22000608  # r1 < r2: the margin is the radial gap
    rng = np.random.default_rng(3)
    for _ in range(8):
        C = rng.uniform(-10, 10, 3)
        A = rng.normal(size=3)
        A /= np.linalg.norm(A)
        w = np.cross(A, rng.normal(size=3))
        w /= np.linalg.norm(w)
        rho = R + r1 + side * delta if equator == "outer" else R - r1 - side * delta
        h = first_hit(C, A, R, r1, r2, C + rho * w - 12.0 * A, A)
        assert h.hit == (side < 0)
        # a near miss: the graze at y = 0; a hit through the equator's lip:
        # the depth between its two roots
        assert h.tangency_margin == pytest.approx(delta, rel=1e-6), (C, A)


def test_margin_of_the_sweeps_parallel_near_miss():
    # The fresh-seed sweep's ray (bench_accuracy --n 2000 --seed 2512250,
    # parallel_axis, float32 inputs): exactly parallel to the axis, 5.6e-8
    # outside the outer equator. Its margin must be that gap (it had come out
    # infinite, so a float32 hit there counted as a wrong decision).
    C = np.float32([-2.1976735591888428, -2.771527051925659, 8.9075927734375])
    A = np.float32([0.9035996198654175, -0.40880098938941956, -0.12802140414714813])
    R, r1, r2 = np.float32([2.446660041809082, 0.18666361272335052, 0.2200060784816742])
    o = np.float32([-12.07107925415039, 2.7528111934661865, 12.833791732788086])
    h = first_hit(C, A, R, r1, r2, o, A)
    with mp.workdps(50):
        a = [mpf(float(x)) for x in A]
        q = [mpf(float(x)) - mpf(float(c)) for x, c in zip(o, C)]
        n = mp.sqrt(sum(x * x for x in a))
        y = sum(x * z for x, z in zip(q, a)) / n
        rho = mp.sqrt(sum(x * x for x in q) - y * y)
        gap = float(rho - mpf(float(R)) - mpf(float(r1)))
    assert not h.hit and 5e-8 < gap < 6e-8
    assert h.tangency_margin == pytest.approx(gap, rel=1e-6)


def test_t_range():
    R, r, D = 2.0, 0.5, 10.0
    h = first_hit(O3, Z, R, r, r, [D, 0, 0], [-1, 0, 0], t_min=8.0)
    assert h.hit and h.t == D - R + r
    h = first_hit(O3, Z, R, r, r, [D, 0, 0], [-1, 0, 0], t_min=8.0, t_max=8.4)
    assert not h.hit and h.range_margin == pytest.approx(0.1)


def test_surface_distance():
    R, r1, r2 = 2.0, 0.5, 0.8
    rt = reference.RayTorus(O3, Z, R, r1, r2, [10.0, 0, 0], [-1, 0, 0])
    for dx in (1e-3, -1e-7, 1e-12):
        assert rt.surface_distance(10.0 - R - r1 - dx) == pytest.approx(abs(dx), rel=1e-2)
    rt = reference.RayTorus(O3, Z, R, r1, r2, [R, 0, 10.0], [0, 0, -1])
    assert rt.surface_distance(10.0 - r2 + 1e-9) == pytest.approx(1e-9, rel=1e-6)


def _brute_force(rt: reference.RayTorus, n=40001):
    """Roots and the sampled h along tau in [-1.2, 1.2], in float64 (no root solver)."""
    f = {k: float(getattr(rt, k)) for k in ("a", "b", "c", "u", "v", "Rn", "r1n", "r2n")}
    tau = np.linspace(-1.2, 1.2, n)
    rho = np.sqrt(np.maximum((f["a"] * tau + f["b"]) * tau + f["c"], 0))
    y = f["u"] + f["v"] * tau
    h = np.sqrt((rho - f["Rn"]) ** 2 / f["r1n"] ** 2 + y**2 / f["r2n"] ** 2) - 1
    return tau, h


@pytest.mark.parametrize("category", ["camera", "near_tangent", "inside_tube", "spindle_horn",
                                      "elliptical", "parallel_axis", "segments"])
def test_reference_against_sampling(category):
    """Roots = sign changes of the sampled h; tangency margin = sampled minimum of |h|."""
    case = cases.round_case(cases.generate(category, 16, seed=7), np.float64)
    seg = case["sweep"] is not None
    for i in range(16):
        rt = reference.RayTorus(
            case["center"][i], case["axis"][i], case["R"][i], case["r1"][i], case["r2"][i],
            case["origins"][i], case["directions"][i], 0.0, math.inf,
            case["ref_dir"][i] if seg else None, case["sweep"][i] if seg else None)
        ref = rt.solve()
        tau, h = _brute_force(rt)
        dtau = tau[1] - tau[0]
        with mp.workdps(reference.DPS):
            roots = [float(rt.tau_of(mpf(t))) for t in ref.all_roots]
            tau_min = float(rt.tau_of(rt.t_min))
        sgn = np.sign(h)
        ch = tau[:-1][sgn[:-1] * sgn[1:] < 0] + dtau / 2
        if ref.tangency_margin > 1e-4 * ref.size and ref.margin > 1e-4 * ref.size:
            # well separated: every root is seen by the grid, and only those
            assert len(ch) == len(roots), (i, ch, roots)
            np.testing.assert_allclose(ch, roots, atol=dtau)
        # the sampled minimum of |h| between tau_min and the first root
        # (only on full tori; segments skip cut-away crossings in the margin)
        if not seg:
            end = float(rt.tau_of(mpf(ref.t))) if ref.hit else 1.2
            sel = (tau > tau_min + 2 * dtau) & (tau < end - 2 * dtau)
            if sel.sum() > 3:
                hs = np.abs(h[sel])
                loc = (hs[1:-1] <= hs[:-2]) & (hs[1:-1] <= hs[2:])
                if loc.any():
                    m_grid = hs[1:-1][loc].min() * min(case["r1"][i], case["r2"][i])
                    # reference (exact local minima) <= grid value, and close to it
                    assert ref.tangency_margin <= m_grid * (1 + 1e-9) + 1e-15 * ref.size, i
                    if ref.tangency_margin == ref.tangency_margin and not ref.hit:
                        assert m_grid - ref.tangency_margin <= 1e-5 * ref.size, i


def test_reference_speed():
    import time

    case = cases.round_case(cases.generate("camera", 40, seed=3), np.float32)
    t0 = time.perf_counter()
    reference.reference_batch(case)
    assert (time.perf_counter() - t0) / 40 < 0.05  # a few ms per ray; generous for busy CPUs
