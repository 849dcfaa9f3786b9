"""Volume file readers: every supported format becomes a :class:`~core.volume.Volume`.

The paper (Chiueh et al., Sec. 4 and Table 2) works on 3-D scalar grids such as
the CT *head*; this module is the front door that brings such grids in from the
file formats they are published in.  :func:`read` dispatches on the file
extension (case-insensitive) or, for a directory or a glob pattern, reads a
stack of 2-D TIFF slices.

Axis convention
---------------
Every reader returns voxels in array-index order ``(i0, i1, i2)`` with axis 2
the fastest-varying index *of the file* (C order), exactly as the shared
``NAME.npy`` sample files are laid out: NRRD/NIfTI/MRC/TIFF store ``x`` fastest,
so the array is ``(z, y, x)`` = ``(slowest, ..., fastest)``.  No flip, reorientation,
resampling or rescaling of the voxel grid is ever done; ``spacing`` and
``origin`` are reordered to match.

Geometry
--------
``Volume.spacing[k]`` is the distance between voxel centres along array axis
``k`` in the file's unit (mm for NRRD/NIfTI, Angstrom for MRC, the ImageJ unit
for ImageJ TIFF, mm for OME-TIFF: ``PhysicalSizeX/Y/Z`` converted from their
``PhysicalSize*Unit``, micrometres where none is given, as OME specifies).
Where a file has no (or an invalid, <= 0 or non-finite) spacing for an axis,
1.0 is used and ``meta["spacing_source"]`` says ``"default"``.
``Volume.origin[k]`` is the position of voxel ``(0, 0, 0)``'s centre measured
along axis ``k``'s own direction: for a file whose index axes map to world
directions ``d_k`` (NRRD ``space directions``, NIfTI affine columns) and whose
voxel ``(0, 0, 0)`` sits at world point ``o``, ``origin[k] = o . d_k / |d_k|``.
For orthogonal axes this makes ``origin[k] + i_k * spacing[k]`` the exact
coordinate of voxel ``i`` along ``d_k``; the full oriented placement is kept in
``meta["index_to_world"]`` (see below) for callers that need it.

``Volume.meta`` keys set here
-----------------------------
``format`` (str), ``path`` (absolute path, directory or pattern),
``spacing_source`` (``"file"``, ``"default"`` or ``"user"``), and where known
``index_to_world``: a 4x4 nested tuple of floats mapping the homogeneous array
index ``(i0, i1, i2, 1)`` to world coordinates of the file's space
(``meta["world_space"]`` names it, e.g. NIfTI ``"RAS+"`` or the NRRD ``space``),
``orientation`` (NIfTI axis codes of array axes 0, 1, 2, e.g. ``"SAR"``),
``value_scale`` (NIfTI ``(scl_slope, scl_inter)`` when applied) and ``files``
(number of files read for stacks and multi-file NRRD).

Safety
------
Every file read is first checked to be a regular file (a folder, FIFO, socket or
device such as ``/dev/zero`` is refused by name, never read).  Header sizes are
validated as positive integers whose product is at most :data:`MAX_VOXELS` before
anything is allocated, and a volume that must be held in memory (compressed or
text data, small volumes) is refused up front when it needs more memory than the
process can still get (:func:`core.files.guards.memory_headroom`).  Sizes a header
declares are checked against the file before it is read: the ``.npy`` header
length, headerless raw files (exact size), NRRD raw data (at least the declared
bytes, of which no more are read), NIfTI ``vox_offset`` + data, the MRC extended
header (NSYMBT), TIFF strips/tiles; a looping TIFF directory chain is refused.
Compressed data (NRRD gzip/bzip2, ``.nii.gz``, ``.mrc.gz``/``.map.bz2``, zlib/LZMA
TIFF strips) is inflated piece by piece and never past the size the header
declares: a stream that holds more is refused as soon as the first extra byte
appears.  NRRD ``line skip`` and ``byte skip`` must stay inside the file, and a
``data file`` range is counted (and compared with the sizes) before any name is
built.  A detached NRRD header may name any readable regular file as its data, as
the format allows (an absolute path or one relative to the header's folder): it
is read with the same checks, and only as far as the header declares.  Library
exceptions and warnings on damaged files become one-line
:class:`~core.errors.CvrInputError` messages naming the file and the format.
Integer data up to 16 bits is exact in float32; 32/64-bit integers with
``|value| > 2**24`` are rounded to the nearest float32.
"""

from __future__ import annotations

import glob
import importlib
import io
import logging
import lzma
import math
import os
import re
import struct
import warnings
import zlib
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .. import volume as volume_mod
from ..errors import CvrDependencyError, CvrError, CvrInputError, CvrSettingsError
from ..files.guards import BoundedReader, decompressed, memory_headroom, regular_input, shown
from ..volume import Volume, as_volume

__all__ = [
    "MAX_VOXELS",
    "SUPPORTED_EXTENSIONS",
    "describe_formats",
    "natural_sort_key",
    "read",
    "read_tiff_stack",
]

MAX_VOXELS: int = 2**34
"""Largest voxel count a header may declare (16 Gi voxels = 64 GiB as float32)."""

_MAX_NRRD_HEADER_BYTES = 16 * 2**20  # a LIST of ~500k data file names still fits
_MAX_NRRD_LINE_BYTES = 2**16
_MAX_NRRD_DIM = 16  # the NRRD format's own limit (NRRD_DIM_MAX)
_MAX_NRRD_FILES = 2**17  # data files one header may name (a volume of 131,072 slices)
_MAX_ASCII_TOKEN = 4096  # longest number accepted in NRRD ascii data
_MAX_SKIP_BYTES = 2**28  # compressed bytes inflated only to be skipped (extensions, byte skip)
_GLOB_CHARS = frozenset("*?[")
_TIFF_SUFFIXES = (".tif", ".tiff")
_RAW_DTYPE_HINTS = ("uint8", "int16", "uint16", "float32", "float64")


class _Format(NamedTuple):
    name: str
    extensions: tuple[str, ...]
    package: str | None  # pip package, None when NumPy suffices
    note: str


_FORMATS: tuple[_Format, ...] = (
    _Format("NumPy", (".npy",), None, "3-D numeric array as saved by numpy.save"),
    _Format(
        "headerless raw",
        (".raw", ".bin", ".dat"),
        None,
        "needs raw_shape (i0, i1, i2; i2 fastest) and raw_dtype; optional raw_endian, raw_offset",
    ),
    _Format(
        "NRRD",
        (".nrrd", ".nhdr"),
        "pynrrd",
        "attached or detached header, including multi-file 'data file:' lists",
    ),
    _Format(
        "NIfTI",
        (".nii", ".nii.gz", ".hdr", ".img"),
        "nibabel",
        "NIfTI-1/2, single file or .hdr/.img pair; spacing from the header zooms",
    ),
    _Format(
        "MRC/CCP4",
        (".mrc", ".map", ".ccp4", ".mrcs", ".mrc.gz", ".mrc.bz2", ".map.gz", ".map.bz2"),
        "mrcfile",
        "voxel size in Angstrom; .gz/.bz2 compressed too",
    ),
    _Format(
        "TIFF",
        _TIFF_SUFFIXES,
        "tifffile",
        "multi-page file, or a directory / glob pattern of 2-D slices (natural order)",
    ),
)

SUPPORTED_EXTENSIONS: tuple[str, ...] = tuple(e for f in _FORMATS for e in f.extensions)
"""File extensions :func:`read` understands (lower case, with the dot)."""


def describe_formats() -> str:
    """Return a human-readable list of the supported formats, for help texts.

    Returns
    -------
    str
        One line per format: name, extensions, the optional package it needs
        and a short note; plus a line on TIFF stacks.
    """
    lines = ["Supported volume formats:"]
    for f in _FORMATS:
        need = f"needs '{f.package}'" if f.package else "built in"
        lines.append(f"  {f.name:<15} {' '.join(f.extensions):<24} {need:<18} {f.note}")
    lines.append(
        "  A directory of .tif/.tiff slices or a glob pattern such as 'slices/*.tif' "
        "is read as a stack (needs 'tifffile')."
    )
    return "\n".join(lines)


# --------------------------------------------------------------------------- helpers


