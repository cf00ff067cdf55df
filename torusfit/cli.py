"""The ``torusfit`` command: synthesise scans, fit them in batches, cast rays, benchmark.

``torusfit --help`` lists the subcommands; each has its own ``--help``. The
command keeps a persistent JAX compilation cache (``$TORUSFIT_CACHE_DIR``, or
JAX's ``$JAX_COMPILATION_CACHE_DIR``, or ``$XDG_CACHE_HOME/torusfit/jax``, by
default ``~/.cache/torusfit/jax``) so that
a second run skips most of the compilation; ``--no-cache`` turns it off. The
library itself never sets it: that is the application's choice.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import struct
import sys
import tempfile
import warnings
import zipfile
from pathlib import Path

import numpy as np

from . import __version__
from . import io as tio
from ._fit._api import MODELS
from ._fit._residuals import LOSSES
from ._fit._solve import BACKENDS, SOLVERS

PROG = "torusfit"
EXIT_ERROR = 1
EXIT_INTERRUPTED = 130

_HIT_KEYS = ("t", "hit", "point", "normal")


# ---------------------------------------------------------------------------- shared plumbing


def cache_dir() -> Path:
    """Where the command keeps JAX's compilation cache.

    ``$TORUSFIT_CACHE_DIR`` if set, else JAX's own ``$JAX_COMPILATION_CACHE_DIR``
    if set, else ``$XDG_CACHE_HOME/torusfit/jax`` (``~/.cache/torusfit/jax``
    when ``XDG_CACHE_HOME`` is unset).
    """
    for name in ("TORUSFIT_CACHE_DIR", "JAX_COMPILATION_CACHE_DIR"):
        env = os.environ.get(name)
        if env:
            return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "torusfit" / "jax"


def _use_cache(path: Path) -> None:
    """Turn on JAX's persistent compilation cache in ``path``, for every compiled function."""
    import jax

    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        _warn(f"no compilation cache ({path}: {e.strerror or e})")
        return
    jax.config.update("jax_compilation_cache_dir", str(path))
    # The fit is many small programs, each quick to compile alone but slow together:
    # keep them all, however small or fast.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def _use_cpu_devices(n: int | None) -> None:
    """One JAX device per core (or ``n``): torusfit spreads rays over them.
    Where JAX has already started (``main`` called in-process) the default is
    quietly skipped; an explicit ``n`` gets a warning."""
    from ._sharding import use_cpu_devices

    try:
        use_cpu_devices(n)
    except RuntimeError as err:
        if n is not None:
            _warn(str(err))


def _warn(message: str) -> None:
    _stderr_line(f"{PROG}: warning: {message}")


def _error(where, message: str) -> None:
    """Print ``torusfit: error: WHERE: MESSAGE`` as one line (just ``MESSAGE`` when it
    starts with ``WHERE``, as torusfit's errors about a file do)."""
    where = str(where)
    message = " ".join(str(message).split())  # one line, whatever the exception held
    if not message.startswith(where + ":"):
        message = f"{where}: {message}"
    _stderr_line(f"{PROG}: error: {message}")


def _stderr_line(text: str) -> None:
    from tqdm import tqdm

    tqdm.write(text, file=sys.stderr)  # above any progress bar, not through it


def _progress(args, **kwargs):
    """A tqdm bar on stderr; shown only on a terminal and without ``--quiet``."""
    from tqdm import tqdm

    return tqdm(file=sys.stderr, disable=True if args.quiet else None, dynamic_ncols=True,
                **kwargs)


def _preset(text: str) -> str:
    return text.replace("-", "_")


