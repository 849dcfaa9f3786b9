"""Quantization of subcube spectra (paper Eqs. 2-4) and the table Q(u, v, w).

Eq. 2:  F^Q(u, v, w) = Round(F(u, v, w) / Q(u, v, w)).

Steps are powers of two in sixteenths of an octave, ``Q = 2^(e/16)`` with an
integer *step code* ``e``, so a step is stored exactly in a few bits and the
decoder reproduces it bit for bit.  A subcube's step code is always rounded
*down* (the stored step is at most the requested one), so every error bound
below holds with the stored step.

Modes
-----
``bits`` (the paper's reference scheme, Eqs. 3-4)
    One step per subcube, ``Q_i = R_i / 2^c``, where ``R_i`` is the range of that
    subcube's AC coefficients.  Guard: when all AC coefficients share a sign,
    ``max - min`` can be tiny while the coefficients are not, so we use
    ``R_i = max(max - min, max |AC|)``; this keeps ``|F^Q| <= 2^(c + 1/16) + 1/2``
    for every AC coefficient (the step is rounded down to the code grid).  A
    subcube whose AC coefficients are all zero (constant or empty: zero dynamic
    range) is coded as its DC alone, with no division.
``psnr`` (the paper's first future-work item)
    One global step for every subcube, searched
    (:func:`core.codec.rate_control.search_step`) until the decoded volume meets a PSNR
    target.  A uniform step is the minimum-MSE allocation at high rate; the table
    ``Q(u, v, w) = Q * T(u, v, w)`` may shape it.

Error bound: with plain rounding (``deadzone = 0``) every coefficient error is
at most ``Q(u,v,w)/2``; a dead zone ``theta`` widens the zero bin to
``|F| < (1/2 + theta) Q`` and the bound to ``(1/2 + theta) Q``.
"""

from __future__ import annotations

import numpy as np

from ..errors import CvrSettingsError

__all__ = [
    "STEP_CODE_SCALE",
    "step_from_code",
    "code_for_step",
    "ac_range",
    "frequency_table",
    "quantize",
    "dequantize",
    "quantize_rows",
    "dequantize_rows",
]

STEP_CODE_SCALE = 16  # step codes are in 1/16 octave
# |code| <= 1920, i.e. steps 2^-120..2^120; the encoder caps larger codes (a volume spanning
# +-3.4e38 asks for up to 2^130): a smaller step only lowers the error.
MAX_STEP_CODE = 16 * 120


def step_from_code(code: np.ndarray | int) -> np.ndarray:
    """Step size ``2^(code/16)`` (float64) for integer step codes."""
    return np.exp2(np.asarray(code, dtype=np.float64) / STEP_CODE_SCALE)


def code_for_step(step: np.ndarray | float) -> np.ndarray:
    """Largest step code whose step does not exceed ``step`` (int64; ``step`` > 0)."""
    s = np.asarray(step, dtype=np.float64)
    code = np.floor(np.log2(s) * STEP_CODE_SCALE).astype(np.int64)
    # Guard the float rounding of log2 at exact powers: never exceed the request.
    code -= step_from_code(code) > s
    return code


def ac_range(spectra: np.ndarray) -> np.ndarray:
    """Guarded dynamic range ``R_i`` (Eq. 3) of each block's AC coefficients, shape (B,).

    ``spectra`` has shape (B, m, m, m) with the DC at ``[:, 0, 0, 0]``.
    ``R_i = max(|max - min|, max |AC|)`` (see the module docstring for the guard).
    """
    flat = spectra.reshape(spectra.shape[0], int(np.prod(spectra.shape[1:])))[:, 1:]
    if flat.shape[0] == 0 or flat.shape[1] == 0:
        return np.zeros(spectra.shape[0])
    hi = flat.max(axis=1)
    lo = flat.min(axis=1)
    return np.maximum(hi - lo, np.maximum(np.abs(hi), np.abs(lo)))


