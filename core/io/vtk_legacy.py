"""Legacy VTK reader (``.vtk``): ``DATASET STRUCTURED_POINTS`` with one scalar array.

The header is parsed here (no VTK library): ``DIMENSIONS``, ``SPACING`` (or the
older ``ASPECT_RATIO``), ``ORIGIN``, then ``POINT_DATA n`` and ``SCALARS name
type [1]`` with its ``LOOKUP_TABLE`` line; the values follow, big-endian binary
(``BINARY``) or whitespace-separated text (``ASCII``).  What comes after the
declared values (``METADATA``, a lookup table, further arrays) is not read.
Types: ``unsigned_char``, ``char``, ``signed_char``, ``short``, ``unsigned_short``,
``int``, ``unsigned_int``, ``vtktypeint64``, ``vtktypeuint64``, ``float``,
``double``.  Multi-component scalars, ``VECTORS`` and other attributes, cell data
and ``FIELD`` data are refused by name.

Axes and geometry
-----------------
VTK stores ``x`` fastest, so the array is ``(z, y, x)`` and ``spacing``/``origin``
are reversed into that order, exactly as :mod:`core.io.nrrd` reads an
axis-aligned NRRD: array axis ``k`` steps by ``spacing`` along the file's own
axis, ``origin[k]`` is voxel ``(0, 0, 0)``'s coordinate along that axis, and
``meta["index_to_world"]`` maps the array index to VTK's world coordinates.  A
negative spacing becomes a positive one along the reversed axis (as NRRD's
``space directions`` do); a zero one defaults to 1.0.

Bounds
------
The header is at most 1 MiB with lines of at most 64 KiB; ``DIMENSIONS`` are
positive integers of at most :data:`~core.io.common.MAX_VOXELS` voxels, and
``POINT_DATA`` must equal their product.  Binary data must fit in the file
(the declared bytes, no more, are read); text data must have room for the
declared values in the file and is parsed a piece at a time, words of at most
4096 characters.  Data held in memory is checked against the memory still
available first.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from .. import volume as volume_mod
from ..errors import CvrInputError
from ..files.guards import BoundedReader, shown
from .common import _check_memory, _check_voxels, _label, _Parsed, _projected_origin
from .text import AsciiSink

_MAX_HEADER_BYTES = 2**20
_MAX_LINE_BYTES = 2**16
_PIECE = 1 << 20

# VTK's legacy type names -> NumPy kinds (binary data is big-endian)
VTK_LEGACY_TYPES = {
    "unsigned_char": "u1",
    "char": "i1",
    "signed_char": "i1",
    "short": "i2",
    "unsigned_short": "u2",
    "int": "i4",
    "unsigned_int": "u4",
    "vtktypeint64": "i8",
    "vtktypeuint64": "u8",
    "float": "f4",
    "double": "f8",
}
_REFUSED_ATTRIBUTES = {
    "vectors": "3-component VECTORS",
    "normals": "3-component NORMALS",
    "tensors": "9-component TENSORS",
    "texture_coordinates": "TEXTURE_COORDINATES",
    "field": "FIELD arrays",
    "global_ids": "GLOBAL_IDS",
    "pedigree_ids": "PEDIGREE_IDS",
}


def vtk_geometry(
    spacing_f: tuple[float, float, float],
    origin_f: tuple[float, float, float],
    direction: np.ndarray | None = None,
    start_f: tuple[int, int, int] = (0, 0, 0),
) -> tuple[list[float], list[float], np.ndarray, np.ndarray]:
    """Spacing, origin, directions and world origin in array order for VTK image data.

    Parameters
    ----------
    spacing_f, origin_f : 3 floats each
        VTK's ``Spacing`` and ``Origin`` in file order ``(x, y, z)``, world units.
    direction : (3, 3) array, optional
        VTK's ``Direction`` matrix (its column ``j`` is file axis ``j``'s world
        direction); identity when None.
    start_f : 3 ints
        The first index of the extent along ``x, y, z`` (VTK's ``WholeExtent``
        minima): array voxel ``(0, 0, 0)`` is file index ``start_f``.

    Returns
    -------
    spacing, origin : lists of 3 floats, array order ``(z, y, x)``
        ``spacing[k]`` is the world step of array axis ``k`` (its norm, in the
        file's unit); ``origin[k]`` the world position of voxel ``(0, 0, 0)``
        projected on that axis' direction, as :mod:`core.io.nrrd` computes it.
    directions : (3, 3) array
        Row ``k`` is the world step of array axis ``k``.
    world_origin : (3,) array
        World position of voxel ``(0, 0, 0)``.
    """
    d = np.eye(3) if direction is None else np.asarray(direction, dtype=np.float64)
    steps_f = d * np.asarray(spacing_f, dtype=np.float64)  # column j: world step of axis j
    world_origin = np.asarray(origin_f, dtype=np.float64) + steps_f @ np.asarray(
        start_f, dtype=np.float64
    )
    directions = steps_f.T[::-1].copy()  # row k: array axis k = file axis 2 - k
    spacing = np.linalg.norm(directions, axis=1).tolist()
    origin = _projected_origin(directions, world_origin)
    return spacing, origin, directions, world_origin


def _statements(path: Path, where: str) -> Iterator[tuple[list[str], int]]:
    """The (tokens, end offset) of each non-blank line after the title: the file type
    first, then the header statements, until the caller stops at the data."""
    with open(path, "rb") as fh:
        first = fh.readline(_MAX_LINE_BYTES)
        if not first.lower().startswith(b"# vtk datafile"):
            raise CvrInputError(
                f"{_label(path)} is not a legacy VTK file (it does not start with '# vtk DataFile')"
            )
        fh.readline(_MAX_LINE_BYTES)  # title
        while fh.tell() <= _MAX_HEADER_BYTES:
            raw = fh.readline(_MAX_LINE_BYTES)
            if not raw:
                raise CvrInputError(f"{where}: the header ends before the SCALARS data")
            if len(raw) == _MAX_LINE_BYTES and not raw.endswith(b"\n"):
                break
            tokens = raw.decode("ascii", "replace").split()
            if tokens:  # VTK skips blank lines
                yield tokens, fh.tell()
    raise CvrInputError(
        f"{where}: the header is longer than {_MAX_HEADER_BYTES:,} bytes or has an overlong "
        "line before the SCALARS data"
    )


def _numbers(tokens: list[str], count: int, kind: type, where: str) -> list:
    name = tokens[0].upper()
    if len(tokens) != count + 1:
        raise CvrInputError(f"{where}: {name} needs {count} values, got {len(tokens) - 1}")
    try:
        values = [kind(t) for t in tokens[1:]]
    except ValueError:
        raise CvrInputError(
            f"{where}: {name} values {shown(' '.join(tokens[1:])[:80])!r} are not numbers"
        ) from None
    if kind is float and not all(math.isfinite(v) for v in values):
        raise CvrInputError(f"{where}: {name} values must be finite")
    return values


def _count(text: str, name: str, where: str) -> int:
    if not re.fullmatch(r"\d{1,40}", text):
        raise CvrInputError(f"{where}: {name} {shown(text[:40])!r} is not a positive integer")
    return int(text)


def _scalars(tokens: list[str], where: str) -> np.dtype:
    """The big-endian dtype of a ``SCALARS name type [numComp]`` line (one component)."""
    if len(tokens) < 3:
        raise CvrInputError(f"{where}: SCALARS needs a name and a type")
    kind = VTK_LEGACY_TYPES.get(tokens[2].lower())
    if kind is None:
        raise CvrInputError(
            f"{where}: SCALARS type {shown(tokens[2][:40])!r} is not supported "
            f"({', '.join(VTK_LEGACY_TYPES)} are)"
        )
    comps = _count(tokens[3], "SCALARS numComp", where) if len(tokens) > 3 else 1
    if comps != 1:
        raise CvrInputError(
            f"{where}: SCALARS has {comps} components; only one-component scalars form a volume"
        )
    return np.dtype(">" + kind)


def _color_scalars(tokens: list[str], where: str) -> np.dtype:
    """``COLOR_SCALARS name nValues``: VTK's unsigned-char scalars (one value per point)."""
    comps = _count(tokens[2] if len(tokens) > 2 else "", "COLOR_SCALARS nValues", where)
    if comps != 1:
        raise CvrInputError(
            f"{where}: COLOR_SCALARS has {comps} components; only one-component scalars form "
            "a volume"
        )
    return np.dtype("u1")


def _parse_header(path: Path, where: str) -> dict[str, Any]:
    """The header's fields: binary flag, dims, spacing, origin, dtype and the data offset."""
    statements = _statements(path, where)
    kind = " ".join(next(statements)[0]).upper()
    if kind not in ("ASCII", "BINARY"):
        raise CvrInputError(
            f"{where}: the line after the title must be ASCII or BINARY, got {shown(kind[:20])!r}"
        )
    h: dict[str, Any] = {"binary": kind == "BINARY", "spacing": (1.0, 1.0, 1.0)}
    h["origin"] = (0.0, 0.0, 0.0)
    for tokens, end in statements:
        key = tokens[0].lower()
        if key == "dataset":
            if len(tokens) != 2 or tokens[1].upper() != "STRUCTURED_POINTS":
                raise CvrInputError(
                    f"{where}: DATASET {shown(' '.join(tokens[1:])[:40])} is not image data; "
                    "only DATASET STRUCTURED_POINTS is read as a volume"
                )
            h["dataset"] = True
        elif key == "dimensions":
            _numbers(tokens, 3, int, where)
            h["dims"] = tuple(_count(t, "DIMENSIONS", where) for t in tokens[1:])
            _check_voxels(h["dims"][::-1], where)
        elif key in ("spacing", "aspect_ratio"):
            h["spacing"] = tuple(_numbers(tokens, 3, float, where))
        elif key == "origin":
            h["origin"] = tuple(_numbers(tokens, 3, float, where))
        elif key == "point_data":
            h["points"] = _count(tokens[1] if len(tokens) > 1 else "", "POINT_DATA", where)
        elif key == "scalars" and "points" in h:
            h["dtype"] = _scalars(tokens, where)
        elif key == "lookup_table" and "dtype" in h:
            h["offset"] = end
            break
        elif key == "color_scalars" and "points" in h:
            h["dtype"], h["offset"], h["color"] = _color_scalars(tokens, where), end, True
            break
        else:
            raise CvrInputError(_unexpected(tokens, h, where))
    for field, name in (("dataset", "DATASET"), ("dims", "DIMENSIONS")):
        if field not in h:
            raise CvrInputError(f"{where}: the header has no {name} line")
    return h


def _unexpected(tokens: list[str], h: dict, where: str) -> str:
    key = tokens[0].lower()
    if key == "cell_data":
        return f"{where}: the file holds CELL_DATA; only POINT_DATA scalars are read as a volume"
    if key in _REFUSED_ATTRIBUTES:
        return (
            f"{where}: the point data holds {_REFUSED_ATTRIBUTES[key]} before any SCALARS; only "
            "one-component SCALARS are read as a volume"
        )
    if key == "lookup_table":
        return f"{where}: LOOKUP_TABLE comes before a SCALARS line"
    if key == "scalars":
        return f"{where}: SCALARS comes before POINT_DATA"
    return f"{where}: unexpected header line {shown(' '.join(tokens)[:60])!r}"


def _read_values(path: Path, h: dict, shape: tuple[int, ...], where: str) -> np.ndarray:
    """The declared values from the data offset: binary (bounded to the declared bytes, a
    large byte-typed volume memory-mapped) or text (a piece at a time)."""
    dtype, n, pos = h["dtype"], math.prod(shape), h["offset"]
    size = os.stat(path).st_size
    if h["binary"]:
        nbytes = n * dtype.itemsize
        if pos + nbytes > size:
            raise CvrInputError(
                f"{where}: the header declares {nbytes:,} bytes of data from byte {pos:,} but "
                f"the file has only {size:,}; the file is truncated or its header is corrupt"
            )
        if dtype.itemsize == 1 and n >= volume_mod.MAP_MIN_VOXELS:
            return np.memmap(path, dtype=dtype, mode="r", offset=pos, shape=shape)
        _check_memory(nbytes, n, where)
        out = np.empty(shape, dtype=dtype)
        with open(path, "rb") as fh:
            fh.seek(pos)
            BoundedReader(fh, where, nbytes).fill(out)
        return out
    if n > (size - pos + 1) // 2:
        raise CvrInputError(
            f"{where}: {n:,} text values cannot fit in the {max(size - pos, 0):,} bytes after "
            "the header; the file is truncated or its header is corrupt"
        )
    _check_memory(n * 8, n, where)
    color = h.get("color", False)
    out = np.empty(shape, dtype=np.float64 if color else dtype.newbyteorder("="))
    sink = AsciiSink(out, where)
    with open(path, "rb") as fh:
        fh.seek(pos)
        while True:
            chunk = fh.read(_PIECE)
            if not chunk:
                sink.finish()
            if sink.feed(chunk):
                break
    return _color_bytes(out, where) if color else out


def _color_bytes(values: np.ndarray, where: str) -> np.ndarray:
    """ASCII COLOR_SCALARS (0..1) as the bytes VTK reads them as: ``value * 255`` rounded."""
    if values.size and not (values.min() >= 0.0 and values.max() <= 1.0):
        raise CvrInputError(f"{where}: COLOR_SCALARS text values must lie in 0..1")
    return np.floor(values * 255.0 + 0.5).astype(np.uint8)


def _read_vtk_legacy(path: Path) -> _Parsed:
    """Legacy ``.vtk`` STRUCTURED_POINTS: one scalar array as ``(z, y, x)`` voxels, with
    spacing and origin reversed into array order (see the module docstring)."""
    where = f"{_label(path)} (VTK)"
    h = _parse_header(path, where)
    dims_f = h["dims"]
    shape = tuple(int(d) for d in dims_f[::-1])
    _check_voxels(shape, where)
    if "points" not in h or "offset" not in h:
        raise CvrInputError(f"{where}: the file holds no POINT_DATA SCALARS")
    if h["points"] != math.prod(shape):
        raise CvrInputError(
            f"{where}: POINT_DATA {h['points']:,} does not match DIMENSIONS {dims_f} = "
            f"{math.prod(shape):,} points"
        )
    data = _read_values(path, h, shape, where)
    spacing, origin, directions, world_origin = vtk_geometry(h["spacing"], h["origin"])
    meta = {"vtk_encoding": "binary" if h["binary"] else "ascii"}
    return _Parsed(data, spacing, origin, meta, directions, world_origin)
