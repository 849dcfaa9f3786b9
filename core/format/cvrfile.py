"""The ``.cvr`` file: a versioned, indexed, checksummed container for a CompressedVolume.

Layout (all integers little-endian)::

    offset  size  field
    0       8     magic  b"\\x89CVR\\r\\n\\x1a\\n"
    8       2     version major (2; 1 for the DHT codec) -- a reader refuses other majors
    10      2     version minor (0)        -- newer minors stay readable
    12      4     H = header length        (<= 1 MiB)
    16      4     T = Huffman table length (<= 64 KiB)
    20      8     I = index length
    28      8     P = payload length
    36      4     CRC32 of bytes 0..35
    40      H     header: UTF-8 JSON (shape, dtype, spacing, origin, value range,
                  settings n/Z/c/PSNR/table/dead zone/zig-zag/transform, grid,
                  step base, DC step, row length, stats, tool version; format 2 adds
                  "coder": "rle-huffman" and "dc_prediction": "lorenzo")
            4     CRC32 of the header
            T     Huffman tables (see below)
            4     CRC32 of the table
            I     index (see below)
            4     CRC32 of the index
            P     payload (see below)
            4     CRC32 of the payload

Format 1 (``transform`` "dht", the paper's codec; written for ``--transform dht``):

* table: the code length per symbol of the one run-length/Huffman table
  (:mod:`core.codec.huffman`);
* index: ceil(G/8) bytes of "empty" flags (one bit per subcube, C order over the
  grid, MSB first), 1 byte w, then the bit length of each stored subcube's stream in
  w bits each (MSB first), padded to a byte;
* payload: the stored subcubes' streams (each one's m^3 zig-zag codes), concatenated
  bit-wise in subcube order; stream k starts at the sum of the lengths before it.

Format 2 (``transform`` "dct", the orthonormal DCT-II; the default):

* table: u16 length of the AC table, the AC table, then the DC plane's table;
* index: zlib-compressed (inflated size bounded by the grid before inflating): ceil(G/8)
  bytes of "no AC stream" flags, then w and the AC stream lengths as in format 1, then
  a second w and the bit lengths of the DC plane's g0*g1 row streams;
* payload: the AC streams (the m^3 - 1 zig-zag AC codes of each subcube that has a
  nonzero one, run-length + Huffman, in subcube order), then the DC plane's row streams
  (:mod:`core.codec.dc_plane`: 3-D Lorenzo residuals of every subcube's quantized DC,
  one stream per grid row).  A subcube is empty when it has no AC stream and a zero DC.

Random access: one subcube needs the header, tables and index, the DC plane (a few bytes
per row of subcubes; decoded once per volume by a renderer) and its own AC stream.

The file size must be exactly ``40 + H + T + I + P + 16``.  Every length is
checked against that size and against the header (grid, number of stored
subcubes) before anything of the size the header declares is allocated, so a
truncated, corrupt or hostile file is rejected with :class:`CvrFormatError`.
The header is parsed with bounded nesting and integer length
(:func:`core.files.guards.loads_json`) and every field's type and range is checked
(a forged header with valid checksums gets no further).  :func:`verify` checks
every checksum, reading the file in chunks, without decoding anything.
One subcube can be read without reading the others: :func:`read_subcube_spectrum`
reads the header, table and index, then seeks to that subcube's bytes; ``read(path,
map_payload=True)`` reads all but the streams, maps those, and decoding then reads the
bytes of the streams it decodes only.  :func:`write_parts` writes the streams from runs
packed apart (a cluster's slabs), joined at bit boundaries as they come.

Writes are atomic (temporary file in the same folder, fsync, rename): a crash
never leaves a half-written file under the final name, and an existing file is
replaced only by a complete new one.
"""

from __future__ import annotations

import binascii
import io
import itertools
import json
import math
import os
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np

from ..codec import CompressedVolume, EncodeSettings, quantize, rows_to_spectra
from ..codec.bitstream import concat_bits
from ..codec.dc_plane import decode_plane
from ..codec.entropy import EncodedRows, decode_rows
from ..codec.huffman import HuffmanTable
from ..errors import CvrFormatError, CvrInputError, CvrSettingsError
from ..files.atomic import atomic_write
from ..files.guards import loads_json, regular_input, shown

__all__ = [
    "MAGIC",
    "VERSION",
    "MAX_VOXELS",
    "to_bytes",
    "from_bytes",
    "write",
    "write_parts",
    "read",
    "read_header",
    "read_subcube_spectrum",
    "verify",
]

