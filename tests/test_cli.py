"""The ``torusfit`` command, run as users run it: ``python -m torusfit ...`` in a subprocess.

Every subprocess uses the test session's compilation cache and program store
(conftest), so the fit compiles once for the module, and the README's command
block (tests/test_readme.py, run after this module on the same worker) loads
those programs: the scans are the README's, 160 x 120 pipe elbows from
``torusfit synth``, fitted with its options. The tolerances check the wiring,
not the accuracy (``test_fit.py`` does that).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import torusfit
from torusfit import Torus
from torusfit import cli
from torusfit.io import load_fit, load_fit_record, load_scan, save_fit, save_scan

from test_readme import fenced_blocks as readme_blocks

# One worker runs the module (and the README's command block), so its
# fixtures' subprocess fits run once and the later ones load their programs
# (pyproject's --dist loadgroup).
pytestmark = pytest.mark.xdist_group("cli")


def _env(cache: Path | None = None) -> dict:
    """The session's environment (its caches, from conftest), or with the
    command's cache in ``cache``; float32, as users get it."""
    env = dict(os.environ)
    if cache is not None:
        env["TORUSFIT_CACHE_DIR"] = str(cache)
    env.pop("JAX_ENABLE_X64", None)
    return env


def run(*args, env, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "torusfit", *map(str, args)],
        env=env, cwd=cwd, capture_output=True, text=True, timeout=600,
    )


def error_lines(stderr: str) -> list[str]:
    return [ln for ln in stderr.replace("\r", "\n").splitlines() if ln.startswith("torusfit: error")]


@pytest.fixture(scope="module")
def env():
    return _env()


@pytest.fixture(scope="module")
def scans(tmp_path_factory, env):
    """Three synthetic scans (seeds 0, 1, 2), written by ``torusfit synth``."""
    out = tmp_path_factory.mktemp("scans")
    proc = run("synth", "--preset", "pipe-elbow", "--n", 3, "--out", out, env=env)
    assert proc.returncode == 0, proc.stderr
    paths = [out / f"pipe_elbow_s{seed}.npz" for seed in range(3)]
    for p in paths:
        assert str(p) in proc.stdout
    return paths


@pytest.fixture(scope="module")
def batch(tmp_path_factory, env, scans):
    """``torusfit fit`` on seed 0, three bad files and seed 2, with meshes."""
    work = tmp_path_factory.mktemp("fit")
    corrupt = work / "corrupt.npz"
    corrupt.write_bytes(scans[0].read_bytes()[:2000])  # a truncated zip
    sparse = work / "sparse.npz"  # a valid file with too few returns to fit
    scan = load_scan(scans[0])
    depth = np.full_like(scan.depth, np.nan)
    depth[30, :20] = 1.0
    save_scan(sparse, dataclasses.replace(scan, depth=depth, label=None))
    bad = [corrupt, work / "missing.npz", sparse]
    out, meshes = work / "results.jsonl", work / "meshes"
    proc = run("fit", scans[0], *bad, scans[2], "--model", "circular", "--loss", "huber",
               "--out", out, "--mesh", meshes, env=env)
    return dict(proc=proc, out=out, meshes=meshes, bad=bad, fitted=[scans[0], scans[2]])


def test_synth_writes_seeded_scans(scans):
    loaded = [load_scan(p) for p in scans]
    for scan, seed in zip(loaded, range(3)):
        assert scan.depth.shape == (120, 160)
        assert scan.seed == seed and scan.truth is not None
        assert np.isfinite(scan.depth).sum() > 100
    assert not np.allclose(np.asarray(loaded[0].truth.center), np.asarray(loaded[1].truth.center))


def _torus_errors(fitted: Torus, truth: Torus) -> dict:
    size = float(truth.R + truth.r1)
    cos = abs(float(np.dot(np.asarray(fitted.axis), np.asarray(truth.axis))))
    return dict(
        center=float(np.linalg.norm(np.asarray(fitted.center) - np.asarray(truth.center))) / size,
        axis_deg=math.degrees(math.acos(min(1.0, cos))),
        R=abs(float(fitted.R) / float(truth.R) - 1),
        r1=abs(float(fitted.r1) / float(truth.r1) - 1),
    )


