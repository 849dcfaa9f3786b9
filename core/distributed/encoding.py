"""Encode on a Dask cluster: the encoder's own slab passes, each slab a task.

:func:`encode` hands :func:`core.codec.encoder.encode_slabs` a
:class:`~core.distributed.source.SlabSource` (each worker opens the data itself) and a
:class:`~core.distributed.cluster.ClusterWorkers` mapper.  Every pass the encoder makes
over slabs of subcube rows runs as one task per slab: the value-range scan (each task's
min and max, combined on the client: exact in any order), the empty-subcube scan, the
spectra of the step search's sample, and the coding passes (quantize, run-length code and
measure the error of one slab).  The client keeps what the one-process encoder keeps --
the sample's spectra for the step search and each slab's run-length tokens -- and builds
the Huffman table and the payload from them in slab order, so the file is byte for byte
the one-process file; only the ``encode_seconds`` stat (the run's wall time) differs.

The payload is assembled on the client: its memory holds every slab's tokens (or, past
``TOKEN_BYTES``, their packed bits) until the file is written, as in one process.
"""

from __future__ import annotations

import os
from typing import Any

from ..codec import CompressedVolume, EncodeSettings
from ..codec.encoder import encode_slabs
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
) -> CompressedVolume:
    """:func:`encode`, then the ``.cvr`` written atomically to ``output`` (nothing is
    written when a task fails: the file appears complete or not at all)."""
    cv = encode(data, settings, client=client, progress=progress, cancel=cancel)
    cvrfile.write(output, cv)
    return cv
