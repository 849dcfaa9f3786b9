"""The encoder (paper Sec. 2, Fig. 1a): a volume to a :class:`CompressedVolume`.

Pipeline per subcube (all subcubes batched through each stage):

1. subtract the volume minimum, so background is 0 and zero padding means "empty";
2. split into n^3 subcubes (optionally the paper's (n+2)^3 overlap) -- :mod:`core.codec.blocks`;
3. the orthonormal 3-D DCT-II, or the paper's DHT of Eq. 12 -- :mod:`core.codec.transforms`;
4. quantize, Eqs. 2-4 or a PSNR target -- :mod:`core.codec.quantize`,
   :mod:`core.codec.rate_control`;
5. 3-D zig-zag order -- :mod:`core.codec.zigzag`;
6. run-length + canonical Huffman coding, one stream per subcube -- :mod:`core.codec.entropy`;
   for the DCT the DC values form one plane of their own (:mod:`core.codec.dc_plane`) and
   a subcube's stream holds only its AC coefficients (none when they are all zero).

The encoder reads the volume in slabs of whole subcube rows along axis 0
(``SLAB_VOXELS``), so a memory-mapped volume larger than memory (see
:class:`core.volume.Volume`) is compressed in bounded memory: up to
``SEARCH_COEFFICIENTS`` stored coefficients the PSNR step search sees every spectrum;
above it a fixed random sample (searched once more against the measured error when the
first coding pass misses), and every slab is then transformed, coded and checked on its
own.  The PSNR reached is always measured exactly, on what :func:`core.codec.decode`
returns.  The Huffman table is the optimal one for all tokens while they fit
``TOKEN_BYTES``, else the sample's.  A slab task codes its slab to run-length tokens and
hands back only their symbol counts (and its subcube ids, DC values and errors): the
tokens stay where they were made (a Dask worker's memory, :mod:`core.distributed`) until
the table is known, and each slab is then packed there, so only the packed bits travel.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from functools import partial

import numpy as np

from ..errors import CvrSettingsError
from ..volume import Volume
from ..workers import Workers, resolve_threads
from . import blocks, dc_plane, quantize, rate_control, transforms, zigzag
from .entropy import (
    EncodedRows,
    encode_token_parts,
    join_encoded,
    table_of_frequencies,
    token_frequencies,
)
from .huffman import HuffmanTable
from .model import CompressedVolume, add_offset, wide_range
from .rle import NUM_SYMBOLS, tokenize_rows, valid_symbol_mask
from .settings import Cancel, EncodeSettings, Progress, check_cancel
from .spectra import rows_to_coefficients

__all__ = ["Geometry", "encode", "encode_slabs", "encode_slabs_streamed"]

DC_BITS_REFERENCE = 16  # DC precision in reference (bits) mode: value range / 2^16
# The encoder reads the volume in slabs of whole block rows along axis 0 of about this many
# voxels (a memory-mapped volume larger than memory is read once per pass, never whole) ...
SLAB_VOXELS = 1 << 22
# ... and keeps the spectra of every non-empty subcube for the step search and the coding
# pass while they hold at most this many coefficients (256 MiB of float64).  Above it the
# search runs on a fixed random sample of SAMPLE_COEFFICIENTS and the coding pass
# transforms and codes slab by slab.
SEARCH_COEFFICIENTS = 1 << 25
SAMPLE_COEFFICIENTS = 1 << 22
# The DCT codec searches its (continuous) step on at most this many coefficients, a fixed
# random sample of subcubes above it: its MSE is exact per subcube by Parseval, so a sample
# of 8192 subcubes lands within a few hundredths of a dB (the coding pass measures the
# whole volume and rescales the step when it lands further off).
DCT_SEARCH_COEFFICIENTS = 1 << 22
# A sampled volume keeps its run-length tokens (6 bytes each) for one optimal Huffman
# table while they take at most this much; beyond it, slabs are packed with the table of
# the sample's tokens as they are coded (slightly larger payloads).
TOKEN_BYTES = 1 << 28
# A sampled volume's first coding pass may land this far above the target (about 2.7 step
# codes); below the target or further above, the step is searched once more on the sample
# against the measured error, at the cost of a second coding pass.
SAMPLE_TOLERANCE_DB = 1.0
# The DCT codec's step is continuous: a pass landing more than this above the target (a
# sampled search's misjudgement) is coded again with the step rescaled by the measured
# miss, at most DCT_RETRIES times; a pass below the target is always coded again.
DCT_TOLERANCE_DB = 0.08
DCT_RETRIES = 3
MAX_CODE = quantize.MAX_STEP_CODE  # the DCT's step code is informative: kept in range


def _monotone(progress: Progress) -> Progress:
    """``progress`` that never goes back (a retried coding pass reports its slabs again)."""
    done = [0.0]

    def report(fraction: float, message: str) -> None:
        done[0] = max(done[0], float(fraction))
        progress(done[0], message)

    return report


def _slab_range(data: np.ndarray, span: tuple[int, int]) -> tuple[float, float]:
    """Minimum and maximum of voxel rows ``span[0] <= i < span[1]`` (axis 0) of the volume."""
    part = data[span[0] : span[1]]
    return float(part.min()), float(part.max())


def _value_range(
    data: np.ndarray, cancel: Cancel | None = None, workers: Workers | None = None
) -> tuple[float, float]:
    """Minimum and maximum of the volume, read one slab of ``SLAB_VOXELS`` at a time: the
    slabs' own ranges (as many at once as ``workers`` runs), then their min and max (exact
    in any order, so any mapper gives the same range)."""
    workers = workers or Workers(1)
    per = max(1, SLAB_VOXELS // max(1, int(data.shape[1]) * int(data.shape[2])))
    spans = [(i, min(i + per, int(data.shape[0]))) for i in range(0, data.shape[0], per)]
    lo, hi = np.inf, -np.inf
    check_cancel(cancel)
    for a, b in workers.imap(partial(_slab_range, data), spans):
        check_cancel(cancel)
        lo, hi = min(lo, a), max(hi, b)
    return lo, hi


def _slab_ids(rows: tuple[int, int], grid: tuple[int, int, int], local: np.ndarray) -> np.ndarray:
    """Flat block ids of the slab's blocks numbered ``local`` (C order within the slab)."""
    return rows[0] * grid[1] * grid[2] + np.asarray(local, dtype=np.int64)


