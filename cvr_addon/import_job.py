"""The read + encode of an import, run in a worker thread and polled by the UI (no bpy).

:class:`ImportJob` runs :func:`cvr_addon.pipeline.prepare` for each requested file,
one after the other, in a thread of its own.  The main thread starts it, calls
:meth:`ImportJob.step` from a timer (it never blocks) to learn the state and the
progress, and asks for a stop with :meth:`ImportJob.cancel`; the core polls that
request between batches (``cancel=``) and stops with ``CvrCancelled``.  The job
never touches ``bpy``: it only produces :class:`~cvr_addon.pipeline.PreparedVolume`
objects, which the operator turns into Blender objects on the main thread once the
job is :data:`DONE`.  A job that is cancelled, even after its last file was encoded,
hands out no results, so a cancelled import creates nothing.

:meth:`ImportJob.run` does the same work in the calling thread (scripted imports).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence

from . import pipeline
from ._core import core_module

__all__ = ["ImportJob", "NEW", "RUNNING", "DONE", "CANCELLED", "FAILED"]

NEW, RUNNING, DONE, CANCELLED, FAILED = "NEW", "RUNNING", "DONE", "CANCELLED", "FAILED"

Prepare = Callable[..., pipeline.PreparedVolume]


class ImportJob:
    """Prepare ``requests`` in order; see the module docstring for the protocol.

    ``prepare`` is :func:`cvr_addon.pipeline.prepare` (replaceable for tests).
    ``on_progress(fraction, message)``, when given, is called from the thread doing the
    work (the worker, or the caller of :meth:`run`) with the fraction of the whole job.
    """

    def __init__(
        self,
        requests: Sequence[pipeline.ImportRequest],
        prepare: Prepare = pipeline.prepare,
        on_progress: pipeline.Progress | None = None,
    ) -> None:
        if not requests:
            raise core_module("errors").CvrInputError("no file was given")
        self.requests = tuple(requests)
        self._prepare = prepare
        self._on_progress = on_progress
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._fraction, self._message, self._index = 0.0, "waiting", 0
        self._results: list[pipeline.PreparedVolume] = []
        self._error: BaseException | None = None
        self._finished = False

    # ------------------------------------------------------------------ main thread

    def start(self) -> None:
        """Start the worker thread (once)."""
        if self._thread is not None or self._finished:
            raise RuntimeError("an import job runs only once")
        self._thread = threading.Thread(target=self._work, name="cvr-import", daemon=True)
        self._thread.start()

    def run(self) -> list[pipeline.PreparedVolume]:
        """Do the whole job in the calling thread; returns the prepared volumes.

        Raises what :func:`~cvr_addon.pipeline.prepare` raised (``CvrCancelled`` when
        :meth:`cancel` was called).
        """
        if self._thread is not None or self._finished:
            raise RuntimeError("an import job runs only once")
        self._work()
        if self.step() != DONE:
            raise self._error or core_module("errors").CvrCancelled("import cancelled")
        return self.results

    def step(self) -> str:
        """The job's state, without waiting: NEW, RUNNING, DONE, CANCELLED or FAILED."""
        if not self._finished:
            return RUNNING if self._thread is not None else NEW
        if self._thread is not None:
            self._thread.join()  # it has finished its work: this returns at once
        cancelled = core_module("errors").CvrCancelled
        if self._stop.is_set() or isinstance(self._error, cancelled):
            return CANCELLED
        return FAILED if self._error is not None else DONE

    def wait(self, timeout: float | None = None) -> str:
        """Wait up to ``timeout`` seconds for the worker; returns :meth:`step`."""
        if self._thread is not None:
            self._thread.join(timeout)
        return self.step()

    def cancel(self) -> None:
        """Ask the work to stop; the job ends CANCELLED and hands out no results."""
        self._stop.set()

    @property
    def cancel_requested(self) -> bool:
        return self._stop.is_set()

    @property
    def progress(self) -> tuple[float, str]:
        """``(fraction of the whole job in [0, 1], message)``."""
        with self._lock:
            return self._fraction, self._message

    @property
    def index(self) -> int:
        """Position in :attr:`requests` of the file being prepared."""
        with self._lock:
            return self._index

    @property
    def current_path(self) -> str:
        """The file being prepared (the one that failed, after a failure)."""
        with self._lock:
            return self.requests[self._index].path

    @property
    def results(self) -> list[pipeline.PreparedVolume]:
        """The prepared volumes, in request order; only once the job is DONE."""
        if self.step() != DONE:
            raise RuntimeError(f"the import job is {self.step()}, not DONE")
        return list(self._results)

    @property
    def error(self) -> BaseException | None:
        """What stopped a FAILED (or CANCELLED) job."""
        return self._error if self._finished else None

    # ------------------------------------------------------------------ worker side

    def _report(self, index: int, fraction: float, message: str) -> None:
        whole = (index + min(max(float(fraction), 0.0), 1.0)) / len(self.requests)
        with self._lock:
            self._fraction = max(self._fraction, whole)
            self._message = message
            whole = self._fraction
        if self._on_progress is not None:
            self._on_progress(whole, message)

    def _work(self) -> None:
        cancelled = core_module("errors").CvrCancelled
        try:
            for i, req in enumerate(self.requests):
                if self._stop.is_set():
                    raise cancelled("import cancelled")
                with self._lock:
                    self._index = i

                def progress(fraction: float, message: str, i: int = i) -> None:
                    self._report(i, fraction, message)

                prepared = self._prepare(req, progress=progress, cancel=self._stop.is_set)
                self._results.append(prepared)
        except BaseException as e:  # noqa: BLE001 - handed to the main thread by step()
            self._error = e
            self._results.clear()
        finally:
            self._finished = True