MAGIC = b"\x89CVR\r\n\x1a\n"
VERSION = (2, 0)
#: Format majors this reader reads: 1 (the DHT codec), 2 (the DCT codec, written by default).
READ_MAJORS = (1, 2)
MAX_VOXELS = 2**34
MAX_HEADER = 1 << 20
MAX_TABLE = 1 << 16
FLOAT32_MAX = float(np.finfo(np.float32).max)
_PRE = struct.Struct("<8sHHIIQQ")  # 36 bytes, then its CRC
PREAMBLE = _PRE.size + 4


def _inflate(raw: bytes, limit: int, what: str) -> bytes:
    """A format-2 section (zlib) inflated to at most ``limit`` bytes; a larger or broken
    stream is refused before more than ``limit + 1`` bytes exist."""
    d = zlib.decompressobj()
    try:
        out = d.decompress(raw, limit + 1)
    except zlib.error:
        raise CvrFormatError(f".cvr {what} is not a valid zlib stream (file is corrupt)") from None
    if len(out) > limit or d.unconsumed_tail or not d.eof or d.unused_data:
        raise CvrFormatError(f".cvr {what} does not inflate to at most {limit} bytes (corrupt)")
    return out


def _crc(b: bytes | memoryview) -> int:
    return binascii.crc32(b) & 0xFFFFFFFF


def _pack_lengths(bit_lengths: np.ndarray) -> bytes:
    """1 byte ``w``, then each stream's bit length in ``w`` bits (MSB first), byte-padded."""
    bl = np.asarray(bit_lengths, dtype=np.uint64)
    w = int(bl.max()).bit_length() if bl.size else 0
    w = max(w, 1)
    if bl.size:
        bits = ((bl[:, None] >> np.arange(w - 1, -1, -1, dtype=np.uint64)) & 1).astype(np.uint8)
        packed = np.packbits(bits.ravel())
    else:
        packed = np.zeros(0, dtype=np.uint8)
    return bytes([w]) + packed.tobytes()


def _pack_index(empty: np.ndarray, bit_lengths: np.ndarray) -> bytes:
    flags = np.packbits(empty.astype(np.uint8))
    return flags.tobytes() + _pack_lengths(bit_lengths)


def _unpack_lengths(b: bytes, count: int, what: str) -> tuple[np.ndarray, int]:
    """The ``count`` stream lengths of :func:`_pack_lengths` at the start of ``b``, and the
    bytes they took."""
    if len(b) < 1:
        raise CvrFormatError(f"index: {what} stream lengths are missing")
    w = b[0]
    if not 1 <= w <= 63:
        raise CvrFormatError(f"index: invalid stream-length width {w}")
    size = 1 + (count * w + 7) // 8
    if len(b) < size:
        raise CvrFormatError(f"index section is too short for the {what} stream lengths")
    bits = np.unpackbits(np.frombuffer(b, dtype=np.uint8, count=size - 1, offset=1))
    bits = bits[: count * w].reshape(count, w).astype(np.uint64)
    lengths = (bits << np.arange(w - 1, -1, -1, dtype=np.uint64)).sum(axis=1, dtype=np.uint64)
    return lengths, size


