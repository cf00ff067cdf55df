"""Fit reports: one PNG per scan that shows at a glance how well a torus fits.

:func:`save_report` draws, for each view of the scan (one row per view, at
most :data:`MAX_VIEWS` rows; a note says when views are left out):

* the measured depth and the fitted model's depth (the fitted torus cast
  through the scan's own rays), on one colour scale;
* the residual, measured minus model, in millimetres, on a diverging scale
  centred on 0 whose limits are the 98th percentile of ``|residual|`` (so a
  few outliers do not wash it out; the colour bar's arrows mark clipping);
* the inlier mask of the robust fit (inlier, outlier, no return);

and, in a last row, a 3-D view of the fitted torus (a coarse mesh from
:func:`torusfit._mesh.torus_mesh`) over a subsample of the measured points,
looking from near the first camera, beside the parameter table of
:meth:`~torusfit.FitResult.summary` (values, standard errors, converged,
message, rms) and, for a synthetic scan, the ground truth.

Pixels with no value (no return, or a ray the model misses) are a neutral
grey in every image. matplotlib is imported when a report is drawn, never by
``import torusfit``, and draws off-screen on its own Agg canvas, so the
caller's matplotlib backend is left as it was.
"""

from __future__ import annotations

import contextlib
import io as _io
import math
import os
import textwrap
from pathlib import Path

import numpy as np

from ._fit._result import FitResult
from ._mesh import torus_mesh
from ._raycast import raycast
from .io import UNITS, Scan

__all__ = ["save_report", "report_height_px", "MAX_VIEWS", "WIDTH_PX", "DPI"]

MAX_VIEWS = 4
"""The most views a report draws (one row each); further views are left out, with a note."""

DPI = 100
WIDTH_PX = 1600
"""Every report is this many pixels wide; its height is :func:`report_height_px`."""

_ROW_IN = 3.3  # height of one view's row, inches
_BOTTOM_IN = 4.7  # height of the 3-D view and table row
_HEADER_IN = 0.7  # title
_NAN_GREY = "#b8b8b8"
_MAX_POINTS = 2500  # measured points drawn in the 3-D view
_MESH_MAJOR, _MESH_MINOR = 40, 14  # the 3-D view's mesh: coarse enough to read through


def report_height_px(num_views: int) -> int:
    """The height in pixels of the report of a scan with ``num_views`` views."""
    rows = min(max(int(num_views), 1), MAX_VIEWS)
    return int(round((_HEADER_IN + rows * _ROW_IN + _BOTTOM_IN) * DPI))


def _check(scan, result) -> None:
    if not isinstance(scan, Scan):
        raise ValueError(f"save_report: scan must be a torusfit.io.Scan, got {type(scan).__name__}")
    if not isinstance(result, FitResult):
        raise ValueError(
            f"save_report: result must be a torusfit.FitResult, got {type(result).__name__}"
        )
    if result.torus.batch_shape != ():
        raise ValueError(
            "save_report: result must be a single fit, got a batch of shape "
            f"{result.torus.batch_shape} (report each element of fit_many on its own)"
        )
    inliers = np.shape(result.inliers)
    if inliers != scan.depth.shape:
        raise ValueError(
            f"save_report: result.inliers has shape {inliers}, but the scan's depth has shape "
            f"{scan.depth.shape}; the result must come from fitting this scan "
            "(torusfit.fit_scan(scan) or torusfit.fit on its rays and depth)"
        )


def _model_depth(scan: Scan, torus) -> np.ndarray:
    """The fitted torus's depth along the scan's rays, ``V + (H, W)``, NaN where it misses."""
    o, d = scan.rays()
    shape = scan.depth.shape
    hits = raycast(torus, np.asarray(o).reshape(-1, 3), np.asarray(d).reshape(-1, 3))
    t = np.where(hits["hit"], hits["t"], np.nan).astype(np.float64)
    return t.reshape(shape)


def _robust_range(x: np.ndarray, lo=1.0, hi=99.0) -> tuple[float, float]:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return 0.0, 1.0
    a, b = (float(v) for v in np.percentile(x, [lo, hi]))
    if not b > a:
        a, b = a - 0.5 * max(abs(a), 1e-3), b + 0.5 * max(abs(b), 1e-3)
    return a, b


def _short_message(message: str) -> str:
    """The message with each long part (lineax's advice runs to a page) cut to its first sentence."""
    parts = []
    for part in message.split("; "):
        part = " ".join(part.split())
        if len(part) > 90 and ". " in part:
            part = part[: part.index(". ") + 1] + " [...]"
        parts.append(part)
    return "; ".join(parts)


