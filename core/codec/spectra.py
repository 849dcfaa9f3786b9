"""Reading coefficients out of a :class:`CompressedVolume`: entropy-decoded rows, their
dequantized DHT spectra (Eq. 12), and what the renderers project (cropped to the volume,
scaled to normalised density); see docs/rendering.md.

What is stored is the transform of the subcube itself, not of the zero-padded subcube of
Fig. 3: the padded spectrum is an exact linear function (trigonometric interpolation) of
the unpadded one, so the renderer applies the padding ``Z`` at render time.  The DFT of
Eq. 1 follows exactly from the DHT with one flip per block
(:func:`core.codec.hartley.dht_to_dft`).
"""

from __future__ import annotations

import numpy as np

from ..errors import CvrFormatError, CvrSettingsError
from . import blocks, hartley, quantize, transforms, zigzag
from .entropy import _stop_limit, decode_rows
from .model import CompressedVolume
from .settings import EncodeSettings

__all__ = [
    "entropy_rows",
    "spectra_from_rows",
    "decode_spectra",
    "rows_to_spectra",
    "rows_to_coefficients",
    "prefix_coefficients",
    "edge_subcubes",
    "crop_to_volume",
    "render_spectra",
    "stream_bytes",
]


def entropy_rows(
    cv: CompressedVolume, ids: np.ndarray | None = None, stop: int | None = None
) -> np.ndarray:
    """Entropy-decoded integer rows ``[step_delta, dc_q, ac_q...]`` of stored subcubes,
    int32 (B, row_length); ``ids`` must be non-empty subcubes (default: all stored ones).
    With ``stop``, only the first ``stop`` row entries are decoded (the rest are zero): the
    zig-zag prefix a coarse level of detail needs (:mod:`core.render.lod`).

    The decoder advances every requested stream one token per step, so its cost per call
    is set by the longest stream: decode many subcubes per call (thousands), not a few.
    """
    if cv.ac_stored is not None:
        return _format2_rows(cv, ids, stop)
    stored = cv.block_ids
    if ids is None:
        rows_idx = np.arange(len(stored))
    else:
        ids = np.asarray(ids, dtype=np.int64)
        rows_idx = np.searchsorted(stored, ids)
        if np.any(rows_idx >= len(stored)) or np.any(
            stored[np.minimum(rows_idx, len(stored) - 1)] != ids
        ):
            raise CvrSettingsError(
                "entropy_rows: some requested subcubes are empty or out of range"
            )
    if len(rows_idx) == 0:
        return np.zeros((0, cv.encoded.row_length), dtype=np.int32)
    return _stream_rows(cv, rows_idx, stop)


def stream_bytes(offsets: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where streams at bit ``offsets`` of ``lengths`` bits lie in the payload: the indices
    of the bytes they cover (the union of their byte ranges, ascending, each byte once)
    and each stream's bit offset in those bytes gathered in that order (uint64)."""
    offsets = np.asarray(offsets, dtype=np.uint64)
    first = (offsets >> np.uint64(3)).astype(np.int64)
    end = ((offsets + np.asarray(lengths, dtype=np.uint64) + np.uint64(7)) >> np.uint64(3))
    end = np.maximum(end.astype(np.int64), first + 1)  # an empty stream still peeks a byte
    if not offsets.size:
        return np.zeros(0, np.int64), np.zeros(0, np.uint64)
    order = np.argsort(first, kind="stable")
    a, b = first[order], end[order]
    reach = np.maximum.accumulate(b)
    starts = np.flatnonzero(np.r_[True, a[1:] > reach[:-1]])  # a gap begins a new run
    run_lo, run_hi = a[starts], np.maximum.reduceat(b, starts)
    size = run_hi - run_lo
    base = np.r_[0, np.cumsum(size)[:-1]]  # where each run starts among the gathered bytes
    index = np.repeat(run_lo - base, size) + np.arange(int(size.sum()))
    run_of = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(order)]))
    new = np.empty(len(order), np.uint64)
    new[order] = ((base[run_of] + a - run_lo[run_of]) * 8).astype(np.uint64)
    return index, new + (offsets & np.uint64(7))


def _stream_rows(cv: CompressedVolume, rows_idx: np.ndarray, stop: int | None) -> np.ndarray:
    """Entropy-decoded rows ``rows_idx`` of ``cv.encoded`` (int32).  A payload mapped from
    its file (``np.memmap``: :func:`core.format.cvrfile.read` with ``map_payload``) is read
    by range: only the bytes of these rows' streams are gathered and decoded."""
    offs = cv.bit_offsets[rows_idx]
    lens = np.asarray(cv.encoded.bit_lengths, dtype=np.uint64)[rows_idx]
    if isinstance(cv.encoded.payload, np.memmap):
        index, at = stream_bytes(offs, lens)
        gathered = np.asarray(cv.encoded.payload[index], dtype=np.uint8)
        return decode_rows(gathered, at, cv.encoded.table, cv.encoded.row_length, lens, stop=stop)
    return decode_rows(
        cv.encoded.payload,
        offs,
        cv.encoded.table,
        cv.encoded.row_length,
        lens,
        words=cv.payload_words,
        stop=stop,
        windows=cv.payload_windows,
    )


