"""Worker threads: how many, and a pool that runs independent pieces of work (encode, render).

The thread count comes from the caller (``threads=``, ``--threads``), else from the
``CVR_THREADS`` environment variable, else from ``os.cpu_count()``; :func:`check_threads`
is the one check of a value, :func:`resolve_threads` applies that order.

:class:`Workers` maps a function over pieces whose results do not depend on each other and
returns the results in the pieces' order, so a caller that combines them in that order
gets the same image for any thread count: all at once (:meth:`Workers.map`), or as a
stream (:meth:`Workers.imap`: a bounded window of pieces in flight, the next started as
soon as the oldest result is taken, so no thread waits for a whole group to finish);
:meth:`Workers.imap_held` and :meth:`Workers.imap_handles` leave part of each result
where it was made (in a Dask worker's memory, :class:`core.distributed.cluster.ClusterWorkers`)
for a later pass over it.
NumPy releases the GIL inside its large array operations (matrix products, elementwise
loops), which is what the threads run in parallel; Python-level loops (the entropy
decoder) do not gain and are not handed to it.  One pool per thread count is kept for the
life of the process and shared by every render (a worker never waits on another piece, so
concurrent renders cannot deadlock).

While a render runs on several threads, :func:`single_threaded_blas` holds the BLAS
library to one thread of its own (through ``threadpoolctl`` where it is installed; else
BLAS keeps its setting): its threads and the render's would otherwise compete for the
same cores on the many small matrix products of a projection.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import threading
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import numpy as np

from .errors import CvrSettingsError

__all__ = [
    "MAX_THREADS",
    "PIECE_PIXELS",
    "THREADS_ENV",
    "Workers",
    "check_threads",
    "resolve_threads",
    "single_threaded_blas",
    "split_work",
]

#: Environment variable that sets the default thread count.
THREADS_ENV = "CVR_THREADS"
#: Largest thread count accepted.
MAX_THREADS = 256

#: Window pixels (times depth slabs) per piece of projection work, the unit the worker
#: threads share.  Smaller pieces cost more in per-call overhead than a second thread gains
#: back; a 512^2 layer of a 256^3 volume holds a few hundred subcubes, 1-3 pieces
#: (``python -m benchmarks.bench_render --part threads`` measures the thread counts).
PIECE_PIXELS = 1 << 18
#: Fewest subcubes in a piece.
PIECE_MIN_ITEMS = 32

T = TypeVar("T")
R = TypeVar("R")

_POOLS: dict[int, ThreadPoolExecutor] = {}
_POOLS_LOCK = threading.Lock()


def check_threads(value: object, source: str = "threads") -> int:
    """``value`` as a thread count, an int in ``[1, MAX_THREADS]`` (a string of digits is
    accepted, as the environment gives); ``CvrSettingsError`` naming ``source`` otherwise."""
    count = value
    if isinstance(value, str):
        count = int(value.strip()) if value.strip().isdigit() else None
    elif isinstance(value, np.integer):
        count = int(value)
    if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= MAX_THREADS:
        raise CvrSettingsError(
            f"{source} must be a whole number of threads from 1 to {MAX_THREADS}, got {value!r}"
        )
    return int(count)


def resolve_threads(threads: int | None = None) -> int:
    """The thread count of a render: ``threads`` if given, else ``$CVR_THREADS`` if set
    (and not empty), else ``os.cpu_count()`` (at most :data:`MAX_THREADS`)."""
    if threads is not None:
        return check_threads(threads)
    env = os.environ.get(THREADS_ENV)
    if env is not None and env.strip():
        return check_threads(env, f"${THREADS_ENV}")
    return max(1, min(MAX_THREADS, os.cpu_count() or 1))


def _pool(threads: int) -> ThreadPoolExecutor:
    with _POOLS_LOCK:
        pool = _POOLS.get(threads)
        if pool is None:
            pool = ThreadPoolExecutor(threads, thread_name_prefix=f"cvr-render-{threads}")
            _POOLS[threads] = pool
        return pool


class Workers:
    """Runs independent pieces of one render on ``threads`` threads (1: in the caller's)."""

    def __init__(self, threads: int = 1) -> None:
        self.threads = check_threads(threads)

    def map(self, fn: Callable[[T], R], pieces: Sequence[T]) -> list[R]:
        """``[fn(p) for p in pieces]``, the calls spread over the threads; results in the
        order of ``pieces``.  The first exception (in that order) is raised once every call
        has finished."""
        if self.threads == 1 or len(pieces) <= 1:
            return [fn(p) for p in pieces]
        # the caller takes the first piece itself: it holds the GIL already, while a
        # woken worker waits for its first turn
        futures = [_pool(self.threads - 1).submit(fn, p) for p in pieces[1:]]
        try:
            first = fn(pieces[0])
        finally:
            errors = [f.exception() for f in futures]
        for e in errors:
            if e is not None:
                raise e
        return [first, *(f.result() for f in futures)]

    def imap(self, fn: Callable[[T], R], pieces: Iterable[T]) -> Iterator[R]:
        """``fn(p)`` of each piece, yielded in the order of ``pieces``, with up to ``threads``
        calls running at once.  ``pieces`` is read lazily: the next piece is taken (and
        started) only once the caller has taken the oldest result, so a piece may depend on
        what the caller did with the results before the window's.  Closing the iterator
        (an exception in the caller) cancels the calls not yet started."""
        it = iter(pieces)
        if self.threads == 1:
            for p in it:
                yield fn(p)
            return
        pool = _pool(self.threads)
        window = deque(pool.submit(fn, p) for p in itertools.islice(it, self.threads))
        try:
            while window:
                result = window[0].result()
                window.popleft()
                yield result
                for p in itertools.islice(it, 1):
                    window.append(pool.submit(fn, p))
        finally:
            for f in window:
                f.cancel()

    def imap_held(self, fn: Callable[[T], tuple], pieces: Iterable[T]) -> Iterator[tuple]:
        """:meth:`imap` of an ``fn`` returning ``(summary, held)``: yields ``(summary,
        handle)``, the handle naming ``held`` where it was made (here: ``held`` itself; on a
        cluster it stays on the worker) for :meth:`imap_handles`."""
        yield from self.imap(fn, pieces)

    def imap_handles(
        self, fn: Callable[[object], R], handles: Sequence[object], hold: bool = False
    ) -> Iterator[R]:
        """``fn(held)`` of each handle of :meth:`imap_held`, in order (:meth:`imap`); with
        ``hold``, ``fn`` returns ``(summary, held)`` again and ``(summary, handle)`` pairs
        are yielded, as :meth:`imap_held` does."""
        yield from self.imap(fn, handles)

    def bands(self, length: int, min_band: int) -> list[tuple[int, int]]:
        """``[start, stop)`` ranges cutting ``0..length`` into at most ``threads`` bands of
        at least ``min_band`` (one band when the threads are one or the range short)."""
        k = max(1, min(self.threads, length // max(1, min_band)))
        edges = [length * i // k for i in range(k + 1)]
        return [(edges[i], edges[i + 1]) for i in range(k) if edges[i + 1] > edges[i]]


def split_work(items: np.ndarray, cost_each: int, budget: int | None = None) -> list[np.ndarray]:
    """``items`` cut into consecutive runs of about ``budget`` cost (``cost_each`` per item;
    default :data:`PIECE_PIXELS`), at least :data:`PIECE_MIN_ITEMS` items a run, in order.
    The cut depends on the work alone, never on the thread count, so every thread count
    computes the same pieces and a caller that combines them in order gets the same result."""
    budget = PIECE_PIXELS if budget is None else budget
    k = -(-len(items) * max(1, int(cost_each)) // max(1, int(budget)))
    k = max(1, min(len(items) // PIECE_MIN_ITEMS, k))
    return np.array_split(items, k) if k > 1 else [items]


@contextlib.contextmanager
def single_threaded_blas(threads: int) -> Iterator[None]:
    """With ``threads > 1``, BLAS limited to one thread of its own inside the block (module
    docstring; a process-wide setting while the block runs); otherwise nothing changes."""
    if threads <= 1:
        yield
        return
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # not installed (Blender's Python): BLAS keeps its own threads
        yield
        return
    with threadpool_limits(1, user_api="blas"):
        yield
