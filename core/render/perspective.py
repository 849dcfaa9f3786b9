"""Perspective views (pinhole cameras) in array-index space, and their per-subcube approximation.

A :class:`PerspectiveView` casts the ray through the centre of pixel
(column ``c``, row ``r``; row 0 the top scanline) as

    p(s) = eye + s * K @ [c + 1/2, r + 1/2, 1],   s >= 0,

with ``eye`` the camera centre and ``K`` (3x3) mapping homogeneous pixel
coordinates to a ray direction, both in array-index coordinates.  The Blender
add-on builds them from the scene camera and the object's transform.

The Fourier renderer treats each subcube orthographically (the paper's
projection-slice theorem needs parallel rays): each subcube uses the direction
from the eye to its own centre and the local affine approximation of the
perspective map around that centre.  The error this makes grows with the angle a
subcube subtends at the eye (roughly ``n / distance``); it is measured against
perspective ray casting in the benchmarks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import CvrSettingsError

__all__ = ["PerspectiveView", "framing_camera", "look_at"]


@dataclass(frozen=True)
class PerspectiveView:
    """A pinhole camera in array-index space.

    Attributes
    ----------
    eye : ndarray, float64, shape (3,)
        Camera centre (array-index coordinates).
    pixel_to_ray : ndarray, float64, shape (3, 3)
        ``K``: ray direction through pixel centre (c, r) is ``K @ [c + 0.5, r + 0.5, 1]``.
    width, height : int
        Image size in pixels.
    """

    eye: np.ndarray
    pixel_to_ray: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        e = np.array(self.eye, dtype=np.float64).reshape(-1)
        k = np.array(self.pixel_to_ray, dtype=np.float64)
        if e.shape != (3,) or k.shape != (3, 3):
            raise CvrSettingsError("a perspective view needs eye (3,) and pixel_to_ray (3, 3)")
        if not (np.isfinite(e).all() and np.isfinite(k).all()):
            raise CvrSettingsError("perspective view contains NaN or Inf")
        if abs(np.linalg.det(k)) < 1e-12 * max(1.0, float(np.abs(k).max())) ** 3:
            raise CvrSettingsError("pixel_to_ray is singular")
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or not 0 < v <= 1 << 16:
                raise CvrSettingsError(f"image {name} must be an integer in 1..65536, got {v!r}")
            object.__setattr__(self, name, int(v))
        e.setflags(write=False)
        k.setflags(write=False)
        object.__setattr__(self, "eye", e)
        object.__setattr__(self, "pixel_to_ray", k)

    def ray_directions(self, rows: slice | None = None) -> np.ndarray:
        """Unnormalised ray directions of the pixel centres, (h, W, 3) float64: all rows, or
        the image rows ``rows`` (row 0 the top scanline)."""
        c = np.arange(self.width) + 0.5
        r = np.arange(self.height)[rows if rows is not None else slice(None)] + 0.5
        h = np.stack(np.broadcast_arrays(c[None, :], r[:, None], np.ones((1, 1))), axis=-1)
        return h @ self.pixel_to_ray.T

    def project(self, points: np.ndarray) -> np.ndarray:
        """Continuous pixel coordinates (c, r) (pixel centres at integers) and depth s of points."""
        p = np.asarray(points, dtype=np.float64) - self.eye
        h = p @ np.linalg.inv(self.pixel_to_ray).T  # = s * [c + .5, r + .5, 1]
        s = h[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            c = h[..., 0] / s - 0.5
            r = h[..., 1] / s - 0.5
        return np.stack([c, r, s], axis=-1)


def look_at(
    eye, target, width: int, height: int, focal: float, up=(1.0, 0.0, 0.0)
) -> PerspectiveView:
    """A pinhole camera at ``eye`` looking at ``target`` (index space), ``focal`` pixels
    from the image plane, image rows along ``up`` x forward (a PerspectiveView)."""
    eye = np.asarray(eye, float)
    f = np.asarray(target, float) - eye
    f /= np.linalg.norm(f)
    right = np.cross(f, up)
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    K = np.column_stack([right, down, focal * f - (width / 2) * right - (height / 2) * down])
    return PerspectiveView(eye, K, width, height)


def framing_camera(
    shape, direction, diagonals: float, size: int, fill: float = 1.1
) -> PerspectiveView:
    """A square pinhole camera ``diagonals`` volume diagonals from the centre along
    ``direction``, looking at the centre, its image ``fill`` times the volume's diagonal
    wide at the centre (what a Blender camera framing an object gives)."""
    centre = (np.asarray(shape, float) - 1) / 2.0
    diag = float(np.linalg.norm(shape))
    d = np.asarray(direction, float)
    eye = centre + d / np.linalg.norm(d) * diagonals * diag
    focal = size / 2 / (fill * diag / 2 / (diagonals * diag))
    up = (1.0, 0.0, 0.0) if abs(d[0]) < 0.9 * np.linalg.norm(d) else (0.0, 1.0, 0.0)
    return look_at(eye, centre, size, size, focal, up=up)