def _format2_rows(cv: CompressedVolume, ids: np.ndarray | None, stop: int | None) -> np.ndarray:
    """:func:`entropy_rows` of a format-2 volume: the DC from the plane, the AC from the
    streams of the subcubes that have one."""
    if stop is not None:
        stop = _stop_limit(stop, cv.m**3 + 1)  # validated as the stream decoder does
    ids = cv.block_ids if ids is None else np.asarray(ids, dtype=np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= cv.empty.size or cv.empty[ids].any()):
        raise CvrSettingsError("entropy_rows: some requested subcubes are empty or out of range")
    out = np.zeros((len(ids), cv.m**3 + 1), dtype=np.int32)
    if not len(ids):
        return out
    if stop is None or stop > 1:
        out[:, 1] = cv.dc_plane[ids]
    have = np.flatnonzero(cv.ac_stored[ids])
    if len(have) and (stop is None or stop > 2):
        idx = np.searchsorted(cv.stream_ids, ids[have])
        ac_stop = None if stop is None else stop - 2
        out[have, 2:] = _stream_rows(cv, idx, ac_stop)
    return out


def spectra_from_rows(
    cv: CompressedVolume,
    rows: np.ndarray,
    dtype: type = np.float64,
    scale: float = 1.0,
    batch_last: bool = False,
) -> np.ndarray:
    """Dequantized DHT spectra (Eq. 12 coefficients, (B, m, m, m) of ``dtype``, times
    ``scale``; ``batch_last``: a view of (m, m, m, B) memory) of rows from
    :func:`entropy_rows`."""
    if len(rows) == 0:
        return np.zeros((0, cv.m, cv.m, cv.m), dtype=dtype)
    return rows_to_spectra(
        np.asarray(rows), cv.step_base, cv.dc_step, cv.settings, dtype, scale, batch_last
    )


def decode_spectra(cv: CompressedVolume, ids: np.ndarray | None = None) -> np.ndarray:
    """Dequantized DHT spectra (Eq. 12 coefficients) of stored subcubes, (B, m, m, m) float64.

    ``ids`` are subcube numbers that must be non-empty (default: all stored ones).
    Only their streams are entropy-decoded (each stream is addressable on its own).
    """
    return spectra_from_rows(cv, entropy_rows(cv, ids))


def rows_to_coefficients(
    rows: np.ndarray,
    step_base: int,
    dc_step: float,
    settings: EncodeSettings,
    dtype: type = np.float64,
    scale: float = 1.0,
    batch_last: bool = False,
) -> np.ndarray:
    """Dequantize decoded integer rows ``[step_delta, dc_q, ac_q...]`` to the stored
    transform's (B, m, m, m) coefficients (DHT or DCT, ``settings.transform``; times
    ``scale``; ``batch_last``: a view of (m, m, m, B) memory,
    :func:`core.codec.quantize.dequantize_rows`)."""
    m = settings.block + 2 * settings.overlap
    steps = _row_steps(step_base, rows, dc_step, settings.transform)
    order = zigzag.coefficient_order(m, settings.zigzag)
    table = quantize.frequency_table(m, settings.freq_weight)
    return quantize.dequantize_rows(
        rows[:, 1:], steps, table, dc_step, order, m, dtype, scale, batch_last=batch_last
    )


def rows_to_spectra(
    rows: np.ndarray,
    step_base: int,
    dc_step: float,
    settings: EncodeSettings,
    dtype: type = np.float64,
    scale: float = 1.0,
    batch_last: bool = False,
) -> np.ndarray:
    """Dequantize decoded integer rows ``[step_delta, dc_q, ac_q...]`` to (B, m, m, m) DHT
    spectra (Eq. 12; a DCT file's coefficients through the separable map of
    :func:`core.codec.transforms.dct_to_dht`), times ``scale``; ``batch_last``: a view of
    (m, m, m, B) memory."""
    tr = transforms.transform(settings.transform or "dht")
    if tr.name == "dht":
        return rows_to_coefficients(
            rows, step_base, dc_step, settings, dtype, scale, batch_last
        )
    c = rows_to_coefficients(rows, step_base, dc_step, settings, dtype, scale)
    h = tr.to_dht(c, dtype)
    if batch_last:
        B, m = h.shape[0], h.shape[1]
        mem = np.ascontiguousarray(h.reshape(B, -1).T)
        return mem.reshape(m, m, m, B).transpose(3, 0, 1, 2)
    return h