def natural_sort_key(name: str | os.PathLike) -> tuple:
    """Sort key ordering embedded numbers by value: ``"s2.tif"`` before ``"s10.tif"``.

    Parameters
    ----------
    name : str or path-like
        File name or path.

    Returns
    -------
    tuple
        ``(parts, name)`` where ``parts`` alternates case-folded text and
        integers; the raw string breaks ties (``"s01"`` vs ``"s1"``).
    """
    s = os.fspath(name)
    parts = re.split(r"([0-9]+)", s)
    key = tuple(int(p) if i % 2 else p.casefold() for i, p in enumerate(parts))
    return key, s


def _import(module: str, package: str, fmt: str) -> Any:
    """Import an optional reader library or raise :class:`CvrDependencyError`."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise CvrDependencyError(
            f"reading {fmt} files needs the Python package '{package}', which is not "
            f"installed: pip install {package}"
        ) from exc


def _one_line(exc: BaseException) -> str:
    text = shown(" ".join(str(exc).split())) or type(exc).__name__
    return text if len(text) <= 240 else text[:237] + "..."


def _label(path: Path) -> str:
    """The file's name as one printable line, for messages."""
    return shown(path.name)


_QUIET_LOGGERS = ("tifffile", "nibabel", "nrrd", "mrcfile")


@contextmanager
def _quiet() -> Iterator[None]:
    """Silence warnings and log records while a file is read: the outcome is a volume or
    one error, never lines printed before it."""
    logs = [logging.getLogger(name) for name in _QUIET_LOGGERS]
    levels = [log.level for log in logs]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for log in logs:
            log.setLevel(logging.CRITICAL + 1)
        try:
            yield
        finally:
            for log, level in zip(logs, levels, strict=True):
                log.setLevel(level)


@contextmanager
def _plain_errors() -> Iterator[None]:
    """Quiet reading, and every :class:`CvrError` message kept to one printable line (a
    file name may hold a newline)."""
    try:
        with _quiet():
            yield
    except CvrError as exc:
        text = str(exc)
        if text.isprintable():
            raise
        raise type(exc)(shown(text)) from exc


@contextmanager
def _library_errors(path: Path, fmt: str) -> Iterator[None]:
    """Turn a third-party parser's exception into a one-line :class:`CvrInputError`."""
    try:
        with _quiet():
            yield
    except (CvrError, MemoryError):
        raise
    except FileNotFoundError as exc:
        raise CvrInputError(f"file not found: {shown(exc.filename or path)}") from exc
    except Exception as exc:  # the libraries raise many unrelated types on bad files
        raise CvrInputError(
            f"cannot read {_label(path)} as {fmt} (corrupt or not a {fmt} file): "
            f"{type(exc).__name__}: {_one_line(exc)}"
        ) from exc


def _gib(nbytes: float) -> str:
    return f"{nbytes / 2**30:.1f} GiB"


def _check_memory(nbytes: int, voxels: int, where: str) -> None:
    """Refuse a volume held in memory (``nbytes`` as stored, then ``voxels`` float32 values)
    that needs more than this process can still allocate."""
    need = int(nbytes) + 4 * int(voxels)
    room = memory_headroom()
    if room is not None and need > room:
        raise CvrInputError(
            f"{where}: reading this volume needs about {_gib(need)} of memory ({int(nbytes):,} "
            f"bytes of data + float32 copy), more than the {_gib(room)} available"
        )


def _check_voxels(shape: Sequence[int], where: str) -> None:
    """Refuse a declared shape that is negative, empty or larger than :data:`MAX_VOXELS`."""
    dims = [int(s) for s in shape]
    if any(s < 0 for s in dims):
        raise CvrInputError(f"{where}: header declares a negative size {tuple(dims)}")
    if any(s == 0 for s in dims):
        raise CvrInputError(f"{where}: header declares an empty axis: shape {tuple(dims)}")
    n = math.prod(dims)
    if n > MAX_VOXELS:
        raise CvrInputError(
            f"{where}: header declares shape {tuple(dims)} = {n:,} voxels, more than the "
            f"limit MAX_VOXELS = 2**34 = {MAX_VOXELS:,}; the header is probably corrupt"
        )


def _check_dtype(dtype: np.dtype, where: str) -> None:
    """Accept only real numeric scalars (bool, int, uint, float)."""
    dtype = np.dtype(dtype)
    if dtype.kind not in "biuf":
        what = {"c": "complex", "V": "structured/multi-channel", "O": "Python object"}.get(
            dtype.kind, "non-numeric"
        )
        raise CvrInputError(
            f"{where}: values of dtype {dtype} ({what}) are not supported; a volume must "
            "hold real integer or floating-point scalars"
        )


def _spatial_axes(shape: Sequence[int], where: str) -> tuple[int, ...]:
    """Indices of the axes that make up the 3-D volume; extra axes must be singletons."""
    shape = tuple(int(s) for s in shape)
    if len(shape) == 3:
        return (0, 1, 2)
    if len(shape) < 3:
        raise CvrInputError(
            f"{where}: data is {len(shape)}-D with shape {shape}; a volume must be 3-D "
            "(for a stack of 2-D slices give their directory or a glob pattern)"
        )
    keep = tuple(k for k, s in enumerate(shape) if s != 1)
    if len(keep) > 3:
        raise CvrInputError(
            f"{where}: data is {len(shape)}-D with shape {shape}; only a single-channel 3-D "
            "volume is supported (extra axes are accepted only when they have length 1)"
        )
    if len(keep) < 3:
        raise CvrInputError(
            f"{where}: data is {len(shape)}-D with shape {shape}, of which only {len(keep)} "
            "axes are longer than 1; data with more than 3 axes is read as a volume only when "
            "exactly 3 of them are (a 3-D file may have axes of length 1)"
        )
    return keep


class _Parsed(NamedTuple):
    """What a format reader hands to :func:`_finish` (all per-axis lists in array order)."""

    data: np.ndarray
    spacing: list[float]
    origin: list[float]
    meta: dict
    directions: np.ndarray | None = None  # (ndim, 3) world direction per array axis, or None
    world_origin: np.ndarray | None = None  # (3,) world position of voxel 0
    source_dtype: str | None = None  # when the array's dtype is not the stored one


def _finish(
    parsed: _Parsed,
    path: Path,
    fmt: str,
    nan_policy: str,
    spacing: tuple[float, float, float] | None,
    name: str | None = None,
) -> Volume:
    """Squeeze to 3-D, check dtype, convert with :func:`as_volume`, attach geometry + meta.

    ``name`` (default ``path.name``) becomes ``Volume.source``.
    """
    name = name or path.name
    where = f"{name} ({fmt})"
    data = parsed.data
    keep = _spatial_axes(data.shape, where)
    if data.ndim != 3:
        data = data.reshape(tuple(data.shape[k] for k in keep))
    _check_dtype(data.dtype, where)
    sp = [float(parsed.spacing[k]) for k in keep]
    org = [float(parsed.origin[k]) for k in keep]
    meta = {"format": fmt, "path": str(path.absolute()), **parsed.meta}
    defaulted = [not (math.isfinite(s) and s > 0) for s in sp]
    sp = [1.0 if bad else s for s, bad in zip(sp, defaulted, strict=True)]
    org = [o if math.isfinite(o) else 0.0 for o in org]
    meta.setdefault("spacing_source", "default" if any(defaulted) else "file")
    if parsed.directions is not None and parsed.world_origin is not None:
        dirs = np.asarray(parsed.directions, dtype=np.float64)[list(keep)]
        w0 = np.asarray(parsed.world_origin, dtype=np.float64)
        if dirs.shape == (3, 3) and np.isfinite(dirs).all() and np.isfinite(w0).all():
            m = np.eye(4)
            m[:3, :3] = dirs.T  # column k = world step of array axis k
            m[:3, 3] = w0
            meta["index_to_world"] = tuple(tuple(float(v) for v in row) for row in m)
    if spacing is not None:
        sp = list(spacing)
        meta["spacing_source"] = "user"
    vol = as_volume(data, tuple(sp), tuple(org), source=name, nan_policy=nan_policy)
    changes: dict[str, Any] = {"meta": meta}
    if parsed.source_dtype is not None:
        changes["source_dtype"] = parsed.source_dtype
    return replace(vol, **changes)


