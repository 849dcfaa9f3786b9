"""A low-resolution preview of a compressed volume from its subcube DC coefficients (no bpy).

The DHT of the codec is normalised so that coefficient ``(0, 0, 0)`` of a stored
subcube is the mean of its ``m^3`` (stored) voxels above the volume minimum
(:mod:`core.codec.hartley`, Eq. 12 with ``S = 1/N^3``).  One value per subcube is a
``g0 x g1 x g2`` picture of the volume at ``1/n`` of its resolution, obtained
without the inverse transform: only the entropy-coded streams are read
(:func:`dc_grid`).  A finer proxy, ``cells^3`` box means per subcube, comes from the
same spectra through three small matrix products per batch (:func:`mean_grid`), as
fine as :data:`PROXY_CELLS` allows (:func:`cells_per_block`).

:func:`preview_transform` places cell ``(a, b, c)`` of the grid (OpenVDB index
``(x, y, z)`` after :func:`vdb_array`) at the centre of its voxels in the CVR
object's local space (see :mod:`cvr_addon.geometry`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ._core import core_module

__all__ = [
    "BATCH",
    "SIGMA_MAX",
    "PROXY_CELLS",
    "dc_grid",
    "cells_per_block",
    "mean_grid",
    "cell_voxels",
    "proxy_grids",
    "point_colours",
    "vdb_array",
    "preview_transform",
    "cell_centres_local",
]

#: Largest extinction per voxel length in the proxy (an opacity of 1 has none finite).
SIGMA_MAX = 50.0

#: Subcubes whose spectra are decoded at a time (bounds the memory of render_spectra).
BATCH = 4096
#: Most cells in a proxy grid (:func:`cells_per_block`): 64^3, a 1 MiB float32 grid, and
#: a point-cloud preview a software-drawn viewport still turns smoothly.
PROXY_CELLS = 1 << 18


def _per_subcube(cv, out: np.ndarray, reduce: Callable, cancel) -> None:
    """``out[ids] = reduce(spectra)`` over the stored subcubes, :data:`BATCH` at a time:
    their DHT spectra (:func:`core.codec.render_spectra`, cropped to the volume as the
    renderer sees it), with ``cancel`` polled between batches."""
    codec, errors = core_module("codec"), core_module("errors")
    ids = cv.block_ids
    for i in range(0, len(ids), BATCH):
        if cancel is not None and cancel():
            raise errors.CvrCancelled("preview cancelled")
        b = ids[i : i + BATCH]
        out[b] = reduce(codec.render_spectra(cv, b))


def dc_grid(cv, cancel: Callable[[], bool] | None = None) -> np.ndarray:
    """Subcube means as a normalised density grid, float32 of shape ``cv.grid``.

    ``0`` is the volume minimum and ``1`` its maximum; empty subcubes are 0.
    """
    means = np.zeros(int(np.prod(cv.grid)), np.float64)
    _per_subcube(cv, means, lambda spectra: spectra[:, 0, 0, 0], cancel)  # H(0): the mean
    return np.clip(means, 0.0, 1.0).astype(np.float32).reshape(tuple(cv.grid))


def cells_per_block(grid, block: int, limit: int | None = None) -> int:
    """Proxy cells along each side of a subcube: the largest power of two dividing
    ``block`` for which the whole proxy (``grid`` subcubes) has at most ``limit`` cells
    (default :data:`PROXY_CELLS`); 1 is one cell per subcube, as :func:`dc_grid`."""
    limit = PROXY_CELLS if limit is None else int(limit)
    subcubes, c = int(np.prod([int(g) for g in grid])), 1
    while block % (2 * c) == 0 and subcubes * (2 * c) ** 3 <= limit:
        c *= 2
    return c


def cell_voxels(block: int, proxy_shape, volume_shape) -> int:
    """Voxels along a side of one cell of a proxy grid of ``proxy_shape`` (from
    :func:`mean_grid`) of a volume of ``volume_shape`` in subcubes of side ``block``."""
    subcubes = -(-int(volume_shape[0]) // int(block))
    return int(block) // max(int(proxy_shape[0]) // subcubes, 1)


def mean_grid(cv, cells: int | None = None, cancel: Callable[[], bool] | None = None) -> np.ndarray:
    """Box means of ``(n / cells)^3`` voxels as a normalised density grid, float32 of shape
    ``cv.grid * cells`` (default ``cells``: :func:`cells_per_block`).

    Each subcube's own voxels are averaged in cubes of side ``n / cells`` straight from its
    DHT coefficients (:func:`core.render.lod.box_filter`, three small matrix products; no
    inverse transform of the volume); ``cells = 1`` is :func:`dc_grid`.  ``0`` is the volume
    minimum and ``1`` its maximum; empty subcubes are 0.
    """
    n = int(cv.settings.block)
    c = cells_per_block(cv.grid, n) if cells is None else int(cells)
    if c == 1:
        return dc_grid(cv, cancel)
    if c < 1 or n % c:
        raise core_module("errors").CvrSettingsError(f"{c} cells do not divide block {n}")
    lod = core_module("render.lod")
    g0, g1, g2 = (int(g) for g in cv.grid)
    cells_of = np.zeros((g0 * g1 * g2, c, c, c), np.float32)
    overlap = int(cv.settings.overlap)
    _per_subcube(cv, cells_of, lambda spectra: lod.box_filter(spectra, overlap, n, n // c), cancel)
    grid = cells_of.reshape(g0, g1, g2, c, c, c).transpose(0, 3, 1, 4, 2, 5)
    return np.clip(grid.reshape(g0 * c, g1 * c, g2 * c), 0.0, 1.0)


def proxy_grids(density: np.ndarray, tf, voxel_length: float) -> dict[str, np.ndarray]:
    """The proxy's grids from a normalised density grid and a core ``TransferFunction``.

    CVR's model per voxel of path length: extinction ``sigma = -log(1 - O(D))`` and emitted
    colour ``C(D) sigma`` (X-ray: no extinction, emission ``k D``).  Returned per unit of
    object-local length (``voxel_length`` local units per voxel), float32:

    * ``"absorption"``: ``sigma`` (capped at :data:`SIGMA_MAX` per voxel);
    * ``"emission"``: RGB emission, shape ``density.shape + (3,)``;
    * ``"density"``: what a one-channel display shows: ``sigma``, or ``k D`` for X-ray.
    """
    if not voxel_length > 0:
        raise core_module("errors").CvrSettingsError(f"voxel length {voxel_length} is not > 0")
    d = np.clip(np.asarray(density, np.float32), 0.0, 1.0)
    if tf.kind == "xray":
        sigma = np.zeros_like(d)
        emission = np.repeat((np.float32(tf.k) * d)[..., None], 3, axis=-1)
        display = np.float32(tf.k) * d
    else:
        sigma = np.minimum(-tf.log_transmittance(d), np.float32(SIGMA_MAX))
        emission = tf.color(d) * sigma[..., None]
        display = sigma
    scale = np.float32(1.0 / voxel_length)
    return {
        "density": (display * scale).astype(np.float32),
        "absorption": (sigma * scale).astype(np.float32),
        "emission": (emission * scale).astype(np.float32),
    }


def point_colours(density: np.ndarray, tf) -> np.ndarray:
    """Colour of each cell of the point-cloud proxy, float32 ``density.shape + (3,)`` in [0, 1].

    The transfer function's colour ``C(D)`` of the cell's normalised density (a colour
    table's RGB; ``D`` itself for the grey kinds), or for X-ray, which has no colour, the
    grey ``k D`` over its largest value in the grid: what the cell adds to the image.
    """
    d = np.clip(np.asarray(density, np.float32), 0.0, 1.0)
    if tf.kind == "xray":
        peak = float(d.max()) if d.size else 0.0
        grey = d / np.float32(peak) if peak > 0 else d
        return np.repeat(grey[..., None], 3, axis=-1).astype(np.float32)
    return np.clip(tf.color(d), 0.0, 1.0).astype(np.float32)


def vdb_array(grid: np.ndarray) -> np.ndarray:
    """The grid in OpenVDB order: index ``(x, y, z)`` = subcube ``(a2, a1, a0)`` (a trailing
    channel axis stays last)."""
    axes = (2, 1, 0) + tuple(range(3, grid.ndim))
    return np.ascontiguousarray(np.transpose(grid, axes))


def preview_transform(shape, spacing, block: int) -> np.ndarray:
    """4x4 (column-vector convention) from OpenVDB index ``(x, y, z)`` to object-local space,
    for cells of ``block`` voxels a side (a subcube, or ``n / cells`` of :func:`mean_grid`).

    Cell ``x`` covers voxels ``x n .. x n + n - 1`` along array axis 2 (local x), so
    its centre is at local ``(x n + (n - 1) / 2 + 1/2) s2 - n2 s2 / 2``; likewise y
    (axis 1) and z (axis 0).
    """
    n = int(block)
    s = [float(v) for v in spacing]
    sh = [int(v) for v in shape]
    m = np.eye(4)
    # local axis j (x, y, z) <- array axis 2 - j
    for j, axis in enumerate((2, 1, 0)):
        m[j, j] = n * s[axis]
        m[j, 3] = (n / 2.0) * s[axis] - sh[axis] * s[axis] / 2.0
    return m


def cell_centres_local(grid_shape, shape, spacing, block: int) -> np.ndarray:
    """Object-local centres of all grid cells, (g0, g1, g2, 3) as local ``(x, y, z)``."""
    m = preview_transform(shape, spacing, block)
    g0, g1, g2 = (int(v) for v in grid_shape)
    a0, a1, a2 = np.meshgrid(np.arange(g0), np.arange(g1), np.arange(g2), indexing="ij")
    xyz = np.stack([a2, a1, a0], axis=-1).astype(np.float64)
    return xyz @ m[:3, :3].T + m[:3, 3]