def _crop(valid: np.ndarray) -> tuple[slice, slice]:
    """Rows and columns around the returns, with a margin, in the image's own aspect ratio."""
    h, w = valid.shape
    rows, cols = np.flatnonzero(valid.any(1)), np.flatnonzero(valid.any(0))
    if rows.size == 0:
        return slice(0, h), slice(0, w)
    r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    margin = max(3, int(0.08 * max(r1 - r0, c1 - c0)))
    # grow the box to the image's aspect ratio, so every panel has the same shape
    bh = max(r1 - r0 + 2 * margin, (c1 - c0 + 2 * margin) * h / w)
    bh = int(min(h, math.ceil(bh)))
    bw = int(min(w, math.ceil(bh * w / h)))

    def place(lo, hi, size, full):
        start = int(round((lo + hi - size) / 2))
        start = min(max(start, 0), full - size)
        return slice(start, start + size)

    return place(r0, r1, bh, h), place(c0, c1, bw, w)


def _summary_text(result: FitResult) -> str:
    """FitResult.summary()'s table, without its print, its message shortened."""
    with contextlib.redirect_stdout(_io.StringIO()):
        text = result.summary()
    message = result.message
    return text.replace(message, _short_message(message), 1)


def _wrap(text: str, width: int) -> str:
    lines = []
    for line in text.splitlines():
        indent = " " * (len(line) - len(line.lstrip()) + 2)
        lines += textwrap.wrap(line, width, subsequent_indent=indent) or [""]
    return "\n".join(lines)


def _truth_text(scan: Scan, result: FitResult) -> str | None:
    truth, fit = scan.truth, result.torus
    if truth is None:
        return None
    size = float(truth.R + max(truth.r1, truth.r2))
    cos = abs(float(np.dot(np.asarray(fit.axis), np.asarray(truth.axis))))
    centre = float(np.linalg.norm(np.asarray(fit.center) - np.asarray(truth.center)))
    seg = f", a {math.degrees(float(truth.sweep)):.0f} deg segment" if truth.is_segment else ""
    return (
        f"truth: R {float(truth.R):.4g}, r1 {float(truth.r1):.4g}, r2 {float(truth.r2):.4g} "
        f"{scan.unit}{seg}\n"
        f"error: centre {centre / size:.2%} of the size, axis "
        f"{math.degrees(math.acos(min(1.0, cos))):.2f} deg, R {float(fit.R / truth.R) - 1:+.2%}, "
        f"r1 {float(fit.r1 / truth.r1) - 1:+.2%}"
        + (f", r2 {float(fit.r2 / truth.r2) - 1:+.2%}" if result.model == "elliptical" else "")
    )


def _image(fig, ax, img, *, cmap, vmin, vmax, label, extend="neither"):
    import matplotlib as mpl

    cmap = mpl.colormaps[cmap].with_extremes(bad=_NAN_GREY)
    im = ax.imshow(np.ma.masked_invalid(img), cmap=cmap, vmin=vmin, vmax=vmax,
                   interpolation="nearest")
    ax.set_xticks([])
    ax.set_yticks([])
    bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02, extend=extend)
    bar.set_label(label)
    return im


def _draw_view(fig, axes, depth, model, inliers, *, unit, mm, depth_lim, res_lim, view_name):
    import matplotlib as mpl
    from matplotlib.patches import Patch

    ax_d, ax_m, ax_r, ax_i = axes
    n_pixels = depth.size
    box = _crop(np.isfinite(depth))
    depth, model, inliers = depth[box], model[box], inliers[box]
    cropped = depth.size < n_pixels
    valid = np.isfinite(depth)
    _image(fig, ax_d, depth, cmap="viridis", vmin=depth_lim[0], vmax=depth_lim[1],
           label=f"depth ({unit})", extend="both")
    ax_d.set_title(f"{view_name}measured depth", loc="left")
    ax_d.set_xlabel(f"{int(valid.sum())} of {n_pixels} pixels have a return"
                    + ("\n(all images cropped to them)" if cropped else ""), fontsize=9)

    _image(fig, ax_m, model, cmap="viridis", vmin=depth_lim[0], vmax=depth_lim[1],
           label=f"depth ({unit})", extend="both")
    ax_m.set_title(f"{view_name}fitted model's depth", loc="left")
    missed = int(np.sum(valid & ~np.isfinite(model)))
    ax_m.set_xlabel(f"the model misses {missed} measured pixels", fontsize=9)

    res = (depth - model) * mm
    _image(fig, ax_r, res, cmap="RdBu_r", vmin=-res_lim, vmax=res_lim,
           label="measured - model (mm)", extend="both")
    ax_r.set_title(f"{view_name}residual", loc="left")
    both = np.isfinite(res) & inliers
    rms = float(np.sqrt(np.mean(res[both] ** 2))) if both.any() else float("nan")
    if both.any():
        ax_r.set_xlabel(f"inlier rms {rms:.3g} mm\ncolour scale \u00b1{res_lim:.3g} mm "
                        "(98th percentile)", fontsize=9)
    else:
        ax_r.set_xlabel("the model hits no inlier pixel", fontsize=9)

    # 0 no return, 1 outlier, 2 inlier
    cats = np.where(~valid, 0, np.where(inliers, 2, 1)).astype(float)
    colours = [_NAN_GREY, "#d7301f", "#2c7fb8"]
    ax_i.imshow(cats, cmap=mpl.colors.ListedColormap(colours), vmin=-0.5, vmax=2.5,
                interpolation="nearest")
    ax_i.set_xticks([])
    ax_i.set_yticks([])
    n_in = int(np.sum(valid & inliers))
    frac = n_in / max(int(valid.sum()), 1)
    ax_i.set_title(f"{view_name}inlier mask", loc="left")
    ax_i.set_xlabel(f"{n_in} inliers, {frac:.1%} of the returns", fontsize=9)
    ax_i.legend(handles=[Patch(color=c, label=n) for c, n in
                         zip(colours[::-1], ("inlier", "outlier", "no return"))],
                loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False,
                borderaxespad=0)


