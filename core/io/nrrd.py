"""NRRD reader (``.nrrd`` attached, ``.nhdr`` detached header), including multi-file data.

pynrrd parses the header fields; the header lines (with the ``data file: LIST``
form, which pynrrd does not parse) and the data are read here.  Types, encodings
(raw, ascii, gzip, bzip2) and ``data file`` forms follow the NRRD specification;
per-axis fields are listed fastest axis first and reversed into array order.
Spacing comes from ``spacings`` or else the norms of ``space directions``;
``space origin`` + ``space directions`` give ``origin`` and ``meta["index_to_world"]``.

Bounds
------
The header is at most 16 MiB with lines of at most 64 KiB, at most 16 axes
(the format's own limit), ``sizes`` positive integers checked from their text.
Raw data must hold at least the declared bytes, of which no more are read (one
large raw file is memory-mapped); ascii data is parsed a piece at a time, up to
the last value declared, with words of at most 4096 characters.  gzip/bzip2
data is inflated piece by piece and never past the size the header declares: a
stream that holds more is refused as soon as the first extra byte appears, and
at most 256 MiB of decompressed ``byte skip`` is inflated only to be skipped.
``line skip`` and ``byte skip`` must stay inside the file, and a ``data file``
range is counted (and compared with the sizes, at most 131,072 files) before any
name is built; its printf format holds one integer conversion of width up to 3
digits.

Security
--------
A detached NRRD header may name any readable regular file as its data, as the
format allows (an absolute path or one relative to the header's folder): it is
read with the same checks, and only as far as the header declares.  Each data
file is checked to be an existing regular file before any is read, so
``/dev/zero`` or a FIFO is refused, not read.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .. import volume as volume_mod
from ..errors import CvrInputError
from ..files.guards import BoundedReader, decompressed, regular_input, shown
from .common import (
    _MAX_SKIP_BYTES,
    _check_memory,
    _check_voxels,
    _import,
    _label,
    _library_errors,
    _Parsed,
    _projected_origin,
)
from .text import AsciiSink

_MAX_NRRD_HEADER_BYTES = 16 * 2**20  # a LIST of ~500k data file names still fits
_MAX_NRRD_LINE_BYTES = 2**16
_MAX_NRRD_DIM = 16  # the NRRD format's own limit (NRRD_DIM_MAX)
_MAX_NRRD_FILES = 2**17  # data files one header may name (a volume of 131,072 slices)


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


def _read_ascii(fh: Any, out: np.ndarray, name: str) -> None:
    """Parse whitespace-separated numbers into ``out`` (flat) a piece at a time, stopping
    after the last value declared (:class:`core.io.text.AsciiSink`)."""
    sink = AsciiSink(out, f"cannot read {name} as NRRD")
    while not sink.feed(chunk := fh.read(1 << 20)):
        if not chunk:
            sink.finish()
            return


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
