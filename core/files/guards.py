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
* :func:`output_targets` -- all of a command's outputs checked together before it
  starts work, so a bad second output does not cost the work of the first.
* :func:`loads_json` -- JSON parsed with a bound on nesting depth and on the
  digits of an integer, so a small file cannot exhaust the stack or the CPU.
* :func:`decompressed` and :class:`BoundedReader` -- a gzip/bzip2 stream inflated
  piece by piece, never past the size its header declares, and refused when it holds
  more (a small compressed file cannot inflate to gigabytes).
* :func:`memory_headroom` -- how much memory an allocation may still take, so a
  reader can refuse a declared size up front instead of running out of memory.
"""

from __future__ import annotations

import json
import os
import re
import stat
from collections.abc import Iterable
from typing import Any, BinaryIO

import numpy as np

from ..errors import CvrFormatError, CvrInputError, CvrSettingsError

__all__ = [
    "BoundedReader",
    "JSON_MAX_DEPTH",
    "JSON_MAX_INT_DIGITS",
    "decompressed",
    "distinct_outputs",
    "loads_json",
    "memory_headroom",
    "output_target",
    "output_targets",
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
    except ValueError:  # a NUL byte, which no file name can hold
        raise CvrInputError(f"{what} {shown(path)} is not a valid file name") from None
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


def output_targets(
    paths: Iterable[str | os.PathLike | None],
    inputs: Iterable[str | os.PathLike | None] = (),
) -> list[str]:
    """Check every output of one command before it reads or computes anything.

    The outputs (``None`` entries, options not given, are skipped) must name different
    files (:func:`distinct_outputs`), each must pass :func:`output_target` against every
    input, and each folder must be writable by this process.

    Returns
    -------
    list of str
        The absolute files the outputs will create or replace, in order.

    Raises
    ------
    CvrSettingsError
        The first output that fails one of these checks, named in one line.
    """
    given = [p for p in paths if p is not None]
    sources = [s for s in inputs if s is not None]
    distinct_outputs(given)
    targets = []
    for p in given:
        dest = output_target(p, sources)
        folder = os.path.dirname(dest)
        if not os.access(folder, os.W_OK | os.X_OK):
            raise CvrSettingsError(
                f"cannot write {shown(p)}: the folder {shown(folder)} is not writable "
                "(permissions or a read-only file system)"
            )
        targets.append(dest)
    return targets


def _bounded_int(text: str) -> int:
    digits = len(text.lstrip("-"))
    if digits > JSON_MAX_INT_DIGITS:
        raise ValueError(f"an integer of {digits} digits (at most {JSON_MAX_INT_DIGITS})")
    return int(text)


_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"', re.DOTALL)
_OPEN_CLOSE = np.zeros(256, np.int8)
_OPEN_CLOSE[[ord("["), ord("{")]] = 1
_OPEN_CLOSE[[ord("]"), ord("}")]] = -1


def _depth(text: str) -> int:
    """Deepest nesting of ``[``/``{`` outside strings (the strings blanked by one regex,
    then a running sum of +1 per opening and -1 per closing bracket)."""
    bare = _JSON_STRING.sub('""', text).encode("utf-8", "surrogatepass")
    if not bare:
        return 0
    steps = _OPEN_CLOSE[np.frombuffer(bare, np.uint8)]
    return max(0, int(np.cumsum(steps, dtype=np.int64).max()))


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


# --------------------------------------------------------------------------- bounded streams

_PIECE = 1 << 24
"""Largest piece one read asks of a decompressor (16 MiB), so no read holds two copies."""


def decompressed(fh: BinaryIO, codec: str) -> BinaryIO:
    """A reader of the ``codec`` (``"gzip"`` or ``"bzip2"``) stream starting at ``fh``'s position.

    Both readers inflate at most ``n`` bytes per ``read(n)`` (the standard library passes
    ``max_length`` to the decompressor), so wrapping one in :class:`BoundedReader` bounds
    the output by what the caller asks for, not by what the stream holds.
    """
    if codec == "gzip":
        import gzip

        return gzip.GzipFile(fileobj=fh, mode="rb")
    if codec == "bzip2":
        import bz2

        return bz2.BZ2File(fh, mode="rb")
    raise ValueError(f"unknown codec {codec!r}")


class BoundedReader:
    """Read a stream in pieces, never more than ``limit`` bytes in all.

    ``what`` names the data in messages (e.g. ``"v.nrrd (NRRD)"``); ``limit`` is the
    number of bytes its header declares (``None``: not known yet; set it once it is).
    Errors of the underlying decompressor become :class:`CvrInputError`.
    """

    def __init__(self, stream: BinaryIO, what: str, limit: int | None = None) -> None:
        self.stream = stream
        self.what = what
        self.limit = limit
        self.done = 0

    def _call(self, fn: Any, arg: Any) -> Any:
        import lzma
        import zlib

        try:
            return fn(arg)
        except (OSError, EOFError, zlib.error, lzma.LZMAError) as exc:
            raise CvrInputError(f"{self.what}: the data is corrupt or truncated ({exc})") from None

    def _room(self, n: int) -> int:
        if self.limit is not None and self.done + n > self.limit:
            raise CvrInputError(
                f"{self.what}: reading past the {self.limit:,} bytes the header declares"
            )
        return n

    def read(self, n: int) -> bytes:
        """Up to ``n`` bytes (fewer only at the end of the stream)."""
        parts = []
        n = self._room(n)
        while n > 0:
            piece = self._call(self.stream.read, min(n, _PIECE))
            if not piece:
                break
            parts.append(piece)
            self.done += len(piece)
            n -= len(piece)
        return b"".join(parts)

    def readinto(self, buf: Any) -> int:
        """Fill ``buf`` (any writable buffer) as far as the stream goes; the bytes stored."""
        view = memoryview(buf).cast("B")
        self._room(len(view))
        got = 0
        while got < len(view):
            n = self._call(self.stream.readinto, view[got : got + _PIECE])
            if not n:
                break
            got += n
        self.done += got
        return got

    def fill(self, buf: Any) -> None:
        """Fill ``buf`` exactly; refuse a stream that ends first."""
        got = self.readinto(buf)
        need = memoryview(buf).nbytes
        if got < need:
            total = self.limit if self.limit is not None else self.done - got + need
            raise CvrInputError(
                f"{self.what}: the data ends after {self.done:,} of the {total:,} bytes the "
                "header declares; the file is truncated or its header is corrupt"
            )

    def take(self, n: int, buf: bytearray) -> None:
        """Append exactly ``n`` bytes to ``buf``, which grows only as the stream delivers (a
        short stream costs what it holds, not what its header claims); refuse a short one."""
        self._room(n)
        end = len(buf) + n
        while len(buf) < end:
            piece = self.read(min(end - len(buf), _PIECE))
            if not piece:
                total = self.limit if self.limit is not None else self.done + end - len(buf)
                raise CvrInputError(
                    f"{self.what}: the data ends after {self.done:,} of the {total:,} bytes "
                    "the header declares; the file is truncated or its header is corrupt"
                )
            buf += piece

    def skip(self, n: int) -> None:
        """Discard ``n`` bytes, one piece at a time; refuse a stream that ends first."""
        self._room(n)
        while n > 0:
            piece = self.read(min(n, _PIECE))
            if not piece:
                raise CvrInputError(
                    f"{self.what}: the data ends after {self.done:,} bytes, inside the "
                    "bytes the header says to skip; the file is truncated or corrupt"
                )
            n -= len(piece)

    def expect_end(self) -> None:
        """Refuse a stream that holds more than the bytes read (one more byte is inflated)."""
        import lzma
        import zlib

        try:
            extra = self.stream.read(1)
        except EOFError:
            return  # the stream stops after the declared data, before its end marker
        except (OSError, zlib.error, lzma.LZMAError) as exc:
            if str(exc).startswith("Not a gzipped file"):
                return  # bytes after the last gzip member (padding), as gzip tools allow
            raise CvrInputError(f"{self.what}: the data is corrupt ({exc})") from None
        if extra:
            raise CvrInputError(
                f"{self.what}: the compressed data holds more than the {self.done:,} bytes "
                "the header declares; the file is corrupt (or a decompression bomb)"
            )


def _proc_kib(path: str, key: str) -> int | None:
    """A ``key: N kB`` field of a Linux ``/proc`` file, in bytes (None where unknown)."""
    try:
        with open(path, encoding="ascii", errors="replace") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def memory_headroom() -> int | None:
    """Bytes this process can still allocate, as far as the system says; None if unknown.

    The smaller of the address-space limit (``RLIMIT_AS``) less the address space in
    use, and the memory the system has available (Linux ``MemAvailable`` + ``SwapFree``,
    else the free physical pages).
    """
    known = []
    try:
        import resource

        soft = resource.getrlimit(resource.RLIMIT_AS)[0]
        if soft != resource.RLIM_INFINITY:
            used = _proc_kib("/proc/self/status", "VmSize") or 0
            known.append(max(0, soft - used))
    except (ImportError, OSError, ValueError, AttributeError):
        pass  # no resource module (Windows) or no such limit
    avail = _proc_kib("/proc/meminfo", "MemAvailable")
    if avail is not None:
        known.append(avail + (_proc_kib("/proc/meminfo", "SwapFree") or 0))
    else:
        try:
            known.append(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
        except (ValueError, OSError, AttributeError):
            pass
    return min(known) if known else None
