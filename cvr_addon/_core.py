"""Locate the ``core`` package next to ``cvr_addon``, wherever the add-on is installed.

Installed as a Blender extension, the package tree is
``bl_ext.<repository>.cvr.{core, cvr_addon}``; imported from a source checkout
it is the top-level ``core`` and ``cvr_addon``.  The sibling is found from this
module's ``__package__``, so no repository name is ever hard-coded, and every
other module of the add-on reaches the core only through :func:`core_module`.
"""

from __future__ import annotations

import importlib
from types import ModuleType

__all__ = ["core_package_name", "core_module"]


def core_package_name() -> str:
    """Dotted name of the ``core`` package that sits beside this ``cvr_addon`` package."""
    parent = (__package__ or "").rpartition(".")[0]
    return f"{parent}.core" if parent else "core"


def core_module(name: str = "") -> ModuleType:
    """Import ``core`` (``name=""``) or a submodule, e.g. ``core_module("render.camera")``.

    Submodules are imported on demand so that the add-on registers even while a
    core module it only needs for one operation is missing or broken; the error
    then surfaces when that operation runs.
    """
    full = core_package_name()
    if name:
        full = f"{full}.{name}"
    return importlib.import_module(full)