def _in_slab(ids: np.ndarray, rows: tuple[int, int], grid: tuple[int, int, int]) -> slice:
    """The run of sorted ``ids`` lying in block rows ``rows``."""
    per_row = grid[1] * grid[2]
    lo, hi = np.searchsorted(ids, [rows[0] * per_row, rows[1] * per_row])
    return slice(int(lo), int(hi))


def _live_ids(
    data: np.ndarray, vmin: float, n: int, overlap: int, dtype: type, rows: tuple[int, int]
) -> np.ndarray:
    """Flat ids of the blocks of slab ``rows`` whose (expanded) region holds a voxel other
    than ``vmin`` (one slab task: it reads only that slab of ``data``)."""
    grid = blocks.block_grid(data.shape, n)
    win = blocks.slab_windows(data, n, overlap, rows, vmin, dtype)
    return _slab_ids(rows, grid, np.flatnonzero((win != 0).any(axis=(3, 4, 5)).reshape(-1)))


def _nonzero_blocks(
    data: np.ndarray,
    vmin: float,
    n: int,
    overlap: int,
    slabs: list,
    cancel: Cancel | None,
    dtype: type = np.float32,
    workers: Workers | None = None,
) -> np.ndarray:
    """Flat ids of blocks whose (expanded) region holds a voxel other than ``vmin``."""
    workers = workers or Workers(1)
    live = partial(_live_ids, data, vmin, n, overlap, dtype)
    out = []
    check_cancel(cancel)
    for ids in workers.imap(live, slabs):
        check_cancel(cancel)
        out.append(ids)
    return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)


@dataclass(frozen=True)
class _Scan:
    """What the first passes over a volume find: its value range, the subcube grid and
    slabs, the non-empty subcubes ``ids`` (sorted), and the ``sample`` of them whose
    spectra the step search sees (all of them when ``whole``)."""

    shape: tuple[int, ...]
    vmin: float
    vmax: float
    grid: tuple[int, int, int]
    slabs: list
    ids: np.ndarray
    sample: np.ndarray
    whole: bool

    @property
    def vrange(self) -> float:
        """The value range (Python floats: a float32 range of +-3.4e38 does not overflow)."""
        return self.vmax - self.vmin

    @property
    def wide(self) -> bool:
        """Whether the value offset is added in float64 (:func:`wide_range`)."""
        return wide_range(self.vmin, self.vmax)

    @property
    def sample_voxels(self) -> float:
        """The voxel count the sample stands for (empty subcubes have no error)."""
        return float(np.prod(self.shape)) * len(self.sample) / max(1, len(self.ids))


