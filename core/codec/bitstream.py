"""Vectorized MSB-first bit packing and 64-bit window peeking.

The entropy coder (Section 2's "bit compaction/expansion") writes variable
length fields back to back, most significant bit first, and reads them back
with random access.  Both directions work on whole arrays of fields:

* :func:`pack_bits` places field ``i`` (``nbits[i]`` bits of ``values[i]``)
  at bit offset ``sum(nbits[:i])``.  A field of up to 64 bits touches at most
  two 64-bit words, so the writer shifts each field into its word (and the
  spill-over into the next word) and ORs the fields of each word together with
  one ``bitwise_or.reduceat``: O(T) work, no per-bit arrays.
* :func:`peek_windows` returns, for any number of bit positions at once, the 64
  stream bits starting there as a left-aligned ``uint64``, assembled from two
  big-endian words.
"""

from __future__ import annotations

import numpy as np

from ..errors import CvrInputError

__all__ = [
    "pack_bits",
    "concat_bits",
    "payload_words",
    "peek_windows",
    "payload_windows",
    "peek_windows16",
]

_U64 = np.uint64


def pack_bits(values: np.ndarray, nbits: np.ndarray) -> tuple[np.ndarray, int]:
    """Concatenate bit fields MSB-first into bytes.

    Parameters
    ----------
    values : ndarray of uint64, shape (T,)
        Field contents, right-aligned (bits above ``nbits[i]`` are ignored).
    nbits : ndarray of int, shape (T,)
        Field widths in bits, ``0 <= nbits <= 64``.

    Returns
    -------
    payload : ndarray, uint8, shape (ceil(total / 8),)
        The packed stream; the unused low bits of the last byte are zero.
    total : int
        Total number of bits, ``sum(nbits)``.
    """
    values = np.asarray(values).astype(_U64, copy=False)
    width = np.asarray(nbits)
    if values.shape != width.shape or values.ndim != 1:
        raise CvrInputError("values and nbits must be 1-D arrays of the same length")
    if width.size and (int(width.min()) < 0 or int(width.max()) > 64):
        raise CvrInputError("bit-field widths must lie in 0..64")
    width = width.astype(_U64)
    if width.size and not width.all():  # empty fields write nothing
        live = width > 0
        values, width = values[live], width[live]
    ends = np.cumsum(width)
    total = int(ends[-1]) if ends.size else 0
    n_words = (total + 63) // 64
    words = np.zeros(n_words + 1, dtype=_U64)
    if ends.size:
        start = ends - width
        word = (start >> _U64(6)).astype(np.intp)
        off = start & _U64(63)
        # Left-align each field (dropping any bits above its width), then shift
        # it to its offset in its first word; what falls off the right end
        # spills into the next word.
        aligned = values << (_U64(64) - width)
        head = aligned >> off
        seg = np.flatnonzero(word[1:] != word[:-1]) + 1
        seg = np.concatenate([np.zeros(1, dtype=seg.dtype), seg])  # fields sorted by word
        words[word[seg]] = np.bitwise_or.reduceat(head, seg)
        spill = np.flatnonzero(off + width > _U64(64))  # here off >= 1
        # At most one field spills into any word, so a plain |= is exact.
        words[word[spill] + 1] |= aligned[spill] << (_U64(64) - off[spill])
    payload = words[:n_words].astype(">u8").view(np.uint8)[: (total + 7) // 8]
    return payload.copy(), total


def concat_bits(parts: list[tuple[np.ndarray, int]]) -> tuple[np.ndarray, int]:
    """Join packed streams ``(payload, total_bits)`` back to back without byte alignment.

    The result is what :func:`pack_bits` gives for all the parts' fields in one call:
    each part's bytes are shifted right by the bit count written so far modulo 8 and the
    boundary bytes ORed.  O(total bytes), one vectorized shift per part.
    """
    total = sum(int(t) for _, t in parts)
    out = np.zeros((total + 7) // 8, dtype=np.uint8)
    pos = 0
    for payload, bits in parts:
        bits = int(bits)
        if bits == 0:
            continue
        p = np.asarray(payload, dtype=np.uint8)[: (bits + 7) // 8].astype(np.uint16)
        byte, sh = pos >> 3, pos & 7
        if sh == 0:
            out[byte : byte + p.size] = p
        else:
            out[byte : byte + p.size] |= (p >> sh).astype(np.uint8)
            spill = ((p << (8 - sh)) & 0xFF).astype(np.uint8)
            end = min(out.size, byte + 1 + p.size)
            out[byte + 1 : end] |= spill[: end - byte - 1]
        pos += bits
    return out, total


def payload_words(payload: np.ndarray) -> np.ndarray:
    """The payload as native ``uint64`` words (big-endian order of bytes), zero-padded.

    Parameters
    ----------
    payload : ndarray of uint8, shape (n,)

    Returns
    -------
    ndarray, uint64, shape (ceil(n / 8) + 2,)
        Word ``q`` holds stream bits ``64q .. 64q + 63``, first bit in the MSB.
        The two zero words at the end let :func:`peek_windows` read a full
        window at any bit position ``<= 8n``.
    """
    n_words = (payload.size + 7) // 8 + 2
    padded = np.zeros(n_words * 8, dtype=np.uint8)
    padded[: payload.size] = payload
    return padded.view(">u8").astype(_U64)


def peek_windows(words: np.ndarray, bitpos: np.ndarray) -> np.ndarray:
    """The 64 stream bits at each bit position, left-aligned.

    Parameters
    ----------
    words : ndarray of uint64
        From :func:`payload_words`.
    bitpos : ndarray of uint64, shape (A,)
        Bit positions, each ``< 64 * (words.size - 1)``.

    Returns
    -------
    ndarray, uint64, shape (A,)
        Bit ``bitpos[i] + j`` of the stream is bit ``63 - j`` of element ``i``.
    """
    q = (bitpos >> _U64(6)).view(np.int64)
    k = bitpos & _U64(63)
    # (w1 >> 1) >> (63 - k) is w1 >> (64 - k) without the undefined shift by 64.
    return (words[q] << k) | ((words[q + 1] >> _U64(1)) >> (_U64(63) - k))


#: :func:`payload_windows` keeps this many valid bits at any position (64 - 15).
WINDOW16_BITS = 49


def payload_windows(words: np.ndarray) -> np.ndarray:
    """The stream's 64-bit windows at every 16-bit step, for one-gather peeks.

    Parameters
    ----------
    words : ndarray of uint64
        From :func:`payload_words`.

    Returns
    -------
    ndarray, uint64, shape (4 (words.size - 1),)
        Element ``q`` holds stream bits ``16 q .. 16 q + 63``, first bit in the MSB (four
        times the payload's size in memory).
    """
    w0, w1 = words[:-1], words[1:]
    out = np.empty((w0.size, 4), dtype=_U64)
    out[:, 0] = w0
    for j in range(1, 4):
        out[:, j] = (w0 << _U64(16 * j)) | (w1 >> _U64(64 - 16 * j))
    return out.reshape(-1)


def peek_windows16(windows: np.ndarray, bitpos: np.ndarray) -> np.ndarray:
    """The stream bits at each bit position, left-aligned, from :func:`payload_windows`:
    the first :data:`WINDOW16_BITS` bits are valid (the rest are zero).  Positions past
    the windows read the last one (zeros past the payload), so a damaged stream cannot
    index outside them.

    Parameters
    ----------
    windows : ndarray of uint64
        From :func:`payload_windows`.
    bitpos : ndarray of uint64, shape (A,)

    Returns
    -------
    ndarray, uint64, shape (A,)
    """
    q = (bitpos >> _U64(4)).view(np.int64)
    return windows.take(q, mode="clip") << (bitpos & _U64(15))
