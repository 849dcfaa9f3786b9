"""Length-limited canonical Huffman codes (the Huffman half of Section 2's entropy coder).

Section 2 sends the run-length tokens of the zig-zag ordered coefficients
``F^Q(u, v, w)`` (Equation 2) through a Huffman coder, as JPEG does.  Here:

* :func:`code_lengths` computes optimal code lengths bounded by
  ``max_length`` with the package-merge algorithm (Larmore & Hirschberg,
  1990), vectorized per level: ``max_length`` NumPy passes over at most
  ``2n`` items.  When the bound is inactive the result has the same total cost
  as an unbounded Huffman code.
* :class:`HuffmanTable` holds only the code length of every symbol; the
  codes are *canonical* (sorted by ``(length, symbol)``, consecutive
  integers within a length), so lengths alone define them.  It serializes to
  a compact byte string and builds the ``2**max_length`` lookup tables the
  multi-lane decoder uses.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..errors import CvrFormatError, CvrInputError

__all__ = ["MAX_CODE_LENGTH", "code_lengths", "HuffmanTable"]

MAX_CODE_LENGTH = 16
"""Longest code any table may use, in bits (as in JPEG)."""

_FORMAT_VERSION = 1


def code_lengths(frequencies: np.ndarray, max_length: int = MAX_CODE_LENGTH) -> np.ndarray:
    """Optimal prefix-code lengths with every length ``<= max_length`` (package-merge).

    Parameters
    ----------
    frequencies : ndarray of int, shape (n,)
        Non-negative symbol counts; symbols with count 0 get no code.
    max_length : int
        Bound on the code length, ``1 <= max_length <= MAX_CODE_LENGTH``.

    Returns
    -------
    ndarray, uint8, shape (n,)
        Code length of each symbol (0 for unused symbols).  With ``m >= 2``
        used symbols the Kraft sum is exactly 1; a single used symbol gets
        length 1 (so it still has a one-bit code).

    Raises
    ------
    CvrInputError
        If the frequencies are negative or not integers, ``max_length`` is out
        of range, or ``2**max_length`` is smaller than the number of used symbols.
    """
    freqs = np.asarray(frequencies)
    if freqs.ndim != 1 or not np.issubdtype(freqs.dtype, np.integer):
        raise CvrInputError(f"frequencies must be a 1-D integer array, got {freqs.dtype}")
    if (freqs < 0).any():
        raise CvrInputError("frequencies must be non-negative")
    if not 1 <= max_length <= MAX_CODE_LENGTH:
        raise CvrInputError(f"max_length must be in 1..{MAX_CODE_LENGTH}, got {max_length}")
    lengths = np.zeros(freqs.size, dtype=np.uint8)
    used = np.flatnonzero(freqs)
    m = used.size
    if m == 0:
        return lengths
    if m == 1:
        lengths[used] = 1
        return lengths
    if m > (1 << max_length):
        raise CvrInputError(f"{m} symbols cannot all get codes of at most {max_length} bits")
    order = np.argsort(freqs[used], kind="stable")
    leaves = freqs[used][order].astype(np.int64)

    # Forward pass: the list at level L is the leaves; the list at level j < L
    # merges the leaves with the packages (pairs) of the level-(j+1) list.
    # Only whether each item is a package matters for the backward pass.
    is_package = []
    items = leaves
    for _ in range(max_length - 1):
        n_pairs = items.size // 2
        packages = items[: 2 * n_pairs : 2] + items[1 : 2 * n_pairs : 2]
        merged = np.concatenate([leaves, packages])
        idx = np.argsort(merged, kind="stable")  # leaves first on ties
        is_package.append(idx >= m)
        items = merged[idx]
    is_package.reverse()  # now is_package[k] describes the list at level k + 1

    # Backward pass: take the 2m - 2 cheapest items at level 1; the packages
    # among the first c items of a level are made of the first 2 * (#packages)
    # items of the next level.  The selected leaves of a level are the lightest
    # ones, and a leaf's code length is the number of levels selecting it.
    depth = np.zeros(m, dtype=np.int64)
    take = 2 * m - 2
    for flags in is_package:
        chosen = flags[:take]
        n_pack = int(chosen.sum())
        depth[: take - n_pack] += 1
        take = 2 * n_pack
    depth[:take] += 1  # level L holds only leaves
    lengths[used[order]] = depth
    return lengths


def _kraft_numerator(lengths: np.ndarray) -> int:
    """``sum(2**(MAX_CODE_LENGTH - l))`` over coded symbols (Kraft sum times 2**MAX)."""
    l = lengths[lengths > 0].astype(np.int64)
    return int(np.sum(np.int64(1) << (MAX_CODE_LENGTH - l)))


def _length_problem(lengths: np.ndarray) -> str | None:
    """Why ``lengths`` cannot define a decodable prefix code, or None if it can."""
    if lengths.ndim != 1 or lengths.size == 0:
        return "the code-length table is empty"
    if lengths.size > 0xFFFF:
        return f"the alphabet has {lengths.size} symbols (at most 65535)"
    if int(lengths.max()) > MAX_CODE_LENGTH:
        return f"a code is longer than {MAX_CODE_LENGTH} bits"
    if not (lengths > 0).any():
        return "no symbol has a code"
    if _kraft_numerator(lengths) > (1 << MAX_CODE_LENGTH):
        return "the code lengths violate the Kraft inequality (not a prefix code)"
    return None


@dataclass(frozen=True, eq=False)
class HuffmanTable:
    """A canonical Huffman code, given by the code length of every symbol.

    Attributes
    ----------
    lengths : ndarray, uint8, shape (n_symbols,)
        Code length in bits of each symbol, 0 for symbols without a code;
        ``<= MAX_CODE_LENGTH`` and with Kraft sum ``sum(2**-l) <= 1``.
    """

    lengths: np.ndarray

    def __post_init__(self) -> None:
        lengths = np.asarray(self.lengths)
        if not np.issubdtype(lengths.dtype, np.integer) or (lengths < 0).any():
            raise CvrInputError("code lengths must be non-negative integers")
        lengths = lengths.astype(np.uint8)
        problem = _length_problem(lengths)
        if problem is not None:
            raise CvrInputError(f"invalid Huffman table: {problem}")
        lengths.flags.writeable = False
        object.__setattr__(self, "lengths", lengths)

    @classmethod
    def from_frequencies(
        cls, frequencies: np.ndarray, max_length: int = MAX_CODE_LENGTH
    ) -> HuffmanTable:
        """Optimal table for the symbol counts ``frequencies`` (int, shape (n,)).

        See :func:`code_lengths`.  Raises CvrInputError if every count is zero.
        """
        lengths = code_lengths(frequencies, max_length)
        if not lengths.any():
            raise CvrInputError("cannot build a Huffman table: every frequency is zero")
        return cls(lengths)

    @property
    def n_symbols(self) -> int:
        """Alphabet size ``n`` (including symbols without a code)."""
        return int(self.lengths.size)

    @property
    def max_length(self) -> int:
        """Longest code length in this table (bits)."""
        return int(self.lengths.max())

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, HuffmanTable):
            return NotImplemented
        return np.array_equal(self.lengths, other.lengths)

    def __hash__(self) -> int:
        return hash(self.lengths.tobytes())

    @cached_property
    def _canonical_order(self) -> np.ndarray:
        """Coded symbols sorted by (length, symbol): int64, shape (m,)."""
        coded = np.flatnonzero(self.lengths)
        return coded[np.argsort(self.lengths[coded], kind="stable")]

    @cached_property
    def codes(self) -> np.ndarray:
        """Canonical code of every symbol, right-aligned in ``lengths[i]`` bits.

        Returns
        -------
        ndarray, uint32, shape (n_symbols,)
            0 for symbols without a code.  Code ``k`` (in canonical order) is
            the cumulative Kraft sum of codes ``0..k-1``, truncated to its length,
            which is the usual "increment, then shift left" rule.
        """
        order = self._canonical_order
        l = self.lengths[order].astype(np.int64)
        span = np.int64(1) << (MAX_CODE_LENGTH - l)  # left-aligned width of each code
        left = np.cumsum(span) - span
        codes = np.zeros(self.n_symbols, dtype=np.uint32)
        codes[order] = (left >> (MAX_CODE_LENGTH - l)).astype(np.uint32)
        codes.flags.writeable = False
        return codes

    def decode_lut(self, peek_bits: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Lookup tables indexed by the next ``peek_bits`` bits of a stream.

        Parameters
        ----------
        peek_bits : int, optional
            Number of bits peeked, ``>= max_length`` (default ``max_length``).

        Returns
        -------
        symbol : ndarray, int32, shape (2**peek_bits,)
            Symbol whose code prefixes the peeked bits, -1 where no code does
            (only possible when the Kraft sum is below 1).
        length : ndarray, uint8, shape (2**peek_bits,)
            Its code length in bits, 0 where invalid.
        """
        peek = self.max_length if peek_bits is None else int(peek_bits)
        if not self.max_length <= peek <= MAX_CODE_LENGTH:
            raise CvrInputError(f"peek_bits must be in {self.max_length}..{MAX_CODE_LENGTH}")
        order = self._canonical_order
        l = self.lengths[order].astype(np.int64)
        reps = np.int64(1) << (peek - l)  # canonical codes fill the table in order
        size = 1 << peek
        symbol = np.full(size, -1, dtype=np.int32)
        length = np.zeros(size, dtype=np.uint8)
        filled = int(reps.sum())
        symbol[:filled] = np.repeat(order.astype(np.int32), reps)
        length[:filled] = np.repeat(l.astype(np.uint8), reps)
        return symbol, length

    def to_bytes(self) -> bytes:
        """Compact serialization.

        Layout: 1 byte version, 2 bytes ``n_symbols`` (big-endian), a bitmap
        of coded symbols (``ceil(n/8)`` bytes, MSB first), then one nibble
        ``length - 1`` per coded symbol in symbol order (high nibble first,
        zero-padded to a byte).  A 512-symbol table with ``m`` coded symbols
        takes ``67 + ceil(m/2)`` bytes.
        """
        n = self.n_symbols
        coded = self.lengths > 0
        nib = (self.lengths[coded].astype(np.uint8) - 1) & 0x0F
        if nib.size % 2:
            nib = np.append(nib, np.uint8(0))
        packed = (nib[0::2] << 4) | nib[1::2]
        head = bytes([_FORMAT_VERSION, n >> 8, n & 0xFF])
        return head + np.packbits(coded).tobytes() + packed.astype(np.uint8).tobytes()

    @classmethod
    def from_bytes(cls, data: bytes | bytearray | memoryview | np.ndarray) -> HuffmanTable:
        """Parse :meth:`to_bytes` output, validating it.

        Raises
        ------
        CvrFormatError
            On a wrong version, a wrong size, nonzero padding, no coded
            symbol, or lengths violating the Kraft inequality.
        """
        buf = np.frombuffer(bytes(data), dtype=np.uint8)
        if buf.size < 3:
            raise CvrFormatError("Huffman table is truncated (shorter than its 3-byte header)")
        if buf[0] != _FORMAT_VERSION:
            raise CvrFormatError(f"unknown Huffman table version {int(buf[0])}")
        n = (int(buf[1]) << 8) | int(buf[2])
        if n == 0:
            raise CvrFormatError("Huffman table has an empty alphabet")
        n_map = (n + 7) // 8
        if buf.size < 3 + n_map:
            raise CvrFormatError("Huffman table is truncated inside its symbol bitmap")
        bits = np.unpackbits(buf[3 : 3 + n_map])
        if bits[n:].any():
            raise CvrFormatError("Huffman table bitmap has nonzero padding bits")
        coded = bits[:n].astype(bool)
        m = int(coded.sum())
        if m == 0:
            raise CvrFormatError("Huffman table codes no symbol, nothing can be decoded")
        n_nib = (m + 1) // 2
        if buf.size != 3 + n_map + n_nib:
            raise CvrFormatError(
                f"Huffman table has {buf.size} bytes, expected {3 + n_map + n_nib}"
            )
        packed = buf[3 + n_map :]
        nib = np.empty(2 * n_nib, dtype=np.uint8)
        nib[0::2] = packed >> 4
        nib[1::2] = packed & 0x0F
        if m % 2 and nib[-1]:
            raise CvrFormatError("Huffman table has a nonzero padding nibble")
        lengths = np.zeros(n, dtype=np.uint8)
        lengths[coded] = nib[:m] + 1
        problem = _length_problem(lengths)
        if problem is not None:
            raise CvrFormatError(f"corrupt Huffman table: {problem}")
        return cls(lengths)
