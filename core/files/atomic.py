"""Atomic file writes: a file appears under its name complete or not at all.

The data go to a temporary file ``.NAME.<pid>.<random>.tmp`` in the destination
folder, are flushed and fsync'ed, and the temporary file is renamed over the
destination with :func:`os.replace` (atomic on POSIX and Windows within one file
system).  If anything fails the temporary file is removed and an existing file at
the destination is left untouched.

What an output path may replace
-------------------------------
An output path can write anywhere the user running the program may write: nothing
here confines outputs to a folder.  Only a regular file is ever replaced: a folder,
device, FIFO or socket at the destination is refused (see
:func:`core.files.guards.output_target`), and the destination is checked again right
before the rename, so one that turned into a FIFO or a link during the write is
refused too (a window of a few system calls remains between that check and the
rename, which POSIX offers no portable way to close).  A symbolic link is followed
deliberately: the file it points to is replaced and the link stays.

Errors
------
An :class:`OSError` while writing (no space left, file size limit, permission denied,
read-only file system, ...) becomes one :class:`AtomicWriteError` line naming the file
and the reason.  A file size limit (``RLIMIT_FSIZE``) raises ``SIGXFSZ``, which kills a
process by default; the command line ignores that signal so the write fails with
``EFBIG`` instead.

Leftovers
---------
A process killed while writing cannot remove its temporary file.  Each write therefore
first removes, from its destination folder, the temporaries of the same destination
name that are stale: regular files of this user, named exactly by this module's pattern,
whose writer process no longer exists or that were not modified for
:data:`STALE_SECONDS` (a name without a process id is judged by its age alone).  A
process id means something on its own machine only: a writer on another machine sharing
the folder may lose its temporary, and then fails with an error; no destination is ever
damaged by that.

Several outputs as one
----------------------
Inside :func:`atomic_batch` every :func:`atomic_write` only prepares its temporary
file.  When the block ends without an exception, the old files of all outputs but the
first are removed, then each temporary is renamed in order; if the block raises, every
temporary is removed and no destination is touched.  The first output is the main one
and the later ones are derived from it (an EXR and its PNG preview): a process killed at
any moment leaves the old main file with its old companions, or with some of them
missing, or the new main file with new companions or none, never a new main file beside
an old companion.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import stat
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator
from contextvars import ContextVar
from dataclasses import dataclass
from typing import BinaryIO

from ..errors import AtomicWriteError, CvrError, CvrSettingsError
from .guards import _kind, output_target, shown

__all__ = ["STALE_SECONDS", "AtomicWriteError", "atomic_batch", "atomic_write"]

STALE_SECONDS = 3600.0
"""A temporary file of this module not modified for this long is an orphan."""

_BATCH: ContextVar[list[_Staged] | None] = ContextVar("cvr_atomic_batch", default=None)

# errnos a probe write may reveal behind a short write that carried no errno
_PROBED = {errno.ENOSPC, errno.EFBIG, getattr(errno, "EDQUOT", errno.ENOSPC), errno.EIO}


@dataclass
class _Staged:
    """A complete temporary file waiting to take its destination's name."""

    tmp: str
    dest: str
    where: str  # the path as the user gave it, printable on one line

    def discard(self) -> None:
        with contextlib.suppress(OSError):
            os.unlink(self.tmp)


def _umask() -> int:
    try:  # Linux: read it without changing it (os.umask is process-global and racy)
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _fsync_dir(folder: str) -> None:
    """Persist the rename itself (POSIX); a no-op where folders cannot be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _temp_stem(name: str) -> str:
    """The destination's name as its temporaries carry it (short enough for NAME_MAX)."""
    return name if len(os.fsencode(name)) <= 200 else name[:50]


def _temp_pattern(stem: str) -> re.Pattern:
    # ".STEM.<pid>.<random>.tmp", or ".STEM.<8 random>.tmp" with no pid (judged by age)
    return re.compile(rf"\.{re.escape(stem)}\.(?:(?:(\d{{1,10}})\.[a-z0-9_]+)|[a-z0-9_]{{8}})\.tmp")


def _writer_gone(pid_text: str | None) -> bool:
    """True only when the process that named a temporary surely no longer exists."""
    if pid_text is None or os.name == "nt":  # no pid, or no harmless signal 0 on Windows
        return False
    pid = int(pid_text)
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except (OSError, OverflowError):  # PermissionError: alive, owned by another user
        return False
    return False


def _remove_stale_temps(folder: str, stem: str) -> None:
    """Remove orphaned temporaries of this destination name (see the module docstring)."""
    pattern = _temp_pattern(stem)
    uid = os.getuid() if hasattr(os, "getuid") else None
    now = time.time()
    try:
        entries = os.scandir(folder)
    except OSError:
        return
    prefix = f".{stem}."
    with entries:
        for entry in entries:  # a folder of many frames: a prefix test before the pattern
            if not entry.name.startswith(prefix):
                continue
            m = pattern.fullmatch(entry.name)
            if m is None:
                continue
            try:
                st = entry.stat(follow_symlinks=False)
            except OSError:
                continue
            if not stat.S_ISREG(st.st_mode) or (uid is not None and st.st_uid != uid):
                continue
            if now - st.st_mtime < STALE_SECONDS and not _writer_gone(m.group(1)):
                continue
            with contextlib.suppress(OSError):  # another cleaner may have been first
                os.unlink(entry.path)


def _reason(exc: OSError, fh: BinaryIO | None = None) -> str:
    """Why a write failed, in words (``exc.strerror`` or what the system says on a retry)."""
    if exc.strerror:
        return exc.strerror
    if fh is not None and not fh.closed:
        try:  # a short write (numpy's tofile) hides the errno: one more byte reveals it
            os.write(fh.fileno(), b"\0")
        except OSError as probe:
            if probe.errno in _PROBED and probe.strerror:
                return probe.strerror
    return str(exc) or type(exc).__name__


