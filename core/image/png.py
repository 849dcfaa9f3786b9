"""8-bit RGBA PNG previews, written with zlib + struct only (no imaging library).

The renderers produce premultiplied linear RGBA; PNG stores straight
(un-premultiplied) alpha.  :func:`write_png` scales the colour by an exposure,
un-premultiplies (pixels with alpha 0 get colour 0), clips to [0, 1] and
quantises to 8 bits (round to nearest).  Values are written as they are, with no
transfer curve: the PNG is a preview, the EXR is the data.  Composited over a
background ``bg`` by any viewer, the PNG shows ``exposure * C + (1 - A) * bg``
wherever the straight colour did not clip.
"""

from __future__ import annotations

import os
import struct
import zlib

import numpy as np

from ..errors import CvrInputError, CvrSettingsError
from ..files.atomic import atomic_write

__all__ = ["write_png", "encode_png", "auto_exposure", "AUTO_PERCENTILE"]

#: Percentile of the non-zero colour values that "auto" exposure maps to 1.
AUTO_PERCENTILE = 99.5

_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _chunk(kind: bytes, data: bytes) -> bytes:
    return (
        struct.pack(">I", len(data))
        + kind
        + data
        + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    )


def auto_exposure(rgba: np.ndarray) -> float:
    """Scale mapping the 99.5th percentile of the non-zero colour values to 1.

    Parameters
    ----------
    rgba : ndarray, float, shape (H, W, 4), premultiplied

    Returns
    -------
    float
        ``1 / percentile``, or 1.0 for an image without positive colour.
    """
    c = rgba[..., :3]
    pos = c[c > 0]
    if pos.size == 0:
        return 1.0
    p = float(np.percentile(pos, AUTO_PERCENTILE))
    return 1.0 / p if p > 0 else 1.0


def _to_straight_u8(rgba: np.ndarray, scale: float) -> np.ndarray:
    a = np.clip(rgba[..., 3:4], 0.0, 1.0)
    c = rgba[..., :3] * np.float32(scale)
    straight = np.zeros_like(c)
    np.divide(c, a, out=straight, where=a > 0)
    out = np.empty(rgba.shape, np.uint8)
    out[..., :3] = np.rint(np.clip(straight, 0.0, 1.0) * 255.0)
    out[..., 3:] = np.rint(a * 255.0)
    return out


def encode_png(pixels: np.ndarray, text: dict[str, str] | None = None) -> bytes:
    """Encode 8-bit RGBA pixels as a PNG file (colour type 6, "Up" filter on every row).

    Parameters
    ----------
    pixels : ndarray, uint8, shape (H, W, 4)
        Straight-alpha RGBA, row 0 at the top.
    text : dict, optional
        Latin-1 ``tEXt`` key/value pairs (keys of 1-79 characters).

    Returns
    -------
    bytes
    """
    h, w, _ = pixels.shape
    filtered = np.empty((h, 1 + 4 * w), np.uint8)
    filtered[:, 0] = 2  # filter type Up: byte minus the byte above (mod 256)
    rows = pixels.reshape(h, 4 * w)
    filtered[0, 1:] = rows[0]
    np.subtract(rows[1:], rows[:-1], out=filtered[1:, 1:])  # uint8 arithmetic wraps
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 6, 0, 0, 0)
    chunks = [_chunk(b"IHDR", ihdr)]
    for key, value in (text or {}).items():
        chunks.append(_chunk(b"tEXt", key.encode("latin-1") + b"\0" + value.encode("latin-1")))
    chunks.append(_chunk(b"IDAT", zlib.compress(filtered.tobytes(), 6)))
    chunks.append(_chunk(b"IEND", b""))
    return _SIGNATURE + b"".join(chunks)


def write_png(
    path: str | os.PathLike,
    rgba_premultiplied: np.ndarray,
    *,
    exposure: float | str | None = None,
) -> float:
    """Write a premultiplied RGBA float image as an 8-bit straight-alpha PNG, atomically.

    Parameters
    ----------
    path : str or path-like
        Output file, replaced atomically through :func:`core.files.atomic.atomic_write` (only a
        regular file is replaced; a symbolic link is followed and stays).
    rgba_premultiplied : ndarray, shape (H, W, 4)
        Premultiplied linear RGBA, row 0 at the top; finite.
    exposure : float, "auto" or None
        Colour scale applied before un-premultiplying: None = 1, a positive number, or
        ``"auto"`` (see :func:`auto_exposure`; for X-ray images whose values exceed 1).

    Returns
    -------
    float
        The exposure scale used (also stored in the PNG's ``tEXt`` chunk ``cvr.exposure``).

    Raises
    ------
    CvrInputError
        Wrong shape, non-numeric or non-finite pixels.
    CvrSettingsError
        Bad exposure or unusable output path, or the write failed (an
        :class:`core.errors.AtomicWriteError`: no space left, file too large...).
    """
    a = np.asarray(rgba_premultiplied)
    if a.ndim != 3 or a.shape[2] != 4 or 0 in a.shape:
        raise CvrInputError(f"the image must have shape (H, W, 4), got {a.shape}")
    if a.dtype.kind not in "biuf":
        raise CvrInputError(f"the image must be numeric, got dtype {a.dtype}")
    if max(a.shape[:2]) >= 2**31:
        raise CvrInputError(f"image of {a.shape[1]}x{a.shape[0]} pixels is too large for PNG")
    a = a.astype(np.float32)
    if not np.isfinite(a).all():
        raise CvrInputError("the image contains NaN or Inf; replace them before writing a PNG")
    if exposure is None:
        scale = 1.0
    elif isinstance(exposure, str):
        if exposure != "auto":
            raise CvrSettingsError(f"exposure must be a number or 'auto', got {exposure!r}")
        scale = auto_exposure(a)
    else:
        try:
            scale = float(exposure)
        except (TypeError, ValueError):
            raise CvrSettingsError(
                f"exposure must be a number or 'auto', got {exposure!r}"
            ) from None
        if not (np.isfinite(scale) and scale > 0):
            raise CvrSettingsError(f"exposure must be positive and finite, got {exposure!r}")
    data = encode_png(_to_straight_u8(a, scale), {"cvr.exposure": repr(scale)})
    atomic_write(path, lambda fh: fh.write(data))
    return scale