def frequency_table(m: int, weight: float = 0.0, power: float = 2.0) -> np.ndarray:
    """Frequency-dependent step multipliers ``T(u, v, w) >= 1`` for an (m, m, m) spectrum.

    ``T = 1 + weight * (rho / rho_max)^power`` with ``rho`` the Euclidean norm of
    the *signed* frequency ``(u, v, w)`` (indices above ``m/2`` are negative).
    ``weight = 0`` gives the flat table (the paper's choice).  float64, DC entry 1.
    """
    if not (np.isfinite(weight) and weight >= 0):
        raise CvrSettingsError(f"frequency table weight must be >= 0, got {weight}")
    k = np.fft.fftfreq(m) * m
    rho = np.sqrt(k[:, None, None] ** 2 + k[None, :, None] ** 2 + k[None, None, :] ** 2)
    rmax = rho.max() if rho.max() > 0 else 1.0
    return 1.0 + weight * (rho / rmax) ** power


def quantize(x: np.ndarray, step: np.ndarray, deadzone: float = 0.0) -> np.ndarray:
    """Eq. 2 with an optional dead zone: ``sign(x) * floor(|x| / step + 1/2 - deadzone)``.

    ``step`` broadcasts against ``x`` and must be > 0 where it is used.  Returns int64.
    """
    if not 0.0 <= deadzone < 0.5:
        raise CvrSettingsError(f"dead zone must be in [0, 0.5), got {deadzone}")
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.abs(x) / step
    r = np.where(np.isfinite(r), r, 0.0)
    q = np.floor(r + (0.5 - deadzone))
    return (np.sign(x) * q).astype(np.int64)


def dequantize(q: np.ndarray, step: np.ndarray) -> np.ndarray:
    """Reconstruction ``F = F^Q * Q`` (float64)."""
    return q.astype(np.float64) * step


def quantize_rows(
    spec: np.ndarray,
    ac_steps: np.ndarray,
    table: np.ndarray,
    dc_step: float,
    deadzone: float,
    order: np.ndarray,
) -> np.ndarray:
    """Eq. 2 for a batch of (B, m, m, m) spectra: the AC coefficients with step
    ``ac_steps[b] * table`` and dead zone ``deadzone``, the DC plainly rounded with
    ``dc_step``; int64 (B, m^3) in the zig-zag ``order`` (DC first)."""
    B = spec.shape[0]
    flat = spec.reshape(B, int(np.prod(spec.shape[1:])))
    if B and _one_step(ac_steps, table):
        q = _quantize_uniform(flat[:, order], float(ac_steps[0]), deadzone)
    else:
        steps = ac_steps[:, None] * table.reshape(1, -1)
        q = quantize(flat, steps, deadzone)[:, order]
    q[:, 0] = quantize(flat[:, 0], dc_step, 0.0)  # DC (order[0] = 0): plain rounding
    return q


def _one_step(ac_steps: np.ndarray, table: np.ndarray) -> bool:
    """Whether every coefficient of the batch has the same finite, positive step."""
    a = np.asarray(ac_steps)
    s0 = float(a.flat[0])
    return bool(np.isfinite(s0) and s0 > 0 and np.all(a == s0) and np.all(table == 1.0))


def _quantize_uniform(x: np.ndarray, step: float, deadzone: float) -> np.ndarray:
    """:func:`quantize` with one scalar step, in three passes over finite ``x``:
    ``trunc(x / step + sign(x) (1/2 - deadzone))`` is ``sign(x) floor(|x| / step + 1/2 -
    deadzone)``."""
    if not 0.0 <= deadzone < 0.5:
        raise CvrSettingsError(f"dead zone must be in [0, 0.5), got {deadzone}")
    r = x / step
    r += np.copysign(0.5 - deadzone, r)
    np.trunc(r, out=r)
    return r.astype(np.int64)


def dequantize_rows(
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
    """Inverse of :func:`quantize_rows`: (B, m, m, m) spectra of ``dtype``, times ``scale``
    (folded into the steps: one pass over the coefficients).  With ``batch_last`` the
    result is a view of (m, m, m, B) memory (the subcube index innermost), which the layer
    projections transpose to their own axis order by moving whole runs of B."""
    B = q_zz.shape[0]
    inv = np.empty_like(order)
    inv[order] = np.arange(order.size)
    # Gather whole rows of the rows' own integers, then convert once: a contiguous gather
    # beats the column scatter ``flat[:, order]``, and one conversion beats widening first.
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