def _unpack_index(
    b: bytes, n_blocks: int, n_stored: int, n_dc_rows: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Flags (True: no stream), the streams' bit lengths and, for format 2
    (``n_dc_rows`` > 0), the DC plane rows' bit lengths."""
    nf = (n_blocks + 7) // 8
    if len(b) < nf + 1:
        raise CvrFormatError("index section is too short for the subcube grid")
    flags = np.unpackbits(np.frombuffer(b, dtype=np.uint8, count=nf))[:n_blocks].astype(bool)
    lengths, used = _unpack_lengths(b[nf:], n_stored, "subcube")
    dc = None
    if n_dc_rows:
        dc, more = _unpack_lengths(b[nf + used :], n_dc_rows, "DC plane")
        used += more
    if len(b) != nf + used:
        raise CvrFormatError("index section length does not match the number of stored subcubes")
    if int(np.count_nonzero(~flags)) != n_stored:
        raise CvrFormatError("index: empty flags disagree with the number of stored subcubes")
    return flags, lengths, dc


def _sections(cv: CompressedVolume) -> tuple[int, bytes, bytes, bytes]:
    """Format major, table and index sections of ``cv`` (format 1 for the DHT codec, format
    2 for the DCT codec), and the bytes that follow its AC streams in the payload (format
    2: the DC plane's streams)."""
    table = cv.encoded.table.to_bytes()
    if cv.dc_encoded is None:
        return 1, table, _pack_index(cv.empty, cv.encoded.bit_lengths), b""
    dc = cv.dc_encoded
    table = struct.pack("<H", len(table)) + table + dc.table.to_bytes()
    index = _pack_index(~cv.ac_stored, cv.encoded.bit_lengths) + _pack_lengths(dc.bit_lengths)
    tail = np.ascontiguousarray(dc.payload, dtype=np.uint8).tobytes()
    return 2, table, zlib.compress(index, 9), tail


def _joined(parts: Iterable[tuple[np.ndarray, int]]) -> Iterator[bytes]:
    """Packed streams ``(bytes, bit count)`` joined back to back without byte alignment
    (what :func:`core.codec.bitstream.concat_bits` gives for all of them), as the bytes
    become whole: one part in memory at a time; the last byte zero-padded."""
    carry, carry_bits = np.zeros(0, np.uint8), 0
    for payload, bits in parts:
        if carry_bits:  # only the carry's own bits: the next part's are ORed after them
            carry[0] &= np.uint8((0xFF << (8 - carry_bits)) & 0xFF)
        joined, total = concat_bits([(carry, carry_bits), (payload, int(bits))])
        whole = total // 8
        if whole:
            yield joined[:whole].tobytes()
        carry, carry_bits = joined[whole : whole + (total % 8 > 0)].copy(), total % 8
    if carry_bits:
        yield carry.tobytes()


def _write_cvr(f, cv: CompressedVolume, ac_parts: Iterable[tuple[np.ndarray, int]]) -> int:
    """The ``.cvr`` bytes of ``cv`` written to ``f``, its AC (format 1: every) stream's bits
    taken from ``ac_parts`` in order; returns the bytes written."""
    header = json.dumps(cv.header(), allow_nan=False, separators=(",", ":")).encode("utf-8")
    major, table, index, tail = _sections(cv)
    ac_bytes = _bytes_of(cv.encoded.bit_lengths)
    pre = _PRE.pack(MAGIC, major, 0, len(header), len(table), len(index), ac_bytes + len(tail))
    f.write(pre)
    f.write(struct.pack("<I", _crc(pre)))
    for sec in (header, table, index):
        f.write(sec)
        f.write(struct.pack("<I", _crc(sec)))
    crc, written = 0, 0
    for chunk in itertools.chain(_joined(ac_parts), [tail] if tail else []):
        f.write(chunk)
        crc, written = binascii.crc32(chunk, crc), written + len(chunk)
    if written != ac_bytes + len(tail):
        raise CvrInputError(
            f"the payload parts hold {written - len(tail)} bytes of streams, the index "
            f"describes {ac_bytes}"
        )
    f.write(struct.pack("<I", crc & 0xFFFFFFFF))
    return PREAMBLE + len(header) + len(table) + len(index) + written + 16


def to_bytes(cv: CompressedVolume) -> bytes:
    """Serialise a CompressedVolume to the bytes of a ``.cvr`` file."""
    out = io.BytesIO()
    bits = int(np.asarray(cv.encoded.bit_lengths, np.uint64).sum())
    _write_cvr(out, cv, [(np.asarray(cv.encoded.payload, np.uint8), bits)])
    return out.getvalue()


def _parse_preamble(pre: bytes, file_size: int) -> tuple[int, int, int, int, int]:
    if len(pre) < PREAMBLE:
        raise CvrFormatError(
            f"not a .cvr file: only {len(pre)} bytes (a .cvr has at least {PREAMBLE + 16})"
        )
    magic, major, minor, H, T, I, P = _PRE.unpack(pre[: _PRE.size])
    if magic != MAGIC:
        raise CvrFormatError("not a .cvr file (wrong magic bytes)")
    if major not in READ_MAJORS:
        raise CvrFormatError(
            f".cvr format version {major}.{minor} is not supported by this reader "
            f"(versions {', '.join(f'{v}.x' for v in READ_MAJORS)})"
        )
    (crc,) = struct.unpack("<I", pre[_PRE.size : PREAMBLE])
    if crc != _crc(pre[: _PRE.size]):
        raise CvrFormatError(".cvr preamble checksum mismatch (file is corrupt)")
    if H > MAX_HEADER:
        raise CvrFormatError(f".cvr header of {H} bytes exceeds the limit of {MAX_HEADER}")
    if T > MAX_TABLE:
        raise CvrFormatError(f".cvr Huffman table of {T} bytes exceeds the limit of {MAX_TABLE}")
    expected = PREAMBLE + H + T + I + P + 16
    if expected != file_size:
        raise CvrFormatError(
            f".cvr section lengths add up to {expected} bytes but the file has {file_size} "
            "(truncated or corrupt)"
        )
    return H, T, I, P, major


def _section(buf: bytes, pos: int, length: int, name: str) -> tuple[bytes, int]:
    sec = buf[pos : pos + length]
    tail = buf[pos + length : pos + length + 4]
    if len(tail) != 4:  # the file shrank after its size was checked
        raise CvrFormatError(f".cvr {name} is truncated (file is corrupt)")
    (crc,) = struct.unpack("<I", tail)
    if crc != _crc(sec):
        raise CvrFormatError(f".cvr {name} checksum mismatch (file is corrupt)")
    return sec, pos + length + 4


def _brief(v: object) -> str:
    """A header value as a short single line for a message."""
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)  # JSON true/false are not counts


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _field(h: dict, key: str, ok, what: str):
    """``h[key]`` after checking it is present and ``ok``; ``what`` names the expected kind."""
    if key not in h:
        raise CvrFormatError(f".cvr header is malformed: field {key!r} is missing")
    v = h[key]
    if not ok(v):
        raise CvrFormatError(f".cvr header is malformed: {key!r} must be {what}, got {_brief(v)}")
    return v


