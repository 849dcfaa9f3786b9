"""TIFF reader: single and multi-page files (plain, OME, ImageJ) and stacks of 2-D slices.

tifffile reads the first image series, pages along axis 0; a directory of
``.tif``/``.tiff`` files or a glob pattern is read as a stack, slices in natural
order (``2`` before ``10``).  Only single-channel (grayscale) data is accepted.
Spacing comes from OME ``PhysicalSizeX/Y/Z`` (converted to mm) or ImageJ
metadata; a plain TIFF's resolution (a print dpi) is ignored.

Bounds
------
The chain of image directories is walked first and refused when it loops (tifffile
would iterate it forever); every page's strips/tiles must lie inside the file, and
each zlib/LZMA strip or tile is inflated at most one byte past its declared size
before tifffile reads it (without ``imagecodecs`` it inflates a segment whole).
A stack's slices must share one shape and dtype; its size is checked against
:data:`~core.io.common.MAX_VOXELS` and the memory available before it is allocated.
"""

from __future__ import annotations

import glob
import lzma
import math
import os
import struct
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CvrInputError
from ..files.guards import regular_input, shown
from ..volume import Volume
from .common import (
    _check_dtype,
    _check_memory,
    _check_nan_policy,
    _check_spacing,
    _check_voxels,
    _finish,
    _import,
    _label,
    _library_errors,
    _Parsed,
    _plain_errors,
    _spatial_axes,
    natural_sort_key,
)

_TIFF_SUFFIXES = (".tif", ".tiff")


def _imagej_spacing(tif: Any, axes: str) -> list[float]:
    """Per-axis spacing from ImageJ metadata (``spacing``) and X/Y resolution tags.

    Plain (non-ImageJ) TIFF resolutions are usually a print dpi, not a voxel
    size, so they are ignored and the spacing stays NaN (defaulted to 1).
    """
    out = [math.nan] * len(axes)
    if not tif.is_imagej:
        return out
    md = tif.imagej_metadata or {}
    tags = tif.pages[0].tags
    size = {"Z": md.get("spacing")}
    for ax, tag in (("X", "XResolution"), ("Y", "YResolution")):
        t = tags.get(tag)
        if t is not None:
            num, den = t.value
            size[ax] = den / num if num else math.nan
    for k, ax in enumerate(axes):
        v = size.get(ax)
        if v is not None:
            out[k] = float(v)
    return out


def _check_tiff_ifd_chain(path: Path, where: str) -> None:
    """Walk the chain of image file directories (IFDs) and refuse one that loops.

    Classic TIFF (version 42: 4-byte offsets, 2-byte entry counts, 12-byte entries)
    and BigTIFF (43: 8-byte offsets and counts, 20-byte entries) are followed from
    the header; every offset must lie inside the file, and an offset seen before is
    a loop (tifffile would iterate it forever).  The walk stops quietly at a zero,
    out-of-range or truncated link: tifffile reports damaged files itself.
    """
    with _library_errors(path, "TIFF"), open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        head = fh.read(16)
        if len(head) < 8 or head[:2] not in (b"II", b"MM"):
            return  # not a TIFF header: tifffile gives the message
        e = "<" if head[:2] == b"II" else ">"
        (version,) = struct.unpack(e + "H", head[2:4])
        if version == 42:
            (off,) = struct.unpack(e + "I", head[4:8])
            count_fmt, entry, ptr_fmt = e + "H", 12, e + "I"
        elif version == 43 and len(head) == 16:
            (off,) = struct.unpack(e + "Q", head[8:16])
            count_fmt, entry, ptr_fmt = e + "Q", 20, e + "Q"
        else:
            return
        cs, ps = struct.calcsize(count_fmt), struct.calcsize(ptr_fmt)
        seen: set[int] = set()
        while 0 < off and off + cs <= size:
            if off in seen:
                raise CvrInputError(
                    f"{where}: the chain of image directories loops back to offset {off} "
                    f"after {len(seen)} directories; the file is corrupt"
                )
            seen.add(off)
            fh.seek(off)
            (n,) = struct.unpack(count_fmt, fh.read(cs))
            at = off + cs + n * entry
            if at + ps > size:
                return
            fh.seek(at)
            (off,) = struct.unpack(ptr_fmt, fh.read(ps))


def _check_tiff_series(series: Any, size: int, where: str) -> None:
    """Refuse a series whose image data (strips/tiles) run past the end of the file.

    Contiguous uncompressed data is checked as one block (``dataoffset`` + the
    series' bytes); otherwise every page's ``dataoffsets + databytecounts``.
    tifffile would read (allocate) the declared byte counts before noticing.
    """
    offset = series.dataoffset
    if offset is not None:
        if int(offset) + int(series.nbytes) > size:
            raise CvrInputError(
                f"{where}: image data at bytes {int(offset):,}...{int(offset) + series.nbytes:,} "
                f"runs past the end of the {size:,}-byte file; the file is truncated or corrupt"
            )
        return
    for k, page in enumerate(series):
        if page is None:
            continue
        offsets = getattr(page, "dataoffsets", ()) or ()
        counts = getattr(page, "databytecounts", ()) or ()
        for off, cnt in zip(offsets, counts, strict=False):
            if int(off) + int(cnt) > size:
                raise CvrInputError(
                    f"{where}: page {k} declares image data at bytes {int(off):,}..."
                    f"{int(off) + int(cnt):,}, past the end of the {size:,}-byte file; the "
                    "file is truncated or corrupt"
                )


