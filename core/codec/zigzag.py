"""3-D zig-zag order of the coefficients of a subcube (paper Sec. 2).

The paper's order: ``(u1, v1, w1)`` precedes ``(u2, v2, w2)`` when
``u1 + v1 + w1 < u2 + v2 + w2``; inside each plane ``u + v + w = K`` the points
follow a 2-D zig-zag.  We define that 2-D zig-zag as JPEG's over the plane's
``(u, v)`` coordinates: diagonals ``d = u + v`` (so ``w = K - d``) in increasing
``d``, walking ``u`` upward when ``d + K`` is even and downward otherwise, so the
path turns at each diagonal like JPEG's.

``paper`` mode applies this to the raw DFT/DHT indices ``0..m-1``.  For the
DFT and DHT the indices above ``m/2`` are negative frequencies (low, not high),
so ``ranked`` mode (the default) applies the same traversal to frequency ranks
``0, +1, -1, +2, -2, ...`` (index ``u`` has rank 0 for ``u = 0``, ``2u - 1``
for ``1 <= u <= m/2`` and ``2(m - u)`` above), which sorts coefficients by
``|u| + |v| + |w|`` of the signed frequencies.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from ..errors import CvrSettingsError

__all__ = ["zigzag_3d", "frequency_rank", "coefficient_order", "ZIGZAG_MODES"]

ZIGZAG_MODES = ("ranked", "paper")


@lru_cache(maxsize=64)
def zigzag_3d(m: int) -> np.ndarray:
    """The paper's 3-D zig-zag over an ``m^3`` cube as an (m^3, 3) int array of (u, v, w)."""
    u, v, w = np.meshgrid(np.arange(m), np.arange(m), np.arange(m), indexing="ij")
    u, v, w = u.ravel(), v.ravel(), w.ravel()
    K = u + v + w
    d = u + v
    walk = np.where((d + K) % 2 == 0, u, -u)
    order = np.lexsort((walk, d, K))  # primary K, then diagonal d, then the walk
    out = np.stack([u[order], v[order], w[order]], axis=1)
    out.setflags(write=False)
    return out


def frequency_rank(m: int) -> np.ndarray:
    """Rank of each index ``0..m-1`` by signed frequency magnitude (0, +1, -1, +2, ...)."""
    u = np.arange(m)
    return np.where(u == 0, 0, np.where(u <= m // 2, 2 * u - 1, 2 * (m - u)))


@lru_cache(maxsize=64)
def coefficient_order(m: int, mode: str = "ranked") -> np.ndarray:
    """Flat C-order indices into an (m, m, m) spectrum, in zig-zag order (a permutation).

    ``spectrum.reshape(-1)[coefficient_order(m)]`` is the zig-zagged sequence; the
    inverse permutation is ``np.argsort(order)``.
    """
    if mode not in ZIGZAG_MODES:
        raise CvrSettingsError(f"zig-zag mode must be one of {ZIGZAG_MODES}, got {mode!r}")
    zz = zigzag_3d(m)
    if mode == "ranked":
        inv_rank = np.argsort(frequency_rank(m))  # rank -> index
        zz = inv_rank[zz]
    flat = np.ravel_multi_index((zz[:, 0], zz[:, 1], zz[:, 2]), (m, m, m))
    flat.setflags(write=False)
    return flat
