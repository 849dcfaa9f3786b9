"""OpenEXR output (and input for checks) through the ``OpenEXR`` package (3.x API).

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
from typing import Any

import numpy as np

from ..errors import CvrDependencyError, CvrFormatError, CvrInputError, CvrSettingsError
from ..files.atomic import atomic_write
from ..files.guards import shown

__all__ = ["write_exr", "read_exr", "matrix_text", "HALF_MAX"]

#: Largest finite float16 value.
HALF_MAX = 65504.0

_RESERVED = {
    "channels",
    "compression",
    "dataWindow",
    "displayWindow",
    "lineOrder",
    "pixelAspectRatio",
    "screenWindowCenter",
    "screenWindowWidth",
    "type",
    "BlenderMultiChannel",
}


def _openexr():
    try:
        import OpenEXR
    except ImportError:
        raise CvrDependencyError(
            "reading or writing EXR files needs the OpenEXR package: pip install OpenEXR"
        ) from None
    return OpenEXR


def _image(a: Any, name: str, shape: tuple[int, ...] | None, ndim: int) -> np.ndarray:
    arr = np.asarray(a)
    if arr.dtype.kind not in "biuf":
        raise CvrInputError(f"{name} must be numeric, got dtype {arr.dtype}")
    if arr.ndim != ndim or (shape is not None and arr.shape != shape) or 0 in arr.shape:
        want = "(H, W, 4)" if ndim == 3 else f"(H, W) = {shape[:2] if shape else '(H, W)'}"
        raise CvrInputError(f"{name} must have shape {want}, got {arr.shape}")
    arr = arr.astype(np.float32)
    if not np.isfinite(arr).all():
        raise CvrInputError(f"{name} contains NaN or Inf; replace them before writing the EXR")
    return arr


def matrix_text(m: np.ndarray) -> str:
    """The 16 numbers of a 4x4 matrix, row-major, space-separated, round-trip exact."""
    return " ".join(repr(float(x)) for x in np.asarray(m, np.float64).ravel())


def _header_attributes(attributes: dict | None) -> dict:
    out: dict[str, Any] = {}
    for key, value in (attributes or {}).items():
        if not isinstance(key, str) or not key or key in _RESERVED:
            raise CvrSettingsError(f"invalid or reserved EXR attribute name {key!r}")
        if isinstance(value, str):
            out[key] = value
        elif isinstance(value, (bool, np.bool_)):
            raise CvrSettingsError(f"EXR attribute {key!r}: write booleans as 0/1 or a string")
        elif isinstance(value, (int, np.integer)):
            if not -(2**31) <= int(value) < 2**31:
                raise CvrSettingsError(f"EXR attribute {key!r}: int {value} exceeds 32 bits")
            out[key] = int(value)
        elif isinstance(value, (float, np.floating)):
            if not np.isfinite(value):
                raise CvrSettingsError(f"EXR attribute {key!r} is not finite: {value}")
            out[key] = float(value)
        else:
            m = np.asarray(value)
            if m.shape != (4, 4) or m.dtype.kind not in "iuf" or not np.isfinite(m).all():
                raise CvrSettingsError(
                    f"EXR attribute {key!r}: use a string, int, float or finite 4x4 matrix, "
                    f"got {type(value).__name__} {getattr(m, 'shape', '')}"
                )
            if f"{key}_text" in (attributes or {}):
                raise CvrSettingsError(f"EXR attribute {key}_text would be written twice")
            out[key] = np.ascontiguousarray(m, dtype=np.float64)
            out[f"{key}_text"] = matrix_text(m)
    return out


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
    CvrDependencyError
        The OpenEXR package is missing.
    CvrInputError
        Wrong shapes, non-numeric or non-finite pixels.
    CvrSettingsError
        Bad attributes, half-float overflow, unusable output path, or the write failed
        (an :class:`core.errors.AtomicWriteError`: no space left, file too large...).
    CvrFormatError
        The OpenEXR library refused to write the file.
    """
    exr = _openexr()
    img = _image(rgba, "rgba", None, 3)
    if img.shape[2] != 4:
        raise CvrInputError(f"rgba must have shape (H, W, 4), got {img.shape}")
    z = None if depth is None else _image(depth, "depth", img.shape[:2], 2)
    header = {"compression": exr.ZIP_COMPRESSION, "type": exr.scanlineimage}
    header.update(_header_attributes(attributes))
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
    CvrDependencyError
        The OpenEXR package is missing.
    CvrInputError
        The file does not exist.
    CvrFormatError
        The file is not a readable OpenEXR file.
    """
    exr = _openexr()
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