def _triple_of(ok):
    return lambda v: isinstance(v, list) and len(v) == 3 and all(ok(x) for x in v)


def _optional(ok):
    return lambda v: v is None or ok(v)


_SETTING_KINDS = {
    "block": (_is_int, "an integer"),
    "overlap": (_is_int, "an integer"),
    "pad": (_optional(_is_int), "an integer or null"),
    "bits": (_optional(_is_int), "an integer or null"),
    "psnr": (_optional(_is_number), "a finite number or null"),
    "freq_weight": (_is_number, "a finite number"),
    "deadzone": (_optional(_is_number), "a finite number or null"),
    "zigzag": (lambda v: isinstance(v, str), "a string"),
    "transform": (lambda v: v in ("dct", "dht"), "'dct' or 'dht'"),
}

# Figures of the header's 'stats' that readers display; other entries are left alone.
_STAT_KINDS = {
    "psnr_db": (_optional(_is_number), "a finite number or null"),
    "max_abs_error": (_optional(lambda v: _is_number(v) and v >= 0), "a number >= 0 or null"),
    "rmse": (_optional(lambda v: _is_number(v) and v >= 0), "a number >= 0 or null"),
    "raw_bytes": (_optional(lambda v: _is_int(v) and v >= 0), "an integer >= 0 or null"),
    "payload_bytes": (_optional(lambda v: _is_int(v) and v >= 0), "an integer >= 0 or null"),
    "n_subcubes": (_optional(lambda v: _is_int(v) and v >= 0), "an integer >= 0 or null"),
    "n_empty": (_optional(lambda v: _is_int(v) and v >= 0), "an integer >= 0 or null"),
    "encode_seconds": (_optional(_is_number), "a finite number or null"),
}


def _numeric_dtype(v: object) -> bool:
    if not isinstance(v, str) or len(v) > 32:
        return False
    try:
        dt = np.dtype(v)
    except (TypeError, ValueError):
        return False
    return dt.kind in "biuf" and dt.shape == () and dt.fields is None


def _settings(h: dict) -> EncodeSettings:
    sd = _field(h, "settings", lambda v: isinstance(v, dict), "a JSON object")
    known = {f.name for f in fields(EncodeSettings)}
    if set(sd) - known:
        raise CvrFormatError(f".cvr header has unknown settings {sorted(set(sd) - known)}")
    for key, v in sd.items():
        ok, what = _SETTING_KINDS[key]
        if not ok(v):
            raise CvrFormatError(
                f".cvr header is malformed: setting {key!r} must be {what}, got {_brief(v)}"
            )
    sd = dict(sd)
    sd.setdefault("transform", h.get("transform"))  # format 1 names it at the top only
    if sd["transform"] != h.get("transform"):
        raise CvrFormatError(".cvr header: the settings' transform differs from 'transform'")
    try:
        return EncodeSettings(**sd).resolved()
    except CvrSettingsError as e:
        raise CvrFormatError(f".cvr header is malformed: settings: {e}") from None


def _check_stats(h: dict) -> None:
    st = h.get("stats")
    if st is None:
        return
    if not isinstance(st, dict):
        raise CvrFormatError(".cvr header: 'stats' must be a JSON object")
    for key, (ok, what) in _STAT_KINDS.items():
        if key in st and not ok(st[key]):
            raise CvrFormatError(
                f".cvr header: stats {key!r} must be {what}, got {_brief(st[key])}"
            )


