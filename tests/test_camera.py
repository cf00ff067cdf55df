"""The pinhole camera against hand-computed examples, and its invariants as properties."""

import math

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings

from torusfit import Camera

F64 = jnp.float64


def _rot_z(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_rays_hand_computed_identity_pose():
    cam = Camera(4, 3, F64(2.0), 4.0, 1.5, 1.0)
    o, d = cam.rays()
    assert d.shape == (3, 4, 3) and o.shape == (3, 4, 3)
    # pixel (u=3, v=0): ((3 - 1.5) / 2, (0 - 1) / 4, 1)
    np.testing.assert_allclose(d[0, 3], [0.75, -0.25, 1.0], rtol=0, atol=1e-15)
    # pixel (u=0, v=2): ((0 - 1.5) / 2, (2 - 1) / 4, 1)
    np.testing.assert_allclose(d[2, 0], [-0.75, 0.25, 1.0], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(o, 0.0)


def test_rays_hand_computed_with_pose():
    # camera turned 90 degrees about world z and moved to (1, 2, 3)
    pose = np.eye(4)
    pose[:3, :3] = _rot_z(math.pi / 2)
    pose[:3, 3] = [1.0, 2.0, 3.0]
    cam = Camera(4, 3, F64(2.0), 4.0, 1.5, 1.0, pose=pose)
    o, d = cam.rays()
    # camera (0.75, -0.25, 1) -> world (0.25, 0.75, 1) under R_z(90): (x, y) -> (-y, x)
    np.testing.assert_allclose(d[0, 3], [0.25, 0.75, 1.0], atol=1e-15)
    np.testing.assert_allclose(o[1, 2], [1.0, 2.0, 3.0], atol=0)
    # the point at z-depth 2 of that pixel
    p = cam.depth_to_points(jnp.full((3, 4), 2.0))[0, 3]
    np.testing.assert_allclose(p, [1.5, 3.5, 5.0], atol=1e-14)
    np.testing.assert_allclose(cam.pose, pose, atol=1e-15)
    np.testing.assert_allclose(cam.K, [[2.0, 0, 1.5], [0, 4.0, 1.0], [0, 0, 1]])


def test_unit_rays_give_range():
    cam = Camera(4, 3, F64(2.0), 4.0, 1.5, 1.0)
    _, d = cam.rays(unit=True)
    np.testing.assert_allclose(jnp.linalg.norm(d, axis=-1), 1.0, atol=1e-15)
    # pixel (3, 0) has range sqrt(0.75^2 + 0.25^2 + 1) per unit z-depth
    z = 2.0
    r = z * math.sqrt(0.75**2 + 0.25**2 + 1)
    depth = jnp.zeros((3, 4)).at[0, 3].set(r)
    np.testing.assert_allclose(
        cam.depth_to_points(depth, kind="range")[0, 3], [1.5, -0.5, 2.0], atol=1e-14
    )


def test_look_at_hand_computed():
    # looking along world +x with z up: right is -y, down is -z (OpenCV axes)
    cam = Camera.look_at([0.0, 0, 0], [5.0, 0, 0], [0.0, 0, 1], width=5, height=3, fx=F64(10.0))
    np.testing.assert_allclose(cam.rotation, [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-15)
    assert float(cam.cx) == 2.0 and float(cam.cy) == 1.0 and float(cam.fy) == 10.0
    _, d = cam.rays()
    np.testing.assert_allclose(d[1, 2], [1.0, 0.0, 0.0], atol=1e-15)  # centre pixel
    np.testing.assert_allclose(d[1, 4], [1.0, -0.2, 0.0], atol=1e-15)  # two pixels right
    np.testing.assert_allclose(d[0, 2], [1.0, 0.0, 0.1], atol=1e-15)  # one pixel up


def test_look_at_hfov_is_edge_to_edge():
    hfov = math.radians(45.0)
    cam = Camera.look_at([0.0, 0, 0], [0.0, 0, 1], [0.0, -1, 0], width=160, height=120, hfov=hfov)
    np.testing.assert_allclose(float(cam.fx), 80 / math.tan(hfov / 2), rtol=1e-6)
    # the left edge of pixel 0 is at u = -0.5
    x_edge = (-0.5 - float(cam.cx)) / float(cam.fx)
    np.testing.assert_allclose(math.atan(-x_edge), hfov / 2, rtol=1e-6)


def test_views_batch():
    eyes = np.array([[2.0, 0, 0.5], [0, 2.0, 0.5], [-2.0, 0, 0.5]])
    cams = Camera.look_at(eyes, np.zeros(3), [0.0, 0, 1], width=6, height=4, fx=F64(5.0))
    assert cams.batch_shape == (3,)
    o, d = cams.rays()
    assert o.shape == d.shape == (3, 4, 6, 3)
    for k in range(3):
        one = Camera.look_at(eyes[k], np.zeros(3), [0.0, 0, 1], width=6, height=4, fx=F64(5.0))
        ok, dk = one.rays()
        np.testing.assert_allclose(d[k], dk, atol=1e-14)
        np.testing.assert_allclose(o[k], ok, atol=0)
        np.testing.assert_allclose(cams.view(k).pose, one.pose, atol=1e-15)
    pts = cams.depth_to_points(jnp.ones((3, 4, 6)))
    assert pts.shape == (3, 4, 6, 3)
    uv, z = cams.project(pts)
    assert uv.shape == (3, 4, 6, 2)
    np.testing.assert_allclose(z, 1.0, atol=1e-13)


def test_from_intrinsics_round_trip():
    K = np.array([[500.0, 0, 319.5], [0, 510.0, 239.5], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, :3] = _rot_z(0.3)
    pose[:3, 3] = [0.1, -0.2, 0.3]
    cam = Camera.from_intrinsics(K, 640, 480, pose=pose)
    np.testing.assert_allclose(cam.K, K)
    np.testing.assert_allclose(cam.pose, pose, atol=1e-15)


def test_camera_is_a_pytree():
    cam = Camera.look_at([0.0, 0, -1], [0.0, 0, 0], [0.0, -1, 0], width=8, height=6, fx=F64(4.0))
    d = jax.jit(lambda c: c.rays()[1])(cam)
    np.testing.assert_allclose(d, cam.rays()[1])
    leaves = jax.tree_util.tree_leaves(cam)
    assert len(leaves) == 6  # width and height are static


def test_default_dtype_is_float32_when_inputs_are():
    cam = Camera(4, 3, *(np.float32(x) for x in (2.0, 2.0, 1.5, 1.0)))
    assert cam.rays()[1].dtype == jnp.float32


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(width=0), "width"),
        (dict(fx=-1.0), "fx"),
        (dict(fy=float("nan")), "fy"),
        (dict(rotation=np.diag([1.0, 1.0, -1.0])), "rotation"),
        (dict(rotation=2 * np.eye(3)), "rotation"),
        (dict(pose=np.ones((3, 4))), "pose"),
        (dict(pose=np.ones((4, 4))), "pose"),
    ],
)
def test_invalid_camera_names_the_field(kwargs, field):
    args = dict(width=4, height=3, fx=2.0, fy=2.0, cx=1.5, cy=1.0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=field):
        Camera(**args)


def test_complex_values_raise_naming_the_field():
    with pytest.raises(TypeError, match="Camera.fx"):
        Camera(width=4, height=3, fx=2.0 + 1j, fy=2.0, cx=1.5, cy=1.0)
    with pytest.raises(TypeError, match="eye"):
        Camera.look_at([0.0, 0, 1j], [0.0, 0, 1], [0.0, 1, 0], width=4, height=3, fx=2.0)


def test_look_at_rejects_parallel_up():
    with pytest.raises(ValueError, match="parallel"):
        Camera.look_at([0.0, 0, 0], [0.0, 0, 1], [0.0, 0, 1], width=4, height=3, fx=2.0)
    with pytest.raises(ValueError, match="fx= or hfov="):
        Camera.look_at([0.0, 0, 0], [0.0, 0, 1], [0.0, 1, 0], width=4, height=3)


unit3 = st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: 0.2 < np.linalg.norm(v))


