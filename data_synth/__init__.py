"""data_synth: seeded synthetic depth scans of tori, rendered exactly with torusfit.intersect.

A user of torusfit, not a part of it. Scenes are in metres::

    import data_synth
    scan = data_synth.synth("pipe_elbow", seed=0)          # a torusfit.io.Scan
    torusfit.io.save_scan("elbow.npz", scan)

or from the shell: ``python -m data_synth render pipe_elbow --seed 0 -o elbow.npz``.
"""

from ._noise import (
    Dropout as Dropout,
    FlyingPixels as FlyingPixels,
    GaussianNoise as GaussianNoise,
    KinectNoise as KinectNoise,
    Outliers as Outliers,
    apply_noise as apply_noise,
    noise_from_dict as noise_from_dict,
)
from ._presets import (
    PRESETS as PRESETS,
    Sensor as Sensor,
    donut as donut,
    elliptical as elliptical,
    o_ring as o_ring,
    pipe_elbow as pipe_elbow,
    random_scene as random_scene,
    tyre as tyre,
)
from ._errors import errors as errors, format_errors as format_errors
from ._render import render as render, render_clean as render_clean
from ._scene import (
    Box as Box,
    Plane as Plane,
    Scene as Scene,
    board_hiding as board_hiding,
    occluder_from_dict as occluder_from_dict,
)
from ._synth import make_scene as make_scene, multi_view as multi_view, synth as synth
from ._cli import main as main