def _header_object(raw: bytes, major: int = 1) -> dict:
    """The header's JSON object (bounded parse; no field checked yet)."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise CvrFormatError(".cvr header is not valid JSON (not UTF-8 text)") from None
    h = loads_json(text, ".cvr header")
    if not isinstance(h, dict):
        raise CvrFormatError(".cvr header is not a JSON object")
    return h


def _check_geometry(h: dict) -> tuple:
    shape = h.get("shape")
    if not _triple_of(lambda x: _is_int(x) and x >= 1)(shape):
        raise CvrFormatError(
            f".cvr header: invalid shape {_brief(shape)} (three positive integers expected)"
        )
    if any(s > MAX_VOXELS for s in shape) or shape[0] * shape[1] * shape[2] > MAX_VOXELS:
        raise CvrFormatError(
            f".cvr header: shape {tuple(shape)} exceeds the limit of {MAX_VOXELS} voxels"
        )
    spacing = _field(
        h, "spacing", _triple_of(lambda x: _is_number(x) and x > 0), "three positive finite numbers"
    )
    origin = _field(h, "origin", _triple_of(_is_number), "three finite numbers")
    grid = _field(h, "grid", _triple_of(_is_int), "three integers")
    return tuple(shape), tuple(grid), tuple(map(float, spacing)), tuple(map(float, origin))


def _parse_header(raw: bytes, major: int = 1) -> dict:
    """The validated header of the raw section (:func:`_validated`)."""
    return _validated(_header_object(raw, major))


def _validated(h: dict) -> dict:
    """A new dict of the header ``h`` with every field's type and range checked, sizes
    cross-checked and values converted (tuples, :class:`EncodeSettings`); ``h`` is unchanged."""
    shape, grid, spacing, origin = _check_geometry(h)
    settings = _settings(h)
    vmin = float(_field(h, "value_min", _is_number, "a finite number"))
    vmax = float(_field(h, "value_max", _is_number, "a finite number"))
    row_length = _field(h, "row_length", _is_int, "an integer")
    n_stored = _field(h, "n_stored", _is_int, "an integer")
    step_base = _field(h, "step_base", _is_int, "an integer")
    dc_step = float(_field(h, "dc_step", _is_number, "a finite number"))
    _field(h, "source_dtype", _numeric_dtype, "a numeric dtype name such as 'float32'")
    _field(h, "transform", lambda v: v in ("dct", "dht"), "'dct' or 'dht'")
    _check_stats(h)
    for key in ("source", "tool"):
        if key in h and not isinstance(h[key], str):
            raise CvrFormatError(f".cvr header: {key!r} must be a string, got {_brief(h[key])}")
    n = settings.block
    if grid != tuple(-(-s // n) for s in shape):
        raise CvrFormatError(f".cvr header: grid {grid} does not match shape {shape} and block {n}")
    m = n + 2 * settings.overlap
    if row_length != (m**3 + 1 if settings.transform == "dht" else m**3 - 1):
        raise CvrFormatError(f".cvr header: row length {row_length} does not match block size")
    n_blocks = grid[0] * grid[1] * grid[2]
    if not 0 <= n_stored <= n_blocks:
        raise CvrFormatError(".cvr header: stored subcube count out of range")
    if not vmax >= vmin:
        raise CvrFormatError(f".cvr header: invalid value range {vmin:g} .. {vmax:g}")
    if not (abs(vmin) <= FLOAT32_MAX and abs(vmax) <= FLOAT32_MAX):
        raise CvrFormatError(f".cvr header: value range {vmin:g} .. {vmax:g} beyond float32")
    if not 0 < dc_step <= FLOAT32_MAX or abs(step_base) > quantize.MAX_STEP_CODE:
        raise CvrFormatError(".cvr header: invalid quantization steps")
    return dict(
        h,
        shape=shape,
        grid=grid,
        settings=settings,
        spacing=spacing,
        origin=origin,
        value_min=vmin,
        value_max=vmax,
        row_length=row_length,
        n_stored=n_stored,
        step_base=step_base,
        dc_step=dc_step,
    )


@dataclass(frozen=True)
class _Meta:
    """Everything before the payload: the validated header, the format major, the AC (or
    format-1 row) table and stream lengths, the flags (True: no stream), for format 2 the
    DC plane's table and row lengths, where the payload starts and its length."""

    h: dict
    major: int
    table: HuffmanTable
    flags: np.ndarray
    lengths: np.ndarray
    dc_table: HuffmanTable | None
    dc_lengths: np.ndarray | None
    pos: int
    P: int

    @property
    def ac_bytes(self) -> int:
        """Bytes of the payload holding the (AC) streams; format 2's DC rows follow them."""
        return _bytes_of(self.lengths)


