"""Scene presets in real units (metres), each with its camera stated, and random scenes.

Every preset is a function ``preset(rng, *, background=False, resolution=None)``
returning a :class:`~data_synth.Scene` drawn from ``rng``; ``background`` adds
the supporting surface (table, floor or wall) the object would sit against,
and ``resolution`` overrides the sensor's ``(width, height)`` at the same field
of view.

=============  =================================  ==========================================
preset         object                             camera
=============  =================================  ==========================================
pipe_elbow     90-degree circular segment,        160 x 120, 45 deg horizontal FOV,
               R 0.10-0.25 m, r 0.2-0.45 R        0.8-1.5 m away; Kinect noise
o_ring         R 15-50 mm, cord r 0.05-0.12 R,    320 x 240, 65 deg (close-range
               lying on a table                   structured light), 0.15-0.3 m; 0.2 mm noise
tyre           R 0.26-0.32 m, elliptical section  320 x 240, 58 deg (Kinect v1 QVGA),
               r1 0.05-0.08 m, r2 1.3-1.8 r1,     1.5-3 m; Kinect noise
               standing on the floor
donut          R 35-45 mm, r 18-25 mm, on a       320 x 240, 58 deg (Kinect v1 QVGA),
               plate                              0.5-0.8 m; Kinect noise
elliptical     R 0.1-0.3 m, r2 / r1 in            160 x 120, 58 deg, 3-5 sizes away;
               [0.4, 0.7] or [1.5, 2.5]           1 mm Gaussian noise
random         R 0.05-0.5 m, r1 0.1-0.6 R,        80 x 60, 40-70 deg, 2.5-5 sizes away;
               elliptical 30%, segment 30%        1 mm Gaussian noise
=============  =================================  ==========================================
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from torusfit import Camera, Torus

from ._noise import Dropout, FlyingPixels, GaussianNoise, KinectNoise, Outliers
from ._scene import Plane, Scene


@dataclasses.dataclass(frozen=True)
class Sensor:
    """A depth camera's stated resolution and horizontal field of view."""

    name: str
    width: int
    height: int
    hfov_deg: float

    def at(self, resolution) -> "Sensor":
        if resolution is None:
            return self
        w, h = (int(x) for x in resolution)
        return dataclasses.replace(self, width=w, height=h)

    def camera(self, eye, target, up) -> Camera:
        eye, target = np.asarray(eye, np.float64), np.asarray(target, np.float64)
        up = np.asarray(up, np.float64)
        view = (target - eye) / np.linalg.norm(target - eye, axis=-1, keepdims=True)
        if np.any(np.abs(np.sum(view * up, -1)) > 0.98):
            raise ValueError("camera up is parallel to the view")
        return Camera.look_at(eye, target, up, width=self.width, height=self.height,
                              hfov=math.radians(self.hfov_deg))


PIPE_SENSOR = Sensor("depth camera", 160, 120, 45.0)
CLOSE_RANGE = Sensor("close-range structured light", 320, 240, 65.0)
KINECT_QVGA = Sensor("Kinect v1 (QVGA)", 320, 240, 58.0)
SMALL_SENSOR = Sensor("depth camera", 160, 120, 58.0)
TEST_SENSOR = Sensor("test camera", 80, 60, 55.0)


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def random_unit(rng) -> np.ndarray:
    """A direction uniform on the sphere."""
    while True:
        v = rng.normal(size=3)
        n = np.linalg.norm(v)
        if n > 1e-6:
            return v / n


def random_perpendicular(axis, rng) -> np.ndarray:
    """A unit vector perpendicular to ``axis``, uniform in angle."""
    while True:
        v = np.cross(axis, random_unit(rng))
        n = np.linalg.norm(v)
        if n > 1e-3:
            return v / n


def _view_from_axis(axis, angle, rng) -> np.ndarray:
    """A unit viewing direction making ``angle`` with ``-axis`` (looking onto the ring)."""
    side = random_perpendicular(axis, rng)
    return _unit(-math.cos(angle) * np.asarray(axis) + math.sin(angle) * side)


def _up_for(view) -> np.ndarray:
    z = np.array([0.0, 0.0, 1.0])
    return z if abs(view @ z) < 0.95 else np.array([0.0, 1.0, 0.0])


def _segment_centroid(torus: Torus) -> np.ndarray:
    C = np.asarray(torus.center, np.float64)
    if not torus.is_segment:
        return C
    A = np.asarray(torus.axis, np.float64)
    e1 = np.asarray(torus.ref_dir, np.float64)
    e2 = np.cross(A, e1)
    s = float(torus.sweep)
    mid = math.cos(s / 2) * e1 + math.sin(s / 2) * e2
    return C + float(torus.R) * math.sin(s / 2) / (s / 2) * mid


