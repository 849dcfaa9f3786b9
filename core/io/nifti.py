"""NIfTI reader: NIfTI-1/2 ``.nii``, bounded ``.nii.gz`` and ``.hdr``/``.img`` pairs.

nibabel parses the fixed 348- or 540-byte header alone (read from at most 544
bytes, decompressed for ``.gz``; extensions are never read); Analyze 7.5 files
without the NIfTI magic, CIFTI-2 and other non-volume data, vector-valued voxels
and 4-D series of more than one volume are refused.  The data must fit in the
file (``vox_offset`` + the declared bytes) and is memory-mapped; a ``.nii.gz``
is inflated piece by piece, its ``vox_offset`` at most 256 MiB, and never past
the declared size (a stream holding more is refused).  The grid keeps the stored
voxel axes, reversed into array order; the affine is kept in
``meta["index_to_world"]`` (world = RAS+ mm) and ``scl_slope``/``scl_inter`` are
applied when not the identity.
"""

from __future__ import annotations

import io
import math
import struct
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CvrInputError
from ..files.guards import BoundedReader, decompressed, regular_input
from .common import (
    _MAX_SKIP_BYTES,
    _check_dtype,
    _check_memory,
    _check_voxels,
    _import,
    _label,
    _library_errors,
    _Parsed,
    _projected_origin,
    _spatial_axes,
)

# header size -> {magic: (nibabel module, header class)}; Analyze 7.5 has no magic
_NIFTI_MAGIC = {
    348: {b"n+1": ("nifti1", "Nifti1Header"), b"ni1": ("nifti1", "Nifti1PairHeader")},
    540: {b"n+2": ("nifti2", "Nifti2Header"), b"ni2": ("nifti2", "Nifti2PairHeader")},
}
_CIFTI_INTENTS = range(3000, 3100)  # NIFTI_INTENT_CONNECTIVITY_*: CIFTI-2 grayordinate data


def _nifti_files(path: Path) -> tuple[Path, Path]:
    """(header file, image file): the same file for ``.nii``/``.nii.gz``, else the pair."""
    low = path.name.lower()
    if not low.endswith((".hdr", ".img")):
        return path, path
    stem, ext = path.name[:-4], path.name[-4:]
    want = {".hdr": ".img", ".img": ".hdr"}[ext.lower()]
    other = [path.with_name(stem + e) for e in (want, want.upper())]
    found = next((p for p in other if p.exists()), other[0])
    try:
        regular_input(found)
    except CvrInputError as exc:
        raise CvrInputError(f"{exc} (the {want} half of the NIfTI pair {_label(path)})") from None
    return (path, found) if ext.lower() == ".hdr" else (found, path)


def _nifti_header(nib: Any, path: Path, gz: bool, pair: bool, where: str) -> Any:
    """The fixed NIfTI-1/2 header, parsed by nibabel from its first 348 or 540 bytes.

    Extensions are left out (nothing here uses them), so a hostile extension size is never
    read; the bytes are read from the decompressed stream for ``.gz``, at most 544 of them.
    """
    with open(path, "rb") as fh:
        src = BoundedReader(decompressed(fh, "gzip") if gz else fh, where)
        head = src.read(544)
    for order in "<>":
        size = struct.unpack(order + "i", head[:4])[0] if len(head) >= 4 else 0
        if size in _NIFTI_MAGIC and len(head) >= size:
            break
    else:
        raise CvrInputError(
            f"cannot read {_label(path)} as NIfTI (corrupt or not a NIfTI file): it does not "
            "start with a 348-byte (NIfTI-1) or 540-byte (NIfTI-2) header"
        )
    magic = bytes(head[344:347] if size == 348 else head[4:7])
    if magic not in _NIFTI_MAGIC[size]:
        raise CvrInputError(
            f"{where}: the header has no NIfTI magic (an Analyze 7.5 file?); only NIfTI-1 "
            "and NIfTI-2 files are supported"
        )
    if pair != (magic[1:2] == b"i"):
        raise CvrInputError(
            f"{where}: the header says it is "
            + ("a .hdr/.img pair" if magic[1:2] == b"i" else "a single .nii file")
            + f" but the file is named {_label(path)}"
        )
    module, cls = _NIFTI_MAGIC[size][magic]
    klass = getattr(getattr(nib, module), cls)
    with _library_errors(path, "NIfTI"):
        return klass.from_fileobj(io.BytesIO(bytes(head[:size]) + bytes(4)))


