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
for TIFF).  Where a file has no (or an invalid, <= 0 or non-finite) spacing for
an axis, 1.0 is used and ``meta["spacing_source"]`` says ``"default"``.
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
A header that declares more than :data:`MAX_VOXELS` voxels is refused before
anything is allocated; headerless raw files must match their declared size
exactly.  Sizes a header declares are checked against the file before a
library reads them: the ``.npy`` header length, NIfTI ``vox_offset`` + data
(the decompressed stream for ``.nii.gz``), the MRC extended header (NSYMBT),
TIFF strips/tiles, the NRRD ``data file`` count; a looping TIFF directory chain
is refused.  Library exceptions on damaged files become one-line
:class:`~core.errors.CvrInputError` messages naming the file and the format.
Integer data up to 16 bits is exact in float32; 32/64-bit integers with
``|value| > 2**24`` are rounded to the nearest float32.
"""

from __future__ import annotations

import glob
import gzip
import importlib
import math
import os
import re
import struct
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from . import volume as volume_mod
from .errors import CvrDependencyError, CvrError, CvrInputError, CvrSettingsError
from .volume import Volume, as_volume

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
    _Format("NIfTI", (".nii", ".nii.gz"), "nibabel", "spacing from the header zooms"),
    _Format("MRC/CCP4", (".mrc", ".map", ".ccp4", ".mrcs"), "mrcfile", "voxel size in Angstrom"),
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
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 240 else text[:237] + "..."


@contextmanager
def _library_errors(path: Path, fmt: str) -> Iterator[None]:
    """Turn a third-party parser's exception into a one-line :class:`CvrInputError`."""
    try:
        yield
    except (CvrError, MemoryError):
        raise
    except FileNotFoundError as exc:
        raise CvrInputError(f"file not found: {exc.filename or path}") from exc
    except Exception as exc:  # the libraries raise many unrelated types on bad files
        raise CvrInputError(
            f"cannot read {path.name} as {fmt} (corrupt or not a {fmt} file): "
            f"{type(exc).__name__}: {_one_line(exc)}"
        ) from exc


def _check_voxels(shape: Sequence[int], where: str) -> None:
    """Refuse a declared shape that is negative or larger than :data:`MAX_VOXELS`."""
    dims = [int(s) for s in shape]
    if any(s < 0 for s in dims):
        raise CvrInputError(f"{where}: header declares a negative size {tuple(dims)}")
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
    if len(keep) != 3:
        raise CvrInputError(
            f"{where}: data is {len(shape)}-D with shape {shape}; only a single-channel 3-D "
            "volume is supported (extra axes are accepted only when they have length 1)"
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
    where = f"{path.name} (NumPy .npy)"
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
            f"{path.name} is a headerless raw file: give {' and '.join(missing)} "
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
    _check_voxels(shape, f"{path.name} (raw)")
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
            f"{path.name} has {actual:,} bytes but raw_shape {shape} x {dt.name} "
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
            raise CvrInputError(f"{path.name} is not a NRRD file (it does not start with 'NRRD')")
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
                    f"{path.name}: NRRD header is longer than {_MAX_NRRD_HEADER_BYTES:,} bytes "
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
        and all(re.fullmatch(r"[+-]?\d+", t) for t in tokens[1:])
    ):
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
        try:
            names = [tokens[0] % i for i in range(lo, hi + (1 if step > 0 else -1), step)]
        except (TypeError, ValueError) as exc:
            raise CvrInputError(
                f"{where}: cannot format data file names from {tokens[0]!r}: {exc}"
            ) from exc
    else:
        return [spec], dim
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


def _nrrd_mapped(header: dict, path: Path, offset: int, shape: tuple, where: str):
    """The attached data of a raw-encoded NRRD file as a read-only memory map (array order),
    or None where it must be read (other encodings, skips, small volumes: see
    :data:`core.volume.MAP_MIN_VOXELS`), so that a volume larger than memory is encoded slab
    by slab as from ``.npy`` and raw files."""
    small = math.prod(shape) < volume_mod.MAP_MIN_VOXELS
    if str(header.get("encoding", "")).lower() != "raw" or small:
        return None
    if int(header.get("line skip", header.get("lineskip", 0)) or 0) != 0:
        return None
    if int(header.get("byte skip", header.get("byteskip", 0)) or 0) != 0:
        return None
    kind = _NRRD_TYPES.get(str(header.get("type", "")).strip().lower())
    if kind is None:
        return None
    order = {"little": "<", "big": ">"}.get(str(header.get("endian", "little")).lower(), "<")
    dt = np.dtype((order if kind[1] != "1" else "|") + kind)
    needed = offset + math.prod(shape) * dt.itemsize
    have = path.stat().st_size
    if have < needed:
        raise CvrInputError(
            f"{where}: header declares {needed:,} bytes (header + voxels x item size) but the "
            f"file has only {have:,}; the file is truncated or its header is corrupt"
        )
    with _library_errors(path, "NRRD"):
        return np.memmap(path, dtype=dt, mode="r", offset=offset, shape=tuple(shape))


