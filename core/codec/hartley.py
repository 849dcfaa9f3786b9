"""The 3-D discrete Hartley transform of Eq. 12, batched over subcubes, through FFTs.

    H(u, v, w) = S * sum_{x,y,z} f(x, y, z) * cas(2*pi*(u*x + v*y + w*z) / N),  cas = cos + sin

with ``S = 1/N^3`` forward and ``S = 1`` inverse (paper, Eq. 12).  With the
FFT's ``F = sum f exp(-i theta)``, ``Re F = sum f cos`` and ``Im F = -sum f sin``,
so ``H = S * (Re F - Im F)``.  The DHT is its own inverse up to the factor
``N^3``; it is real, so quantization and storage need no complex numbers, and the
DFT needed by the renderer follows exactly from it (:func:`dht_to_dft`).

All functions take arrays of shape (..., m, m, m) and transform the last three
axes of every block in one FFT call.
"""

from __future__ import annotations

import numpy as np

__all__ = ["dht3", "idht3", "dht_to_dft", "dft_to_dht"]

_AXES = (-3, -2, -1)


def dht3(f: np.ndarray) -> np.ndarray:
    """Forward 3-D DHT (Eq. 12, S = 1/N^3) of every block; float64 result, same shape."""
    m3 = np.prod(f.shape[-3:])
    F = np.fft.fftn(f, axes=_AXES)
    return (F.real - F.imag) / m3


def idht3(h: np.ndarray) -> np.ndarray:
    """Inverse 3-D DHT (Eq. 12, S = 1) of every block; float64 result, same shape."""
    F = np.fft.fftn(h, axes=_AXES)
    return F.real - F.imag


def _negate_freq(h: np.ndarray) -> np.ndarray:
    """``h(-u, -v, -w)`` (indices modulo m) on the last three axes."""
    return np.roll(np.flip(h, axis=_AXES), 1, axis=_AXES)


def dht_to_dft(h: np.ndarray) -> np.ndarray:
    """DFT coefficients with the same normalisation, from DHT coefficients.

    ``F(k) = (H(k) + H(-k))/2 - i (H(k) - H(-k))/2`` (the DFT of Eq. 1 when
    ``h = dht3(f)``).  Exact; costs one flip per block.
    """
    hn = _negate_freq(h)
    return 0.5 * (h + hn) - 0.5j * (h - hn)


def dft_to_dht(F: np.ndarray) -> np.ndarray:
    """Inverse of :func:`dht_to_dft` for the DFT of a real signal: ``H = Re F - Im F``."""
    return F.real - F.imag