def _positive(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {n}")
    return n


# ---------------------------------------------------------------------------- synth


def _synth(args) -> int:
    from data_synth._cli import render_options, render_series, summary

    seeds = range(args.seed, args.seed + args.n)
    options = render_options(args)
    written = render_series(args.preset, seeds, args.out, png=args.png, **options)
    try:
        with _progress(args, total=args.n, desc="synth", unit="scan") as bar:
            for scan, paths in written:
                bar.write(f"{paths[0]}: {summary(scan)}", file=sys.stdout)
                bar.update()
    except ValueError as e:  # a bad combination of options, found by data_synth
        _error(args.preset, str(e))
        return EXIT_ERROR
    return 0


# ---------------------------------------------------------------------------- fit


def _done_files(out: Path) -> set[str]:
    """The ``file`` of every record in an existing results file (``--resume``)."""
    done = set()
    with out.open(encoding="utf-8") as f:
        for number, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                done.add(json.loads(line)["file"])
            except (json.JSONDecodeError, KeyError, TypeError):
                _warn(f"{out}:{number}: not a fit record, ignored")
    return done


def _drop_torn_line(out: Path) -> None:
    """Cut a last line without its newline (a record torn by an interrupted write)."""
    with out.open("r+b") as f:
        size = f.seek(0, os.SEEK_END)
        if size == 0:
            return
        f.seek(size - 1)
        if f.read(1) == b"\n":
            return
        keep = 0
        pos = size
        while pos > 0:  # back to the last newline, a block at a time
            step = min(pos, 1 << 16)
            f.seek(pos - step)
            nl = f.read(step).rfind(b"\n")
            if nl >= 0:
                keep = pos - step + nl + 1
                break
            pos -= step
        f.truncate(keep)
    _warn(f"{out}: dropped a torn last line (an interrupted write); that scan is fitted again")


def _output_names(paths: list[Path]) -> list[str]:
    """A distinct file stem per scan for ``--mesh`` / ``--report`` (``name``, ``name_2``...)."""
    seen: dict[str, int] = {}
    names = []
    for p in paths:
        k = seen[p.stem] = seen.get(p.stem, 0) + 1
        names.append(p.stem if k == 1 else f"{p.stem}_{k}")
    return names


def _fit(args) -> int:
    from . import FitWarning, fit_scan

    save_report = None
    if args.report is not None:
        try:
            from .report import save_report
        except ImportError as e:
            _error("--report", f"fit reports need torusfit.report and matplotlib ({e})")
            return EXIT_ERROR

    if args.backend == "jaxopt" and args.solver != "levenberg-marquardt":
        _error("--backend", "jaxopt has only --solver levenberg-marquardt")
        return EXIT_ERROR
    # One entry per distinct file, in the order given; --resume matches on resolved paths.
    scans, seen = [], set()
    for p in args.scans:
        key = str(Path(p).resolve())
        if key not in seen:
            seen.add(key)
            scans.append((Path(p), key))
    names = dict(zip((k for _, k in scans), _output_names([p for p, _ in scans])))
    to_stdout = str(args.out) == "-"
    if args.resume and to_stdout:
        _error("--resume", "needs --out FILE (the results to resume)")
        return EXIT_ERROR
    if args.resume and args.out.exists():
        _drop_torn_line(args.out)
        done = _done_files(args.out)
        todo = [(p, k) for p, k in scans if k not in done]
        if len(todo) < len(scans) and not args.quiet:
            _stderr_line(f"{PROG}: {len(scans) - len(todo)} of {len(scans)} scans already "
                         f"in {args.out}, skipped")
    else:
        todo = scans

    options = dict(model=args.model, loss=args.loss, solver=args.solver, backend=args.backend,
                   max_steps=args.max_steps, loss_scale=args.loss_scale)
    failed = 0
    if to_stdout:
        out = contextlib.nullcontext(sys.stdout)
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        out = args.out.open("a" if args.resume else "w", encoding="utf-8")
    written = 0
    try:
        with out as f, _progress(args, total=len(todo), desc="fit", unit="scan") as bar:
            for path, key in todo:
                bar.set_postfix_str(path.name, refresh=False)
                try:
                    scan = tio.load_scan(path, unit=args.unit)
                    with warnings.catch_warnings():
                        # converged=false goes into the record; one warning per scan is noise
                        warnings.simplefilter("ignore", FitWarning)
                        result = fit_scan(scan, **options)
                except (ValueError, OSError) as e:
                    _error(path, str(e))
                    failed += 1
                    bar.update()
                    continue
                record = {"file": key}
                try:
                    if args.mesh is not None:
                        mesh = args.mesh / f"{names[key]}.ply"
                        tio.export_mesh(result.torus, mesh)
                        record["mesh"] = str(mesh)
                    if save_report is not None:
                        report = args.report / f"{names[key]}.png"
                        args.report.mkdir(parents=True, exist_ok=True)
                        save_report(report, scan, result)
                        record["report"] = str(report)
                except (ValueError, OSError) as e:
                    _error(path, str(e))
                    failed += 1
                status = dict(
                    seconds=float(result.seconds), model=result.model, loss=args.loss,
                    solver=args.solver, backend=args.backend, flags=int(result.flags),
                    scale=float(result.scale), points=int(np.sum(scan.valid)),
                )
                record.update(tio.fit_record(result, status=status, unit=args.unit))
                # one line per scan, flushed: an interrupted batch keeps what it did
                f.write(json.dumps(record, allow_nan=True) + "\n")
                f.flush()
                written += 1
                bar.update()
    except KeyboardInterrupt:
        _stderr_line(f"{PROG}: interrupted after {written} fits"
                     + ("" if to_stdout else f"; rerun with --resume to go on ({args.out})"))
        return EXIT_INTERRUPTED
    return EXIT_ERROR if failed else 0


# ---------------------------------------------------------------------------- raycast


def _npz_member(path: Path, name: str) -> np.ndarray:
    """An array of an ``.npz``: memory-mapped when stored uncompressed (``np.savez``),
    read into memory when compressed (``np.savez_compressed``)."""
    with zipfile.ZipFile(path) as zf:
        try:
            info = zf.getinfo(f"{name}.npy")
        except KeyError:
            raise ValueError(f"{path}: no array {name!r} (has {sorted(zf.namelist())})") from None
        if info.compress_type != zipfile.ZIP_STORED:
            with zf.open(info) as fh:
                return np.lib.format.read_array(fh, allow_pickle=False)
    with path.open("rb") as f:
        # the member's data follow its local header: 30 bytes, then its name and extra field
        f.seek(info.header_offset)
        local = f.read(30)
        if local[:4] != b"PK\x03\x04":
            raise ValueError(f"{path}: {name!r} has a corrupt zip header")
        name_len, extra_len = struct.unpack("<HH", local[26:30])
        f.seek(info.header_offset + 30 + name_len + extra_len)
        major, _ = np.lib.format.read_magic(f)
        read_header = (np.lib.format.read_array_header_1_0 if major == 1
                       else np.lib.format.read_array_header_2_0)
        shape, fortran, dtype = read_header(f)
        offset = f.tell()
    if dtype.hasobject:
        raise ValueError(f"{path}: {name!r} holds Python objects, which are never unpickled")
    return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape,
                     order="F" if fortran else "C")


