"""The compressed volume: :class:`CompressedVolume`, what a .cvr file holds and the
renderer reads, and how its stored values map back to the volume's (the value offset)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from functools import cached_property

import numpy as np

from .. import __version__
from . import entropy
from .bitstream import payload_windows, payload_words
from .entropy import EncodedRows
from .settings import EncodeSettings

__all__ = ["CompressedVolume", "wide_range", "add_offset", "FLOAT32_MAX"]

FLOAT32_MAX = float(np.finfo(np.float32).max)


@dataclass(frozen=True)
class CompressedVolume:
    """A volume as per-subcube quantized spectra: what the .cvr file holds and the renderer reads.

    The renderer and decoder see each non-empty subcube as one integer row
    ``[step_delta, dc_q, ac_q...]`` (:func:`core.codec.spectra.entropy_rows`): ``step_delta``
    is its step code minus ``step_base`` (always 0 in PSNR mode), ``dc_q`` the DC quantized
    with ``dc_step``, then the AC coefficients in zig-zag order (:mod:`core.codec.zigzag`).
    All-zero subcubes are flagged ``empty``.

    How the rows are stored depends on the transform (``settings.transform``):

    * ``dht`` (format 1): every non-empty subcube's whole row is one stream of ``encoded``;
    * ``dct`` (format 2): the DC values of the whole grid are one plane coded apart
      (``dc_encoded``: its 3-D Lorenzo prediction residuals, one stream per grid row of
      subcubes, :mod:`core.codec.dc_plane`), and only the subcubes flagged ``ac_stored``
      have a stream in ``encoded``, holding their AC coefficients (row length ``m^3 - 1``).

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
        Entropy-coded rows (format 1: of the non-empty subcubes; format 2: the AC
        coefficients of the ``ac_stored`` subcubes), in increasing subcube number.
    stats : dict
        Measured figures (PSNR, max error, sizes, encode time).
    dc_encoded : EncodedRows or None
        Format 2: the DC plane's residual rows (``grid[0] * grid[1]`` rows of ``grid[2]``).
    ac_stored : bool ndarray (g0*g1*g2,) or None
        Format 2: which subcubes have an AC stream (a subset of the non-empty ones).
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
    dc_encoded: EncodedRows | None = None
    ac_stored: np.ndarray | None = None

    @property
    def transform(self) -> str:
        """``"dht"`` (format 1) or ``"dct"`` (format 2)."""
        return self.settings.transform or "dht"

    @property
    def m(self) -> int:
        """Stored subcube side, ``n + 2*overlap``."""
        return self.settings.block + 2 * self.settings.overlap

    @property
    def value_range(self) -> float:
        """``value_max - value_min`` (0 for a constant volume)."""
        return float(self.value_max - self.value_min)

    # Computed once per volume (read-only): the renderer asks for them in every layer.
    @cached_property
    def block_ids(self) -> np.ndarray:
        """Subcube numbers of the non-empty subcubes (the rows of ``encoded``), int64."""
        ids = np.flatnonzero(~self.empty)
        ids.setflags(write=False)
        return ids

    @cached_property
    def stream_ids(self) -> np.ndarray:
        """Subcube numbers of the rows of ``encoded`` (format 1: the non-empty subcubes;
        format 2: the ``ac_stored`` ones), int64, read-only."""
        if self.ac_stored is None:
            return self.block_ids
        ids = np.flatnonzero(self.ac_stored)
        ids.setflags(write=False)
        return ids

    @cached_property
    def dc_plane(self) -> np.ndarray | None:
        """Format 2: every subcube's quantized DC (int64 (g0*g1*g2,), read-only), decoded
        once from ``dc_encoded``; None for format 1 (the DC is in each row)."""
        if self.dc_encoded is None:
            return None
        from .dc_plane import decode_plane

        dc = decode_plane(self.dc_encoded, self.grid)
        dc.setflags(write=False)
        return dc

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

    def _settings_dict(self) -> dict:
        """The settings as stored: format 1 headers name the transform only at the top."""
        d = asdict(self.settings)
        if self.transform == "dht":
            d.pop("transform")
        return d

    def header(self) -> dict:
        """JSON-serialisable description (the .cvr header, docs/file-format.md)."""
        h = {
            "shape": list(self.shape),
            "spacing": list(self.spacing),
            "origin": list(self.origin),
            "source_dtype": self.source_dtype,
            "source": self.source,
            "value_min": self.value_min,
            "value_max": self.value_max,
            "settings": self._settings_dict(),
            "transform": self.transform,
            "grid": list(self.grid),
            "step_base": self.step_base,
            "dc_step": self.dc_step,
            "row_length": self.encoded.row_length,
            "n_stored": int(len(self.stream_ids)),
            "stats": self.stats,
            "tool": f"cvr {__version__}",
        }
        if self.dc_encoded is not None:
            h["coder"] = "rle-huffman"  # AC streams per subcube; the DC plane apart
            h["dc_prediction"] = "lorenzo"
        return h


def wide_range(value_min: float, value_max: float) -> bool:
    """Whether values minus ``value_min`` may overflow float32 (a range over half its maximum,
    e.g. a volume spanning -3.4e38 .. 3.4e38): the offset is then added in float64, block by
    block, before the cast to float32."""
    return float(value_max) - float(value_min) > FLOAT32_MAX / 2


def add_offset(vox: np.ndarray, value_min: float) -> np.ndarray:
    """``vox + value_min`` in float64, in place, clipped to the float32 range (the true
    values lie in it, so the clip only removes quantization overshoot)."""
    vox += value_min
    return np.clip(vox, -FLOAT32_MAX, FLOAT32_MAX, out=vox)
