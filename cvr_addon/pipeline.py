"""Turn a file into encoded ``.cvr`` bytes plus the facts the object shows (no bpy).

The importer does all of its slow and fallible work here, before it touches the
scene: reading, encoding and serialising either succeed completely or raise a
``core.errors.CvrError``, so a failed import leaves nothing behind.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._core import core_module
from .formats import is_cvr_path, is_raw_path, volume_name

__all__ = ["ENCODE_LIMITS", "EncodeLimits", "ImportRequest", "PreparedVolume", "prepare", "summary"]

Progress = Callable[[float, str], None]
Cancel = Callable[[], bool]


@dataclass(frozen=True)
class EncodeLimits:
    """The codec's accepted ranges and defaults, as the importer's properties show them.

    Attributes
    ----------
    block_min, block_max, block_default : int
        Subcube edge length n, voxels.
    psnr_min, psnr_max, psnr_default : float
        PSNR target, dB (peak = value range).
    bits_min, bits_max, bits_default : int
        The paper's c: quantization step = subcube AC range / 2^c.
    pad_max : int
        Largest padding Z, voxels (the codec allows 2n + 2 for the largest n).
    """

    block_min: int
    block_max: int
    block_default: int
    psnr_min: float
    psnr_max: float
    psnr_default: float
    bits_min: int
    bits_max: int
    bits_default: int
    pad_max: int


def encode_limits() -> EncodeLimits:
    """The limits and defaults ``core.codec`` states (``EncodeSettings.resolved()`` enforces
    the same constants)."""
    codec = core_module("codec")
    (b_lo, b_hi), (p_lo, p_hi) = codec.BITS_RANGE, codec.PSNR_RANGE
    return EncodeLimits(
        block_min=int(codec.MIN_BLOCK), block_max=int(codec.MAX_BLOCK),
        block_default=int(codec.DEFAULT_BLOCK), psnr_min=float(p_lo), psnr_max=float(p_hi),
        psnr_default=float(codec.DEFAULT_PSNR), bits_min=int(b_lo), bits_max=int(b_hi),
        bits_default=8, pad_max=int(codec.max_pad(codec.MAX_BLOCK)),  # c: the dialog's start
    )  # fmt: skip


#: The codec's limits (:func:`encode_limits`), read once.
ENCODE_LIMITS = encode_limits()


@dataclass(frozen=True)
class ImportRequest:
    """What to import and how to encode it.

    ``rate_mode`` is ``"PSNR"`` (reach ``psnr`` dB) or ``"BITS"`` (the paper's
    ``c``: one step per subcube of R/2^bits).  ``pad`` None means the codec's
    default (half the block).  ``raw_*`` are used for headerless files only;
    ``raw_shape`` is in array order (slowest axis first); ``raw_offset`` is the number
    of header bytes before the voxels.
    """

    path: str
    block: int = ENCODE_LIMITS.block_default
    rate_mode: str = "PSNR"
    psnr: float = ENCODE_LIMITS.psnr_default
    bits: int = ENCODE_LIMITS.bits_default
    pad: int | None = None
    raw_shape: tuple[int, int, int] | None = None
    raw_dtype: str = "uint8"
    raw_endian: str = "little"
    raw_offset: int = 0


@dataclass(frozen=True)
class PreparedVolume:
    """An encoded volume ready to be attached to an object."""

    name: str
    source_path: str
    data: bytes
    compressed: Any  # core.codec.CompressedVolume
    reencoded: bool

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.compressed.shape)  # type: ignore[return-value]

    @property
    def spacing(self) -> tuple[float, float, float]:
        return tuple(float(s) for s in self.compressed.spacing)  # type: ignore[return-value]

    @property
    def block(self) -> int:
        return int(self.compressed.settings.block)

    @property
    def psnr(self) -> float:
        """Measured PSNR in dB (``inf`` when the volume is reproduced exactly)."""
        value = (self.compressed.stats or {}).get("psnr_db")
        return math.inf if value is None else float(value)

    @property
    def raw_bytes(self) -> int:
        stats = self.compressed.stats or {}
        if stats.get("raw_bytes"):
            return int(stats["raw_bytes"])
        itemsize = np.dtype(self.compressed.source_dtype).itemsize
        return int(np.prod(self.shape, dtype=np.int64)) * itemsize


#: The core's names of the raw-file settings and the import dialog's labels for them.
RAW_FIELD_LABELS = (
    ("raw_shape", "Raw Shape"),
    ("raw_dtype", "Raw Type"),
    ("raw_endian", "Byte Order"),
    ("raw_offset", "Header Bytes"),
)


def dialog_message(message: str) -> str:
    """A core message about a raw file with its setting names as the import dialog
    labels them (``raw_offset`` -> ``Header Bytes``)."""
    for name, label in RAW_FIELD_LABELS:
        message = message.replace(name, label)
    return message


def _read_volume(req: ImportRequest):
    io_formats = core_module("io.formats")
    if not is_raw_path(req.path):
        return io_formats.read(req.path)
    try:
        return io_formats.read(
            req.path,
            raw_shape=req.raw_shape,
            raw_dtype=req.raw_dtype,
            raw_endian=req.raw_endian,
            raw_offset=int(req.raw_offset),
        )
    except core_module("errors").CvrError as e:
        raise type(e)(dialog_message(str(e))) from None


def _settings(req: ImportRequest):
    codec = core_module("codec")
    errors = core_module("errors")
    if req.rate_mode == "PSNR":
        rate = {"psnr": float(req.psnr)}
    elif req.rate_mode == "BITS":
        rate = {"bits": int(req.bits)}
    else:
        raise errors.CvrSettingsError(f"unknown rate mode {req.rate_mode!r} (PSNR or BITS)")
    return codec.EncodeSettings(block=int(req.block), pad=req.pad, **rate)


def prepare(
    req: ImportRequest, progress: Progress | None = None, cancel: Cancel | None = None
) -> PreparedVolume:
    """Read ``req.path`` and return its encoded bytes; a ``.cvr`` file is checked, not re-encoded.

    Raises ``CvrError`` for anything wrong with the file or the settings.
    """
    errors = core_module("errors")
    cvrfile = core_module("format.cvrfile")
    if not req.path:
        raise errors.CvrInputError("no file was given")
    path = Path(req.path)
    if not path.is_file():
        raise errors.CvrInputError(f"no such file: {req.path}")
    name = volume_name(path)
    if is_cvr_path(path):
        if progress:
            progress(0.0, "reading compressed volume")
        try:
            data = path.read_bytes()
        except OSError as e:
            raise errors.CvrInputError(f"cannot read {req.path}: {e.strerror or e}") from None
        cv = cvrfile.from_bytes(data)
        if progress:
            progress(1.0, "done")
        return PreparedVolume(name, str(path), data, cv, reencoded=False)

    settings = _settings(req)
    if progress:
        progress(0.0, "reading volume")
    volume = _read_volume(req)

    def encode_progress(fraction: float, message: str) -> None:
        if progress:
            progress(0.05 + 0.9 * fraction, message)

    cv = core_module("codec").encode(volume, settings, progress=encode_progress, cancel=cancel)
    data = cvrfile.to_bytes(cv)
    if progress:
        progress(1.0, "done")
    return PreparedVolume(name, str(path), data, cv, reencoded=True)


def summary(prepared: PreparedVolume) -> str:
    """One line for the status bar: sizes, ratio and PSNR."""

    def size(n: float) -> str:
        for unit in ("B", "KiB", "MiB", "GiB"):
            if n < 1024 or unit == "GiB":
                return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
            n /= 1024.0
        return f"{n:.1f} GiB"

    raw, comp = prepared.raw_bytes, len(prepared.data)
    ratio = raw / comp if comp else 0.0
    p = prepared.psnr
    quality = "lossless" if math.isinf(p) else f"{p:.1f} dB"
    return (
        f"{prepared.name}: {'x'.join(map(str, prepared.shape))}, "
        f"{size(raw)} -> {size(comp)} ({ratio:.1f}:1), {quality}"
    )
