"""What every volume reader shares: header checks, the parsed result and its finishing.

Checks made before anything is allocated: a declared shape must be positive with
at most :data:`MAX_VOXELS` voxels (:func:`_check_voxels`), values real numeric
scalars (:func:`_check_dtype`), data beyond 3-D only singleton axes
(:func:`_spatial_axes`), and a volume held in memory no larger than the process
can still get (:func:`_check_memory`, from :func:`core.files.guards.memory_headroom`).
A reader returns a :class:`_Parsed` (data and per-axis geometry in array order);
:func:`_finish` squeezes it to 3-D, defaults invalid spacing to 1.0 and converts it
with :func:`core.volume.as_volume`.  Optional reader libraries are imported only
when a file of their format is read (:func:`_import`); their exceptions, warnings
and log records become one-line :class:`~core.errors.CvrInputError` messages
naming the file and the format (:func:`_library_errors`, :func:`_plain_errors`).
"""

from __future__ import annotations

import importlib
import logging
import math
import os
import re
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ..errors import CvrDependencyError, CvrError, CvrInputError, CvrSettingsError
from ..files.guards import memory_headroom, shown
from ..volume import Volume, as_volume

MAX_VOXELS: int = 2**34
"""Largest voxel count a header may declare (16 Gi voxels = 64 GiB as float32)."""


_MAX_SKIP_BYTES = 2**28  # compressed bytes inflated only to be skipped (extensions, byte skip)


def natural_sort_key(name: str | os.PathLike) -> tuple:
    """Sort key ordering embedded numbers by value: ``"s2.tif"`` before ``"s10.tif"``.

    Parameters
    ----------
    name : str or path-like
        File name or path.

    Returns
    -------
    tuple
        ``(parts, name)`` where ``parts`` alternates case-folded text and
        integers; the raw string breaks ties (``"s01"`` vs ``"s1"``).
    """
    s = os.fspath(name)
    parts = re.split(r"([0-9]+)", s)
    key = tuple(int(p) if i % 2 else p.casefold() for i, p in enumerate(parts))
    return key, s


def _import(module: str, package: str, fmt: str) -> Any:
    """Import an optional reader library or raise :class:`CvrDependencyError`."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise CvrDependencyError(
            f"reading {fmt} files needs the Python package '{package}', which is not "
            f"installed: pip install {package}"
        ) from exc


def _one_line(exc: BaseException) -> str:
    text = shown(" ".join(str(exc).split())) or type(exc).__name__
    return text if len(text) <= 240 else text[:237] + "..."


def _label(path: Path) -> str:
    """The file's name as one printable line, for messages."""
    return shown(path.name)


_QUIET_LOGGERS = ("tifffile", "nibabel", "nrrd", "mrcfile")


@contextmanager
def _quiet() -> Iterator[None]:
    """Silence warnings and log records while a file is read: the outcome is a volume or
    one error, never lines printed before it."""
    logs = [logging.getLogger(name) for name in _QUIET_LOGGERS]
    levels = [log.level for log in logs]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for log in logs:
            log.setLevel(logging.CRITICAL + 1)
        try:
            yield
        finally:
            for log, level in zip(logs, levels, strict=True):
                log.setLevel(level)


@contextmanager
def _plain_errors() -> Iterator[None]:
    """Quiet reading, and every :class:`CvrError` message kept to one printable line (a
    file name may hold a newline)."""
    try:
        with _quiet():
            yield
    except CvrError as exc:
        text = str(exc)
        if text.isprintable():
            raise
        raise type(exc)(shown(text)) from exc


@contextmanager
def _library_errors(path: Path, fmt: str) -> Iterator[None]:
    """Turn a third-party parser's exception into a one-line :class:`CvrInputError`."""
    try:
        with _quiet():
            yield
    except (CvrError, MemoryError):
        raise
    except FileNotFoundError as exc:
        raise CvrInputError(f"file not found: {shown(exc.filename or path)}") from exc
    except Exception as exc:  # the libraries raise many unrelated types on bad files
        raise CvrInputError(
            f"cannot read {_label(path)} as {fmt} (corrupt or not a {fmt} file): "
            f"{type(exc).__name__}: {_one_line(exc)}"
        ) from exc


def _gib(nbytes: float) -> str:
    return f"{nbytes / 2**30:.1f} GiB"


def _check_memory(nbytes: int, voxels: int, where: str) -> None:
    """Refuse a volume held in memory (``nbytes`` as stored, then ``voxels`` float32 values)
    that needs more than this process can still allocate."""
    need = int(nbytes) + 4 * int(voxels)
    room = memory_headroom()
    if room is not None and need > room:
        raise CvrInputError(
            f"{where}: reading this volume needs about {_gib(need)} of memory ({int(nbytes):,} "
            f"bytes of data + float32 copy), more than the {_gib(room)} available"
        )


def _check_voxels(shape: Sequence[int], where: str) -> None:
    """Refuse a declared shape that is negative, empty or larger than :data:`MAX_VOXELS`."""
    dims = [int(s) for s in shape]
    if any(s < 0 for s in dims):
        raise CvrInputError(f"{where}: header declares a negative size {tuple(dims)}")
    if any(s == 0 for s in dims):
        raise CvrInputError(f"{where}: header declares an empty axis: shape {tuple(dims)}")
    n = math.prod(dims)
    if n > MAX_VOXELS:
        raise CvrInputError(
            f"{where}: header declares shape {tuple(dims)} = {n:,} voxels, more than the "
            f"limit MAX_VOXELS = 2**34 = {MAX_VOXELS:,}; the header is probably corrupt"
        )


