"""What an encode call is given: :class:`EncodeSettings` (the codec's parameters, their
defaults and their validation) and the progress and cancel callbacks."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from ..errors import CvrCancelled, CvrSettingsError
from . import blocks, transforms, zigzag

__all__ = [
    "BITS_RANGE",
    "Cancel",
    "DEFAULT_BLOCK",
    "DEFAULT_PSNR",
    "EncodeSettings",
    "PSNR_RANGE",
    "Progress",
    "check_cancel",
    "max_pad",
]

DEFAULT_BLOCK = 8
DEFAULT_PSNR = 45.0
#: The paper's c (Eq. 4) accepted, inclusive.
BITS_RANGE = (0, 24)
#: PSNR targets accepted, dB, inclusive.
PSNR_RANGE = (1.0, 140.0)


def max_pad(block: int) -> int:
    """Largest render padding Z (voxels) for subcubes of size ``block``."""
    return 2 * int(block) + 2

#: ``progress(fraction, message)``, fraction in [0, 1], called as work advances.
Progress = Callable[[float, str], None]
#: ``cancel()``, polled between batches; True stops the work with :class:`CvrCancelled`.
Cancel = Callable[[], bool]


def check_cancel(cancel: Cancel | None) -> None:
    """Raise :class:`CvrCancelled` when ``cancel`` is given and returns True."""
    if cancel is not None and cancel():
        raise CvrCancelled("encoding cancelled; nothing was written")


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
        Dead-zone width theta in [0, 0.5); default 0 for ``bits`` (the paper's rounding),
        for ``psnr`` 0.1 with the DHT and 0.15 with the DCT (smaller files than either
        side at 40-50 dB: the dead-zone levers of benchmarks/bench_codec.py).
    zigzag : str or None
        "ranked" (paper traversal over signed-frequency ranks) or "paper"; default: the
        transform's ("ranked" for the DHT, "paper" for the DCT, whose indices are
        non-negative frequencies).
    transform : str or None
        "dct" (the orthonormal DCT-II, format version 2) or "dht" (the paper's Hartley
        transform, format version 1); default "dct", except "dht" for the paper's ``bits``
        mode and for ``overlap`` = 1, which are the DHT codec's
        (:mod:`core.codec.transforms`).
    """

    block: int = DEFAULT_BLOCK
    overlap: int = 0
    pad: int | None = None
    bits: int | None = None
    psnr: float | None = None
    freq_weight: float = 0.0
    deadzone: float | None = None
    zigzag: str | None = None
    transform: str | None = None

    def resolved(self) -> EncodeSettings:
        """Validate and fill the defaults (mode, pad, dead zone); raises CvrSettingsError."""
        blocks.check_block(self.block, self.overlap)
        if self.bits is not None and self.psnr is not None:
            raise CvrSettingsError("give either bits (the paper's c) or a PSNR target, not both")
        s = self
        if s.bits is None and s.psnr is None:
            s = replace(s, psnr=DEFAULT_PSNR)
        (b_lo, b_hi), (p_lo, p_hi) = BITS_RANGE, PSNR_RANGE
        if s.bits is not None and not (
            isinstance(s.bits, int | np.integer) and b_lo <= s.bits <= b_hi
        ):
            raise CvrSettingsError(f"bits (c) must be an integer in {b_lo}..{b_hi}, got {s.bits!r}")
        if s.psnr is not None and not (np.isfinite(s.psnr) and p_lo <= s.psnr <= p_hi):
            raise CvrSettingsError(f"PSNR target must be in {p_lo:g}..{p_hi:g} dB, got {s.psnr!r}")
        pad = s.block // 2 if s.pad is None else s.pad
        if not (isinstance(pad, int | np.integer) and 0 <= pad <= max_pad(s.block)):
            raise CvrSettingsError(f"padding Z must be an integer in 0..2n+2, got {pad!r}")
        tr = s._resolved_transform()
        dz = s._default_deadzone(tr.name) if s.deadzone is None else float(s.deadzone)
        if not 0.0 <= dz < 0.5:
            raise CvrSettingsError(f"dead zone must be in [0, 0.5), got {dz}")
        zz = tr.zigzag if s.zigzag is None else s.zigzag
        if zz not in zigzag.ZIGZAG_MODES:
            raise CvrSettingsError(f"zig-zag mode must be one of {zigzag.ZIGZAG_MODES}")
        if not (np.isfinite(s.freq_weight) and 0 <= s.freq_weight <= 1e3):
            raise CvrSettingsError(
                f"frequency table weight must be in 0..1000, got {s.freq_weight}"
            )
        return replace(
            s, pad=int(pad), deadzone=dz, block=int(s.block), zigzag=zz, transform=tr.name
        )

    def _default_deadzone(self, transform: str) -> float:
        """0 for ``bits`` (the paper's rounding); in PSNR mode 0.1 for the DHT and 0.15 for
        the DCT (within 0.6 % of the smallest files at 40 and 50 dB among 0, 0.1, 0.15, 0.2
        and 0.3: ``python -m benchmarks.bench_codec --part levers``)."""
        if self.bits is not None:
            return 0.0
        return 0.15 if transform == "dct" else 0.1

    def _resolved_transform(self) -> transforms.Transform:
        """The transform asked for, or the default for this mode and overlap."""
        paper_only = self.bits is not None or self.overlap
        if self.transform is None:
            return transforms.transform("dht" if paper_only else "dct")
        tr = transforms.transform(self.transform)
        if tr.name == "dct" and paper_only:
            what = "bits mode (the paper's Eq. 4)" if self.bits is not None else "overlap"
            raise CvrSettingsError(f"{what} is the DHT codec's: use transform 'dht'")
        return tr

    @property
    def mode(self) -> str:
        """``"bits"`` (the paper's Eq. 4 reference scheme) or ``"psnr"`` (a PSNR target)."""
        return "bits" if self.bits is not None else "psnr"
