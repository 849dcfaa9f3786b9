"""Subcube transform codec (paper Sec. 2, Fig. 1): encode a volume, decode it back.

Pipeline per subcube (all subcubes batched through each stage):

1. subtract the volume minimum, so background is 0 and zero padding means "empty";
2. split into n^3 subcubes (optionally the paper's (n+2)^3 overlap) -- :mod:`core.codec.blocks`;
3. 3-D DHT, Eq. 12 -- :mod:`core.codec.hartley`;
4. quantize, Eqs. 2-4 or a PSNR target -- :mod:`core.codec.quantize`;
5. 3-D zig-zag order -- :mod:`core.codec.zigzag`;
6. run-length + canonical Huffman coding, one stream per subcube -- :mod:`core.codec.entropy`.

Each non-empty subcube becomes one integer row ``[step_delta, dc_q, ac_q...]``:
``step_delta`` is its step code minus the volume's base code (always 0 in PSNR
mode), ``dc_q`` the DC quantized with the volume's DC step, then the AC
coefficients in zig-zag order.  All-zero subcubes are flagged empty and cost no
stream at all; the renderer never touches them.

What is stored is the transform of the subcube itself, not of the zero-padded
subcube of Fig. 3: the padded spectrum is an exact linear function
(trigonometric interpolation) of the unpadded one, so storing it would spend
``((m+Z)/m)^3`` times the coefficients on no extra information.  The padding
``Z`` is recorded as the renderer's default and applied at render time.

The encoder reads the volume in slabs of whole subcube rows along axis 0
(``SLAB_VOXELS``), so a memory-mapped volume larger than memory (see
:class:`core.volume.Volume`) is compressed in bounded memory: up to
``SEARCH_COEFFICIENTS`` stored coefficients the PSNR step search sees every spectrum;
above it a fixed random sample (searched once more against the measured error when the
first coding pass misses), and every slab is then transformed, coded and checked on its
own.  The PSNR reached is always measured exactly, on what :func:`decode` returns.  The
Huffman table is the optimal one for all tokens while they fit ``TOKEN_BYTES``, else the
sample's.

The DFT of Eq. 1 is not offered as a storage transform: for real data it
carries exactly the same information as the DHT, and the renderer obtains it
exactly from the DHT with one flip per block (:func:`core.codec.hartley.dht_to_dft`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from functools import cached_property

import numpy as np

from .. import __version__
from ..errors import CvrCancelled, CvrFormatError, CvrSettingsError
from ..volume import Volume
from . import blocks, entropy, hartley, quantize, zigzag
from .bitstream import payload_windows, payload_words
from .entropy import EncodedRows, decode_rows, encode_token_parts, join_encoded
from .huffman import HuffmanTable
from .rle import NUM_SYMBOLS, tokenize_rows, valid_symbol_mask

__all__ = [
    "EncodeSettings",
    "CompressedVolume",
    "encode",
    "decode",
    "decode_box",
    "decode_spectra",
    "entropy_rows",
    "spectra_from_rows",
    "render_spectra",
    "rows_to_spectra",
    "psnr",
    "DEFAULT_PSNR",
    "DEFAULT_BLOCK",
]

DEFAULT_BLOCK = 8
DEFAULT_PSNR = 45.0
DC_BITS_REFERENCE = 16  # DC precision in reference (bits) mode: value range / 2^16
FLOAT32_MAX = float(np.finfo(np.float32).max)
BATCH_VOXELS = 1 << 22  # expanded-subcube voxels per FFT batch (32 MiB of float64)
# The encoder reads the volume in slabs of whole block rows along axis 0 of about this many
# voxels (a memory-mapped volume larger than memory is read once per pass, never whole) ...
SLAB_VOXELS = 1 << 22
# ... and keeps the spectra of every non-empty subcube for the step search and the coding
# pass while they hold at most this many coefficients (256 MiB of float64).  Above it the
# search runs on a fixed random sample of SAMPLE_COEFFICIENTS and the coding pass
# transforms and codes slab by slab.
SEARCH_COEFFICIENTS = 1 << 25
SAMPLE_COEFFICIENTS = 1 << 22
# A sampled volume keeps its run-length tokens (6 bytes each) for one optimal Huffman
# table while they take at most this much; beyond it, slabs are packed with the table of
# the sample's tokens as they are coded (0.1-0.3 % larger payloads on the shared volumes).
TOKEN_BYTES = 1 << 28
# A sampled volume's first coding pass may land this far above the target (about 2.7 step
# codes; measured: 0.29 dB above cost the 1024^3 phantom 1.7 % of its file, 2 dB a 320^3
# volume at n = 32 28 %); below the target or further above, the step is searched once
# more on the sample against the measured error, at the cost of a second coding pass (at
# 0.3 dB the 1024^3 phantom's 45.43 dB pass was redone for 45.14 dB: 1.7 % smaller, in
# 400 s against 135 s, on a machine running 1.5x slower that time).
SAMPLE_TOLERANCE_DB = 1.0

Progress = Callable[[float, str], None]
Cancel = Callable[[], bool]


@dataclass(frozen=True)
class EncodeSettings:
    """Codec parameters.

    Attributes
    ----------
    block : int
        Subcube size n (2..64).
    overlap : int
        0 (default) or 1 (the paper's (n+2)^3 expanded subcubes).
    pad : int or None
        Zero-padding width Z the renderer applies (default n//2); does not change the stored bits.
    bits : int or None
        The paper's c (Eq. 4): one step per subcube, R_i / 2^c.  Excludes ``psnr``.
    psnr : float or None
        Target PSNR in dB (peak = value range): one global step searched so the
        decoded volume meets it.  Default mode (45 dB) when neither is given.
    freq_weight : float
        Weight of the frequency-dependent table (0 = flat, the paper's choice).
    deadzone : float or None
        Dead-zone width theta in [0, 0.5); default 0 for ``bits`` (the paper's rounding), 0.1
        for ``psnr`` (measured: 1.5-3 % smaller files than 0 or 0.2 at 40-50 dB).
    zigzag : str
        "ranked" (default: paper traversal over signed-frequency ranks) or "paper".
    """

    block: int = DEFAULT_BLOCK
    overlap: int = 0
    pad: int | None = None
    bits: int | None = None
    psnr: float | None = None
    freq_weight: float = 0.0
    deadzone: float | None = None
    zigzag: str = "ranked"

    def resolved(self) -> EncodeSettings:
        """Validate and fill the defaults (mode, pad, dead zone)."""
        blocks.check_block(self.block, self.overlap)
        if self.bits is not None and self.psnr is not None:
            raise CvrSettingsError("give either bits (the paper's c) or a PSNR target, not both")
        s = self
        if s.bits is None and s.psnr is None:
            s = replace(s, psnr=DEFAULT_PSNR)
        if s.bits is not None and not (isinstance(s.bits, int | np.integer) and 0 <= s.bits <= 24):
            raise CvrSettingsError(f"bits (c) must be an integer in 0..24, got {s.bits!r}")
        if s.psnr is not None and not (np.isfinite(s.psnr) and 1.0 <= s.psnr <= 140.0):
            raise CvrSettingsError(f"PSNR target must be in 1..140 dB, got {s.psnr!r}")
        pad = s.block // 2 if s.pad is None else s.pad
        if not (isinstance(pad, int | np.integer) and 0 <= pad <= 2 * s.block + 2):
            raise CvrSettingsError(f"padding Z must be an integer in 0..2n+2, got {pad!r}")
        dz = (0.0 if s.bits is not None else 0.1) if s.deadzone is None else float(s.deadzone)
        if not 0.0 <= dz < 0.5:
            raise CvrSettingsError(f"dead zone must be in [0, 0.5), got {dz}")
        if s.zigzag not in zigzag.ZIGZAG_MODES:
            raise CvrSettingsError(f"zig-zag mode must be one of {zigzag.ZIGZAG_MODES}")
        if not (np.isfinite(s.freq_weight) and 0 <= s.freq_weight <= 1e3):
            raise CvrSettingsError(
                f"frequency table weight must be in 0..1000, got {s.freq_weight}"
            )
        return replace(s, pad=int(pad), deadzone=dz, block=int(s.block))

    @property
    def mode(self) -> str:
        return "bits" if self.bits is not None else "psnr"


@dataclass(frozen=True)
class CompressedVolume:
    """A volume as per-subcube quantized spectra: what the .cvr file holds and the renderer reads.

    Attributes
    ----------
    shape : (n0, n1, n2)
        True volume shape (array-index order).
    spacing, origin : 3 floats each
        Voxel geometry (see :mod:`core.volume`).
    value_min, value_max : float
        Value range of the source; decoded values are ``value_min + stored``, and
        the renderer's normalized density is ``stored / (value_max - value_min)``.
    settings : EncodeSettings
        Resolved codec settings.
    grid : (g0, g1, g2)
        Subcube grid; subcubes are numbered in C order over it.
    empty : bool ndarray, shape (g0*g1*g2,)
        True where a subcube is all zero (no stream stored).
    step_base : int
        Base step code; a subcube's AC step is ``2^((step_base + step_delta)/16)`` times the table.
    dc_step : float
        Quantization step of the DC coefficient.
    encoded : EncodedRows
        Entropy-coded rows of the non-empty subcubes, in increasing subcube number.
    stats : dict
        Measured figures (PSNR, max error, sizes, encode time).
    """

    shape: tuple[int, int, int]
    spacing: tuple[float, float, float]
    origin: tuple[float, float, float]
    source_dtype: str
    source: str
    value_min: float
    value_max: float
    settings: EncodeSettings
    grid: tuple[int, int, int]
    empty: np.ndarray
    step_base: int
    dc_step: float
    encoded: EncodedRows
    stats: dict = field(default_factory=dict)

    @property
    def m(self) -> int:
        """Stored subcube side, ``n + 2*overlap``."""
        return self.settings.block + 2 * self.settings.overlap

    @property
    def value_range(self) -> float:
        return float(self.value_max - self.value_min)

    # These three are computed once per volume (read-only): the renderer asks for them in
    # every layer; at 2^21 subcubes the offsets took 9 ms a call (1 s of a 1024^3 render)
    # and the payload's words 0.5 s in all.
    @cached_property
    def block_ids(self) -> np.ndarray:
        """Subcube numbers of the non-empty subcubes (the rows of ``encoded``), int64."""
        ids = np.flatnonzero(~self.empty)
        ids.setflags(write=False)
        return ids

    @cached_property
    def bit_offsets(self) -> np.ndarray:
        """Bit offset of each stored row in the payload, uint64 (B,)."""
        bl = np.asarray(self.encoded.bit_lengths, dtype=np.uint64)
        off = np.zeros(bl.size, dtype=np.uint64)
        np.cumsum(bl[:-1], out=off[1:])
        off.setflags(write=False)
        return off

    @cached_property
    def payload_words(self) -> np.ndarray:
        """The payload as the decoder's 64-bit words (computed once, read-only)."""
        w = payload_words(np.asarray(self.encoded.payload, dtype=np.uint8))
        w.setflags(write=False)
        return w

    @cached_property
    def payload_windows(self) -> np.ndarray | None:
        """The decoder's one-gather windows (:func:`core.codec.bitstream.payload_windows`, four
        times the payload's size; computed once, read-only), or ``None`` for payloads
        larger than :data:`core.codec.entropy.WINDOWS_MAX_BYTES` (peeked through the words)."""
        if self.encoded.payload.size > entropy.WINDOWS_MAX_BYTES:
            return None
        w = payload_windows(self.payload_words)
        w.setflags(write=False)
        return w

    def header(self) -> dict:
        """JSON-serialisable description (the .cvr header)."""
        return {
            "shape": list(self.shape),
            "spacing": list(self.spacing),
            "origin": list(self.origin),
            "source_dtype": self.source_dtype,
            "source": self.source,
            "value_min": self.value_min,
            "value_max": self.value_max,
            "settings": asdict(self.settings),
            "transform": "dht",
            "grid": list(self.grid),
            "step_base": self.step_base,
            "dc_step": self.dc_step,
            "row_length": self.encoded.row_length,
            "n_stored": int(np.count_nonzero(~self.empty)),
            "stats": self.stats,
            "tool": f"cvr {__version__}",
        }


def psnr(reference: np.ndarray, test: np.ndarray, peak: float | None = None) -> float:
    """PSNR in dB with the given peak (default: the reference's value range); inf when equal."""
    ref = reference.astype(np.float64)
    if peak is None:
        peak = float(ref.max() - ref.min())
    mse = float(np.mean((ref - test.astype(np.float64)) ** 2))
    if mse == 0.0:
        return float("inf")
    if peak <= 0:
        return float("-inf")
    return 10.0 * np.log10(peak * peak / mse)


def _batches(ids: np.ndarray, m: int) -> list[np.ndarray]:
    per = max(1, BATCH_VOXELS // (m**3))
    return [ids[i : i + per] for i in range(0, len(ids), per)] if len(ids) else []


def _check_cancel(cancel: Cancel | None) -> None:
    if cancel is not None and cancel():
        raise CvrCancelled("encoding cancelled; nothing was written")


def _monotone(progress: Progress) -> Progress:
    """``progress`` that never goes back (a retried coding pass reports its slabs again)."""
    done = [0.0]

    def report(fraction: float, message: str) -> None:
        done[0] = max(done[0], float(fraction))
        progress(done[0], message)

    return report


def _value_range(data: np.ndarray, cancel: Cancel | None = None) -> tuple[float, float]:
    """Minimum and maximum of the volume, read one slab of ``SLAB_VOXELS`` at a time."""
    per = max(1, SLAB_VOXELS // max(1, int(data.shape[1]) * int(data.shape[2])))
    lo, hi = np.inf, -np.inf
    for i in range(0, data.shape[0], per):
        _check_cancel(cancel)
        part = data[i : i + per]
        lo, hi = min(lo, float(part.min())), max(hi, float(part.max()))
    return lo, hi


def wide_range(value_min: float, value_max: float) -> bool:
    """Whether values minus ``value_min`` may overflow float32 (a range over half its maximum,
    e.g. a volume spanning -3.4e38 .. 3.4e38): the offset is then added in float64, block by
    block, before the cast to float32."""
    return float(value_max) - float(value_min) > FLOAT32_MAX / 2


def _add_offset(vox: np.ndarray, value_min: float) -> np.ndarray:
    """``vox + value_min`` in float64, in place, clipped to the float32 range (the true
    values lie in it, so the clip only removes quantization overshoot)."""
    vox += value_min
    return np.clip(vox, -FLOAT32_MAX, FLOAT32_MAX, out=vox)


def _slab_ids(rows: tuple[int, int], grid: tuple[int, int, int], local: np.ndarray) -> np.ndarray:
    """Flat block ids of the slab's blocks numbered ``local`` (C order within the slab)."""
    return rows[0] * grid[1] * grid[2] + np.asarray(local, dtype=np.int64)


def _nonzero_blocks(
    data: np.ndarray,
    vmin: float,
    n: int,
    overlap: int,
    slabs: list,
    cancel: Cancel | None,
    dtype: type = np.float32,
) -> np.ndarray:
    """Flat ids of blocks whose (expanded) region holds a voxel other than ``vmin``."""
    grid = blocks.block_grid(data.shape, n)
    out = []
    for rows in slabs:
        _check_cancel(cancel)
        win = blocks.slab_windows(data, n, overlap, rows, vmin, dtype)
        live = (win != 0).any(axis=(3, 4, 5)).reshape(-1)
        out.append(_slab_ids(rows, grid, np.flatnonzero(live)))
    return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)


def _slab_spectra(
    data: np.ndarray, vmin: float, n: int, overlap: int, rows: tuple[int, int], ids: np.ndarray
) -> np.ndarray:
    """DHT (Eq. 12) of subcubes ``ids`` (all inside the slab ``rows``), float64 (B, m, m, m)."""
    grid = blocks.block_grid(data.shape, n)
    m = n + 2 * overlap
    win = blocks.slab_windows(data, n, overlap, rows, vmin).reshape(-1, m, m, m)
    local = np.asarray(ids, dtype=np.int64) - rows[0] * grid[1] * grid[2]
    out = np.empty((len(ids), m, m, m), dtype=np.float64)
    per = max(1, BATCH_VOXELS // (m**3))
    for i in range(0, len(ids), per):
        out[i : i + per] = hartley.dht3(win[local[i : i + per]])
    return out


def _in_slab(ids: np.ndarray, rows: tuple[int, int], grid: tuple[int, int, int]) -> slice:
    """The run of sorted ``ids`` lying in block rows ``rows``."""
    per_row = grid[1] * grid[2]
    lo, hi = np.searchsorted(ids, [rows[0] * per_row, rows[1] * per_row])
    return slice(int(lo), int(hi))


def _spectra(
    data: np.ndarray,
    vmin: float,
    n: int,
    overlap: int,
    ids: np.ndarray,
    slabs: list,
    cancel: Cancel | None,
    progress: Progress | None,
    frac: tuple[float, float],
) -> np.ndarray:
    """DHT (Eq. 12) of the given (sorted) subcubes, float64 (B, m, m, m), slab by slab."""
    m = n + 2 * overlap
    grid = blocks.block_grid(data.shape, n)
    out = np.empty((len(ids), m, m, m), dtype=np.float64)
    for rows in slabs:
        _check_cancel(cancel)
        sl = _in_slab(ids, rows, grid)
        if sl.stop > sl.start:
            out[sl] = _slab_spectra(data, vmin, n, overlap, rows, ids[sl])
        if progress is not None:
            progress(
                frac[0] + (frac[1] - frac[0]) * sl.stop / max(1, len(ids)),
                "transforming subcubes",
            )
    return out


def _quantize_rows(
    spec: np.ndarray,
    ac_steps: np.ndarray,
    table: np.ndarray,
    dc_step: float,
    deadzone: float,
    order: np.ndarray,
) -> np.ndarray:
    """Quantized coefficients in zig-zag order, (B, m^3) int64 (DC first)."""
    B = spec.shape[0]
    flat = spec.reshape(B, int(np.prod(spec.shape[1:])))
    steps = ac_steps[:, None] * table.reshape(1, -1)
    q = quantize.quantize(flat, steps, deadzone)
    q[:, 0] = quantize.quantize(flat[:, 0], dc_step, 0.0)  # DC: plain rounding, its own step
    return q[:, order]


def _dequantize_rows(
    q_zz: np.ndarray,
    ac_steps: np.ndarray,
    table: np.ndarray,
    dc_step: float,
    order: np.ndarray,
    m: int,
    dtype: type = np.float64,
    scale: float = 1.0,
    batch_last: bool = False,
) -> np.ndarray:
    """Inverse of :func:`_quantize_rows`: (B, m, m, m) spectra of ``dtype``, times ``scale``
    (folded into the steps: one pass over the coefficients).  With ``batch_last`` the
    result is a view of (m, m, m, B) memory (the subcube index innermost), which the layer
    projections transpose to their own axis order by moving whole runs of B."""
    B = q_zz.shape[0]
    inv = np.empty_like(order)
    inv[order] = np.arange(order.size)
    # a row-wise gather (contiguous rows) measured 2.6x faster than the column scatter
    # flat[:, order] (60 against 158 ms for 9000 subcubes of 8^3, median of 7); gathering
    # the rows' own integers (int32 from the entropy decoder) before one conversion, 2.5x
    # faster again than widening them to int64 first (43 against 110 ms for 11,540 rows of
    # 8^3, float32, median of 7).  ``batch_last`` gathers the same values from the rows'
    # transpose into (m^3, B) memory (512 rows of 8^3, float32, with the projections'
    # transpose after it: 1.19 against 1.58 ms, a one-off micro-benchmark, medians of 30).
    if batch_last:
        mem = np.take(q_zz.T, inv, axis=0).astype(dtype)  # (m^3, B)
        flat = mem.T  # the same (B, m^3) coefficients as below, as a view
    else:
        flat = mem = np.take(q_zz, inv, axis=1).astype(dtype)
    dc = flat[:, 0] * (dc_step * scale)
    if np.all(table == 1.0):  # the flat table (the default): one step per row
        flat *= (ac_steps * scale).astype(dtype)[:, None]
    else:
        flat *= (ac_steps[:, None] * (table.reshape(1, -1) * scale)).astype(dtype, copy=False)
    flat[:, 0] = dc
    if batch_last:
        return mem.reshape(m, m, m, B).transpose(3, 0, 1, 2)
    return flat.reshape(B, m, m, m)


def _volume_sq_error(
    spec: np.ndarray,
    deq: np.ndarray,
    n: int,
    overlap: int,
    ids: np.ndarray,
    grid: tuple[int, int, int],
    shape: tuple[int, int, int],
) -> float:
    """Exact sum of squared voxel errors of one batch of subcubes ``ids`` over their own
    voxels inside the true volume (inverse DHT of the error)."""
    r = np.arange(n)
    err = hartley.idht3(spec - deq)
    err = err[:, overlap : overlap + n, overlap : overlap + n, overlap : overlap + n]
    o = blocks.block_origins(grid, n, ids)
    # Only voxels inside the true shape count (blocks at the far edges are padded).
    inside = (
        ((o[:, 0, None, None, None] + r[None, :, None, None]) < shape[0])
        & ((o[:, 1, None, None, None] + r[None, None, :, None]) < shape[1])
        & ((o[:, 2, None, None, None] + r[None, None, None, :]) < shape[2])
    )
    return float(np.sum(np.where(inside, err, 0.0) ** 2))


def encode(
    volume: Volume,
    settings: EncodeSettings | None = None,
    progress: Progress | None = None,
    cancel: Cancel | None = None,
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

    Returns
    -------
    CompressedVolume
    """
    t0 = time.perf_counter()
    s = (settings or EncodeSettings()).resolved()
    n, ov = s.block, s.overlap
    m = n + 2 * ov
    data = volume.data
    if progress is not None:
        progress = _monotone(progress)
    vmin, vmax = _value_range(data, cancel)
    vrange = vmax - vmin  # Python floats: a float32 range of +-3.4e38 does not overflow
    wide = wide_range(vmin, vmax)
    grid = blocks.block_grid(data.shape, n)
    nblocks = int(np.prod(grid))
    slabs = blocks.slab_rows(data.shape, n, SLAB_VOXELS)
    order = zigzag.coefficient_order(m, s.zigzag)
    table = quantize.frequency_table(m, s.freq_weight)
    if progress:
        progress(0.0, "finding empty subcubes")
    ids = (
        _nonzero_blocks(data, vmin, n, ov, slabs, cancel, np.float64 if wide else np.float32)
        if vrange > 0
        else np.zeros(0, dtype=np.int64)
    )
    # Every non-empty subcube's spectrum while they fit the search budget (the usual case);
    # above it a fixed random sample for the step search, and the coding pass below
    # transforms each slab again.
    whole = len(ids) * m**3 <= SEARCH_COEFFICIENTS
    if whole:
        sample = ids
    else:
        pick = np.random.default_rng(0).choice(
            len(ids), max(1, min(len(ids), SAMPLE_COEFFICIENTS // m**3)), replace=False
        )
        sample = ids[np.sort(pick)]
    spec = _spectra(data, vmin, n, ov, sample, slabs, cancel, progress, (0.02, 0.5))
    # the sample stands for all non-empty subcubes (empty ones have no error)
    eff_nvox = float(np.prod(data.shape)) * len(sample) / max(1, len(ids))

    if s.mode == "bits":
        R = quantize.ac_range(spec)
        base = int(np.median(_bits_codes(R, s.bits)[R > 0])) if np.any(R > 0) else 0
        dc_step = (
            float(quantize.step_from_code(quantize.code_for_step(vrange * 2.0**-DC_BITS_REFERENCE)))
            if vrange > 0
            else 1.0
        )
    else:
        base, dc_step = _search_step(
            spec,
            s,
            table,
            order,
            sample,
            grid,
            data.shape,
            vrange,
            cancel,
            progress,
            nvox=eff_nvox,
        )
    _check_cancel(cancel)
    if progress:
        progress(0.8, "entropy coding")
    target = s.psnr if s.mode == "psnr" and vrange > 0 else None
    target_mse = vrange**2 / 10.0 ** (target / 10.0) if target is not None else 0.0
    nvox = float(np.prod(data.shape))
    calibrated = whole
    for attempt in range(49):
        parts, stored_ids, sq_err, max_err = [], [], 0.0, 0.0
        token_bytes, huff = 0, None  # run-length tokens are kept while they fit
        for rows in slabs:
            _check_cancel(cancel)
            sl = _in_slab(ids, rows, grid)
            coded = _code_slab(
                data, vmin, rows, ids[sl], spec[sl] if whole else None, base, dc_step, s, huff,
                wide,
            )  # fmt: skip
            parts += coded[0]
            if huff is None:
                token_bytes += sum(t.symbols.nbytes + t.extra.nbytes for t in coded[0])
                if not whole and token_bytes > TOKEN_BYTES:
                    # too many to keep: these and the rest are coded with the sample's table
                    huff = _sample_table(spec, base, dc_step, table, order, s)
                    parts = [encode_token_parts([t], m**3 + 1, huff) for t in parts]
            stored_ids.append(coded[1])
            sq_err += coded[2]
            max_err = max(max_err, coded[3])
            if progress is not None and not whole:
                progress(0.8 + 0.18 * sl.stop / max(1, len(ids)), "quantizing and coding")
        mse = sq_err / nvox
        p = (
            float("inf")
            if mse == 0
            else (10 * np.log10(vrange**2 / mse) if vrange > 0 else float("inf"))
        )
        if target is None or (p >= target and (calibrated or p - target <= SAMPLE_TOLERANCE_DB)):
            break
        if attempt == 48:
            raise CvrSettingsError(
                f"cannot reach {target} dB: float32 output precision limits this volume "
                f"(value offset {vmin:g}, range {vrange:g}) to about {p:.1f} dB"
            )
        if not calibrated:
            # The sample misjudged the whole volume's error (by more than the tolerance,
            # either way): search the sample again for the target scaled by the measured
            # ratio, once; after that, misses only lower the step.
            calibrated = True
            est = _exact_mse(spec, base, s, table, order, sample, grid, data.shape, eff_nvox)
            if est > 0 and mse > 0:
                new_base, _ = _search_step(
                    spec, s, table, order, sample, grid, data.shape, vrange, cancel, None,
                    nvox=eff_nvox, target_mse=target_mse * est / mse,
                )  # fmt: skip
                if new_base != base:
                    base = new_base
                    dc_step = float(quantize.step_from_code(base))
                    continue
            if p >= target:
                break
        # MSE grows as the step squared: 8 codes (half an octave) per doubling of the MSE
        drop = 1 if whole else max(1, int(np.ceil(8 * np.log2(mse / target_mse))))
        base -= drop
        dc_step = float(quantize.step_from_code(base))
    del spec
    stored = np.concatenate(stored_ids) if stored_ids else np.zeros(0, dtype=np.int64)
    empty = np.ones(nblocks, dtype=bool)
    empty[stored] = False
    # the optimal table of all the tokens, unless a sampled volume had too many to keep
    enc = join_encoded(parts) if huff is not None else encode_token_parts(parts, m**3 + 1)
    cv = CompressedVolume(
        shape=volume.shape,
        spacing=volume.spacing,
        origin=volume.origin,
        source_dtype=volume.source_dtype,
        source=volume.source,
        value_min=vmin,
        value_max=vmax,
        settings=s,
        grid=grid,
        empty=empty,
        step_base=int(base),
        dc_step=float(dc_step),
        encoded=enc,
        stats={},
    )
    stats = {
        "psnr_db": p if np.isfinite(p) else None,
        "max_abs_error": max_err,
        "rmse": float(np.sqrt(mse)),
        "raw_bytes": int(volume.nbytes_source),
        "payload_bytes": int(enc.payload.nbytes),
        "n_subcubes": nblocks,
        "n_empty": int(np.count_nonzero(empty)),
        "encode_seconds": time.perf_counter() - t0,
    }
    if progress:
        progress(1.0, "done")
    return replace(cv, stats=stats)


def _coded_rows(
    spec: np.ndarray, base: int, dc_step: float, table, order, s: EncodeSettings
) -> np.ndarray:
    """Integer rows ``[step_delta, dc_q, ac_q...]`` (int64, (B, m^3 + 1)) of spectra: one
    step code ``base`` in PSNR mode, each subcube's own Eq. 4 code in bits mode."""
    if s.mode == "bits":
        R = quantize.ac_range(spec)
        codes = np.where(R > 0, _bits_codes(R, s.bits), base).astype(np.int64)
    else:
        codes = np.full(len(spec), base, dtype=np.int64)
    q = _quantize_rows(spec, quantize.step_from_code(codes), table, dc_step, s.deadzone, order)
    return np.concatenate([(codes - base)[:, None], q], axis=1)


def _sample_table(
    spec: np.ndarray, base: int, dc_step: float, table, order, s: EncodeSettings
) -> HuffmanTable:
    """The Huffman code for a volume coded slab by slab: token frequencies of the sampled
    subcubes, weighted 4096 to 1 against every valid symbol, so that any row of any slab
    can be coded while symbols the sample never saw take the long codes."""
    freqs = np.bincount(
        tokenize_rows(_coded_rows(spec, base, dc_step, table, order, s)).symbols,
        minlength=NUM_SYMBOLS,
    )
    return HuffmanTable.from_frequencies(4096 * freqs + valid_symbol_mask())


def _bits_codes(R: np.ndarray, bits: int) -> np.ndarray:
    """Reference (bits) mode step codes of Eq. 4: each subcube's AC range over ``2^bits``,
    at most :data:`quantize.MAX_STEP_CODE` (a smaller step only lowers the error)."""
    with np.errstate(divide="ignore"):
        codes = quantize.code_for_step(np.where(R > 0, R, 1.0) / 2.0**bits)
    return np.minimum(codes, quantize.MAX_STEP_CODE)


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
) -> tuple[list, np.ndarray, float, float]:
    """Quantize and code the non-empty subcubes ``ids`` of one slab, batch by batch.

    ``spec`` holds their spectra, or None to transform them here from the slab's voxels.
    Returns the coded parts (run-length tokens, or rows packed with ``huff``), the ids of
    the subcubes stored, and the summed squared and the largest voxel error over the
    slab's true voxels of what :func:`decode` returns (float32, with the value offset: its
    rounding can matter when the offset dwarfs the range; ``wide``: the offset added in
    float64, as :func:`decode` does for a :func:`wide_range`).
    """
    n, ov = s.block, s.overlap
    m = n + 2 * ov
    grid = blocks.block_grid(data.shape, n)
    order = zigzag.coefficient_order(m, s.zigzag)
    table = quantize.frequency_table(m, s.freq_weight)
    z0, z1 = rows[0] * n, min(rows[1] * n, data.shape[0])
    slab_shape = (z1 - z0, int(data.shape[1]), int(data.shape[2]))
    out = np.full(slab_shape, vmin, np.float32) if wide else np.zeros(slab_shape, np.float32)
    local = np.asarray(ids, dtype=np.int64) - rows[0] * grid[1] * grid[2]
    win = None
    if spec is None and len(ids):
        win = blocks.slab_windows(data, n, ov, rows, vmin).reshape(-1, m, m, m)
    parts, stored = [], []
    per = max(1, BATCH_VOXELS // (m**3))
    for i in range(0, len(ids), per):
        sp = spec[i : i + per] if spec is not None else hartley.dht3(win[local[i : i + per]])
        q_rows = _coded_rows(sp, base, dc_step, table, order, s)
        keep = np.any(q_rows != 0, axis=1)
        q_rows = q_rows[keep]
        stored.append(ids[i : i + per][keep])
        tokens = tokenize_rows(q_rows)
        parts.append(tokens if huff is None else encode_token_parts([tokens], m**3 + 1, huff))
        deq = rows_to_spectra(q_rows, base, dc_step, s)
        vox = hartley.idht3(deq)
        if wide:
            _add_offset(vox, vmin)
        blocks.assemble(vox, slab_shape, n, ov, local[i : i + per][keep], out)
    if vmin != 0 and not wide:
        out += np.float32(vmin)
    err = out.astype(np.float64)
    del out
    err -= data[z0:z1]
    sq, mx = float(np.einsum("ijk,ijk->", err, err)), float(np.abs(err).max(initial=0.0))
    ids_out = np.concatenate(stored) if stored else np.zeros(0, dtype=np.int64)
    return parts, ids_out, sq, mx


def _exact_mse(spec, code: int, s: EncodeSettings, table, order, ids, grid, shape, nvox):
    """Per-voxel MSE over ``nvox`` voxels of the subcubes ``spec`` (ids ``ids``) quantized
    with step code ``code``: the inverse DHT of the error, own voxels inside the volume,
    in batches of rows."""
    n, ov = s.block, s.overlap
    m = n + 2 * ov
    step = float(quantize.step_from_code(code))
    total = 0.0
    per = max(1, BATCH_VOXELS // m**3)
    for i in range(0, len(ids), per):
        sp = spec[i : i + per]
        st = np.full(len(sp), step)
        q = _quantize_rows(sp, st, table, step, s.deadzone, order)
        deq = _dequantize_rows(q, st, table, step, order, m)
        total += _volume_sq_error(sp, deq, n, ov, ids[i : i + per], grid, shape)
    return total / nvox


def _search_step(
    spec,
    s: EncodeSettings,
    table,
    order,
    ids,
    grid,
    shape,
    vrange,
    cancel,
    progress,
    nvox=None,
    target_mse=None,
) -> tuple[int, float]:
    """Find the largest global step code meeting the PSNR target.

    Two stages.  (1) Bisection over integer step codes (1/16 octave) with Parseval's
    theorem: for the DHT of Eq. 12 a block's summed squared voxel error is ``m^3`` times
    its summed squared coefficient error, so no inverse transform is needed.  Over the
    whole stored block this counts padding voxels past the volume edge and, with
    overlap, the neighbours' voxels too, so it over-estimates the error: the code found
    is safe.  (2) A few exact evaluations (inverse DHT of the error, own voxels inside
    the volume only) push the step up while the target still holds.  High-rate theory,
    ``MSE ~ m^3 Q^2 / 12`` per voxel, gives the start.  Returns (step code, DC step).
    ``spec`` may be a sample of the non-empty subcubes (``ids`` naming them); ``nvox``
    is then the voxel count they stand for (default: the whole volume's), and
    ``target_mse`` (default: from ``s.psnr``) the per-voxel MSE to meet.
    """
    n, ov = s.block, s.overlap
    m = n + 2 * ov
    nvox = float(np.prod(shape)) if nvox is None else float(nvox)
    if vrange <= 0 or len(ids) == 0:
        return 0, 1.0
    if target_mse is None:
        target_mse = vrange**2 / 10.0 ** (s.psnr / 10.0)

    # Both error measures run in batches of rows, so the search holds the spectra and one
    # batch of temporaries (it held four spectrum-sized arrays: 805 MB at 256^3).
    flat = spec.reshape(len(ids), m**3)
    tab = table.reshape(1, -1)
    dz = np.full((1, m**3), 0.5 - s.deadzone)
    dz[0, 0] = 0.5  # the DC is plainly rounded
    per = max(1, BATCH_VOXELS // m**3)

    def mse_parseval(code: int) -> float:
        # |x - Q round(x / Q)| in natural coefficient order: no zig-zag, no signs needed.
        _check_cancel(cancel)
        st = float(quantize.step_from_code(code)) * tab
        total = 0.0
        for i in range(0, len(ids), per):
            absx = np.abs(flat[i : i + per])
            err = np.floor(absx / st + dz)
            err *= st
            err -= absx
            total += float(np.einsum("ij,ij->", err, err))
        return m**3 * total / nvox

    def mse_exact(code: int) -> float:
        _check_cancel(cancel)
        return _exact_mse(spec, code, s, table, order, ids, grid, shape, nvox)

    def largest_passing(lo: int, hi: int, mse) -> int:
        """Largest code in [lo, hi) passing, given that lo passes and hi fails."""
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if mse(mid) <= target_mse:
                lo = mid
            else:
                hi = mid
        return lo

    # Codes above MAX_STEP_CODE are not stored: the search treats them as failing, so a
    # volume near the float32 limits gets the largest storable (smaller, safe) step.
    top_code = quantize.MAX_STEP_CODE
    guess = float(np.sqrt(12.0 * target_mse / m**3))
    lo_code = min(int(quantize.code_for_step(guess)) - 8, top_code)
    while mse_parseval(lo_code) > target_mse and lo_code > -4000:
        lo_code -= 16
    hi_code = min(lo_code + 16, top_code + 1)
    while hi_code <= top_code and mse_parseval(hi_code) <= target_mse:
        lo_code, hi_code = hi_code, min(hi_code + 16, top_code + 1)
    code = largest_passing(lo_code, hi_code, mse_parseval)
    if progress:
        progress(0.7, "refining the quantization step")
    if code < top_code and mse_exact(code + 1) <= target_mse:
        top = min(code + 17, top_code + 1)
        while top <= top_code and mse_exact(top) <= target_mse:
            top = min(top + 16, top_code + 1)
        code = largest_passing(code + 1, top, mse_exact)
    return code, float(quantize.step_from_code(code))


def edge_subcubes(cv: CompressedVolume, ids: np.ndarray) -> np.ndarray:
    """Which subcubes ``ids`` have stored voxels outside the volume (bool (B,)): the ones
    :func:`crop_to_volume` crops."""
    lo = blocks.block_origins(cv.grid, cv.settings.block, ids) - cv.settings.overlap
    return np.any(lo + cv.m > np.asarray(cv.shape), axis=1) | np.any(lo < 0, axis=1)


def crop_to_volume(cv: CompressedVolume, ids: np.ndarray, spectra: np.ndarray) -> np.ndarray:
    """Zero the part of edge subcubes that lies outside the volume, in place; returns ``spectra``.

    Quantization noise of a subcube reaches every voxel of its stored block, including the
    zero padding past the volume's far edges.  :func:`decode` crops that away; a renderer
    that projects the spectra would integrate it.  For the (few) subcubes crossing an edge
    this projects the spectrum back onto the voxels inside the volume (inverse DHT, mask,
    DHT), so rendering sees exactly what decoding gives.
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
    projections' layout, :func:`_dequantize_rows`); the values are the same either way.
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
    offs = cv.bit_offsets[rows_idx]
    lens = np.asarray(cv.encoded.bit_lengths, dtype=np.uint64)[rows_idx]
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


def rows_to_spectra(
    rows: np.ndarray,
    step_base: int,
    dc_step: float,
    settings: EncodeSettings,
    dtype: type = np.float64,
    scale: float = 1.0,
    batch_last: bool = False,
) -> np.ndarray:
    """Dequantize decoded integer rows ``[step_delta, dc_q, ac_q...]`` to (B, m, m, m) spectra
    (times ``scale``; ``batch_last``: a view of (m, m, m, B) memory, :func:`_dequantize_rows`)."""
    m = settings.block + 2 * settings.overlap
    steps = _row_steps(step_base, rows)
    order = zigzag.coefficient_order(m, settings.zigzag)
    table = quantize.frequency_table(m, settings.freq_weight)
    return _dequantize_rows(
        rows[:, 1:], steps, table, dc_step, order, m, dtype, scale, batch_last=batch_last
    )


def _row_steps(step_base: int, rows: np.ndarray) -> np.ndarray:
    """Each row's AC quantization step from its step code (row column 0), float64."""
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
    steps = _row_steps(cv.step_base, rows) * scale
    order = zigzag.coefficient_order(m, cv.settings.zigzag)[:count]
    table = quantize.frequency_table(m, cv.settings.freq_weight).reshape(-1)[order]
    out = rows[:, 1 : 1 + count].astype(np.float32)
    out *= (steps[:, None] * table[None, :]).astype(np.float32)
    out[:, 0] = rows[:, 1] * np.float32(cv.dc_step * scale)
    return out


def decode_box(cv: CompressedVolume, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Normalised density ``(value - value_min) / value_range`` of the voxels ``[lo, hi)``
    (index box, clipped to the volume), float32 of the clipped box's shape: only the subcubes
    that meet the box are decoded, so a renderer can read a small region (the near field
    of a pinhole eye inside the volume, :mod:`core.render.perspective_split`) without the volume.
    The same voxels as ``decode`` (then normalised) gives there."""
    shape = np.asarray(cv.shape, np.int64)
    lo = np.clip(np.asarray(lo, np.int64), 0, shape)
    hi = np.clip(np.asarray(hi, np.int64), lo, shape)
    n, ov = cv.settings.block, cv.settings.overlap
    g_lo, g_hi = lo // n, -(-hi // n)
    local = tuple(int(x) for x in g_hi - g_lo)
    out = np.zeros(tuple(int(x) * n for x in local), np.float32)
    if min(local) > 0:
        gi = np.meshgrid(*(np.arange(a, b) for a, b in zip(g_lo, g_hi, strict=True)), indexing="ij")
        ids = np.ravel_multi_index(tuple(g.ravel() for g in gi), cv.grid)
        have = ~cv.empty[ids]
        if have.any():
            vox = hartley.idht3(render_spectra(cv, ids[have], dtype=np.float64))
            core = vox[:, ov : ov + n, ov : ov + n, ov : ov + n].astype(np.float32)
            lb = [g.ravel()[have] - g0 for g, g0 in zip(gi, g_lo, strict=True)]
            view = out.reshape(local[0], n, local[1], n, local[2], n)
            view[lb[0], :, lb[1], :, lb[2], :] = core
    o = lo - g_lo * n
    return np.ascontiguousarray(
        out[o[0] : o[0] + hi[0] - lo[0], o[1] : o[1] + hi[1] - lo[1], o[2] : o[2] + hi[2] - lo[2]]
    )


MAX_DECODE_VOXELS = 1 << 31  # 8 GiB of float32: decode() refuses larger outputs up front


def decode(cv: CompressedVolume, progress: Progress | None = None) -> np.ndarray:
    """Reconstruct the volume (Fig. 1b): float32 array of the true shape, original value offset.

    Refuses (CvrSettingsError) volumes over ``MAX_DECODE_VOXELS`` voxels before allocating;
    render such volumes straight from the compressed data instead, in bounded memory.
    """
    nvox = int(cv.shape[0]) * int(cv.shape[1]) * int(cv.shape[2])
    if nvox > MAX_DECODE_VOXELS:
        raise CvrSettingsError(
            f"decoding {cv.shape} needs {4 * nvox / 2**30:.0f} GiB, over the limit of "
            f"{MAX_DECODE_VOXELS} voxels; render it from the compressed data instead"
        )
    n, ov = cv.settings.block, cv.settings.overlap
    m = cv.m
    wide = wide_range(cv.value_min, cv.value_max)
    out = np.full(cv.shape, cv.value_min, np.float32) if wide else np.zeros(cv.shape, np.float32)
    ids = cv.block_ids
    done = 0
    for b in _batches(ids, m):
        spec = decode_spectra(cv, b)
        vox = hartley.idht3(spec)
        if wide:
            _add_offset(vox, cv.value_min)
        blocks.assemble(vox, cv.shape, n, ov, b, out)
        done += len(b)
        if progress:
            progress(done / max(1, len(ids)), "decoding subcubes")
    if cv.value_min != 0 and not wide:
        out += np.float32(cv.value_min)
    return out