def _read_nrrd(path: Path) -> _Parsed:
    """NRRD (``.nrrd`` attached, ``.nhdr`` detached): pynrrd parses, this module assembles.

    NRRD lists per-axis fields fastest axis first; they are reversed into array
    order.  Spacing comes from ``spacings`` or else the norms of ``space
    directions``; ``space origin`` + ``space directions`` give ``origin`` and
    ``meta["index_to_world"]``.
    """
    nrrd = _import("nrrd", "pynrrd", "NRRD")
    where = f"{path.name} (NRRD)"
    lines, listed, data_offset = _nrrd_header_lines(path)
    with _library_errors(path, "NRRD"):
        header = nrrd.read_header(lines)
        sizes_f = [int(s) for s in header["sizes"]]  # file order: fastest axis first
    dim = int(header.get("dimension", len(sizes_f)))
    if dim != len(sizes_f):
        raise CvrInputError(f"{where}: dimension {dim} but {len(sizes_f)} sizes")
    _check_voxels(sizes_f[::-1], where)
    spacings = header.get("spacings")
    if spacings is not None and np.size(spacings) != dim:
        raise CvrInputError(
            f"{where}: 'spacings' has {np.size(spacings)} value(s) but dimension is {dim}; "
            "give one spacing per axis"
        )
    spec = header.get("data file", header.get("datafile"))
    n_files = 1
    data = None
    if spec is None:
        data = _nrrd_mapped(header, path, data_offset, tuple(sizes_f[::-1]), where)
    if spec is None and data is None:
        with _library_errors(path, "NRRD"), open(path, "rb") as fh:
            fh.seek(data_offset)
            data = nrrd.read_data(header, fh, str(path), index_order="C")
    elif spec is not None:
        names, subdim = _nrrd_data_files(str(spec), listed, sizes_f, where)
        per_file = math.prod(sizes_f[:subdim])
        n_files = len(names)
        if n_files != math.prod(sizes_f[subdim:]):
            raise CvrInputError(
                f"{where}: header names {n_files} data file(s) but sizes {tuple(sizes_f)} with "
                f"subdim {subdim} need {math.prod(sizes_f[subdim:])}"
            )
        # absolute: pynrrd joins a relative name with the header's folder once more
        files = [Path(n) if os.path.isabs(n) else path.absolute().parent / n for n in names]
        for k, f in enumerate(files):
            try:
                found = f.is_file()
            except (OSError, ValueError) as exc:  # e.g. a name longer than the OS allows
                shown = str(f) if len(str(f)) <= 120 else str(f)[:117] + "..."
                reason = getattr(exc, "strerror", None) or _one_line(exc)
                raise CvrInputError(
                    f"{where}: cannot use data file {k + 1} of {n_files} ({shown}): {reason}"
                ) from exc
            if not found:
                raise CvrInputError(
                    f"file not found: {f} (data file {k + 1} of {n_files} named by {path.name})"
                )
        sub = dict(header)
        sub["dimension"] = subdim
        sub["sizes"] = np.asarray(sizes_f[:subdim], dtype=np.int64)
        out = None
        for k, f in enumerate(files):  # one read per data file: I/O bound, not per voxel
            sub["data file"] = str(f)
            sub.pop("datafile", None)
            with _library_errors(f, "NRRD data"):
                block = nrrd.read_data(sub, None, str(path), index_order="C")
            if out is None:
                out = np.empty((n_files, per_file), dtype=block.dtype)
            out[k] = block.reshape(-1)
        data = out.reshape(sizes_f[::-1])
    ndim = data.ndim
    spacing = [math.nan] * ndim
    dirs_f = header.get("space directions")
    directions = None
    if dirs_f is not None:
        dirs_f = np.asarray(dirs_f, dtype=np.float64)
        if dirs_f.ndim == 2 and dirs_f.shape[0] == ndim:
            directions = dirs_f[::-1]
            spacing = np.linalg.norm(directions, axis=1).tolist()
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
    meta: dict[str, Any] = {"files": n_files}
    if header.get("space"):
        meta["world_space"] = str(header["space"])
    if directions is not None and directions.shape[1] != 3:
        directions = None
    return _Parsed(data, spacing, origin, meta, directions, world_origin)


