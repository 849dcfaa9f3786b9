"""Render a ``.cvr`` on a Dask cluster: depth-ordered parts of layers, joined by "over".

The layer paths (:data:`core.render.pipeline.PART_PATHS`: orthographic views, and pinhole
views whose eye is outside the volume) composite the subcubes layer by layer, front to
back, on a base plane.  :func:`render` cuts those layers into K runs
(:func:`core.render.layers.layer_part`); task k opens the ``.cvr`` itself (once per
worker process; its header, index and DC plane read, its streams mapped and read by range
as they are decoded: :func:`core.format.cvrfile.read` with ``map_payload``) and
composites run k from empty accumulators into a base-plane partial:
premultiplied colour, opacity (one minus the transmittance) and the light-weighted depth
numerator and weight (:func:`core.render.pipeline.render_part`).  The partials are joined
by a binary tree of :func:`core.render.layers.over` tasks, each joining two neighbours in
view order (the operator is associative, so the tree gives the image of one front-to-back
pass up to float32 rounding), and the last task warps the joined plane to the image.

Early termination is off: a run behind does not know the opacity in front of it, so the
image is the one-process render with ``early_termination=False`` (which the default
differs from by at most ``eps`` in pixels that are opaque to ``1 - eps``).  The per-subcube
path (quality ``paper``) and split views (an eye inside or next to the volume) cannot be
cut this way and are refused with one line.
"""

from __future__ import annotations

import os
import time
from dataclasses import replace
from typing import Any

from ..errors import CvrSettingsError
from ..format import cvrfile
from ..render.layers import over
from ..render.pipeline import (
    PART_PATHS,
    RenderOptions,
    RenderResult,
    RenderStats,
    render_part,
    render_path,
)
from ..render.pipeline import render as render_one
from .cluster import connect, gather

__all__ = ["render"]

_FILES: dict[tuple, Any] = {}  # per worker process: the CompressedVolume of a .cvr
_SUMMED = ("offscreen", "terminated", "projected", "t_decode", "t_project", "t_composite")


def _stamp(path: str) -> tuple:
    """The file's identity for the per-worker cache: path, size and modification time."""
    st = os.stat(path)
    return (os.path.abspath(path), st.st_size, st.st_mtime_ns)


def _load(stamp: tuple) -> Any:
    """The CompressedVolume of the ``.cvr`` ``stamp`` names, opened once per process with
    its streams mapped (read by range: a part reads the streams it decodes)."""
    cv = _FILES.get(stamp)
    if cv is None:
        _FILES.clear()  # one file at a time
        cv = _FILES[stamp] = cvrfile.read(stamp[0], map_payload=True)
    return cv


def _part_task(stamp: tuple, view, tf, opts: RenderOptions, part: tuple[int, int]) -> tuple:
    """One part's base-plane accumulators and stats (a task)."""
    return render_part(_load(stamp), view, tf, opts, part)


def _over_task(front: tuple, back: tuple) -> tuple:
    """Two neighbouring parts joined, ``front`` over ``back``, their counters summed."""
    stats = dict(front[1])
    for key in _SUMMED:
        stats[key] = front[1].get(key, 0) + back[1].get(key, 0)
    return over(front[0], back[0]), stats


def _finish_task(stamp: tuple, view, tf, opts: RenderOptions, joined: tuple) -> RenderResult:
    """The joined plane warped to the image (a task); counters of every part."""
    acc, part_stats = joined
    out = render_one(_load(stamp), view, tf, opts, partial=acc)
    stats = out.stats.to_dict()
    stats.update({k: part_stats.get(k, 0) for k in _SUMMED})
    return replace(out, stats=RenderStats.from_dict(stats))


def _tree(client: Any, futures: list) -> Any:
    """The futures joined pairwise in order (front over back) until one is left."""
    while len(futures) > 1:
        pairs = [
            client.submit(_over_task, futures[i], futures[i + 1], pure=False)
            for i in range(0, len(futures) - 1, 2)
        ]
        futures = pairs + futures[len(futures) - len(futures) % 2 :]
    return futures[0]


def render(
    path: str | os.PathLike,
    view: Any,
    tf: Any,
    options: RenderOptions | None = None,
    *,
    client: Any,
    parts: int | None = None,
) -> RenderResult:
    """Render the ``.cvr`` at ``path`` on a Dask cluster (module docstring).

    ``view``, ``tf``, ``options``: as :func:`core.render.render` (``early_termination`` is
    turned off, each task runs one thread).  ``client``: a ``dask.distributed.Client``,
    ``"tcp://HOST:PORT"`` or ``"local:N"``.  ``parts``: runs of layers (default: the
    cluster's worker threads).  Every worker must see ``path`` (a shared file system).
    """
    t0 = time.perf_counter()
    p = os.fspath(path)
    header = cvrfile.read_header(p)
    opts = replace(options or RenderOptions(), early_termination=False, threads=1).resolved()
    route = render_path(tuple(header["shape"]), view, tf, opts)
    if route not in PART_PATHS:
        raise CvrSettingsError(
            f"a cluster render cuts the layers of the {', '.join(PART_PATHS)} paths; this view "
            f"takes {route!r} (quality paper, or an eye inside or next to the volume)"
        )
    stamp = _stamp(p)
    with connect(client) as c:
        k = int(parts) if parts else max(1, sum(c.nthreads().values()))
        if not 1 <= k <= 4096:
            raise CvrSettingsError(f"parts must be 1 to 4096, got {parts!r}")
        futures = [
            c.submit(_part_task, stamp, view, tf, opts, (i, k), pure=False) for i in range(k)
        ]
        root = c.submit(_finish_task, stamp, view, tf, opts, _tree(c, futures), pure=False)
        (out,) = gather(c, [root])
    stats = out.stats.to_dict()
    stats.update(seconds=time.perf_counter() - t0, parts=k)
    return replace(out, stats=RenderStats.from_dict(stats))