def _bytes_of(lengths: np.ndarray) -> int:
    total = int(lengths.sum(dtype=np.uint64)) if lengths.size else 0
    return (total + 7) // 8


def _tables(raw: bytes, major: int) -> tuple[HuffmanTable, HuffmanTable | None]:
    if major == 1:
        return HuffmanTable.from_bytes(raw), None
    if len(raw) < 2:
        raise CvrFormatError(".cvr Huffman table section is truncated")
    (n,) = struct.unpack("<H", raw[:2])
    if n > len(raw) - 2:
        raise CvrFormatError(".cvr Huffman table section is shorter than its AC table")
    return HuffmanTable.from_bytes(raw[2 : 2 + n]), HuffmanTable.from_bytes(raw[2 + n :])


def _read_meta(buf: bytes, file_size: int) -> _Meta:
    H, T, I, P, major = _parse_preamble(buf[:PREAMBLE], file_size)
    pos = PREAMBLE
    raw_h, pos = _section(buf, pos, H, "header")
    h = _parse_header(raw_h, major)
    if (major == 2) != (h["settings"].transform == "dct"):
        raise CvrFormatError(
            f".cvr format {major} does not hold the {h['settings'].transform} codec"
        )
    raw_t, pos = _section(buf, pos, T, "Huffman table")
    table, dc_table = _tables(raw_t, major)
    raw_i, pos = _section(buf, pos, I, "index")
    g = h["grid"]
    n_dc = g[0] * g[1] if major == 2 else 0
    if major == 2:
        most = (g[0] * g[1] * g[2] + 7) // 8 + 2 + (63 * (h["n_stored"] + n_dc) + 7) // 8 + 1
        raw_i = _inflate(raw_i, most, "index")
    flags, lengths, dc_lengths = _unpack_index(raw_i, g[0] * g[1] * g[2], h["n_stored"], n_dc)
    described = _bytes_of(lengths) + (_bytes_of(dc_lengths) if n_dc else 0)
    if described != P:
        raise CvrFormatError(
            f".cvr payload is {P} bytes but the index describes {described} bytes of streams"
        )
    return _Meta(h, major, table, flags, lengths, dc_table, dc_lengths, pos, P)


def _build(meta: _Meta, ac: np.ndarray, tail: np.ndarray) -> CompressedVolume:
    """The CompressedVolume of a file's sections: ``ac`` the payload's AC (format 1: all)
    streams, ``tail`` the rest of it (format 2: the DC plane's streams)."""
    h = meta.h
    dc_enc, ac_stored = None, None
    empty = meta.flags
    if meta.major == 2:
        dc_enc = EncodedRows(
            payload=tail, bit_lengths=meta.dc_lengths, table=meta.dc_table,
            row_length=h["grid"][2],
        )  # fmt: skip
        ac_stored = ~meta.flags
        try:
            dc = decode_plane(dc_enc, h["grid"])
        except CvrFormatError as e:
            raise CvrFormatError(f".cvr DC plane: {e}") from None
        empty = ~ac_stored & (dc == 0)
    cv = CompressedVolume(
        shape=h["shape"], spacing=h["spacing"], origin=h["origin"],
        source_dtype=str(h["source_dtype"]), source=str(h.get("source", "")),
        value_min=h["value_min"], value_max=h["value_max"], settings=h["settings"],
        grid=h["grid"], empty=empty, step_base=h["step_base"], dc_step=h["dc_step"],
        encoded=EncodedRows(
            payload=ac, bit_lengths=meta.lengths, table=meta.table,
            row_length=h["row_length"],
        ),
        stats=dict(h.get("stats") or {}), dc_encoded=dc_enc, ac_stored=ac_stored,
    )  # fmt: skip
    return cv


def from_bytes(data: bytes | bytearray | memoryview) -> CompressedVolume:
    """Parse the bytes of a ``.cvr`` file (validated; raises :class:`CvrFormatError`)."""
    buf = bytes(data)
    meta = _read_meta(buf, len(buf))
    raw_p, _ = _section(buf, meta.pos, meta.P, "payload")
    payload = np.frombuffer(raw_p, dtype=np.uint8)
    return _build(meta, payload[: meta.ac_bytes], payload[meta.ac_bytes :])


def write(path: str | os.PathLike, cv: CompressedVolume) -> int:
    """Write ``cv`` to ``path`` atomically; returns the number of bytes written."""
    blob = to_bytes(cv)
    atomic_write(path, lambda f: f.write(blob))
    return len(blob)