def _row_steps(
    step_base: int, rows: np.ndarray, dc_step: float, transform: str | None
) -> np.ndarray:
    """Each row's AC quantization step, float64: the DCT codec's one global step (the DC
    step: any positive value, so a PSNR target is met closely), or the DHT codec's step
    code (row column 0, relative to ``step_base``)."""
    if transform == "dct":
        return np.full(len(rows), float(dc_step))
    codes = step_base + rows[:, 0].astype(np.int64)
    if codes.size and np.abs(codes).max() > quantize.MAX_STEP_CODE:
        raise CvrFormatError("a subcube's quantization step code is out of range (corrupt data)")
    return quantize.step_from_code(codes)


def prefix_coefficients(
    cv: CompressedVolume, rows: np.ndarray, count: int, scale: float = 1.0
) -> np.ndarray:
    """The first ``count`` dequantized coefficients of each row in zig-zag order (DC
    first), float32 (B, count), times ``scale``: what :func:`rows_to_spectra` puts at those
    zig-zag positions, without scattering whole spectra."""
    m = cv.m
    steps = _row_steps(cv.step_base, rows, cv.dc_step, cv.transform) * scale
    order = zigzag.coefficient_order(m, cv.settings.zigzag)[:count]
    table = quantize.frequency_table(m, cv.settings.freq_weight).reshape(-1)[order]
    out = rows[:, 1 : 1 + count].astype(np.float32)
    out *= (steps[:, None] * table[None, :]).astype(np.float32)
    out[:, 0] = rows[:, 1] * np.float32(cv.dc_step * scale)
    return out


def edge_subcubes(cv: CompressedVolume, ids: np.ndarray) -> np.ndarray:
    """Which subcubes ``ids`` have stored voxels outside the volume (bool (B,)): the ones
    :func:`crop_to_volume` crops."""
    lo = blocks.block_origins(cv.grid, cv.settings.block, ids) - cv.settings.overlap
    return np.any(lo + cv.m > np.asarray(cv.shape), axis=1) | np.any(lo < 0, axis=1)


def crop_to_volume(cv: CompressedVolume, ids: np.ndarray, spectra: np.ndarray) -> np.ndarray:
    """Zero the part of edge subcubes that lies outside the volume, in place; returns ``spectra``.

    Quantization noise of a subcube reaches every voxel of its stored block, including the
    zero padding past the volume's far edges.  :func:`core.codec.decode` crops that away; a
    renderer that projects the spectra would integrate it.  For the (few) subcubes crossing
    an edge this projects the spectrum back onto the voxels inside the volume (inverse DHT,
    mask, DHT), so rendering sees exactly what decoding gives.
    """
    n, ov = cv.settings.block, cv.settings.overlap
    m = cv.m
    lo = blocks.block_origins(cv.grid, n, ids) - ov  # stored local origin
    edge = edge_subcubes(cv, ids)
    if not edge.any():
        return spectra
    sel = np.flatnonzero(edge)
    r = np.arange(m)
    pos = lo[sel][:, :, None] + r[None, None, :]  # (E, 3, m) global index per local index
    ok = (pos >= 0) & (pos < np.asarray(cv.shape)[None, :, None])
    mask = ok[:, 0, :, None, None] & ok[:, 1, None, :, None] & ok[:, 2, None, None, :]
    vox = hartley.idht3(spectra[sel])
    spectra[sel] = hartley.dht3(np.where(mask, vox, 0.0))
    return spectra


def render_spectra(
    cv: CompressedVolume,
    ids: np.ndarray,
    rows: np.ndarray | None = None,
    dtype: type = np.float64,
    batch_last: bool = False,
) -> np.ndarray:
    """What the renderers project: spectra of any subcubes ``ids`` (empty ones are zero),
    cropped to the volume (:func:`crop_to_volume`) and scaled to normalised density
    (divided by the value range), (B, m, m, m) of ``dtype``.  Only the stored ones are
    decoded; ``rows``, when given, are their entropy-decoded rows (:func:`entropy_rows` of
    the stored subcubes among ``ids``, in order), decoded earlier in a larger batch.
    ``batch_last``: when no subcube is empty, a view of (m, m, m, B) memory (the layer
    projections' layout, :func:`core.codec.quantize.dequantize_rows`); the values are the
    same either way.
    """
    ids = np.asarray(ids, dtype=np.int64)
    have = ~cv.empty[ids]
    # normalised density, folded into the steps; a constant volume (range 0) projects zeros
    scale = 1.0 / cv.value_range if cv.value_range > 0 else 0.0
    if have.all() and len(ids):  # no empty subcube among them: no zero-filled copy
        if rows is None:
            rows = entropy_rows(cv, ids)
        return crop_to_volume(cv, ids, spectra_from_rows(cv, rows, dtype, scale, batch_last))
    spec = np.zeros((len(ids), cv.m, cv.m, cv.m), dtype=dtype)
    if np.any(have):
        if rows is None:
            rows = entropy_rows(cv, ids[have])
        deq = spectra_from_rows(cv, rows, dtype, scale)
        spec[have] = crop_to_volume(cv, ids[have], deq)
    return spec