def pipe_elbow(rng, *, background: bool = False, resolution=None) -> Scene:
    """A 90-degree pipe elbow seen by a 160 x 120, 45-degree camera 0.8-1.5 m away."""
    R = rng.uniform(0.10, 0.25)
    r = rng.uniform(0.2, 0.45) * R
    axis = random_unit(rng)
    ref = random_perpendicular(axis, rng)
    torus = Torus.circular(rng.uniform(-0.2, 0.2, 3), axis, R, r, ref_dir=ref, sweep=math.pi / 2)
    target = _segment_centroid(torus)
    view = _view_from_axis(axis, math.radians(rng.uniform(15, 70)), rng)
    dist = rng.uniform(0.8, 1.5)
    eye = target - dist * view
    sensor = PIPE_SENSOR.at(resolution)
    occ = (Plane(target + (0.6 + rng.uniform(0, 0.4)) * view, -view),) if background else ()
    return Scene(
        torus=torus,
        camera=sensor.camera(eye, target, _up_for(view)),
        occluders=occ,
        noise=(FlyingPixels(0.5), KinectNoise(), Outliers(0.005), Dropout(0.01)),
        name="pipe_elbow",
        description=f"90-degree pipe elbow, {sensor.name} {sensor.width}x{sensor.height}, "
        f"{sensor.hfov_deg:g} deg HFOV, {dist:.2f} m",
    )


def _on_table(torus_R, r1, r2, rng, elevation_deg, dist_range, sensor, background, noise, name,
              what, ref=None):
    """A torus lying flat on a table (z = 0), seen from above at an elevation angle."""
    axis = np.array([0.0, 0.0, 1.0])
    centre = np.array([*rng.uniform(-0.05, 0.05, 2), r2])
    torus = Torus(centre, axis, torus_R, r1, r2)
    elev = math.radians(rng.uniform(*elevation_deg))
    heading = rng.uniform(0, 2 * math.pi)
    horiz = np.array([math.cos(heading), math.sin(heading), 0.0])
    view = _unit(math.cos(elev) * horiz - math.sin(elev) * axis)
    dist = rng.uniform(*dist_range)
    target = centre + rng.uniform(-0.1, 0.1, 3) * torus_R
    eye = target - dist * view
    occ = (Plane([0.0, 0.0, 0.0], axis),) if background else ()
    return Scene(
        torus=torus,
        camera=sensor.camera(eye, target, axis),
        occluders=occ,
        noise=noise,
        name=name,
        description=f"{what}, {sensor.name} {sensor.width}x{sensor.height}, "
        f"{sensor.hfov_deg:g} deg HFOV, {dist:.2f} m",
    )


def o_ring(rng, *, background: bool = False, resolution=None) -> Scene:
    """An O-ring on a table, close-range sensor (320 x 240, 65 deg) 0.15-0.3 m away."""
    R = rng.uniform(0.015, 0.05)
    r = rng.uniform(0.05, 0.12) * R
    return _on_table(R, r, r, rng, (35, 75), (0.15, 0.3), CLOSE_RANGE.at(resolution), background,
                     (GaussianNoise(0.0002), Dropout(0.01)), "o_ring", "O-ring on a table")


def donut(rng, *, background: bool = False, resolution=None) -> Scene:
    """A donut on a plate, Kinect v1 (320 x 240, 58 deg) 0.5-0.8 m away."""
    R = rng.uniform(0.035, 0.045)
    r = rng.uniform(0.018, 0.025)
    return _on_table(R, r, r, rng, (30, 75), (0.5, 0.8), KINECT_QVGA.at(resolution), background,
                     (FlyingPixels(0.5), KinectNoise(), Dropout(0.01)), "donut", "donut on a plate")


