"""The two subcube transforms the codec stores, behind one interface.

``dht``  the paper's 3-D discrete Hartley transform (Eq. 12, :mod:`core.codec.hartley`):
         forward scaled by ``1/m^3``, zero padding past the volume's far edges, the
         ``ranked`` zig-zag.  Format version 1; kept to reproduce the paper's tables.
``dct``  the orthonormal 3-D DCT-II (the default, format version 2): a subcube has no
         periodic-extension jump at its faces, so far fewer high-frequency coefficients
         survive quantization; edge subcubes are padded by repeating the volume's last
         voxel (no jump there either); the ``paper`` zig-zag (indices are non-negative
         frequencies, so ``u + v + w`` is already low-first).

For the DCT-II with ``C[u, x] = a_u cos(pi (2x + 1) u / (2m))`` (``a_0 = sqrt(1/m)``,
``a_u = sqrt(2/m)``), a subcube's voxels are ``f = (C^T (x) C^T (x) C^T) c`` and its DFT of
Eq. 1 (``sum_x f(x) exp(-2 pi i u.x / m)``) is ``(A (x) A (x) A) c`` with the complex
``m x m`` matrix ``A = F C^T``: a fixed separable linear map of the stored coefficients.
The renderers project DHT spectra (Eq. 12 normalisation); :func:`dct_to_dht` gives them
``H = (Re F - Im F) / m^3`` of that DFT in three small matrix products per subcube, so
every projection path reads a DCT file without reconstructing its voxels.

Parseval: the orthonormal DCT keeps the sum of squares, so a subcube's summed squared
voxel error equals its summed squared coefficient error (``parseval = 1``); for the
DHT of Eq. 12 it is ``m^3`` times it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..errors import CvrSettingsError
from . import hartley

__all__ = [
    "TRANSFORMS",
    "Transform",
    "transform",
    "dct_matrix",
    "dct3",
    "idct3",
    "dct_to_dht",
]

TRANSFORMS = ("dct", "dht")
#: Largest subcube side transformed through a Kronecker product of two axes (above it the
#: m^2 x m^2 product costs more than the transposes it saves).
KRON_MAX = 8


@lru_cache(maxsize=16)
def dct_matrix(m: int) -> np.ndarray:
    """The orthonormal DCT-II matrix ``C`` (m, m), float64: ``c = C f`` along one axis."""
    x = np.arange(m)
    u = x[:, None]
    c = np.cos(np.pi * (2 * x[None, :] + 1) * u / (2 * m)) * np.sqrt(2.0 / m)
    c[0] /= np.sqrt(2.0)
    c.setflags(write=False)
    return c


def _separable(blocks: np.ndarray, mats: tuple[np.ndarray, ...]) -> np.ndarray:
    """``(M0 (x) M1 (x) M2)`` applied to the last three axes of (B, m, m, m) ``blocks``
    (``out[b, i, j, k] = sum M0[i, x] M1[j, y] M2[k, z] blocks[b, x, y, z]``), as three
    2-D matrix products (one BLAS call each)."""
    B, m = blocks.shape[0], blocks.shape[-1]
    M0, M1, M2 = mats
    if B == 0:
        return np.zeros((0, M0.shape[0], M1.shape[0], M2.shape[0]), np.result_type(blocks, M0))
    if m <= KRON_MAX and all(M.shape == (m, m) for M in mats):
        # Small subcubes: the last two axes at once through their Kronecker product (one
        # m^2 x m^2 product, no transpose), then the first axis as a batched product:
        # two passes over the blocks instead of three products with copies between.
        y = blocks.reshape(B * m, m * m) @ np.kron(M1, M2).T
        return np.matmul(M0, y.reshape(B, m, m * m)).reshape(B, m, m, m)
    x = blocks.reshape(-1, m) @ M2.T  # (b, x, y, k)
    x = np.ascontiguousarray(x.reshape(B, m, m, -1).transpose(0, 1, 3, 2)).reshape(-1, m) @ M1.T
    k, j = M2.shape[0], M1.shape[0]
    x = x.reshape(B, m, k, j).transpose(0, 3, 2, 1)  # (b, j, k, x)
    x = np.ascontiguousarray(x).reshape(-1, m) @ M0.T  # (b, j, k, i)
    return np.ascontiguousarray(x.reshape(B, j, k, -1).transpose(0, 3, 1, 2))


def dct3(f: np.ndarray, dtype: type = np.float64) -> np.ndarray:
    """Orthonormal 3-D DCT-II of every (m, m, m) block of ``f`` (B, m, m, m), in ``dtype``."""
    C = dct_matrix(f.shape[-1]).astype(dtype)
    return _separable(np.asarray(f, dtype), (C, C, C))


def idct3(c: np.ndarray, dtype: type = np.float64) -> np.ndarray:
    """Inverse of :func:`dct3` (the DCT-III), in ``dtype``."""
    Ct = np.ascontiguousarray(dct_matrix(c.shape[-1]).T).astype(dtype)
    return _separable(np.asarray(c, dtype), (Ct, Ct, Ct))


@lru_cache(maxsize=16)
def _dft_of_dct(m: int) -> np.ndarray:
    """``A = F C^T`` (m, m) complex128: the 1-D DFT of the voxels from their DCT-II coefficients."""
    x = np.arange(m)
    F = np.exp(-2j * np.pi * np.outer(x, x) / m)
    A = F @ dct_matrix(m).T
    A.setflags(write=False)
    return A


def dct_to_dht(c: np.ndarray, dtype: type = np.float64) -> np.ndarray:
    """DHT spectra (Eq. 12, forward scale ``1/m^3``) of subcubes from their orthonormal
    DCT-II coefficients (B, m, m, m), in ``dtype``: ``(Re - Im)`` of ``(A (x) A (x) A) c / m^3``.

    The first product is real times complex (coefficients are real), the next two complex;
    the result equals ``hartley.dht3(idct3(c))`` to rounding."""
    m = c.shape[-1]
    cdt = np.complex64 if np.dtype(dtype) == np.float32 else np.complex128
    A = (_dft_of_dct(m) / m).astype(cdt)  # the 1/m^3 of Eq. 12, one m per axis
    x = _separable(np.asarray(c, dtype).astype(cdt), (A, A, A))
    return (x.real - x.imag).astype(dtype, copy=False)


@dataclass(frozen=True)
class Transform:
    """One subcube transform: its name, the file format version that stores it, the
    zig-zag mode and edge padding it uses, and Parseval's factor (summed squared voxel
    error per summed squared coefficient error of one block)."""

    name: str
    format_major: int
    zigzag: str
    edge_padding: str
    parseval_m3: bool

    def parseval(self, m: int) -> float:
        """Summed squared voxel error of an m^3 block per summed squared coefficient error."""
        return float(m) ** 3 if self.parseval_m3 else 1.0

    def forward(self, blocks: np.ndarray, dtype: type = np.float64) -> np.ndarray:
        """Coefficients of (B, m, m, m) voxel blocks, in ``dtype``."""
        if self.name == "dht":
            return hartley.dht3(blocks).astype(dtype, copy=False)
        return dct3(blocks, dtype)

    def inverse(self, coeffs: np.ndarray, dtype: type = np.float64) -> np.ndarray:
        """Voxel blocks of (B, m, m, m) coefficients, in ``dtype``."""
        if self.name == "dht":
            return hartley.idht3(coeffs).astype(dtype, copy=False)
        return idct3(coeffs, dtype)

    def to_dht(self, coeffs: np.ndarray, dtype: type = np.float64) -> np.ndarray:
        """The DHT spectra the renderers project (Eq. 12), from stored coefficients."""
        if self.name == "dht":
            return np.asarray(coeffs).astype(dtype, copy=False)
        return dct_to_dht(coeffs, dtype)


_REGISTRY = {
    "dht": Transform("dht", 1, "ranked", "zero", True),
    "dct": Transform("dct", 2, "paper", "edge", False),
}


def transform(name: str) -> Transform:
    """The :class:`Transform` called ``name`` (one of :data:`TRANSFORMS`)."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise CvrSettingsError(f"transform must be one of {TRANSFORMS}, got {name!r}") from None
