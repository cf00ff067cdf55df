"""Depth-sensor noise models, applied to z-depth images in metres (NaN = no return).

Each model is a frozen dataclass with ``apply(depth, label, rng)`` (``depth`` and
``label`` of shape ``V + (H, W)``, ``rng`` a ``numpy.random.Generator``) and
``to_dict()``; :func:`apply_noise` runs a pipeline in order, so a scan is
reproducible from its seed.
"""

from __future__ import annotations

import dataclasses

import numpy as np


def _check_fraction(name: str, p: float) -> None:
    if not 0 <= p <= 1:
        raise ValueError(f"{name} must be in [0, 1], got {p!r}")


@dataclasses.dataclass(frozen=True)
class GaussianNoise:
    """Additive Gaussian depth noise of standard deviation ``sigma`` metres."""

    sigma: float

    def __post_init__(self):
        if not self.sigma >= 0:
            raise ValueError(f"GaussianNoise.sigma must be >= 0, got {self.sigma!r}")

    def apply(self, depth, label, rng):
        return depth + rng.normal(0.0, self.sigma, depth.shape)

    def to_dict(self) -> dict:
        return {"model": "gaussian", "sigma": self.sigma}


@dataclasses.dataclass(frozen=True)
class KinectNoise:
    """The Kinect axial noise model, then quantisation.

    ``sigma(z) = a + b (z - z0)^2`` metres with ``a = 0.0012``, ``b = 0.0019``,
    ``z0 = 0.4`` (Nguyen, Izadi & Lovell, "Modeling Kinect Sensor Noise for
    Improved 3D Reconstruction and Tracking", 3DIMPVT 2012), then depths are
    rounded to multiples of ``quantization`` (1 mm).
    """

    a: float = 0.0012
    b: float = 0.0019
    z0: float = 0.4
    quantization: float = 0.001

    def sigma(self, z):
        return self.a + self.b * (z - self.z0) ** 2

    def apply(self, depth, label, rng):
        z = depth + rng.normal(0.0, 1.0, depth.shape) * self.sigma(depth)
        if self.quantization > 0:
            z = np.round(z / self.quantization) * self.quantization
        return z

    def to_dict(self) -> dict:
        return {"model": "kinect", "a": self.a, "b": self.b, "z0": self.z0,
                "quantization": self.quantization}


@dataclasses.dataclass(frozen=True)
class Dropout:
    """A random ``fraction`` of the returns is lost (set to NaN)."""

    fraction: float

    def __post_init__(self):
        _check_fraction("Dropout.fraction", self.fraction)

    def apply(self, depth, label, rng):
        lost = rng.random(depth.shape) < self.fraction
        return np.where(lost, np.nan, depth)

    def to_dict(self) -> dict:
        return {"model": "dropout", "fraction": self.fraction}


@dataclasses.dataclass(frozen=True)
class Outliers:
    """A ``fraction`` of the returns get a wrong depth along their own ray.

    The wrong z-depth is the true one times a factor uniform in ``[low, high]``,
    so the point stays on the pixel's ray (as a multipath or mismatched
    return does).
    """

    fraction: float
    low: float = 0.5
    high: float = 1.5

    def __post_init__(self):
        _check_fraction("Outliers.fraction", self.fraction)
        if not 0 < self.low <= self.high:
            raise ValueError(f"Outliers needs 0 < low <= high, got {self.low!r}, {self.high!r}")

    def apply(self, depth, label, rng):
        bad = (rng.random(depth.shape) < self.fraction) & np.isfinite(depth)
        factor = rng.uniform(self.low, self.high, depth.shape)
        return np.where(bad, depth * factor, depth)

    def to_dict(self) -> dict:
        return {"model": "outliers", "fraction": self.fraction, "low": self.low, "high": self.high}


def _neighbours(depth: np.ndarray) -> np.ndarray:
    """The 8 neighbours of every pixel, ``(8,) + depth.shape``; the border is replicated.

    (Beyond the image is not "no return", so the frame must not make edges.)
    """
    pad = [(0, 0)] * (depth.ndim - 2) + [(1, 1), (1, 1)]
    p = np.pad(depth, pad, mode="edge")
    H, W = depth.shape[-2:]
    out = []
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            if dv or du:
                out.append(p[..., 1 + dv : 1 + dv + H, 1 + du : 1 + du + W])
    return np.stack(out)


@dataclasses.dataclass(frozen=True)
class FlyingPixels:
    """Mixed ("flying") pixels at depth edges, as time-of-flight and stereo sensors give.

    A pixel is on an edge when one of its 8 neighbours differs in depth by more
    than ``jump`` times its own depth, or has no return. Each edge pixel, with
    probability ``fraction``, takes a depth uniformly between its own and that
    neighbour's (a missing neighbour stands for a background ``tail`` times
    further away); each no-return pixel next to a return, with probability
    ``fraction / 2``, gets such a depth behind its neighbour.
    """

    fraction: float = 0.5
    jump: float = 0.05
    tail: float = 0.3

    def __post_init__(self):
        _check_fraction("FlyingPixels.fraction", self.fraction)
        if not (self.jump > 0 and self.tail > 0):
            raise ValueError("FlyingPixels.jump and .tail must be > 0")

    def apply(self, depth, label, rng):
        nb = _neighbours(depth)
        valid = np.isfinite(depth)
        far = depth * (1 + self.tail)
        other = np.where(np.isfinite(nb), nb, far)
        diff = np.abs(other - depth)
        k = np.argmax(np.where(np.isfinite(diff), diff, -1.0), axis=0)
        z_other = np.take_along_axis(other, k[None], 0)[0]
        edge = valid & (np.abs(z_other - depth) > self.jump * depth)
        w = rng.random(depth.shape)
        pick = rng.random(depth.shape)
        mixed = np.where(edge & (pick < self.fraction), depth + w * (z_other - depth), depth)
        # no-return pixels beside a return: a partial return behind the neighbour
        nb_valid = np.where(np.isfinite(nb), nb, np.inf)
        nearest = np.min(nb_valid, axis=0)
        ghost = ~valid & np.isfinite(nearest) & (pick < self.fraction / 2)
        return np.where(ghost, nearest * (1 + w * self.tail), mixed)

    def to_dict(self) -> dict:
        return {"model": "flying_pixels", "fraction": self.fraction, "jump": self.jump,
                "tail": self.tail}


_MODELS = {
    "gaussian": GaussianNoise,
    "kinect": KinectNoise,
    "dropout": Dropout,
    "outliers": Outliers,
    "flying_pixels": FlyingPixels,
}


def noise_from_dict(d: dict):
    """Rebuild a noise model from its ``to_dict()``."""
    d = dict(d)
    model = d.pop("model", None)
    if model not in _MODELS:
        raise ValueError(f"unknown noise model {model!r}; expected one of {sorted(_MODELS)}")
    return _MODELS[model](**d)


def apply_noise(models, depth: np.ndarray, label: np.ndarray, rng) -> np.ndarray:
    """Apply noise models in order to a float64 z-depth image; returns a new array.

    Depths that noise pushes to zero or below become no return.
    """
    z = np.array(depth, dtype=np.float64)
    for m in models:
        z = m.apply(z, label, rng)
    with np.errstate(invalid="ignore"):
        z[~(z > 0)] = np.nan
    return z
