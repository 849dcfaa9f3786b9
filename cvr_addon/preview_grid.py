"""A low-resolution preview of a compressed volume from its subcube DC coefficients (no bpy).

The DHT of the codec is normalised so that coefficient ``(0, 0, 0)`` of a stored
subcube is the mean of its ``m^3`` (stored) voxels above the volume minimum
(:mod:`core.codec.hartley`, Eq. 12 with ``S = 1/N^3``).  One value per subcube is a
``g0 x g1 x g2`` picture of the volume at ``1/n`` of its resolution, obtained
without the inverse transform: only the entropy-coded streams are read.

:func:`preview_transform` places cell ``(a, b, c)`` of the grid (OpenVDB index
``(x, y, z)`` after :func:`vdb_array`) at the centre of its subcube in the CVR
object's local space (see :mod:`cvr_addon.geometry`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ._core import core_module

__all__ = [
    "BATCH",
    "SIGMA_MAX",
    "dc_grid",
    "proxy_grids",
    "vdb_array",
    "preview_transform",
    "cell_centres_local",
]

#: Largest extinction per voxel length in the proxy (an opacity of 1 has none finite).
SIGMA_MAX = 50.0

#: Subcubes whose spectra are decoded at a time (bounds the memory of render_spectra).
BATCH = 4096


def dc_grid(cv, cancel: Callable[[], bool] | None = None) -> np.ndarray:
    """Subcube means as a normalised density grid, float32 of shape ``cv.grid``.

    ``0`` is the volume minimum and ``1`` its maximum; empty subcubes are 0.
    """
    codec = core_module("codec")
    errors = core_module("errors")
    means = np.zeros(int(np.prod(cv.grid)), np.float64)
    ids = cv.block_ids
    for i in range(0, len(ids), BATCH):
        if cancel is not None and cancel():
            raise errors.CvrCancelled("preview cancelled")
        b = ids[i : i + BATCH]
        # the DHT's H(0) is the subcube's mean; cropped to the volume as the renderer sees it
        means[b] = codec.render_spectra(cv, b)[:, 0, 0, 0]
    return np.clip(means, 0.0, 1.0).astype(np.float32).reshape(tuple(cv.grid))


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


def vdb_array(grid: np.ndarray) -> np.ndarray:
    """The grid in OpenVDB order: index ``(x, y, z)`` = subcube ``(a2, a1, a0)`` (a trailing
    channel axis stays last)."""
    axes = (2, 1, 0) + tuple(range(3, grid.ndim))
    return np.ascontiguousarray(np.transpose(grid, axes))


def preview_transform(shape, spacing, block: int) -> np.ndarray:
    """4x4 (column-vector convention) from OpenVDB index ``(x, y, z)`` to object-local space.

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
