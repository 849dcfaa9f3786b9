"""Guards for every file the core reads or writes, and for untrusted JSON.

The core opens files that users, scripts and ``.blend`` files name.  Each such
path goes through one of these checks first, so that hostile or careless paths
fail in one line and in bounded time and memory:

* :func:`regular_input` -- the path names an existing *regular* file (not a
  folder, FIFO, socket or device, which could block or never end), optionally of
  at most ``max_bytes``.
* :func:`read_bounded` -- the whole of such a file as bytes.
* :func:`output_target` -- the path may be replaced by a new regular file: it is
  not a folder, device, FIFO or socket, and it is none of the command's inputs.
  A symbolic link is followed deliberately: the file it points to is replaced and
  the link stays.
* :func:`distinct_outputs` -- the outputs of one command name different files.
* :func:`loads_json` -- JSON parsed with a bound on nesting depth and on the
  digits of an integer, so a small file cannot exhaust the stack or the CPU.
"""

from __future__ import annotations

import json
import os
import stat
from collections.abc import Iterable

from .errors import CvrFormatError, CvrInputError, CvrSettingsError

__all__ = [
    "JSON_MAX_DEPTH",
    "JSON_MAX_INT_DIGITS",
    "distinct_outputs",
    "loads_json",
    "output_target",
    "read_bounded",
    "regular_input",
    "shown",
]

JSON_MAX_DEPTH = 32
"""Deepest nesting of arrays and objects accepted in a header or table file."""

JSON_MAX_INT_DIGITS = 40
"""Longest integer literal accepted in JSON (a 128-bit integer has 39 digits)."""


def shown(path: str | os.PathLike) -> str:
    """``path`` as one printable line (newlines and other control characters escaped)."""
    text = os.fspath(path)
    if isinstance(text, bytes):
        text = os.fsdecode(text)
    if text.isprintable():
        return text
    return repr(text)[1:-1]


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def regular_input(
    path: str | os.PathLike, what: str = "file", max_bytes: int | None = None
) -> os.stat_result:
    """Check that ``path`` is an existing regular file (symbolic links followed).

    Parameters
    ----------
    path : str or path-like
    what : str
        How the message names the file, e.g. ``"volume file"``.
    max_bytes : int, optional
        Largest size accepted, in bytes.

    Returns
    -------
    os.stat_result
        The file's status (``st_size`` is its size in bytes).

    Raises
    ------
    CvrInputError
        Missing, not a regular file, unreadable, or larger than ``max_bytes``.
    """
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise CvrInputError(f"{what} not found: {shown(path)}") from None
    except OSError as exc:
        raise CvrInputError(f"cannot open {what} {shown(path)}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise CvrInputError(f"{what} {shown(path)} is {_kind(st.st_mode)}, not a regular file")
    if max_bytes is not None and st.st_size > max_bytes:
        raise CvrInputError(
            f"{what} {shown(path)} is {st.st_size} bytes, more than the {max_bytes} accepted"
        )
    return st


def read_bounded(path: str | os.PathLike, what: str = "file", max_bytes: int = 1 << 24) -> bytes:
    """The bytes of the regular file ``path``, refusing one larger than ``max_bytes``.

    The read itself is bounded too, so a file that grows after the check cannot
    make it unbounded.
    """
    regular_input(path, what, max_bytes)
    try:
        with open(path, "rb") as fh:
            data = fh.read(max_bytes + 1)
    except OSError as exc:
        raise CvrInputError(f"cannot read {what} {shown(path)}: {exc.strerror}") from None
    if len(data) > max_bytes:
        raise CvrInputError(f"{what} {shown(path)} is larger than the {max_bytes} bytes accepted")
    return data


def _same_file(a: str, b: str) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def output_target(path: str | os.PathLike, inputs: Iterable[str | os.PathLike] = ()) -> str:
    """The absolute file that writing ``path`` will create or replace, after checks.

    A symbolic link is resolved: the file it points to is the one replaced.

    Raises
    ------
    CvrSettingsError
        The path is a folder, device, FIFO or socket, its folder does not exist, or it
        names one of ``inputs`` (which the write would destroy).
    """
    dest = os.path.realpath(os.path.abspath(os.fspath(path)))
    try:
        st = os.stat(dest)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise CvrSettingsError(f"cannot write {shown(path)}: {exc.strerror}") from None
    if st is not None and not stat.S_ISREG(st.st_mode):
        what = _kind(st.st_mode)
        if stat.S_ISDIR(st.st_mode):
            raise CvrSettingsError(f"output path {shown(path)} is a folder; give a file name")
        raise CvrSettingsError(
            f"output path {shown(path)} is {what}; outputs are written only as regular files"
        )
    folder = os.path.dirname(dest)
    if not os.path.isdir(folder):
        raise CvrSettingsError(f"output folder {shown(folder)} does not exist; create it first")
    if st is not None:
        for src in inputs:
            if _same_file(dest, os.fspath(src)):
                raise CvrSettingsError(
                    f"output path {shown(path)} is the input {shown(src)}; "
                    "writing it would destroy the input"
                )
    return dest


def distinct_outputs(paths: Iterable[str | os.PathLike | None]) -> None:
    """Refuse two outputs of one command that name the same file (after resolving links)."""
    seen: dict[str, str] = {}
    for p in paths:
        if p is None:
            continue
        key = os.path.realpath(os.path.abspath(os.fspath(p)))
        if key in seen:
            raise CvrSettingsError(
                f"two outputs name the same file {shown(p)} ({shown(seen[key])}); "
                "give each output its own path"
            )
        seen[key] = os.fspath(p)


def _bounded_int(text: str) -> int:
    digits = len(text.lstrip("-"))
    if digits > JSON_MAX_INT_DIGITS:
        raise ValueError(f"an integer of {digits} digits (at most {JSON_MAX_INT_DIGITS})")
    return int(text)


def _depth(text: str) -> int:
    """Deepest nesting of ``[``/``{`` outside strings, in one pass over the text."""
    depth = deepest = 0
    in_str = escaped = False
    for ch in text:  # a linear scan of a header bounded by the caller's size check
        if in_str:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_str = False
        elif ch == '"':
            in_str = True
        elif ch in "[{":
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > JSON_MAX_DEPTH:
                    return deepest
        elif ch in "]}":
            depth -= 1
    return deepest


def loads_json(text: str | bytes, what: str = "JSON"):
    """Parse untrusted JSON, refusing deep nesting, huge integers and NaN/Infinity.

    Raises
    ------
    CvrFormatError
        Not valid UTF-8 / JSON, nested deeper than :data:`JSON_MAX_DEPTH`, an integer of
        more than :data:`JSON_MAX_INT_DIGITS` digits, or a ``NaN``/``Infinity`` literal.
    """
    if isinstance(text, bytes | bytearray | memoryview):
        try:
            text = bytes(text).decode("utf-8")
        except UnicodeDecodeError:
            raise CvrFormatError(f"{what} is not UTF-8 text") from None
    if _depth(text) > JSON_MAX_DEPTH:
        raise CvrFormatError(f"{what} is nested deeper than {JSON_MAX_DEPTH} levels")

    def _no_constant(name: str):
        raise ValueError(f"{name} is not a JSON number")

    try:
        return json.loads(text, parse_int=_bounded_int, parse_constant=_no_constant)
    except json.JSONDecodeError as exc:
        raise CvrFormatError(f"{what} is not valid JSON ({exc})") from None
    except (ValueError, RecursionError) as exc:
        raise CvrFormatError(f"{what} is not acceptable JSON: {exc}") from None
