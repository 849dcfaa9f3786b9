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
    "UNIT_ITEMS",
    "MILLIMETRE_SUFFIXES",
    "metres_per_unit",
    "unit_scale",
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


# Formats whose spacing is in millimetres by their specification (NRRD as used for
# medical data, NIfTI); an OME-TIFF's spacing is converted to millimetres by the reader,
# but a plain TIFF's unit is not known, so TIFF is taken as stored.
MILLIMETRE_SUFFIXES: tuple[str, ...] = (".nrrd", ".nhdr", ".nii", ".nii.gz", ".hdr")

#: Import unit choices ``(KEY, label, description)``: what one unit of the file's voxel
#: spacing is in the scene.
UNIT_ITEMS = [
    (
        "AUTO",
        "Automatic",
        "Millimetres for NRRD and NIfTI files, whose spacing is in millimetres; as stored "
        "for the others (.npy, raw, .cvr, MRC, TIFF)",
    ),
    ("MILLIMETRE", "Millimetres", "One unit of spacing is 1 mm (0.001 m)"),
    ("MICROMETRE", "Micrometres", "One unit of spacing is 1 \u00b5m (0.000001 m)"),
    ("METRE", "Metres", "One unit of spacing is 1 m"),
    ("AS_STORED", "As Stored", "One unit of spacing is one scene unit"),
]
_METRES = {"MILLIMETRE": 1e-3, "MICROMETRE": 1e-6, "METRE": 1.0}


def metres_per_unit(unit: str, path: str | Path) -> float | None:
    """Metres per unit of the file's spacing for import ``unit`` (a :data:`UNIT_ITEMS` key),
    or None for "as stored"; ``AUTO`` decides by the file's suffix."""
    if unit == "AUTO":
        unit = "MILLIMETRE" if full_suffix(path) in MILLIMETRE_SUFFIXES else "AS_STORED"
    if unit == "AS_STORED":
        return None
    if unit not in _METRES:
        keys = ", ".join(k for k, _l, _d in UNIT_ITEMS)
        raise core_module("errors").CvrSettingsError(f"unit must be one of {keys}, got {unit!r}")
    return _METRES[unit]


def unit_scale(unit: str, path: str | Path, scene_unit_length: float = 1.0) -> float:
    """Scene units per unit of spacing: metres per unit over the scene's unit scale
    (``scene.unit_settings.scale_length``, metres per scene unit); 1.0 for "as stored"."""
    metres = metres_per_unit(unit, path)
    if metres is None:
        return 1.0
    if not scene_unit_length > 0:
        scene_unit_length = 1.0
    return metres / scene_unit_length
