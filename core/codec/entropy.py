"""Lossless stage of Section 2: run-length + Huffman coding of coefficient rows.

Section 2 feeds each subcube's quantized coefficients ``F^Q(u, v, w)``
(Equation 2), in 3-D zig-zag order, into "an entropy encoder that in turn
consists of run-length coding and Huffman coding", noting that it "involves
only table look-up and bit compaction/expansion".  This module joins
``core.codec.rle`` (JPEG-style ``(run, size)`` tokens plus extra bits),
``core.codec.huffman`` (one global length-limited canonical code) and
``core.codec.bitstream`` (bit packing) into:

* :func:`encode_rows`: every row becomes one independent bit stream; the
  streams are concatenated without byte alignment, and their bit lengths are
  kept so any row can be found and decoded on its own.
* :func:`decode_rows`: decodes any subset of rows in parallel *lanes*.  Each
  Python iteration advances every unfinished lane by one token: peek the bits
  at its position (one gather from 64-bit windows at every 16-bit step,
  :func:`core.codec.bitstream.payload_windows`, or two from the payload's words),
  one gather from a ``2**max_length``-entry table that packs code length,
  size, run and write offset, extract the extra bits, scatter the value,
  advance.  Finished lanes are dropped at once; the streams are checked once,
  on where each lane finished, and a pass with any damage is decoded again
  checking every step, to name the row and the damage.  Lanes go in
  passes of ``_LANES_PER_PASS`` (8192) requested rows, so the iteration count
  is the largest token count of one row per pass, and the temporaries stay in
  cache (``benchmarks/bench_entropy.py`` times the decoder).

Stream of one row: for each token, its Huffman code (``lengths[symbol]``
bits) and then ``s`` extra bits (``core.codec.rle``), MSB first.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..errors import CvrFormatError, CvrInputError
from .bitstream import (
    WINDOW16_BITS,
    concat_bits,
    pack_bits,
    payload_windows,
    payload_words,
    peek_windows,
    peek_windows16,
)
from .huffman import HuffmanTable
from .rle import (
    EOB,
    NUM_SYMBOLS,
    Tokens,
    symbol_advance,
    symbol_size,
    tokenize_rows,
    valid_symbol_mask,
)

__all__ = [
    "EncodedRows",
    "encode_rows",
    "encode_token_parts",
    "join_encoded",
    "token_frequencies",
    "table_of_frequencies",
    "decode_rows",
    "bit_offsets_from_lengths",
]

_U64 = np.uint64


@dataclass(frozen=True, eq=False)
class EncodedRows:
    """Entropy-coded rows.

    Attributes
    ----------
    payload : ndarray, uint8, shape (ceil(sum(bit_lengths) / 8),)
        All row streams concatenated, bit-packed MSB first, zero-padded to a byte.
    bit_lengths : ndarray, uint64, shape (B,)
        Exact length in bits of each row's stream; row ``b`` starts at bit
        ``sum(bit_lengths[:b])`` (see :attr:`bit_offsets`).
    table : HuffmanTable
        The code of the ``core.codec.rle.NUM_SYMBOLS`` token symbols.
    row_length : int
        ``L``, the number of coefficients per row.
    """

    payload: np.ndarray
    bit_lengths: np.ndarray
    table: HuffmanTable
    row_length: int

    @property
    def n_rows(self) -> int:
        """Number of rows ``B``."""
        return int(self.bit_lengths.size)

    @property
    def bit_offsets(self) -> np.ndarray:
        """Start bit of each row's stream: uint64, shape (B,)."""
        return bit_offsets_from_lengths(self.bit_lengths)


def bit_offsets_from_lengths(bit_lengths: np.ndarray) -> np.ndarray:
    """Exclusive prefix sum of per-row bit lengths: uint64, shape (B,)."""
    lengths = np.asarray(bit_lengths).astype(_U64)
    offsets = np.zeros(lengths.size, dtype=_U64)
    np.cumsum(lengths[:-1], out=offsets[1:])
    return offsets


def encode_rows(rows: np.ndarray, table: HuffmanTable | None = None) -> EncodedRows:
    """Run-length + Huffman code every row; each row's stream is decodable alone.

    Parameters
    ----------
    rows : ndarray of int, shape (B, L)
        Quantized coefficients in zig-zag order (any integer dtype),
        ``|v| <= 2**31 - 1``, ``L >= 1``.
    table : HuffmanTable, optional
        Code to use (e.g. one shared by several calls).  By default the optimal
        length-limited code for these rows' tokens is built.

    Returns
    -------
    EncodedRows

    Raises
    ------
    CvrInputError
        On a bad ``rows`` array, or a ``table`` lacking a code the rows need.
    """
    return encode_token_parts([tokenize_rows(rows)], int(np.shape(rows)[1]), table)