def write_parts(
    path: str | os.PathLike, cv: CompressedVolume, rows: Iterable[EncodedRows]
) -> int:
    """Write ``cv`` to ``path`` atomically with its AC streams (format 1: every stream)
    taken from ``rows``, consecutive runs of its rows packed apart (a slab's each, as
    :func:`core.codec.encoder.encode_slabs_streamed` yields them), instead of from
    ``cv.encoded.payload``: the file is :func:`write`'s for the rows joined, written as
    they come, one run in memory at a time.  Their bit lengths must be ``cv``'s, in order
    (checked as they come).  Returns the bytes written."""
    want = np.asarray(cv.encoded.bit_lengths, np.uint64)

    def parts() -> Iterator[tuple[np.ndarray, int]]:
        at = 0
        for r in rows:
            got = np.asarray(r.bit_lengths, np.uint64)
            if not np.array_equal(got, want[at : at + got.size]):
                raise CvrInputError(f"packed rows from row {at} on are not the index's rows")
            at += got.size
            yield np.asarray(r.payload, np.uint8), int(got.sum())
        if at != want.size:
            raise CvrInputError(f"the packed rows end at row {at} of {want.size}")

    size = [0]

    def write_to(f) -> None:
        size[0] = _write_cvr(f, cv, parts())

    atomic_write(path, write_to)
    return size[0]


def _open(path: str | os.PathLike):
    st = regular_input(path, ".cvr file")  # a folder, FIFO or device is refused by name
    return Path(path), st.st_size


def _reader(p: Path):
    try:
        return open(p, "rb")
    except OSError as exc:
        raise CvrInputError(f"cannot read .cvr file {shown(p)}: {exc.strerror}") from None


def read(path: str | os.PathLike, map_payload: bool = False) -> CompressedVolume:
    """Read and validate a ``.cvr`` file.

    With ``map_payload`` the AC streams (format 1: every stream) are not read: the payload
    is a read-only ``np.memmap`` of the file, and decoding reads the bytes of the streams
    it decodes only (:func:`core.codec.spectra.stream_bytes`; a render task that composites
    part of the volume reads its part).  The payload's checksum is then not checked
    (:func:`verify` checks it; a damaged stream still fails to decode, naming it)."""
    p, size = _open(path)
    if size < PREAMBLE + 16:
        raise CvrFormatError(f"{shown(p.name)}: not a .cvr file ({size} bytes is too short)")
    if map_payload:
        return _read_mapped(p, size)
    with _reader(p) as f:
        pre = f.read(PREAMBLE)
        _parse_preamble(pre, size)  # validates lengths before reading the rest
        rest = f.read(size - PREAMBLE + 1)  # one byte more shows a file that grew
    try:
        cv = from_bytes(pre + rest)
    except CvrFormatError as e:
        raise CvrFormatError(f"{shown(p.name)}: {e}") from None
    return replace(cv, stats={**cv.stats, "file_bytes": size})


def _read_mapped(p: Path, size: int) -> CompressedVolume:
    """:func:`read` with ``map_payload``: all but the AC streams read and checked, those
    mapped."""
    with _reader(p) as f:
        pre = f.read(PREAMBLE)
        H, T, I, P, _ = _parse_preamble(pre, size)
        meta_bytes = PREAMBLE + H + T + I + 12
        rest = f.read(meta_bytes - PREAMBLE)
        try:
            meta = _read_meta(pre + rest, size)
        except CvrFormatError as e:
            raise CvrFormatError(f"{shown(p.name)}: {e}") from None
        f.seek(meta.pos + meta.ac_bytes)
        tail = np.frombuffer(f.read(P - meta.ac_bytes), dtype=np.uint8)
    if meta.ac_bytes:
        ac = np.memmap(p, dtype=np.uint8, mode="r", offset=meta.pos, shape=(meta.ac_bytes,))
    else:  # (a zero-length map is refused): nothing to read
        ac = np.zeros(0, np.uint8)
    try:
        cv = _build(meta, ac, tail)
    except CvrFormatError as e:
        raise CvrFormatError(f"{shown(p.name)}: {e}") from None
    return replace(cv, stats={**cv.stats, "file_bytes": size})


def read_header(path: str | os.PathLike) -> dict:
    """The JSON header of a ``.cvr`` file plus its file size, without reading the payload.

    Validated like :func:`read`; ``settings`` holds the resolved settings (defaults filled).
    """
    p, size = _open(path)
    with _reader(p) as f:
        pre = f.read(PREAMBLE)
        H, _, _, _, major = _parse_preamble(pre, size)
        raw = f.read(H + 4)
    sec, _ = _section(raw, 0, H, "header")
    h = _header_object(sec, major)
    h["settings"] = asdict(_validated(h)["settings"])
    h["file_bytes"] = size
    return h


