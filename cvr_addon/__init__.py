"""CVR Blender add-on: import, store and show compressed volumes.

This package is importable without Blender (its pure helpers are tested that
way); everything that needs ``bpy`` is imported by :func:`register`.  Inside an
installed extension it sits beside ``core`` and reaches it through
:mod:`cvr_addon._core`.
"""

from __future__ import annotations

import importlib.util
import sys

__all__ = ["register", "unregister", "numpy_problem", "MissingDependency"]


class MissingDependency(ImportError):
    """A package the add-on needs is not installed in Blender's Python."""


def numpy_problem(executable: str | None = None) -> str | None:
    """What to tell the user when NumPy cannot be imported in this Python, or None.

    ``executable`` is the Python that Blender runs (default ``sys.executable``); the
    message names the command that installs NumPy for it.
    """
    try:
        if importlib.util.find_spec("numpy") is not None:
            return None
    except (ImportError, ValueError):
        pass
    python = executable or sys.executable or "python3"
    return (
        "CVR needs NumPy, which this Blender's Python does not have: install it with "
        f'"{python}" -m pip install numpy (or your system\'s package, e.g. python3-numpy), '
        "then restart Blender and enable the extension again"
    )


def register() -> None:
    """Register every class, ``Object.cvr`` and the File > Import entry (all or nothing).

    Without NumPy nothing is registered and :class:`MissingDependency` says how to
    install it.
    """
    problem = numpy_problem()
    if problem:
        print(f"CVR: {problem}", file=sys.stderr)
        raise MissingDependency(problem)
    from . import registration

    registration.register()


def unregister() -> None:
    """Undo :func:`register`."""
    from . import registration

    registration.unregister()