def _projected_origin(directions: np.ndarray, world_origin: np.ndarray) -> list[float]:
    """``origin[k] = o . d_k / |d_k|`` per axis (0 where the direction is unknown)."""
    d = np.asarray(directions, dtype=np.float64)
    o = np.asarray(world_origin, dtype=np.float64)
    norms = np.linalg.norm(d, axis=1)
    ok = np.isfinite(norms) & (norms > 0) & np.isfinite(o).all()
    proj = np.zeros(d.shape[0])
    if ok.any():
        proj[ok] = (d[ok] @ o) / norms[ok]
    return proj.tolist()


# --------------------------------------------------------------------------- NumPy / raw


def _read_npy(path: Path) -> _Parsed:
    """``.npy``: the header is checked (shape, dtype) before the array is memory-mapped.

    The format stores no geometry, so spacing defaults to 1.
    """
    where = f"{_label(path)} (NumPy .npy)"
    with _library_errors(path, "NumPy .npy"), open(path, "rb") as fh:
        version = np.lib.format.read_magic(fh)
        if version not in ((1, 0), (2, 0), (3, 0)):
            raise CvrInputError(
                f"{where}: unsupported .npy format version {version[0]}.{version[1]} "
                "(1.0, 2.0 and 3.0 are known); the file is corrupt or from a newer NumPy"
            )
        size = os.fstat(fh.fileno()).st_size
        fmt_len = "<H" if version == (1, 0) else "<I"
        field = fh.read(struct.calcsize(fmt_len))
        if len(field) != struct.calcsize(fmt_len):
            raise CvrInputError(f"{where}: the file ends inside the .npy header")
        (header_len,) = struct.unpack(fmt_len, field)
        if fh.tell() + header_len > size:
            raise CvrInputError(
                f"{where}: header length {header_len:,} bytes runs past the end of the "
                f"{size:,}-byte file; the file is truncated or corrupt"
            )
        fh.seek(6 + 2)  # back to the header length field, after magic and version
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
    _check_voxels(shape, where)
    _check_dtype(dtype, where)
    _spatial_axes(shape, where)
    with _library_errors(path, "NumPy .npy"):
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    return _Parsed(arr, [math.nan] * arr.ndim, [0.0] * arr.ndim, {})


def _raw_dtype(raw_dtype: Any, raw_endian: str) -> np.dtype:
    if raw_endian not in ("little", "big"):
        raise CvrSettingsError(f"raw_endian must be 'little' or 'big', got {raw_endian!r}")
    try:
        dt = np.dtype(raw_dtype)
    except (TypeError, ValueError) as exc:
        raise CvrSettingsError(
            f"raw_dtype {raw_dtype!r} is not a NumPy dtype (use e.g. 'uint8', 'int16', "
            "'uint16', 'float32')"
        ) from exc
    if dt.kind not in "biuf":
        raise CvrSettingsError(
            f"raw_dtype {dt} is not a real numeric type (use an integer or float dtype)"
        )
    if isinstance(raw_dtype, str) and raw_dtype[:1] in "<>" and dt.itemsize > 1:
        if {"<": "little", ">": "big"}[raw_dtype[0]] != raw_endian:
            raise CvrSettingsError(
                f"raw_dtype {raw_dtype!r} contradicts raw_endian={raw_endian!r}; give the "
                "byte order once (raw_endian)"
            )
    return dt.newbyteorder("<" if raw_endian == "little" else ">")


def _raw_shape(raw_shape: Any) -> tuple[int, int, int]:
    try:
        dims = tuple(raw_shape)
    except TypeError:
        dims = ()
    ok = len(dims) == 3 and all(
        isinstance(s, int | np.integer) and not isinstance(s, bool | np.bool_) and s > 0
        for s in dims
    )
    if not ok:
        raise CvrSettingsError(
            f"raw_shape must be 3 positive integers (n0, n1, n2), axis 2 fastest; got {raw_shape!r}"
        )
    return tuple(int(s) for s in dims)  # type: ignore[return-value]


def _name_hint(path: Path) -> str:
    """Suggest options from an Open-SciVis style name such as ``head_256x256x113_uint16.raw``."""
    m = re.search(r"(\d+)x(\d+)x(\d+)_(u?int8|u?int16|u?int32|float32|float64)", path.name)
    if not m:
        return ""
    x, y, z = (int(v) for v in m.groups()[:3])  # the convention lists x (fastest) first
    return f"; the file name suggests raw_shape=({z}, {y}, {x}), raw_dtype={m.group(4)!r}"


def _read_raw(
    path: Path, raw_shape: Any, raw_dtype: Any, raw_endian: str, raw_offset: Any
) -> _Parsed:
    """Headerless raw: ``prod(raw_shape) * itemsize + raw_offset`` must equal the file size."""
    missing = [n for n, v in (("raw_shape", raw_shape), ("raw_dtype", raw_dtype)) if v is None]
    if missing:
        raise CvrInputError(
            f"{_label(path)} is a headerless raw file: give {' and '.join(missing)} "
            "(raw_shape=(n0, n1, n2) with axis 2 fastest, raw_dtype e.g. 'uint8' or 'int16')"
            + _name_hint(path)
        )
    shape = _raw_shape(raw_shape)
    dt = _raw_dtype(raw_dtype, raw_endian)
    if isinstance(raw_offset, bool) or not isinstance(raw_offset, int | np.integer):
        raise CvrSettingsError(f"raw_offset must be an integer number of bytes, got {raw_offset!r}")
    offset = int(raw_offset)
    if offset < 0:
        raise CvrSettingsError(f"raw_offset must be >= 0 bytes, got {offset}")
    _check_voxels(shape, f"{_label(path)} (raw)")
    n = math.prod(shape)
    expected = n * dt.itemsize + offset
    actual = path.stat().st_size
    if actual != expected:
        fits = [
            name
            for name in _RAW_DTYPE_HINTS
            if actual - offset == n * np.dtype(name).itemsize and np.dtype(name) != dt
        ]
        hint = f"; the size would fit raw_dtype {' or '.join(fits)}" if fits else ""
        raise CvrInputError(
            f"{_label(path)} has {actual:,} bytes but raw_shape {shape} x {dt.name} "
            f"({dt.itemsize} byte(s)) + raw_offset {offset} needs {expected:,} bytes; "
            f"check raw_shape, raw_dtype and raw_offset{hint}"
        )
    with _library_errors(path, "raw"):
        # mapped, not read: a volume larger than memory is encoded slab by slab
        data = np.memmap(path, dtype=dt, mode="r", offset=offset, shape=tuple(shape))
    # A raw file stores no geometry: NaN spacing is reported as defaulted (1.0).
    return _Parsed(
        data, [math.nan] * 3, [0.0] * 3, {"raw_endian": raw_endian, "raw_offset": offset}
    )


# --------------------------------------------------------------------------- NRRD


def _nrrd_header_lines(path: Path) -> tuple[list[str], list[str] | None, int]:
    """Split a NRRD file into header lines, the ``data file: LIST`` names and the data offset.

    pynrrd parses field lines but not the LIST form (file names on the lines
    after ``data file: LIST``), so the lines are collected here first.
    """
    lines: list[str] = []
    listed: list[str] | None = None
    consumed = 0
    with open(path, "rb") as fh:
        if fh.read(4) != b"NRRD":
            raise CvrInputError(
                f"{_label(path)} is not a NRRD file (it does not start with 'NRRD')"
            )
        fh.seek(0)
        while True:
            raw = fh.readline(_MAX_NRRD_LINE_BYTES)
            if not raw:
                break
            consumed += len(raw)
            if consumed > _MAX_NRRD_HEADER_BYTES or (
                len(raw) == _MAX_NRRD_LINE_BYTES and not raw.endswith(b"\n")
            ):
                raise CvrInputError(
                    f"{_label(path)}: NRRD header is longer than {_MAX_NRRD_HEADER_BYTES:,} bytes "
                    "or has an overlong line (missing blank line before the data?)"
                )
            line = raw.decode("utf-8", "replace").rstrip()
            if listed is not None:
                if not line:
                    break
                if not line.startswith("#"):
                    listed.append(line)
                continue
            if not line and lines:
                break
            lines.append(line)
            if re.match(r"data ?file\s*:\s*LIST(\s|$)", line, flags=re.IGNORECASE):
                listed = []
    return lines, listed, consumed