def tyre(rng, *, background: bool = False, resolution=None) -> Scene:
    """A car tyre standing on the floor, Kinect v1 (320 x 240, 58 deg) 1.5-3 m away."""
    R = rng.uniform(0.26, 0.32)
    r1 = rng.uniform(0.05, 0.08)  # half the sidewall height
    r2 = r1 * rng.uniform(1.3, 1.8)  # half the section width
    heading = rng.uniform(0, 2 * math.pi)
    axis = np.array([math.cos(heading), math.sin(heading), 0.0])
    centre = np.array([*rng.uniform(-0.1, 0.1, 2), R + r1])
    torus = Torus(centre, axis, R, r1, r2)
    # look at the side wall from 20-70 degrees off the axis, slightly from above
    off = math.radians(rng.uniform(20, 70)) * rng.choice([-1, 1])
    horiz = np.array([math.cos(heading + off), math.sin(heading + off), 0.0])
    elev = math.radians(rng.uniform(5, 30))
    view = _unit(-(math.cos(elev) * horiz) - math.sin(elev) * np.array([0, 0, 1.0]))
    dist = rng.uniform(1.5, 3.0)
    eye = centre - dist * view
    sensor = KINECT_QVGA.at(resolution)
    occ = (Plane([0.0, 0.0, 0.0], [0.0, 0.0, 1.0]),) if background else ()
    return Scene(
        torus=torus,
        camera=sensor.camera(eye, centre, [0.0, 0.0, 1.0]),
        occluders=occ,
        noise=(FlyingPixels(0.5), KinectNoise(), Dropout(0.02)),
        name="tyre",
        description=f"tyre on the floor, {sensor.name} {sensor.width}x{sensor.height}, "
        f"{sensor.hfov_deg:g} deg HFOV, {dist:.2f} m",
    )


def _general_view(torus: Torus, rng, sensor: Sensor, dist_sizes, jitter=0.15):
    size = float(torus.size)
    target = _segment_centroid(torus) + rng.uniform(-jitter, jitter, 3) * size
    view = _view_from_axis(np.asarray(torus.axis), math.radians(rng.uniform(10, 80)), rng)
    dist = rng.uniform(*dist_sizes) * size
    return sensor.camera(target - dist * view, target, _up_for(view)), dist


def elliptical(rng, *, background: bool = False, resolution=None) -> Scene:
    """A torus with a clearly elliptical section, 160 x 120 at 58 deg, 3-5 sizes away."""
    R = rng.uniform(0.1, 0.3)
    r1 = rng.uniform(0.15, 0.4) * R
    ratio = rng.uniform(0.4, 0.7) if rng.random() < 0.5 else rng.uniform(1.5, 2.5)
    r2 = min(ratio * r1, 0.9 * R)
    torus = Torus(rng.uniform(-0.2, 0.2, 3), random_unit(rng), R, r1, r2)
    sensor = SMALL_SENSOR.at(resolution)
    camera, dist = _general_view(torus, rng, sensor, (3.0, 5.0))
    occ = ()
    if background:
        view = np.asarray(camera.rotation)[:, 2]
        occ = (Plane(np.asarray(torus.center) + 1.5 * float(torus.size) * view, -view),)
    return Scene(
        torus=torus, camera=camera, occluders=occ, noise=(GaussianNoise(0.001),),
        name="elliptical",
        description=f"elliptical-section torus, {sensor.name} {sensor.width}x{sensor.height}, "
        f"{sensor.hfov_deg:g} deg HFOV, {dist:.2f} m",
    )


def random_scene(rng, *, background: bool = False, resolution=None, segment_prob: float = 0.3,
                 elliptical_prob: float = 0.3) -> Scene:
    """A random torus (sometimes elliptical, sometimes a segment) and pose, 80 x 60 camera."""
    R = rng.uniform(0.05, 0.5)
    r1 = rng.uniform(0.1, 0.6) * R
    r2 = r1 * (rng.uniform(0.5, 1.6) if rng.random() < elliptical_prob else 1.0)
    r2 = min(r2, 0.95 * R)
    axis = random_unit(rng)
    seg = {}
    if rng.random() < segment_prob:
        seg = dict(ref_dir=random_perpendicular(axis, rng),
                   sweep=rng.uniform(math.pi / 3, 2 * math.pi))
    torus = Torus(rng.uniform(-1, 1, 3), axis, R, r1, r2, **seg)
    sensor = dataclasses.replace(TEST_SENSOR, hfov_deg=rng.uniform(40, 70)).at(resolution)
    camera, dist = _general_view(torus, rng, sensor, (2.5, 5.0))
    occ = ()
    if background:
        view = np.asarray(camera.rotation)[:, 2]
        occ = (Plane(np.asarray(torus.center) + 1.5 * float(torus.size) * view, -view),)
    return Scene(
        torus=torus, camera=camera, occluders=occ, noise=(GaussianNoise(0.001),),
        name="random",
        description=f"random torus, {sensor.width}x{sensor.height}, {sensor.hfov_deg:.1f} deg "
        f"HFOV, {dist:.2f} m",
    )


PRESETS = {
    "pipe_elbow": pipe_elbow,
    "o_ring": o_ring,
    "tyre": tyre,
    "donut": donut,
    "elliptical": elliptical,
    "random": random_scene,
}