def load_rays(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """``(origins, directions)``, each ``(N, 3)``, from a rays file, without reading it all.

    ``.npy``: one array, ``(N, 6)`` (origin then direction) or ``(N, 2, 3)``,
    memory-mapped. ``.npz``: arrays ``origins`` and ``directions``, ``(N, 3)``
    each, memory-mapped where stored uncompressed. Errors name the file.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such rays file")
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            rays = np.load(path, mmap_mode="r", allow_pickle=False)
            if rays.ndim == 2 and rays.shape[1] == 6:
                o, d = rays[:, :3], rays[:, 3:]
            elif rays.ndim == 3 and rays.shape[1:] == (2, 3):
                o, d = rays[:, 0], rays[:, 1]
            else:
                raise ValueError(f"{path}: rays must have shape (N, 6) or (N, 2, 3) "
                                 f"(origin, direction), got {rays.shape}")
        elif suffix == ".npz":
            o, d = _npz_member(path, "origins"), _npz_member(path, "directions")
            for name, x in (("origins", o), ("directions", d)):
                if x.ndim != 2 or x.shape[1] != 3:
                    raise ValueError(f"{path}: {name} must have shape (N, 3), got {x.shape}")
            if o.shape != d.shape:
                raise ValueError(f"{path}: origins {o.shape} and directions {d.shape} differ "
                                 "in length")
        else:
            raise ValueError(f"{path}: unknown rays format; expected .npy or .npz")
    except (zipfile.BadZipFile, EOFError) as e:
        raise ValueError(f"{path}: not a readable {suffix} file ({e})") from None
    except ValueError as e:
        if str(e).startswith(str(path)):
            raise
        raise ValueError(f"{path}: not a readable {suffix} file ({e})") from None
    if o.dtype.kind not in "fiu":
        raise ValueError(f"{path}: rays must be real numbers, got dtype {o.dtype}")
    return o, d


def _write_npz(out: Path, arrays: dict[str, Path], bar) -> None:
    """Zip ``.npy`` files into ``out`` as ``np.savez`` would (stored, zip64), a block at a
    time, so that no array is ever held in memory; ``out`` appears only when complete."""
    part = out.with_name(out.name + ".part")
    try:
        with zipfile.ZipFile(part, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
            for key, npy in arrays.items():
                with npy.open("rb") as src, zf.open(f"{key}.npy", "w", force_zip64=True) as dst:
                    while block := src.read(1 << 22):
                        dst.write(block)
                        bar.update(len(block))
        os.replace(part, out)
    finally:
        part.unlink(missing_ok=True)


def _raycast(args) -> int:
    from . import raycast

    try:
        torus = tio.load_fit(args.torus, index=args.index)
    except (ValueError, OSError) as e:
        _error(args.torus, str(e))
        return EXIT_ERROR
    if torus.batch_shape != ():
        _error(args.torus, f"holds a batch of tori {torus.batch_shape}; raycast takes one")
        return EXIT_ERROR
    try:
        origins, directions = load_rays(args.rays)
    except (ValueError, OSError) as e:
        _error(args.rays, str(e))
        return EXIT_ERROR
    out = args.out if args.out.suffix == ".npz" else args.out.with_name(args.out.name + ".npz")
    out.parent.mkdir(parents=True, exist_ok=True)
    n = origins.shape[0]
    dtype = np.float32  # the command never enables float64 (jax_enable_x64)
    shapes = dict(t=((n,), dtype), hit=((n,), np.bool_), point=((n, 3), dtype),
                  normal=((n, 3), dtype))
    # the outputs go to .npy memmaps beside the result (same disk: they can be large)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}-", dir=out.parent))
    try:
        files = {key: tmp / f"{key}.npy" for key in _HIT_KEYS}
        hits = {key: np.lib.format.open_memmap(files[key], mode="w+", dtype=dt, shape=shape)
                for key, (shape, dt) in shapes.items()}
        with _progress(args, total=n, desc="raycast", unit="ray", unit_scale=True) as bar:
            raycast(torus, origins, directions, chunk=args.chunk, dtype=dtype, out=hits,
                    progress=lambda done, total: bar.update(done - bar.n))
        for a in hits.values():
            a.flush()
        del hits
        size = sum(f.stat().st_size for f in files.values())
        with _progress(args, total=size, desc=f"write {out.name}", unit="B",
                       unit_scale=True) as bar:
            _write_npz(out, files, bar)
    except KeyboardInterrupt:
        _stderr_line(f"{PROG}: interrupted; {out} not written")
        return EXIT_INTERRUPTED
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if not args.quiet:
        _stderr_line(f"{PROG}: {out}: {n} rays")
    return 0


# ---------------------------------------------------------------------------- bench

_BENCH_QUICK = {"intersect": ["--quick"], "fit": ["--quick"]}


def _bench(args) -> int:
    from ._bench import fit as bench_fit, intersect as bench_intersect

    mains = {"intersect": bench_intersect.main, "fit": bench_fit.main}

    def run(target, argv):
        prog, sys.argv[0] = sys.argv[0], f"{PROG} bench {target}"  # for the benchmark's --help
        try:
            return int(mains[target](argv) or 0)
        finally:
            sys.argv[0] = prog

    if args.args:
        target, *argv = args.args
        if target not in mains:
            args.bench_parser.error(f"unknown benchmark {target!r} (choose from "
                                    f"{', '.join(sorted(mains))})")
        return run(target, argv)
    status = 0
    for target, argv in _BENCH_QUICK.items():
        print(f"## torusfit bench {target} {' '.join(argv)}\n", flush=True)
        status = max(status, run(target, argv))
        print(flush=True)
    return status


# ---------------------------------------------------------------------------- the parser


def _parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-q", "--quiet", action="store_true",
                        help="no progress bars or notes (bars show only on a terminal anyway)")
    common.add_argument("--cpu-devices", type=_positive, default=None, metavar="N",
                        help="split the CPU into N JAX devices that share the rays (default: one "
                             "per core for raycast, 1 otherwise: a single fit is compile-bound)")
    common.add_argument("--no-cache", action="store_true",
                        help=f"do not use the persistent compilation cache (now {cache_dir()}; "
                             "set by $TORUSFIT_CACHE_DIR)")

    p = argparse.ArgumentParser(
        prog=PROG,
        description="Exact ray-torus intersection and torus fitting to depth scans.",
        epilog="Run 'torusfit COMMAND --help' for a command's options.",
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    from data_synth._cli import add_render_options
    from data_synth._presets import PRESETS

    s = sub.add_parser(
        "synth", parents=[common], help="write synthetic depth scans (data_synth presets)",
        description="Render seeded synthetic scans of a preset scene into a directory, "
                    "as PRESET_sSEED.npz (torusfit.io scan files, with their ground truth).",
    )
    s.add_argument("--preset", type=_preset, required=True, choices=sorted(PRESETS),
                   metavar="PRESET",
                   help=f"scene preset: {', '.join(sorted(PRESETS))} (- or _ alike)")
    s.add_argument("--n", type=_positive, default=1, help="number of scans (seeds SEED..SEED+N-1)")
    s.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    s.add_argument("--out", type=Path, default=Path("."), help="output directory (default .)")
    add_render_options(s)

    f = sub.add_parser(
        "fit", parents=[common], help="fit a torus to each scan; one JSON line per scan",
        description="Fit each scan (torusfit.io.load_scan: .npz, or .npy/.png with a .json "
                    "of intrinsics) and append one JSON record per scan to --out as it "
                    "finishes: file, torus, stderr, status (converged, message, iterations, "
                    "rms, seconds...). A file that cannot be read or fitted is reported on "
                    "stderr and the others go on; the exit status is then 1.",
    )
    f.add_argument("scans", nargs="+", type=Path, metavar="SCAN", help="scan files")
    f.add_argument("--out", type=Path, required=True,
                   help="results, JSON lines (.jsonl); '-' for stdout")
    f.add_argument("--model", choices=MODELS, default="circular",
                   help="circular (7 parameters) or elliptical (8: r1 radial, r2 axial)")
    f.add_argument("--loss", choices=LOSSES, default="cauchy", help="robust loss (default cauchy)")
    f.add_argument("--loss-scale", type=float, default=None,
                   help="where the loss turns robust, in --unit (default: estimated)")
    f.add_argument("--solver", choices=SOLVERS, default="levenberg-marquardt")
    f.add_argument("--backend", choices=BACKENDS, default="optimistix",
                   help="optimistix (default) or jaxopt (levenberg-marquardt only)")
    f.add_argument("--max-steps", type=_positive, default=100, help="solver steps per stage")
    f.add_argument("--unit", choices=sorted(tio.UNITS), default="m",
                   help="length unit of the results (default m)")
    f.add_argument("--mesh", type=Path, metavar="DIR", help="write each fitted torus as DIR/NAME.ply")
    f.add_argument("--report", type=Path, metavar="DIR",
                   help="write a PNG report per scan as DIR/NAME.png (needs matplotlib)")
    f.add_argument("--resume", action="store_true",
                   help="skip scans already in --out (matched by resolved path) and append")

    r = sub.add_parser(
        "raycast", parents=[common], help="first hits of many rays on a fitted torus, streamed",
        description="Intersect every ray of a file with a torus, a chunk at a time (memory "
                    "stays at a few chunks however large the files), into an .npz of t (N,), "
                    "hit (N,), point (N, 3) and normal (N, 3), float32. Temporary .npy files "
                    "the size of the output are written beside it.",
    )
    r.add_argument("--torus", type=Path, required=True,
                   help="a fit JSON (torusfit.io.save_fit) or a results .jsonl of 'torusfit fit'")
    r.add_argument("--index", type=int, default=None,
                   help="which line of a .jsonl (0-based; needed when it holds several)")
    r.add_argument("--rays", type=Path, required=True,
                   help=".npy of shape (N, 6) or (N, 2, 3) (origin, direction), memory-mapped; "
                        "or .npz with origins and directions, (N, 3) each")
    r.add_argument("--out", type=Path, required=True, help="output .npz")
    # raycast's DEFAULT_CHUNK, spelled out: importing it would start JAX for --help.
    r.add_argument("--chunk", type=_positive, default=1 << 18, help="rays per chunk (262144)")

    b = sub.add_parser(
        "bench", help="run the benchmarks (intersect, fit; both, quick, by default)",
        usage=f"{PROG} bench [-h] [intersect|fit] [ARGS ...]",
        description="Run torusfit's benchmarks, which print markdown tables. With no TARGET, "
                    "both with quick settings (intersect --quick, then fit --quick); 'torusfit bench TARGET "
                    "--help' shows a benchmark's own options. No compilation cache: the "
                    "benchmarks time compilation themselves.",
    )
    b.add_argument("args", nargs=argparse.REMAINDER, metavar="[intersect|fit] ...",
                   help="one benchmark, and its own arguments")
    b.set_defaults(bench_parser=b)
    return p


_COMMANDS = {"synth": _synth, "fit": _fit, "raycast": _raycast, "bench": _bench}


def main(argv: list[str] | None = None) -> int:
    """Run the ``torusfit`` command with ``argv`` (default ``sys.argv[1:]``); the exit status."""
    args = _parser().parse_args(argv)
    if args.command != "bench":
        if args.cpu_devices is not None or args.command == "raycast":
            _use_cpu_devices(args.cpu_devices)
        if not args.no_cache:
            _use_cache(cache_dir())
    return _COMMANDS[args.command](args)