def _draw_3d(ax, scan: Scan, result: FitResult, points: np.ndarray, inl: np.ndarray):
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    rng = np.random.default_rng(0)
    total = shown = len(points)
    if len(points) > _MAX_POINTS:
        shown = _MAX_POINTS
        keep = rng.choice(len(points), _MAX_POINTS, replace=False)
        points, inl = points[keep], inl[keep]
    # The view box: the measured points, widened to take in the torus unless the
    # torus is far larger (a failed fit), when the points stay readable.
    lo, hi = (np.percentile(points, [1, 99], axis=0) if len(points) else
              (np.zeros(3) - 1, np.zeros(3) + 1))
    mid, half = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, 1e-6) * 1.15
    torus = result.torus
    c = np.asarray(torus.center, np.float64)
    reach = float(torus.R + max(torus.r1, torus.r2))
    t_lo, t_hi = c - reach, c + reach
    u_lo, u_hi = np.minimum(mid - half, t_lo), np.maximum(mid + half, t_hi)
    clipped = float(np.max(u_hi - u_lo)) / 2 > 4 * half
    if not clipped:
        mid, half = (u_lo + u_hi) / 2, float(np.max(u_hi - u_lo)) / 2 * 1.05
    box_lo, box_hi = mid - half, mid + half

    mesh = torus_mesh(torus, major_sections=_MESH_MAJOR, minor_sections=_MESH_MINOR)
    tri = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]
    inside = np.all((tri >= box_lo) & (tri <= box_hi), axis=(1, 2))
    # Drawn in this order, the mesh over the points: the wireframe shows where the
    # fit runs, the points show through its faint faces.
    ax.computed_zorder = False
    if len(points):
        ax.scatter(*points[inl].T, s=1.2, c="#2c7fb8", alpha=0.6, depthshade=False, zorder=1)
        if (~inl).any():
            ax.scatter(*points[~inl].T, s=5, c="#d7301f", marker="x", linewidths=0.6,
                       depthshade=False, zorder=1)
    ax.add_collection3d(Poly3DCollection(
        tri[inside], facecolor=(0.95, 0.6, 0.1, 0.06), edgecolor=(0.8, 0.35, 0.0, 0.5),
        linewidth=0.4, zorder=2,
    ))
    ax.set_xlim(box_lo[0], box_hi[0])
    ax.set_ylim(box_lo[1], box_hi[1])
    ax.set_zlim(box_lo[2], box_hi[2])
    ax.set_box_aspect((1, 1, 1), zoom=0.92)
    for set_label, name in ((ax.set_xlabel, "x"), (ax.set_ylabel, "y"), (ax.set_zlabel, "z")):
        set_label(f"{name} ({scan.unit})", fontsize=8, labelpad=2)
    ax.tick_params(labelsize=7, pad=0)
    # Look from the first camera's side, turned 30 degrees and at most 55 degrees
    # from the horizon, so depth shows and no axis is seen end-on.
    rot = np.asarray(scan.camera.rotation, np.float64).reshape(-1, 3, 3)[0]
    back = -rot[:, 2]
    elev = float(np.clip(math.degrees(math.asin(np.clip(back[2], -1, 1))), -55, 55))
    azim = math.degrees(math.atan2(back[1], back[0])) + 30
    ax.view_init(elev=elev, azim=azim)
    note = "\n(cut to the data's box: the torus is far larger)" if clipped else ""
    sub = f"{shown} of {total} points" if shown < total else f"{total} points"
    ax.set_title(f"fitted torus (orange mesh) over the measured points\n({sub}: blue inliers, "
                 f"red \u00d7 outliers){note}", loc="left", fontsize=11)