CRC_CHUNK = 1 << 22
"""Bytes read at a time when :func:`verify` checksums a section."""

SECTIONS = ("preamble", "header", "Huffman table", "index", "payload")
"""The checksummed parts of a ``.cvr`` file, in file order."""


def _stream_crc(f, length: int, name: str) -> None:
    """Check the CRC of the next ``length`` bytes of ``f`` and the 4 stored after them."""
    crc, left = 0, length
    while left:
        chunk = f.read(min(CRC_CHUNK, left))
        if not chunk:
            raise CvrFormatError(f".cvr {name} is truncated (file is corrupt)")
        crc = binascii.crc32(chunk, crc)
        left -= len(chunk)
    stored = f.read(4)
    if len(stored) != 4 or struct.unpack("<I", stored)[0] != crc & 0xFFFFFFFF:
        raise CvrFormatError(f".cvr {name} checksum mismatch (file is corrupt)")


def verify(path: str | os.PathLike) -> tuple[str, ...]:
    """Check every checksum of a ``.cvr`` file and the sizes the header implies.

    Reads the file once in :data:`CRC_CHUNK` pieces (memory does not grow with it): the
    preamble, header, Huffman table, index and payload CRCs; the header's fields
    (:func:`read_header`), the table's code lengths and the index length against the
    number of stored subcubes.  Returns the names of the sections verified
    (:data:`SECTIONS`); raises :class:`CvrFormatError` on the first damage found.
    """
    p, size = _open(path)
    try:
        with _reader(p) as f:
            _verify_open(f, size)
    except CvrFormatError as e:
        raise CvrFormatError(f"{shown(p.name)}: {e}") from None
    return SECTIONS


def _verify_open(f, size: int) -> None:
    pre = f.read(PREAMBLE)
    H, T, I, P, _ = _parse_preamble(pre, size)
    _read_meta(pre + f.read(H + T + I + 12), size)  # every section before the payload
    _stream_crc(f, P, "payload")


def _stream_of(f, meta: _Meta, k: int) -> np.ndarray:
    """Entropy-decoded row of stream ``k``, reading only its bytes (``f`` seekable)."""
    start = int(meta.lengths[:k].sum(dtype=np.uint64))
    nbits = int(meta.lengths[k])
    first, last = start // 8, (start + nbits + 7) // 8
    f.seek(meta.pos + first)
    chunk = np.frombuffer(f.read(last - first), dtype=np.uint8)
    return decode_rows(
        chunk,
        np.array([start - 8 * first], dtype=np.uint64),
        meta.table,
        meta.h["row_length"],
        np.array([nbits], dtype=np.uint64),
    )[0]


def read_subcube_spectrum(path: str | os.PathLike, block_id: int) -> np.ndarray:
    """Dequantized DHT spectrum (m, m, m) of one subcube, reading only that subcube's
    stream (and, for format 2, the DC plane, a few bytes per row of subcubes).

    Returns zeros for an empty subcube.  The payload checksum is not verified
    (it covers the whole payload, which this function deliberately does not read).
    """
    p, size = _open(path)
    with _reader(p) as f:
        pre = f.read(PREAMBLE)
        H, T, I, P, _ = _parse_preamble(pre, size)
        meta = _read_meta(pre + f.read(H + T + I + 12), size)
        h, flags = meta.h, meta.flags
        if not 0 <= block_id < flags.size:
            raise CvrInputError(f"subcube {block_id} is out of range 0..{flags.size - 1}")
        m = h["settings"].block + 2 * h["settings"].overlap
        k = int(np.count_nonzero(~flags[:block_id]))
        if meta.major == 1:
            if flags[block_id]:
                return np.zeros((m, m, m))
            row = _stream_of(f, meta, k)
        else:
            f.seek(meta.pos + meta.ac_bytes)
            dc_payload = np.frombuffer(f.read(meta.P - meta.ac_bytes), dtype=np.uint8)
            plane = EncodedRows(dc_payload, meta.dc_lengths, meta.dc_table, h["grid"][2])
            row = np.zeros(m**3 + 1, dtype=np.int64)
            row[1] = decode_plane(plane, h["grid"])[block_id]
            if not flags[block_id]:
                row[2:] = _stream_of(f, meta, k)
    return rows_to_spectra(
        np.asarray(row, dtype=np.int64)[None], h["step_base"], h["dc_step"], h["settings"]
    )[0]
