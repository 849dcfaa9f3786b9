"""Zarr reader (a ``.zarr`` folder, Zarr v2 or v3), including OME-Zarr multiscale images.

The optional package ``zarr`` (3.x) reads the metadata and decodes the chunks; it
is imported only when a store is read.  A store path may name an array, a group
holding exactly one array of 3 non-singleton axes, an OME-Zarr image (a group with
``multiscales`` metadata, v0.1 to v0.5) or, as ``store.zarr:/inner/path``, an
array or image inside the store.

OME-Zarr
--------
The first (highest-resolution) dataset of the first multiscale is read.  Axes
named in ``axes`` (v0.4+: objects with ``type`` ``time``/``channel``/``space``;
v0.3: names; before: ``t, c, z, y, x``): a time or channel axis must have length
1 (a single ``t`` and ``c`` are taken, more are refused), and three space axes
must remain, read in their stored order (``z, y, x``: ``x`` fastest, axis 2).
``spacing`` is the space axes' ``scale`` (the dataset's transformation, times the
multiscale's own where it has one) and ``origin`` their ``translation``
(``t_dataset * s_multiscale + t_multiscale``), in the axes' unit
(``meta["units"]``).  A plain array has no geometry: spacing 1.0, origin 0.

Data and bounds
---------------
``Volume.data`` must be an in-memory array (or a memory map, which a chunked
store cannot be), so the array is read into memory a row of chunks at a time,
after checking that it fits in the memory still available.  Before any chunk is
decoded, every metadata file must be a regular file of at most 16 MiB of bounded
JSON (:func:`core.files.guards.loads_json`), the array at most
:data:`~core.io.chunks.MAX_CHUNKS` chunks, and every chunk file a regular file
that decodes to no more than its declared size (:func:`core.io.chunks.check_chunk`).
Codecs: no compression, zlib, gzip, bz2, lzma, Blosc, LZ4, Zstandard, a CRC32C
checksum and a transpose; filters (v2), sharding and other codecs are refused by
name.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CvrDependencyError, CvrInputError
from ..files.guards import loads_json, read_bounded, shown
from .chunks import CODECS, MAX_CHUNKS, check_chunk, read_chunk_file
from .common import _check_dtype, _check_memory, _check_voxels, _label, _library_errors, _Parsed

_METADATA_FILES = (".zarray", ".zgroup", ".zattrs", ".zmetadata", "zarr.json")
_MAX_METADATA = 16 << 20
_V3_CODECS = {"GzipCodec": "gzip", "ZstdCodec": "zstd", "BloscCodec": "blosc"}
_ROW_VOXELS = 1 << 24  # voxels read per step (rounded up to whole rows of chunks)


def import_optional(module: str, package: str, fmt: str) -> Any:
    """Import an optional reader library; a missing one, or one that fails to import,
    becomes one :class:`CvrDependencyError` line naming the pip command."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise CvrDependencyError(
            f"reading {fmt} needs the Python package '{package}', which is not installed: "
            f"pip install {package}"
        ) from exc
    except Exception as exc:  # a broken install raises anything at import time
        text = " ".join(str(exc).split())[:160]
        raise CvrDependencyError(
            f"reading {fmt} needs the Python package '{package}', which failed to import "
            f"({type(exc).__name__}: {text}); reinstall it: pip install --force-reinstall "
            f"{package}"
        ) from exc


def _metadata(folder: Path, where: str) -> dict:
    """The JSON attributes of one store folder (v3 ``zarr.json`` attributes or v2
    ``.zattrs``), every metadata file there checked to be regular, bounded JSON first."""
    attrs: dict = {}
    for name in _METADATA_FILES:
        f = folder / name
        if not (f.exists() or f.is_symlink()):
            continue
        doc = loads_json(read_bounded(f, f"Zarr metadata file {name}", _MAX_METADATA), where)
        if not isinstance(doc, dict):
            raise CvrInputError(f"{where}: {name} does not hold a JSON object")
        if name == ".zattrs":
            attrs.update(doc)
        elif name == "zarr.json":
            attrs.update(doc.get("attributes") or {})
    return attrs


