"""OpenEXR output (and input for checks) through the ``OpenEXR`` package (3.x API).

Without that package, and always inside Blender (which links its own OpenEXR library, and
a second copy of it loaded beside would crash it), both functions go through
:mod:`core.image.exr_numpy` instead: the same layout written with NumPy and zlib, and
read back for the files it writes (single-part scanline, no/ZIPS/ZIP compression).

Layout written by :func:`write_exr`:

* single layer: channels ``R, G, B, A`` (premultiplied, as EXR expects) and, with a
  depth map, ``Z``;
* ``multilayer=True``: Blender's multilayer pass names ``ViewLayer.Combined.R/G/B/A``
  and ``ViewLayer.Depth.Z``, plus the ``BlenderMultiChannel`` string attribute Blender
  itself writes, so Blender opens the file as a multilayer image with a Depth pass.

Colour channels are float32, or float16 with ``half=True``; depth is always float32.
Compression is ZIP, scanlines in increasing y: array row 0 is the top scanline.

Header attributes: strings, ints and floats become EXR ``string``, ``int`` and
``float`` attributes (the package stores Python floats as 32-bit ``float``; pass a
string where every digit matters).  A 4x4 matrix (e.g. ``cvr.pixel_to_index``)
becomes an ``m44d`` attribute (float64, exact) *and* a string attribute
``<name>_text`` holding the 16 numbers row-major, separated by spaces, in Python's
round-trip ``repr`` -- readable in Blender's metadata panel and by tools without
``m44d`` support.
"""

from __future__ import annotations

import os
import sys
from typing import Any

import numpy as np

from ..errors import CvrFormatError, CvrInputError, CvrSettingsError
from ..files.atomic import atomic_write
from ..files.guards import shown
from . import exr_numpy
from .exr_numpy import HALF_MAX, checked_image, header_attributes, matrix_text

__all__ = ["write_exr", "read_exr", "matrix_text", "HALF_MAX"]

def _openexr():
    """The ``OpenEXR`` package, or None: missing, or this process is Blender, whose own
    OpenEXR library a second copy must never be loaded beside."""
    if "bpy" in sys.modules:
        return None
    try:
        import OpenEXR
    except ImportError:
        return None
    return OpenEXR


def write_exr(
    path: str | os.PathLike,
    rgba: np.ndarray,
    *,
    depth: np.ndarray | None = None,
    attributes: dict | None = None,
    half: bool = False,
    multilayer: bool = False,
) -> None:
    """Write a premultiplied RGBA image (and optional depth) to an OpenEXR file, atomically.

    Parameters
    ----------
    path : str or path-like
        Output file, replaced atomically through :func:`core.files.atomic.atomic_write` (only a
        regular file is replaced; a symbolic link is followed and stays).
    rgba : ndarray, shape (H, W, 4)
        Premultiplied linear RGBA; row 0 is the top scanline.  Must be finite.
    depth : ndarray, shape (H, W), optional
        Depth per pixel (finite; use a large value such as 1e10 for empty pixels, as
        Blender does).  Written as float32.
    attributes : dict, optional
        Extra header attributes (see the module docstring), e.g. ``cvr.pixel_to_index``,
        ``cvr.view_dir``, ``cvr.method``, ``cvr.tf``, ``cvr.k``, ``cvr.block``,
        ``cvr.source``, ``cvr.render_seconds``.
    half : bool
        Store colour channels as float16 (values must stay within +-65504).
    multilayer : bool
        Use Blender's multilayer pass names.

    Raises
    ------
    CvrInputError
        Wrong shapes, non-numeric or non-finite pixels.
    CvrSettingsError
        Bad attributes, half-float overflow, unusable output path, or the write failed
        (an :class:`core.errors.AtomicWriteError`: no space left, file too large...).
    CvrFormatError
        The OpenEXR library refused to write the file.
    """
    exr = _openexr()
    if exr is None:
        exr_numpy.write_exr(
            path, rgba, depth=depth, attributes=attributes, half=half, multilayer=multilayer
        )
        return
    img = checked_image(rgba, "rgba", None, 3)
    if img.shape[2] != 4:
        raise CvrInputError(f"rgba must have shape (H, W, 4), got {img.shape}")
    z = None if depth is None else checked_image(depth, "depth", img.shape[:2], 2)
    header = {"compression": exr.ZIP_COMPRESSION, "type": exr.scanlineimage}
    header.update(header_attributes(attributes))
    if half:
        peak = float(np.abs(img).max())
        if peak > HALF_MAX:
            raise CvrSettingsError(
                f"pixel values up to {peak:g} exceed the half-float range ({HALF_MAX:g}); "
                "write full float (half=False) or scale the image"
            )
    ctype = np.float16 if half else np.float32
    prefix = "ViewLayer.Combined." if multilayer else ""
    channels = {
        prefix + name: np.ascontiguousarray(img[..., i], dtype=ctype)
        for i, name in enumerate("RGBA")
    }
    if z is not None:
        channels["ViewLayer.Depth.Z" if multilayer else "Z"] = np.ascontiguousarray(z)
    if multilayer:
        header["BlenderMultiChannel"] = "Blender V2.55.1 and newer"

    def _write(fh) -> None:
        try:
            with exr.File(header, channels) as f:
                f.write(fh)
        except RuntimeError as exc:
            raise CvrFormatError(f"OpenEXR could not write {shown(path)}: {exc}") from None

    atomic_write(path, _write)


def read_exr(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read an OpenEXR file's first part.

    Parameters
    ----------
    path : str or path-like

    Returns
    -------
    channels : dict of str -> ndarray, shape (H, W)
        Every channel by its full name (e.g. ``"R"`` or ``"ViewLayer.Combined.R"``),
        in its stored dtype (float16, float32 or uint32); row 0 is the top scanline.
    attributes : dict
        The header attributes as the OpenEXR package returns them (``m44d`` matrices
        as float64 (4, 4) arrays), without the ``channels`` list.

    Raises
    ------
    CvrInputError
        The file does not exist.
    CvrFormatError
        The file is not a readable OpenEXR file.
    """
    exr = _openexr()
    if exr is None:
        return exr_numpy.read_exr(path)
    p = os.fspath(path)
    if not os.path.isfile(p):
        raise CvrInputError(f"EXR file not found: {shown(p)}")
    try:
        with exr.File(p, separate_channels=True) as f:
            header = dict(f.header())
            channels = {name: np.array(ch.pixels) for name, ch in f.channels().items()}
    except RuntimeError as exc:
        raise CvrFormatError(f"{shown(p)} is not a readable OpenEXR file ({exc})") from None
    header.pop("channels", None)
    return channels, header
