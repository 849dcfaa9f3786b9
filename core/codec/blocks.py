"""Subcube decomposition (paper Sec. 2 and Fig. 3): split a volume into n^3 subcubes and back.

Block ``(b0, b1, b2)`` owns the voxels ``[b*n, b*n + n)`` along each axis.  With
``overlap = 1`` (the paper's expansion to ``(n+2)^3``) each stored block also
holds one layer of its neighbours' voxels, ``[b*n - 1, b*n + n + 1)``; voxels
outside the volume are zero (the paper's zero padding at the boundary).  Volumes
whose sides are not multiples of ``n`` are padded with zeros up to the block
grid; the true shape is kept by the caller and restored by :func:`assemble`.

Blocks are numbered in C order over the block grid ``(g0, g1, g2)``:
``index = (b0 * g1 + b1) * g2 + b2``.  All functions are vectorized over blocks.
"""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from ..errors import CvrSettingsError

__all__ = [
    "MIN_BLOCK",
    "MAX_BLOCK",
    "check_block",
    "block_grid",
    "split",
    "slab_windows",
    "slab_rows",
    "assemble",
    "block_origins",
    "BATCH_VOXELS",
    "batch_size",
]

MIN_BLOCK = 2
MAX_BLOCK = 64
BATCH_VOXELS = 1 << 22  # expanded-subcube voxels per FFT batch (32 MiB of float64)


def check_block(n: int, overlap: int) -> None:
    """Raise :class:`CvrSettingsError` unless ``2 <= n <= 64`` and ``overlap`` is 0 or 1."""
    if not isinstance(n, int | np.integer) or not MIN_BLOCK <= int(n) <= MAX_BLOCK:
        raise CvrSettingsError(
            f"subcube size must be an integer in {MIN_BLOCK}..{MAX_BLOCK}, got {n!r}"
        )
    if overlap not in (0, 1):
        raise CvrSettingsError(f"overlap must be 0 or 1 voxel, got {overlap!r}")