# --------------------------------------------------------------------------- NIfTI


def _check_nifti_size(path: Path, needed: int, where: str) -> None:
    """Refuse a NIfTI file whose data (``vox_offset + voxels * itemsize``) runs past its end.

    For ``.nii.gz`` the decompressed stream is counted in 1 MiB pieces, stopping as
    soon as ``needed`` bytes have been seen (nothing large is held in memory).
    """
    if path.name.lower().endswith(".gz"):
        have = 0
        with _library_errors(path, "NIfTI"), gzip.open(path, "rb") as fh:
            while have < needed:
                piece = fh.read(1 << 20)
                if not piece:
                    break
                have += len(piece)
        what = "decompressed data"
    else:
        have = path.stat().st_size
        what = "file"
    if have < needed:
        raise CvrInputError(
            f"{where}: header declares {needed:,} bytes (offset + voxels x item size) but the "
            f"{what} has only {have:,}; the file is truncated or its header is corrupt"
        )


def _read_nifti(path: Path) -> _Parsed:
    """NIfTI-1/2 (``.nii``, ``.nii.gz``) via nibabel, keeping the stored voxel axes.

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
    where = f"{path.name} (NIfTI)"
    with _library_errors(path, "NIfTI"):
        img = nib.load(str(path))
        shape = tuple(int(s) for s in img.shape)
        stored = np.dtype(img.get_data_dtype())
        zooms = [float(z) for z in img.header.get_zooms()]
        affine = np.asarray(img.affine, dtype=np.float64)
        vox_offset = int(img.dataobj.offset)
    if len(shape) < 3:
        _spatial_axes(shape, where)  # raises the 2-D message
    if math.prod(shape[3:]) != 1:
        raise CvrInputError(
            f"{where}: image has shape {shape} ({math.prod(shape[3:])} volumes); only a single "
            "3-D volume is supported (extract one volume first)"
        )
    _check_voxels(shape, where)
    _check_dtype(stored, where)
    _check_nifti_size(path, vox_offset + math.prod(shape) * stored.itemsize, where)
    with _library_errors(path, "NIfTI"):
        raw = np.asanyarray(img.dataobj.get_unscaled())
        slope, inter = float(img.dataobj.slope), float(img.dataobj.inter)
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


def _read_mrc(path: Path) -> _Parsed:
    """MRC/CCP4 (``.mrc``, ``.map``, ``.ccp4``, ``.mrcs``) via mrcfile.

    The array keeps mrcfile's stored order (sections, rows, columns), i.e.
    ``(z, y, x)`` for the standard ``mapc, mapr, maps = 1, 2, 3``.  Spacing per
    array axis is the voxel size of the physical axis it maps to (Angstrom);
    origin is the header ``origin`` or, when that is zero, ``n{z,y,x}start``
    times the spacing.
    """
    mrcfile = _import("mrcfile", "mrcfile", "MRC")
    where = f"{path.name} (MRC)"
    _check_mrc_extended_header(path, where)
    with _library_errors(path, "MRC"):
        with mrcfile.open(str(path), mode="r", header_only=True) as mrc:
            h = mrc.header
            nx, ny, nz = int(h.nx), int(h.ny), int(h.nz)
            dtype = mrcfile.utils.data_dtype_from_header(h)
            vox = mrc.voxel_size
            vsize = {1: float(vox.x), 2: float(vox.y), 3: float(vox.z)}
            axes = (int(h.maps), int(h.mapr), int(h.mapc))
            h_origin = (float(h.origin.z), float(h.origin.y), float(h.origin.x))
            start = (int(h.nzstart), int(h.nystart), int(h.nxstart))
    _check_voxels((nz, ny, nx), where)
    _check_dtype(dtype, where)
    with _library_errors(path, "MRC"), mrcfile.mmap(str(path), mode="r") as mrc:
        data = np.array(mrc.data)  # copy out of the map before it is closed
    if sorted(axes) != [1, 2, 3]:
        axes = (3, 2, 1)
    sp3 = [vsize[a] for a in axes]
    if any(h_origin):
        phys = {3: h_origin[0], 2: h_origin[1], 1: h_origin[2]}
        org3 = [phys[a] for a in axes]
    else:
        org3 = [s * (v if v > 0 else 1.0) for s, v in zip(start, sp3, strict=True)]
    lead = data.ndim - 3
    if lead < 0:
        _spatial_axes(data.shape, where)
    spacing = [1.0] * lead + sp3
    origin = [0.0] * lead + org3
    return _Parsed(data, spacing, origin, {"mrc_axis_map": axes[::-1]})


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


def _read_tiff(path: Path) -> _Parsed:
    """Multi-page TIFF via tifffile (first image series), pages along axis 0."""
    tifffile = _import("tifffile", "tifffile", "TIFF")
    where = f"{path.name} (TIFF)"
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
        spacing = _imagej_spacing(tif, axes)
        _check_tiff_series(series, path.stat().st_size, where)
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
        if not p.is_file():
            raise CvrInputError(f"file not found: {p}")
    out = None
    pix = [math.nan, math.nan]
    for k, p in enumerate(paths):  # one read per slice file (I/O bound)
        _check_tiff_ifd_chain(p, f"{p.name} (TIFF)")
        with _library_errors(p, "TIFF"), tifffile.TiffFile(str(p)) as tif:
            series = tif.series[0]
            shape = tuple(s for s in series.shape if s != 1)
            if len(shape) != 2:
                raise CvrInputError(
                    f"{p.name}: a stack slice must be one 2-D image, got shape "
                    f"{tuple(series.shape)}"
                )
            if out is None:
                _check_dtype(series.dtype, f"{p.name} (TIFF)")
                _check_voxels((len(paths), *shape), f"{p.name} (TIFF stack)")
                out = np.empty((len(paths), *shape), dtype=series.dtype)
                axes = str(series.axes)
                if len(axes) == 2:
                    pix = _imagej_spacing(tif, axes)
            elif shape != out.shape[1:] or np.dtype(series.dtype) != out.dtype:
                raise CvrInputError(
                    f"{p.name}: slice shape {shape} / dtype {np.dtype(series.dtype)} differs from "
                    f"the first slice {paths[0].name} ({out.shape[1:]}, {out.dtype})"
                )
            _check_tiff_series(series, p.stat().st_size, f"{p.name} (TIFF)")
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
                f"directory {path} holds no .tif/.tiff files; a directory is read as a TIFF "
                "stack of 2-D slices"
            )
    else:
        files = [Path(p) for p in glob.glob(os.fspath(path)) if os.path.isfile(p)]
        if not files:
            raise CvrInputError(f"no files match the pattern {path}")
        other = [p.name for p in files if p.suffix.lower() not in _TIFF_SUFFIXES]
        if other:
            raise CvrInputError(
                f"the pattern {path} matches files that are not .tif/.tiff (e.g. {other[0]}); "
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
    ".mrc": _read_mrc,
    ".map": _read_mrc,
    ".ccp4": _read_mrc,
    ".mrcs": _read_mrc,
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
        Missing file, unknown extension, damaged file, wrong dimensionality,
        non-numeric values, NaN/Inf under ``nan_policy="raise"``, a header
        declaring more than :data:`MAX_VOXELS` voxels, a raw size mismatch.
    CvrSettingsError
        Malformed option values.
    CvrDependencyError
        The optional package for this format is not installed.
    """
    _check_nan_policy(nan_policy)
    spacing = _check_spacing(spacing)
    p = Path(os.fspath(path)).expanduser()
    if p.is_dir() or (not p.exists() and _GLOB_CHARS & set(str(p))):
        vol = read_tiff_stack(
            _stack_files(p), spacing=spacing, nan_policy=nan_policy, source=p.name
        )
        return replace(vol, meta=dict(vol.meta, path=str(p.absolute())))
    if not p.is_file():
        raise CvrInputError(f"file not found: {p}")
    ext = _extension(p)
    if ext is None:
        raise CvrInputError(
            f"unknown volume file type {p.name!r}; supported extensions: "
            f"{', '.join(SUPPORTED_EXTENSIONS)} (or a directory / glob pattern of TIFF slices)"
        )
    if ext in _RAW_EXTENSIONS:
        parsed = _read_raw(p, raw_shape, raw_dtype, raw_endian, raw_offset)
    else:
        parsed = _READERS[ext](p)
    return _finish(parsed, p, _FORMAT_NAME[ext], nan_policy, spacing)
