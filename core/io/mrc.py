"""MRC/CCP4 reader (``.mrc``, ``.map``, ``.ccp4``, ``.mrcs``; ``.gz``/``.bz2`` compressed).

mrcfile parses the 1024-byte header and the data.  The extended header size
(NSYMBT) is checked against the file before mrcfile allocates it; the declared
shape and dtype are checked before any data is read.  Compressed files are read
through a bounded stream: the header first, then at most 1024 + NSYMBT (at most
256 MiB) + the declared data bytes, and a stream holding more is refused.
Spacing is the voxel size in Angstrom of the physical axis each array axis maps
to (``mapc``/``mapr``/``maps``).
"""

from __future__ import annotations

import io
import math
import os
import struct
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CvrInputError
from ..files.guards import BoundedReader, decompressed
from .common import (
    _MAX_SKIP_BYTES,
    _check_dtype,
    _check_memory,
    _check_voxels,
    _import,
    _label,
    _library_errors,
    _Parsed,
    _spatial_axes,
)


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
