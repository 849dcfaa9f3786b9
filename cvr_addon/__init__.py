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
        spec = importlib.util.find_spec("numpy")
    except (ImportError, ValueError):
        spec = None
    # A namespace package (a stray, empty "numpy" folder on the path) has no origin.
    if spec is not None and spec.origin is not None:
        return None
    python = executable or sys.executable or "python3"
    if python.startswith(("/usr/bin/", "/bin/")):  # a distribution's Blender: its own Python
        how = (
            "install your distribution's package (Debian, Ubuntu: sudo apt install "
            "python3-numpy; Fedora: sudo dnf install python3-numpy; Arch: sudo pacman -S "
            "python-numpy)"
        )
    else:
        how = (
            f'install it with "{python}" -m pip install numpy (or your system\'s package, '
            "e.g. python3-numpy)"
        )
    return (
        f"CVR needs NumPy, which this Blender's Python does not have: {how}, "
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
