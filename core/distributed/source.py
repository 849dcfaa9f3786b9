"""Volumes that every worker opens itself, read in slabs of voxel rows along axis 0.

A :class:`SlabSource` pickles as the name of its data (a path and what to read there),
never as voxels: a task on a Dask worker opens the file, store or array on first use
(one handle per worker process) and reads only the rows it asks for.  ``source[a:b]`` is
voxel rows ``a <= i0 < b`` in array-index order as float32, the values
:func:`core.volume.as_volume` would hold; rows holding NaN/Inf (or float64 values beyond
float32) are refused with one :class:`~core.errors.CvrInputError` line.

:func:`open_source` takes a path (``.npy``; a Zarr / OME-Zarr store, ``STORE.zarr:/inner``;
``FILE.h5:/dataset``), a ``np.memmap``, a :class:`~core.volume.Volume` whose data is one,
or a ``dask.array.Array``, and returns the source with the
:class:`~core.codec.encoder.Geometry` that :func:`core.io.read` gives the same file (so
the distributed ``.cvr`` header equals the one-process one).  Zarr chunks are checked by
zarr as each worker decodes them; the whole-store check of :mod:`core.io.zarr_store`
(every chunk file read up front) is not run, since it would read the store on one node.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..codec.encoder import Geometry
from ..errors import CvrInputError
from ..files.guards import shown
from ..volume import Volume

__all__ = ["SlabSource", "NpySource", "ZarrSource", "Hdf5Source", "DaskSource", "open_source"]

_HANDLES: dict[tuple, Any] = {}  # per process: the opened file, store or array of a source


class SlabSource:
    """A 3-D volume read in slabs of voxel rows (module docstring); ``shape`` in
    array-index order, ``dtype`` the stored one, ``name`` for messages."""

    ndim = 3

    def __init__(self, shape: tuple[int, ...], dtype: Any, name: str) -> None:
        self.shape = tuple(int(s) for s in shape)
        self.dtype = np.dtype(dtype)
        self.name = name
        if len(self.shape) != 3 or min(self.shape) < 1:
            raise CvrInputError(f"{name}: a volume needs 3 non-empty axes, got {self.shape}")

    def key(self) -> tuple:
        """What identifies the data (the handle cache's key)."""
        raise NotImplementedError

    def open(self) -> Any:
        """The opened file, store or array (called once per process)."""
        raise NotImplementedError

    def read(self, handle: Any, a: int, b: int) -> np.ndarray:
        """Voxel rows ``a <= i0 < b`` as stored."""
        raise NotImplementedError

    def __getitem__(self, key: slice) -> np.ndarray:
        if not isinstance(key, slice) or key.step not in (None, 1):
            raise TypeError("a SlabSource is read in slabs of rows: source[a:b]")
        a, b, _ = key.indices(self.shape[0])
        b = max(a, b)
        handle = _HANDLES.get(self.key())
        if handle is None:
            handle = _HANDLES[self.key()] = self.open()
        part = np.asarray(self.read(handle, a, b)).reshape((b - a, *self.shape[1:]))
        with np.errstate(over="ignore", invalid="ignore"):
            out = part.astype(np.float32)
        bad = out.size - int(np.count_nonzero(np.isfinite(out))) if part.dtype.kind == "f" else 0
        if bad:
            raise CvrInputError(
                f"{self.name}: voxel rows {a}..{b - 1} hold {bad} NaN/Inf voxel(s) (or values "
                "beyond float32); clean the data first"
            )
        return out


class NpySource(SlabSource):
    """A raw C-ordered array at ``offset`` bytes in a file (a ``.npy`` or any memory map)."""

    def __init__(self, path: str, offset: int, shape: tuple, dtype: Any, name: str) -> None:
        super().__init__(shape, dtype, name)
        self.path, self.offset = os.path.abspath(path), int(offset)

    def key(self) -> tuple:
        return ("npy", self.path, self.offset, self.shape, self.dtype.str)

    def open(self) -> np.memmap:
        return np.memmap(self.path, self.dtype, "r", self.offset, self.shape)

    def read(self, handle: np.memmap, a: int, b: int) -> np.ndarray:
        return handle[a:b]


class ZarrSource(SlabSource):
    """Array ``array_path`` of the Zarr store ``store``, its 3-D volume taken by ``index``
    (ints drop the time and channel axes of an OME-Zarr image)."""

    def __init__(self, store: str, array_path: str, index: tuple, shape, dtype, name) -> None:
        super().__init__(shape, dtype, name)
        self.store, self.array_path, self.index = os.path.abspath(store), array_path, index
        self.axis0 = next(k for k, i in enumerate(index) if isinstance(i, slice))

    def key(self) -> tuple:
        return ("zarr", self.store, self.array_path)

    def open(self) -> Any:
        import zarr

        return zarr.open_array(store=self.store, path=self.array_path or None, mode="r")

    def read(self, handle: Any, a: int, b: int) -> np.ndarray:
        sel = list(self.index)
        sel[self.axis0] = slice(a, b)
        return handle[tuple(sel)]


class Hdf5Source(SlabSource):
    """Dataset ``dataset`` of the HDF5 file ``path`` (axes of length 1 dropped)."""

    def __init__(self, path: str, dataset: str, shape, dtype, name) -> None:
        super().__init__(shape, dtype, name)
        self.path, self.dataset = os.path.abspath(path), dataset

    def key(self) -> tuple:
        return ("hdf5", self.path, self.dataset)

    def open(self) -> Any:
        import h5py

        return h5py.File(self.path, "r", locking=False)[self.dataset]

    def read(self, handle: Any, a: int, b: int) -> np.ndarray:
        if handle.ndim == 3:
            return handle[a:b]
        sel: list = [slice(None) if s > 1 else 0 for s in handle.shape]
        sel[next(k for k, s in enumerate(handle.shape) if s > 1)] = slice(a, b)
        return handle[tuple(sel)]


class DaskSource(SlabSource):
    """A ``dask.array.Array``: a slab task computes its rows' chunks in the worker (a
    graph that reads a store reads it there; one built from an in-memory array ships it)."""

    def __init__(self, array: Any, name: str = "array") -> None:
        super().__init__(array.shape, array.dtype, name)
        self.array = array

    def key(self) -> tuple:
        return ("dask", self.array.name)

    def open(self) -> Any:
        return self.array

    def read(self, handle: Any, a: int, b: int) -> np.ndarray:
        return np.asarray(handle[a:b].compute(scheduler="sync"))


def _geometry(src: SlabSource, spacing, origin, name: str) -> Geometry:
    """The :class:`Geometry` that :func:`core.io.read` gives: defaulted spacing 1, origin 0."""
    sp = [float(s) if math.isfinite(s) and s > 0 else 1.0 for s in spacing]
    org = [float(o) if math.isfinite(o) else 0.0 for o in origin]
    dtype = "uint8" if src.dtype.kind == "b" else src.dtype.name
    raw = math.prod(src.shape) * np.dtype(dtype).itemsize
    return Geometry(src.shape, tuple(sp), tuple(org), dtype, name, int(raw))


def _check_dtype(dtype: np.dtype, name: str) -> None:
    if dtype.kind not in "biuf":
        raise CvrInputError(f"{name}: volume values must be numeric, got dtype {dtype}")


def _npy(path: Path) -> tuple[SlabSource, Geometry]:
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError) as e:
        raise CvrInputError(f"{shown(path.name)}: not a readable .npy file ({e})") from None
    return _memmap(arr, path.name)


