"""Volume file readers: every supported format becomes a :class:`~core.volume.Volume`.

The paper (Chiueh et al., Sec. 4 and Table 2) works on 3-D scalar grids such as
the CT *head*; this module is the front door that brings such grids in from the
file formats they are published in.  :func:`read` dispatches on the file
extension (case-insensitive) to one reader module of this package (``npy``,
``raw``, ``nrrd``, ``nifti``, ``mrc``, ``tiff``, ``vtk_legacy``, ``vtk_xml``,
``hdf5``) or, for a ``.zarr`` folder (or any folder holding Zarr metadata), to
``zarr_store``; any other directory or a glob pattern is read as a stack of 2-D
TIFF slices.  ``FILE.h5:/inner/path`` and ``STORE.zarr:/inner/path`` name a
dataset or array inside the file or store.  :func:`describe_formats` lists the
formats for help texts.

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
for ImageJ TIFF, mm for OME-TIFF: ``PhysicalSizeX/Y/Z`` converted from their
``PhysicalSize*Unit``, micrometres where none is given, as OME specifies).
Where a file has no (or an invalid, <= 0 or non-finite) spacing for an axis,
1.0 is used and ``meta["spacing_source"]`` says ``"default"``.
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
Every file read is first checked to be a regular file (a folder, FIFO, socket or
device such as ``/dev/zero`` is refused by name, never read).  Header sizes are
validated as positive integers whose product is at most :data:`MAX_VOXELS` before
anything is allocated, and a volume that must be held in memory (compressed or
text data, small volumes) is refused up front when it needs more memory than the
process can still get (:func:`core.files.guards.memory_headroom`).  Sizes a header
declares are checked against the file before it is read, and compressed data is
inflated piece by piece and never past the size the header declares; each
reader module's docstring lists its own checks.  Library exceptions and warnings
on damaged files become one-line :class:`~core.errors.CvrInputError` messages
naming the file and the format.  Integer data up to 16 bits is exact in float32;
32/64-bit integers with ``|value| > 2**24`` are rounded to the nearest float32.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..errors import CvrInputError
from ..files.guards import regular_input, shown
from ..volume import Volume
from .common import (
    MAX_VOXELS,
    _check_nan_policy,
    _check_spacing,
    _finish,
    _plain_errors,
    natural_sort_key,
)
from .hdf5 import _read_hdf5
from .mrc import _read_mrc
from .nifti import _read_nifti
from .npy import _read_npy
from .nrrd import _read_nrrd
from .raw import _read_raw
from .tiff import _TIFF_SUFFIXES, _read_tiff, _stack_files, read_tiff_stack
from .vtk_legacy import _read_vtk_legacy
from .vtk_xml import _read_vti
from .zarr_store import _read_zarr

__all__ = [
    "MAX_VOXELS",
    "SUPPORTED_EXTENSIONS",
    "describe_formats",
    "natural_sort_key",
    "read",
    "read_tiff_stack",
]


_GLOB_CHARS = frozenset("*?[")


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
    _Format(
        "NIfTI",
        (".nii", ".nii.gz", ".hdr", ".img"),
        "nibabel",
        "NIfTI-1/2, single file or .hdr/.img pair; spacing from the header zooms",
    ),
    _Format(
        "MRC/CCP4",
        (".mrc", ".map", ".ccp4", ".mrcs", ".mrc.gz", ".mrc.bz2", ".map.gz", ".map.bz2"),
        "mrcfile",
        "voxel size in Angstrom; .gz/.bz2 compressed too",
    ),
    _Format(
        "TIFF",
        _TIFF_SUFFIXES,
        "tifffile",
        "multi-page file, or a directory / glob pattern of 2-D slices (natural order)",
    ),
    _Format(
        "VTK",
        (".vtk",),
        None,
        "legacy STRUCTURED_POINTS, ASCII or BINARY, one SCALARS array",
    ),
    _Format(
        "VTK XML",
        (".vti",),
        None,
        "ImageData, one point-data array: ascii, base64, appended; zlib compressed or not",
    ),
    _Format(
        "HDF5",
        (".h5", ".hdf5"),
        "h5py",
        "FILE.h5:/path/to/dataset or the only 3-D dataset; spacing from element_size_um",
    ),
    _Format(
        "Zarr",
        (".zarr",),
        "zarr",
        "v2/v3 store folder, OME-Zarr (level 0, scale/translation); STORE.zarr:/path/to/array",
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


_READERS = {
    ".npy": _read_npy,
    ".nrrd": _read_nrrd,
    ".nhdr": _read_nrrd,
    ".nii": _read_nifti,
    ".nii.gz": _read_nifti,
    ".hdr": _read_nifti,
    ".img": _read_nifti,
    ".mrc": _read_mrc,
    ".map": _read_mrc,
    ".ccp4": _read_mrc,
    ".mrcs": _read_mrc,
    ".mrc.gz": _read_mrc,
    ".mrc.bz2": _read_mrc,
    ".map.gz": _read_mrc,
    ".map.bz2": _read_mrc,
    ".tif": _read_tiff,
    ".tiff": _read_tiff,
    ".vtk": _read_vtk_legacy,
    ".vti": _read_vti,
    ".h5": _read_hdf5,
    ".hdf5": _read_hdf5,
}
_INNER = re.compile(r"(?s)(.*\.(?:h5|hdf5|zarr)):(/.*)", re.IGNORECASE)
_ZARR_MARKERS = ("zarr.json", ".zarray", ".zgroup")
_RAW_EXTENSIONS = (".raw", ".bin", ".dat")
_FORMAT_NAME = {e: f.name for f in _FORMATS for e in f.extensions}


def _read_container(
    p: Path, nan_policy: str, spacing: tuple[float, float, float] | None
) -> Volume | None:
    """A Zarr store folder or an ``FILE:/inner`` HDF5/Zarr path as a Volume; None for others."""
    inner = ""
    if not p.exists() and (m := _INNER.fullmatch(str(p))):
        p, inner = Path(m.group(1)), m.group(2)
        if not p.exists():
            raise CvrInputError(f"file not found: {shown(p)}")
    if p.is_dir():
        if p.name.lower().endswith(".zarr") or any((p / name).exists() for name in _ZARR_MARKERS):
            return _finish(_read_zarr(p, inner), p, "Zarr", nan_policy, spacing)
        if inner:
            raise CvrInputError(f"{shown(p.name)} is a folder but not a Zarr store")
        return None
    if inner:
        regular_input(p)
        if p.name.lower().endswith(".zarr"):
            raise CvrInputError(f"{shown(p.name)} is a file; a Zarr store is a folder")
        return _finish(_read_hdf5(p, inner), p, "HDF5", nan_policy, spacing)
    return None


def _extension(path: Path) -> str | None:
    name = path.name.lower()
    for ext in sorted(SUPPORTED_EXTENSIONS, key=len, reverse=True):
        if name.endswith(ext):
            return ext
    return None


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
        :data:`SUPPORTED_EXTENSIONS`; a Zarr store folder (``.zarr``, or one
        holding Zarr metadata); ``FILE.h5:/inner/path`` or
        ``STORE.zarr:/inner/path`` for a dataset inside; or a directory of 2-D
        ``.tif``/``.tiff`` slices; or a glob pattern (``*``, ``?``, ``[``)
        matching such slices.  Slices are ordered naturally (``2`` before
        ``10``) along axis 0.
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
        Missing file, a folder/FIFO/device where a file is needed, unknown
        extension, damaged file, wrong dimensionality, non-numeric values,
        NaN/Inf under ``nan_policy="raise"``, a header declaring more than
        :data:`MAX_VOXELS` voxels or more than memory can hold, compressed data
        holding more than its header declares, a raw size mismatch.
    CvrSettingsError
        Malformed option values.
    CvrDependencyError
        The optional package for this format is not installed.
    """
    _check_nan_policy(nan_policy)
    spacing = _check_spacing(spacing)
    p = Path(os.fspath(path)).expanduser()
    with _plain_errors():
        if (vol := _read_container(p, nan_policy, spacing)) is not None:
            return vol
        if p.is_dir() or (not p.exists() and _GLOB_CHARS & set(str(p))):
            vol = read_tiff_stack(
                _stack_files(p), spacing=spacing, nan_policy=nan_policy, source=p.name
            )
            return replace(vol, meta=dict(vol.meta, path=str(p.absolute())))
        regular_input(p)  # a FIFO or device is refused by name, never opened
        ext = _extension(p)
        if ext is None:
            raise CvrInputError(
                f"unknown volume file type {p.name!r}; supported extensions: "
                f"{', '.join(SUPPORTED_EXTENSIONS)} (or a directory / glob pattern of TIFF "
                "slices)"
            )
        if ext in _RAW_EXTENSIONS:
            parsed = _read_raw(p, raw_shape, raw_dtype, raw_endian, raw_offset)
        else:
            parsed = _READERS[ext](p)
        return _finish(parsed, p, _FORMAT_NAME[ext], nan_policy, spacing)
