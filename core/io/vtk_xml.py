"""VTK XML image data reader (``.vti``): one point-data array of a single piece.

The XML is parsed here with the standard library's expat, fed a piece at a time
(no VTK library); a document type declaration or entity is refused, so no entity
can expand.  Read: ``WholeExtent``, ``Origin``, ``Spacing`` and ``Direction`` of
``<ImageData>``, one ``<Piece>`` covering the whole extent, and the point-data
array named by ``<PointData Scalars=...>`` (else the first one), which must have
one component.  Its ``format`` may be ``ascii`` (parsed as it streams in),
``binary`` (base64 inside the element) or ``appended`` (raw or base64
``<AppendedData>`` at the array's ``offset``); with or without
``compressor="vtkZLibDataCompressor"``, ``header_type`` ``UInt32`` or ``UInt64``,
``byte_order`` ``LittleEndian`` or ``BigEndian``.  Axes, spacing and origin map
to array order as for legacy files (:func:`core.io.vtk_legacy.vtk_geometry`):
VTK stores ``x`` fastest, the array is ``(z, y, x)``.

Bounds
------
An XML tag or other piece of markup may not exceed 64 MiB.  The data's header
(byte count, or zlib block count and sizes) must match the extent's values
exactly and fit in the file; zlib blocks are inflated piece by piece, each no
further than its declared size (a block holding more is refused at its first
extra byte).  Base64 is decoded only as far as the header declares.  Data held
in memory is checked against the memory still available first; a large raw
appended array of a native-order byte, 16-bit or float32 type is memory-mapped.
"""

from __future__ import annotations

import binascii
import io
import math
import os
import zlib
from pathlib import Path
from typing import Any, BinaryIO
from xml.parsers import expat

import numpy as np

from .. import volume as volume_mod
from ..errors import CvrInputError
from ..files.guards import BoundedReader, shown
from .common import _check_memory, _check_voxels, _label, _Parsed
from .text import AsciiSink
from .vtk_legacy import vtk_geometry

_PIECE = 1 << 20
_MAX_ZLIB_RATIO = 1100  # deflate cannot inflate more than ~1032 bytes per compressed byte
_MAX_MARKUP = 64 << 20  # bytes fed without one parser event (a tag that never ends)
_WHITESPACE = b" \t\r\n\f\v"
VTK_XML_TYPES = {
    "Int8": "i1",
    "UInt8": "u1",
    "Int16": "i2",
    "UInt16": "u2",
    "Int32": "i4",
    "UInt32": "u4",
    "Int64": "i8",
    "UInt64": "u8",
    "Float32": "f4",
    "Float64": "f8",
}


class _Stop(Exception):
    """Raised by the start handler of ``<AppendedData>``: the XML part ends there."""


