"""Bounds on the compressed chunks of chunked stores (Zarr, HDF5), checked before a
library decodes them.

zarr/numcodecs and HDF5's deflate filter inflate a chunk whole, as far as its
stream goes, so a small chunk could inflate to gigabytes.  Each chunk is
therefore checked first, in bounded memory, to hold no more than the chunk's
declared size: zlib, gzip, bzip2 and LZMA streams are inflated piece by piece
and discarded (refused at the first byte past the size); Blosc, LZ4 and Zstandard
chunks carry their decoded size in a header, which is checked instead (a Zstandard
frame must state it).  A chunk file itself must be a regular file no larger than
its decoded size allows.
"""

from __future__ import annotations

import io
import struct
import zlib
from pathlib import Path
from typing import BinaryIO

from ..errors import CvrInputError
from ..files.guards import BoundedReader, read_bounded

CODECS = ("zlib", "gzip", "bz2", "lzma", "blosc", "lz4", "zstd")
"""Compressors whose chunks :func:`check_chunk` can bound (plus no compression)."""

MAX_CHUNKS = 1 << 20
"""Most chunks one array may have (each is opened and checked)."""

_PIECE = 1 << 20


def max_stored(decoded: int) -> int:
    """Largest stored (compressed) size accepted for a chunk of ``decoded`` bytes: any of
    the codecs expands incompressible data by far less than this."""
    return decoded + decoded // 16 + (1 << 16)


class _ZlibStream:
    """A read(n) stream of zlib-format data (what ``zlib.decompress`` reads), bounded by n."""

    def __init__(self, raw: bytes) -> None:
        self.z = zlib.decompressobj()
        self.tail = raw

    def read(self, n: int) -> bytes:
        out = self.z.decompress(self.tail, n)
        self.tail = self.z.unconsumed_tail
        return out


def _stream(raw: bytes, codec: str) -> BinaryIO:
    import bz2
    import gzip
    import lzma

    if codec == "zlib":
        return _ZlibStream(raw)  # type: ignore[return-value]
    if codec == "gzip":
        return gzip.GzipFile(fileobj=io.BytesIO(raw), mode="rb")
    if codec == "bz2":
        return bz2.BZ2File(io.BytesIO(raw), mode="rb")
    return lzma.LZMAFile(io.BytesIO(raw), mode="rb")


def _inflated_within(raw: bytes, codec: str, limit: int, what: str) -> None:
    reader = BoundedReader(_stream(raw, codec), what, limit)
    while reader.done < limit:
        if not reader.read(min(_PIECE, limit - reader.done)):
            return
    reader.expect_end()


def _zstd_content_size(raw: bytes) -> int | None:
    """The frame content size of a Zstandard frame header, or None when it is absent."""
    if len(raw) < 6 or raw[:4] != b"\x28\xb5\x2f\xfd":
        return None
    fhd = raw[4]
    fcs_flag, single, dict_flag = fhd >> 6, (fhd >> 5) & 1, fhd & 3
    at = 5 + (0 if single else 1) + (0, 1, 2, 4)[dict_flag]
    width = (1 if single else 0, 2, 4, 8)[fcs_flag]
    if width == 0 or len(raw) < at + width:
        return None
    value = int.from_bytes(raw[at : at + width], "little")
    return value + 256 if width == 2 else value


def _declared_size(raw: bytes, codec: str) -> int | None:
    """The decoded size a Blosc, LZ4 (numcodecs' 4-byte prefix) or Zstandard chunk states."""
    if codec == "blosc":
        return struct.unpack("<I", raw[4:8])[0] if len(raw) >= 16 else None
    if codec == "lz4":
        return struct.unpack("<I", raw[:4])[0] if len(raw) >= 4 else None
    return _zstd_content_size(raw)


def check_chunk(raw: bytes, codec: str | None, limit: int, what: str) -> None:
    """Refuse the stored chunk ``raw`` when it decodes to more than ``limit`` bytes.

    Parameters
    ----------
    raw : bytes
        The chunk as stored (after any checksum is stripped).
    codec : str or None
        One of :data:`CODECS`, or None for uncompressed data.
    limit : int
        The chunk's declared size in bytes.
    what : str
        Names the chunk in messages.

    Raises
    ------
    CvrInputError
        The chunk holds (or states) more than ``limit`` bytes, or is corrupt.
    """
    if codec is None:
        if len(raw) > limit:
            raise CvrInputError(
                f"{what}: holds {len(raw):,} bytes, more than the {limit:,} declared"
            )
        return
    if codec in ("zlib", "gzip", "bz2", "lzma"):
        _inflated_within(raw, codec, limit, what)
        return
    size = _declared_size(raw, codec)
    if size is None:
        raise CvrInputError(
            f"{what}: the {codec} chunk does not state its decoded size, so it cannot be bounded"
        )
    if size > limit:
        raise CvrInputError(
            f"{what}: the {codec} chunk states {size:,} decoded bytes, more than the {limit:,} "
            "the array declares per chunk; the store is corrupt (or a decompression bomb)"
        )


def read_chunk_file(path: Path, decoded: int, what: str) -> bytes:
    """The bytes of one chunk file, which must be a regular file of at most
    :func:`max_stored` ``(decoded)`` bytes (a FIFO or device is refused, never read)."""
    return read_bounded(path, what, max_stored(decoded))