def _nrrd_subdim(tokens: list[str], k: int, dim: int, where: str) -> int:
    """The optional ``<subdim>`` token ``tokens[k]`` (default ``dim - 1``), checked in 1..dim."""
    if len(tokens) <= k:
        subdim = dim - 1
    elif len(tokens) == k + 1 and re.fullmatch(r"[+-]?\d{1,9}", tokens[k]):
        subdim = int(tokens[k])
    else:
        raise CvrInputError(
            f"{where}: 'data file' subdim {' '.join(tokens[k:])!r} is not one integer in 1..{dim}"
        )
    if not 1 <= subdim <= dim:
        raise CvrInputError(f"{where}: 'data file' subdim {subdim} must be in 1..{dim}")
    return subdim


# one printf integer conversion of bounded width: "%1000000000d" would build gigabyte names
_NRRD_NAME_FORMAT = re.compile(r"(?:[^%]|%%)*%[-+ 0#]?\d{0,3}[diuoxX](?:[^%]|%%)*")


def _nrrd_range_names(
    tokens: list[str], sizes_f: Sequence[int], where: str
) -> tuple[list[str], int]:
    """Names of ``<format> <min> <max> <step> [<subdim>]``, counted before one is built."""
    dim = len(sizes_f)
    lo, hi, step = (int(t) for t in tokens[1:4])
    subdim = _nrrd_subdim(tokens, 4, dim, where)
    if step == 0:
        raise CvrInputError(f"{where}: 'data file' step must not be 0")
    count = (hi - lo) // step + 1
    if count < 1:
        raise CvrInputError(f"{where}: 'data file' range {lo}..{hi} step {step} is empty")
    need = math.prod(sizes_f[subdim:])
    if count != need:
        raise CvrInputError(
            f"{where}: 'data file' range {lo}..{hi} step {step} names {count:,} data "
            f"file(s) but sizes {tuple(sizes_f)} with subdim {subdim} need {need:,}"
        )
    _check_file_count(count, where)
    fmt = tokens[0]
    if not _NRRD_NAME_FORMAT.fullmatch(fmt):
        raise CvrInputError(
            f"{where}: 'data file' format {shown(fmt[:120])!r} must hold one integer "
            "conversion such as %d or %03d (width up to 3 digits)"
        )
    return [fmt % (lo + k * step) for k in range(count)], subdim


def _check_file_count(count: int, where: str) -> None:
    """Refuse more data files than :data:`_MAX_NRRD_FILES` (each is stat-ed and opened)."""
    if count > _MAX_NRRD_FILES:
        raise CvrInputError(
            f"{where}: header names {count:,} data files, more than the {_MAX_NRRD_FILES:,} "
            "accepted; the header is probably corrupt"
        )


def _nrrd_data_files(
    spec: str, listed: list[str] | None, sizes_f: Sequence[int], where: str
) -> tuple[list[str], int]:
    """Resolve ``data file:`` into (names, subdim) per the NRRD spec (Sec. 3, 'data file').

    Forms: one file name; ``<format> <min> <max> <step> [<subdim>]`` (printf-style
    format, inclusive range); ``LIST [<subdim>]`` followed by one name per line.
    ``subdim`` (dimension of each file's block, default ``dim - 1`` for the
    multi-file forms) is returned as ``dim`` for a single file.  ``sizes_f`` are
    the sizes in file order (fastest first): the number of names must be the
    product of the sizes beyond ``subdim``, checked before any name is built.
    """
    dim = len(sizes_f)
    tokens = spec.split()
    if tokens and tokens[0].upper() == "LIST" and listed is not None:
        subdim = _nrrd_subdim(tokens, 1, dim, where)
        names = listed
    elif (
        len(tokens) in (4, 5)
        and "%" in tokens[0]
        and all(re.fullmatch(r"[+-]?\d{1,18}", t) for t in tokens[1:4])
    ):
        return _nrrd_range_names(tokens, sizes_f, where)
    else:
        return [spec], dim
    need = math.prod(sizes_f[subdim:])
    if len(names) != need:
        raise CvrInputError(
            f"{where}: header names {len(names)} data file(s) but sizes {tuple(sizes_f)} with "
            f"subdim {subdim} need {need}"
        )
    _check_file_count(len(names), where)
    return names, subdim


# NRRD type names (the format's specification) -> NumPy kinds and sizes
_NRRD_TYPES = {
    **dict.fromkeys(("signed char", "int8", "int8_t"), "i1"),
    **dict.fromkeys(("uchar", "unsigned char", "uint8", "uint8_t"), "u1"),
    **dict.fromkeys(
        ("short", "short int", "signed short", "signed short int", "int16", "int16_t"), "i2"
    ),
    **dict.fromkeys(("ushort", "unsigned short", "unsigned short int", "uint16", "uint16_t"), "u2"),
    **dict.fromkeys(("int", "signed int", "int32", "int32_t"), "i4"),
    **dict.fromkeys(("uint", "unsigned int", "uint32", "uint32_t"), "u4"),
    **dict.fromkeys(
        (
            "longlong",
            "long long",
            "long long int",
            "signed long long",
            "signed long long int",
            "int64",
            "int64_t",
        ),
        "i8",
    ),  # fmt: skip
    **dict.fromkeys(
        ("ulonglong", "unsigned long long", "unsigned long long int", "uint64", "uint64_t"),
        "u8",
    ),
    "float": "f4",
    "double": "f8",
}
_NRRD_ENCODINGS = {
    "raw": "raw",
    **dict.fromkeys(("ascii", "text", "txt"), "ascii"),
    **dict.fromkeys(("gzip", "gz"), "gzip"),
    **dict.fromkeys(("bzip2", "bz2"), "bzip2"),
}


class _NrrdLayout(NamedTuple):
    """How the data of one NRRD block is stored (the same for every data file)."""

    dtype: np.dtype
    encoding: str  # "raw", "ascii", "gzip" or "bzip2"
    line_skip: int  # lines skipped before the data (in the file, before decompression)
    byte_skip: int  # bytes skipped after the lines (decompressed ones for gzip/bzip2); -1: end


def _nrrd_int_field(header: dict, names: tuple[str, str], low: int, where: str) -> int:
    value = header.get(names[0], header.get(names[1], 0))
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
        raise CvrInputError(
            f"cannot read {where} as NRRD: '{names[0]}' must be an integer >= {low}, got {value!r}"
        )
    return int(value)


def _nrrd_layout(header: dict, where: str) -> _NrrdLayout:
    """Type, encoding, endianness and skips of the header, checked (``where``: the file's name)."""
    type_name = str(header.get("type", "")).strip().lower()
    kind = _NRRD_TYPES.get(type_name)
    if kind is None:
        raise CvrInputError(
            f"cannot read {where} as NRRD: type {type_name or '(missing)'!r} is not supported"
        )
    enc_name = str(header.get("encoding", "")).strip().lower()
    encoding = _NRRD_ENCODINGS.get(enc_name)
    if encoding is None:
        raise CvrInputError(
            f"cannot read {where} as NRRD: encoding {enc_name or '(missing)'!r} is not supported "
            "(raw, ascii, gzip and bzip2 are)"
        )
    order = "|"
    if kind[1] != "1" and encoding != "ascii":
        endian = str(header.get("endian", "")).strip().lower()
        if endian not in ("little", "big"):
            raise CvrInputError(
                f"cannot read {where} as NRRD: type {type_name!r} needs 'endian: little' or "
                "'endian: big'"
            )
        order = "<" if endian == "little" else ">"
    line_skip = _nrrd_int_field(header, ("line skip", "lineskip"), 0, where)
    byte_skip = _nrrd_int_field(header, ("byte skip", "byteskip"), -1, where)
    if byte_skip == -1 and encoding != "raw":
        raise CvrInputError(
            f"cannot read {where} as NRRD: 'byte skip: -1' is only valid with raw encoding"
        )
    if encoding in ("gzip", "bzip2") and byte_skip > _MAX_SKIP_BYTES:
        raise CvrInputError(
            f"cannot read {where} as NRRD: 'byte skip' {byte_skip:,} of decompressed data is "
            "more than the "
            f"{_MAX_SKIP_BYTES:,} accepted"
        )
    return _NrrdLayout(np.dtype(order + kind), encoding, line_skip, byte_skip)


