"""torusfit: exact, differentiable ray-torus intersection and torus fitting in JAX."""

from ._intersect import Hit as Hit, intersect as intersect
from ._raycast import raycast as raycast
from ._torus import Torus as Torus
from ._camera import Camera as Camera
from . import io as io

__version__ = "0.1.0"