def _inner_folder(root: Path, inner: str, where: str) -> Path:
    parts = [p for p in inner.strip("/").split("/") if p]
    if any(p in (".", "..") or not re.fullmatch(r"[^\x00-\x1f]+", p) for p in parts):
        raise CvrInputError(f"{where}: inner path {shown(inner)[:80]!r} is not a store path")
    return root.joinpath(*parts)


def _multiscale(attrs: dict, where: str) -> dict | None:
    """The first ``multiscales`` entry of OME-Zarr attributes (v0.5 nests it in ``ome``)."""
    ome = attrs.get("ome") if isinstance(attrs.get("ome"), dict) else attrs
    scales = ome.get("multiscales")
    if scales is None:
        return None
    if not isinstance(scales, list) or not scales or not isinstance(scales[0], dict):
        raise CvrInputError(f"{where}: OME-Zarr 'multiscales' is not a list of objects")
    ms = scales[0]
    datasets = ms.get("datasets")
    if not isinstance(datasets, list) or not datasets or not isinstance(datasets[0], dict):
        raise CvrInputError(f"{where}: OME-Zarr multiscale has no 'datasets'")
    if not isinstance(datasets[0].get("path"), str):
        raise CvrInputError(f"{where}: OME-Zarr dataset 0 has no 'path'")
    return ms


def _axes(ms: dict, ndim: int, where: str) -> list[tuple[str, str, str]]:
    """(name, type, unit) per array axis of an OME-Zarr image."""
    axes = ms.get("axes", ["t", "c", "z", "y", "x"][-ndim:] if ndim <= 5 else None)
    if not isinstance(axes, list) or len(axes) != ndim:
        raise CvrInputError(f"{where}: OME-Zarr 'axes' do not match the {ndim}-D array")
    out = []
    for ax in axes:
        if isinstance(ax, str):
            ax = {"name": ax}
        if not isinstance(ax, dict) or not isinstance(ax.get("name"), str):
            raise CvrInputError(f"{where}: OME-Zarr axis {shown(str(ax))[:60]} has no name")
        name = ax["name"]
        guess = {"t": "time", "c": "channel"}.get(name.lower(), "space")
        kind = ax.get("type") if isinstance(ax.get("type"), str) else guess
        unit = ax.get("unit") if isinstance(ax.get("unit"), str) else ""
        out.append((name, kind, unit))
    return out


def _transform(transforms: Any, ndim: int, where: str) -> tuple[np.ndarray, np.ndarray]:
    """(scale, translation) of an OME-Zarr ``coordinateTransformations`` list."""
    scale, shift = np.ones(ndim), np.zeros(ndim)
    for t in transforms or []:
        kind = t.get("type") if isinstance(t, dict) else None
        key = {"scale": "scale", "translation": "translation"}.get(str(kind))
        if key is None:
            if kind == "identity":
                continue
            raise CvrInputError(
                f"{where}: OME-Zarr transformation {shown(str(kind))[:40]!r} is not supported "
                "(scale and translation are)"
            )
        values = t.get(key)
        try:
            arr = np.asarray(values, dtype=np.float64)
        except (TypeError, ValueError):
            arr = np.zeros(0)
        if arr.shape != (ndim,) or not np.isfinite(arr).all():
            raise CvrInputError(
                f"{where}: OME-Zarr {key} must be {ndim} finite numbers (one per axis), got "
                f"{shown(str(values))[:80]}"
            )
        if key == "scale":
            scale, shift = scale * arr, shift * arr
        else:
            shift = shift + arr
    return scale, shift


