"""Scene camera + volume object -> the core's view in array-index coordinates (no bpy).

Inputs are plain matrices, so everything here is tested without Blender:

* the camera object's ``matrix_world`` (its scale is ignored, as Blender's
  renderer and ``world_to_camera_view`` ignore it: each axis is normalised);
* the four corners of the camera frame from ``camera.data.view_frame(scene=scene)``
  in camera space, in Blender's order ``[top-right, bottom-right, bottom-left,
  top-left]``; they already hold the lens, sensor fit, aspect ratio and shift;
* orthographic or perspective;
* the render size in pixels (:func:`render_size`);
* the volume object's ``matrix_world`` (any affine: rotation, non-uniform scale)
  and the volume's array shape and voxel spacing, placed as in
  :mod:`cvr_addon.geometry` (array axes 2, 1, 0 -> local x, y, z; the box centred
  at the object origin).

Camera space looks down its -z axis, +x right, +y up.  Image rows are counted
from the TOP (row 0 = top scanline, as in the core and in OpenEXR); pixel
(column ``c``, row ``r``) has its centre at ``(c + 0.5, r + 0.5)`` in pixel units.

Orthographic
    ``M`` with ``p(t) = M @ [c + 0.5, r + 0.5, t, 1]``: ``t = 0`` is the camera's
    own plane and ``t`` is the distance along the view axis in world units, so
    Blender's Z (camera-space depth) is ``Z = t``.
Perspective
    ``p(s) = eye + s * K @ [c + 0.5, r + 0.5, 1]`` with ``eye`` the camera
    centre; at ``s = 1`` the ray reaches the plane of the camera frame, whose
    camera-space depth is ``f = -frame.z``, so ``Z = f * s``.

Both give ``Z = depth_scale * t`` (:attr:`ViewMapping.depth_scale`; 1 or ``f``).
Blender's Z pass is this camera-space depth along the view axis (not the distance
to the eye) in world units.  The core reports depth as ``t`` for orthographic views
and as the index-space distance from the eye for perspective ones;
:meth:`ViewMapping.depth_to_z` converts either.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ._core import core_module

__all__ = [
    "ORTHO",
    "PERSP",
    "ViewMapping",
    "render_size",
    "normalized_camera_matrix",
    "local_to_index",
    "index_to_local",
    "camera_to_index",
    "build_mapping",
]

ORTHO = "ORTHO"
PERSP = "PERSP"


def _settings_error(message: str) -> Exception:
    return core_module("errors").CvrSettingsError(message)


def _matrix(m, name: str) -> np.ndarray:
    a = np.array(m, dtype=np.float64)
    if a.shape != (4, 4) or not np.isfinite(a).all():
        raise _settings_error(f"{name} must be a finite 4x4 matrix, got shape {a.shape}")
    return a


def render_size(resolution_x: int, resolution_y: int, percentage: int) -> tuple[int, int]:
    """Rendered image ``(width, height)``: Blender's ``resolution * percentage // 100``."""
    w = int(resolution_x) * int(percentage) // 100
    h = int(resolution_y) * int(percentage) // 100
    if w < 1 or h < 1:
        raise _settings_error(
            f"the render size {resolution_x}x{resolution_y} at {percentage}% has no pixels"
        )
    return w, h


def normalized_camera_matrix(matrix_world) -> np.ndarray:
    """The camera's ``matrix_world`` with each axis scaled to unit length (its scale dropped)."""
    m = _matrix(matrix_world, "camera matrix_world")
    lengths = np.linalg.norm(m[:3, :3], axis=0)
    if lengths.min() <= 1e-12:
        raise _settings_error("the camera's transform is degenerate (a zero scale)")
    out = m.copy()
    out[:3, :3] /= lengths
    return out


def local_to_index(shape: Sequence[int], spacing: Sequence[float]) -> np.ndarray:
    """4x4 map from object-local ``(x, y, z)`` to array index ``(i0, i1, i2)``.

    Inverse of :func:`cvr_addon.geometry.voxel_center_local`:
    ``i0 = z / s0 + n0 / 2 - 1/2``, ``i1 = y / s1 + n1 / 2 - 1/2``, ``i2 = x / s2 + n2 / 2 - 1/2``.
    """
    n = [int(v) for v in shape]
    s = [float(v) for v in spacing]
    if len(n) != 3 or len(s) != 3 or min(n) < 1 or not all(v > 0 for v in s):
        raise _settings_error(
            f"bad volume geometry: shape {tuple(shape)}, spacing {tuple(spacing)}"
        )
    m = np.zeros((4, 4))
    m[0, 2] = 1.0 / s[0]
    m[1, 1] = 1.0 / s[1]
    m[2, 0] = 1.0 / s[2]
    m[:3, 3] = [n[0] / 2.0 - 0.5, n[1] / 2.0 - 0.5, n[2] / 2.0 - 0.5]
    m[3, 3] = 1.0
    return m


def index_to_local(shape: Sequence[int], spacing: Sequence[float]) -> np.ndarray:
    """Inverse of :func:`local_to_index`."""
    return np.linalg.inv(local_to_index(shape, spacing))