def _memmap(arr: np.memmap, name: str) -> tuple[SlabSource, Geometry]:
    if not (isinstance(arr, np.memmap) and arr.flags.c_contiguous and arr.dtype.isnative):
        raise CvrInputError(f"{shown(name)}: a native-order, C-ordered memory map is needed")
    shape = tuple(s for s in arr.shape if s > 1) if arr.ndim != 3 else arr.shape
    _check_dtype(arr.dtype, name)
    src = NpySource(arr.filename, arr.offset, shape, arr.dtype, shown(name))
    return src, _geometry(src, (1.0,) * 3, (0.0,) * 3, name)


def _zarr(path: Path, inner: str) -> tuple[SlabSource, Geometry]:
    from ..io.zarr_store import zarr_plan

    arr, index, spacing, origin, _ = zarr_plan(path, inner)
    space = [k for k, i in enumerate(index) if isinstance(i, slice)]
    shape = tuple(int(arr.shape[k]) for k in space)
    src = ZarrSource(str(path), arr.path, index, shape, arr.dtype, shown(path.name))
    return src, _geometry(src, spacing, origin, path.name)


def _hdf5(path: Path, inner: str) -> tuple[SlabSource, Geometry]:
    from ..io import hdf5
    from ..io.zarr_store import import_optional

    h5py = import_optional("h5py", "h5py", "HDF5 files")
    with h5py.File(path, "r", locking=False) as f:
        ds = hdf5._find_dataset(h5py, f, inner, f"{shown(path.name)} (HDF5)")
        keep = [k for k, s in enumerate(ds.shape) if s > 1] if ds.ndim != 3 else [0, 1, 2]
        shape = tuple(int(ds.shape[k]) for k in keep)
        spacing, _ = hdf5._spacing(ds)
        src = Hdf5Source(str(path), ds.name, shape, ds.dtype, shown(path.name))
    return src, _geometry(src, spacing, (0.0,) * 3, path.name)


def open_source(data: Any) -> tuple[SlabSource, Geometry]:
    """A :class:`SlabSource` and its :class:`Geometry` for a path, memory map, mapped
    Volume or dask array (module docstring); ``CvrInputError`` for anything a worker
    could not open itself (an in-memory array would travel whole with every task)."""
    from ..io.formats import _INNER

    if isinstance(data, SlabSource):
        return data, _geometry(data, (1.0,) * 3, (0.0,) * 3, data.name)
    if isinstance(data, Volume):
        src, _ = open_source(data.data)
        return src, Geometry.of(data)
    if isinstance(data, np.memmap):
        return _memmap(data, Path(str(data.filename)).name)
    if type(data).__module__.startswith("dask.array"):
        _check_dtype(np.dtype(data.dtype), "dask array")
        src = DaskSource(data)
        return src, _geometry(src, (1.0,) * 3, (0.0,) * 3, "array")
    if not isinstance(data, str | os.PathLike):
        raise CvrInputError(
            "a cluster encode reads its volume on the workers: give a .npy, Zarr or HDF5 path, "
            f"a memory map or a dask array, not {type(data).__name__} (it would be shipped whole)"
        )
    p, inner = Path(os.fspath(data)).expanduser(), ""
    if not p.exists() and (m := _INNER.fullmatch(str(p))):
        p, inner = Path(m.group(1)), m.group(2)
    if not p.exists():
        raise CvrInputError(f"file not found: {shown(p)}")
    if p.is_dir():
        return _zarr(p, inner)
    if p.suffix.lower() in (".h5", ".hdf5"):
        return _hdf5(p, inner)
    if p.suffix.lower() == ".npy":
        return _npy(p)
    raise CvrInputError(
        f"{shown(p.name)}: a cluster encode reads .npy files, Zarr / OME-Zarr stores and HDF5 "
        "datasets (convert other formats to one of them)"
    )