def encode_token_parts(
    parts: list[Tokens], row_length: int, table: HuffmanTable | None = None
) -> EncodedRows:
    """Huffman code the run-length tokens of several batches of rows as one set of rows.

    ``parts`` are :func:`core.codec.rle.tokenize_rows` results of consecutive batches (for
    example the slabs of a volume too large to hold whole); the result is exactly
    :func:`encode_rows` of all their rows stacked: one table built from the summed token
    frequencies (unless ``table`` is given), every row's stream addressable alone.
    """
    if table is None:
        table = table_of_frequencies(token_frequencies(parts))
    elif table.n_symbols != NUM_SYMBOLS:
        raise CvrInputError(f"table has {table.n_symbols} symbols, expected {NUM_SYMBOLS}")
    packed, row_bits = [], []
    for tokens in parts:
        sym = tokens.symbols
        code_len = table.lengths[sym]
        if sym.size and not code_len.all():
            missing = np.unique(sym[code_len == 0])
            raise CvrInputError(
                f"the Huffman table has no code for token symbols {missing[:8].tolist()}; "
                "build the table from these rows (table=None)"
            )
        sizes = symbol_size(sym)
        fields = (table.codes[sym].astype(_U64) << sizes.astype(_U64)) | tokens.extra.astype(_U64)
        nbits = code_len.astype(np.int64) + sizes
        packed.append(pack_bits(fields, nbits))
        bits = np.zeros(tokens.row_counts.size, dtype=_U64)
        if sym.size:
            cum = np.cumsum(nbits)
            row_end = cum[np.cumsum(tokens.row_counts) - 1]
            bits[:] = np.diff(row_end, prepend=0)
        row_bits.append(bits)
    payload = packed[0][0] if len(packed) == 1 else concat_bits(packed)[0]
    lengths = np.concatenate(row_bits) if row_bits else np.zeros(0, dtype=_U64)
    return EncodedRows(payload=payload, bit_lengths=lengths, table=table, row_length=row_length)


def token_frequencies(parts: list[Tokens]) -> np.ndarray:
    """How often each of the ``NUM_SYMBOLS`` token symbols occurs in ``parts``: int64.  Sums
    of these over batches coded apart give the table :func:`encode_token_parts` builds
    for all of them together (:func:`table_of_frequencies`)."""
    freqs = np.zeros(NUM_SYMBOLS, dtype=np.int64)
    for t in parts:
        freqs += np.bincount(t.symbols, minlength=NUM_SYMBOLS)
    return freqs


def table_of_frequencies(freqs: np.ndarray) -> HuffmanTable:
    """The optimal length-limited table of symbol frequencies ``freqs`` (a valid table,
    coding the end of block, when there are none)."""
    freqs = np.array(freqs, dtype=np.int64)
    if not freqs.any():
        freqs[EOB] = 1  # no rows: keep the table valid and serializable
    return HuffmanTable.from_frequencies(freqs)


def join_encoded(parts: list[EncodedRows]) -> EncodedRows:
    """Rows of several :class:`EncodedRows` that share one table, as one set (in order)."""
    if not parts:
        raise CvrInputError("join_encoded needs at least one part")
    table, length = parts[0].table, parts[0].row_length
    for p in parts[1:]:
        if p.row_length != length or not np.array_equal(p.table.lengths, table.lengths):
            raise CvrInputError("join_encoded: the parts use different tables or row lengths")
    lengths = [np.asarray(p.bit_lengths, dtype=_U64) for p in parts]
    payload, _ = concat_bits(
        [(p.payload, int(b.sum())) for p, b in zip(parts, lengths, strict=True)]
    )
    return EncodedRows(
        payload=payload, bit_lengths=np.concatenate(lengths), table=table, row_length=length
    )


def _as_payload(payload: np.ndarray | bytes) -> np.ndarray:
    if isinstance(payload, bytes | bytearray | memoryview):
        return np.frombuffer(payload, dtype=np.uint8)
    arr = np.asarray(payload)
    if arr.dtype != np.uint8 or arr.ndim != 1:
        raise CvrInputError(f"payload must be bytes or a 1-D uint8 array, got {arr.dtype}")
    return arr