# OME UnitsLength symbols -> millimetres (pixel and reference-frame units have no length)
_OME_MM = {
    "km": 1e6, "hm": 1e5, "dam": 1e4, "m": 1e3, "dm": 1e2, "cm": 10.0, "mm": 1.0,
    "\u00b5m": 1e-3, "\u03bcm": 1e-3, "um": 1e-3, "nm": 1e-6, "pm": 1e-9, "fm": 1e-12,
    "\u00c5": 1e-7, "\u212b": 1e-7, "thou": 0.0254, "in": 25.4, "ft": 304.8, "yd": 914.4,
    "pt": 25.4 / 72, "mi": 1609344.0,
}  # fmt: skip


def _ome_spacing(tif: Any, axes: str) -> list[float]:
    """Per-axis spacing in mm from the first OME ``Pixels`` element's ``PhysicalSizeX/Y/Z``
    (unit ``PhysicalSize*Unit``, micrometres when absent as OME specifies); NaN where the
    file gives none or an unknown unit."""
    from xml.etree import ElementTree

    out = [math.nan] * len(axes)
    try:
        root = ElementTree.fromstring(tif.ome_metadata or "")
    except (ElementTree.ParseError, TypeError, ValueError):
        return out  # unreadable OME-XML: the spacing is defaulted
    pixels = next((e for e in root.iter() if str(e.tag).rsplit("}", 1)[-1] == "Pixels"), None)
    if pixels is None:
        return out
    for k, ax in enumerate(axes):
        if ax not in "XYZ":
            continue
        scale = _OME_MM.get(pixels.get(f"PhysicalSize{ax}Unit", "\u00b5m"))
        try:
            value = float(pixels.get(f"PhysicalSize{ax}", "nan"))
        except ValueError:
            continue
        if scale is not None:
            out[k] = value * scale
    return out


# TIFF compression codes whose pure-Python fallback in tifffile inflates a segment whole
_TIFF_INFLATE = {
    8: zlib.decompressobj,
    32946: zlib.decompressobj,
    50013: zlib.decompressobj,
    34925: lzma.LZMADecompressor,
}


def _check_tiff_segments(path: Path, series: Any, where: str) -> None:
    """Inflate every zlib/LZMA strip or tile once, at most one byte past its declared size
    (rows x columns x item size of a segment), and refuse one that holds more.

    Without the ``imagecodecs`` package tifffile inflates a segment whole before cutting it
    to size, so a small file could otherwise take gigabytes.  Damaged streams are left to
    tifffile, which reports them.
    """
    with open(path, "rb") as fh:
        for k, page in enumerate(series.pages):
            if page is None:
                continue
            key = page.keyframe
            factory = _TIFF_INFLATE.get(int(key.compression))
            if factory is None:
                continue
            limit = math.prod(key.chunks) * np.dtype(series.dtype).itemsize
            limit *= max(1, int(key.samplesperpixel))
            for off, cnt in zip(page.dataoffsets, page.databytecounts, strict=False):
                fh.seek(int(off))
                try:
                    got = len(factory().decompress(fh.read(int(cnt)), limit + 1))
                except (zlib.error, lzma.LZMAError):
                    continue
                if got > limit:
                    raise CvrInputError(
                        f"{where}: a compressed strip/tile of page {k} inflates to more than "
                        f"the {limit:,} bytes of its declared size; the file is corrupt (or a "
                        "decompression bomb)"
                    )


def _read_tiff(path: Path) -> _Parsed:
    """Multi-page TIFF via tifffile (first image series), pages along axis 0."""
    tifffile = _import("tifffile", "tifffile", "TIFF")
    where = f"{_label(path)} (TIFF)"
    _check_tiff_ifd_chain(path, where)
    with _library_errors(path, "TIFF"), tifffile.TiffFile(str(path)) as tif:
        series = tif.series[0]
        shape, dtype, axes = tuple(series.shape), np.dtype(series.dtype), str(series.axes)
        _check_voxels(shape, where)
        _check_dtype(dtype, where)
        _spatial_axes(shape, where)
        if any(ax == "S" and n > 1 for ax, n in zip(axes, shape, strict=True)):
            raise CvrInputError(
                f"{where}: image has {shape[axes.index('S')]} colour/sample channels (axes "
                f"{axes!r}, shape {shape}); only single-channel (grayscale) TIFF is supported"
            )
        spacing = _ome_spacing(tif, axes) if tif.is_ome else _imagej_spacing(tif, axes)
        _check_tiff_series(series, path.stat().st_size, where)
        _check_tiff_segments(path, series, where)
        _check_memory(int(series.nbytes), math.prod(shape), where)
        data = series.asarray()
        n_series = len(tif.series)
    return _Parsed(data, spacing, [0.0] * data.ndim, {"tiff_series": n_series})