@settings(max_examples=25, deadline=None)
@given(
    eye=st.tuples(*[st.floats(-5, 5)] * 3),
    view=unit3,
    up=unit3,
    fx=st.floats(20, 400),
    aspect=st.floats(0.5, 2.0),
    cxy=st.tuples(st.floats(-2, 10), st.floats(-2, 8)),
)
def test_project_inverts_depth_to_points(eye, view, up, fx, aspect, cxy):
    eye, view, up = (np.asarray(v, np.float64) for v in (eye, view, up))
    view = view / np.linalg.norm(view)
    up = up / np.linalg.norm(up)
    if abs(view @ up) > 0.95:
        up = np.cross(view, up + np.array([0.3, -0.2, 0.1]))
    cam = Camera.look_at(eye, eye + view, up, width=9, height=7, fx=F64(fx), fy=fx * aspect,
                         cx=cxy[0], cy=cxy[1])
    rng = np.random.default_rng(0)
    z = rng.uniform(0.1, 10.0, (7, 9))
    uv, zz = cam.project(cam.depth_to_points(z))
    u, v = np.meshgrid(np.arange(9.0), np.arange(7.0))
    np.testing.assert_allclose(zz, z, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(uv[..., 0], u, atol=1e-9)
    np.testing.assert_allclose(uv[..., 1], v, atol=1e-9)
    # the pose is a rigid motion: ranges do not depend on it
    o, d = cam.rays(unit=True)
    p = cam.depth_to_points(z * np.linalg.norm(cam.pixel_directions(), axis=-1), kind="range")
    np.testing.assert_allclose(jnp.linalg.norm(p - o, axis=-1),
                               z * np.linalg.norm(cam.pixel_directions(), axis=-1), rtol=1e-12)
