"""Headerless raw reader (``.raw``, ``.bin``, ``.dat``): voxels as the caller describes them.

The caller gives ``raw_shape`` (array-index order, axis 2 fastest), ``raw_dtype``
and optionally ``raw_endian`` and ``raw_offset`` (bytes of a foreign header to
skip); ``prod(raw_shape) * itemsize + raw_offset`` must equal the file size
exactly, and a mismatch names the dtypes the size would fit and, for an
Open-SciVis style name such as ``head_256x256x113_uint16.raw``, the options the
name suggests.  The file is memory-mapped, not read; it stores no geometry, so the
spacing defaults to 1.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CvrInputError, CvrSettingsError
from .common import (
    _check_voxels,
    _label,
    _library_errors,
    _Parsed,
)

_RAW_DTYPE_HINTS = ("uint8", "int16", "uint16", "float32", "float64")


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