def test_fit_writes_one_record_per_scan_close_to_truth(batch):
    proc = batch["proc"]
    assert proc.returncode == 1, proc.stderr  # the bad files
    lines = batch["out"].read_text().splitlines()
    assert len(lines) == 2
    for index, (line, scan_path) in enumerate(zip(lines, batch["fitted"])):
        record = json.loads(line)
        assert record["file"] == str(scan_path.resolve())
        status = record["status"]
        # Converged, or flagged as ambiguous (on a short arc of an elbow
        # segment a refit from R x 1.25 can find another minimum about as
        # good, a few standard errors away); either way the fit is close to
        # the truth (below).
        assert status["converged"] or "another minimum" in status["message"], status["message"]
        assert status["converged"] is (status["message"] == "solver converged"), status["message"]
        assert isinstance(status["message"], str)
        assert status["iterations"] > 0 and status["seconds"] > 0
        assert 0 < status["rms"] < 0.01  # metres; the noise is about a millimetre
        assert status["model"] == "circular" and status["loss"] == "huber"
        se = record["stderr"]
        assert len(se["center"]) == 3 and len(se["axis"]) == 2
        assert all(0 < v < 0.05 for v in se["center"] + se["axis"] + [se["R"], se["r1"]])
        # the line reads back through torusfit.io (what `torusfit raycast --torus` uses)
        fitted = load_fit(batch["out"], index=index)
        assert load_fit_record(batch["out"], index=index)["status"] == status
        e = _torus_errors(fitted, load_scan(scan_path).truth)
        assert e["center"] < 0.15 and e["axis_deg"] < 10 and e["R"] < 0.15 and e["r1"] < 0.2, e


def test_fit_writes_meshes(batch):
    import trimesh

    for index, scan_path in enumerate(batch["fitted"]):
        mesh = trimesh.load(batch["meshes"] / f"{scan_path.stem}.ply", process=False)
        t = load_fit(batch["out"], index=index)
        assert mesh.is_watertight
        # the mesh is the fitted torus: its volume is 2 pi^2 R r^2
        assert mesh.volume == pytest.approx(2 * math.pi**2 * float(t.R) * float(t.r1) ** 2,
                                            rel=0.01)
        assert json.loads(batch["out"].read_text().splitlines()[index])["mesh"].endswith(
            f"{scan_path.stem}.ply")


def test_bad_files_give_one_error_line_each_and_the_rest_go_on(batch):
    stderr = batch["proc"].stderr
    errors = error_lines(stderr)
    assert len(errors) == 3, stderr
    for line, path, why in zip(errors, batch["bad"], ["not a readable", "no such", "only 20 valid"]):
        assert line.startswith(f"torusfit: error: {path}: ") and why in line, line
    assert "Traceback" not in stderr and "FitWarning" not in stderr


def _has_report() -> bool:
    try:
        import matplotlib  # noqa: F401
        import torusfit.report  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.fixture(scope="module")
def resumed(tmp_path_factory, batch, scans, env):
    """``torusfit fit --resume`` over the batch's results (with a torn last line added) and
    all three scans, under other spellings of their paths; with ``--report`` where
    ``torusfit.report`` exists (one subprocess for both: each costs a fit's tracing)."""
    work = tmp_path_factory.mktemp("resume")
    out = work / "results.jsonl"
    shutil.copy(batch["out"], out)
    done = out.read_text()
    with out.open("a") as f:
        f.write('{"file": "/torn/by/an/interrupt')  # a write cut short: no newline
    cwd = scans[0].parent
    args = [scans[0].name, Path("..") / cwd.name / scans[2].name, scans[1]]
    report = ["--report", work / "reports"] if _has_report() else []
    # (the batch's options, as a resumed batch has: the programs are the batch's)
    proc = run("fit", *args, "--model", "circular", "--loss", "huber", "--out", out, "--resume", *report,
               env=env, cwd=cwd)
    return dict(proc=proc, out=out, done=done, reports=work / "reports")


def test_resume_skips_done_scans(resumed, scans):
    proc, out = resumed["proc"], resumed["out"]
    assert proc.returncode == 0, proc.stderr
    assert "2 of 3 scans already" in proc.stderr
    lines = out.read_text().splitlines()
    # the two done scans untouched (not fitted again), then seed 1; the torn line dropped
    assert len(lines) == 3
    assert out.read_text().startswith(resumed["done"])
    new = json.loads(lines[2])
    assert new["file"] == str(scans[1].resolve())
    # whatever the outcome, it is a record, not a warning
    assert isinstance(new["status"]["converged"], bool)
    assert "FitWarning" not in proc.stderr and "Traceback" not in proc.stderr


