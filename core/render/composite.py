"""Macro-voxel aggregation and front-to-back compositing (paper Sec. 3.3, Eqs. 19-30).

A ray crosses a subcube along a segment of index-space length ``n`` (voxels,
fractional or 0).  The compressed renderer only knows the projection sum
``sum D`` over that segment; :func:`aggregate` turns it into the segment's
premultiplied colour ``C_sub`` and opacity ``O_sub``, and
:func:`composite_front_to_back` accumulates segments front to back with
Eqs. 29-30.  The ground-truth ray caster uses the same two functions with one
sample per segment (``n = step``), so both renderers share one shading model.

Conventions
-----------
* ``D_avg = sum D / n`` is clamped to [0, 1] (``D_avg = 0`` where ``n = 0``).  Fourier
  ringing can make ``sum D`` slightly negative or ``D_avg`` exceed 1; clamping keeps
  opacities in [0, 1] and matches the transfer functions, which clamp ``D`` likewise.
  For ``"exponential"`` this means Eq. 24 is applied to ``sum D`` clamped to ``[0, n]``.
* X-ray (``"xray"``) segments are not clamped: ``C_sub = k sum D`` (Eq. 27) stays linear
  in the projection sums, so the image is exactly ``k`` times the line integral.
* Colours are premultiplied by opacity and have one channel when the transfer
  function is grey (``compact=True``) or three.
"""

from __future__ import annotations

import numpy as np

from ..errors import CvrSettingsError
from .transfer import TransferFunction

__all__ = [
    "LENS_FLOOR",
    "aggregate",
    "aggregate_avg",
    "composite_front_to_back",
    "mean_depth",
    "xray_alpha",
    "finish_rgba",
    "windows_open",
    "open_count_table",
]

#: The renderers' fringe guard (``min_len`` of :func:`aggregate`): where band limiting or
#: the interpolant's spread leaves a sliver of path (``n`` below one voxel) under a nonzero
#: sum, ``D_avg`` is the mean over at least this many voxels, so a fringe cannot turn
#: bright or opaque from ringing alone.
LENS_FLOOR = 1.0