def _check_dtype(dtype: np.dtype, where: str) -> None:
    """Accept only real numeric scalars (bool, int, uint, float)."""
    dtype = np.dtype(dtype)
    if dtype.kind not in "biuf":
        what = {"c": "complex", "V": "structured/multi-channel", "O": "Python object"}.get(
            dtype.kind, "non-numeric"
        )
        raise CvrInputError(
            f"{where}: values of dtype {dtype} ({what}) are not supported; a volume must "
            "hold real integer or floating-point scalars"
        )


def _spatial_axes(shape: Sequence[int], where: str) -> tuple[int, ...]:
    """Indices of the axes that make up the 3-D volume; extra axes must be singletons."""
    shape = tuple(int(s) for s in shape)
    if len(shape) == 3:
        return (0, 1, 2)
    if len(shape) < 3:
        raise CvrInputError(
            f"{where}: data is {len(shape)}-D with shape {shape}; a volume must be 3-D "
            "(for a stack of 2-D slices give their directory or a glob pattern)"
        )
    keep = tuple(k for k, s in enumerate(shape) if s != 1)
    if len(keep) > 3:
        raise CvrInputError(
            f"{where}: data is {len(shape)}-D with shape {shape}; only a single-channel 3-D "
            "volume is supported (extra axes are accepted only when they have length 1)"
        )
    if len(keep) < 3:
        raise CvrInputError(
            f"{where}: data is {len(shape)}-D with shape {shape}, of which only {len(keep)} "
            "axes are longer than 1; data with more than 3 axes is read as a volume only when "
            "exactly 3 of them are (a 3-D file may have axes of length 1)"
        )
    return keep


class _Parsed(NamedTuple):
    """What a format reader hands to :func:`_finish` (all per-axis lists in array order)."""

    data: np.ndarray
    spacing: list[float]
    origin: list[float]
    meta: dict
    directions: np.ndarray | None = None  # (ndim, 3) world direction per array axis, or None
    world_origin: np.ndarray | None = None  # (3,) world position of voxel 0
    source_dtype: str | None = None  # when the array's dtype is not the stored one


def _finish(
    parsed: _Parsed,
    path: Path,
    fmt: str,
    nan_policy: str,
    spacing: tuple[float, float, float] | None,
    name: str | None = None,
) -> Volume:
    """Squeeze to 3-D, check dtype, convert with :func:`as_volume`, attach geometry + meta.

    ``name`` (default ``path.name``) becomes ``Volume.source``.
    """
    name = name or path.name
    where = f"{name} ({fmt})"
    data = parsed.data
    keep = _spatial_axes(data.shape, where)
    if data.ndim != 3:
        data = data.reshape(tuple(data.shape[k] for k in keep))
    _check_dtype(data.dtype, where)
    sp = [float(parsed.spacing[k]) for k in keep]
    org = [float(parsed.origin[k]) for k in keep]
    meta = {"format": fmt, "path": str(path.absolute()), **parsed.meta}
    defaulted = [not (math.isfinite(s) and s > 0) for s in sp]
    sp = [1.0 if bad else s for s, bad in zip(sp, defaulted, strict=True)]
    org = [o if math.isfinite(o) else 0.0 for o in org]
    meta.setdefault("spacing_source", "default" if any(defaulted) else "file")
    if parsed.directions is not None and parsed.world_origin is not None:
        dirs = np.asarray(parsed.directions, dtype=np.float64)[list(keep)]
        w0 = np.asarray(parsed.world_origin, dtype=np.float64)
        if dirs.shape == (3, 3) and np.isfinite(dirs).all() and np.isfinite(w0).all():
            m = np.eye(4)
            m[:3, :3] = dirs.T  # column k = world step of array axis k
            m[:3, 3] = w0
            meta["index_to_world"] = tuple(tuple(float(v) for v in row) for row in m)
    if spacing is not None:
        sp = list(spacing)
        meta["spacing_source"] = "user"
    vol = as_volume(data, tuple(sp), tuple(org), source=name, nan_policy=nan_policy)
    changes: dict[str, Any] = {"meta": meta}
    if parsed.source_dtype is not None:
        changes["source_dtype"] = parsed.source_dtype
    return replace(vol, **changes)


def _projected_origin(directions: np.ndarray, world_origin: np.ndarray) -> list[float]:
    """``origin[k] = o . d_k / |d_k|`` per axis (0 where the direction is unknown)."""
    d = np.asarray(directions, dtype=np.float64)
    o = np.asarray(world_origin, dtype=np.float64)
    norms = np.linalg.norm(d, axis=1)
    ok = np.isfinite(norms) & (norms > 0) & np.isfinite(o).all()
    proj = np.zeros(d.shape[0])
    if ok.any():
        proj[ok] = (d[ok] @ o) / norms[ok]
    return proj.tolist()


def _check_nan_policy(nan_policy: str) -> None:
    if nan_policy not in ("raise", "zero"):
        raise CvrSettingsError(f"unknown nan_policy {nan_policy!r} (use 'raise' or 'zero')")


def _check_spacing(spacing: Any) -> tuple[float, float, float] | None:
    if spacing is None:
        return None
    try:
        sp = tuple(float(s) for s in spacing)
    except (TypeError, ValueError):
        sp = ()
    if len(sp) != 3 or not all(math.isfinite(s) and s > 0 for s in sp):
        raise CvrSettingsError(f"spacing must be 3 positive finite numbers, got {spacing!r}")
    return sp  # type: ignore[return-value]