def _close_quietly(fh: BinaryIO) -> None:
    with contextlib.suppress(OSError):  # the write already failed; that error is reported
        fh.close()


def _fill(fd: int, write_fn: Callable[[BinaryIO], object], where: str) -> None:
    """Run ``write_fn`` on the temporary file and persist it; OSErrors become one line."""
    fh = os.fdopen(fd, "wb")
    try:
        write_fn(fh)
        fh.flush()
        os.fsync(fh.fileno())
    except CvrError:
        _close_quietly(fh)
        raise
    except OSError as exc:
        reason = _reason(exc, fh)
        _close_quietly(fh)
        raise AtomicWriteError(f"cannot write {where}: {reason}") from None
    except BaseException:
        _close_quietly(fh)
        raise
    try:
        fh.close()
    except OSError as exc:
        raise AtomicWriteError(f"cannot write {where}: {_reason(exc)}") from None


def _stage(
    path: str | os.PathLike,
    write_fn: Callable[[BinaryIO], object],
    inputs: Iterable[str | os.PathLike],
) -> _Staged:
    """Check the destination and write the complete temporary file beside it."""
    dest = output_target(path, inputs)
    folder, name = os.path.split(dest)
    try:
        mode = stat.S_IMODE(os.stat(dest).st_mode)
    except OSError:
        mode = 0o666 & ~_umask()
    stem = _temp_stem(name)
    _remove_stale_temps(folder, stem)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{stem}.{os.getpid()}.", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise AtomicWriteError(f"cannot write into {shown(folder)}: {_reason(exc)}") from None
    staged = _Staged(tmp, dest, shown(path))
    try:
        _fill(fd, write_fn, staged.where)
        try:
            os.chmod(tmp, mode)
        except OSError as exc:
            raise AtomicWriteError(f"cannot write {staged.where}: {_reason(exc)}") from None
    except BaseException:
        staged.discard()
        raise
    return staged


def _recheck(s: _Staged) -> None:
    """Refuse a destination that stopped being a regular file (or absent) during the write."""
    try:
        mode = os.lstat(s.dest).st_mode
    except FileNotFoundError:
        return
    except OSError as exc:
        raise AtomicWriteError(f"cannot write {s.where}: {_reason(exc)}") from None
    if not stat.S_ISREG(mode):
        what = "a symbolic link" if stat.S_ISLNK(mode) else _kind(mode)
        raise AtomicWriteError(
            f"output path {s.where} became {what} during the write; nothing was replaced"
        )


def _commit(batch: list[_Staged]) -> None:
    """Give every temporary its destination's name, companions' old files removed first."""
    done = 0
    try:
        for s in batch:
            _recheck(s)
        for s in batch[1:]:  # a kill after the main rename must not leave an old companion
            _recheck(s)
            try:
                os.unlink(s.dest)
            except FileNotFoundError:
                pass
            except OSError as exc:
                raise AtomicWriteError(f"cannot replace {s.where}: {_reason(exc)}") from None
        for s in batch:
            _recheck(s)
            try:
                os.replace(s.tmp, s.dest)
            except OSError as exc:
                raise AtomicWriteError(f"cannot replace {s.where}: {_reason(exc)}") from None
            done += 1
    except BaseException:
        for s in batch[done:]:
            s.discard()
        raise
    for folder in dict.fromkeys(os.path.dirname(s.dest) for s in batch):
        _fsync_dir(folder)


def atomic_write(
    path: str | os.PathLike,
    write_fn: Callable[[BinaryIO], object],
    *,
    inputs: Iterable[str | os.PathLike] = (),
) -> None:
    """Create or replace ``path`` atomically with what ``write_fn`` writes.

    Parameters
    ----------
    path : str or path-like
        Destination file.  Its folder must exist.  A symbolic link is followed: the file
        it points to is replaced and the link stays.
    write_fn : callable
        Called once with the temporary file opened for binary writing (``"wb"``); it
        writes the whole content (e.g. ``lambda f: f.write(blob)`` or
        ``lambda f: np.save(f, a)``).  A CvrError or non-OSError it raises propagates
        after clean-up.
    inputs : paths, optional
        Files the caller reads; the destination must be none of them.

    Notes
    -----
    The new file gets the permission bits of the file it replaces, or the usual
    ``0o666 & ~umask`` for a new file (not the 0o600 of a bare temporary file).  Inside
    :func:`atomic_batch` the rename waits for the end of the block.

    Raises
    ------
    CvrSettingsError
        The destination is a folder, device, FIFO or socket, one of ``inputs``, or its
        folder does not exist.
    AtomicWriteError
        A CvrSettingsError (and OSError): the folder is not writable, or writing failed
        (e.g. no space left, file too large); the old file is untouched.
    """
    staged = _stage(path, write_fn, inputs)
    batch = _BATCH.get()
    if batch is None:
        _commit([staged])
        return
    if any(s.dest == staged.dest for s in batch):
        staged.discard()
        raise CvrSettingsError(
            f"two outputs name the same file {staged.where}; give each output its own path"
        )
    batch.append(staged)


@contextlib.contextmanager
def atomic_batch() -> Iterator[None]:
    """Write every :func:`atomic_write` of the block as one unit (see the module docstring).

    The first file written is the main output; the old files of the later ones are
    removed before it takes its name, so a kill never leaves it beside an old companion.
    """
    staged: list[_Staged] = []
    token = _BATCH.set(staged)
    try:
        yield
    except BaseException:
        _BATCH.reset(token)
        for s in staged:
            s.discard()
        raise
    _BATCH.reset(token)
    _commit(staged)
