"""HDF5 reader (``.h5``, ``.hdf5``): one dataset, named or the only 3-D one in the file.

The optional package ``h5py`` reads the file; it is imported only when one is
read.  ``file.h5:/path/to/dataset`` names the dataset; a bare file name reads
the only dataset with exactly three axes longer than 1 (others of length 1 are
dropped), and a file with none or several is refused with their names.  The
array is read as stored, in index order (the last axis fastest: axis 2).
``spacing`` comes from an ``element_size_um`` attribute (three numbers in array
order, micrometres, as ilastik and Fiji's HDF5 plugin write it), else 1.0;
``origin`` is 0.

Data and bounds
---------------
``Volume.data`` must be an in-memory array or a memory map: a large contiguous,
uncompressed dataset of a native-order byte, 16-bit or float32 type is
memory-mapped at its offset in the file (nothing is read up front); any other
dataset is read into memory a slab at a time along axis 0, after checking that it
fits in the memory still available.  Refused before any data is read: external
raw storage (which could name any file, a device included), virtual datasets,
external links, filters other than deflate, shuffle and Fletcher-32 (in that
order), more than :data:`~core.io.chunks.MAX_CHUNKS` chunks, contiguous data
running past the end of the file, and a deflate chunk that inflates to more than
its declared size (each is checked piece by piece first, since HDF5's filter
inflates a chunk whole).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from .. import volume as volume_mod
from ..errors import CvrInputError
from ..files.guards import shown
from .chunks import MAX_CHUNKS, check_chunk, max_stored
from .common import _check_dtype, _check_memory, _check_voxels, _label, _library_errors, _Parsed
from .zarr_store import import_optional

_FILTERS = {1: "deflate", 2: "shuffle", 3: "fletcher32"}
_MAX_VISITS = 1 << 17  # objects inspected while looking for the only 3-D dataset
_SLAB_VOXELS = 1 << 24


def _find_dataset(h5py: Any, f: Any, inner: str, where: str) -> Any:
    """The dataset at ``inner`` (no external link on the way), or the only 3-D one."""
    if inner:
        parts = [p for p in inner.split("/") if p]
        at = ""
        for p in parts:
            at = f"{at}/{p}"
            link = f.get(at, getlink=True)
            if link is None:
                raise CvrInputError(f"{where}: no object {shown(at)!r} in the file")
            if isinstance(link, h5py.ExternalLink):
                raise CvrInputError(
                    f"{where}: {shown(at)!r} is an external link to another file; external "
                    "links are not followed"
                )
        obj = f[at or "/"]
        if not isinstance(obj, h5py.Dataset):
            raise CvrInputError(f"{where}: {shown(inner)!r} is not a dataset")
        return obj
    found: list[str] = []
    visits = [0]

    def visit(name: str, obj: Any) -> Any:
        visits[0] += 1
        if isinstance(obj, h5py.Dataset) and sum(int(s) > 1 for s in (obj.shape or ())) == 3:
            found.append(name)
        return True if visits[0] > _MAX_VISITS else None

    f.visititems(visit)
    if len(found) != 1:
        listed = ", ".join("/" + shown(n) for n in found[:8]) or "none"
        raise CvrInputError(
            f"{where}: the file holds {len(found)} 3-D datasets ({listed}); name one as "
            "FILE.h5:/path/to/dataset"
        )
    return f[found[0]]


def _filters(h5py: Any, ds: Any, where: str) -> list[str]:
    """The dataset's filter pipeline by name, checked: no external storage or virtual
    layout, only deflate/shuffle/fletcher32 in the order h5py writes them."""
    dcpl = ds.id.get_create_plist()
    if dcpl.get_external_count() > 0:
        raise CvrInputError(
            f"{where}: the dataset's data is stored in external files, which are not read"
        )
    if dcpl.get_layout() == h5py.h5d.VIRTUAL:
        raise CvrInputError(f"{where}: virtual datasets are not supported")
    names = []
    for i in range(dcpl.get_nfilters()):
        code, _flags, _values, label = dcpl.get_filter(i)
        if code not in _FILTERS:
            text = label.decode("ascii", "replace") if isinstance(label, bytes) else str(label)
            raise CvrInputError(
                f"{where}: HDF5 filter {code} ({shown(text)[:40]}) is not supported (deflate, "
                "shuffle and fletcher32 are)"
            )
        names.append(_FILTERS[code])
    rank = {"shuffle": 0, "deflate": 1, "fletcher32": 2}
    if [rank[n] for n in names] != sorted(rank[n] for n in names) or len(set(names)) != len(names):
        raise CvrInputError(f"{where}: HDF5 filter order {', '.join(names)} is not supported")
    return names


def _check_chunks(ds: Any, names: list[str], where: str, size: int) -> None:
    """Every stored chunk fits in the file and, deflated, inflates to no more than its
    declared size."""
    count = ds.id.get_num_chunks()
    if count > MAX_CHUNKS:
        raise CvrInputError(
            f"{where}: the dataset has {count:,} chunks, more than the {MAX_CHUNKS:,} accepted"
        )
    decoded = math.prod(ds.chunks) * ds.dtype.itemsize
    for i in range(count):
        info = ds.id.get_chunk_info(i)
        what = f"{where} chunk at {tuple(int(v) for v in info.chunk_offset)}"
        if info.byte_offset is None or info.byte_offset + info.size > size:
            raise CvrInputError(f"{what}: runs past the end of the file")
        if info.size > max_stored(decoded):
            raise CvrInputError(f"{what}: {info.size:,} stored bytes for {decoded:,} declared")
        if "deflate" not in names:
            continue
        mask, raw = ds.id.read_direct_chunk(info.chunk_offset)
        applied = [n for k, n in enumerate(names) if not mask & (1 << k)]
        if "fletcher32" in applied:
            raw = raw[:-4]
        check_chunk(raw, "zlib" if "deflate" in applied else None, decoded, what)


def _contiguous_map(ds: Any, path: Path, where: str, size: int) -> np.ndarray | None:
    """A memory map of a large contiguous, unfiltered native dataset, else None; refuses
    contiguous data that runs past the end of the file."""
    offset = ds.id.get_offset()
    if ds.chunks is not None or offset is None:
        return None
    nbytes = math.prod(ds.shape) * ds.dtype.itemsize
    if offset + nbytes > size:
        raise CvrInputError(
            f"{where}: the dataset's {nbytes:,} bytes at byte {offset:,} run past the end of the "
            f"{size:,}-byte file; the file is truncated or corrupt"
        )
    dt = ds.dtype
    if (
        (dt.isnative or dt.itemsize == 1)
        and dt.name in volume_mod.MAPPED_DTYPES
        and math.prod(ds.shape) >= volume_mod.MAP_MIN_VOXELS
    ):
        return np.memmap(path, dtype=dt, mode="r", offset=offset, shape=tuple(ds.shape))
    return None


def _read_slabs(ds: Any, where: str) -> np.ndarray:
    shape = tuple(int(s) for s in ds.shape)
    n = math.prod(shape)
    _check_memory(n * ds.dtype.itemsize, n, where)
    out = np.empty(shape, dtype=ds.dtype.newbyteorder("="))
    rows = int(ds.chunks[0]) if ds.chunks else 1
    per = max(1, math.prod(shape[1:]))
    step = rows * max(1, _SLAB_VOXELS // (rows * per))
    for a in range(0, shape[0], step):
        sel = np.s_[a : min(a + step, shape[0])]
        ds.read_direct(out, source_sel=sel, dest_sel=sel)
    return out


def _spacing(ds: Any) -> tuple[list[float], dict]:
    value = ds.attrs.get("element_size_um")
    try:
        sp = [float(v) for v in np.asarray(value, dtype=np.float64).reshape(-1)]
    except (TypeError, ValueError):
        sp = []
    if value is None or len(sp) != 3:
        return [1.0, 1.0, 1.0], {"spacing_source": "default"}
    return sp, {"spacing_unit": "um"}


def _read_hdf5(path: Path, inner: str = "") -> _Parsed:
    """One HDF5 dataset (``inner``, or the only 3-D one) with its spacing (see the
    module docstring)."""
    h5py = import_optional("h5py", "h5py", "HDF5 files")
    where = f"{_label(path)} (HDF5)"
    size = os.stat(path).st_size
    with _library_errors(path, "HDF5"), h5py.File(path, "r", locking=False) as f:
        ds = _find_dataset(h5py, f, inner, where)
        name = ds.name
        shape = tuple(int(s) for s in (ds.shape or ()))
        if not shape:
            raise CvrInputError(f"{where}: dataset {shown(name)!r} is a scalar, not a volume")
        _check_voxels(shape, where)
        _check_dtype(ds.dtype, where)
        names = _filters(h5py, ds, where)
        if ds.chunks is not None:
            _check_chunks(ds, names, where, size)
        data = _contiguous_map(ds, path, where, size)
        if data is None:
            data = _read_slabs(ds, where)
        spacing, meta = _spacing(ds)
    keep = [k for k, s in enumerate(shape) if s > 1] if len(shape) != 3 else [0, 1, 2]
    full = [1.0] * len(shape)
    for k, s in zip(keep, spacing, strict=False):
        full[k] = s
    meta["dataset"] = name
    return _Parsed(data, full, [0.0] * len(shape), meta)
