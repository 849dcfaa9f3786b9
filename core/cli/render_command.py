"""``python -m core render``: render a .cvr to a self-describing OpenEXR (and PNG preview).

Both outputs are checked before the render starts (different files, neither an input,
each a writable regular-file path) and written as one :func:`core.files.atomic.atomic_batch`:
the EXR and the PNG are complete in temporaries before either is renamed, and the old
preview is removed before the new EXR takes its name, so an interrupted command leaves
the old pair, the old EXR or the new EXR without a preview, or the new pair.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ..errors import CvrSettingsError
from ..format import cvrfile
from ..render.camera import fit_pixel_size, orthographic_view
from ..render.pipeline import RenderOptions, render, render_raycast
from ..render.transfer import TransferFunction, load_table
from ..workers import resolve_threads

__all__ = ["render_command", "render_file"]


def _transfer(kind: str, k: float, table: str | None) -> TransferFunction:
    if kind == "table":
        if not table:
            raise CvrSettingsError("--tf table needs --table FILE (CSV or JSON with D,R,G,B,A)")
        return load_table(table, k=k)
    if table:
        raise CvrSettingsError("--table is only used with --tf table")
    return TransferFunction(kind, k)


def render_file(
    path: str,
    *,
    view_dir=(1.0, 0.0, 0.0),
    up=None,
    size=None,
    pixel_size: float | None = None,
    tf: TransferFunction | None = None,
    method: str = "fourier",
    quality: str = "balanced",
    samples: int = 1,
    threads: int | None = None,
    dask: str | None = None,
):
    """Open a .cvr, frame the default orthographic view and render it.

    Framing: ``pixel_size`` voxels per pixel (default 1) with an image just large enough
    for the volume; with ``size`` and no ``pixel_size``, the whole volume fitted into an
    image of that size (:func:`core.render.camera.fit_pixel_size`).

    Returns ``(result, view, cv, seconds, cpu_seconds)`` where ``seconds`` is the wall time
    from opening the file to the finished image in memory (entropy decoding included for
    ``fourier``, full decoding for ``raycast``; file writing excluded) and ``cpu_seconds``
    the processor time of the process over the same span, all threads.  ``samples`` rays
    per pixel and axis (``raycast`` only) give the antialiased ground truth.  ``threads``:
    worker threads of a ``fourier`` render (None: ``$CVR_THREADS``, else every core;
    :mod:`core.workers`), checked before the file is read.  ``dask``: a scheduler address
    (``tcp://HOST:PORT``) or ``local:N``: a ``fourier`` render's parts of layers run on that
    Dask cluster (:mod:`core.distributed.rendering`; every worker reads ``path``, the client
    only its header, and ``cv`` is returned as that header).
    """
    if samples != 1 and method != "raycast":
        raise CvrSettingsError("--supersample applies to --method raycast only")
    threads = resolve_threads(threads)
    if dask is not None:
        return _render_on_cluster(path, view_dir, up, size, pixel_size, tf, method, quality, dask)
    t0, c0 = time.perf_counter(), time.process_time()
    cv = cvrfile.read(path)
    tf = tf or TransferFunction("exponential", 1.0)
    if pixel_size is None:
        pixel_size = 1.0 if size is None else fit_pixel_size(cv.shape, view_dir, size, up=up)
    view = orthographic_view(cv.shape, view_dir, up=up, size=size, pixel_size=pixel_size)
    if method == "fourier":
        res = render(cv, view, tf, quality=quality, threads=threads)
    elif method == "raycast":
        res = render_raycast(cv, view, tf, samples=samples)
    else:
        raise CvrSettingsError(f"method must be 'fourier' or 'raycast', got {method!r}")
    return res, view, cv, time.perf_counter() - t0, time.process_time() - c0


def _render_on_cluster(path, view_dir, up, size, pixel_size, tf, method, quality, dask):
    """:func:`render_file` of a ``fourier`` render on a Dask cluster (``dask``: its address)."""
    from ..distributed import connect
    from ..distributed import render as cluster_render

    if method != "fourier":
        raise CvrSettingsError("--dask renders with --method fourier only")
    with connect(dask) as client:  # a bad address or a missing Dask fails before any work
        t0, c0 = time.perf_counter(), time.process_time()
        header = cvrfile.read_header(path)
        shape = tuple(int(s) for s in header["shape"])
        tf = tf or TransferFunction("exponential", 1.0)
        if pixel_size is None:
            pixel_size = 1.0 if size is None else fit_pixel_size(shape, view_dir, size, up=up)
        view = orthographic_view(shape, view_dir, up=up, size=size, pixel_size=pixel_size)
        res = cluster_render(path, view, tf, RenderOptions(quality=quality), client=client)
    return res, view, header, time.perf_counter() - t0, time.process_time() - c0


def render_command(a) -> int:
    """The CLI handler (arguments from core.cli)."""
    from ..files.atomic import atomic_batch
    from ..files.guards import output_targets, shown
    from ..image import exr, png

    output_targets([a.output, a.preview], [a.input, a.table])  # before any work
    tf = _transfer(a.tf, a.k, a.table)
    res, view, cv, seconds, cpu_seconds = render_file(
        a.input,
        view_dir=a.view_dir,
        up=a.up,
        size=a.size,
        pixel_size=a.pixel_size,
        tf=tf,
        method=a.method,
        quality=a.quality,
        samples=a.supersample,
        threads=a.threads,
        dask=a.dask,
    )
    block = cv["settings"]["block"] if isinstance(cv, dict) else cv.settings.block
    attrs = {
        "cvr.pixel_to_index": view.pixel_to_index,
        "cvr.view_dir": json.dumps([float(x) for x in view.view_dir]),
        "cvr.method": a.method,
        "cvr.quality": a.quality,
        "cvr.tf": tf.kind,
        "cvr.k": float(tf.k),
        "cvr.block": int(block),
        "cvr.source": Path(a.input).name,
        "cvr.render_seconds": float(seconds),
        "cvr.cpu_seconds": float(cpu_seconds),
        "cvr.threads": int(res.stats.threads or 1),
        "cvr.supersample": int(a.supersample),
    }
    depth = np.where(np.isfinite(res.depth), res.depth, np.float32(1e10)).astype(np.float32)
    with atomic_batch():  # renamed only when both are complete, the EXR first
        exr.write_exr(a.output, res.rgba, depth=depth, attributes=attrs, half=a.half)
        if a.preview:
            png.write_png(a.preview, res.rgba, exposure="auto" if tf.kind == "xray" else None)
    msg = f"{shown(a.output)}: {view.width}x{view.height}, {a.method}/{tf.kind}, {seconds:.3f} s"
    if a.preview:
        msg += f", preview {shown(a.preview)}"
    print(msg)
    return 0
