"""How far a fitted torus is from a scan's truth."""

from __future__ import annotations

import math

import numpy as np


def errors(fitted, truth) -> dict[str, float]:
    """Errors of ``fitted`` against ``truth`` (both :class:`torusfit.Torus`):
    ``center`` (distance / size, size = ``R + max(r1, r2)`` of the truth),
    ``axis`` (degrees, sign-blind), ``R``, ``r1``, ``r2`` (relative, signed).
    """
    size = float(truth.R + max(truth.r1, truth.r2))
    a = np.asarray(fitted.axis, np.float64)
    b = np.asarray(truth.axis, np.float64)
    # atan2 of the cross and dot products in float64: acos of a float32 dot
    # product cannot resolve angles below 0.02 degrees.
    axis = math.atan2(float(np.linalg.norm(np.cross(a, b))), abs(float(a @ b)))
    center = np.asarray(fitted.center, np.float64) - np.asarray(truth.center, np.float64)
    return dict(
        center=float(np.linalg.norm(center)) / size,
        axis=math.degrees(axis),
        R=float(fitted.R / truth.R) - 1,
        r1=float(fitted.r1 / truth.r1) - 1,
        r2=float(fitted.r2 / truth.r2) - 1,
    )


def format_errors(e: dict[str, float]) -> str:
    """One line for :func:`errors`' dict."""
    return (f"centre {e['center']:.2e} of the size, axis {e['axis']:.3f} deg, "
            f"R {e['R']:+.2e}, r1 {e['r1']:+.2e}, r2 {e['r2']:+.2e} (relative)")