def _nifti_shape(header: Any, path: Path, where: str) -> tuple[tuple[int, ...], np.dtype, int]:
    """Shape, stored dtype and data offset, refused for CIFTI-2 and other non-volume data."""
    intent = int(header["intent_code"])
    if intent in _CIFTI_INTENTS:
        raise CvrInputError(
            f"{where}: a CIFTI-2 file (intent code {intent}: grayordinate or connectivity "
            "data, not a voxel grid); CIFTI-2 and other non-volume NIfTI files are not supported"
        )
    with _library_errors(path, "NIfTI"):
        shape = tuple(int(s) for s in header.get_data_shape())
        stored = np.dtype(header.get_data_dtype())
        offset = int(header.get_data_offset())
    if len(shape) < 3:
        _spatial_axes(shape, where)  # raises the 2-D message
    if len(shape) > 4 and math.prod(shape[4:]) != 1:
        raise CvrInputError(
            f"{where}: each voxel holds {math.prod(shape[4:])} values (shape {shape}, intent "
            f"code {intent}); only scalar volumes are supported, not vector/matrix NIfTI data"
        )
    if math.prod(shape[3:]) != 1:
        raise CvrInputError(
            f"{where}: image has shape {shape} ({math.prod(shape[3:])} volumes); only a single "
            "3-D volume is supported (extract one volume first)"
        )
    _check_voxels(shape, where)
    _check_dtype(stored, where)
    return shape, stored, offset


def _nifti_data(path: Path, gz: bool, offset: int, shape: tuple, stored: np.dtype, where: str):
    """The stored array (nibabel's (i, j, k, ...) order): mapped from an uncompressed file that
    holds ``offset`` + the declared bytes, else inflated, never past the declared bytes."""
    n = math.prod(shape)
    nbytes = n * stored.itemsize
    if not gz:
        size = path.stat().st_size
        if offset < 0 or offset + nbytes > size:
            raise CvrInputError(
                f"{where}: header declares {offset + nbytes:,} bytes (offset + voxels x item "
                f"size) but the file has only {size:,}; the file is truncated or its header is "
                "corrupt"
            )
        with _library_errors(path, "NIfTI"):
            return np.memmap(path, dtype=stored, mode="r", offset=offset, shape=shape, order="F")
    if not 0 <= offset <= _MAX_SKIP_BYTES:
        raise CvrInputError(
            f"{where}: vox_offset {offset:,} is not a plausible data offset "
            f"(0..{_MAX_SKIP_BYTES:,} in a .nii.gz)"
        )
    _check_memory(nbytes, n, where)
    buf = bytearray()
    with open(path, "rb") as fh:
        reader = BoundedReader(decompressed(fh, "gzip"), where, offset + nbytes)
        reader.skip(offset)
        reader.take(nbytes, buf)
        reader.expect_end()
    return np.frombuffer(buf, dtype=stored).reshape(shape, order="F")


def _read_nifti(path: Path) -> _Parsed:
    """NIfTI-1/2 (``.nii``, ``.nii.gz``, ``.hdr``/``.img`` pairs): nibabel parses the header,
    the data is mapped or inflated here (bounded by the header's size), keeping the stored
    voxel axes.

    nibabel indexes ``(i, j, k)`` with ``i`` fastest on disk; the array is
    transposed to ``(k, j, i)`` so the file's fastest axis is axis 2 (as in the
    shared ``.npy`` files).  The grid is *not* reoriented to RAS: the affine is
    kept, with columns reordered to array order, in ``meta["index_to_world"]``
    (world = NIfTI RAS+ mm) and ``meta["orientation"]`` names the world
    direction of array axes 0, 1, 2.  Spacing is the header zooms, reversed.
    A non-identity ``scl_slope``/``scl_inter`` is applied (values become
    ``slope * stored + inter``) and ``source_dtype`` stays the stored dtype.
    """
    nib = _import("nibabel", "nibabel", "NIfTI")
    where = f"{_label(path)} (NIfTI)"
    hdr_path, img_path = _nifti_files(path)
    gz = hdr_path.name.lower().endswith(".gz")
    header = _nifti_header(nib, hdr_path, gz, hdr_path != img_path, where)
    shape, stored, offset = _nifti_shape(header, hdr_path, where)
    raw = _nifti_data(img_path, gz, offset, shape, stored, where)
    with _library_errors(path, "NIfTI"):
        slope, inter = header.get_slope_inter()
        zooms = [float(z) for z in header.get_zooms()]
        affine = np.asarray(header.get_best_affine(), dtype=np.float64)
    slope = 1.0 if slope is None else float(slope)
    inter = 0.0 if inter is None else float(inter)
    raw = raw[(slice(None),) * 3 + (0,) * (raw.ndim - 3)]
    data = raw.T  # (i, j, k) -> (k, j, i): file's fastest axis becomes axis 2
    meta: dict[str, Any] = {"world_space": "RAS+"}
    if (slope, inter) != (1.0, 0.0):
        data = np.multiply(data, slope, dtype=np.float64) + inter
        meta["value_scale"] = (slope, inter)
    directions = affine[:3, 2::-1].T  # row k = world step of array axis k
    world_origin = affine[:3, 3]
    try:
        codes = nib.aff2axcodes(affine)
        meta["orientation"] = "".join(str(c) for c in codes[::-1])
    except Exception:  # degenerate affine: orientation simply stays unknown
        pass
    spacing = (zooms + [1.0] * 3)[:3][::-1]
    origin = _projected_origin(directions, world_origin)
    return _Parsed(data, spacing, origin, meta, directions, world_origin, stored.name)
