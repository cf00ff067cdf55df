"""The pinhole depth camera: intrinsics, pose, rays and back-projection.

Conventions are OpenCV's (and Open3D's and RealSense's): the camera frame has
``x`` right, ``y`` down and ``z`` forward; integer pixel indices ``(u, v)`` (column,
row) are pixel *centres*, so the ray of pixel ``(u, v)`` is ``K^-1 [u, v, 1]``
and a calibration from those tools carries no half-pixel bias. The pose is
world-from-camera: a camera-frame point ``p`` is ``rotation @ p + translation`` in
the world, and ``translation`` is the optical centre.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._arrays import as_float, is_concrete


def _check_finite(name: str, x) -> None:
    if is_concrete(x) and not np.all(np.isfinite(np.asarray(x))):
        raise ValueError(f"Camera.{name} must be finite, got {np.asarray(x)!r}")


class Camera(eqx.Module):
    """A pinhole camera with a world-from-camera pose, optionally a batch of views.

    Fields (the float fields may share a leading batch shape ``V``, one camera
    per view; ``width`` and ``height`` are shared by all views):
        width, height: image size in pixels (static ints).
        fx, fy: ``V``, focal lengths in pixels.
        cx, cy: ``V``, principal point in pixels, in the pixel-centre
            convention (the centre of a ``W``-wide image is ``(W - 1) / 2``).
        rotation: ``V + (3, 3)``, world-from-camera rotation; its columns are the
            camera's ``x`` (right), ``y`` (down) and ``z`` (forward) axes in the world.
        translation: ``V + (3,)``, the optical centre in the world, in the
            scene's length unit.

    Construct with ``pose=`` (a ``V + (4, 4)`` world-from-camera matrix) or with
    ``rotation=`` and ``translation=``; neither is the identity pose. Concrete
    invalid values raise ``ValueError`` naming the field.
    """

    fx: Float[Array, "*V"]
    fy: Float[Array, "*V"]
    cx: Float[Array, "*V"]
    cy: Float[Array, "*V"]
    rotation: Float[Array, "*V 3 3"]
    translation: Float[Array, "*V 3"]
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)

    def __init__(
        self,
        width: int,
        height: int,
        fx: ArrayLike,
        fy: ArrayLike,
        cx: ArrayLike,
        cy: ArrayLike,
        *,
        pose: ArrayLike | None = None,
        rotation: ArrayLike | None = None,
        translation: ArrayLike | None = None,
    ):
        for name, n in (("width", width), ("height", height)):
            if isinstance(n, bool) or int(n) != n or int(n) <= 0:
                raise ValueError(f"Camera.{name} must be a positive integer, got {n!r}")
        fx, fy, cx, cy = (as_float(x, f"Camera.{n}") for x, n in zip((fx, fy, cx, cy), ("fx", "fy", "cx", "cy")))
        if pose is not None:
            if rotation is not None or translation is not None:
                raise ValueError("Camera takes either pose= or rotation=/translation=, not both")
            pose = as_float(pose, "Camera.pose")
            if pose.shape[-2:] != (4, 4):
                raise ValueError(f"Camera.pose must have shape (..., 4, 4), got {pose.shape}")
            if is_concrete(pose):
                last = np.asarray(pose)[..., 3, :]
                if not np.allclose(last, [0.0, 0.0, 0.0, 1.0], atol=1e-6):
                    raise ValueError(f"Camera.pose must have last row [0, 0, 0, 1], got {last!r}")
            rotation, translation = pose[..., :3, :3], pose[..., :3, 3]
        else:
            rotation = jnp.eye(3, dtype=fx.dtype) if rotation is None else as_float(rotation, "Camera.rotation")
            translation = (
                jnp.zeros(3, dtype=fx.dtype) if translation is None else as_float(translation, "Camera.translation")
            )
        if rotation.shape[-2:] != (3, 3):
            raise ValueError(f"Camera.rotation must have shape (..., 3, 3), got {rotation.shape}")
        if translation.shape[-1:] != (3,):
            raise ValueError(
                f"Camera.translation must have shape (..., 3), got {translation.shape}"
            )
        for name, x in (("fx", fx), ("fy", fy), ("cx", cx), ("cy", cy)):
            _check_finite(name, x)
        _check_finite("rotation", rotation)
        _check_finite("translation", translation)
        for name, x in (("fx", fx), ("fy", fy)):
            if is_concrete(x) and np.any(np.asarray(x) <= 0):
                raise ValueError(f"Camera.{name} must be > 0, got {np.asarray(x)!r}")
        if is_concrete(rotation):
            rot = np.asarray(rotation, dtype=np.float64)
            tol = 1e-4 if rotation.dtype == jnp.float32 else 1e-8
            gram = np.swapaxes(rot, -1, -2) @ rot
            if not np.allclose(gram, np.eye(3), atol=tol) or np.any(np.linalg.det(rot) < 0):
                raise ValueError("Camera.rotation must be a proper rotation (orthonormal, det +1)")
        self.fx, self.fy, self.cx, self.cy = fx, fy, cx, cy
        self.rotation, self.translation = rotation, translation
        self.width, self.height = int(width), int(height)

    # ------------------------------------------------------------------ constructors

    @classmethod
    def from_intrinsics(
        cls, K: ArrayLike, width: int, height: int, pose: ArrayLike | None = None
    ) -> "Camera":
        """A camera from a ``V + (3, 3)`` intrinsic matrix ``K`` (zero skew) and a pose."""
        K = np.asarray(K)
        if K.shape[-2:] != (3, 3):
            raise ValueError(f"Camera K must have shape (..., 3, 3), got {K.shape}")
        if not np.allclose(K[..., 0, 1], 0) or not np.allclose(K[..., 1, 0], 0) or not (
            np.allclose(K[..., 2, :], [0.0, 0.0, 1.0])
        ):
            raise ValueError(f"Camera K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K!r}")
        kw = {} if pose is None else {"pose": pose}
        return cls(width, height, K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2], **kw)

    @classmethod
    def look_at(
        cls,
        eye: ArrayLike,
        target: ArrayLike,
        up: ArrayLike = (0.0, 0.0, 1.0),
        *,
        width: int,
        height: int,
        fx: ArrayLike | None = None,
        fy: ArrayLike | None = None,
        cx: ArrayLike | None = None,
        cy: ArrayLike | None = None,
        hfov: float | None = None,
    ) -> "Camera":
        """A camera at ``eye`` looking at ``target`` with ``up`` pointing up in the image.

        Args:
            eye, target: ``V + (3,)`` world points (a batch gives several views).
            up: ``(3,)`` or ``V + (3,)``, the world direction that appears up
                (towards ``-y``) in the image; must not be parallel to the view.
            width, height: image size in pixels.
            fx, fy: focal lengths in pixels; ``fy`` defaults to ``fx``. Give
                ``fx`` or ``hfov``.
            cx, cy: principal point; default the image centre ``(W - 1) / 2``,
                ``(H - 1) / 2``.
            hfov: horizontal field of view in radians, edge to edge of the
                image: ``fx = (W / 2) / tan(hfov / 2)``.
        """
        if (fx is None) == (hfov is None):
            raise ValueError("Camera.look_at needs exactly one of fx= or hfov=")
        if hfov is not None:
            if not 0 < hfov < math.pi:
                raise ValueError(f"Camera.look_at hfov must be in (0, pi) radians, got {hfov!r}")
            fx = (width / 2) / math.tan(hfov / 2)
        fy = fx if fy is None else fy
        cx = (width - 1) / 2 if cx is None else cx
        cy = (height - 1) / 2 if cy is None else cy
        eye, target, up = (as_float(x, f"Camera.look_at {n}") for x, n in zip((eye, target, up), ("eye", "target", "up")))
        forward = target - eye
        fnorm = jnp.linalg.norm(forward, axis=-1, keepdims=True)
        if is_concrete(fnorm) and np.any(np.asarray(fnorm) == 0):
            raise ValueError("Camera.look_at eye and target must differ")
        z = forward / fnorm
        x = jnp.cross(z, jnp.broadcast_to(up, z.shape))
        xnorm = jnp.linalg.norm(x, axis=-1, keepdims=True)
        if is_concrete(xnorm) and np.any(
            np.asarray(xnorm) <= 1e-6 * np.linalg.norm(np.asarray(up), axis=-1, keepdims=True)
        ):
            raise ValueError("Camera.look_at up must not be parallel to the viewing direction")
        x = x / xnorm
        y = jnp.cross(z, x)
        rotation = jnp.stack([x, y, z], axis=-1)
        dtype = rotation.dtype
        return cls(
            width,
            height,
            jnp.asarray(fx, dtype),
            jnp.asarray(fy, dtype),
            jnp.asarray(cx, dtype),
            jnp.asarray(cy, dtype),
            rotation=rotation,
            translation=eye,
        )

    # ------------------------------------------------------------------ properties

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """The leading batch (views) shape ``V``."""
        return jnp.broadcast_shapes(
            self.fx.shape,
            self.fy.shape,
            self.cx.shape,
            self.cy.shape,
            self.rotation.shape[:-2],
            self.translation.shape[:-1],
        )

    @property
    def dtype(self):
        """The floating dtype of the camera's fields."""
        return jnp.result_type(self.fx, self.fy, self.cx, self.cy, self.rotation, self.translation)

    @property
    def K(self) -> Float[Array, "*V 3 3"]:
        """The intrinsic matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``."""
        fx, fy, cx, cy = jnp.broadcast_arrays(self.fx, self.fy, self.cx, self.cy)
        zero, one = jnp.zeros_like(fx), jnp.ones_like(fx)
        rows = [
            jnp.stack([fx, zero, cx], -1),
            jnp.stack([zero, fy, cy], -1),
            jnp.stack([zero, zero, one], -1),
        ]
        return jnp.stack(rows, -2)

    @property
    def pose(self) -> Float[Array, "*V 4 4"]:
        """The world-from-camera ``4 x 4`` matrix."""
        shape = self.batch_shape
        rot = jnp.broadcast_to(self.rotation, shape + (3, 3))
        t = jnp.broadcast_to(self.translation, shape + (3,))
        top = jnp.concatenate([rot, t[..., None]], -1)
        bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], top.dtype), shape + (1, 4))
        return jnp.concatenate([top, bottom], -2)

    def view(self, index) -> "Camera":
        """The camera (or cameras) at ``index`` of the batch of views."""
        fx, fy, cx, cy, rot, t = self._fields(0)
        return Camera(
            self.width, self.height, fx[index], fy[index], cx[index], cy[index],
            rotation=rot[index], translation=t[index],
        )

    # ------------------------------------------------------------------ rays

    def _fields(self, extra: int):
        """Fields with ``extra`` singleton axes after the batch axes, for broadcasting."""
        shape = self.batch_shape
        pad = (1,) * extra

        def scalar(x):
            return jnp.broadcast_to(x, shape).reshape(shape + pad)

        rot = jnp.broadcast_to(self.rotation, shape + (3, 3)).reshape(shape + pad + (3, 3))
        t = jnp.broadcast_to(self.translation, shape + (3,)).reshape(shape + pad + (3,))
        return scalar(self.fx), scalar(self.fy), scalar(self.cx), scalar(self.cy), rot, t

    def pixel_directions(self, unit: bool = False) -> Float[Array, "*V H W 3"]:
        """Camera-frame ray directions ``K^-1 [u, v, 1]`` of every pixel (z = 1), or unit."""
        fx, fy, cx, cy, _, _ = self._fields(2)
        dtype = self.dtype
        u = jnp.arange(self.width, dtype=dtype)[None, :]
        v = jnp.arange(self.height, dtype=dtype)[:, None]
        x = (u - cx) / fx
        y = (v - cy) / fy
        x, y = jnp.broadcast_arrays(x, y)
        d = jnp.stack([x, y, jnp.ones_like(x)], -1)
        if unit:
            d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
        return d

    def rays(
        self, unit: bool = False
    ) -> tuple[Float[Array, "*V H W 3"], Float[Array, "*V H W 3"]]:
        """World rays of every pixel.

        Args:
            unit: ``False`` (default) gives directions with camera-frame
                ``z = 1``, so the hit parameter ``t`` of ``o + t d`` is the
                z-depth a depth image stores; ``True`` gives unit directions,
                so ``t`` is the range (Euclidean distance from the optical
                centre).

        Returns:
            ``(origins, directions)``, each of shape ``V + (H, W, 3)``.
        """
        return _rays_jit(self, bool(unit))

    def _rays(self, unit: bool):
        _, _, _, _, rot, t = self._fields(2)
        d_cam = self.pixel_directions(unit)
        # ``rot @ d_cam`` by components: XLA's CPU dot over a last axis of 3
        # took 3.8 against 0.7 ms for a 640x480 image.
        x, y, z = d_cam[..., 0], d_cam[..., 1], d_cam[..., 2]
        d = jnp.stack([rot[..., i, 0] * x + rot[..., i, 1] * y + rot[..., i, 2] * z for i in range(3)], -1)
        o = jnp.broadcast_to(t, d.shape)
        return o, d

    def depth_to_points(
        self, depth: Float[ArrayLike, "*V H W"], kind: str = "z"
    ) -> Float[Array, "*V H W 3"]:
        """World points of a depth image (NaN depths give NaN points).

        Args:
            depth: ``V + (H, W)`` depths in the scene's length unit.
            kind: ``"z"`` if ``depth`` is the z-depth (distance along the
                optical axis), ``"range"`` if it is the distance from the optical
                centre.
        """
        if kind not in ("z", "range"):
            raise ValueError(f"depth kind must be 'z' or 'range', got {kind!r}")
        depth = jnp.asarray(depth, self.dtype)
        if depth.shape[-2:] != (self.height, self.width):
            raise ValueError(
                f"depth must have shape (..., {self.height}, {self.width}), got {depth.shape}"
            )
        o, d = self.rays(unit=kind == "range")
        return o + depth[..., None] * d

    def project(self, points: Float[ArrayLike, "*V *P 3"]) -> tuple[Array, Array]:
        """Pixel coordinates and z-depth of world points.

        Args:
            points: ``V + P + (3,)``: the camera's batch axes first, then any
                number of point axes.

        Returns:
            ``(uv, z)``: ``uv`` of shape ``V + P + (2,)`` in pixels (pixel-centre
            convention) and ``z`` of shape ``V + P``, the camera-frame depth
            (``<= 0`` behind the camera).
        """
        points = jnp.asarray(points, self.dtype)
        extra = points.ndim - 1 - len(self.batch_shape)
        if extra < 0:
            raise ValueError(
                f"points must have shape V + P + (3,) with V = {self.batch_shape}, "
                f"got {points.shape}"
            )
        fx, fy, cx, cy, rot, t = self._fields(extra)
        p = jnp.einsum("...ji,...j->...i", rot, points - t)
        z = p[..., 2]
        uv = jnp.stack([fx * p[..., 0] / z + cx, fy * p[..., 1] / z + cy], -1)
        return uv, z


# One compiled program per camera shape instead of a dozen eager operations
# (each compiled on first use in a new process, and dispatched on every call).
_rays_jit = jax.jit(Camera._rays, static_argnums=1)
