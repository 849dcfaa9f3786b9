"""Voxels back from a :class:`CompressedVolume` (Fig. 1b): the whole volume
(:func:`decode`) or one index box of it (:func:`decode_box`), by the inverse DHT of
Eq. 12 of the dequantized spectra (or the stored DCT's inverse)."""

from __future__ import annotations

import numpy as np

from ..errors import CvrSettingsError
from ..workers import Workers, resolve_threads
from . import blocks, hartley, transforms
from .model import CompressedVolume, add_offset, wide_range
from .settings import Progress
from .spectra import entropy_rows, render_spectra, rows_to_coefficients

__all__ = ["decode", "decode_box", "MAX_DECODE_VOXELS"]

MAX_DECODE_VOXELS = 1 << 31  # 8 GiB of float32: decode() refuses larger outputs up front


def _voxels(cv: CompressedVolume, ids: np.ndarray) -> np.ndarray:
    """Voxel blocks (B, m, m, m) float64 of non-empty subcubes ``ids``, minus the value
    offset: the stored transform's inverse of their dequantized coefficients."""
    rows = entropy_rows(cv, ids)
    tr = transforms.transform(cv.transform)
    return tr.inverse(rows_to_coefficients(rows, cv.step_base, cv.dc_step, cv.settings))


def decode(
    cv: CompressedVolume, progress: Progress | None = None, threads: int | None = None
) -> np.ndarray:
    """Reconstruct the volume (Fig. 1b): float32 array of the true shape, original value offset.

    Batches of subcubes are decoded by ``threads`` worker threads (default: every core,
    :func:`core.workers.resolve_threads`); each writes its own subcubes' voxels, so the
    result does not depend on the count.  Refuses (CvrSettingsError) volumes over
    ``MAX_DECODE_VOXELS`` voxels before allocating; render such volumes straight from the
    compressed data instead, in bounded memory.
    """
    nvox = int(cv.shape[0]) * int(cv.shape[1]) * int(cv.shape[2])
    if nvox > MAX_DECODE_VOXELS:
        raise CvrSettingsError(
            f"decoding {cv.shape} needs {4 * nvox / 2**30:.0f} GiB, over the limit of "
            f"{MAX_DECODE_VOXELS} voxels; render it from the compressed data instead"
        )
    n, ov = cv.settings.block, cv.settings.overlap
    wide = wide_range(cv.value_min, cv.value_max)
    out = np.full(cv.shape, cv.value_min, np.float32) if wide else np.zeros(cv.shape, np.float32)
    ids = cv.block_ids
    per = blocks.batch_size(cv.m)
    batches = [ids[i : i + per] for i in range(0, len(ids), per)]
    workers = Workers(resolve_threads(threads))

    def one(b: np.ndarray) -> None:
        vox = _voxels(cv, b)
        if wide:
            add_offset(vox, cv.value_min)
        blocks.assemble(vox, cv.shape, n, ov, b, out)  # disjoint voxels per subcube

    for g in range(0, len(batches), workers.threads):
        group = batches[g : g + workers.threads]
        workers.map(one, group)
        if progress:
            done = min(len(ids), (g + len(group)) * per)
            progress(done / max(1, len(ids)), "decoding subcubes")
    if cv.value_min != 0 and not wide:
        out += np.float32(cv.value_min)
    return out


def decode_box(cv: CompressedVolume, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Normalised density ``(value - value_min) / value_range`` of the voxels ``[lo, hi)``
    (index box, clipped to the volume), float32 of the clipped box's shape: only the subcubes
    that meet the box are decoded, so a renderer can read a small region (the near field
    of a pinhole eye inside the volume, :mod:`core.render.perspective_split`) without the volume.
    The same voxels as ``decode`` (then normalised) gives there."""
    shape = np.asarray(cv.shape, np.int64)
    lo = np.clip(np.asarray(lo, np.int64), 0, shape)
    hi = np.clip(np.asarray(hi, np.int64), lo, shape)
    n, ov = cv.settings.block, cv.settings.overlap
    g_lo, g_hi = lo // n, -(-hi // n)
    local = tuple(int(x) for x in g_hi - g_lo)
    out = np.zeros(tuple(int(x) * n for x in local), np.float32)
    if min(local) > 0:
        gi = np.meshgrid(*(np.arange(a, b) for a, b in zip(g_lo, g_hi, strict=True)), indexing="ij")
        ids = np.ravel_multi_index(tuple(g.ravel() for g in gi), cv.grid)
        have = ~cv.empty[ids]
        if have.any():
            vox = hartley.idht3(render_spectra(cv, ids[have], dtype=np.float64))
            core = vox[:, ov : ov + n, ov : ov + n, ov : ov + n].astype(np.float32)
            lb = [g.ravel()[have] - g0 for g, g0 in zip(gi, g_lo, strict=True)]
            view = out.reshape(local[0], n, local[1], n, local[2], n)
            view[lb[0], :, lb[1], :, lb[2], :] = core
    o = lo - g_lo * n
    return np.ascontiguousarray(
        out[o[0] : o[0] + hi[0] - lo[0], o[1] : o[1] + hi[1] - lo[1], o[2] : o[2] + hi[2] - lo[2]]
    )
