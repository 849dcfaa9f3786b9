"""Synthetic volumes and views shared by the tests and the benchmarks.

``blob_phantom`` makes smooth blobs plus a ball of adjustable edge width (the density
range where macro-voxel models differ); ``skewed_view`` a sheared, anisotropic view such as
a Blender object with voxel spacing and shear gives.
"""

from __future__ import annotations

import numpy as np

__all__ = ["blob_phantom", "skewed_view"]


def blob_phantom(shape=(20, 18, 22), seed: int = 0, edge: float = 1.5) -> np.ndarray:
    """Smooth blobs plus a ball whose edge is ``edge`` voxels wide (0: hard-edged), float32.

    Values about 0..100 (93-100 at the sizes the tests use): normalised densities near 1, so a
    few voxels of path are opaque under ``exponential`` with k = 1, which is where
    macro-voxel models differ.
    """
    rng = np.random.default_rng(seed)
    g = np.indices(shape).astype(np.float64)
    c = np.array(shape)[:, None, None, None] / 2.0
    r = np.sqrt(((g - c) ** 2).sum(0)) - min(shape) / 3.0
    vol = 0.6 * (r < 0) if edge == 0 else 0.6 / (1 + np.exp(r / edge))
    for _ in range(3):
        p = rng.random(3)[:, None, None, None] * np.array(shape)[:, None, None, None]
        vol += 0.5 * np.exp(-((g - p) ** 2).sum(0) / 8.0)
    return (vol * 100).astype(np.float32)


def skewed_view(shape):
    """A non-orthogonal, anisotropic affine view of a volume of ``shape`` (what a Blender
    object with voxel spacing and shear gives): the default view along (0.3, -0.5, 0.8)
    with its columns mapped by a sheared, anisotropic scale about the volume centre."""
    from core.render.camera import View, orthographic_view

    v = orthographic_view(shape, (0.3, -0.5, 0.8))
    M = v.pixel_to_index.copy()
    S = np.diag([1.0, 0.7, 1.3])
    S[0, 1] = 0.2
    M[:3, :3] = S @ M[:3, :3]
    M[:3, 3] = S @ (M[:3, 3] - np.array(shape) / 2) + np.array(shape) / 2
    return View(M, v.width, v.height)
