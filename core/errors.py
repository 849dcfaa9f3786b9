"""Exception types of the CVR core.

Every error the core raises on bad input, bad settings or a damaged file is a
:class:`CvrError` (or a subclass), carrying a message a user can act on.  The
CLI and the Blender add-on turn these into one line or an operator report.
"""

from __future__ import annotations

__all__ = [
    "CvrError",
    "CvrInputError",
    "CvrSettingsError",
    "CvrFormatError",
    "CvrDependencyError",
    "CvrCancelled",
    "AtomicWriteError",
]


class CvrError(Exception):
    """Base class of every error raised deliberately by ``core``."""


class CvrInputError(CvrError, ValueError):
    """The input volume or file cannot be used (missing, unknown format, NaN, bad shape)."""


class CvrSettingsError(CvrError, ValueError):
    """A parameter is out of range or settings contradict each other."""


class CvrFormatError(CvrError):
    """A ``.cvr`` (or other) file is corrupt, truncated, hostile or of an unknown version."""


class CvrDependencyError(CvrError, ImportError):
    """An optional package needed for this file type or feature is not installed."""


class CvrCancelled(CvrError):
    """A long operation was cancelled through its ``cancel`` callback; nothing was produced."""


class AtomicWriteError(CvrSettingsError, OSError):
    """An output file could not be written; the file it would replace is untouched.

    Also an :class:`OSError`, so callers that handle operating-system errors keep working.
    """