def read_tiff_stack(
    files: Sequence[str | os.PathLike],
    *,
    spacing: tuple[float, float, float] | None = None,
    nan_policy: str = "raise",
    source: str | None = None,
) -> Volume:
    """Read 2-D TIFF slices, in the given order, as one volume (slice index = axis 0).

    Parameters
    ----------
    files : sequence of path-like
        At least 2 single-image TIFF files of equal shape ``(n1, n2)`` and dtype.
        :func:`core.io.formats.read` passes them sorted with :func:`natural_sort_key`.
    spacing : tuple of 3 floats, optional
        Voxel spacing ``(slice, row, column)``; default: 1 between slices and
        the ImageJ pixel size of the first slice (else 1).
    nan_policy : {"raise", "zero"}
        See :func:`core.volume.as_volume`.
    source : str, optional
        ``Volume.source``; default the parent directory's name.

    Returns
    -------
    Volume
        float32 data of shape ``(len(files), n1, n2)``.
    """
    with _plain_errors():
        return _read_tiff_stack(files, spacing, nan_policy, source)


def _read_tiff_stack(
    files: Sequence[str | os.PathLike],
    spacing: tuple[float, float, float] | None,
    nan_policy: str,
    source: str | None,
) -> Volume:
    """:func:`read_tiff_stack` itself (which keeps its messages to one line)."""
    tifffile = _import("tifffile", "tifffile", "TIFF")
    _check_nan_policy(nan_policy)
    spacing = _check_spacing(spacing)
    paths = [Path(os.fspath(f)) for f in files]
    if len(paths) < 2:
        raise CvrInputError(
            f"a TIFF stack needs at least 2 slice files, got {len(paths)}"
            + (f" ({paths[0].name})" if paths else "")
        )
    for p in paths:
        regular_input(p)
    out = None
    pix = [math.nan, math.nan]
    for k, p in enumerate(paths):  # one read per slice file (I/O bound)
        _check_tiff_ifd_chain(p, f"{_label(p)} (TIFF)")
        with _library_errors(p, "TIFF"), tifffile.TiffFile(str(p)) as tif:
            series = tif.series[0]
            shape = tuple(s for s in series.shape if s != 1)
            if len(shape) != 2:
                raise CvrInputError(
                    f"{_label(p)}: a stack slice must be one 2-D image, got shape "
                    f"{tuple(series.shape)}"
                )
            if out is None:
                _check_dtype(series.dtype, f"{_label(p)} (TIFF)")
                _check_voxels((len(paths), *shape), f"{_label(p)} (TIFF stack)")
                n = len(paths) * math.prod(shape)
                _check_memory(n * np.dtype(series.dtype).itemsize, n, f"{_label(p)} (TIFF stack)")
                out = np.empty((len(paths), *shape), dtype=series.dtype)
                axes = str(series.axes)
                if len(axes) == 2:
                    pix = _imagej_spacing(tif, axes)
            elif shape != out.shape[1:] or np.dtype(series.dtype) != out.dtype:
                raise CvrInputError(
                    f"{_label(p)}: slice shape {shape} / dtype {np.dtype(series.dtype)} differs "
                    "from "
                    f"the first slice {paths[0].name} ({out.shape[1:]}, {out.dtype})"
                )
            _check_tiff_series(series, p.stat().st_size, f"{_label(p)} (TIFF)")
            _check_tiff_segments(p, series, f"{_label(p)} (TIFF)")
            out[k] = series.asarray().reshape(shape)
    first = paths[0]
    # The slice distance is never stored in a 2-D slice: NaN marks it defaulted (1.0).
    meta = {"files": len(paths), "first_file": first.name}
    parsed = _Parsed(out, [math.nan, *pix], [0.0] * 3, meta)
    name = source or first.absolute().parent.name or str(first.parent)
    return _finish(parsed, first.absolute().parent, "TIFF stack", nan_policy, spacing, name)


def _stack_files(path: Path) -> list[Path]:
    """TIFF files of a directory (non-hidden) or a glob pattern, naturally sorted."""
    if path.is_dir():
        files = [
            p
            for p in path.iterdir()
            if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in _TIFF_SUFFIXES
        ]
        if not files:
            raise CvrInputError(
                f"folder {shown(path)} holds no .tif/.tiff files; give a volume file, or a "
                "folder of 2-D TIFF slices (read as a stack)"
            )
    else:
        files = [Path(p) for p in glob.glob(os.fspath(path)) if os.path.isfile(p)]
        if not files:
            raise CvrInputError(f"no files match the pattern {shown(path)}")
        other = [p.name for p in files if p.suffix.lower() not in _TIFF_SUFFIXES]
        if other:
            raise CvrInputError(
                f"the pattern {shown(path)} matches files that are not .tif/.tiff (e.g. "
                f"{shown(other[0])}); "
                "a glob pattern is read as a TIFF stack"
            )
    return sorted(files, key=natural_sort_key)