def aggregate_avg(
    tf: TransferFunction, d_avg: np.ndarray, path_len: np.ndarray, *, compact: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Colour and opacity of a segment of constant density ``d_avg`` and length ``n``.

    ``O_sub = 1 - (1 - O(D_avg))**n`` (Eq. 26; equal to Eq. 24 for ``"exponential"``)
    and ``C_sub = C(D_avg) O(D_avg) (1 - (1 - O(D_avg))**n) / O(D_avg)`` (Eq. 28), which is
    evaluated as ``C(D_avg) O_sub`` so that ``O(D_avg) = 0`` needs no division.

    Parameters
    ----------
    tf : TransferFunction
        Not ``"xray"`` (X-ray segments need the sum, see :func:`aggregate`).
    d_avg : ndarray, float32, shape (...)
        Mean normalised density over the segment (clamped to [0, 1]).
    path_len : ndarray, float32, broadcastable to ``d_avg``
        Segment length in voxels, ``>= 0`` (negative treated as 0).
    compact : bool
        Return one colour channel for grey transfer functions.

    Returns
    -------
    rgb : ndarray, float32, shape (..., 3) or (..., 1)
        Premultiplied colour ``C_sub``.
    alpha : ndarray, float32, shape (...)
        ``O_sub``.
    """
    if tf.kind == "xray":
        raise CvrSettingsError("X-ray segments are defined by their sum: use aggregate()")
    alpha = tf.segment_opacity(d_avg, path_len)
    c = tf.color_compact(d_avg)
    if not compact and c.shape[-1] == 1:
        c = np.broadcast_to(c, c.shape[:-1] + (3,))
    return c * alpha[..., None], alpha


def aggregate(
    tf: TransferFunction,
    sum_d: np.ndarray,
    path_len: np.ndarray,
    *,
    compact: bool = False,
    min_len: float = 0.0,
    mass_min_len: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Macro-voxel colour and opacity of one ray segment from its projection sum (Sec. 3.3).

    Parameters
    ----------
    tf : TransferFunction
    sum_d : array_like, float32, shape (...)
        ``sum D`` over the segment: the line integral of normalised density along the
        segment, in density x voxels.
    path_len : array_like, float32, broadcastable to ``sum_d``
        The segment's index-space length ``n`` in voxels (may be fractional or 0).
    compact : bool
        Return one colour channel for grey transfer functions (``tf.is_grey``).
    min_len : float
        ``D_avg = sum D / max(n, min_len)`` (the renderers pass :data:`LENS_FLOOR`);
        Eq. 26 still uses the segment's own ``n``.
    mass_min_len : float
        For ``"exponential"``, the sum is clipped to ``[0, max(n, mass_min_len)]``.  Layer
        compositing passes :data:`LENS_FLOOR`: rays grazing the support still carry the
        tent's spread, and with the floor thinner layers keep helping (dense 32^3 blobs,
        view (0.3, 0.5, 0.8): one-voxel layers 1.18 against 1.24 for two-voxel ones,
        `bench_render --part layers`).  Per-subcube compositing passes 0.

    Returns
    -------
    rgb : ndarray, float32, shape (..., 3) or (..., 1)
        Premultiplied ``C_sub``: ``k sum D`` (Eq. 27) for ``"xray"``, otherwise
        ``C(D_avg) O_sub`` (Eq. 28).
    alpha : ndarray, float32, shape (...)
        ``O_sub``: 0 for ``"xray"``; ``1 - exp(-k sum D)`` for ``"exponential"`` (Eq. 24,
        exact from the sum, which is clipped to the physical range ``[0, n]`` (see
        ``mass_min_len``): negative ringing adds no light and a sum above ``n`` is density
        above 1);
        ``1 - (1 - O(D_avg))**n`` otherwise (Eq. 26).

    Notes
    -----
    ``n = 0`` gives a fully transparent black segment; ``O(D_avg) = 1`` gives
    ``O_sub = 1`` for any ``n > 0``; ``k = 0`` gives a transparent segment; huge ``k``
    saturates to ``O_sub = 1`` -- none produce NaN or Inf.
    """
    s = np.asarray(sum_d, dtype=np.float32)
    n = np.maximum(np.asarray(path_len, dtype=np.float32), np.float32(0))
    if tf.kind == "xray":
        return _aggregate_xray(tf, s, n, compact)
    if s.shape != n.shape:
        s, n = np.broadcast_arrays(s, n)
    den = np.maximum(n, np.float32(min_len))
    d_avg = _clamped_mean(tf, s, den, min_len)
    if tf.kind != "exponential":
        return aggregate_avg(tf, d_avg, n, compact=compact)
    # the mass cap max(n, mass_min_len) is den when both floors are one (layer compositing)
    cap = den if mass_min_len is min_len else np.maximum(n, np.float32(mass_min_len))
    return _aggregate_exponential(tf, s, d_avg, cap, compact)


def _aggregate_xray(
    tf: TransferFunction, s: np.ndarray, n: np.ndarray, compact: bool
) -> tuple[np.ndarray, np.ndarray]:
    """X-ray segment: ``C_sub = k sum D`` (Eq. 27), ``O_sub = 0``; float32."""
    s, n = np.broadcast_arrays(s, n)
    rgb = (np.float32(tf.k) * s)[..., None]
    if not compact:
        rgb = np.broadcast_to(rgb, rgb.shape[:-1] + (3,))
    return rgb.astype(np.float32), np.zeros(s.shape, np.float32)


def _clamped_mean(
    tf: TransferFunction, s: np.ndarray, den: np.ndarray, min_len: float
) -> np.ndarray:
    """``D_avg = sum D / den`` clamped to [0, 1], float32 (0 where ``den = 0``)."""
    # clips as maximum then minimum (np.clip's values, without its wrapper's cost per call)
    if tf.kind == "exponential" and np.ndim(min_len) == 0 and min_len > 0:
        # den > 0 wherever it is a number (a NaN length gives NaN here either way)
        d_avg = np.empty(s.shape, np.float32)
        np.divide(s, den, out=d_avg)
    else:
        d_avg = np.zeros(s.shape, np.float32)
        np.divide(s, den, out=d_avg, where=den > 0)
    np.maximum(d_avg, np.float32(0), out=d_avg)
    np.minimum(d_avg, np.float32(1), out=d_avg)
    return d_avg


def _aggregate_exponential(
    tf: TransferFunction, s: np.ndarray, d_avg: np.ndarray, cap: np.ndarray, compact: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Exponential segment: ``O_sub = 1 - exp(-k clip(sum D, 0, cap))`` (Eq. 24), Eq. 28 colour."""
    # alpha = -expm1(-k clip(s, 0, cap)), in place
    alpha = np.empty(s.shape, np.float32)
    np.maximum(s, np.float32(0), out=alpha)
    np.minimum(alpha, cap, out=alpha)
    np.multiply(alpha, -np.float32(tf.k), out=alpha)
    np.expm1(alpha, out=alpha)
    np.negative(alpha, out=alpha)
    if tf.is_grey:  # C(D) = D, already in [0, 1]
        rgb = np.multiply(d_avg, alpha)[..., None]
        return (rgb if compact else np.repeat(rgb, 3, axis=-1)), alpha
    c = tf.color_compact(d_avg)
    return c * alpha[..., None], alpha


def open_count_table(image: np.ndarray, level: float) -> np.ndarray:
    """Summed-area table of ``image < level``, int32 (H + 1, W + 1): entry ``[r, c]``
    counts those pixels in rows ``< r`` and columns ``< c`` (:func:`windows_open`)."""
    H, W = image.shape
    sat = np.zeros((H + 1, W + 1), np.int32)
    np.cumsum(image < level, axis=0, dtype=np.int32, out=sat[1:, 1:])
    np.cumsum(sat[1:, 1:], axis=1, out=sat[1:, 1:])
    return sat


def windows_open(
    image: np.ndarray | None,
    starts: np.ndarray,
    size: tuple[int, int] | np.ndarray,
    level: float,
    table: np.ndarray | None = None,
) -> np.ndarray:
    """Whether some pixel of ``image`` (H, W) under each window is below ``level``, bool
    (B,), by counting those pixels in a summed-area table (four lookups per window instead
    of gathering its pixels).  The renderers' early termination: a subcube whose window's
    accumulated opacity is nowhere below ``1 - eps`` is hidden.

    ``starts`` (B, 2) are the windows' first (column, row), ``size`` is (rows, cols), one
    for all or (B, 2) per window; parts of a window outside the image read the nearest edge
    pixel (each window is clipped to the image, at least its edge row or column).
    ``table``: :func:`open_count_table` of ``image`` and ``level``, when the caller keeps it
    for several calls (``image`` is then not read).  A NaN pixel is not below ``level``.
    """
    if table is None:
        table = open_count_table(image, level)
    H, W = table.shape[0] - 1, table.shape[1] - 1
    size = np.asarray(size, np.int64)
    S_r, S_c = (size[0], size[1]) if size.ndim == 1 else (size[:, 0], size[:, 1])
    if len(starts) == 0:
        return np.zeros(0, bool)
    ra = np.clip(starts[:, 1], 0, H - 1)
    rb = np.clip(starts[:, 1] + (S_r - 1), 0, H - 1) + 1
    ca = np.clip(starts[:, 0], 0, W - 1)
    cb = np.clip(starts[:, 0] + (S_c - 1), 0, W - 1) + 1
    count = table[rb, cb] - table[ra, cb] - table[rb, ca] + table[ra, ca]
    return count > 0


def composite_front_to_back(
    acc_rgb: np.ndarray, acc_a: np.ndarray, rgb: np.ndarray, a: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Add one segment behind the accumulated image, in place (Eqs. 29-30).

    ``C_out = (1 - O_in) C_sub + C_in`` and ``O_out = (1 - O_in) O_sub + O_in``.  With
    premultiplied per-sample colour ``C_v O_v`` these are also the per-voxel Eqs. 19-20.
    For X-ray segments (``O_sub = 0``) the accumulated opacity stays 0 and the
    equations reduce to the plain sum of Eq. 17.

    Parameters
    ----------
    acc_rgb : ndarray, float32, shape (..., C), modified in place
        Accumulated premultiplied colour (C = 1 or 3).
    acc_a : ndarray, float32, shape (...), modified in place
        Accumulated opacity.
    rgb : ndarray, shape (..., C) or broadcastable
        The segment's premultiplied colour ``C_sub``.
    a : ndarray, shape (...)
        The segment's opacity ``O_sub``.

    Returns
    -------
    (acc_rgb, acc_a) : the same arrays, for chaining.
    """
    trans = np.float32(1) - acc_a
    acc_rgb += trans[..., None] * rgb
    trans *= a
    acc_a += trans
    return acc_rgb, acc_a


def mean_depth(dnum: np.ndarray, dw: np.ndarray, empty: float = np.inf) -> np.ndarray:
    """The renderers' depth image: the light-weighted mean depth ``dnum / dw`` (the sums of
    ``w t`` and ``w`` over a ray's segments, ``w`` the light each adds: transmittance times
    opacity, Eqs. 29-30), ``empty`` where a pixel took less than ``1e-6`` of light."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(dw > 1e-6, dnum / np.maximum(dw, 1e-30), empty)


def xray_alpha(sum_d: np.ndarray, k: float = 1.0) -> np.ndarray:
    """Alpha (coverage) of an X-ray image pixel: ``A = 1 - exp(-k sum D)``.

    The X-ray colour ``k sum D`` (Eq. 17/27) carries no opacity; for compositing the
    image over a scene its alpha is defined as the opacity the same line integral
    would have under the exponential model (Eq. 24).  Negative sums (Fourier ringing)
    give 0.  Pass either ``(sum D, k)`` or the X-ray colour ``(k sum D, 1)``.

    Parameters
    ----------
    sum_d : array_like, shape (...)
        Line integral of normalised density (density x voxels), or the X-ray colour.
    k : float
        Gain (``>= 0``).

    Returns
    -------
    ndarray, float32, shape (...), values in [0, 1].
    """
    s = np.maximum(np.asarray(sum_d, dtype=np.float32), np.float32(0))
    return -np.expm1(-(np.float32(k) * s))


def finish_rgba(tf: TransferFunction, acc_rgb: np.ndarray, acc_a: np.ndarray) -> np.ndarray:
    """Assemble the final premultiplied RGBA image from accumulated colour and opacity.

    Grey (one-channel) colour is broadcast to R = G = B.  For ``"xray"`` the alpha is
    :func:`xray_alpha` of the colour (which is ``k sum D``); otherwise the accumulated
    opacity of Eq. 30.

    Parameters
    ----------
    tf : TransferFunction
    acc_rgb : ndarray, shape (..., 1) or (..., 3)
    acc_a : ndarray, shape (...)

    Returns
    -------
    ndarray, float32, shape (..., 4)
    """
    out = np.empty(acc_a.shape + (4,), np.float32)
    out[..., :3] = acc_rgb
    if tf.kind == "xray":
        out[..., 3] = xray_alpha(out[..., 0], 1.0)
    else:
        out[..., 3] = acc_a
    return out
