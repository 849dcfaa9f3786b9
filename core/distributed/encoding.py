"""Encode on a Dask cluster: the encoder's own slab passes, each slab a task.

:func:`encode` hands :func:`core.codec.encoder.encode_slabs` a
:class:`~core.distributed.source.SlabSource` (each worker opens the data itself) and a
:class:`~core.distributed.cluster.ClusterWorkers` mapper.  Every pass the encoder makes
over slabs of subcube rows runs as one task per slab, a window of them in flight: the
value-range scan (each task's min and max, combined on the client: exact in any order),
the empty-subcube scan, the spectra of the step search's sample, and the coding passes
(quantize, run-length code and measure the error of one slab).  The step search runs on
the client, on the sample's spectra.  A coding task keeps its slab's run-length tokens in
its worker's memory and sends the client their symbol counts, subcube ids, DC values and
errors; the client sums the counts into the one Huffman table and each slab is packed
with it where its tokens are (past ``TOKEN_BYTES`` of tokens, with the sample's table,
the later slabs by their own tasks).  The file is byte for byte the one-process file;
only the ``encode_seconds`` stat (the run's wall time) differs.

:func:`encode` gathers the packed slabs into one CompressedVolume on the client.
:func:`encode_file` streams them into the file instead, a window of slabs at a time
(:func:`core.format.cvrfile.write_parts`): the client holds the index (every stream's
bit length) and the DC plane, never the whole payload.
"""

from __future__ import annotations

import os
from typing import Any

from ..codec import CompressedVolume, EncodeSettings
from ..codec.encoder import encode_slabs, encode_slabs_streamed
from ..codec.settings import Cancel, Progress
from ..format import cvrfile
from .cluster import ClusterWorkers, connect
from .source import open_source

__all__ = ["encode", "encode_file"]


def encode(
    data: Any,
    settings: EncodeSettings | None = None,
    *,
    client: Any,
    progress: Progress | None = None,
    cancel: Cancel | None = None,
) -> CompressedVolume:
    """Compress a volume on a Dask cluster (module docstring).

    ``data``: a ``.npy`` path, a Zarr / OME-Zarr store (``STORE.zarr:/inner``), an HDF5
    dataset (``FILE.h5:/dataset``), a ``np.memmap``, a :class:`~core.volume.Volume` whose
    data is one, or a ``dask.array.Array`` (:func:`~core.distributed.source.open_source`).
    ``client``: a ``dask.distributed.Client``, ``"tcp://HOST:PORT"`` or ``"local:N"``.
    Returns the CompressedVolume :func:`core.codec.encode` gives the same data.
    """
    source, geometry = open_source(data)
    with connect(client) as c:
        return encode_slabs(source, geometry, settings, progress, cancel, ClusterWorkers(c))


def encode_file(
    data: Any,
    output: str | os.PathLike,
    settings: EncodeSettings | None = None,
    *,
    client: Any,
    progress: Progress | None = None,
    cancel: Cancel | None = None,
) -> dict:
    """:func:`encode` to the ``.cvr`` file ``output``, written atomically (nothing is written
    when a task fails: the file appears complete or not at all) with the payload streamed:
    each slab's packed rows are fetched from the worker holding them and written in order
    (:func:`core.format.cvrfile.write_parts`), so the client holds a window of slabs' rows,
    never the whole payload.  Returns the file's header (:func:`core.format.cvrfile.
    read_header`: shape, source dtype, stats, file size)."""
    source, geometry = open_source(data)
    with connect(client) as c:
        cv, rows = encode_slabs_streamed(
            source, geometry, settings, progress, cancel, ClusterWorkers(c)
        )
        cvrfile.write_parts(output, cv, rows)
    return cvrfile.read_header(output)
