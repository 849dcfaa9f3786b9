"""Encode and render on a Dask cluster: the codec's slab tasks and the renderer's layer
parts run on ``dask.distributed`` workers, and the results are the same as in one process.

Modules:

* :mod:`~core.distributed.cluster` -- :func:`connect` (a ``Client``, ``"tcp://HOST:PORT"``
  of a running scheduler, or ``"local:N"``: a ``LocalCluster`` of N single-threaded worker
  processes on 127.0.0.1) and :class:`ClusterWorkers`, the cluster as a mapper with the
  :class:`core.workers.Workers` interface (``threads``, an ordered ``map`` and ``imap``,
  and ``imap_held`` / ``imap_handles``: results left in the workers' memory).
* :mod:`~core.distributed.source` -- volumes that every worker opens itself (a ``.npy``
  file or memory map, a Zarr / OME-Zarr store, an HDF5 dataset, a ``dask.array``), read
  in slabs of voxel rows along axis 0: a task ships a path and a row range, never voxels.
* :mod:`~core.distributed.encoding` -- :func:`encode` and :func:`encode_file`: the encoder's
  own passes (:func:`core.codec.encoder.encode_slabs`: value range, empty subcubes, the
  step search's spectra, the coding passes) with each slab a task on the cluster; the
  client combines the per-slab results in slab order, so the ``.cvr`` is byte for byte the
  one-process file (the ``encode_seconds`` stat aside: it is the wall time of the run).
  The run-length tokens and the packed slabs stay on the workers; :func:`encode_file`
  streams the packed slabs into the file, so no node holds the whole payload.
* :mod:`~core.distributed.rendering` -- :func:`render`: each task renders one depth-ordered
  part of the layers from the ``.cvr`` (opened by the worker, its streams read by range)
  into base-plane partials
  (premultiplied colour, opacity, light-weighted depth), composited by a tree of "over"
  tasks in view order, then warped once (:mod:`core.render.layers`).

Dask is optional: nothing here imports it until a cluster is used, and a missing install
is one :class:`~core.errors.CvrSettingsError` line naming ``pip install dask[distributed]``.
"""

from __future__ import annotations

from typing import Any

__all__ = ["ClusterWorkers", "connect", "encode", "encode_file", "open_source", "render"]


def __getattr__(name: str) -> Any:
    """The public names, each module imported when first used (none imports dask)."""
    if name in ("ClusterWorkers", "connect"):
        from . import cluster

        return getattr(cluster, name)
    if name == "open_source":
        from .source import open_source

        return open_source
    if name in ("encode", "encode_file"):
        from . import encoding as module

        return getattr(module, name)
    if name == "render":
        from .rendering import render

        return render
    raise AttributeError(f"module 'core.distributed' has no attribute {name!r}")
