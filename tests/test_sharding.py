"""Rays split over several devices give the single-device results.

The host CPU is split into two devices with ``torusfit.use_cpu_devices(2)``,
which must run before JAX starts, so the checks run in a fresh interpreter
and report back as JSON.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest

# One worker runs the module, so the two-device script runs once
# (pyproject's --dist loadgroup).
pytestmark = pytest.mark.xdist_group("two-devices")

# The fit both processes run: the 80x60 scan of tests/test_fit.py (made here,
# so that both fit the same float32 values), from a given start (the automatic
# start does not split the rays). The one-device fit runs in the test process,
# where it loads that module's core from the session's program store (the
# same 3,072-ray program) instead of compiling it once more.
def _fit_inputs():
    import data_synth

    scan = data_synth.synth("random", seed=0)  # 2,798 returns
    o, d = scan.rays()
    tr = scan.truth
    start = [np.asarray(tr.center) + 0.01, np.asarray(tr.axis) + [0.02, 0, 0],
             1.03 * float(tr.R), 0.97 * float(tr.r1), 0.97 * float(tr.r2)]
    return {"o": o, "d": d, "depth": scan.depth, **{f"start{i}": x for i, x in enumerate(start)}}


def _fit(inputs, **kwargs):
    import torusfit

    x = {k: np.asarray(v, np.float32) for k, v in inputs.items()}
    start = torusfit.Torus(*(x[f"start{i}"] for i in range(5)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", torusfit.FitWarning)
        return torusfit.fit(x["o"], x["d"], x["depth"], init=start, **kwargs)


# (The script imports this module for _fit: it imports neither JAX nor
# torusfit at import, so the devices are still to be set.)
SCRIPT = textwrap.dedent(
    """
    import json, sys
    sys.path.insert(0, sys.argv[2])
    from test_sharding import _fit
    import jax, jax.numpy as jnp, numpy as np
    import data_synth, torusfit

    torusfit.use_cpu_devices(2)
    out = {"devices": len(jax.devices())}
    out["same_again"] = torusfit.use_cpu_devices(2)
    try:
        torusfit.use_cpu_devices(3)
        out["late_change"] = "no error"
    except RuntimeError as err:
        out["late_change"] = str(err)
    one = jax.devices()[:1]
    rng = np.random.default_rng(0)
    tor = torusfit.Torus.circular([0.1, 0.2, 0.3], [0.2, 0.3, 1.0], 1.0, 0.3)
    seg = torusfit.Torus(tor.center, tor.axis, 1.0, 0.3, 0.45, ref_dir=[1.0, 0.0, -0.2], sweep=1.5)
    n = 40_001  # odd: the last device's slice is padded
    o = (rng.normal(size=(n, 3)) * 0.2 + [0, 0, 3]).astype(np.float32)
    d = (rng.normal(size=(n, 3)) * 0.3 + [0, 0, -1]).astype(np.float32)

    # raycast splits each chunk over the devices by default.
    a = torusfit.raycast(seg, o, d, chunk=4097)
    b = torusfit.raycast(seg, o, d, chunk=4097, devices=one)
    out["raycast_equal"] = all(bool(np.array_equal(a[k], b[k])) for k in a)
    out["raycast_hits"] = int(a["hit"].sum())

    # intersect on concrete rays is split too; jit traces the one-device kernel.
    # (A segment here; the full torus below, in tiles.)
    for name, torus in (("segment", seg),):
        h = torusfit.intersect(torus, o.reshape(1, n, 3), d)
        r = jax.jit(torusfit.intersect)(torus, o, d)
        out[name] = {
            "shape": list(h.t.shape),
            "t_equal": bool(np.array_equal(np.asarray(h.t)[0], np.asarray(r.t))),
            "hit_equal": bool(np.array_equal(np.asarray(h.hit)[0], np.asarray(r.hit))),
            "normal_diff": float(np.abs(np.asarray(h.normal)[0] - np.asarray(r.normal)).max()),
        }

    # Above two tiles a device's slice runs the loop over tiles inside shard_map.
    from torusfit._intersect import _TILE
    m = 4 * _TILE + 6
    ob = (rng.normal(size=(m, 3)) * 0.2 + [0, 0, 3]).astype(np.float32)
    db = (rng.normal(size=(m, 3)) * 0.3 + [0, 0, -1]).astype(np.float32)
    hb, rb = torusfit.intersect(tor, ob, db), jax.jit(torusfit.intersect)(tor, ob, db)
    hit = np.asarray(rb.hit)
    out["tiled_hit_equal"] = bool(np.array_equal(np.asarray(hb.hit), hit))
    # Max differences in units of float32's eps times the problem size 1 + r + |d| t.
    L = 1.3 + np.linalg.norm(db, axis=-1) * np.where(hit, np.asarray(rb.t), 0)
    out["tiled_diff"] = {
        k: float((np.abs(np.asarray(getattr(hb, k), np.float64) - np.asarray(getattr(rb, k)))
                  .reshape(m, -1).max(-1)[hit] / (L[hit] if k != "normal" else 1)).max() / np.finfo(np.float32).eps)
        for k in ("t", "point", "normal")
    }
    out["tiled_hits"] = int(np.asarray(hb.hit).sum())

    # fit: the least-squares stages see the rays split over the mesh (the
    # one-device fit it must equal runs in the test process: see _fit).
    with np.load(sys.argv[1]) as z:
        f2 = _fit(dict(z))
    out["fit"] = {
        "converged": bool(f2.converged),
        "torus": [np.ravel(x).tolist() for x in jax.tree.leaves(f2.torus)],
        "stderr": np.asarray(f2.stderr).tolist(),
        "inliers": np.asarray(f2.inliers).tolist(),
    }
    print("RESULT", json.dumps(out))
    """
)


@pytest.fixture(scope="module")
def two_devices(tmp_path_factory):
    inputs = _fit_inputs()
    path = tmp_path_factory.mktemp("two-devices") / "fit_inputs.npz"
    np.savez(path, **inputs)
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(path), os.path.dirname(__file__)],
                          capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")][-1]
    return {**json.loads(line[len("RESULT "):]), "fit_inputs": inputs}


def test_tiled_slices_inside_shard_map_equal_one_device(two_devices):
    assert two_devices["tiled_hit_equal"]
    # XLA compiles the partitioned program on its own, so roundings may differ
    # by an ulp or two of the problem size; the normal turns by that over the
    # tube's radius 0.3 (about 4 / 0.3 times more).
    diff = two_devices["tiled_diff"]
    assert diff["t"] <= 8 and diff["point"] <= 8 and diff["normal"] <= 8 * 4 / 0.3, diff
    assert two_devices["tiled_hits"] > 1000


def test_two_host_devices(two_devices):
    assert two_devices["devices"] == 2
    assert two_devices["same_again"] == 2
    # Too late to change: JAX has started; the error says what to do instead.
    assert "before any JAX computation" in two_devices["late_change"]


def test_raycast_split_equals_one_device(two_devices):
    assert two_devices["raycast_equal"]
    assert two_devices["raycast_hits"] > 1000  # the rays do hit: the comparison means something


def test_intersect_split_equals_one_device(two_devices):
    r = two_devices["segment"]
    assert r["shape"] == [1, 40_001]
    assert r["t_equal"] and r["hit_equal"]
    # The two programs fuse differently: normals agree to float32 rounding.
    assert r["normal_diff"] <= 2e-6


def test_fit_split_equals_one_device(two_devices):
    import jax

    inputs = two_devices["fit_inputs"]
    one = _fit(inputs, devices=jax.devices()[:1])
    assert one.torus.R.dtype == np.float32
    r = two_devices["fit"]
    assert r["converged"] and bool(one.converged)
    # Only the order of floating-point sums differs (float32).
    v2 = np.concatenate(r["torus"])
    v1 = np.concatenate([np.ravel(x) for x in jax.tree.leaves(one.torus)])
    assert np.abs(v2 - v1).max() <= 1e-4 * float(one.torus.R + one.torus.r1), v2 - v1
    np.testing.assert_allclose(r["stderr"], np.asarray(one.stderr), rtol=1e-2)
    inliers = np.asarray(r["inliers"])
    assert inliers.shape == inputs["depth"].shape
    assert np.mean(inliers == np.asarray(one.inliers)) >= 0.999


@pytest.mark.parametrize("n", [0, -1, 1.5])
def test_use_cpu_devices_rejects_bad_counts(n):
    import torusfit

    with pytest.raises(ValueError, match="positive int"):
        torusfit.use_cpu_devices(n)
