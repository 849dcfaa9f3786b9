"""The in-memory volume: a float32 array in array-index order plus its geometry.

Axis convention (used everywhere in ``core``): the voxel ``a[i0, i1, i2]`` is
centred at array-index coordinates ``(i0, i1, i2)``; axis 2 is the fastest
varying (C order).  ``spacing[k]`` is the physical distance between voxel
centres along axis ``k`` (in the file's unit, usually mm) and ``origin[k]`` the
physical position of the centre of voxel ``(0, 0, 0)`` along axis ``k``.
Readers reorder file axes into this convention (for NRRD/NIfTI/MRC/TIFF the
file's fastest axis becomes axis 2).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import CvrInputError

__all__ = ["Volume", "as_volume", "MAPPED_DTYPES"]

# Memory-mapped data of these dtypes (float32 holds their values exactly) and at least this
# many voxels (512 MiB as float32) stays mapped; smaller maps are read into float32 as usual.
MAPPED_DTYPES = ("float32", "uint8", "int8", "uint16", "int16")
MAP_MIN_VOXELS = 1 << 27
_CHECK_VOXELS = 1 << 24  # finiteness is checked this many voxels at a time


def _count_nonfinite(a: np.ndarray) -> int:
    """Number of NaN/Inf values, counted slab by slab (no full-size temporary)."""
    per = max(1, _CHECK_VOXELS // max(1, int(np.prod(a.shape[1:]))))
    return sum(
        int(a[i : i + per].size - np.count_nonzero(np.isfinite(a[i : i + per])))
        for i in range(0, a.shape[0], per)
    )


@dataclass(frozen=True)
class Volume:
    """A scalar volume.

    Attributes
    ----------
    data : ndarray, float32, shape (n0, n1, n2)
        Voxel values in array-index order.  A memory-mapped file (``np.memmap``, e.g.
        ``np.load(path, mmap_mode="r")``) of float32 or of an integer type that float32
        holds exactly (``MAPPED_DTYPES``) is kept as it is: the encoder reads it one slab
        at a time, so a volume larger than memory can be compressed.
    spacing : tuple of 3 floats
        Physical voxel spacing along axes 0, 1, 2 (> 0).
    origin : tuple of 3 floats
        Physical position of voxel (0, 0, 0)'s centre.
    source_dtype : str
        NumPy dtype string of the values as stored in the source file (e.g. ``"uint8"``).
    source : str
        Where the data came from (a file name, or ``"array"``).
    """

    data: np.ndarray
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    source_dtype: str = "float32"
    source: str = "array"
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        a = self.data
        if not isinstance(a, np.ndarray) or a.ndim != 3:
            raise CvrInputError(
                f"a volume must be a 3-D array, got {getattr(a, 'shape', type(a).__name__)}"
            )
        if a.dtype != np.float32 and not (
            isinstance(a, np.memmap) and a.dtype.name in MAPPED_DTYPES
        ):
            raise CvrInputError(f"Volume.data must be float32, got {a.dtype} (use as_volume)")
        if min(a.shape) < 1:
            raise CvrInputError(f"volume has an empty axis: shape {a.shape}")
        sp = tuple(float(s) for s in self.spacing)
        org = tuple(float(o) for o in self.origin)
        if len(sp) != 3 or not all(np.isfinite(s) and s > 0 for s in sp):
            raise CvrInputError(f"voxel spacing must be 3 positive finite numbers, got {sp}")
        if len(org) != 3 or not all(np.isfinite(o) for o in org):
            raise CvrInputError(f"origin must be 3 finite numbers, got {org}")
        object.__setattr__(self, "spacing", sp)
        object.__setattr__(self, "origin", org)
        if a.dtype != np.float32 and self.source_dtype == "float32":
            # a mapped integer file: its values are stored in its own dtype (the size that
            # compression ratios are measured against)
            object.__setattr__(self, "source_dtype", a.dtype.name)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(s) for s in self.data.shape)  # type: ignore[return-value]

    @property
    def nbytes_source(self) -> int:
        """Size of the voxels in their source dtype (the 'original size' of compression ratios)."""
        return int(np.prod(self.shape)) * np.dtype(self.source_dtype).itemsize


def as_volume(
    array: np.ndarray,
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0),
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
    source: str = "array",
    nan_policy: str = "raise",
) -> Volume:
    """Wrap any numeric 3-D array as a :class:`Volume` (float32), checking its values.

    A C-ordered, native-endian memory map (``np.memmap``) of a ``MAPPED_DTYPES`` type with
    at least ``MAP_MIN_VOXELS`` voxels is wrapped as it is, without a copy (finiteness is
    checked slab by slab), so that volumes larger than memory can be encoded.

    ``nan_policy`` is ``"raise"`` (default: NaN/Inf are rejected with a message
    giving their count) or ``"zero"`` (non-finite voxels become 0, only when the
    user asks for it).
    """
    a = np.asarray(array)
    if a.ndim != 3:
        raise CvrInputError(f"a volume must be 3-D, got an array of shape {a.shape}")
    if a.dtype.kind not in "biuf":
        raise CvrInputError(f"volume values must be numeric, got dtype {a.dtype}")
    src_dtype = a.dtype.str.lstrip("<>=|") if a.dtype.kind != "b" else "uint8"
    src_dtype = np.dtype(a.dtype).name if a.dtype.kind != "b" else "uint8"
    bad = _count_nonfinite(a) if a.dtype.kind == "f" else 0
    if bad and nan_policy not in ("raise", "zero"):
        raise CvrInputError(f"unknown nan_policy {nan_policy!r} (use 'raise' or 'zero')")
    if bad and nan_policy == "raise":
        raise CvrInputError(
            f"volume contains {bad} NaN/Inf voxel(s); clean the data or pass "
            "nan_policy='zero' to replace them with 0"
        )
    if bad:
        a = np.where(np.isfinite(a), a, 0)
    elif (
        isinstance(array, np.memmap)
        and a.size >= MAP_MIN_VOXELS
        and a.dtype.name in MAPPED_DTYPES
        and a.flags.c_contiguous
        and a.dtype.isnative
    ):
        # a memory-mapped file stays mapped: the encoder reads it slab by slab
        return Volume(array, spacing, origin, src_dtype, source)
    if a.dtype.kind == "f":
        with np.errstate(over="ignore"):
            f32 = a.astype(np.float32)
        if a.dtype.itemsize > 4 and _count_nonfinite(f32):
            raise CvrInputError(
                "volume values overflow float32 (|value| > 3.4e38); rescale the data first"
            )
    else:
        f32 = a.astype(np.float32)
    return Volume(np.ascontiguousarray(f32), spacing, origin, src_dtype, source)
