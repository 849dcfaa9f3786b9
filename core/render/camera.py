"""Orthographic view geometry: which ray goes through which pixel.

A :class:`View` is a 4x4 affine matrix ``M`` plus an image size.  The ray
through the centre of pixel (column ``c``, row ``r``; row 0 is the TOP
scanline of the image) is::

    p(t) = M @ [c + 0.5, r + 0.5, t, 1]

in array-index coordinates (voxel ``a[i0, i1, i2]`` is centred at
``(i0, i1, i2)``).  The columns of ``M`` are:

* ``M[:3, 0]``: one pixel step to the right,
* ``M[:3, 1]``: one pixel step DOWN the image,
* ``M[:3, 2]``: the view direction (the direction light travels, eye -> volume),
  per unit of ``t``,
* ``M[:3, 3]``: pixel corner (0, 0) at ``t = 0``,

and ``M[3] = [0, 0, 0, 1]``.  Any invertible affine ``M`` is accepted (the
Blender add-on builds one from a scene camera, an object transform and an
anisotropic voxel spacing, so the columns may be non-orthogonal and
``M[:3, 2]`` need not have unit length).  The renderers measure distance along
a ray in index-space length ``s = t * |M[:3, 2]|`` (see :attr:`View.step_length`).

:func:`orthographic_view` builds the default framing used by the CLI and tests.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import CvrSettingsError

__all__ = [
    "View",
    "default_up",
    "fit_pixel_size",
    "is_axis_aligned",
    "orthographic_view",
]

#: Largest image side accepted (pixels); guards against absurd sizes from a typo.
MAX_IMAGE_SIDE = 1 << 16

#: Default ``up`` rule: the first index axis whose |cos| with the view direction is at most this.
_UP_MAX_COS = 0.9

#: A user-given ``up`` closer than this (|cos|) to the view direction is rejected.
_PARALLEL_COS = 1.0 - 1e-6

#: Tolerance (pixels) when rounding the framed image size up to whole pixels.
_SIZE_TOL = 1e-3


@dataclass(frozen=True, eq=False)
class View:
    """An affine orthographic view: pixel coordinates -> array-index coordinates.

    Attributes
    ----------
    pixel_to_index : ndarray, float64, shape (4, 4)
        ``M`` (see the module docstring).  Stored as a read-only copy.
    width, height : int
        Image size in pixels (> 0).

    Raises
    ------
    CvrSettingsError
        If ``M`` is not a finite 4x4 affine matrix with an invertible 3x3 part,
        or a size is not a positive integer.
    """

    pixel_to_index: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        try:
            m = np.array(self.pixel_to_index, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise CvrSettingsError(f"pixel_to_index must be a 4x4 numeric matrix: {exc}") from None
        if m.shape != (4, 4):
            raise CvrSettingsError(f"pixel_to_index must have shape (4, 4), got {m.shape}")
        if not np.isfinite(m).all():
            raise CvrSettingsError("pixel_to_index contains NaN or Inf")
        if not np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0]):
            raise CvrSettingsError(
                f"pixel_to_index must be affine (last row [0, 0, 0, 1]), got {m[3].tolist()}"
            )
        a = m[:3, :3]
        norms = np.linalg.norm(a, axis=0)
        # |det| divided by the column lengths is the sine-volume of the three columns:
        # 1 for orthogonal columns, 0 for degenerate ones; independent of scale.
        if norms.min() == 0.0 or abs(np.linalg.det(a)) / np.prod(norms) < 1e-9:
            raise CvrSettingsError(
                "pixel_to_index is singular: its pixel-right, pixel-down and view-direction "
                "columns must be linearly independent"
            )
        m.setflags(write=False)
        object.__setattr__(self, "pixel_to_index", m)
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise CvrSettingsError(f"image {name} must be an integer, got {v!r}")
            if not 0 < int(v) <= MAX_IMAGE_SIDE:
                raise CvrSettingsError(
                    f"image {name} must be between 1 and {MAX_IMAGE_SIDE} pixels, got {v}"
                )
            object.__setattr__(self, name, int(v))

    # -- geometry ----------------------------------------------------------------------

    @property
    def direction(self) -> np.ndarray:
        """``M[:3, 2]``: the index-space displacement per unit of ``t``, shape (3,), float64."""
        return self.pixel_to_index[:3, 2].copy()

    @property
    def view_dir(self) -> np.ndarray:
        """Unit view direction (eye -> volume) in index space, shape (3,), float64."""
        d = self.pixel_to_index[:3, 2]
        return d / np.linalg.norm(d)

    @property
    def step_length(self) -> float:
        """Index-space length of one unit of ``t`` (``|M[:3, 2]|``, voxels)."""
        return float(np.linalg.norm(self.pixel_to_index[:3, 2]))

    def index_to_pixel(self, points: np.ndarray) -> np.ndarray:
        """Map array-index points to pixel coordinates ``(c, r, t)``; inverse of the ray map.

        Uses the pixel-centre convention: a point on the ray through the centre
        of pixel (column ``c``, row ``r``) maps to exactly ``(c, r, t)``, so the
        pixel containing a point is ``(round(c), round(r))``.

        Parameters
        ----------
        points : array_like, shape (..., 3)
            Array-index coordinates ``(i0, i1, i2)``.

        Returns
        -------
        ndarray, float64, shape (..., 3)
            ``(c, r, t)`` per point; ``t`` is in the units of ``M[:3, 2]``.
        """
        p = np.asarray(points, dtype=np.float64)
        if p.shape[-1:] != (3,):
            raise CvrSettingsError(f"points must have shape (..., 3), got {p.shape}")
        m = self.pixel_to_index
        inv = np.linalg.inv(m[:3, :3])
        crt = (p - m[:3, 3]) @ inv.T
        crt[..., :2] -= 0.5
        return crt

    def pixel_to_point(self, c: np.ndarray, r: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Array-index point on the ray through pixel centre ``(c, r)`` at parameter ``t``.

        Parameters
        ----------
        c, r, t : array_like, broadcastable
            Column, row (pixel-centre convention, integers at pixel centres) and ray parameter.

        Returns
        -------
        ndarray, float64, shape (broadcast shape) + (3,)
        """
        c, r, t = np.broadcast_arrays(
            np.asarray(c, np.float64), np.asarray(r, np.float64), np.asarray(t, np.float64)
        )
        m = self.pixel_to_index
        return (
            (c[..., None] + 0.5) * m[:3, 0]
            + (r[..., None] + 0.5) * m[:3, 1]
            + t[..., None] * m[:3, 2]
            + m[:3, 3]
        )

    def ray_origins(self, rows: slice | None = None) -> np.ndarray:
        """Points where the pixel-centre rays cross ``t = 0``.

        Parameters
        ----------
        rows : slice, optional
            Which image rows (default all).

        Returns
        -------
        ndarray, float64, shape (h, width, 3)
            Array-index coordinates; row 0 is the top scanline.
        """
        r = np.arange(self.height, dtype=np.float64)[rows if rows is not None else slice(None)]
        c = np.arange(self.width, dtype=np.float64)
        m = self.pixel_to_index
        return (c[None, :, None] + 0.5) * m[:3, 0] + (r[:, None, None] + 0.5) * m[:3, 1] + m[:3, 3]