def _scan(
    data: np.ndarray,
    s: EncodeSettings,
    cancel: Cancel | None,
    progress: Progress | None,
    workers: Workers,
) -> _Scan:
    """Value range, empty subcubes and the step search's sample of a volume."""
    n, ov = s.block, s.overlap
    m = n + 2 * ov
    vmin, vmax = _value_range(data, cancel, workers)
    wide = wide_range(vmin, vmax)
    slabs = blocks.slab_rows(data.shape, n, SLAB_VOXELS)
    if progress:
        progress(0.0, "finding empty subcubes")
    ids = (
        _nonzero_blocks(
            data, vmin, n, ov, slabs, cancel, np.float64 if wide else np.float32, workers
        )
        if vmax - vmin > 0
        else np.zeros(0, dtype=np.int64)
    )
    # Every non-empty subcube's spectrum while they fit the search budget (the usual case);
    # above it a fixed random sample for the step search, and the coding pass transforms
    # each slab again.
    budget = SEARCH_COEFFICIENTS if s.transform == "dht" else DCT_SEARCH_COEFFICIENTS
    whole = len(ids) * m**3 <= budget
    if whole:
        sample = ids
    else:
        size = SAMPLE_COEFFICIENTS if s.transform == "dht" else DCT_SEARCH_COEFFICIENTS
        pick = np.random.default_rng(0).choice(
            len(ids), max(1, min(len(ids), size // m**3)), replace=False
        )
        sample = ids[np.sort(pick)]
    grid = blocks.block_grid(data.shape, n)
    return _Scan(tuple(data.shape), vmin, vmax, grid, slabs, ids, sample, whole)


class _SlabBlocks:
    """The subcubes of one slab of block rows (voxels minus ``vmin``, padded past the
    volume's far faces as the transform wants: zero for the DHT, the edge voxel for the
    DCT), gathered a batch at a time: ``blocks[local]`` copies only the subcubes asked for
    (local numbers: C order within the slab) as (B, m, m, m)."""

    def __init__(self, data: np.ndarray, s: EncodeSettings, rows: tuple[int, int], vmin: float):
        edge = transforms.transform(s.transform).edge_padding == "edge"
        self.win = blocks.slab_windows(data, s.block, s.overlap, rows, vmin, edge=edge)

    def __getitem__(self, local: np.ndarray) -> np.ndarray:
        i0, i1, i2 = np.unravel_index(np.asarray(local, np.int64), self.win.shape[:3])
        return self.win[i0, i1, i2]


def _windows(data: np.ndarray, s: EncodeSettings, rows: tuple[int, int], vmin: float):
    """:class:`_SlabBlocks` of the slab ``rows``."""
    return _SlabBlocks(data, s, rows, vmin)


def _slab_spectra(
    data: np.ndarray, vmin: float, s: EncodeSettings, rows: tuple[int, int], ids: np.ndarray
) -> np.ndarray:
    """Coefficients (DCT or DHT) of subcubes ``ids`` (all inside the slab ``rows``),
    float64 (B, m, m, m)."""
    grid = blocks.block_grid(data.shape, s.block)
    m = s.block + 2 * s.overlap
    tr = transforms.transform(s.transform)
    win = _windows(data, s, rows, vmin)
    local = np.asarray(ids, dtype=np.int64) - rows[0] * grid[1] * grid[2]
    out = np.empty((len(ids), m, m, m), dtype=np.float64)
    per = blocks.batch_size(m)
    for i in range(0, len(ids), per):
        out[i : i + per] = tr.forward(win[local[i : i + per]])
    return out


def _spectra(
    data: np.ndarray,
    s: EncodeSettings,
    scan: _Scan,
    cancel: Cancel | None,
    progress: Progress | None,
    frac: tuple[float, float],
    workers: Workers,
) -> np.ndarray:
    """Coefficients (DCT or DHT) of the sampled subcubes, float64 (B, m, m, m), slab by
    slab, as many slabs at once as ``workers`` has threads."""
    m = s.block + 2 * s.overlap
    ids = scan.sample
    out = np.empty((len(ids), m, m, m), dtype=np.float64)
    # one task per slab holding sampled subcubes: its rows and their ids
    runs = [(rows, _in_slab(ids, rows, scan.grid)) for rows in scan.slabs]
    runs = [(rows, sl) for rows, sl in runs if sl.stop > sl.start]
    task = partial(_piece_spectra, data, scan.vmin, s)
    check_cancel(cancel)
    specs = workers.imap(task, [(r, ids[sl]) for r, sl in runs])
    for (_, sl), spec in zip(runs, specs, strict=True):
        check_cancel(cancel)
        out[sl] = spec
        if progress is not None:
            frac_done = frac[0] + (frac[1] - frac[0]) * sl.stop / max(1, len(ids))
            progress(frac_done, "transforming subcubes")
    return out


def _piece_spectra(
    data: np.ndarray, vmin: float, s: EncodeSettings, piece: tuple[tuple[int, int], np.ndarray]
) -> np.ndarray:
    """:func:`_slab_spectra` of one ``(rows, ids)`` piece (a slab task)."""
    return _slab_spectra(data, vmin, s, piece[0], piece[1])


def _coded_rows(
    spec: np.ndarray,
    base: int,
    dc_step: float,
    table: np.ndarray,
    order: np.ndarray,
    s: EncodeSettings,
) -> np.ndarray:
    """Integer rows ``[step_delta, dc_q, ac_q...]`` (int64, (B, m^3 + 1)) of spectra: one
    step code ``base`` in PSNR mode, each subcube's own Eq. 4 code in bits mode."""
    if s.mode == "bits":
        R = quantize.ac_range(spec)
        codes = np.where(R > 0, rate_control.bits_codes(R, s.bits), base).astype(np.int64)
    else:
        codes = np.full(len(spec), base, dtype=np.int64)
    steps = quantize.step_from_code(codes) if s.transform == "dht" else np.full(len(spec), dc_step)
    q = quantize.quantize_rows(
        spec, steps, table, dc_step, s.deadzone, order
    )
    return np.concatenate([(codes - base)[:, None], q], axis=1)


def _sample_table(spec: np.ndarray, base: int, dc_step: float, s: EncodeSettings) -> HuffmanTable:
    """The Huffman code for a volume coded slab by slab: token frequencies of the sampled
    subcubes, weighted 4096 to 1 against every valid symbol, so that any row of any slab
    can be coded while symbols the sample never saw take the long codes."""
    m = s.block + 2 * s.overlap
    table = quantize.frequency_table(m, s.freq_weight)
    order = zigzag.coefficient_order(m, s.zigzag)
    q_rows = _coded_rows(spec, base, dc_step, table, order, s)
    rows_st, _ = _stream_rows(q_rows, np.arange(len(q_rows)), s)
    freqs = np.bincount(tokenize_rows(rows_st).symbols, minlength=NUM_SYMBOLS)
    return HuffmanTable.from_frequencies(4096 * freqs + valid_symbol_mask())


def _first_step(
    spec: np.ndarray,
    s: EncodeSettings,
    scan: _Scan,
    cancel: Cancel | None,
    progress: Progress | None,
) -> tuple[int, float]:
    """Step code and DC step of the first coding pass: in bits mode the median of the
    subcubes' Eq. 4 codes (they are stored against it) and a DC step of the value range
    over ``2^DC_BITS_REFERENCE``; in PSNR mode the step search on the sample."""
    m = s.block + 2 * s.overlap
    if s.mode == "bits":
        R = quantize.ac_range(spec)
        base = int(np.median(rate_control.bits_codes(R, s.bits)[R > 0])) if np.any(R > 0) else 0
        ref_step = scan.vrange * 2.0**-DC_BITS_REFERENCE
        dc_step = (
            float(quantize.step_from_code(quantize.code_for_step(ref_step)))
            if scan.vrange > 0
            else 1.0
        )
        return base, dc_step
    table = quantize.frequency_table(m, s.freq_weight)
    order = zigzag.coefficient_order(m, s.zigzag)
    target_mse = None
    if s.transform == "dct" and not scan.whole and scan.vrange > 0:
        # A sample's error misjudges the volume's a little, either way: aim half the
        # landing tolerance above the target, so that the first coding pass usually lands
        # in [target, target + tolerance] and no second pass is needed.
        target_mse = scan.vrange**2 / 10.0 ** ((s.psnr + 0.5 * DCT_TOLERANCE_DB) / 10.0)
    return rate_control.search_step(
        spec, s, table, order, scan.sample, scan.grid, scan.shape, scan.vrange, cancel,
        progress, nvox=scan.sample_voxels, target_mse=target_mse,
    )  # fmt: skip


def _cat(parts: list) -> np.ndarray:
    """The int64 concatenation of ``parts`` (empty when there are none)."""
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)


@dataclass
class _SlabCode:
    """One slab coded: the coded parts (run-length tokens, or rows packed with the sampled
    table), the ids of its non-empty subcubes with their quantized DC values, the ids of
    the subcubes that have a stream (format 2: those with a nonzero AC coefficient; format
    1: all non-empty ones), and the summed squared and largest voxel error."""

    parts: list
    ids: np.ndarray
    dc: np.ndarray
    stream_ids: np.ndarray
    sq_err: float
    max_err: float
    #: in a slab task's summary (:func:`_code_piece`): the token symbol frequencies and
    #: bytes of the tokens it holds back, or the bit lengths of the rows it packed with the
    #: table it was given (the packed rows held back)
    freqs: np.ndarray | None = None
    token_bytes: int = 0
    packed_bits: np.ndarray | None = None


@dataclass(frozen=True)
class _Packed:
    """A slab's rows packed where its task ran: their bit lengths, and the handle of the
    :class:`EncodedRows` (:meth:`core.workers.Workers.imap_held`)."""

    bit_lengths: np.ndarray
    handle: object


def _pack_tokens(table: HuffmanTable, row_length: int, parts: list) -> tuple:
    """One slab's run-length tokens ``parts`` packed with ``table`` (a slab task where they
    are held): ``(bit lengths, EncodedRows)``, the rows held back.  :func:`join_encoded`
    of every slab's gives the payload :func:`encode_token_parts` of all the slabs' tokens
    does, byte for byte."""
    enc = encode_token_parts(parts, row_length, table)
    return enc.bit_lengths, enc


def _joined(parts: list[EncodedRows], table: HuffmanTable, row_length: int) -> EncodedRows:
    """Rows packed apart with ``table``, as one set (none: an empty set)."""
    return join_encoded(parts) if parts else encode_token_parts([], row_length, table)


def _packed_rows(enc: EncodedRows) -> EncodedRows:
    """The held rows themselves (a task fetching them)."""
    return enc


def _stream_rows(q_rows: np.ndarray, ids: np.ndarray, s: EncodeSettings):
    """The rows a slab stores and their subcube ids: whole rows for the DHT; for the DCT
    the AC part of the rows that have a nonzero AC coefficient (the DC goes to the plane)."""
    if s.transform == "dht":
        return q_rows, ids
    ac = q_rows[:, 2:]
    has = np.any(ac != 0, axis=1)
    return ac[has], ids[has]


def _code_slab(
    data: np.ndarray,
    vmin: float,
    rows: tuple[int, int],
    ids: np.ndarray,
    spec: np.ndarray | None,
    base: int,
    dc_step: float,
    s: EncodeSettings,
    huff: HuffmanTable | None,
    wide: bool = False,
    exact: bool = True,
) -> _SlabCode:
    """Quantize and code the non-empty subcubes ``ids`` of one slab, batch by batch.

    ``spec`` holds their coefficients, or None to transform them here from the slab's
    voxels.  The errors are over the slab's true voxels of what :func:`core.codec.decode`
    returns (float32, with the value offset: its rounding can matter when the offset
    dwarfs the range; ``wide``: the offset added in float64, as decoding does for a
    :func:`wide_range`); with ``exact`` False (the DCT only) from the coefficients
    (:func:`_code_slab_dct`).
    """
    n, ov = s.block, s.overlap
    m = n + 2 * ov
    tr = transforms.transform(s.transform)
    grid = blocks.block_grid(data.shape, n)
    order = zigzag.coefficient_order(m, s.zigzag)
    table = quantize.frequency_table(m, s.freq_weight)
    z0, z1 = rows[0] * n, min(rows[1] * n, data.shape[0])
    slab_shape = (z1 - z0, int(data.shape[1]), int(data.shape[2]))
    out = np.full(slab_shape, vmin, np.float32) if wide else np.zeros(slab_shape, np.float32)
    local = np.asarray(ids, dtype=np.int64) - rows[0] * grid[1] * grid[2]
    win = _windows(data, s, rows, vmin) if spec is None and len(ids) else None
    if not exact:  # the DCT's error from its coefficients (_rounding_negligible)
        return _code_slab_dct(data, rows, ids, spec, win, dc_step, s, huff)
    row_length = _row_length(s)
    parts, stored, dcs, streams = [], [], [], []
    per = blocks.batch_size(m)
    for i in range(0, len(ids), per):
        sp = spec[i : i + per] if spec is not None else tr.forward(win[local[i : i + per]])
        q_rows = _coded_rows(sp, base, dc_step, table, order, s)
        keep = np.any(q_rows != 0, axis=1)
        q_rows = q_rows[keep]
        kept = ids[i : i + per][keep]
        stored.append(kept)
        dcs.append(q_rows[:, 1])
        rows_st, ids_st = _stream_rows(q_rows, kept, s)
        streams.append(ids_st)
        tokens = tokenize_rows(rows_st)
        parts.append(tokens if huff is None else encode_token_parts([tokens], row_length, huff))
        vox = tr.inverse(rows_to_coefficients(q_rows, base, dc_step, s))
        if wide:
            add_offset(vox, vmin)
        blocks.assemble(vox, slab_shape, n, ov, local[i : i + per][keep], out)
    if vmin != 0 and not wide:
        out += np.float32(vmin)
    err = out.astype(np.float64)
    del out
    err -= data[z0:z1]
    sq, mx = float(np.einsum("ijk,ijk->", err, err)), float(np.abs(err).max(initial=0.0))

    return _SlabCode(parts, _cat(stored), _cat(dcs), _cat(streams), sq, mx)


def _rounding_negligible(vmin: float, vmax: float, s: EncodeSettings) -> bool:
    """Whether float32 rounding of the decoded volume (half an ulp of its largest magnitude)
    is under 1e-4 of the target RMS error: the coefficient error is then the decoded
    volume's error to a thousandth of a dB."""
    if s.psnr is None or not vmax > vmin:
        return False
    rms = (vmax - vmin) * 10.0 ** (-s.psnr / 20.0)
    return max(abs(vmin), abs(vmax)) * 2.0**-24 < 1e-4 * rms


def _dct_error(
    tr: transforms.Transform, d: np.ndarray, inside: np.ndarray | None
) -> tuple[float, float]:
    """Summed squared and largest voxel error of subcubes whose coefficient error is ``d``
    (B, n, n, n), counting only voxels inside the volume (``inside``, None: all).  The DCT
    is orthonormal, so a whole subcube's squared error is that of its coefficients
    (Parseval, float64); only subcubes cut by the far faces go through the inverse for
    their sum.  The largest error takes the inverse of every subcube in float32 (its
    rounding, ~1e-7 of the error, is far below what the stat reports)."""
    vox = tr.inverse(d, np.float32)
    if inside is None:
        return float(np.einsum("ijkl,ijkl->", d, d)), float(np.abs(vox).max(initial=0.0))
    cut = ~np.all(inside.reshape(len(d), -1) > 0, axis=1)
    whole = d[~cut]
    sq = float(np.einsum("ijkl,ijkl->", whole, whole))
    if cut.any():
        e = tr.inverse(d[cut]) * inside[cut]
        sq += float(np.einsum("ijkl,ijkl->", e, e))
    return sq, float(np.abs(vox * inside).max(initial=0.0))


def _code_slab_dct(
    data: np.ndarray,
    rows: tuple[int, int],
    ids: np.ndarray,
    spec: np.ndarray | None,
    win: np.ndarray | None,
    step: float,
    s: EncodeSettings,
    huff: HuffmanTable | None,
) -> _SlabCode:
    """:func:`_code_slab` for the DCT codec: the error of each subcube is the inverse DCT
    of its coefficient error (orthonormal, so interior subcubes need nothing more), summed
    and maxed over its voxels inside the volume; no slab of decoded voxels is built."""
    n = s.block
    tr = transforms.transform("dct")
    grid = blocks.block_grid(data.shape, n)
    order = zigzag.coefficient_order(n, s.zigzag)
    table = quantize.frequency_table(n, s.freq_weight)
    local = np.asarray(ids, dtype=np.int64) - rows[0] * grid[1] * grid[2]
    parts, stored, dcs, streams = [], [], [], []
    sq, mx = 0.0, 0.0
    per = blocks.batch_size(n)
    for i in range(0, len(ids), per):
        sp = spec[i : i + per] if spec is not None else tr.forward(win[local[i : i + per]])
        q_rows = _coded_rows(sp, 0, step, table, order, s)
        d = sp - rows_to_coefficients(q_rows, 0, step, s)
        sq_i, mx_i = _dct_error(tr, d, _inside_mask(grid, n, ids[i : i + per], data.shape))
        sq, mx = sq + sq_i, max(mx, mx_i)
        keep = np.any(q_rows != 0, axis=1)  # an all-zero row is not stored
        q_rows, kept = q_rows[keep], ids[i : i + per][keep]
        stored.append(kept)
        dcs.append(q_rows[:, 1])
        rows_st, ids_st = _stream_rows(q_rows, kept, s)
        streams.append(ids_st)
        tokens = tokenize_rows(rows_st)
        parts.append(tokens if huff is None else encode_token_parts([tokens], n**3 - 1, huff))

    return _SlabCode(parts, _cat(stored), _cat(dcs), _cat(streams), sq, mx)


def _inside_mask(grid: tuple, n: int, ids: np.ndarray, shape: tuple) -> np.ndarray | None:
    """1 for the voxels of subcubes ``ids`` inside the volume, 0 past its far faces
    (float (B, n, n, n)); None when every one is whole."""
    o = blocks.block_origins(grid, n, ids)
    if not np.any(o + n > np.asarray(shape)):
        return None
    r = np.arange(n)
    return (
        ((o[:, 0, None, None, None] + r[None, :, None, None]) < shape[0])
        & ((o[:, 1, None, None, None] + r[None, None, :, None]) < shape[1])
        & ((o[:, 2, None, None, None] + r[None, None, None, :]) < shape[2])
    ).astype(np.float64)


@dataclass
class _Pass:
    """One coding pass over every slab: per slab its rows packed with ``table``
    (``encoded``: :class:`_Packed` where its task ran, or the rows fetched; None while its
    run-length tokens are held there, ``held``: slab number to handle, their symbol
    frequencies summed in ``freqs``), ``table`` None until it is known (the sample's once a
    sampled volume had too many tokens to hold, else the optimal one at the end), the ids
    of the non-empty subcubes, their DC values and the ids of the subcubes with a stream,
    and the summed squared and the largest voxel error."""

    encoded: list
    held: dict
    freqs: np.ndarray
    stored_ids: list[np.ndarray]
    dc: list[np.ndarray]
    stream_ids: list[np.ndarray]
    sq_err: float
    max_err: float
    table: HuffmanTable | None = None
    #: whether packed rows stay where they were packed (a streamed write) or are fetched
    keep: bool = False

    def pack_held(self, workers: Workers, table: HuffmanTable, row_length: int) -> None:
        """Pack the held slabs' tokens with ``table``, each where it is held (the packed
        rows kept there with ``keep``, else fetched)."""
        order = sorted(self.held)
        pack = partial(_pack_tokens, table, row_length)
        packed = workers.imap_handles(pack, [self.held[i] for i in order], hold=self.keep)
        for i, (bits, rows) in zip(order, packed, strict=True):
            self.encoded[i] = _Packed(bits, rows) if self.keep else rows
        self.held.clear()
        self.table = table

    def bit_lengths(self) -> np.ndarray:
        """Every stored row's stream length, in slab order (all slabs packed)."""
        parts = [e.bit_lengths for e in self.encoded]
        return np.concatenate(parts).astype(np.uint64) if parts else np.zeros(0, np.uint64)

    def rows(self, workers: Workers) -> Iterator[EncodedRows]:
        """Each slab's packed rows, in order, those still held fetched from where they are
        (a window of them at a time)."""
        kept = [e.handle for e in self.encoded if isinstance(e, _Packed)]
        fetched = workers.imap_handles(_packed_rows, kept)
        for e in self.encoded:
            yield next(fetched) if isinstance(e, _Packed) else e


def _row_length(s: EncodeSettings) -> int:
    """Entries per stored stream row: the whole row for the DHT, the AC part for the DCT."""
    m = s.block + 2 * s.overlap
    return m**3 + 1 if s.transform == "dht" else m**3 - 1


def _coding_pass(
    data: np.ndarray,
    spec: np.ndarray,
    s: EncodeSettings,
    scan: _Scan,
    base: int,
    dc_step: float,
    cancel: Cancel | None,
    progress: Progress | None,
    workers: Workers,
    keep: bool = False,
) -> _Pass:
    """Quantize and code every slab with step code ``base`` and DC step ``dc_step``, as
    many slabs at once as ``workers`` has threads; results are taken in slab order, so the
    file does not depend on the thread count."""
    ps = _Pass([], {}, np.zeros(NUM_SYMBOLS, np.int64), [], [], [], 0.0, 0.0, keep=keep)
    exact = s.transform == "dht" or scan.wide or not _rounding_negligible(scan.vmin, scan.vmax, s)
    token_bytes = 0  # run-length tokens are held while they fit
    rl = _row_length(s)

    def pieces() -> Iterator[tuple]:
        # read as the slabs are started: a slab started after the switch to the sample's
        # table (below) is packed with it by its task
        for rows in scan.slabs:
            sl = _in_slab(scan.ids, rows, scan.grid)
            yield rows, scan.ids[sl], spec[sl] if scan.whole else None, ps.table

    # one slab task per piece: it reads only its slab of ``data``
    code = partial(_code_piece, data, scan.vmin, base, dc_step, s, scan.wide, exact)
    check_cancel(cancel)
    for i, (rows, (coded, handle)) in enumerate(
        zip(scan.slabs, workers.imap_held(code, pieces()), strict=True)
    ):
        check_cancel(cancel)
        if coded.packed_bits is not None:  # packed by its task with the sample's table
            ps.encoded.append(_Packed(coded.packed_bits, handle))  # (fetched by ps.rows)
        else:  # its tokens are held
            ps.encoded.append(None)
            ps.held[i] = handle
            ps.freqs += coded.freqs
            token_bytes += coded.token_bytes
            if ps.table is None and not scan.whole and token_bytes > TOKEN_BYTES:
                # too many to hold: these and the rest are packed with the sample's table
                ps.table = _sample_table(spec, base, dc_step, s)
            if ps.table is not None:  # (a slab started before the switch, too)
                ps.pack_held(workers, ps.table, rl)
        ps.stored_ids.append(coded.ids)
        ps.dc.append(coded.dc)
        ps.stream_ids.append(coded.stream_ids)
        ps.sq_err += coded.sq_err
        ps.max_err = max(ps.max_err, coded.max_err)
        if progress is not None and not scan.whole:
            done = _in_slab(scan.ids, rows, scan.grid).stop
            progress(0.8 + 0.18 * done / max(1, len(scan.ids)), "quantizing and coding")
    return ps


def _code_piece(
    data: np.ndarray,
    vmin: float,
    base: int,
    dc_step: float,
    s: EncodeSettings,
    wide: bool,
    exact: bool,
    piece: tuple[tuple[int, int], np.ndarray, np.ndarray | None, HuffmanTable | None],
) -> tuple[_SlabCode, list | None]:
    """:func:`_code_slab` of one ``(rows, ids, spectra or None, table or None)`` piece (a
    slab task): ``(summary, held)``, ``held`` kept back where the task ran
    (:meth:`core.workers.Workers.imap_held`).  Given a table, ``held`` is the slab's rows
    packed with it and the summary has their bit lengths; else ``held`` is the run-length
    tokens and the summary counts their symbols."""
    rows, ids, spec, huff = piece
    coded = _code_slab(data, vmin, rows, ids, spec, base, dc_step, s, huff, wide, exact)
    parts = coded.parts
    if huff is not None:
        packed = _joined(parts, huff, _row_length(s))
        return replace(coded, parts=[], packed_bits=packed.bit_lengths), packed
    nbytes = sum(t.symbols.nbytes + t.extra.nbytes for t in parts)
    return replace(coded, parts=[], freqs=token_frequencies(parts), token_bytes=nbytes), parts


def _psnr_db(mse: float, vrange: float) -> float:
    """PSNR in dB of a per-voxel MSE with the value range as peak (inf when exact)."""
    if mse == 0:
        return float("inf")
    return 10 * np.log10(vrange**2 / mse) if vrange > 0 else float("inf")


def _recalibrated_base(
    spec: np.ndarray,
    s: EncodeSettings,
    scan: _Scan,
    base: int,
    mse: float,
    target_mse: float,
    cancel: Cancel | None,
) -> int:
    """The step code searched again on the sample for the target scaled by how far the
    sample misjudged the whole volume's MSE (``base`` when either MSE is zero)."""
    m = s.block + 2 * s.overlap
    table = quantize.frequency_table(m, s.freq_weight)
    order = zigzag.coefficient_order(m, s.zigzag)
    est = rate_control.exact_mse(
        spec, base, s, table, order, scan.sample, scan.grid, scan.shape, scan.sample_voxels
    )
    if not (est > 0 and mse > 0):
        return base
    new_base, _ = rate_control.search_step(
        spec, s, table, order, scan.sample, scan.grid, scan.shape, scan.vrange, cancel,
        None, nvox=scan.sample_voxels, target_mse=target_mse * est / mse,
    )  # fmt: skip
    return new_base


def _code_to_target(
    data: np.ndarray,
    spec: np.ndarray,
    s: EncodeSettings,
    scan: _Scan,
    base: int,
    dc_step: float,
    cancel: Cancel | None,
    progress: Progress | None,
    workers: Workers,
    keep: bool = False,
) -> tuple[_Pass, int, float, float, float]:
    """Coding passes until the measured PSNR meets the target (one pass in bits mode, or
    when the spectra are whole; a sampled volume is searched again once, then each miss
    lowers the step).  Returns the pass, its step code and DC step, its MSE and PSNR."""
    vrange = scan.vrange
    target = s.psnr if s.mode == "psnr" and vrange > 0 else None
    target_mse = vrange**2 / 10.0 ** (target / 10.0) if target is not None else 0.0
    nvox = float(np.prod(data.shape))
    calibrated = scan.whole
    for attempt in range(49):
        ps = _coding_pass(data, spec, s, scan, base, dc_step, cancel, progress, workers, keep)
        mse = ps.sq_err / nvox
        p = _psnr_db(mse, vrange)
        if target is not None and s.transform == "dct":
            if p >= target and (
                p - target <= DCT_TOLERANCE_DB or attempt >= DCT_RETRIES or not np.isfinite(p)
            ):
                break
            # the DCT's step is continuous: rescale it by the measured miss (the MSE goes
            # as the step squared), aiming just above the target
            dc_step *= 10.0 ** ((p - target - 0.5 * DCT_TOLERANCE_DB) / 20.0)
            # on a grid of 1/4096 octave: the last digits of the summed error (which the
            # slab count changes) never change the file
            dc_step = float(2.0 ** (np.round(np.log2(dc_step) * 4096) / 4096))
            base = int(np.clip(quantize.code_for_step(dc_step), -MAX_CODE, MAX_CODE))
            continue
        if target is None or (p >= target and (calibrated or p - target <= SAMPLE_TOLERANCE_DB)):
            break
        if attempt == 48:
            raise CvrSettingsError(
                f"cannot reach {target} dB: float32 output precision limits this volume "
                f"(value offset {scan.vmin:g}, range {vrange:g}) to about {p:.1f} dB"
            )
        if not calibrated:
            # The sample misjudged the whole volume's error (by more than the tolerance,
            # either way): search once more; after that, misses only lower the step.
            calibrated = True
            new_base = _recalibrated_base(spec, s, scan, base, mse, target_mse, cancel)
            if new_base != base:
                base = new_base
                dc_step = float(quantize.step_from_code(base))
                continue
            if p >= target:
                break
        # MSE grows as the step squared: 8 codes (half an octave) per doubling of the MSE
        drop = 1 if scan.whole else max(1, int(np.ceil(8 * np.log2(mse / target_mse))))
        base -= drop
        dc_step = float(quantize.step_from_code(base))
    return ps, base, dc_step, mse, p


def encode(
    volume: Volume,
    settings: EncodeSettings | None = None,
    progress: Progress | None = None,
    cancel: Cancel | None = None,
    threads: int | None = None,
    client: object | None = None,
) -> CompressedVolume:
    """Compress a volume (Sec. 2, Fig. 1a).

    Parameters
    ----------
    volume : Volume
        float32 data in array-index order with its geometry.
    settings : EncodeSettings, optional
        Codec settings (default: 8^3 subcubes, 45 dB PSNR target).
    progress : callable(fraction, message), optional
        Called as work advances (fraction in [0, 1]).
    cancel : callable() -> bool, optional
        Polled between batches; when it returns True, :class:`CvrCancelled` is raised.
    threads : int, optional
        Slabs transformed and coded at once (default ``$CVR_THREADS``, else the CPU
        count: :func:`core.workers.resolve_threads`); the file is the same for any count.
    client : dask.distributed.Client or str, optional
        Run the slab tasks on a Dask cluster instead (a client, ``"tcp://HOST:PORT"`` or
        ``"local:N"``; :func:`core.distributed.encode`): the volume's data must then be a
        memory-mapped file, which every worker maps itself.  The file is the same.

    Returns
    -------
    CompressedVolume
    """
    if client is not None:
        from ..distributed import encode as cluster_encode

        return cluster_encode(volume, settings, client=client, progress=progress, cancel=cancel)
    return encode_slabs(
        volume.data, Geometry.of(volume), settings, progress, cancel,
        Workers(resolve_threads(threads)),
    )  # fmt: skip


@dataclass(frozen=True)
class Geometry:
    """What the file records of a volume besides its voxels: shape (array-index order),
    spacing and origin (file units), the source dtype and name, and the source's size in
    bytes (the "original size" of compression ratios)."""

    shape: tuple[int, int, int]
    spacing: tuple[float, float, float]
    origin: tuple[float, float, float]
    source_dtype: str
    source: str
    raw_bytes: int

    @classmethod
    def of(cls, volume: Volume) -> Geometry:
        """The geometry of a :class:`Volume`."""
        return cls(
            volume.shape, volume.spacing, volume.origin, volume.source_dtype, volume.source,
            int(volume.nbytes_source),
        )  # fmt: skip


def encode_slabs(
    data: np.ndarray,
    geometry: Geometry,
    settings: EncodeSettings | None,
    progress: Progress | None,
    cancel: Cancel | None,
    workers: Workers,
) -> CompressedVolume:
    """:func:`encode` of ``data`` (anything with ``.shape`` whose ``data[a:b]`` is the float
    voxel rows ``a <= i0 < b``), its slab tasks run by ``workers`` (any object with the
    :class:`~core.workers.Workers` interface: ``threads``, ordered ``imap``, ``imap_held``
    and ``imap_handles``); the file does not depend on the mapper."""
    cv, rows = encode_slabs_streamed(data, geometry, settings, progress, cancel, workers, False)
    return replace(cv, encoded=_joined(list(rows), cv.encoded.table, cv.encoded.row_length))


def encode_slabs_streamed(
    data: np.ndarray,
    geometry: Geometry,
    settings: EncodeSettings | None,
    progress: Progress | None,
    cancel: Cancel | None,
    workers: Workers,
    keep: bool = True,
) -> tuple[CompressedVolume, Iterator[EncodedRows]]:
    """:func:`encode_slabs` with the payload left where it was packed: the CompressedVolume
    (its ``encoded`` with every row's bit length and the table, but an empty payload) and
    an iterator over each slab's packed rows in order, fetched a window at a time from
    where they are held (consume it while ``workers`` runs:
    :func:`core.format.cvrfile.write_parts` writes the file from it).  ``keep`` False
    fetches each slab's rows as soon as they are packed instead (:func:`encode_slabs`)."""
    t0 = time.perf_counter()
    s = (settings or EncodeSettings()).resolved()
    if progress is not None:
        progress = _monotone(progress)
    scan = _scan(data, s, cancel, progress, workers)
    spec = _spectra(data, s, scan, cancel, progress, (0.02, 0.5), workers)
    base, dc_step = _first_step(spec, s, scan, cancel, progress)
    check_cancel(cancel)
    if progress:
        progress(0.8, "entropy coding")
    ps, base, dc_step, mse, p = _code_to_target(
        data, spec, s, scan, base, dc_step, cancel, progress, workers, keep
    )
    del spec
    rl = _row_length(s)
    if ps.held or ps.table is None:  # the optimal table of every slab's tokens
        ps.pack_held(workers, table_of_frequencies(ps.freqs), rl)
    enc = EncodedRows(np.zeros(0, np.uint8), ps.bit_lengths(), ps.table, rl)
    cv = _assemble(geometry, s, scan, ps, enc, base, dc_step, mse, p, t0)
    if progress:
        progress(1.0, "done")
    return cv, ps.rows(workers)


def _assemble(
    g: Geometry,
    s: EncodeSettings,
    scan: _Scan,
    ps: _Pass,
    enc: EncodedRows,
    base: int,
    dc_step: float,
    mse: float,
    p: float,
    t0: float,
) -> CompressedVolume:
    """The CompressedVolume of a finished coding pass whose rows are ``enc`` (``t0``: the
    encode's start, for the ``encode_seconds`` stat)."""
    nblocks = int(np.prod(scan.grid))
    empty = np.ones(nblocks, dtype=bool)
    stored = np.concatenate(ps.stored_ids) if ps.stored_ids else np.zeros(0, np.int64)
    empty[stored] = False
    dc_enc, ac_stored = None, None
    if s.transform == "dct":
        dc = np.zeros(nblocks, np.int64)
        dc[stored] = np.concatenate(ps.dc) if ps.dc else np.zeros(0, np.int64)
        dc_enc = dc_plane.encode_plane(dc, scan.grid)
        ac_stored = np.zeros(nblocks, dtype=bool)
        ac_stored[np.concatenate(ps.stream_ids) if ps.stream_ids else []] = True
    stats = {
        "psnr_db": p if np.isfinite(p) else None,
        "max_abs_error": ps.max_err,
        "rmse": float(np.sqrt(mse)),
        "raw_bytes": int(g.raw_bytes),
        "payload_bytes": (int(enc.bit_lengths.sum()) + 7) // 8
        + (int(dc_enc.payload.nbytes) if dc_enc is not None else 0),
        "n_subcubes": nblocks,
        "n_empty": int(np.count_nonzero(empty)),
        "encode_seconds": time.perf_counter() - t0,
    }
    return CompressedVolume(
        shape=g.shape, spacing=g.spacing, origin=g.origin,
        source_dtype=g.source_dtype, source=g.source, value_min=scan.vmin,
        value_max=scan.vmax, settings=s, grid=scan.grid, empty=empty, step_base=int(base),
        dc_step=float(dc_step), encoded=enc, stats=stats, dc_encoded=dc_enc,
        ac_stored=ac_stored,
    )  # fmt: skip
