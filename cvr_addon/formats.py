"""File types the importer accepts and the names it derives from a path (no bpy)."""

from __future__ import annotations

from pathlib import Path

from ._core import core_module

__all__ = [
    "CVR_SUFFIX",
    "IMPORT_SUFFIXES",
    "RAW_SUFFIXES",
    "filter_glob",
    "file_handler_extensions",
    "full_suffix",
    "is_cvr_path",
    "is_raw_path",
    "volume_name",
]

CVR_SUFFIX = ".cvr"
# Headerless voxel dumps (core.io.formats' "headerless raw" format): the shape,
# dtype and byte order come from the operator's settings.
RAW_SUFFIXES: tuple[str, ...] = (".raw", ".bin", ".dat")
# Everything core.io.formats reads, plus already compressed .cvr files.
IMPORT_SUFFIXES: tuple[str, ...] = (
    CVR_SUFFIX,
    *core_module("io.formats").SUPPORTED_EXTENSIONS,
)


def full_suffix(path: str | Path) -> str:
    """Lower-case suffix, including a compression suffix: ``"a/b.NII.gz"`` -> ``".nii.gz"``."""
    name = Path(path).name.lower()
    for suffix in sorted(IMPORT_SUFFIXES, key=len, reverse=True):
        if name.endswith(suffix) and len(name) > len(suffix):
            return suffix
    return Path(name).suffix


def is_cvr_path(path: str | Path) -> bool:
    """True for an already compressed ``.cvr`` file (loaded as it is, never re-encoded)."""
    return full_suffix(path) == CVR_SUFFIX


def is_raw_path(path: str | Path) -> bool:
    """True for a headerless voxel file, which needs a shape and dtype to be read."""
    return full_suffix(path) in RAW_SUFFIXES


def volume_name(path: str | Path) -> str:
    """Object name for a volume file: its name without the (full) suffix."""
    name = Path(path).name
    suffix = full_suffix(path)
    stem = name[: len(name) - len(suffix)] if suffix else name
    return stem or "Volume"


def filter_glob() -> str:
    """File-browser filter, e.g. ``"*.cvr;*.nrrd;..."``."""
    return ";".join(f"*{s}" for s in IMPORT_SUFFIXES)


def file_handler_extensions() -> str:
    """Extensions for ``bpy.types.FileHandler.bl_file_extensions`` (``".cvr;.nrrd;..."``)."""
    return ";".join(IMPORT_SUFFIXES)