def is_axis_aligned(view: object) -> bool:
    """True for an orthographic :class:`View` whose pixel axes and view direction each follow
    an index axis, with pixels at least one voxel wide: the case where a Fourier slice with
    the voxel band alone is exact (pixel centres fall on voxel centres).

    Within 1e-6 of an axis counts as on it: a scene camera turned by exactly 90 degrees
    carries ~1e-8 of float noise, and the slice is still exact to that order.
    """
    if not isinstance(view, View):
        return False
    L = np.abs(view.pixel_to_index[:3, :3])
    one_axis = np.sum(L > 1e-6 * L.max(axis=0, keepdims=True), axis=0) == 1
    return bool(one_axis.all() and L[:, 0].max() >= 1 - 1e-9 and L[:, 1].max() >= 1 - 1e-9)


def _unit(v: Sequence[float] | np.ndarray, name: str) -> np.ndarray:
    try:
        a = np.array(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise CvrSettingsError(f"{name} must be 3 numbers, got {v!r}") from None
    if a.shape != (3,):
        raise CvrSettingsError(f"{name} must be 3 numbers, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise CvrSettingsError(f"{name} must be finite, got {a.tolist()}")
    big = float(np.abs(a).max())
    if big == 0.0:
        raise CvrSettingsError(f"{name} must be a non-zero vector, got {a.tolist()}")
    if not 1e-150 < big < 1e150:  # the norm of (1e308, 1e308, 1e308) overflows: scale first
        a = a / big
    return a / np.linalg.norm(a)


def default_up(view_dir: Sequence[float] | np.ndarray) -> np.ndarray:
    """The default ``up`` vector for a view direction.

    The first index axis among 0, 1, 2 whose direction has ``|cos| <= 0.9``
    with the view direction (angle of at least 25.8 degrees): axis 0 for most
    views, axis 1 for views within 25.8 degrees of +-axis 0.  (Axis 2 is in the
    rule for completeness; it is never needed since no unit vector has
    ``|cos| > 0.9`` with both axis 0 and axis 1.)

    Returns
    -------
    ndarray, float64, shape (3,)
        A unit index axis ``e_a`` (not yet orthogonalised against the view).
    """
    v = _unit(view_dir, "view_dir")
    for axis in range(3):
        if abs(v[axis]) <= _UP_MAX_COS:
            return np.eye(3)[axis]
    raise AssertionError("unreachable: a unit vector has a component of at most 1/sqrt(3)")


def orthographic_view(
    shape: Sequence[int],
    view_dir: Sequence[float] | np.ndarray,
    up: Sequence[float] | np.ndarray | None = None,
    size: tuple[int, int] | None = None,
    pixel_size: float = 1.0,
) -> View:
    """Frame a volume for an orthographic view along ``view_dir``.

    Frame (all in array-index coordinates):

    * ``v`` = unit ``view_dir`` (eye -> volume); ``M[:3, 2] = v``, so ``t`` is index-space
      distance and the ``t = 0`` plane ``v . p = 0`` passes through the index origin
      (for axis-aligned views integer ``t`` lands on voxel centres).
    * ``u`` = ``up`` (default :func:`default_up`) made orthogonal to ``v``; image rows
      run along ``-u`` (row 0 at the top), ``M[:3, 1] = -pixel_size * u``.
    * columns run along ``right = u x v`` (cross product of index-space vectors),
      ``M[:3, 0] = pixel_size * right``.  The readers put a file's x axis on index
      axis 2, so ``(x, y, z) = (i2, i1, i0)``: index space is a left-handed relabelling
      of the file's right-handed frame and ``u x v`` in index space is ``v x u`` there,
      which is screen-right for an eye looking along ``v`` with ``u`` up.  The image is
      therefore not mirrored.
    * the image centre is the projection of the volume centre ``((n - 1) / 2`` per axis).
    * default size ``(W, H)``: the smallest whole number of pixels holding the projection
      of the voxel-extent box ``[-0.5, n - 0.5]`` per axis (a sliver of at most
      0.0005 pixel per side is tolerated to absorb rounding).  For axis-aligned views with
      ``pixel_size = 1`` this is the volume's own size and every pixel centre lands
      exactly on a voxel centre.

    Parameters
    ----------
    shape : sequence of 3 ints
        Volume shape ``(n0, n1, n2)``.
    view_dir : sequence of 3 floats
        View direction in index space (any non-zero length).
    up : sequence of 3 floats, optional
        Approximate image-up direction in index space; must not be parallel to ``view_dir``.
    size : (int, int), optional
        Image ``(width, height)`` in pixels, overriding the automatic framing (the image
        stays centred on the volume).
    pixel_size : float
        Pixel side in voxels (index-space units), > 0.

    Returns
    -------
    View

    Raises
    ------
    CvrSettingsError
        Zero or non-finite ``view_dir``/``up``, ``up`` parallel to the view, bad shape,
        size or pixel size.
    """
    n = _volume_shape(shape)
    v = _unit(view_dir, "view_dir")
    u, right = _image_axes(v, up, view_dir)
    ps = float(pixel_size)
    if not (np.isfinite(ps) and ps > 0):
        raise CvrSettingsError(f"pixel_size must be a positive finite number, got {pixel_size!r}")
    width, height = _framed_size(n, right, u, ps, size)

    centre = (n - 1) / 2.0
    centre_t0 = centre - (centre @ v) * v  # volume centre projected onto the t = 0 plane
    corner = centre_t0 - (width / 2.0) * ps * right + (height / 2.0) * ps * u
    m = np.eye(4)
    m[:3, 0] = ps * right
    m[:3, 1] = -ps * u
    m[:3, 2] = v
    m[:3, 3] = corner
    return View(m, width, height)


def fit_pixel_size(
    shape: Sequence[int],
    view_dir: Sequence[float] | np.ndarray,
    size: tuple[int, int],
    up: Sequence[float] | np.ndarray | None = None,
) -> float:
    """The pixel side (voxels) at which an image of ``size`` = ``(width, height)`` pixels
    holds the whole volume, seen along ``view_dir``: the smallest pixel for which
    :func:`orthographic_view`'s projected voxel-extent box ``[-0.5, n - 0.5]`` fits in both
    directions (so the volume fills the image along its tighter side)."""
    n = _volume_shape(shape)
    v = _unit(view_dir, "view_dir")
    u, right = _image_axes(v, up, view_dir)
    try:
        width, height = (int(s) for s in size)
    except (TypeError, ValueError):
        raise CvrSettingsError(f"size must be (width, height), got {size!r}") from None
    if width < 1 or height < 1:
        raise CvrSettingsError(f"size must be positive, got {width}x{height}")
    half = n / 2.0
    extent = max(2.0 * float(np.abs(right) @ half) / width, 2.0 * float(np.abs(u) @ half) / height)
    return extent * (1.0 + 1e-9)  # a hair larger, so rounding never crops the box


def _volume_shape(shape: Sequence[int]) -> np.ndarray:
    """Volume shape ``(n0, n1, n2)`` as int64, shape (3,); raises on anything else."""
    try:
        n = np.array([int(s) for s in shape], dtype=np.int64)
    except (TypeError, ValueError):
        raise CvrSettingsError(f"shape must be 3 positive integers, got {shape!r}") from None
    if n.shape != (3,) or (n < 1).any():
        raise CvrSettingsError(f"shape must be 3 positive integers, got {tuple(shape)!r}")
    return n


def _image_axes(
    v: np.ndarray,
    up: Sequence[float] | np.ndarray | None,
    view_dir: Sequence[float] | np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Unit image-up ``u`` (``up`` orthogonalised against ``v``) and ``right = u x v``.

    Both in index space, shape (3,); ``view_dir`` is the caller's argument, for the message.
    """
    if up is None:
        u0 = default_up(v)
    else:
        u0 = _unit(up, "up")
        if abs(float(u0 @ v)) > _PARALLEL_COS:
            raise CvrSettingsError(
                f"up {np.asarray(up).tolist()} is parallel to the view direction "
                f"{np.asarray(view_dir).tolist()}; choose an up vector across the view"
            )
    u = u0 - (u0 @ v) * v
    u /= np.linalg.norm(u)
    right = np.cross(u, v)
    right /= np.linalg.norm(right)
    return u, right


def _framed_size(
    n: np.ndarray,
    right: np.ndarray,
    u: np.ndarray,
    ps: float,
    size: tuple[int, int] | None,
) -> tuple[int, int]:
    """Image ``(width, height)`` in pixels: ``size`` if given, else the projected voxel box."""
    if size is None:
        half = n / 2.0  # half-extent of the voxel-extent box about its centre
        w_px = 2.0 * float(np.abs(right) @ half) / ps
        h_px = 2.0 * float(np.abs(u) @ half) / ps
        width = max(1, int(np.ceil(w_px - _SIZE_TOL)))
        height = max(1, int(np.ceil(h_px - _SIZE_TOL)))
        if max(width, height) > MAX_IMAGE_SIDE:
            raise CvrSettingsError(
                f"the framed image would be {width}x{height} pixels; increase pixel_size"
            )
    else:
        try:
            width, height = (int(s) for s in size)
        except (TypeError, ValueError):
            raise CvrSettingsError(f"size must be (width, height), got {size!r}") from None
    return width, height