def _nrrd_sizes(header: dict, lines: list[str], where: str) -> list[int]:
    """The ``sizes`` field (file order, fastest first) checked from its text: positive
    integers (pynrrd would turn 10**20 into a negative int64) of a bounded product."""
    text = next((m.group(1) for ln in lines if (m := re.match(r"sizes\s*:(?!=)(.*)$", ln))), None)
    if text is None or "sizes" not in header:
        raise CvrInputError(f"{where}: NRRD header has no 'sizes' field")
    tokens = text.split()
    for t in tokens:
        if not re.fullmatch(r"\d{1,40}", t):
            raise CvrInputError(
                f"{where}: 'sizes' must be positive integers, got {shown(t[:40])!r}"
            )
    sizes_f = [int(t) for t in tokens]
    if not 1 <= len(sizes_f) <= _MAX_NRRD_DIM:
        raise CvrInputError(
            f"{where}: 'sizes' has {len(sizes_f)} values; NRRD allows 1..{_MAX_NRRD_DIM} axes"
        )
    _check_voxels(sizes_f[::-1], where)
    return sizes_f


def _skip_lines(fh: Any, count: int, size: int, name: str) -> int:
    """Skip ``count`` lines (``line skip``) and return the position; the loop reads at least
    one byte per turn, so it stops at the end of the file."""
    if count > size - fh.tell():
        raise CvrInputError(
            f"cannot read {name} as NRRD: 'line skip: {count}' is more lines than the "
            f"{size - fh.tell():,} bytes after the header can hold"
        )
    done = 0
    while done < count:
        line = fh.readline(_MAX_NRRD_LINE_BYTES)
        if not line:
            raise CvrInputError(
                f"cannot read {name} as NRRD: 'line skip: {count}' runs past the end of the "
                f"file after {done:,} lines"
            )
        done += line.endswith(b"\n")
    return fh.tell()


def _ascii_values(tokens: list[bytes], dtype: np.dtype, name: str) -> np.ndarray:
    try:
        text = np.array(tokens)
        if dtype.kind == "f":
            return text.astype(np.float64).astype(dtype)
        wide = text.astype(np.uint64 if dtype == np.uint64 else np.int64)
    except (ValueError, OverflowError):
        raise CvrInputError(
            f"cannot read {name} as NRRD: the ascii data holds text that is not a "
            f"{dtype.name} number"
        ) from None
    info = np.iinfo(dtype)
    if wide.size and (wide.min() < info.min or wide.max() > info.max):
        raise CvrInputError(
            f"cannot read {name} as NRRD: the ascii data holds a value outside {dtype.name}"
        )
    return wide.astype(dtype)


def _read_ascii(fh: Any, out: np.ndarray, name: str) -> None:
    """Parse whitespace-separated numbers into ``out`` (flat) a piece at a time, stopping
    after the last value declared."""
    n, got, carry = out.size, 0, b""
    while got < n:
        chunk = fh.read(1 << 20)
        tokens = (carry + chunk).split()
        carry = tokens.pop() if chunk and tokens and not chunk[-1:].isspace() else b""
        if len(carry) > _MAX_ASCII_TOKEN:
            raise CvrInputError(
                f"cannot read {name} as NRRD: the ascii data holds a word longer than "
                f"{_MAX_ASCII_TOKEN} characters"
            )
        take = tokens[: n - got]
        if take:
            out[got : got + len(take)] = _ascii_values(take, out.dtype, name)
            got += len(take)
        if not chunk:
            break
    if got < n:
        raise CvrInputError(
            f"cannot read {name} as NRRD: the ascii data holds only {got:,} of the {n:,} "
            "values the header declares; the file is truncated or its header is corrupt"
        )


def _nrrd_locate(path: Path, start: int, lay: _NrrdLayout, n: int, name: str) -> int:
    """Where the block of ``n`` values in ``path`` starts (data from byte ``start``): after the
    line skip and, for raw and ascii data, the byte skip.  Raw data must fit in the file (at
    least its bytes from there; no more are read), ascii data must have room for ``n`` numbers.
    """
    nbytes = n * lay.dtype.itemsize
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        fh.seek(start)
        pos = _skip_lines(fh, lay.line_skip, size, name)
    if lay.encoding == "raw":
        at = size - nbytes if lay.byte_skip == -1 else pos + lay.byte_skip
        if at < pos or at + nbytes > size:
            raise CvrInputError(
                f"cannot read {name} as NRRD: the header declares {nbytes:,} bytes of data "
                f"from byte {pos + max(lay.byte_skip, 0):,} but the file has only {size:,}; "
                "the file is truncated or its header is corrupt"
            )
        return at
    if lay.encoding == "ascii":
        pos += lay.byte_skip
        if n > (size - pos + 1) // 2:  # a number and a separator each, but the last
            raise CvrInputError(
                f"cannot read {name} as NRRD: {n:,} ascii values cannot fit in the "
                f"{max(size - pos, 0):,} bytes after the header; the file is truncated or its "
                "header is corrupt"
            )
    return pos


def _nrrd_fill(path: Path, pos: int, lay: _NrrdLayout, out: np.ndarray, name: str) -> None:
    """Read the raw or ascii block at ``pos`` into ``out`` (flat, exactly its size)."""
    with open(path, "rb") as fh:
        fh.seek(pos)
        if lay.encoding == "ascii":
            _read_ascii(fh, out, name)
        else:
            BoundedReader(fh, f"cannot read {name} as NRRD", out.nbytes).fill(out)


def _nrrd_inflate(
    path: Path, pos: int, lay: _NrrdLayout, nbytes: int, name: str, buf: bytearray
) -> None:
    """Append the ``nbytes`` of the gzip/bzip2 stream at ``pos`` to ``buf``, after the byte
    skip; ``buf`` grows only as the stream delivers, and a stream holding more is refused."""
    what = f"cannot read {name} as NRRD"
    with open(path, "rb") as fh:
        fh.seek(pos)
        reader = BoundedReader(decompressed(fh, lay.encoding), what, lay.byte_skip + nbytes)
        reader.skip(lay.byte_skip)
        reader.take(nbytes, buf)
        reader.expect_end()


def _nrrd_file_paths(names: Sequence[str], path: Path) -> list[Path]:
    """The data files (relative names are in the header's folder), each checked to be an
    existing regular file before any is read: ``/dev/zero`` or a FIFO is refused, not read."""
    folder = path.absolute().parent
    files = []
    for k, n in enumerate(names):
        f = Path(n) if os.path.isabs(n) else folder / n
        try:
            regular_input(f)
        except CvrInputError as exc:
            text = str(exc) if len(str(exc)) <= 300 else str(exc)[:297] + "..."
            raise CvrInputError(
                f"{text} (data file {k + 1} of {len(names)} named by {_label(path)})"
            ) from None
        files.append(f)
    return files


def _nrrd_data(
    header: dict, path: Path, offset: int, listed: list[str] | None, sizes_f: list[int], where: str
) -> tuple[np.ndarray, int]:
    """The data in array order, and the number of files it came from."""
    lay = _nrrd_layout(header, _label(path))
    shape = tuple(sizes_f[::-1])
    n = math.prod(sizes_f)
    spec = header.get("data file", header.get("datafile"))
    if spec is None:
        files, per, name = [path], n, [_label(path)]
    else:
        names, subdim = _nrrd_data_files(str(spec), listed, sizes_f, where)
        files, per = _nrrd_file_paths(names, path), math.prod(sizes_f[:subdim])
        offset = 0
        name = [
            f"{shown(f.name)} (data file {k + 1} of {len(files)} named by {_label(path)})"
            for k, f in enumerate(files)
        ]
    starts = [_nrrd_locate(f, offset, lay, per, name[k]) for k, f in enumerate(files)]
    if len(files) == 1 and lay.encoding == "raw" and n >= volume_mod.MAP_MIN_VOXELS:
        # mapped, not read: a volume larger than memory is encoded slab by slab
        return np.memmap(files[0], dtype=lay.dtype, mode="r", offset=starts[0], shape=shape), 1
    _check_memory(n * lay.dtype.itemsize, n, where)
    if lay.encoding in ("gzip", "bzip2"):
        buf = bytearray()
        for k, f in enumerate(files):  # one stream per data file: I/O bound, not per voxel
            _nrrd_inflate(f, starts[k], lay, per * lay.dtype.itemsize, name[k], buf)
        return np.frombuffer(buf, dtype=lay.dtype).reshape(shape), len(files)
    out = np.empty((len(files), per), dtype=lay.dtype)
    for k, f in enumerate(files):  # one read per data file: I/O bound, not per voxel
        _nrrd_fill(f, starts[k], lay, out[k], name[k])
    return out.reshape(shape), len(files)


