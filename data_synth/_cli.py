"""The ``python -m data_synth`` command (also behind ``torusfit synth``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ._presets import PRESETS

SAMPLES_DIR = Path(__file__).parent / "samples"

# (file stem, preset, seed, options, also write PNG + JSON)
SAMPLES = (
    ("pipe_elbow_s0", "pipe_elbow", 0, {}, True),
    ("pipe_elbow_wall_s1", "pipe_elbow", 1, {"background": True}, False),
    ("o_ring_s0", "o_ring", 0, {"background": True}, False),
    ("tyre_s0", "tyre", 0, {}, True),
    ("donut_third_s0", "donut", 0, {"visible": 1 / 3}, False),
    ("elliptical_3views_s0", "elliptical", 0, {"views": 3}, False),
    ("random_range_s0", "random", 0, {"depth_kind": "range"}, False),
)


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None


def add_render_options(p: argparse.ArgumentParser) -> None:
    """The scene and output options of ``render`` (shared with ``torusfit synth``)."""
    p.add_argument("--views", type=int, default=1, help="cameras about the torus axis")
    p.add_argument("--visible", type=float, help="hide all but this fraction behind a board")
    p.add_argument("--side", choices=["left", "right", "top", "bottom"])
    p.add_argument("--background", action="store_true", help="add the table / floor / wall")
    p.add_argument("--no-noise", action="store_true", help="exact depths")
    p.add_argument("--depth-kind", choices=["z", "range"], default="z")
    p.add_argument("--resolution", type=_resolution, help="WIDTHxHEIGHT, same field of view")
    p.add_argument("--png", action="store_true", help="also write 16-bit PNG (mm) + JSON")


def render_options(args: argparse.Namespace) -> dict:
    """:func:`data_synth.synth`'s keyword arguments from :func:`add_render_options`' flags."""
    return dict(
        views=args.views, visible=args.visible, side=args.side, background=args.background,
        noise=not args.no_noise, depth_kind=args.depth_kind, resolution=args.resolution,
    )


def render_series(preset: str, seeds, out_dir: Path, *, png: bool = False, **options):
    """Render ``preset`` for each seed into ``out_dir/PRESET_sSEED.npz`` (and PNG + JSON).

    Yields ``(scan, paths)`` as each file is written.
    """
    from ._synth import synth

    for seed in seeds:
        scan = synth(preset, seed, **options)
        yield scan, _write(scan, Path(out_dir) / f"{preset}_s{seed}", png)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m data_synth",
        description="Seeded synthetic depth scans of tori, rendered exactly with torusfit.",
    )
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="list the scene presets")

    r = sub.add_parser("render", help="render one scan to .npz (and optionally 16-bit PNG + JSON)")
    r.add_argument("preset", choices=sorted(PRESETS))
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("-o", "--out", type=Path, help="output .npz (default: PRESET_sSEED.npz)")
    r.add_argument("--count", type=int, default=1,
                   help="render seeds SEED .. SEED+COUNT-1 into the directory --out")
    add_render_options(r)

    s = sub.add_parser("samples", help="regenerate the committed sample scans")
    s.add_argument("-o", "--out", type=Path, default=SAMPLES_DIR)
    return p


def _write(scan, out: Path, png: bool) -> list[Path]:
    from torusfit.io import save_scan, save_scan_png

    paths = [save_scan(out.with_suffix(".npz"), scan)]
    if png:
        paths += save_scan_png(out.with_suffix(".png"), scan)
    return paths


def summary(scan) -> str:
    """One line about a scan: its description, shape and fractions of returns and torus."""
    valid = np.isfinite(scan.depth)
    on_torus = (scan.label == 0).mean() if scan.label is not None else float("nan")
    return (f"{scan.meta.get('description', '')}; {scan.depth.shape}, "
            f"{valid.mean():.0%} returns, {on_torus:.0%} torus")


def main(argv: list[str] | None = None) -> int:
    """Run the command; returns the exit status."""
    args = _parser().parse_args(argv)
    from ._synth import synth

    if args.command == "list":
        for name, fn in PRESETS.items():
            print(f"{name:12s} {(fn.__doc__ or '').strip().splitlines()[0]}")
        return 0
    if args.command == "samples":
        for stem, preset, seed, options, png in SAMPLES:
            scan = synth(preset, seed, **options)
            for path in _write(scan, args.out / stem, png):
                print(path)
        return 0
    options = render_options(args)
    try:
        if args.count > 1:
            out_dir = args.out or Path(f"{args.preset}_scans")
            seeds = range(args.seed, args.seed + args.count)
            for scan, paths in render_series(args.preset, seeds, out_dir, png=args.png, **options):
                print(f"{paths[0]}: {summary(scan)}")
            return 0
        scan = synth(args.preset, args.seed, **options)
        out = args.out or Path(f"{args.preset}_s{args.seed}.npz")
        paths = _write(scan, out, args.png)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for path in paths:
        print(path)
    print(summary(scan))
    return 0