class _Base64Reader:
    """Bytes decoded from the base64 text of ``stream`` (whitespace skipped), a quantum at a
    time and only as far as asked: padding may end one encoded run and another follow
    (VTK encodes a compressed array's header and its blocks separately)."""

    def __init__(self, stream: BinaryIO, what: str) -> None:
        self.stream = stream
        self.what = what
        self.text = b""
        self.ended = False

    def _more(self) -> None:
        while len(self.text) < 4 and not self.ended:
            chunk = self.stream.read(1 << 16)
            self.ended = not chunk
            self.text += chunk.translate(None, _WHITESPACE)

    def read(self, n: int) -> bytes:
        out = bytearray()
        while len(out) < n:
            self._more()
            if len(self.text) < 4:
                break
            quanta = min(len(self.text) // 4, max(1, (n - len(out) + 2) // 3))
            run = self.text[: 4 * quanta]
            pad = run.find(b"=")
            if pad >= 0:
                run = run[: (pad // 4 + 1) * 4]
            try:
                out += binascii.a2b_base64(run, strict_mode=True)
            except binascii.Error as exc:
                raise CvrInputError(f"{self.what}: the base64 data is corrupt ({exc})") from None
            self.text = self.text[len(run) :]
        if len(out) > n:  # the last quantum held more than asked: keep it for the next read
            self.text = binascii.b2a_base64(bytes(out[n:]), newline=False) + self.text
            del out[n:]
        return bytes(out)

    def readinto(self, buf: Any) -> int:
        view = memoryview(buf).cast("B")
        data = self.read(len(view))
        view[: len(data)] = data
        return len(data)


class _Document:
    """What the expat handlers collect: the elements' attributes and the chosen array."""

    def __init__(self, where: str) -> None:
        self.where = where
        self.stack: list[str] = []
        self.attrs: dict[str, dict[str, str]] = {}
        self.pieces = 0
        self.point_arrays: list[dict[str, str]] = []
        self.cell_arrays = 0
        self.target: dict[str, str] | None = None
        self.sink: AsciiSink | None = None
        self.text: bytearray | None = None
        self.appended_at: int | None = None
        self.active = 0  # depth of the chosen DataArray while its text streams in, else 0
        self.on_array = None  # callable(attrs): sets up the sink or the text buffer

    def start(self, name: str, attrs: dict[str, str]) -> None:
        parent = self.stack[-1] if self.stack else ""
        self.stack.append(name)
        if name in ("VTKFile", "ImageData", "PointData", "AppendedData") and name not in self.attrs:
            self.attrs[name] = attrs
        if name == "Piece":
            self.pieces += 1
            self.attrs.setdefault("Piece", attrs)
        elif name == "DataArray" and parent == "CellData":
            self.cell_arrays += 1
        elif name == "DataArray" and parent == "PointData":
            self.point_arrays.append(attrs)
            wanted = self.attrs["PointData"].get("Scalars")
            if self.target is None and (wanted is None or attrs.get("Name") == wanted):
                self.target = attrs
                self.active = len(self.stack)
                if self.on_array is not None:
                    self.on_array(attrs)
        if name == "AppendedData":
            raise _Stop

    def end(self, name: str) -> None:
        if self.active and len(self.stack) == self.active:
            self.active = 0
            if self.sink is not None:
                self.sink.finish()
        self.stack.pop()

    def chars(self, data: str) -> None:
        if not self.active or len(self.stack) != self.active:
            return
        if self.sink is not None:
            self.sink.feed(data.encode("ascii", "replace"))
        elif self.text is not None:
            self.text += data.encode("ascii", "replace").translate(None, _WHITESPACE)


def _refuse_dtd(*_args: Any) -> None:
    raise CvrInputError("a document type declaration or entity is not accepted")


def _parse_xml(path: Path, doc: _Document) -> None:
    """Feed the file to expat a piece at a time until ``</VTKFile>`` or ``<AppendedData>``."""
    parser = expat.ParserCreate()
    parser.buffer_text = True
    parser.buffer_size = _PIECE
    events = [0]

    def count(fn):
        def wrapped(*args):
            events[0] += 1
            return fn(*args)

        return wrapped

    def start(name: str, attrs: dict[str, str]) -> None:
        events[0] += 1
        if name == "AppendedData":
            doc.appended_at = parser.CurrentByteIndex
        doc.start(name, attrs)

    parser.StartElementHandler = start
    parser.EndElementHandler = count(doc.end)
    parser.CharacterDataHandler = count(doc.chars)
    parser.StartDoctypeDeclHandler = _refuse_dtd
    parser.EntityDeclHandler = _refuse_dtd
    fed_since = 0
    with open(path, "rb") as fh:
        while True:
            chunk = fh.read(_PIECE)
            seen = events[0]
            try:
                parser.Parse(chunk, not chunk)
            except _Stop:
                return
            except expat.ExpatError as exc:
                raise CvrInputError(
                    f"{doc.where}: not well-formed XML ({expat.errors.messages.get(exc.code, exc)} "
                    f"at line {exc.lineno})"
                ) from None
            except CvrInputError as exc:
                text = str(exc)
                raise CvrInputError(
                    text if text.startswith(doc.where) else f"{doc.where}: {text}"
                ) from None
            fed_since = 0 if events[0] > seen else fed_since + len(chunk)
            if fed_since > _MAX_MARKUP:
                raise CvrInputError(
                    f"{doc.where}: an XML tag or other markup is longer than {_MAX_MARKUP:,} bytes"
                )
            if not chunk:
                return


def _ints(text: str | None, count: int, name: str, where: str) -> list[int]:
    try:
        values = [int(t) for t in (text or "").split()]
    except ValueError:
        values = []
    if len(values) != count or any(abs(v) > 2**62 for v in values):
        raise CvrInputError(
            f"{where}: {name} must be {count} integers, got {shown(str(text))[:80]!r}"
        )
    return values


def _floats(text: str | None, count: int, default: list[float], name: str, where: str) -> list:
    if text is None:
        return default
    try:
        values = [float(t) for t in text.split()]
    except ValueError:
        values = []
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise CvrInputError(
            f"{where}: {name} must be {count} finite numbers, got {shown(text)[:80]!r}"
        )
    return values


class _Layout:
    """The array's storage: dtype, header integer type, compression, shape and geometry."""

    def __init__(self, doc: _Document) -> None:
        where = doc.where
        top = doc.attrs.get("VTKFile", {})
        if top.get("type") != "ImageData" or "ImageData" not in doc.attrs:
            raise CvrInputError(
                f"{where}: VTKFile type {shown(str(top.get('type')))[:40]!r} is not ImageData; "
                "only image data is read as a volume"
            )
        order = {"LittleEndian": "<", "BigEndian": ">"}.get(top.get("byte_order", "LittleEndian"))
        header = {"UInt32": "u4", "UInt64": "u8"}.get(top.get("header_type", "UInt32"))
        if order is None or header is None:
            raise CvrInputError(
                f"{where}: byte_order {top.get('byte_order')!r} / header_type "
                f"{top.get('header_type')!r} not supported (LittleEndian or BigEndian; UInt32 or "
                "UInt64)"
            )
        self.compressed = _compressor(top.get("compressor"), where)
        self.order = order
        self.header = np.dtype(order + header)
        image = doc.attrs["ImageData"]
        ext = _ints(image.get("WholeExtent"), 6, "WholeExtent", where)
        self.start_f = (ext[0], ext[2], ext[4])
        self.dims_f = tuple(ext[2 * k + 1] - ext[2 * k] + 1 for k in range(3))
        self.shape = tuple(int(d) for d in self.dims_f[::-1])
        _check_voxels(self.shape, where)
        self.n = math.prod(self.shape)
        self.origin_f = _floats(image.get("Origin"), 3, [0.0] * 3, "Origin", where)
        self.spacing_f = _floats(image.get("Spacing"), 3, [1.0] * 3, "Spacing", where)
        d = _floats(image.get("Direction"), 9, [1, 0, 0, 0, 1, 0, 0, 0, 1], "Direction", where)
        self.direction = np.asarray(d, dtype=np.float64).reshape(3, 3)
        if doc.pieces != 1 or _ints(doc.attrs["Piece"].get("Extent"), 6, "Extent", where) != ext:
            raise CvrInputError(
                f"{where}: the image has {doc.pieces} pieces; only one piece covering the "
                "WholeExtent is read"
            )

    def array_dtype(self, attrs: dict[str, str], where: str) -> np.dtype:
        kind = VTK_XML_TYPES.get(attrs.get("type", ""))
        if kind is None:
            raise CvrInputError(
                f"{where}: DataArray type {shown(str(attrs.get('type')))[:40]!r} is not supported "
                f"({', '.join(VTK_XML_TYPES)} are)"
            )
        comps = attrs.get("NumberOfComponents", "1")
        if comps.strip() != "1":
            raise CvrInputError(
                f"{where}: DataArray {shown(attrs.get('Name', ''))[:40]!r} has "
                f"{shown(comps)[:20]} components; only one-component scalars form a volume"
            )
        return np.dtype(self.order + kind)


def _compressor(name: str | None, where: str) -> bool:
    if not name:
        return False
    if name == "vtkZLibDataCompressor":
        return True
    raise CvrInputError(
        f"{where}: compressor {shown(name)[:60]!r} is not supported (vtkZLibDataCompressor "
        "and uncompressed data are)"
    )


def _header_ints(src: Any, dtype: np.dtype, count: int, what: str) -> list[int]:
    raw = BoundedReader(src, what, None)
    buf = np.empty(count, dtype=dtype)
    raw.fill(buf)
    return [int(v) for v in buf]


def _zlib_header(src: Any, lay: _Layout, nbytes: int, room: int, what: str) -> tuple:
    """The zlib header (block count, block size, last block size, compressed sizes),
    checked against the extent's ``nbytes`` and the ``room`` left in the file."""
    nblocks, block, last = _header_ints(src, lay.header, 3, what)
    if block < 1 or nblocks < 1 or nblocks * lay.header.itemsize > room:
        raise CvrInputError(f"{what}: zlib header declares {nblocks:,} blocks of {block:,} bytes")
    sizes = [block] * (nblocks - 1) + [last or block]
    if sum(sizes) != nbytes or last > block:
        raise CvrInputError(
            f"{what}: zlib header declares {sum(sizes):,} bytes but the extent needs {nbytes:,}"
        )
    csizes = _header_ints(src, lay.header, nblocks, what)
    if sum(csizes) > room or nbytes > _MAX_ZLIB_RATIO * sum(csizes):
        raise CvrInputError(
            f"{what}: zlib header declares {sum(csizes):,} compressed bytes for {nbytes:,}, "
            f"which do not fit in the {room:,} bytes of the file or cannot inflate that far; "
            "the file is truncated or its header is corrupt"
        )
    return sizes, csizes


def _inflate_blocks(src: Any, sizes: list, csizes: list, out: np.ndarray, what: str) -> None:
    """Inflate each zlib block into ``out``'s bytes, none past its declared size."""
    view, at = memoryview(out.reshape(-1)).cast("B"), 0
    reader = BoundedReader(src, what, None)
    for size, csize in zip(sizes, csizes, strict=True):
        _inflate_one(reader, csize, view[at : at + size], what)
        at += size


def _inflate_one(reader: BoundedReader, csize: int, dest: memoryview, what: str) -> None:
    z = zlib.decompressobj()
    got, left = 0, csize
    try:
        while left > 0 or z.unconsumed_tail:
            if not z.unconsumed_tail:
                piece = reader.read(min(left, _PIECE))
                if not piece:
                    raise CvrInputError(f"{what}: the compressed data is truncated")
                left -= len(piece)
            else:
                piece = z.unconsumed_tail
            part = z.decompress(piece, len(dest) - got + 1)
            if got + len(part) > len(dest):
                raise CvrInputError(
                    f"{what}: a zlib block inflates past its declared {len(dest):,} bytes; the "
                    "file is corrupt (or a decompression bomb)"
                )
            dest[got : got + len(part)] = part
            got += len(part)
    except zlib.error as exc:
        raise CvrInputError(f"{what}: the zlib data is corrupt ({exc})") from None
    if got == len(dest) and z.decompress(b"", 1):
        raise CvrInputError(
            f"{what}: a zlib block inflates past its declared {len(dest):,} bytes; the "
            "file is corrupt (or a decompression bomb)"
        )
    if got != len(dest):
        raise CvrInputError(
            f"{what}: a zlib block holds {got:,} of its declared {len(dest):,} bytes; the file "
            "is truncated or corrupt"
        )


def _read_payload(src: Any, lay: _Layout, dtype: np.dtype, room: int, what: str) -> np.ndarray:
    """The array from a binary source (header + data), checked against the extent."""
    nbytes = lay.n * dtype.itemsize
    if lay.compressed:
        sizes, csizes = _zlib_header(src, lay, nbytes, room, what)
        _check_memory(nbytes, lay.n, what)
        out = np.empty(lay.shape, dtype=dtype)
        _inflate_blocks(src, sizes, csizes, out, what)
        return out
    (declared,) = _header_ints(src, lay.header, 1, what)
    if declared != nbytes:
        raise CvrInputError(
            f"{what}: the data header declares {declared:,} bytes but the extent "
            f"{lay.dims_f} of {dtype.name} needs {nbytes:,}"
        )
    if nbytes > room:
        raise CvrInputError(
            f"{what}: the data needs {nbytes:,} bytes but the file holds at most {room:,}; the "
            "file is truncated or its header is corrupt"
        )
    _check_memory(nbytes, lay.n, what)
    out = np.empty(lay.shape, dtype=dtype)
    BoundedReader(src, what, nbytes).fill(out)
    return out


def _appended_start(path: Path, doc: _Document) -> tuple[str, int]:
    """The encoding of ``<AppendedData>`` and the byte where its data starts (after the
    ``_`` that follows the tag)."""
    where, at = doc.where, doc.appended_at or 0
    encoding = doc.attrs["AppendedData"].get("encoding", "raw")
    if encoding not in ("raw", "base64"):
        raise CvrInputError(
            f"{where}: <AppendedData> encoding {shown(encoding)[:20]!r} is not raw or base64"
        )
    with open(path, "rb") as fh:
        fh.seek(at)
        head = fh.read(1 << 16)
    close = head.find(b">")
    rest = head[close + 1 :].lstrip(_WHITESPACE) if close >= 0 else b""
    if not rest.startswith(b"_"):
        raise CvrInputError(f"{where}: <AppendedData> is not followed by '_' and its data")
    return encoding, at + len(head) - len(rest) + 1


def _read_appended(path: Path, doc: _Document, lay: _Layout, dtype: np.dtype) -> np.ndarray:
    where = doc.where
    if doc.appended_at is None:
        raise CvrInputError(f"{where}: the array is appended but the file has no <AppendedData>")
    encoding, start = _appended_start(path, doc)
    (offset,) = _ints(doc.target.get("offset"), 1, "DataArray offset", where)
    size = os.stat(path).st_size
    if not 0 <= offset < size - start:
        raise CvrInputError(f"{where}: DataArray offset {offset:,} is outside the file")
    room = size - start - offset
    at = start + offset + lay.header.itemsize
    native = dtype.isnative or dtype.itemsize == 1
    if (
        encoding == "raw"
        and not lay.compressed
        and native
        and dtype.newbyteorder("=").name in volume_mod.MAPPED_DTYPES
        and lay.n >= volume_mod.MAP_MIN_VOXELS
        and at + lay.n * dtype.itemsize <= size
    ):
        return np.memmap(path, dtype=dtype, mode="r", offset=at, shape=lay.shape)
    with open(path, "rb") as fh:
        fh.seek(start + offset)
        if encoding == "base64":
            return _read_payload(_Base64Reader(fh, where), lay, dtype, room * 3 // 4, where)
        return _read_payload(fh, lay, dtype, room, where)


def _read_vti(path: Path) -> _Parsed:
    """VTK XML ``.vti`` image data: one single-component point-data array as ``(z, y, x)``
    voxels, with spacing and origin in array order (see the module docstring)."""
    where = f"{_label(path)} (VTK XML)"
    doc = _Document(where)
    state: dict[str, Any] = {}

    def on_array(attrs: dict[str, str]) -> None:
        lay = state["layout"] = _Layout(doc)
        dtype = state["dtype"] = lay.array_dtype(attrs, where)
        fmt = attrs.get("format", "ascii")
        if fmt == "ascii":
            if lay.n > (os.stat(path).st_size + 1) // 2:
                raise CvrInputError(
                    f"{where}: {lay.n:,} text values cannot fit in the file; it is truncated or "
                    "its header is corrupt"
                )
            _check_memory(lay.n * dtype.itemsize, lay.n, where)
            state["data"] = np.empty(lay.shape, dtype=dtype.newbyteorder("="))
            doc.sink = AsciiSink(state["data"], where, strict_end=True)
        elif fmt == "binary":
            _check_memory(os.stat(path).st_size + lay.n * dtype.itemsize, lay.n, where)
            doc.text = bytearray()
        elif fmt != "appended":
            raise CvrInputError(f"{where}: DataArray format {shown(fmt)[:20]!r} is not supported")

    doc.on_array = on_array
    _parse_xml(path, doc)
    if doc.target is None:
        what = "only cell data" if doc.cell_arrays else "no point-data array"
        raise CvrInputError(f"{where}: the image holds {what}; a volume needs point data")
    if doc.pieces != 1:
        raise CvrInputError(
            f"{where}: the image has {doc.pieces} pieces; only one piece covering the "
            "WholeExtent is read"
        )
    lay, dtype = state["layout"], state["dtype"]
    fmt = doc.target.get("format", "ascii")
    if fmt == "ascii":
        data = state["data"]
    elif fmt == "binary":
        text = bytes(doc.text or b"")
        src = _Base64Reader(io.BytesIO(text), where)
        data = _read_payload(src, lay, dtype, len(text) * 3 // 4, where)
    else:
        data = _read_appended(path, doc, lay, dtype)
    spacing, origin, directions, world_origin = vtk_geometry(
        lay.spacing_f, lay.origin_f, lay.direction, lay.start_f
    )
    meta = {"vtk_encoding": fmt, "vtk_array": doc.target.get("Name", "")}
    return _Parsed(data, spacing, origin, meta, directions, world_origin)
