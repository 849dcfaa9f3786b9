"""Choosing the quantization step: the paper's per-subcube step codes (Eq. 4, ``bits``
mode) and the search for the largest global step that meets a PSNR target (``psnr``
mode), with the voxel error they cause measured exactly or bounded through Parseval."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from . import blocks, quantize, transforms
from .settings import Cancel, EncodeSettings, Progress, check_cancel

__all__ = ["psnr", "bits_codes", "exact_mse", "search_step"]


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


def bits_codes(R: np.ndarray, bits: int) -> np.ndarray:
    """Reference (bits) mode step codes of Eq. 4: each subcube's AC range ``R`` (Eq. 3) over
    ``2^bits``, at most :data:`quantize.MAX_STEP_CODE` (a smaller step only lowers the error)."""
    with np.errstate(divide="ignore"):
        codes = quantize.code_for_step(np.where(R > 0, R, 1.0) / 2.0**bits)
    return np.minimum(codes, quantize.MAX_STEP_CODE)


def _volume_sq_error(
    spec: np.ndarray,
    deq: np.ndarray,
    n: int,
    overlap: int,
    ids: np.ndarray,
    grid: tuple[int, int, int],
    shape: tuple[int, int, int],
    transform: str = "dht",
) -> float:
    """Exact sum of squared voxel errors of one batch of subcubes ``ids`` over their own
    voxels inside the true volume (inverse transform of the error)."""
    r = np.arange(n)
    err = transforms.transform(transform).inverse(spec - deq)
    err = err[:, overlap : overlap + n, overlap : overlap + n, overlap : overlap + n]
    o = blocks.block_origins(grid, n, ids)
    # Only voxels inside the true shape count (blocks at the far edges are padded).
    inside = (
        ((o[:, 0, None, None, None] + r[None, :, None, None]) < shape[0])
        & ((o[:, 1, None, None, None] + r[None, None, :, None]) < shape[1])
        & ((o[:, 2, None, None, None] + r[None, None, None, :]) < shape[2])
    )
    return float(np.sum(np.where(inside, err, 0.0) ** 2))


def exact_mse(
    spec: np.ndarray,
    code: int,
    s: EncodeSettings,
    table: np.ndarray,
    order: np.ndarray,
    ids: np.ndarray,
    grid: tuple[int, int, int],
    shape: tuple[int, int, int],
    nvox: float,
) -> float:
    """Per-voxel MSE over ``nvox`` voxels of the subcubes ``spec`` (ids ``ids``) quantized
    with the global step code ``code`` (Eq. 2, DC and AC alike): the inverse DHT of the
    error, own voxels inside the volume, in batches of rows."""
    n, ov = s.block, s.overlap
    m = n + 2 * ov
    step = float(quantize.step_from_code(code))
    total = 0.0
    per = blocks.batch_size(m)
    for i in range(0, len(ids), per):
        sp = spec[i : i + per]
        st = np.full(len(sp), step)
        q = quantize.quantize_rows(sp, st, table, step, s.deadzone, order)
        deq = quantize.dequantize_rows(q, st, table, step, order, m)
        total += _volume_sq_error(sp, deq, n, ov, ids[i : i + per], grid, shape, s.transform)
    return total / nvox


def _parseval_mse(
    flat: np.ndarray,
    table: np.ndarray,
    deadzone: float,
    nvox: float,
    cancel: Cancel | None,
    parseval: float,
) -> Callable[[int], float]:
    """The per-voxel MSE bound of step code ``code`` for the spectra ``flat`` (B, m^3):
    a block's summed squared voxel error is ``parseval`` times its summed squared
    coefficient error (``m^3`` for the DHT of Eq. 12, 1 for the orthonormal DCT), counted
    over the whole stored block."""
    m3 = flat.shape[1]
    tab = table.reshape(1, -1)
    dz = np.full((1, m3), 0.5 - deadzone)
    dz[0, 0] = 0.5  # the DC is plainly rounded
    # Batches of rows: the search holds the spectra and one batch of temporaries.
    per = max(1, blocks.BATCH_VOXELS // m3)

    def mse(code: int) -> float:
        # |x - Q round(x / Q)| in natural coefficient order: no zig-zag, no signs needed.
        check_cancel(cancel)
        st = float(quantize.step_from_code(code)) * tab
        total = 0.0
        for i in range(0, len(flat), per):
            absx = np.abs(flat[i : i + per])
            err = np.floor(absx / st + dz)
            err *= st
            err -= absx
            total += float(np.einsum("ij,ij->", err, err))
        return parseval * total / nvox

    return mse


def _largest_passing(lo: int, hi: int, mse: Callable[[int], float], target_mse: float) -> int:
    """Largest code in [lo, hi) passing, given that lo passes and hi fails (bisection)."""
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if mse(mid) <= target_mse:
            lo = mid
        else:
            hi = mid
    return lo


def _bracketed(
    mse: Callable[[int], float], target_mse: float, start: int, top_code: int
) -> tuple[int, int]:
    """Codes ``(lo, hi)``, an octave apart, with ``lo`` passing and ``hi`` failing (or past
    ``top_code``), walking down then up from ``start`` in octaves (16 codes)."""
    lo_code = min(start, top_code)
    while mse(lo_code) > target_mse and lo_code > -4000:
        lo_code -= 16
    hi_code = min(lo_code + 16, top_code + 1)
    while hi_code <= top_code and mse(hi_code) <= target_mse:
        lo_code, hi_code = hi_code, min(hi_code + 16, top_code + 1)
    return lo_code, hi_code


def search_step(
    spec: np.ndarray,
    s: EncodeSettings,
    table: np.ndarray,
    order: np.ndarray,
    ids: np.ndarray,
    grid: tuple[int, int, int],
    shape: tuple[int, int, int],
    vrange: float,
    cancel: Cancel | None,
    progress: Progress | None,
    nvox: float | None = None,
    target_mse: float | None = None,
) -> tuple[int, float]:
    """Find the largest global step code meeting the PSNR target.

    Two stages.  (1) Bisection over integer step codes (1/16 octave) with Parseval's
    theorem: for the DHT of Eq. 12 a block's summed squared voxel error is ``m^3`` times
    its summed squared coefficient error, so no inverse transform is needed.  Over the
    whole stored block this counts padding voxels past the volume edge and, with
    overlap, the neighbours' voxels too, so it over-estimates the error: the code found
    is safe.  (2) A few exact evaluations (the inverse transform of the error, own voxels
    inside the volume only; for the DCT only the subcubes cut by the far faces need the
    inverse, the others are exact by Parseval) push the step up while the target still
    holds; the DCT's step is then refined between codes (:func:`_finest_step`).  High-rate theory,
    ``MSE ~ m^3 Q^2 / 12`` per voxel, gives the start.  Returns (step code, DC step).
    ``spec`` may be a sample of the non-empty subcubes (``ids`` naming them); ``nvox``
    is then the voxel count they stand for (default: the whole volume's), and
    ``target_mse`` (default: from ``s.psnr``) the per-voxel MSE to meet.
    """
    m = s.block + 2 * s.overlap
    nvox = float(np.prod(shape)) if nvox is None else float(nvox)
    if vrange <= 0 or len(ids) == 0:
        return 0, 1.0
    if target_mse is None:
        target_mse = vrange**2 / 10.0 ** (s.psnr / 10.0)
    tr = transforms.transform(s.transform or "dht")
    mse_parseval = _parseval_mse(
        spec.reshape(len(ids), m**3), table, s.deadzone, nvox, cancel, tr.parseval(m)
    )

    edge = _edge_blocks(ids, s.block, grid, shape) if tr.name == "dct" else None

    def mse_exact(code: int) -> float:
        check_cancel(cancel)
        if edge is not None:  # the same MSE; only subcubes cut by the far faces inverted
            step = float(quantize.step_from_code(code))
            return _dct_mse(spec, step, s, table, order, ids, grid, shape, nvox, edge)
        return exact_mse(spec, code, s, table, order, ids, grid, shape, nvox)

    # Codes above MAX_STEP_CODE are not stored: the search treats them as failing, so a
    # volume near the float32 limits gets the largest storable (smaller, safe) step.
    top_code = quantize.MAX_STEP_CODE
    guess = float(np.sqrt(12.0 * target_mse / tr.parseval(m)))
    lo_code, hi_code = _bracketed(
        mse_parseval, target_mse, int(quantize.code_for_step(guess)) - 8, top_code
    )
    code = _largest_passing(lo_code, hi_code, mse_parseval, target_mse)
    if progress:
        progress(0.7, "refining the quantization step")
    if code < top_code and mse_exact(code + 1) <= target_mse:
        top = min(code + 17, top_code + 1)
        while top <= top_code and mse_exact(top) <= target_mse:
            top = min(top + 16, top_code + 1)
        code = _largest_passing(code + 1, top, mse_exact, target_mse)
    if tr.name == "dct" and code < top_code:
        return code, _finest_step(
            spec, s, table, order, ids, grid, shape, nvox, target_mse, code, edge
        )
    return code, float(quantize.step_from_code(code))


def _edge_blocks(ids: np.ndarray, n: int, grid: tuple, shape: tuple) -> np.ndarray:
    """Which subcubes ``ids`` reach past the volume's far faces (bool)."""
    o = blocks.block_origins(grid, n, ids)
    return np.any(o + n > np.asarray(shape), axis=1)


def _dct_mse(
    spec: np.ndarray,
    step: float,
    s: EncodeSettings,
    table: np.ndarray,
    order: np.ndarray,
    ids: np.ndarray,
    grid: tuple,
    shape: tuple,
    nvox: float,
    edge: np.ndarray,
) -> float:
    """Per-voxel MSE of the DCT codec with the global step ``step``: exact, by Parseval
    (orthonormal: a subcube's squared voxel error is its squared coefficient error) for the
    interior subcubes, by the inverse DCT over the voxels inside the volume for edge ones."""
    m = s.block
    flat = spec.reshape(len(spec), m**3)
    st = step * table.reshape(1, -1)
    dz = np.full((1, m**3), 0.5 - s.deadzone)
    dz[0, 0] = 0.5  # the DC is plainly rounded
    total = 0.0
    inner = np.flatnonzero(~edge)
    per = max(1, blocks.BATCH_VOXELS // m**3)
    for i in range(0, len(inner), per):
        absx = np.abs(flat[inner[i : i + per]])
        err = np.floor(absx / st + dz)
        err *= st
        err -= absx
        total += float(np.einsum("ij,ij->", err, err))
    sel = np.flatnonzero(edge)
    for i in range(0, len(sel), per):
        sp = spec[sel[i : i + per]]
        steps = np.full(len(sp), step)
        q = quantize.quantize_rows(sp, steps, table, step, s.deadzone, order)
        deq = quantize.dequantize_rows(q, steps, table, step, order, m)
        total += _volume_sq_error(sp, deq, m, 0, ids[sel[i : i + per]], grid, shape, "dct")
    return total / nvox


#: The DCT codec's step is refined to this fraction of an octave, and aims this many dB
#: above the target (float32 rounding of the decoded volume must not make it miss).
STEP_RESOLUTION = 1 / 1024
TARGET_MARGIN_DB = 0.005


def _finest_step(
    spec: np.ndarray,
    s: EncodeSettings,
    table: np.ndarray,
    order: np.ndarray,
    ids: np.ndarray,
    grid: tuple,
    shape: tuple,
    nvox: float,
    target_mse: float,
    code: int,
    edge: np.ndarray,
) -> float:
    """The largest step in ``[step(code), step(code + 1))`` meeting ``target_mse`` (less the
    margin), by bisection in the logarithm of the step to :data:`STEP_RESOLUTION` octave
    (``edge``: the subcubes cut by the far faces, :func:`_edge_blocks`)."""
    goal = target_mse * 10.0 ** (-TARGET_MARGIN_DB / 10.0)
    lo, hi = code / 16.0, (code + 1) / 16.0  # log2 of the step

    def ok(e: float) -> bool:
        return _dct_mse(spec, 2.0**e, s, table, order, ids, grid, shape, nvox, edge) <= goal

    if not ok(lo):
        return float(2.0**lo)  # the margin is finer than a code: keep the code's own step
    while hi - lo > STEP_RESOLUTION:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return float(2.0**lo)