def _as_bits(a: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(a)
    if arr.ndim != 1 or not (np.issubdtype(arr.dtype, np.integer) or arr.size == 0):
        raise CvrInputError(f"{name} must be a 1-D integer array, got shape {arr.shape}")
    if arr.size and np.issubdtype(arr.dtype, np.signedinteger) and arr.min() < 0:
        raise CvrInputError(f"{name} must be non-negative")
    return arr.astype(_U64)


_INVALID = 1 << 31  # advance of an undefined code: larger than any row length
#: Row lengths stay below this; a token advances at most 16 past its position.
_MAX_ROW_LENGTH = 1 << 20
# advance of EOB: ends the row, and lands beyond any overrun (< _MAX_ROW_LENGTH + 16)
_EOB_ADVANCE = 1 << 24
_LANES_PER_PASS = 8192  # lanes decoded together: keeps the temporaries in cache
#: Payloads up to this size are peeked through :func:`core.codec.bitstream.payload_windows`
#: (four times their size in memory; one gather per peek instead of two).
WINDOWS_MAX_BYTES = 1 << 24


_LUT_CACHE: dict[bytes, tuple[np.ndarray, int]] = {}  # code lengths -> (lut, peek)
_LUT_CACHE_SIZE = 8


def _decoder_lut(table: HuffmanTable) -> tuple[np.ndarray, int]:
    """The decoder's lookup table over the next ``peek`` stream bits (cached per table:
    a renderer decodes one file in many batches, each of which would rebuild it).

    Returns
    -------
    lut : ndarray, uint64, shape (2**peek,)
        Everything one step needs about the token whose code starts with the
        peeked bits, packed so one gather fetches it: bits 0-7 the code length,
        8-15 the size ``s`` (number of extra bits), 16-23 the column offset from
        the current position where the token writes (``r`` for a value; ZRL
        and EOB write a 0 onto a column that is zero anyway), 32-63 the
        position advance (``r + 1``, 16 for ZRL, ``_EOB_ADVANCE`` for EOB, past any
        row's end, and ``_INVALID`` for bit patterns that start no code or an unused
        symbol).
    peek : int
        Number of bits peeked (the table's longest code).
    """
    if table.n_symbols != NUM_SYMBOLS:
        raise CvrFormatError(
            f"Huffman table has {table.n_symbols} symbols, the token alphabet has {NUM_SYMBOLS}"
        )
    key = table.lengths.tobytes()
    hit = _LUT_CACHE.get(key)
    if hit is None:
        if len(_LUT_CACHE) >= _LUT_CACHE_SIZE:
            _LUT_CACHE.clear()
        hit = _LUT_CACHE[key] = _build_lut(table)
    return hit


def _build_lut(table: HuffmanTable) -> tuple[np.ndarray, int]:
    symbol, length = table.decode_lut()
    ok = (symbol >= 0) & valid_symbol_mask()[np.maximum(symbol, 0)]
    safe = np.where(ok, symbol, EOB)
    size = symbol_size(safe).astype(_U64)
    advance = symbol_advance(safe).astype(_U64)
    write = np.where(advance > 0, advance - _U64(1), _U64(0))
    advance = np.where(safe == EOB, _U64(_EOB_ADVANCE), advance)
    advance = np.where(ok, advance, _U64(_INVALID))
    lut = (
        np.where(ok, length, 0).astype(_U64)
        | (size << _U64(8))
        | (write << _U64(16))
        | (advance << _U64(32))
    )
    lut.setflags(write=False)
    return lut, table.max_length


def _corrupt(reason: str, lane: int, offsets: np.ndarray, at_bit: int) -> CvrFormatError:
    return CvrFormatError(
        f"corrupt entropy stream of requested row {lane} (starts at bit {int(offsets[lane])}): "
        f"{reason} at bit {at_bit}"
    )


def decode_rows(
    payload: np.ndarray | bytes,
    bit_offsets: np.ndarray,
    table: HuffmanTable,
    row_length: int,
    bit_lengths: np.ndarray | None = None,
    words: np.ndarray | None = None,
    stop: int | None = None,
    windows: np.ndarray | None = None,
) -> np.ndarray:
    """Decode any subset of rows, all at once in parallel lanes.

    Parameters
    ----------
    payload : bytes or ndarray of uint8, shape (n,)
        ``EncodedRows.payload`` (or a file region holding it).
    bit_offsets : ndarray of int, shape (B',)
        Start bit of each requested row's stream, any rows in any order
        (repeats allowed).
    table : HuffmanTable
        The table the rows were encoded with.
    row_length : int
        ``L``.
    bit_lengths : ndarray of int, shape (B',), optional
        Exact stream lengths of the requested rows (``EncodedRows.bit_lengths``
        at the same rows).  When given, a stream must end exactly there;
        otherwise it must only stay inside the payload.
    words : ndarray of uint64, optional
        ``core.codec.bitstream.payload_words(payload)``, when the caller keeps it between
        calls (it costs a pass over the whole payload; so do ``windows``, which are
        then not made here unless given).
    stop : int, optional
        Decode each row only up to this many values: a lane stops at the first token that
        reaches position ``stop`` (the rest of its stream is not read), and the returned
        rows hold zeros from ``stop`` on.  The end-of-stream check then applies only to
        rows that end before ``stop``: damage past the stop goes unnoticed (a full decode,
        or :func:`core.codec.decode`, still finds it).
    windows : ndarray of uint64, optional
        ``core.codec.bitstream.payload_windows(words)``, when the caller keeps it (made here,
        when ``words`` is not given, for payloads up to :data:`WINDOWS_MAX_BYTES`;
        otherwise the lanes peek through ``words``).

    Returns
    -------
    ndarray, int32, shape (B', L)
        Row ``i`` is the row whose stream starts at ``bit_offsets[i]``.

    Raises
    ------
    CvrFormatError
        If a stream decodes an invalid code, writes past ``row_length``, runs
        past its bit length or the payload end, or (with ``bit_lengths``) ends
        early.  The message names the requested row.
    CvrInputError
        On arguments of the wrong type or shape.
    """
    buf = _as_payload(payload)
    offsets = _as_bits(bit_offsets, "bit_offsets")
    length = _row_length(row_length)
    lut, peek = _decoder_lut(table)
    n = offsets.size
    total_bits = 8 * buf.size
    ends = _stream_ends(offsets, bit_lengths, total_bits)
    own_words = words is None
    words = _payload_words(buf, words)
    limit = _stop_limit(stop, length)
    windows = _payload_windows(buf, words, windows, own_words, peek)
    streams = _Streams(words, windows, lut, peek, offsets, ends, total_bits)
    out = np.zeros((n, length), dtype=np.int32)
    for first in range(0, n, _LANES_PER_PASS):
        lanes = np.arange(first, min(n, first + _LANES_PER_PASS), dtype=np.int64)
        if _decode_lanes_fast(streams, lanes, out, limit):
            continue
        # something is wrong with a stream: decode the pass again, checking every step,
        # for the first damaged row and what is wrong with it
        out[lanes] = 0
        _decode_lanes(streams, lanes, out, limit)
    if limit < length:
        out[:, limit:] = 0  # the last token of a stopped lane may lie past the stop
    return out


def _row_length(row_length: int) -> int:
    """``row_length`` as an int in [1, _MAX_ROW_LENGTH); raises CvrInputError."""
    if isinstance(row_length, bool) or not isinstance(row_length, int | np.integer):
        raise CvrInputError(f"row_length must be an int, got {type(row_length).__name__}")
    length = int(row_length)
    if not 1 <= length < _MAX_ROW_LENGTH:
        raise CvrInputError(f"row_length must be in [1, {_MAX_ROW_LENGTH}), got {length}")
    return length


def _stream_ends(
    offsets: np.ndarray, bit_lengths: np.ndarray | None, total_bits: int
) -> np.ndarray | None:
    """End bit of each requested stream (``None`` without ``bit_lengths``), after checking
    that every stream starts, and with its length ends, inside the payload."""
    ends = None
    if bit_lengths is not None:
        lens = _as_bits(bit_lengths, "bit_lengths")
        if lens.shape != offsets.shape:
            raise CvrInputError(
                f"bit_lengths has shape {lens.shape}, bit_offsets has shape {offsets.shape}"
            )
        ends = offsets + lens
        over = np.flatnonzero((ends > _U64(total_bits)) | (ends < offsets))
        if over.size:
            j = int(over[0])
            raise _corrupt(
                "payload truncated: the stream ends after the payload", j, offsets, int(ends[j])
            )
    outside = np.flatnonzero(offsets > _U64(total_bits))
    if outside.size:
        raise _corrupt("offset lies past the payload end", int(outside[0]), offsets, total_bits)
    return ends


def _payload_words(buf: np.ndarray, words: np.ndarray | None) -> np.ndarray:
    """The caller's :func:`core.codec.bitstream.payload_words` (checked), or made here."""
    if words is None:
        return payload_words(buf)
    if words.dtype != _U64 or words.size != (buf.size + 7) // 8 + 2:
        raise CvrInputError("words must be payload_words(payload)")
    return words


def _stop_limit(stop: int | None, length: int) -> int:
    """The position at which a lane stops: ``stop`` (a positive int) or the row length."""
    if stop is not None and (
        isinstance(stop, bool) or not isinstance(stop, int | np.integer) or stop < 1
    ):
        raise CvrInputError(f"stop must be a positive int, got {stop!r}")
    return length if stop is None else min(int(stop), length)


def _payload_windows(
    buf: np.ndarray, words: np.ndarray, windows: np.ndarray | None, own_words: bool, peek: int
) -> np.ndarray | None:
    """The windows the lanes peek through (``None``: peek through ``words``): the caller's
    (checked), made here for a small payload whose words were made here too, and none when
    a code and its extra bits may not fit one window."""
    if windows is None and own_words and buf.size <= WINDOWS_MAX_BYTES:
        windows = payload_windows(words)  # (a caller that keeps the words peeks through them)
    elif windows is not None and (windows.dtype != _U64 or windows.size != 4 * (words.size - 1)):
        raise CvrInputError("windows must be payload_windows(payload_words(payload))")
    if peek + 31 > WINDOW16_BITS:  # a code and its extra bits must fit one window
        windows = None
    return windows


def _tokens(
    win: np.ndarray, lut: np.ndarray, to_peek: np.uint64
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One token per lane from its peeked bits ``win`` (uint64, left-aligned): the table
    entry (:func:`_decoder_lut`), the value (int64) and the bits it used (code + extra)."""
    byte = _U64(0xFF)
    entry = lut[(win >> to_peek).view(np.int64)]
    code_len = entry & byte
    size = (entry >> _U64(8)) & byte
    # (x >> 1) >> (63 - s) is x >> (64 - s), defined (and 0) for s == 0 too.
    extra = ((win << code_len) >> _U64(1)) >> (_U64(63) - size)
    # One's complement (core.codec.rle.bits_to_value): extra <= mask // 2 is negative.
    mask = (_U64(1) << size) - _U64(1)
    value = (extra - (extra <= (mask >> _U64(1))) * mask).view(np.int64)
    return entry, value, code_len + size


class _Streams(NamedTuple):
    """What every lane of :func:`decode_rows` reads: the payload as words (and, or ``None``,
    as :func:`core.codec.bitstream.payload_windows`), the decoder table and its peek width, each
    requested row's start bit and (or ``None``) end bit, and the payload's size in bits."""

    words: np.ndarray
    windows: np.ndarray | None
    lut: np.ndarray
    peek: int
    offsets: np.ndarray
    ends: np.ndarray | None
    total_bits: int


def _decode_lanes(
    streams: _Streams, lane: np.ndarray, out: np.ndarray, limit: int | None = None
) -> None:
    """Decode the requested rows ``lane`` (int64 indices into ``offsets``) into ``out``,
    checking every lane at every step: raises on the first damaged stream.

    One iteration per token: all unfinished lanes peek 64 bits, look up their
    token, write its value and advance; finished lanes are dropped, and so are lanes
    whose position reached ``limit`` (default: the row length).
    """
    words, _, lut, peek, offsets, ends, total_bits = streams
    length = out.shape[1]
    limit = length if limit is None else limit
    flat_out = out.reshape(-1)
    end = _U64(total_bits) if ends is None else ends[lane]
    base = lane * length  # flat index of each lane's row start
    bitpos = offsets[lane]
    pos = np.zeros(lane.size, dtype=np.int64)
    to_peek = _U64(64 - peek)
    byte = _U64(0xFF)
    while lane.size:
        win = peek_windows(words, bitpos)
        entry, value, used = _tokens(win, lut, to_peek)
        newbit = bitpos + used
        adv = (entry >> _U64(32)).view(np.int64)
        adv = np.where(adv == _EOB_ADVANCE, 0, adv)  # EOB: the row ends here
        newpos = pos + adv
        bad = (newpos > length) | (newbit > end)
        if bad.any():
            j = int(np.flatnonzero(bad)[0])
            if adv[j] == _INVALID:
                reason = "invalid Huffman code"
            elif newpos[j] > length:
                reason = f"coefficients run past row_length={length}"
            else:
                reason = "stream runs past its " + ("bit length" if ends is not None else "payload")
            raise _corrupt(reason, int(lane[j]), offsets, int(bitpos[j]))
        flat_out[base + pos + ((entry >> _U64(16)) & byte).view(np.int64)] = value
        done = (adv == 0) | (newpos == length)
        stopped = None
        if limit < length:
            stopped = newpos >= limit
            done |= stopped
        if done.any():
            if ends is not None:
                short = done & (newbit != end)
                if stopped is not None:
                    short &= ~stopped
                if short.any():
                    j = int(np.flatnonzero(short)[0])
                    raise _corrupt(
                        "row complete before its stream ends", int(lane[j]), offsets, int(newbit[j])
                    )
                end = end[~done]
            keep = ~done
            lane, base, newbit, newpos = lane[keep], base[keep], newbit[keep], newpos[keep]
        bitpos, pos = newbit, newpos


def _decode_lanes_fast(streams: _Streams, lane: np.ndarray, out: np.ndarray, limit: int) -> bool:
    """:func:`_decode_lanes` with the checks made once, on where each lane finished;
    ``False`` when a stream is damaged (the rows of ``lane`` then hold garbage; the caller
    decodes them again with :func:`_decode_lanes`, which names the row and the damage).

    A lane finishes when its position reaches ``limit``, which EOB (its advance is past any
    row), an invalid code (further still) and an overrun all do; every token of a damaged
    stream still advances, so it finishes within ``row_length`` steps as well.  Each lane's
    final position and bit position are kept, and after the loop a lane is sound when its
    last token was no invalid code, it did not run past the row, its stream did not run
    past its end (or the payload), and, when the bit lengths are known, a complete row
    (EOB or full) ends exactly at its stream's end: the checks :func:`_decode_lanes` makes
    at every step, on the final positions (both only grow).  Only damage writes outside a
    lane's row (still inside ``out``, or an ``IndexError``, also reported as damage).
    """
    words, windows, lut, peek, offsets, ends, total_bits = streams
    length = out.shape[1]
    flat_out = out.reshape(-1)
    first = int(lane[0]) if lane.size else 0
    fin_pos = np.zeros(lane.size, np.int64)  # per lane of the pass: final position
    fin_bit = np.zeros(lane.size, _U64)  # and final bit position
    slot = lane - first
    base = lane * length  # flat index of each lane's row start
    bitpos = offsets[lane]
    pos = np.zeros(lane.size, dtype=np.int64)
    to_peek = _U64(64 - peek)
    byte = _U64(0xFF)
    try:
        while slot.size:
            if windows is not None:
                win = peek_windows16(windows, bitpos)
            else:
                win = peek_windows(words, np.minimum(bitpos, _U64(total_bits)))
            entry, value, used = _tokens(win, lut, to_peek)
            # int32 before the scatter: a scatter of the rows' own type is the fast one
            value = value.astype(np.int32)
            newbit = bitpos + used
            newpos = pos + (entry >> _U64(32)).view(np.int64)
            flat_out[base + pos + ((entry >> _U64(16)) & byte).view(np.int64)] = value
            done = newpos >= limit
            if done.any():
                s_d = slot[done]
                fin_pos[s_d] = newpos[done]
                fin_bit[s_d] = newbit[done]
                keep = ~done
                slot, base, newbit, newpos = slot[keep], base[keep], newbit[keep], newpos[keep]
            bitpos, pos = newbit, newpos
    except IndexError:  # a damaged lane wrote past ``out``
        return False
    invalid = fin_pos >= _INVALID
    eob = (fin_pos >= _EOB_ADVANCE) & ~invalid
    if invalid.any() or ((fin_pos > length) & ~eob).any():
        return False
    end = _U64(total_bits) if ends is None else ends[lane]
    if (fin_bit > end).any():
        return False
    if ends is not None:
        # a complete row ends with its stream; a stopped one (limit) need not
        full = eob if limit < length else slice(None)
        if (fin_bit[full] != end[full]).any():
            return False
    return True