def _nrrd_geometry(header: dict, ndim: int) -> tuple[list, list, dict, Any, Any]:
    """Spacing, origin, meta, directions and world origin (array order) from the header."""
    spacing = [math.nan] * ndim
    dirs_f = header.get("space directions")
    directions = None
    if dirs_f is not None:
        dirs_f = np.asarray(dirs_f, dtype=np.float64)
        if dirs_f.ndim == 2 and dirs_f.shape[0] == ndim:
            directions = dirs_f[::-1]
            spacing = np.linalg.norm(directions, axis=1).tolist()
    spacings = header.get("spacings")
    if spacings is not None:
        sp_c = np.asarray(spacings, dtype=np.float64).reshape(-1)[::-1]
        spacing = [
            float(s) if math.isfinite(s) and s > 0 else d
            for s, d in zip(sp_c, spacing, strict=True)
        ]
    world_origin = header.get("space origin")
    origin = [0.0] * ndim
    if world_origin is not None and directions is not None:
        world_origin = np.asarray(world_origin, dtype=np.float64)
        if world_origin.shape == (directions.shape[1],):
            origin = _projected_origin(directions, world_origin)
        else:
            world_origin = None
    meta: dict[str, Any] = {}
    if header.get("space"):
        meta["world_space"] = str(header["space"])
    if directions is not None and directions.shape[1] != 3:
        directions = None
    return spacing, origin, meta, directions, world_origin


def _read_nrrd(path: Path) -> _Parsed:
    """NRRD (``.nrrd`` attached, ``.nhdr`` detached): pynrrd parses the header, this module
    reads the data (bounded: pynrrd would read a data file or inflate a stream whole).

    NRRD lists per-axis fields fastest axis first; they are reversed into array
    order.  Spacing comes from ``spacings`` or else the norms of ``space
    directions``; ``space origin`` + ``space directions`` give ``origin`` and
    ``meta["index_to_world"]``.
    """
    nrrd = _import("nrrd", "pynrrd", "NRRD")
    where = f"{_label(path)} (NRRD)"
    lines, listed, data_offset = _nrrd_header_lines(path)
    with _library_errors(path, "NRRD"):
        header = nrrd.read_header(lines)
    sizes_f = _nrrd_sizes(header, lines, where)  # file order: fastest axis first
    dim = header.get("dimension", len(sizes_f))
    if dim != len(sizes_f):
        raise CvrInputError(f"{where}: dimension {dim} but {len(sizes_f)} sizes")
    spacings = header.get("spacings")
    if spacings is not None and np.size(spacings) != dim:
        raise CvrInputError(
            f"{where}: 'spacings' has {np.size(spacings)} value(s) but dimension is {dim}; "
            "give one spacing per axis"
        )
    data, n_files = _nrrd_data(header, path, data_offset, listed, sizes_f, where)
    spacing, origin, meta, directions, world_origin = _nrrd_geometry(header, data.ndim)
    meta["files"] = n_files
    return _Parsed(data, spacing, origin, meta, directions, world_origin)


# --------------------------------------------------------------------------- NIfTI

# header size -> {magic: (nibabel module, header class)}; Analyze 7.5 has no magic
_NIFTI_MAGIC = {
    348: {b"n+1": ("nifti1", "Nifti1Header"), b"ni1": ("nifti1", "Nifti1PairHeader")},
    540: {b"n+2": ("nifti2", "Nifti2Header"), b"ni2": ("nifti2", "Nifti2PairHeader")},
}
_CIFTI_INTENTS = range(3000, 3100)  # NIFTI_INTENT_CONNECTIVITY_*: CIFTI-2 grayordinate data


def _nifti_files(path: Path) -> tuple[Path, Path]:
    """(header file, image file): the same file for ``.nii``/``.nii.gz``, else the pair."""
    low = path.name.lower()
    if not low.endswith((".hdr", ".img")):
        return path, path
    stem, ext = path.name[:-4], path.name[-4:]
    want = {".hdr": ".img", ".img": ".hdr"}[ext.lower()]
    other = [path.with_name(stem + e) for e in (want, want.upper())]
    found = next((p for p in other if p.exists()), other[0])
    try:
        regular_input(found)
    except CvrInputError as exc:
        raise CvrInputError(f"{exc} (the {want} half of the NIfTI pair {_label(path)})") from None
    return (path, found) if ext.lower() == ".hdr" else (found, path)


def _nifti_header(nib: Any, path: Path, gz: bool, pair: bool, where: str) -> Any:
    """The fixed NIfTI-1/2 header, parsed by nibabel from its first 348 or 540 bytes.

    Extensions are left out (nothing here uses them), so a hostile extension size is never
    read; the bytes are read from the decompressed stream for ``.gz``, at most 544 of them.
    """
    with open(path, "rb") as fh:
        src = BoundedReader(decompressed(fh, "gzip") if gz else fh, where)
        head = src.read(544)
    for order in "<>":
        size = struct.unpack(order + "i", head[:4])[0] if len(head) >= 4 else 0
        if size in _NIFTI_MAGIC and len(head) >= size:
            break
    else:
        raise CvrInputError(
            f"cannot read {_label(path)} as NIfTI (corrupt or not a NIfTI file): it does not "
            "start with a 348-byte (NIfTI-1) or 540-byte (NIfTI-2) header"
        )
    magic = bytes(head[344:347] if size == 348 else head[4:7])
    if magic not in _NIFTI_MAGIC[size]:
        raise CvrInputError(
            f"{where}: the header has no NIfTI magic (an Analyze 7.5 file?); only NIfTI-1 "
            "and NIfTI-2 files are supported"
        )
    if pair != (magic[1:2] == b"i"):
        raise CvrInputError(
            f"{where}: the header says it is "
            + ("a .hdr/.img pair" if magic[1:2] == b"i" else "a single .nii file")
            + f" but the file is named {_label(path)}"
        )
    module, cls = _NIFTI_MAGIC[size][magic]
    klass = getattr(getattr(nib, module), cls)
    with _library_errors(path, "NIfTI"):
        return klass.from_fileobj(io.BytesIO(bytes(head[:size]) + bytes(4)))


def _nifti_shape(header: Any, path: Path, where: str) -> tuple[tuple[int, ...], np.dtype, int]:
    """Shape, stored dtype and data offset, refused for CIFTI-2 and other non-volume data."""
    intent = int(header["intent_code"])
    if intent in _CIFTI_INTENTS:
        raise CvrInputError(
            f"{where}: a CIFTI-2 file (intent code {intent}: grayordinate or connectivity "
            "data, not a voxel grid); CIFTI-2 and other non-volume NIfTI files are not supported"
        )
    with _library_errors(path, "NIfTI"):
        shape = tuple(int(s) for s in header.get_data_shape())
        stored = np.dtype(header.get_data_dtype())
        offset = int(header.get_data_offset())
    if len(shape) < 3:
        _spatial_axes(shape, where)  # raises the 2-D message
    if len(shape) > 4 and math.prod(shape[4:]) != 1:
        raise CvrInputError(
            f"{where}: each voxel holds {math.prod(shape[4:])} values (shape {shape}, intent "
            f"code {intent}); only scalar volumes are supported, not vector/matrix NIfTI data"
        )
    if math.prod(shape[3:]) != 1:
        raise CvrInputError(
            f"{where}: image has shape {shape} ({math.prod(shape[3:])} volumes); only a single "
            "3-D volume is supported (extract one volume first)"
        )
    _check_voxels(shape, where)
    _check_dtype(stored, where)
    return shape, stored, offset


