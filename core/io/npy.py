"""NumPy ``.npy`` reader: a 3-D numeric array as saved by :func:`numpy.save`.

The header (format version 1.0, 2.0 or 3.0, shape, dtype) is checked, and its
declared length compared with the file's size, before the array is memory-mapped;
pickled (object) arrays are never loaded.  The format stores no geometry, so the
spacing defaults to 1.
"""

from __future__ import annotations

import math
import os
import struct
from pathlib import Path

import numpy as np

from ..errors import CvrInputError
from .common import (
    _check_dtype,
    _check_voxels,
    _label,
    _library_errors,
    _Parsed,
    _spatial_axes,
)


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
