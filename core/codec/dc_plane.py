"""The DC plane of a format-2 volume: every subcube's quantized DC, coded apart.

Neighbouring subcubes have similar means, so the DC values (one per subcube, the grid's
``g0 x g1 x g2`` integers) are coded as the residuals of the 3-D Lorenzo predictor

    r = D0 D1 D2 d        (D_k: the backward difference along grid axis k, d = 0 before 0),

which the decoder inverts exactly with three cumulative sums.  The residuals are
run-length + Huffman coded (:mod:`core.codec.entropy`) with their own table, one stream per
grid row ``(i0, i1)`` of ``g2`` values: a flat region or the background costs a few bits per
row.  The plane is decoded in one batched call (all rows at once, in parallel lanes),
once per volume; a renderer then reads any subcube's DC from it.
"""

from __future__ import annotations

import numpy as np

from ..errors import CvrFormatError
from .entropy import EncodedRows, decode_rows, encode_rows

__all__ = ["residuals", "reconstruct", "encode_plane", "decode_plane", "DC_LIMIT"]

#: Largest |DC| a plane may hold: the 3-D residual of values up to this fits the run-length
#: coder's 31-bit magnitudes (8 times the largest value).
DC_LIMIT = (1 << 27) - 1


def residuals(dc: np.ndarray) -> np.ndarray:
    """The Lorenzo residuals (int64, same (g0, g1, g2) shape) of a DC plane."""
    r = np.asarray(dc, dtype=np.int64)
    for axis in range(3):
        r = np.diff(r, axis=axis, prepend=0)
    return r


def reconstruct(r: np.ndarray) -> np.ndarray:
    """The DC plane (int64) of Lorenzo residuals: the exact inverse of :func:`residuals`."""
    d = np.asarray(r, dtype=np.int64)
    for axis in range(3):
        d = np.cumsum(d, axis=axis)
    return d


def encode_plane(dc: np.ndarray, grid: tuple[int, int, int]) -> EncodedRows:
    """Code the DC plane ``dc`` (any integer shape with ``prod(grid)`` values, C order)."""
    d = np.asarray(dc, dtype=np.int64).reshape(grid)
    if d.size and np.abs(d).max() > DC_LIMIT:
        raise CvrFormatError(f"a DC value exceeds the plane's limit of {DC_LIMIT}")
    return encode_rows(residuals(d).reshape(grid[0] * grid[1], grid[2]))


def decode_plane(enc: EncodedRows, grid: tuple[int, int, int]) -> np.ndarray:
    """The flat (g0*g1*g2,) int64 DC plane of :func:`encode_plane`'s rows."""
    n_rows = grid[0] * grid[1]
    if enc.n_rows != n_rows or enc.row_length != grid[2]:
        raise CvrFormatError("the DC plane's rows do not match the subcube grid")
    rows = decode_rows(
        enc.payload, enc.bit_offsets, enc.table, enc.row_length, enc.bit_lengths
    )
    return reconstruct(rows.reshape(grid)).reshape(-1)