def _nifti_data(path: Path, gz: bool, offset: int, shape: tuple, stored: np.dtype, where: str):
    """The stored array (nibabel's (i, j, k, ...) order): mapped from an uncompressed file that
    holds ``offset`` + the declared bytes, else inflated, never past the declared bytes."""
    n = math.prod(shape)
    nbytes = n * stored.itemsize
    if not gz:
        size = path.stat().st_size
        if offset < 0 or offset + nbytes > size:
            raise CvrInputError(
                f"{where}: header declares {offset + nbytes:,} bytes (offset + voxels x item "
                f"size) but the file has only {size:,}; the file is truncated or its header is "
                "corrupt"
            )
        with _library_errors(path, "NIfTI"):
            return np.memmap(path, dtype=stored, mode="r", offset=offset, shape=shape, order="F")
    if not 0 <= offset <= _MAX_SKIP_BYTES:
        raise CvrInputError(
            f"{where}: vox_offset {offset:,} is not a plausible data offset "
            f"(0..{_MAX_SKIP_BYTES:,} in a .nii.gz)"
        )
    _check_memory(nbytes, n, where)
    buf = bytearray()
    with open(path, "rb") as fh:
        reader = BoundedReader(decompressed(fh, "gzip"), where, offset + nbytes)
        reader.skip(offset)
        reader.take(nbytes, buf)
        reader.expect_end()
    return np.frombuffer(buf, dtype=stored).reshape(shape, order="F")


def _read_nifti(path: Path) -> _Parsed:
    """NIfTI-1/2 (``.nii``, ``.nii.gz``, ``.hdr``/``.img`` pairs): nibabel parses the header,
    the data is mapped or inflated here (bounded by the header's size), keeping the stored
    voxel axes.

    nibabel indexes ``(i, j, k)`` with ``i`` fastest on disk; the array is
    transposed to ``(k, j, i)`` so the file's fastest axis is axis 2 (as in the
    shared ``.npy`` files).  The grid is *not* reoriented to RAS: the affine is
    kept, with columns reordered to array order, in ``meta["index_to_world"]``
    (world = NIfTI RAS+ mm) and ``meta["orientation"]`` names the world
    direction of array axes 0, 1, 2.  Spacing is the header zooms, reversed.
    A non-identity ``scl_slope``/``scl_inter`` is applied (values become
    ``slope * stored + inter``) and ``source_dtype`` stays the stored dtype.
    """
    nib = _import("nibabel", "nibabel", "NIfTI")
    where = f"{_label(path)} (NIfTI)"
    hdr_path, img_path = _nifti_files(path)
    gz = hdr_path.name.lower().endswith(".gz")
    header = _nifti_header(nib, hdr_path, gz, hdr_path != img_path, where)
    shape, stored, offset = _nifti_shape(header, hdr_path, where)
    raw = _nifti_data(img_path, gz, offset, shape, stored, where)
    with _library_errors(path, "NIfTI"):
        slope, inter = header.get_slope_inter()
        zooms = [float(z) for z in header.get_zooms()]
        affine = np.asarray(header.get_best_affine(), dtype=np.float64)
    slope = 1.0 if slope is None else float(slope)
    inter = 0.0 if inter is None else float(inter)
    raw = raw[(slice(None),) * 3 + (0,) * (raw.ndim - 3)]
    data = raw.T  # (i, j, k) -> (k, j, i): file's fastest axis becomes axis 2
    meta: dict[str, Any] = {"world_space": "RAS+"}
    if (slope, inter) != (1.0, 0.0):
        data = np.multiply(data, slope, dtype=np.float64) + inter
        meta["value_scale"] = (slope, inter)
    directions = affine[:3, 2::-1].T  # row k = world step of array axis k
    world_origin = affine[:3, 3]
    try:
        codes = nib.aff2axcodes(affine)
        meta["orientation"] = "".join(str(c) for c in codes[::-1])
    except Exception:  # degenerate affine: orientation simply stays unknown
        pass
    spacing = (zooms + [1.0] * 3)[:3][::-1]
    origin = _projected_origin(directions, world_origin)
    return _Parsed(data, spacing, origin, meta, directions, world_origin, stored.name)


# --------------------------------------------------------------------------- MRC


def _check_mrc_extended_header(path: Path, where: str) -> None:
    """Refuse an extended-header size (NSYMBT, bytes 92-96) that runs past the file's end.

    The byte order is the machine stamp's (bytes 212-213: 0x44 0x44 or 0x44 0x41
    little, 0x11 0x11 big; little-endian otherwise, as mrcfile assumes).  mrcfile
    allocates NSYMBT bytes before it notices a short file, so this is checked first.
    Files shorter than the 1024-byte header are left to mrcfile (which refuses them).
    """
    with _library_errors(path, "MRC"), open(path, "rb") as fh:
        head = fh.read(1024)
        size = os.fstat(fh.fileno()).st_size
    if len(head) < 1024:
        return
    order = ">" if head[212:214] == b"\x11\x11" else "<"
    (nsymbt,) = struct.unpack(order + "i", head[92:96])
    if nsymbt < 0 or 1024 + nsymbt > size:
        raise CvrInputError(
            f"{where}: extended header size NSYMBT = {nsymbt:,} bytes does not fit in the "
            f"{size:,}-byte file; the file is truncated or its header is corrupt"
        )


def _mrc_info(mrcfile: Any, mrc: Any) -> dict:
    """What the reader needs from an open mrcfile object's header."""
    h = mrc.header
    vox = mrc.voxel_size
    return {
        "shape": tuple(int(s) for s in mrcfile.utils.data_shape_from_header(h)),
        "dtype": np.dtype(mrcfile.utils.data_dtype_from_header(h)),
        "vsize": {1: float(vox.x), 2: float(vox.y), 3: float(vox.z)},
        "axes": (int(h.maps), int(h.mapr), int(h.mapc)),
        "origin": (float(h.origin.z), float(h.origin.y), float(h.origin.x)),
        "start": (int(h.nzstart), int(h.nystart), int(h.nxstart)),
    }


def _check_mrc_info(info: dict, where: str) -> int:
    """Refuse an absurd or non-numeric header; the data's size in bytes."""
    _check_voxels(info["shape"], where)
    _check_dtype(info["dtype"], where)
    n = math.prod(info["shape"])
    _check_memory(n * info["dtype"].itemsize, n, where)
    return n * info["dtype"].itemsize


def _mrc_parsed(info: dict, data: np.ndarray, where: str) -> _Parsed:
    axes = info["axes"]
    if sorted(axes) != [1, 2, 3]:
        axes = (3, 2, 1)
    sp3 = [info["vsize"][a] for a in axes]
    h_origin = info["origin"]
    if any(h_origin):
        phys = {3: h_origin[0], 2: h_origin[1], 1: h_origin[2]}
        org3 = [phys[a] for a in axes]
    else:
        org3 = [s * (v if v > 0 else 1.0) for s, v in zip(info["start"], sp3, strict=True)]
    lead = data.ndim - 3
    if lead < 0:
        _spatial_axes(data.shape, where)
    spacing = [1.0] * lead + sp3
    origin = [0.0] * lead + org3
    return _Parsed(data, spacing, origin, {"mrc_axis_map": axes[::-1]})


def _stream_mrc(mrcfile: Any) -> type:
    """mrcfile's interpreter reading from a :class:`BoundedReader`: each block it asks for
    (extended header, data) grows as it is inflated instead of being allocated up front
    (the documented way to read from a stream without ``readinto``)."""

    class _StreamMrc(mrcfile.mrcinterpreter.MrcInterpreter):
        def _read_bytearray_from_stream(self, number_of_bytes):
            buf = bytearray()
            self._iostream.take(int(number_of_bytes), buf)
            return buf, len(buf)

    return _StreamMrc