def _ome_selection(ms: dict, shape: tuple[int, ...], where: str) -> tuple[tuple, dict]:
    """The index taking t = 0 and c = 0, and the space axes' spacing, origin and units."""
    axes = _axes(ms, len(shape), where)
    index: list[Any] = []
    for (name, kind, _unit), n in zip(axes, shape, strict=True):
        if kind == "space":
            index.append(slice(None))
        elif n != 1:
            raise CvrInputError(
                f"{where}: OME-Zarr axis {shown(name)!r} ({kind}) has {n} entries; only one "
                f"time point and one channel form a volume (the array is {shape})"
            )
        else:
            index.append(0)
    space = [k for k, (_, kind, _) in enumerate(axes) if kind == "space"]
    if len(space) != 3:
        raise CvrInputError(
            f"{where}: OME-Zarr image has {len(space)} space axes; a volume needs 3"
        )
    scale, shift = _transform(ms["datasets"][0].get("coordinateTransformations"), len(shape), where)
    s2, t2 = _transform(ms.get("coordinateTransformations"), len(shape), where)
    scale, shift = scale * s2, shift * s2 + t2
    geo = {
        "spacing": [float(scale[k]) for k in space],
        "origin": [float(shift[k]) for k in space],
        "units": tuple(axes[k][2] for k in space),
        "axes": "".join(axes[k][0] for k in space),
    }
    return tuple(index), geo


def _codec_plan(arr: Any, where: str) -> tuple[str | None, bool]:
    """The one compressor of the chunks (None: none) and whether a CRC32C checksum ends them."""
    if getattr(arr, "shards", None) is not None:
        raise CvrInputError(f"{where}: sharded Zarr arrays are not supported")
    for f in arr.filters or ():
        if type(f).__name__ != "TransposeCodec":
            raise CvrInputError(
                f"{where}: Zarr filter {shown(type(f).__name__)} is not supported (no filters, "
                "or a transpose, are)"
            )
    names = []
    for c in arr.compressors or ():
        name = getattr(c, "codec_id", None) or _V3_CODECS.get(type(c).__name__)
        name = name or str(getattr(c, "codec_name", type(c).__name__)).removeprefix("numcodecs.")
        names.append("crc32c" if type(c).__name__ == "Crc32cCodec" else name)
    crc = bool(names) and names[-1] == "crc32c"
    names = names[:-1] if crc else names
    if len(names) > 1 or any(n not in CODECS for n in names):
        raise CvrInputError(
            f"{where}: Zarr codecs {', '.join(map(str, names))} are not supported (one of "
            f"{', '.join(CODECS)}, optionally with crc32c, is)"
        )
    return (names[0] if names else None), crc


def _check_chunks(arr: Any, folder: Path, where: str) -> None:
    """Every stored chunk of ``arr`` decodes to no more than its declared bytes."""
    codec, crc = _codec_plan(arr, where)
    grid = [math.ceil(s / c) for s, c in zip(arr.shape, arr.chunks, strict=True)]
    count = math.prod(grid)
    if count > MAX_CHUNKS:
        raise CvrInputError(
            f"{where}: the array has {count:,} chunks, more than the {MAX_CHUNKS:,} accepted"
        )
    decoded = math.prod(arr.chunks) * np.dtype(arr.dtype).itemsize
    for coords in np.ndindex(*grid):
        f = folder / arr.metadata.encode_chunk_key(coords)
        if not (f.exists() or f.is_symlink()):
            continue  # a missing chunk holds the fill value
        what = f"{where} chunk {'.'.join(map(str, coords))}"
        raw = read_chunk_file(f, decoded + 4 * crc, what)
        check_chunk(raw[:-4] if crc else raw, codec, decoded, what)


def _open(zarr: Any, root: Path, inner: str, where: str) -> tuple[Any, Path, dict | None]:
    """The array to read, its folder and the OME multiscale metadata (None: a plain array)."""
    folder = _inner_folder(root, inner, where) if inner else root
    if not folder.is_dir():
        raise CvrInputError(f"{where}: no array or group {shown(inner)!r} in the store")
    attrs = _metadata(folder, where)
    with _library_errors(root, "Zarr"):
        node = zarr.open(store=str(root), path=inner.strip("/") or None, mode="r")
    ms = _multiscale(attrs, where) if not hasattr(node, "shape") else None
    if ms is not None:
        path = ms["datasets"][0]["path"]
        folder = _inner_folder(folder, path, where)
        _metadata(folder, where)
        with _library_errors(root, "Zarr"):
            return node[path], folder, ms
    if hasattr(node, "shape"):
        return node, folder, None
    with _library_errors(root, "Zarr"):
        names = sorted(node.array_keys())
        volumes = [n for n in names if sum(s > 1 for s in node[n].shape) == 3]
    if len(volumes) != 1:
        listed = ", ".join(shown(n) for n in names[:8]) or "none"
        raise CvrInputError(
            f"{where}: the group holds {len(volumes)} 3-D arrays (arrays: {listed}); name one "
            "as STORE.zarr:/path/to/array"
        )
    _metadata(folder / volumes[0], where)
    with _library_errors(root, "Zarr"):
        return node[volumes[0]], folder / volumes[0], None


