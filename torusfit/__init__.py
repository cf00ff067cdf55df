"""torusfit: exact, differentiable ray-torus intersection and torus fitting in JAX."""

from ._intersect import Hit as Hit, intersect as intersect
from ._raycast import raycast as raycast
from ._sharding import use_cpu_devices as use_cpu_devices
from ._torus import Torus as Torus
from ._camera import Camera as Camera
from . import io as io

from ._distance import signed_distance as signed_distance
from ._fit._api import (
    FitWarning as FitWarning,
    fit as fit,
    fit_many as fit_many,
    fit_points as fit_points,
    fit_scan as fit_scan,
)
from ._fit._init import initial_guess as initial_guess
from ._fit._result import FitResult as FitResult
from ._fit._solve import fit_core as fit_core

__version__ = "0.1.0"