def test_fit_report(resumed, scans):
    if not _has_report():
        pytest.skip("torusfit.report (or matplotlib) is not importable yet")
    assert resumed["proc"].returncode == 0, resumed["proc"].stderr
    png = resumed["reports"] / f"{scans[1].stem}.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads(resumed["out"].read_text().splitlines()[2])["report"] == str(png)
    assert [p.name for p in resumed["reports"].iterdir()] == [png.name]  # only the new scan


# ---------------------------------------------------------------------------- raycast

TORUS = Torus([0.1, -0.2, 0.3], [0.2, 0.3, 0.9], 1.0, 0.35, 0.35)


def _rays(n: int, seed: int = 0):
    """Rays from a sphere of radius 4 about the torus towards points near it: hits and misses."""
    rng = np.random.default_rng(seed)
    o = rng.normal(size=(n, 3))
    o = 4 * o / np.linalg.norm(o, axis=1, keepdims=True) + np.asarray(TORUS.center)
    target = rng.uniform(-1.6, 1.6, size=(n, 3)) * [1, 1, 0.4] + np.asarray(TORUS.center)
    return o, target - o


def test_raycast_matches_intersect_and_fills_the_commands_cache(tmp_path):
    n = 3000
    o, d = _rays(n)
    np.save(tmp_path / "rays.npy", np.stack([o, d], axis=1))  # (N, 2, 3)
    save_fit(tmp_path / "fit.json", TORUS)
    out = tmp_path / "hits.npz"
    proc = run("raycast", "--torus", tmp_path / "fit.json", "--rays", tmp_path / "rays.npy",
               "--out", out, "--chunk", 1024, env=_env(tmp_path / "cache"))  # 2 chunks, a padded tail
    assert proc.returncode == 0, proc.stderr
    # The command keeps JAX's compilation cache there (a later process loads
    # the kernel's compiled code: the raycast chunk's and its stages').
    assert any((tmp_path / "cache").glob("jit__chunk_body-*-cache")), list((tmp_path / "cache").iterdir())
    with np.load(out, allow_pickle=False) as z:
        got = {k: z[k] for k in z.files}
    assert sorted(got) == ["hit", "normal", "point", "t"]
    assert got["t"].shape == (n,) and got["point"].shape == got["normal"].shape == (n, 3)
    ref = torusfit.intersect(TORUS, o, d)  # float64 here; the command runs in float32
    ref = {k: np.asarray(getattr(ref, k)) for k in got}
    assert 0.2 < ref["hit"].mean() < 0.8
    # a float32 ray may graze differently from a float64 one, but hardly ever
    assert np.mean(got["hit"] != ref["hit"]) < 0.003
    both = got["hit"] & ref["hit"]
    np.testing.assert_allclose(got["t"][both], ref["t"][both], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(got["point"][both], ref["point"][both], atol=2e-4)
    np.testing.assert_allclose(got["normal"][both], ref["normal"][both], atol=2e-3)
    assert not (tmp_path / "hits.npz.part").exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # temp files


def test_load_rays_maps_npy_and_npz(tmp_path):
    o, d = _rays(100, seed=1)
    np.save(tmp_path / "r6.npy", np.concatenate([o, d], axis=1).astype(np.float32))
    np.savez(tmp_path / "r.npz", origins=o, directions=d)
    np.savez_compressed(tmp_path / "rz.npz", origins=o, directions=d)
    for name, mapped in (("r6.npy", True), ("r.npz", True), ("rz.npz", False)):
        lo, ld = cli.load_rays(tmp_path / name)
        atol = 1e-6 if name.endswith(".npy") else 0
        np.testing.assert_allclose(lo, o, atol=atol)
        np.testing.assert_allclose(ld, d, atol=atol)
        is_mapped = isinstance(lo, np.memmap) or isinstance(getattr(lo, "base", None), np.memmap)
        assert is_mapped == mapped, name


@pytest.mark.parametrize("bad, message", [
    (np.zeros((10, 5)), r"\(N, 6\) or \(N, 2, 3\).*\(10, 5\)"),
    (np.zeros((10, 3, 3)), r"\(N, 6\) or \(N, 2, 3\).*\(10, 3, 3\)"),
    (np.zeros((10, 6), np.complex64), "real numbers"),
])
def test_raycast_bad_rays_name_the_file(tmp_path, capsys, bad, message):
    import re

    save_fit(tmp_path / "fit.json", TORUS)
    np.save(tmp_path / "rays.npy", bad)
    rc = cli.main(["raycast", "--no-cache", "--torus", str(tmp_path / "fit.json"),
                   "--rays", str(tmp_path / "rays.npy"), "--out", str(tmp_path / "h.npz")])
    assert rc == 1
    errors = error_lines(capsys.readouterr().err)
    assert len(errors) == 1 and errors[0].startswith(f"torusfit: error: {tmp_path / 'rays.npy'}: ")
    assert re.search(message, errors[0]), errors[0]
    assert not (tmp_path / "h.npz").exists()


def test_raycast_needs_an_index_for_several_fits(tmp_path, capsys):
    rec = json.dumps({"format": "torusfit.fit", "version": 1, "unit": "m",
                      "torus": torusfit.io.torus_to_dict(TORUS)})
    (tmp_path / "r.jsonl").write_text(rec + "\n" + rec + "\n")
    np.save(tmp_path / "rays.npy", np.zeros((4, 6)))
    rc = cli.main(["raycast", "--no-cache", "--torus", str(tmp_path / "r.jsonl"),
                   "--rays", str(tmp_path / "rays.npy"), "--out", str(tmp_path / "h.npz")])
    assert rc == 1
    (err,) = error_lines(capsys.readouterr().err)
    assert "r.jsonl" in err and "holds 2 fits" in err and "--index" in err


# ---------------------------------------------------------------------------- help, version


@pytest.mark.parametrize("argv", [[], ["synth"], ["fit"], ["raycast"], ["bench"],
                                  ["bench", "fit"], ["bench", "intersect"]])
def test_help(argv, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main([*argv, "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: {' '.join(['torusfit', *argv])} ")


def test_help_and_version_of_the_installed_command(env):
    script = Path(sys.executable).with_name("torusfit")
    if not script.exists():
        pytest.skip("the torusfit console script is not installed (pip install -e .)")
    proc = subprocess.run([script, "--version"], env=env, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"torusfit {torusfit.__version__}"


@pytest.mark.parametrize("argv, message", [
    (["bench", "--n", "2"], "unrecognized arguments: --n"),  # a benchmark's flag needs its name
    (["bench", "nope"], "unknown benchmark 'nope'"),
])
def test_bench_bad_arguments(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(argv)
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err


def test_cache_dir(monkeypatch, tmp_path):
    monkeypatch.delenv("TORUSFIT_CACHE_DIR", raising=False)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cli.cache_dir() == tmp_path / "torusfit" / "jax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert cli.cache_dir() == Path.home() / ".cache" / "torusfit" / "jax"
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "j"))
    assert cli.cache_dir() == tmp_path / "j"
    monkeypatch.setenv("TORUSFIT_CACHE_DIR", str(tmp_path / "c"))
    assert cli.cache_dir() == tmp_path / "c"


def test_raycast_chunk_default_is_the_librarys():
    from torusfit import _raycast, cli

    args = cli._parser().parse_args(["raycast", "--torus", "t.json", "--rays", "r.npy", "--out", "o.npz"])
    assert args.chunk == _raycast.DEFAULT_CHUNK


# ---------------------------------------------------------------------------- the README's block


def test_readme_command_block_runs(tmp_path):
    """The ``torusfit`` command block runs as written, in an empty folder."""
    blocks = [code for _, code in readme_blocks("bash") if "torusfit synth" in code]
    assert blocks, "README.md has no ```bash block of the torusfit command"
    # The console script sits beside this interpreter. The session's caches
    # (conftest) are inherited through the environment: this module's fits
    # above, of the same 160 x 120 elbows with the same options, have
    # compiled the programs (they run on this worker first).
    env = dict(_env(), PATH=os.pathsep.join([os.path.dirname(sys.executable), os.environ["PATH"]]))
    proc = subprocess.run(
        ["bash", "-euo", "pipefail", "-c", blocks[0]], cwd=tmp_path, env=env,
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, f"README command block failed:\n{proc.stderr[-6000:]}"
    lines = (tmp_path / "results.jsonl").read_text().splitlines()
    # Wiring, not fit quality (the tests above and tests/test_fit.py check
    # that): a record per scan, each with its status, mesh and report.
    records = [json.loads(x) for x in lines]
    assert len(records) == 2 and all(isinstance(r["status"]["converged"], bool) for r in records)
    assert all(r["file"].endswith(".npz") and "R" in r["torus"] for r in records)
    assert len(list((tmp_path / "meshes").glob("*.ply"))) == 2
    assert len(list((tmp_path / "reports").glob("*.png"))) == 2
    with np.load(tmp_path / "hits.npz") as hits:
        assert hits["t"].shape == (1000,) and hits["point"].shape == (1000, 3)