def camera_to_index(camera_matrix_world, object_matrix_world, shape, spacing) -> np.ndarray:
    """4x4 map from (normalised) camera space to the volume's array-index space."""
    obj = _matrix(object_matrix_world, "object matrix_world")
    if abs(np.linalg.det(obj[:3, :3])) < 1e-300:
        raise _settings_error("the volume object's transform is degenerate (a zero scale)")
    cam = normalized_camera_matrix(camera_matrix_world)
    return local_to_index(shape, spacing) @ np.linalg.inv(obj) @ cam


def _frame(corners) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(top-left, right edge, down edge)`` of the camera frame, each (3,)."""
    f = np.array(corners, dtype=np.float64)
    if f.shape != (4, 3) or not np.isfinite(f).all():
        raise _settings_error(f"the camera frame needs 4 corners (x, y, z), got shape {f.shape}")
    tr, _br, bl, tl = f
    right, down = tr - tl, bl - tl
    if np.linalg.norm(np.cross(right, down)) <= 1e-12 * max(1.0, float(np.abs(f).max())) ** 2:
        raise _settings_error("the camera frame is degenerate (zero width or height)")
    return tl, right, down


@dataclass(frozen=True, eq=False)
class ViewMapping:
    """A scene camera seen from one volume's array-index space.

    Attributes
    ----------
    kind : "ORTHO" or "PERSP"
    width, height : int
        Image size in pixels.
    pixel_to_index : ndarray (4, 4)
        ORTHO: ``M`` of :class:`core.render.camera.View`.  PERSP: ``[[K, eye], [0, 0, 0, 1]]``,
        so that ``pixel_to_index @ [s (c+.5), s (r+.5), s, 1] = eye + s K [c+.5, r+.5, 1]``.
    eye : ndarray (3,) or None
        PERSP only: the camera centre in index space.
    pixel_to_ray : ndarray (3, 3) or None
        PERSP only: ``K``.
    depth_scale : float
        Blender's Z (camera-space depth, world units) is ``depth_scale * t`` (ray parameter).
    camera_to_index : ndarray (4, 4)
        Normalised camera space -> index space.
    """

    kind: str
    width: int
    height: int
    pixel_to_index: np.ndarray
    eye: np.ndarray | None
    pixel_to_ray: np.ndarray | None
    depth_scale: float
    camera_to_index: np.ndarray

    @property
    def is_perspective(self) -> bool:
        return self.kind == PERSP

    def core_view(self):
        """The core's view (``core.render.camera.View`` or ``...perspective.PerspectiveView``)."""
        if self.is_perspective:
            pv = core_module("render.perspective").PerspectiveView
            return pv(self.eye, self.pixel_to_ray, self.width, self.height)
        return core_module("render.camera").View(self.pixel_to_index, self.width, self.height)

    def t_to_z(self, t: np.ndarray) -> np.ndarray:
        """Blender Z of ray parameter ``t`` (ORTHO) or ``s`` (PERSP); ``inf`` stays ``inf``."""
        t = np.asarray(t, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            return np.where(np.isfinite(t), self.depth_scale * t, np.inf)

    def ray_step_lengths(self) -> np.ndarray:
        """Index-space length of one unit of ray parameter per pixel, (H, W) float64."""
        if not self.is_perspective:
            d = np.linalg.norm(self.pixel_to_index[:3, 2])
            return np.full((self.height, self.width), d)
        c = np.arange(self.width) + 0.5
        r = np.arange(self.height) + 0.5
        h = np.stack(np.broadcast_arrays(c[None, :], r[:, None], np.ones((1, 1))), axis=-1)
        return np.linalg.norm(h @ self.pixel_to_ray.T, axis=-1)

    def depth_to_z(self, depth: np.ndarray) -> np.ndarray:
        """Blender Z image from the core's depth image (``RenderResult.depth``, (H, W)).

        ORTHO: the depth is ``t``.  PERSP: it is the index-space distance from the eye,
        ``s |K [c + .5, r + .5, 1]|``, so ``s`` is recovered per pixel first.
        """
        depth = np.asarray(depth, dtype=np.float64)
        if not self.is_perspective:
            return self.t_to_z(depth)
        with np.errstate(invalid="ignore"):
            return self.t_to_z(depth / self.ray_step_lengths())

    def index_to_camera(self, points: np.ndarray) -> np.ndarray:
        """Camera-space ``(x, y, z)`` of array-index points, shape (..., 3)."""
        p = np.asarray(points, dtype=np.float64)
        inv = np.linalg.inv(self.camera_to_index)
        return p @ inv[:3, :3].T + inv[:3, 3]

    def index_to_pixel(self, points: np.ndarray) -> np.ndarray:
        """``(c, r, Z)`` of array-index points: pixel coordinates (integers at pixel
        centres, row 0 at the top) and Blender's camera-space depth Z."""
        p = np.asarray(points, dtype=np.float64)
        if self.is_perspective:
            h = (p - self.eye) @ np.linalg.inv(self.pixel_to_ray).T
            s = h[..., 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                c, r = h[..., 0] / s - 0.5, h[..., 1] / s - 0.5
            return np.stack([c, r, self.depth_scale * s], axis=-1)
        m = self.pixel_to_index
        crt = (p - m[:3, 3]) @ np.linalg.inv(m[:3, :3]).T
        return np.stack(
            [
                crt[..., 0] - 0.5,
                crt[..., 1] - 0.5,
                self.depth_scale * crt[..., 2],
            ],
            axis=-1,
        )

    def pixel_footprint(self, shape: Sequence[int]) -> float:
        """Smallest index-space width of a pixel over the volume (voxels per pixel).

        ORTHO: the shorter of the pixel's two sides.  PERSP: the same at the nearest
        box corner or centre in front of the camera (where the view magnifies most).
        """
        if not self.is_perspective:
            m = self.pixel_to_index
            return float(min(np.linalg.norm(m[:3, 0]), np.linalg.norm(m[:3, 1])))
        n = np.asarray(shape, dtype=np.float64)
        pts = [(n - 1) / 2.0] + [
            np.array([a, b, c])
            for a in (-0.5, n[0] - 0.5)
            for b in (-0.5, n[1] - 0.5)
            for c in (-0.5, n[2] - 0.5)
        ]
        s = self.index_to_pixel(np.array(pts))[:, 2] / self.depth_scale
        s = s[s > 0]
        if s.size == 0:
            return 1.0
        k = self.pixel_to_ray
        return float(s.min() * min(np.linalg.norm(k[:, 0]), np.linalg.norm(k[:, 1])))

    def coarser(self, factor: float) -> ViewMapping:
        """The same camera with pixels ``factor`` times wider and taller (``factor >= 1``).

        The image keeps its frame: ``ceil(width / factor) x ceil(height / factor)`` pixels
        of the same corner, so full-resolution pixel centre ``(c, r)`` is at
        ``((c + 0.5) / factor - 0.5, (r + 0.5) / factor - 0.5)`` in the coarser image.
        """
        f = float(factor)
        if not f >= 1.0:
            raise _settings_error(f"coarser() needs a factor >= 1, got {factor}")
        w = max(1, int(np.ceil(self.width / f - 1e-9)))
        h = max(1, int(np.ceil(self.height / f - 1e-9)))
        m = self.pixel_to_index.copy()
        m[:3, :2] *= f
        k = None if self.pixel_to_ray is None else m[:3, :3].copy()
        return ViewMapping(self.kind, w, h, m, self.eye, k, self.depth_scale, self.camera_to_index)

    def pixel_to_point(self, c, r, t) -> np.ndarray:
        """Index-space point on the ray through pixel centre ``(c, r)`` at parameter ``t``."""
        c, r, t = (np.asarray(v, dtype=np.float64) for v in np.broadcast_arrays(c, r, t))
        if self.is_perspective:
            h = np.stack([c + 0.5, r + 0.5, np.ones_like(c)], axis=-1)
            return self.eye + t[..., None] * (h @ self.pixel_to_ray.T)
        h = np.stack([c + 0.5, r + 0.5, t, np.ones_like(c)], axis=-1)
        return (h @ self.pixel_to_index.T)[..., :3]


def build_mapping(
    camera_matrix_world,
    frame_corners,
    kind: str,
    width: int,
    height: int,
    object_matrix_world,
    shape: Sequence[int],
    spacing: Sequence[float],
) -> ViewMapping:
    """The :class:`ViewMapping` of a camera and a volume object (see the module docstring).

    Raises ``CvrSettingsError`` for a degenerate camera, frame or object transform.
    """
    if kind not in (ORTHO, PERSP):
        raise _settings_error(f"camera kind must be {ORTHO!r} or {PERSP!r}, got {kind!r}")
    w, h = int(width), int(height)
    if w < 1 or h < 1:
        raise _settings_error(f"the image needs at least one pixel, got {w}x{h}")
    g = camera_to_index(camera_matrix_world, object_matrix_world, shape, spacing)
    tl, right, down = _frame(frame_corners)
    if kind == ORTHO:
        cam = np.zeros((4, 4))
        cam[:3, 0] = [right[0] / w, right[1] / w, 0.0]
        cam[:3, 1] = [down[0] / h, down[1] / h, 0.0]
        cam[:3, 2] = [0.0, 0.0, -1.0]  # t = world-unit distance along the view axis
        cam[:3, 3] = [tl[0], tl[1], 0.0]
        cam[3, 3] = 1.0
        m = g @ cam
        m[3] = [0.0, 0.0, 0.0, 1.0]
        return ViewMapping(ORTHO, w, h, m, None, None, 1.0, g)
    depth = -float(tl[2])
    if not depth > 0:
        raise _settings_error("the perspective camera frame must lie in front of the camera")
    k_cam = np.stack([right / w, down / h, tl], axis=1)  # ray through (c', r') = K [c', r', 1]
    k = g[:3, :3] @ k_cam
    eye = g[:3, 3].copy()
    m = np.eye(4)
    m[:3, :3] = k
    m[:3, 3] = eye
    return ViewMapping(PERSP, w, h, m, eye, k, depth, g)
