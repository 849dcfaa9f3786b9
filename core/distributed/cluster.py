"""A Dask cluster as the mapper of the codec's slab tasks and the renderer's parts.

:func:`connect` turns what a caller names into a ``dask.distributed.Client``: a client
(used as it is), ``"tcp://HOST:PORT"`` (a running scheduler) or ``"local:N"`` (a
``LocalCluster`` of N worker processes of one thread each on 127.0.0.1, closed again when
the block ends).  :class:`ClusterWorkers` has the :class:`core.workers.Workers` interface:
``map(fn, pieces)`` runs one task per piece on the cluster and returns the results in the
pieces' order; ``imap(fn, pieces)`` streams them, a window of tasks in flight.  A task's
own :class:`~core.errors.CvrError` comes back as it is; a worker that died (Dask retries a
task whose worker dies, up to its ``allowed-failures``) or any other failure of a task
becomes one ``CvrError`` line.
"""

from __future__ import annotations

import contextlib
import itertools
import re
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from functools import partial
from typing import Any, TypeVar

from ..errors import CvrError, CvrSettingsError

__all__ = [
    "ClusterWorkers",
    "connect",
    "import_distributed",
    "parse_address",
    "worker_environ",
]

#: Tasks kept in flight per worker thread (``imap``'s window is ``threads`` tasks; more
#: than one per worker thread keeps a worker busy while the client takes a result).
IN_FLIGHT = 4
#: Seconds to wait for a scheduler named by address.
CONNECT_TIMEOUT = 20
#: Largest N of ``local:N``.
MAX_LOCAL_WORKERS = 64

T = TypeVar("T")
R = TypeVar("R")


def import_distributed() -> Any:
    """The ``distributed`` module; one ``CvrSettingsError`` line when Dask is missing."""
    try:
        import distributed
    except ImportError:
        raise CvrSettingsError(
            "running on a Dask cluster needs dask.distributed, which is not installed: "
            "pip install dask[distributed]"
        ) from None
    return distributed


def parse_address(spec: str) -> tuple[str, int | str]:
    """``("local", N)`` for ``"local:N"``, ``("tcp", "tcp://HOST:PORT")`` for a scheduler
    address; ``CvrSettingsError`` for anything else."""
    text = str(spec).strip()
    if m := re.fullmatch(r"local:(\d{1,3})", text):
        n = int(m.group(1))
        if not 1 <= n <= MAX_LOCAL_WORKERS:
            raise CvrSettingsError(f"local:N needs 1 <= N <= {MAX_LOCAL_WORKERS}, got {text!r}")
        return "local", n
    if re.fullmatch(r"tcp://[A-Za-z0-9._\-\[\]:]+:\d{1,5}", text):
        return "tcp", text
    raise CvrSettingsError(
        f"--dask takes tcp://HOST:PORT (a running scheduler) or local:N (N local workers), "
        f"got {spec!r}"
    )


@contextlib.contextmanager
def connect(client: Any) -> Iterator[Any]:
    """A ``Client`` for ``client`` (module docstring); a cluster started here is closed
    when the block ends."""
    if not isinstance(client, str):
        yield client
        return
    kind, arg = parse_address(client)
    distributed = import_distributed()
    if kind == "tcp":
        try:
            c = distributed.Client(arg, timeout=CONNECT_TIMEOUT)
        except (OSError, TimeoutError) as e:
            raise CvrSettingsError(f"cannot reach the Dask scheduler at {arg}: {e}") from None
        with c:
            yield c
        return
    with worker_environ():
        cluster = distributed.LocalCluster(
            n_workers=int(arg), threads_per_worker=1, processes=True, host="127.0.0.1",
            dashboard_address=None,
        )  # fmt: skip
    with cluster, distributed.Client(cluster) as c:
        yield c


@contextlib.contextmanager
def worker_environ() -> Iterator[None]:
    """Worker processes started inside the block get Dask's usual environment (one BLAS and
    OpenMP thread each) without ``MALLOC_TRIM_THRESHOLD_``: glibc then stops moving its
    mmap threshold, every large temporary array is mapped and faulted in afresh, and the
    slab tasks (many large NumPy temporaries) pay page faults one process does not
    (docs/scaling.md).
    A cluster started elsewhere should set ``distributed.nanny.pre-spawn-environ`` the
    same way."""
    import dask

    environ = dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}))
    environ.pop("MALLOC_TRIM_THRESHOLD_", None)
    with dask.config.set({"distributed.nanny.pre-spawn-environ": environ}):
        yield


