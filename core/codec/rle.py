"""Run-length tokens of zig-zag ordered coefficient rows (JPEG-style, Section 2).

Section 2 of the paper feeds the linear sequence of quantized coefficients
``F^Q(u, v, w)`` (Equation 2, in 3-D zig-zag order) "into an entropy encoder
that in turn consists of run-length coding and Huffman coding", generalizing
JPEG [Wal91].  This module is the run-length half: it turns each row of
integers into a sequence of tokens, exactly as JPEG codes AC coefficients:

* a *value token* ``(r, s)`` means ``r`` zeros (``0 <= r <= 15``) followed by
  one nonzero value whose *size category* ``s`` is the bit length of its
  magnitude (``1 <= s <= 31``); the value itself travels as ``s`` extra bits
  after the Huffman code (one's-complement convention for negatives: ``v < 0``
  is sent as ``v + 2**s - 1``, so no sign bit is spent);
* ``ZRL`` means sixteen zeros;
* ``EOB`` means the rest of the row is zero.  It is omitted when the row's last
  coefficient is nonzero (the decoder knows the row length), and a run of zeros
  up to the end of a row is never spelled out with ``ZRL`` tokens.

A symbol is the integer ``(r << 5) | s`` in ``[0, NUM_SYMBOLS)``; ``EOB`` is
``(0, 0)`` and ``ZRL`` is ``(15, 0)``.  The Huffman coder (``core.codec.huffman``)
gives each symbol a code; ``core.codec.entropy`` writes ``code`` then the extra bits.
Every function here is vectorized over all rows and tokens at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import CvrFormatError, CvrInputError

__all__ = [
    "EOB",
    "ZRL",
    "MAX_RUN",
    "MAX_SIZE",
    "MAX_MAGNITUDE",
    "NUM_SYMBOLS",
    "Tokens",
    "size_category",
    "make_symbol",
    "symbol_run",
    "symbol_size",
    "symbol_advance",
    "valid_symbol_mask",
    "value_to_bits",
    "bits_to_value",
    "check_rows",
    "tokenize_rows",
    "detokenize_rows",
]

MAX_RUN = 15
"""Longest zero run a value token can carry; longer runs use ``ZRL`` tokens."""
MAX_SIZE = 31
"""Largest size category: magnitudes up to ``2**31 - 1``."""
MAX_MAGNITUDE = (1 << MAX_SIZE) - 1
"""Largest ``|value|`` that can be coded."""
_SIZE_BITS = 5
NUM_SYMBOLS = (MAX_RUN + 1) << _SIZE_BITS  # 512
"""Size of the token alphabet (some of the ``s == 0`` slots are unused)."""
EOB = 0
"""End-of-block symbol ``(r, s) = (0, 0)``: the rest of the row is zero."""
ZRL = MAX_RUN << _SIZE_BITS  # 480
"""Zero-run-length symbol ``(r, s) = (15, 0)``: sixteen zeros."""
_ZRL_ZEROS = MAX_RUN + 1


@dataclass(frozen=True)
class Tokens:
    """The run-length tokens of a batch of rows, concatenated row after row.

    Attributes
    ----------
    symbols : ndarray, uint16, shape (T,)
        Token symbols ``(r << 5) | s``.
    extra : ndarray, uint32, shape (T,)
        The ``s`` extra bits of each value token (0 for ``ZRL``/``EOB``).
    row_counts : ndarray, int64, shape (B,)
        Number of tokens of each row (every row has at least one).
    """

    symbols: np.ndarray
    extra: np.ndarray
    row_counts: np.ndarray


def size_category(values: np.ndarray) -> np.ndarray:
    """Bit length of ``|values|`` (JPEG's size category ``SSSS``).

    Parameters
    ----------
    values : ndarray of int, any shape
        ``|values| <= MAX_MAGNITUDE``.

    Returns
    -------
    ndarray, uint8, same shape
        0 for 0, else ``floor(log2 |v|) + 1`` (exact: ``frexp`` of an integer
        below ``2**53`` is exact).
    """
    mag = np.abs(np.asarray(values, dtype=np.int64)).astype(np.float64)
    return np.frexp(mag)[1].astype(np.uint8)


def make_symbol(run: np.ndarray | int, size: np.ndarray | int) -> np.ndarray:
    """Symbol of zero-run ``run`` (0..15) and size category ``size`` (0..31), as uint16."""
    r = np.asarray(run, dtype=np.uint16)
    s = np.asarray(size, dtype=np.uint16)
    return (r << _SIZE_BITS) | s


def symbol_run(symbols: np.ndarray) -> np.ndarray:
    """Zero-run field ``r`` of each symbol (uint8; 15 for ``ZRL``, 0 for ``EOB``)."""
    return (np.asarray(symbols).astype(np.uint16) >> _SIZE_BITS).astype(np.uint8)


def symbol_size(symbols: np.ndarray) -> np.ndarray:
    """Size field ``s`` of each symbol: number of extra bits that follow (uint8)."""
    return (np.asarray(symbols).astype(np.uint16) & ((1 << _SIZE_BITS) - 1)).astype(np.uint8)


def valid_symbol_mask() -> np.ndarray:
    """Which of the ``NUM_SYMBOLS`` symbols mean something: bool array of shape (512,).

    Value tokens ``(r, s >= 1)``, ``EOB`` and ``ZRL``; the other ``s == 0``
    slots are unused and make a stream corrupt.
    """
    sym = np.arange(NUM_SYMBOLS)
    ok = symbol_size(sym) > 0
    ok[[EOB, ZRL]] = True
    return ok


def symbol_advance(symbols: np.ndarray) -> np.ndarray:
    """How far each symbol moves the write position in its row (uint8).

    ``r + 1`` for a value token (its zeros, then the value), 16 for ``ZRL``
    and 0 for ``EOB`` (the row ends).  Unused symbols also give 0; callers
    mask them with :func:`valid_symbol_mask`.
    """
    symbols = np.asarray(symbols)
    r = symbol_run(symbols)
    s = symbol_size(symbols)
    adv = np.where(s > 0, r + 1, 0).astype(np.uint8)
    adv[symbols == ZRL] = _ZRL_ZEROS
    return adv


def value_to_bits(values: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """Extra bits of nonzero values in one's-complement convention (JPEG F.1.2.1).

    Parameters
    ----------
    values : ndarray of int, shape (n,)
        Nonzero values, ``|v| <= MAX_MAGNITUDE``.
    sizes : ndarray of uint8, shape (n,)
        ``size_category(values)``.

    Returns
    -------
    ndarray, uint32, shape (n,)
        ``v`` for ``v > 0``, ``v + 2**s - 1`` for ``v < 0`` (top bit 0 marks negatives).
    """
    v = np.asarray(values).astype(np.int64, copy=False)
    mask = (np.int64(1) << sizes.astype(np.int64)) - 1
    # v < 0: (v - 1) mod 2**s == v + 2**s - 1, because -(2**s - 1) <= v <= -1.
    return ((v + (v >> 63)) & mask).astype(np.uint32)


def bits_to_value(bits: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """Inverse of :func:`value_to_bits` (int64; 0 where ``sizes == 0``).

    ``bits`` (any unsigned or signed int array, ``< 2**sizes``) below
    ``2**(s-1)`` encode the negative value ``bits - (2**s - 1)``.
    """
    b = np.asarray(bits).astype(np.int64)
    mask = (np.int64(1) << np.asarray(sizes).astype(np.int64)) - 1
    return np.where(b <= (mask >> 1), b - mask, b)


def check_rows(rows: np.ndarray) -> np.ndarray:
    """Validate a batch of coefficient rows and return it as an ndarray (no copy).

    Raises
    ------
    CvrInputError
        If ``rows`` is not a 2-D integer array with at least one column, or a
        value exceeds ``MAX_MAGNITUDE`` in magnitude.
    """
    rows = np.asarray(rows)
    if rows.ndim != 2:
        raise CvrInputError(f"rows must be a 2-D array (B, L), got shape {rows.shape}")
    if not np.issubdtype(rows.dtype, np.integer):
        raise CvrInputError(f"rows must be an integer array, got dtype {rows.dtype}")
    if rows.shape[1] < 1:
        raise CvrInputError("rows must have at least one column (row_length >= 1)")
    if rows.size:
        lo, hi = int(rows.min()), int(rows.max())
        if lo < -MAX_MAGNITUDE or hi > MAX_MAGNITUDE:
            raise CvrInputError(
                f"coefficients must lie in [-{MAX_MAGNITUDE}, {MAX_MAGNITUDE}], "
                f"got range [{lo}, {hi}]; use a coarser quantization step"
            )
    return rows


def tokenize_rows(rows: np.ndarray) -> Tokens:
    """Run-length tokens of every row, computed for all rows at once.

    Parameters
    ----------
    rows : ndarray of int, shape (B, L)
        Quantized coefficients in zig-zag order, ``|v| <= MAX_MAGNITUDE``, ``L >= 1``.

    Returns
    -------
    Tokens
        Tokens of row 0, then row 1, ...  Each nonzero at column ``c`` whose
        predecessor nonzero in the row (or the row start) leaves a gap of ``g``
        zeros becomes ``g // 16`` ``ZRL`` tokens and one ``(g % 16, s)`` token;
        a row whose last column is zero ends with ``EOB``.

    Raises
    ------
    CvrInputError
        On a non-integer, non-2-D or out-of-range input.
    """
    rows = check_rows(rows)
    n_rows, length = rows.shape
    flat = rows.reshape(-1)
    where = np.flatnonzero(flat)  # sorted by row, then column
    nz_per_row = np.count_nonzero(rows, axis=1)
    first = np.cumsum(nz_per_row) - nz_per_row  # index of each row's first nonzero
    busy = nz_per_row > 0
    first_busy = first[busy]
    gap = np.empty_like(where)  # zeros before each nonzero
    gap[1:] = where[1:] - where[:-1] - 1
    gap[first_busy] = where[first_busy] - np.flatnonzero(busy) * length
    n_zrl = gap >> 4  # gap // 16
    run = gap & MAX_RUN
    values = flat[where]
    sizes = size_category(values)

    # Token index just after each nonzero's value token, not counting EOBs.
    nz_end = np.cumsum(n_zrl + 1)
    nz_tokens = np.zeros(n_rows, dtype=np.int64)
    nz_tokens[busy] = nz_end[first_busy + nz_per_row[busy] - 1]
    nz_tokens[busy] -= np.concatenate([[0], nz_tokens[busy][:-1]])
    has_eob = rows[:, -1] == 0
    row_counts = nz_tokens + has_eob
    row_end = np.cumsum(row_counts)  # exclusive end of each row's tokens
    eob_before = np.cumsum(has_eob) - has_eob  # EOBs in the rows before each row

    n_tokens = int(row_end[-1]) if n_rows else 0
    symbols = np.full(n_tokens, ZRL, dtype=np.uint16)  # the gaps left are exactly the ZRLs
    extra = np.zeros(n_tokens, dtype=np.uint32)
    value_at = nz_end - 1 + np.repeat(eob_before, nz_per_row)
    symbols[value_at] = (run.astype(np.uint16) << _SIZE_BITS) | sizes
    extra[value_at] = value_to_bits(values, sizes)
    symbols[row_end[has_eob] - 1] = EOB
    return Tokens(symbols=symbols, extra=extra, row_counts=row_counts)


def detokenize_rows(tokens: Tokens, row_length: int) -> np.ndarray:
    """Rebuild the rows from their tokens (the inverse of :func:`tokenize_rows`).

    Vectorized over all tokens (the token boundaries are known here; the
    bit-stream decoder in ``core.codec.entropy`` has to find them lane by lane).

    Parameters
    ----------
    tokens : Tokens
        Tokens of ``B`` rows.
    row_length : int
        ``L``.

    Returns
    -------
    ndarray, int64, shape (B, L)

    Raises
    ------
    CvrFormatError
        If a row's tokens overrun ``row_length``, use an unused symbol, continue
        after ``EOB``, or end early without ``EOB``.
    """
    sym = np.asarray(tokens.symbols)
    counts = np.asarray(tokens.row_counts, dtype=np.int64)
    n_rows = counts.size
    if int(counts.sum()) != sym.size or (counts < 0).any():
        raise CvrFormatError("token row counts do not add up to the number of tokens")
    if not valid_symbol_mask()[sym].all():
        raise CvrFormatError("token stream uses an undefined symbol")
    row_of = np.repeat(np.arange(n_rows), counts)
    adv = symbol_advance(sym).astype(np.int64)
    end_pos = np.cumsum(adv)
    starts = np.cumsum(counts) - counts
    row_base = np.zeros(n_rows, dtype=np.int64)
    nonempty = counts > 0
    row_base[nonempty] = (end_pos - adv)[starts[nonempty]]
    pos = end_pos - row_base[row_of]  # position after each token, within its row
    is_eob = sym == EOB
    last = np.zeros(sym.size, dtype=bool)
    last[starts[nonempty] + counts[nonempty] - 1] = True
    if (is_eob & ~last).any():
        raise CvrFormatError("a row's tokens continue after its EOB")
    if (pos > row_length).any():
        raise CvrFormatError(f"a row's tokens overrun row_length={row_length}")
    final = np.zeros(n_rows, dtype=np.int64)
    final[nonempty] = pos[last]
    ended = np.zeros(n_rows, dtype=bool)
    ended[nonempty] = is_eob[last]
    if not (ended | (final == row_length)).all():
        raise CvrFormatError("a row's tokens stop before row_length without EOB")
    out = np.zeros((n_rows, row_length), dtype=np.int64)
    val = symbol_size(sym) > 0
    sizes = symbol_size(sym[val])
    out[row_of[val], pos[val] - 1] = bits_to_value(tokens.extra[val], sizes)
    return out