def _read_mrc_compressed(mrcfile: Any, path: Path, codec: str, where: str) -> _Parsed:
    """``.mrc.gz``/``.map.bz2``...: the header is read first, then the stream is inflated
    through mrcfile, never past 1024 + NSYMBT + the declared data bytes."""
    what = f"cannot read {_label(path)} as MRC"
    with open(path, "rb") as fh:
        head = bytearray(BoundedReader(decompressed(fh, codec), what).read(1024))
    if len(head) < 1024:
        raise CvrInputError(f"{what}: it holds {len(head)} bytes, less than a 1024-byte header")
    order = ">" if head[212:214] == b"\x11\x11" else "<"
    (nsymbt,) = struct.unpack(order + "i", head[92:96])
    if not 0 <= nsymbt <= _MAX_SKIP_BYTES:
        raise CvrInputError(
            f"{where}: extended header size NSYMBT = {nsymbt:,} bytes is not in "
            f"0..{_MAX_SKIP_BYTES:,}; the header is corrupt"
        )
    head[92:96] = bytes(4)  # the header alone: its extended header is not in these bytes
    interp = _stream_mrc(mrcfile)
    with _library_errors(path, "MRC"):
        info = _mrc_info(
            mrcfile, interp(iostream=BoundedReader(io.BytesIO(head), what), header_only=True)
        )
    nbytes = _check_mrc_info(info, where)
    with open(path, "rb") as fh:
        reader = BoundedReader(decompressed(fh, codec), what, 1024 + nsymbt + nbytes)
        with _library_errors(path, "MRC"):
            data = interp(iostream=reader).data
        reader.expect_end()
    return _mrc_parsed(info, data, where)


def _read_mrc(path: Path) -> _Parsed:
    """MRC/CCP4 (``.mrc``, ``.map``, ``.ccp4``, ``.mrcs``; ``.gz``/``.bz2`` compressed) via
    mrcfile.

    The array keeps mrcfile's stored order (sections, rows, columns), i.e.
    ``(z, y, x)`` for the standard ``mapc, mapr, maps = 1, 2, 3``.  Spacing per
    array axis is the voxel size of the physical axis it maps to (Angstrom);
    origin is the header ``origin`` or, when that is zero, ``n{z,y,x}start``
    times the spacing.
    """
    mrcfile = _import("mrcfile", "mrcfile", "MRC")
    where = f"{_label(path)} (MRC)"
    low = path.name.lower()
    if low.endswith((".gz", ".bz2")):
        return _read_mrc_compressed(
            mrcfile, path, "gzip" if low.endswith(".gz") else "bzip2", where
        )
    _check_mrc_extended_header(path, where)
    with _library_errors(path, "MRC"):
        with mrcfile.open(str(path), mode="r", header_only=True) as mrc:
            info = _mrc_info(mrcfile, mrc)
    _check_mrc_info(info, where)
    with _library_errors(path, "MRC"), mrcfile.mmap(str(path), mode="r") as mrc:
        data = np.array(mrc.data)  # copy out of the map before it is closed
    return _mrc_parsed(info, data, where)


# --------------------------------------------------------------------------- TIFF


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
        :func:`read` passes them sorted with :func:`natural_sort_key`.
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


# --------------------------------------------------------------------------- dispatch

_READERS = {
    ".npy": _read_npy,
    ".nrrd": _read_nrrd,
    ".nhdr": _read_nrrd,
    ".nii": _read_nifti,
    ".nii.gz": _read_nifti,
    ".hdr": _read_nifti,
    ".img": _read_nifti,
    ".mrc": _read_mrc,
    ".map": _read_mrc,
    ".ccp4": _read_mrc,
    ".mrcs": _read_mrc,
    ".mrc.gz": _read_mrc,
    ".mrc.bz2": _read_mrc,
    ".map.gz": _read_mrc,
    ".map.bz2": _read_mrc,
    ".tif": _read_tiff,
    ".tiff": _read_tiff,
}
_RAW_EXTENSIONS = (".raw", ".bin", ".dat")
_FORMAT_NAME = {e: f.name for f in _FORMATS for e in f.extensions}


def _extension(path: Path) -> str | None:
    name = path.name.lower()
    for ext in sorted(SUPPORTED_EXTENSIONS, key=len, reverse=True):
        if name.endswith(ext):
            return ext
    return None


def _check_nan_policy(nan_policy: str) -> None:
    if nan_policy not in ("raise", "zero"):
        raise CvrSettingsError(f"unknown nan_policy {nan_policy!r} (use 'raise' or 'zero')")


def _check_spacing(spacing: Any) -> tuple[float, float, float] | None:
    if spacing is None:
        return None
    try:
        sp = tuple(float(s) for s in spacing)
    except (TypeError, ValueError):
        sp = ()
    if len(sp) != 3 or not all(math.isfinite(s) and s > 0 for s in sp):
        raise CvrSettingsError(f"spacing must be 3 positive finite numbers, got {spacing!r}")
    return sp  # type: ignore[return-value]


def read(
    path: str | os.PathLike,
    *,
    raw_shape: Sequence[int] | None = None,
    raw_dtype: str | np.dtype | None = None,
    raw_endian: str = "little",
    raw_offset: int = 0,
    spacing: tuple[float, float, float] | None = None,
    nan_policy: str = "raise",
) -> Volume:
    """Read a volume file (or a TIFF slice stack) into a :class:`Volume`.

    Parameters
    ----------
    path : str or path-like
        A file whose extension (case-insensitive) is one of
        :data:`SUPPORTED_EXTENSIONS`; or a directory of 2-D ``.tif``/``.tiff``
        slices; or a glob pattern (``*``, ``?``, ``[``) matching such slices.
        Slices are ordered naturally (``2`` before ``10``) along axis 0.
    raw_shape : 3 ints, optional
        Headerless raw only (required there): ``(n0, n1, n2)`` in array-index
        order, axis 2 fastest in the file.
    raw_dtype : str or dtype, optional
        Headerless raw only (required there), e.g. ``"uint8"``, ``"int16"``.
    raw_endian : {"little", "big"}
        Byte order of a raw file.
    raw_offset : int
        Bytes to skip at the start of a raw file (a foreign header).
    spacing : 3 floats, optional
        Override the file's voxel spacing, in array order (``meta["index_to_world"]``,
        when present, still describes the file's own geometry).
    nan_policy : {"raise", "zero"}
        What to do with NaN/Inf voxels (see :func:`core.volume.as_volume`).

    Returns
    -------
    Volume
        ``data`` float32 ``(n0, n1, n2)`` in array-index order (file's fastest
        axis = axis 2); ``spacing``/``origin`` in array order and file units;
        ``source_dtype`` the stored dtype name; ``source`` the file name; see
        the module docstring for ``meta``.  The ``raw_*`` options are ignored
        for other formats.

    Raises
    ------
    CvrInputError
        Missing file, a folder/FIFO/device where a file is needed, unknown
        extension, damaged file, wrong dimensionality, non-numeric values,
        NaN/Inf under ``nan_policy="raise"``, a header declaring more than
        :data:`MAX_VOXELS` voxels or more than memory can hold, compressed data
        holding more than its header declares, a raw size mismatch.
    CvrSettingsError
        Malformed option values.
    CvrDependencyError
        The optional package for this format is not installed.
    """
    _check_nan_policy(nan_policy)
    spacing = _check_spacing(spacing)
    p = Path(os.fspath(path)).expanduser()
    with _plain_errors():
        if p.is_dir() or (not p.exists() and _GLOB_CHARS & set(str(p))):
            vol = read_tiff_stack(
                _stack_files(p), spacing=spacing, nan_policy=nan_policy, source=p.name
            )
            return replace(vol, meta=dict(vol.meta, path=str(p.absolute())))
        regular_input(p)  # a FIFO or device is refused by name, never opened
        ext = _extension(p)
        if ext is None:
            raise CvrInputError(
                f"unknown volume file type {p.name!r}; supported extensions: "
                f"{', '.join(SUPPORTED_EXTENSIONS)} (or a directory / glob pattern of TIFF "
                "slices)"
            )
        if ext in _RAW_EXTENSIONS:
            parsed = _read_raw(p, raw_shape, raw_dtype, raw_endian, raw_offset)
        else:
            parsed = _READERS[ext](p)
        return _finish(parsed, p, _FORMAT_NAME[ext], nan_policy, spacing)