def block_grid(shape: tuple[int, ...], n: int) -> tuple[int, int, int]:
    """Number of blocks along each axis: ``ceil(shape / n)``."""
    return tuple(-(-int(s) // n) for s in shape)  # type: ignore[return-value]


def block_origins(grid: tuple[int, int, int], n: int, ids: np.ndarray | None = None) -> np.ndarray:
    """Array-index coordinates of the first owned voxel of each block, shape (B, 3), int64."""
    if ids is None:
        ids = np.arange(int(np.prod(grid)))
    b = np.stack(np.unravel_index(np.asarray(ids, dtype=np.int64), grid), axis=-1)
    return b * n


def split(
    data: np.ndarray, n: int, overlap: int = 0, ids: np.ndarray | None = None, dtype=np.float64
) -> np.ndarray:
    """Cut a volume into (expanded) subcubes.

    Parameters
    ----------
    data : ndarray, shape (n0, n1, n2)
        Volume in array-index order.
    n : int
        Subcube size (voxels owned per axis).
    overlap : int
        0, or 1 for the paper's ``(n+2)^3`` expanded subcubes.
    ids : int array, optional
        Flat block numbers to extract (default: all, in C order).
    dtype
        Output dtype (float64 by default: the transform runs in double precision).

    Returns
    -------
    ndarray, shape (B, m, m, m), ``m = n + 2*overlap``
    """
    grid = block_grid(data.shape, n)
    win = slab_windows(data, n, overlap, (0, grid[0]), 0.0, dtype)  # (g0, g1, g2, m, m, m)
    if ids is None:
        m = n + 2 * overlap
        return np.array(win.reshape(-1, m, m, m), copy=True)
    return win[np.unravel_index(np.asarray(ids, dtype=np.int64), grid)]


def slab_rows(shape: tuple[int, int, int], n: int, max_voxels: int) -> list[tuple[int, int]]:
    """Ranges ``(b0, b1)`` of block rows along axis 0, each covering at most ``max_voxels``
    voxels (at least one block row), that together cover the block grid in order."""
    grid = block_grid(shape, n)
    per = max(1, int(max_voxels) // max(1, n * int(shape[1]) * int(shape[2])))
    return [(b, min(b + per, grid[0])) for b in range(0, grid[0], per)]


def slab_windows(
    data: np.ndarray,
    n: int,
    overlap: int,
    rows: tuple[int, int],
    offset: float = 0.0,
    dtype=np.float64,
    edge: bool = False,
) -> np.ndarray:
    """The (expanded) subcubes of block rows ``b0 <= b < b1`` along axis 0, reading only
    voxel rows ``[b0*n - overlap, b1*n + overlap)`` of ``data`` (so a memory-mapped volume
    is read one slab at a time).

    Values are ``data - offset`` (in ``dtype``), zero outside the volume: block for block
    equal to ``split(data - offset, n, overlap)`` restricted to those rows.  With ``edge``
    (no overlap), voxels past the volume's far faces repeat its last voxel instead of
    zero (the DCT codec's padding, :mod:`core.codec.transforms`).  Returns a
    read-only view of shape ``(b1 - b0, g1, g2, m, m, m)``, block ``(b, i1, i2)`` being flat
    block ``(b0 + b) * g1 * g2 + i1 * g2 + i2``.
    """
    check_block(n, overlap)
    grid = block_grid(data.shape, n)
    b0, b1 = int(rows[0]), int(rows[1])
    if not 0 <= b0 < b1 <= grid[0]:
        raise CvrSettingsError(f"block rows {rows} outside the grid's 0..{grid[0]}")
    m = n + 2 * overlap
    lo, hi = b0 * n - overlap, b1 * n + overlap
    padded = np.zeros((hi - lo, grid[1] * n + 2 * overlap, grid[2] * n + 2 * overlap), dtype)
    s0, s1 = max(lo, 0), min(hi, data.shape[0])
    part = padded[
        s0 - lo : s1 - lo, overlap : overlap + data.shape[1], overlap : overlap + data.shape[2]
    ]
    part[...] = data[s0:s1]
    if offset:
        part -= offset
    if edge and overlap == 0:
        e0, e1, e2 = s1 - lo, data.shape[1], data.shape[2]
        padded[e0:] = padded[e0 - 1 : e0]
        padded[:, e1:] = padded[:, e1 - 1 : e1]
        padded[:, :, e2:] = padded[:, :, e2 - 1 : e2]
    return sliding_window_view(padded, (m, m, m))[::n, ::n, ::n]


def assemble(
    blocks: np.ndarray,
    shape: tuple[int, int, int],
    n: int,
    overlap: int = 0,
    ids: np.ndarray | None = None,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Place the owned ``n^3`` core of each block back into a volume of the true ``shape``.

    ``blocks`` has shape (B, m, m, m); ``ids`` names which flat blocks they are
    (default: all, C order).  Blocks not named stay as they are in ``out``
    (zeros by default).  Returns ``out`` (float32 unless ``out`` says otherwise).
    """
    grid = block_grid(shape, n)
    if out is None:
        out = np.zeros(shape, dtype=np.float32)
    core = blocks[:, overlap : overlap + n, overlap : overlap + n, overlap : overlap + n]
    if ids is None:
        ids = np.arange(int(np.prod(grid)))
    ids = np.asarray(ids, dtype=np.int64)
    b = np.stack(np.unravel_index(ids, grid), axis=1)
    whole = np.array([s // n for s in shape], np.int64)  # blocks wholly inside the volume
    inner = np.all(b < whole, axis=1)
    if inner.any():
        # View the whole-block part of the output as (g0, n, g1, n, g2, n) (splitting an
        # axis never copies) and scatter those blocks at once; only these voxels are written.
        w = tuple(int(g) * n for g in whole)
        view = out[: w[0], : w[1], : w[2]].reshape(whole[0], n, whole[1], n, whole[2], n)
        bi = b[inner]
        view[bi[:, 0], :, bi[:, 1], :, bi[:, 2], :] = core[inner]
    if not inner.all():
        # Blocks cut by the far faces: their voxels inside the volume, scattered at once.
        edge = ~inner
        r = np.arange(n)
        z, y, x = (b[edge, k, None] * n + r for k in range(3))  # (K, n) voxel coordinates
        keep = (
            (z < shape[0])[:, :, None, None]
            & (y < shape[1])[:, None, :, None]
            & (x < shape[2])[:, None, None, :]
        )
        zz, yy, xx = np.broadcast_arrays(
            z[:, :, None, None], y[:, None, :, None], x[:, None, None, :]
        )
        out[zz[keep], yy[keep], xx[keep]] = core[edge][keep]
    return out


def batch_size(m: int) -> int:
    """How many stored (m^3) subcubes one batch of :data:`BATCH_VOXELS` voxels holds (>= 1)."""
    return max(1, BATCH_VOXELS // (m**3))