def gather(client: Any, futures: list) -> list:
    """``client.gather(futures)`` with a task's failure as one ``CvrError`` line (its own
    ``CvrError`` as it is); the other futures are cancelled."""
    distributed = import_distributed()
    try:
        return client.gather(futures)
    except CvrError:
        client.cancel(futures)
        raise
    except distributed.KilledWorker as e:
        client.cancel(futures)
        raise CvrError(
            f"a Dask worker died running task {_task_name(e)} (as many times as the scheduler "
            "allows); nothing was written"
        ) from None
    except Exception as e:  # a task's own failure, re-raised by dask
        client.cancel(futures)
        text = " ".join(str(e).split())[:200]
        raise CvrError(f"a task on the Dask cluster failed: {type(e).__name__}: {text}") from None


def _task_name(exc: BaseException) -> str:
    """The task a ``KilledWorker`` names (its key's function part), for the error line."""
    key = getattr(exc, "task", None) or (exc.args[0] if exc.args else "?")
    return str(key[0] if isinstance(key, tuple) else key).rsplit("-", 1)[0][:60]


class ClusterWorkers:
    """The :class:`core.workers.Workers` interface over a Dask client: ``threads`` pieces
    in flight per call (:data:`IN_FLIGHT` per worker thread), results in piece order."""

    def __init__(self, client: Any) -> None:
        self.client = client
        nthreads = sum(client.nthreads().values())
        if nthreads < 1:
            raise CvrSettingsError("the Dask cluster has no workers")
        self.threads = IN_FLIGHT * int(nthreads)

    def map(self, fn: Callable[[T], R], pieces: Sequence[T]) -> list[R]:
        """``[fn(p) for p in pieces]``, one task per piece on the cluster, in order."""
        if not pieces:
            return []
        futures = self.client.map(fn, list(pieces), pure=False)
        return gather(self.client, futures)

    def imap(self, fn: Callable[[T], R], pieces: Iterable[T]) -> Iterator[R]:
        """``fn(p)`` of each piece as tasks, yielded in order, ``threads`` in flight, the next
        piece submitted once the oldest result is taken (:meth:`core.workers.Workers.imap`);
        closing the iterator cancels the tasks in flight."""

        def submit(p: T) -> tuple:
            f = self.client.submit(fn, p, pure=False)
            return f, f

        for result, _ in self._stream(submit, pieces):
            yield result

    def imap_held(self, fn: Callable[[T], tuple], pieces: Iterable[T]) -> Iterator[tuple]:
        """Tasks of an ``fn`` returning ``(summary, held)``: yields ``(summary, future)``, in
        order, only the summary gathered; ``held`` stays in the worker's memory while the
        caller keeps the future (a worker lost meanwhile: Dask computes it again)."""

        def submit(p: T) -> tuple:
            f = self.client.submit(fn, p, pure=False)
            return self.client.submit(_summary, f, pure=False), f

        yield from self._stream(submit, pieces)

    def _stream(self, submit: Callable[[T], tuple], pieces: Iterable[T]) -> Iterator[tuple]:
        """``(result, kept)`` per piece, in order: ``submit(piece)`` gives the future to
        gather and the future to hand back; ``threads`` pieces in flight, the oldest and
        those after it that are already done gathered in one call (one round trip for a
        run of finished tasks).  Closing the iterator cancels the tasks in flight."""
        it = iter(pieces)
        window = deque(submit(p) for p in itertools.islice(it, self.threads))
        try:
            while window:
                n = 1
                while n < len(window) and window[n][0].done():
                    n += 1
                ready = [window.popleft() for _ in range(n)]
                got = gather(self.client, [f for f, _ in ready])
                for result, (_, kept) in zip(got, ready, strict=True):
                    yield result, kept
                    for p in itertools.islice(it, 1):
                        window.append(submit(p))
        finally:
            if window:
                self.client.cancel(list(dict.fromkeys(f for pair in window for f in pair)))

    def imap_handles(
        self, fn: Callable[[object], R], handles: Sequence[Any], hold: bool = False
    ) -> Iterator[R]:
        """``fn(held)`` of each future of :meth:`imap_held`, as a task where it is held (with
        ``hold``: ``(summary, future)`` pairs, as :meth:`imap_held` yields)."""
        on_held = partial(_on_held, fn)
        yield from self.imap_held(on_held, handles) if hold else self.imap(on_held, handles)

    def bands(self, length: int, min_band: int) -> list[tuple[int, int]]:
        """One band: a task composites its rows itself (the interface of ``Workers``)."""
        return [(0, length)] if length > 0 else []


def _summary(result: tuple) -> Any:
    """The summary of an ``(summary, held)`` result (a task beside the one that made it)."""
    return result[0]


def _on_held(fn: Callable[[Any], R], result: tuple) -> R:
    """``fn`` of the held part of an ``(summary, held)`` result (a task)."""
    return fn(result[1])