def _read_rows(arr: Any, index: tuple, where: str, root: Path) -> np.ndarray:
    """The selected 3-D array, read a row of chunks at a time along its first space axis."""
    space = [k for k, i in enumerate(index) if isinstance(i, slice)]
    shape = tuple(int(arr.shape[k]) for k in space)
    dtype = np.dtype(arr.dtype)
    n = math.prod(shape)
    _check_memory(n * dtype.itemsize, n, where)
    out = np.empty(shape, dtype=dtype.newbyteorder("="))
    rows = int(arr.chunks[space[0]])
    step = rows * max(1, _ROW_VOXELS // max(1, rows * shape[1] * shape[2]))
    with _library_errors(root, "Zarr"):
        for a in range(0, shape[0], step):
            sel = list(index)
            sel[space[0]] = slice(a, min(a + step, shape[0]))
            out[a : a + step] = arr[tuple(sel)]
    return out


def zarr_plan(path: Path, inner: str = "") -> tuple[Any, tuple, list, list, dict]:
    """What reading a Zarr store (v2 or v3) or OME-Zarr image takes, nothing decoded yet:
    the zarr array, the index selecting its 3-D volume (t = 0, c = 0; ints drop axes), the
    volume's spacing and origin (array order, the axes' unit) and the Volume meta."""
    zarr = import_optional("zarr", "zarr", "Zarr stores")
    where = f"{_label(path)} (Zarr)"
    if not hasattr(getattr(zarr, "Array", None), "compressors"):
        raise CvrDependencyError(
            f"reading Zarr stores needs zarr 3 or later (found {getattr(zarr, '__version__', '?')})"
            ": pip install --upgrade zarr"
        )
    arr, folder, ms = _open(zarr, path, inner, where)
    shape = tuple(int(s) for s in arr.shape)
    _check_voxels(shape, where)
    _check_dtype(np.dtype(arr.dtype), where)
    meta: dict[str, Any] = {"zarr_format": int(arr.metadata.zarr_format), "folder": folder}
    if inner:
        meta["inner_path"] = inner
    if ms is not None:
        index, geo = _ome_selection(ms, shape, where)
        meta.update(ome_axes=geo["axes"], units=geo["units"])
        return arr, index, geo["spacing"], geo["origin"], meta
    index = tuple(slice(None) for _ in shape)
    if len(shape) != 3:
        keep = [k for k, s in enumerate(shape) if s > 1]
        if len(keep) != 3:
            raise CvrInputError(
                f"{where}: the array has shape {shape}; a volume needs 3 axes longer than 1"
            )
        index = tuple(slice(None) if k in keep else 0 for k in range(len(shape)))
    meta["spacing_source"] = "default"
    return arr, index, [1.0, 1.0, 1.0], [0.0, 0.0, 0.0], meta


def _read_zarr(path: Path, inner: str = "") -> _Parsed:
    """A Zarr store (v2 or v3) or OME-Zarr image as an in-memory array with its geometry
    (see the module docstring); ``inner`` names an array or image inside the store."""
    arr, index, spacing, origin, meta = zarr_plan(path, inner)
    where = f"{_label(path)} (Zarr)"
    _check_chunks(arr, meta.pop("folder"), where)
    data = _read_rows(arr, index, where, path)
    return _Parsed(data, spacing, origin, meta)