def save_report(path: str | os.PathLike, scan: Scan, result: FitResult, *,
                title: str | None = None) -> Path:
    """Draw a fit report of one scan as a PNG (the panels are listed in the module docstring).

    Arguments:
        path: the PNG to write (``.png`` is appended if missing; parent
            folders are made).
        scan: the :class:`~torusfit.io.Scan` that was fitted, one view
            ``(H, W)`` or several ``(V, H, W)`` (one row per view, at most
            :data:`MAX_VIEWS`).
        result: its :class:`~torusfit.FitResult` (``torusfit.fit_scan(scan)``),
            whose ``inliers`` have the scan's depth shape.
        title: the heading; default the scan's preset or description.

    Returns:
        The path written: a PNG :data:`WIDTH_PX` pixels wide and
        :func:`report_height_px` ``(views)`` high.

    Raises:
        ValueError: ``scan`` or ``result`` is not what it should be, or they do
            not belong together (shapes differ, a batched result).
    """
    _check(scan, result)
    from matplotlib.figure import Figure
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    path = Path(path)
    if path.suffix.lower() != ".png":
        path = path.with_name(path.name + ".png")

    depth = np.asarray(scan.depth, np.float64)
    inliers = np.asarray(result.inliers, bool)
    model = _model_depth(scan, result.torus)
    if depth.ndim == 2:
        depth, model, inliers = depth[None], model[None], inliers[None]
    n_views = depth.shape[0]
    shown = min(n_views, MAX_VIEWS)
    mm = UNITS[scan.unit] / UNITS["mm"]

    # Colour limits from the inliers, so outliers and flying pixels do not set them.
    use = inliers & np.isfinite(depth)
    depth_lim = _robust_range(depth[use] if use.sum() >= 10 else depth)
    res = np.abs(depth - model) * mm
    finite = np.isfinite(res)
    res = res[finite & inliers] if (finite & inliers).sum() >= 10 else res[finite]
    res_lim = float(np.percentile(res, 98)) if res.size else 1.0
    res_lim = res_lim if res_lim > 0 else 1.0

    height_in = report_height_px(n_views) / DPI
    fig = Figure(figsize=(WIDTH_PX / DPI, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    fig.get_layout_engine().set(h_pad=0.06, w_pad=0.06, hspace=0.04, wspace=0.04)
    heights = [_ROW_IN] * shown + [_BOTTOM_IN]
    grid = fig.add_gridspec(shown + 1, 4, height_ratios=heights)

    for v in range(shown):
        axes = [fig.add_subplot(grid[v, j]) for j in range(4)]
        name = f"view {v}: " if n_views > 1 else ""
        _draw_view(fig, axes, depth[v], model[v], inliers[v], unit=scan.unit, mm=mm,
                   depth_lim=depth_lim, res_lim=res_lim, view_name=name)

    valid = np.isfinite(depth)
    o, d = scan.rays()
    o = np.asarray(o, np.float64).reshape(depth.shape + (3,))
    d = np.asarray(d, np.float64).reshape(depth.shape + (3,))
    points = (o + depth[..., None] * d)[valid]
    ax3 = fig.add_subplot(grid[shown, :2], projection="3d")
    _draw_3d(ax3, scan, result, points, inliers[valid])

    ax_t = fig.add_subplot(grid[shown, 2:])
    ax_t.axis("off")
    ok = bool(np.asarray(result.converged))
    status = "CONVERGED" if ok else "NOT CONVERGED"
    ax_t.text(0.0, 1.0, status, transform=ax_t.transAxes, va="top", ha="left",
              fontsize=14, fontweight="bold", color="white",
              bbox=dict(boxstyle="round,pad=0.3", fc="#1a9641" if ok else "#d7191c", ec="none"))
    table = _wrap(_summary_text(result), 92)
    truth = _truth_text(scan, result)
    if truth is not None:
        table += "\n\n" + _wrap(truth, 92)
    ax_t.text(0.0, 0.88, table, transform=ax_t.transAxes, va="top", ha="left",
              family="monospace", fontsize=9.5)

    head = title
    if head is None:
        head = scan.meta.get("description") or scan.meta.get("preset") or "torusfit fit report"
    if n_views > shown:
        head += f"  (views 0-{shown - 1} of {n_views} shown)"
    fig.suptitle(head, fontsize=14, x=0.01, ha="left")

    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    return path
