"""FitResult: the fitted torus, its uncertainty and the solver's status."""

from __future__ import annotations

import equinox as eqx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from .._torus import Torus
from ._params import param_names

# torusfit's own checks, as bits of FitResult.flags.
FLAG_TOO_FEW = 1
FLAG_DEGENERATE_START = 2
FLAG_ILL_CONDITIONED = 4
FLAG_FEW_INLIERS = 8
FLAG_NOT_FINITE = 16
FLAG_MISMATCH = 32
FLAG_AMBIGUOUS = 64
FLAG_NOT_CIRCULAR = 128
_FLAG_MESSAGES = {
    FLAG_TOO_FEW: "fewer than 50 valid measurements",
    FLAG_DEGENERATE_START: "the data does not look like a torus (the automatic start is degenerate)",
    FLAG_ILL_CONDITIONED: "the parameters are not determined by the data (a plane, sphere or cylinder?)",
    FLAG_FEW_INLIERS: "fewer than half of the measurements are inliers",
    FLAG_NOT_FINITE: "non-finite result",
    FLAG_MISMATCH: (
        "the residuals are several times the depth noise between neighbouring pixels: "
        "the fitted torus does not explain the data (a wrong start?)"
    ),
    FLAG_AMBIGUOUS: (
        "another minimum far from this one fits the data about as well (a short arc of the ring): "
        "the parameters are ambiguous and the standard errors understate their uncertainty"
    ),
    FLAG_NOT_CIRCULAR: (
        "the section is not circular: the residuals reject r1 == r2 by a score test (more than 6 standard "
        "errors), so the circular fit and its standard errors are off: fit with model='elliptical'"
    ),
}


class FitResult(eqx.Module):
    """The result of :func:`torusfit.fit` and its relatives.

    Conventions:
        - Units are those of the input (metres in, metres out).
        - The axis sign: ``A`` and ``-A`` are the same torus; the fit returns
          the one that points towards the first measurement's ray origin
          (for a depth camera: the first camera), ``A . (o - C) >= 0``.
        - ``covariance`` and ``stderr`` are in the basis ``names``: the centre
          ``cx, cy, cz``; the axis as two small rotation angles (radians)
          towards ``e1, e2`` of :func:`torusfit._fit._params.tangent_basis`
          at the fitted axis; then ``R, r1`` (and ``r2`` for the elliptical
          model). The noise variance is the inliers' ``sum r^2 / (n - p)``
          (``scale`` is its square root), the Jacobian the exact depth (or
          distance) Jacobian at the solution over the inliers whose rays the
          fitted torus crosses (a ray it misses predicts no depth; every
          point of a point cloud has a distance).

    Fields:
        torus: the fitted :class:`Torus`.
        covariance: ``(P, P)``; stderr: ``(P,)`` (square roots of its diagonal).
        converged: the solver succeeded and no check below failed.
        status: the optimistix ``RESULTS`` index of the last solve.
        flags: torusfit's checks that failed (bits; see ``message``).
        iterations: solver steps in all stages.
        rms: root mean square residual of the inliers.
        scale: the robust noise scale.
        inliers: mask in the shape of the measurements.
        seconds: wall time of the call (NaN inside ``jit``).
        model: ``"circular"`` or ``"elliptical"``.
    """

    torus: Torus
    covariance: Float[Array, "P P"]
    stderr: Float[Array, " P"]
    converged: Bool[Array, ""]
    status: Int[Array, ""]
    flags: Int[Array, ""]
    iterations: Int[Array, ""]
    rms: Float[Array, ""]
    scale: Float[Array, ""]
    inliers: Bool[Array, "..."]
    seconds: Float[Array, ""]
    model: str = eqx.field(static=True, default="circular")

    @property
    def names(self) -> tuple[str, ...]:
        """The parameters of ``stderr`` and ``covariance``, in their order."""
        return param_names(self.model == "elliptical")

    @property
    def message(self) -> str:
        """The solver's own message, followed by any failed check."""
        parts = []
        status = np.asarray(self.status)
        flags = np.asarray(self.flags)
        if status.ndim == 0:
            parts.append(optx.RESULTS._index_to_message[int(status)] or "solver converged")
            parts += [m for bit, m in _FLAG_MESSAGES.items() if int(flags) & bit]
            return "; ".join(parts)
        return "batched result: see each element"

    def summary(self) -> str:
        """Print and return a table of the fitted parameters with standard errors."""
        t = self.torus
        se = np.asarray(self.stderr, np.float64)
        names = self.names
        rows = [("cx", t.center[0]), ("cy", t.center[1]), ("cz", t.center[2])]
        lines = [f"torusfit {self.model} fit: converged={bool(self.converged)} ({self.message})",
                 f"  {'parameter':<14}{'value':>16}{'std. error':>14}"]
        for (name, value), err in zip(rows, se[:3]):
            lines.append(f"  {name:<14}{float(value):>16.6g}{err:>14.3g}")
        for i, c in enumerate("xyz"):
            lines.append(f"  {'axis_' + c:<14}{float(t.axis[i]):>16.6g}{'':>14}")
        for name, err in zip(names[3:5], se[3:5]):
            lines.append(f"  {name + ' (rad)':<14}{'':>16}{err:>14.3g}")
        radii = [("R", t.R), ("r1", t.r1)] + ([("r2", t.r2)] if self.model == "elliptical" else [])
        for (name, value), err in zip(radii, se[5:]):
            lines.append(f"  {name:<14}{float(value):>16.6g}{err:>14.3g}")
        n_in = int(np.sum(np.asarray(self.inliers)))
        lines.append(
            f"  rms {float(self.rms):.3g}, noise scale {float(self.scale):.3g}, inliers {n_in} "
            f"of {np.asarray(self.inliers).size}, {int(self.iterations)} steps, "
            f"{float(self.seconds):.3f} s"
        )
        text = "\n".join(lines)
        print(text)
        return text
