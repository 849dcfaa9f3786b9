"""Length-limited canonical Huffman codes (core.codec.huffman)."""

import heapq
import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.codec.huffman import MAX_CODE_LENGTH, HuffmanTable, code_lengths
from core.errors import CvrFormatError, CvrInputError


def heap_huffman_lengths(freqs):
    """Unbounded Huffman code lengths by the textbook heap construction (independent oracle)."""
    used = [i for i, f in enumerate(freqs) if f > 0]
    lengths = [0] * len(freqs)
    if len(used) == 1:
        lengths[used[0]] = 1
        return lengths
    heap = [(int(freqs[i]), k, [i]) for k, i in enumerate(used)]
    heapq.heapify(heap)
    tie = len(heap)
    while len(heap) > 1:
        fa, _, a = heapq.heappop(heap)
        fb, _, b = heapq.heappop(heap)
        for i in a + b:
            lengths[i] += 1
        heapq.heappush(heap, (fa + fb, tie, a + b))
        tie += 1
    return lengths


def cost(freqs, lengths):
    return sum(int(f) * int(l) for f, l in zip(freqs, lengths, strict=True))


def kraft_ok(lengths, exact=False):
    l = np.asarray(lengths, dtype=np.int64)
    num = int(np.sum(np.int64(1) << (MAX_CODE_LENGTH - l[l > 0])))
    return num == 1 << MAX_CODE_LENGTH if exact else num <= 1 << MAX_CODE_LENGTH


def code_strings(table):
    coded = np.flatnonzero(table.lengths)
    return {int(s): format(int(table.codes[s]), f"0{int(table.lengths[s])}b") for s in coded}


def assert_prefix_free(table):
    words = sorted(code_strings(table).values())
    for a, b in itertools.pairwise(words):
        assert not b.startswith(a), (a, b)


def test_single_symbol_gets_one_bit():
    lengths = code_lengths(np.array([0, 0, 5, 0]))
    assert lengths.tolist() == [0, 0, 1, 0]
    t = HuffmanTable(lengths)
    assert t.codes[2] == 0
    sym, ln = t.decode_lut()
    assert sym.tolist() == [2, -1] and ln.tolist() == [1, 0]


def test_two_symbols():
    assert code_lengths(np.array([1, 10**12])).tolist() == [1, 1]
    assert code_lengths(np.array([0, 3, 0, 3])).tolist() == [0, 1, 0, 1]


def test_all_zero_frequencies():
    assert code_lengths(np.zeros(4, dtype=np.int64)).tolist() == [0, 0, 0, 0]
    with pytest.raises(CvrInputError, match="zero"):
        HuffmanTable.from_frequencies(np.zeros(4, dtype=np.int64))


@pytest.mark.parametrize("n", [20, 40, 60, 90])
def test_fibonacci_frequencies_respect_the_bound(n):
    fib = [1, 1]
    while len(fib) < n:
        fib.append(fib[-1] + fib[-2])
    freqs = np.array(fib, dtype=np.int64)
    unbounded = heap_huffman_lengths(freqs)
    assert max(unbounded) == n - 1  # the pathological case: a maximally skewed tree
    for bound in (MAX_CODE_LENGTH, 10, 7):
        if n > 1 << bound:
            continue
        lengths = code_lengths(freqs, bound)
        assert lengths.max() <= bound
        assert kraft_ok(lengths, exact=True)
        assert cost(freqs, lengths) >= cost(freqs, unbounded)
        # monotone: more frequent symbols never get longer codes
        assert (np.diff(lengths.astype(int)) <= 0).all()


def test_bound_forces_flat_code():
    lengths = code_lengths(np.arange(1, 17, dtype=np.int64) ** 4, max_length=4)
    assert lengths.tolist() == [4] * 16
    with pytest.raises(CvrInputError, match="cannot all get codes"):
        code_lengths(np.ones(17, dtype=np.int64), max_length=4)


def brute_force_best_cost(freqs, bound):
    best = None
    for ls in itertools.product(range(1, bound + 1), repeat=len(freqs)):
        if sum(2.0**-l for l in ls) <= 1.0:
            c = cost(freqs, ls)
            best = c if best is None else min(best, c)
    return best


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.integers(1, 1000), min_size=2, max_size=6),
    st.integers(2, 4),
)
def test_length_limited_optimal_vs_brute_force(freqs, bound):
    if len(freqs) > 1 << bound:
        return
    lengths = code_lengths(np.array(freqs, dtype=np.int64), bound)
    assert lengths.max() <= bound
    assert cost(freqs, lengths) == brute_force_best_cost(freqs, bound)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.integers(0, 10**6), min_size=1, max_size=60))
def test_matches_heap_huffman_when_bound_inactive(freqs):
    if not any(freqs):
        return
    oracle = heap_huffman_lengths(freqs)
    lengths = code_lengths(np.array(freqs, dtype=np.int64))
    assert lengths.max() <= MAX_CODE_LENGTH
    assert (lengths > 0).tolist() == [f > 0 for f in freqs]
    if max(oracle) <= MAX_CODE_LENGTH:
        assert cost(freqs, lengths) == cost(freqs, oracle)
    assert kraft_ok(lengths, exact=sum(f > 0 for f in freqs) >= 2)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 2**40), min_size=1, max_size=300))
def test_canonical_prefix_free_and_serializable(freqs):
    if not any(freqs):
        return
    t = HuffmanTable.from_frequencies(np.array(freqs, dtype=np.int64))
    assert_prefix_free(t)
    # canonical: sorted by (length, symbol), left-aligned codes increase by
    # exactly the previous code's Kraft weight, starting at 0
    coded = np.flatnonzero(t.lengths)
    order = coded[np.lexsort((coded, t.lengths[coded]))]
    l = t.lengths[order].astype(np.int64)
    left = t.codes[order].astype(np.int64) << (MAX_CODE_LENGTH - l)
    assert left[0] == 0
    assert (np.diff(left) == (np.int64(1) << (MAX_CODE_LENGTH - l[:-1]))).all()
    assert (t.codes[order] < (np.int64(1) << l)).all()
    # round trip through bytes
    b = t.to_bytes()
    assert len(b) == 3 + (len(freqs) + 7) // 8 + (coded.size + 1) // 2
    assert HuffmanTable.from_bytes(b) == t


def test_decode_lut_finds_every_code():
    rng = np.random.default_rng(1)
    t = HuffmanTable.from_frequencies(rng.integers(0, 50, 512))
    sym, ln = t.decode_lut()
    peek = t.max_length
    assert sym.size == 1 << peek
    for s, word in code_strings(t).items():
        start = int(word, 2) << (peek - len(word))
        span = 1 << (peek - len(word))
        assert (sym[start : start + span] == s).all()
        assert (ln[start : start + span] == len(word)).all()
    assert (sym >= 0).all()  # complete code: no invalid entries


def test_incomplete_code_has_invalid_lut_entries():
    t = HuffmanTable(np.array([1, 2, 0], dtype=np.uint8))  # Kraft 3/4
    sym, ln = t.decode_lut()
    assert sym.tolist() == [0, 0, 1, -1] and ln.tolist() == [1, 1, 2, 0]
    assert HuffmanTable.from_bytes(t.to_bytes()) == t


def test_constructor_validation():
    with pytest.raises(CvrInputError, match="Kraft"):
        HuffmanTable(np.array([1, 1, 1], dtype=np.uint8))
    with pytest.raises(CvrInputError, match="longer"):
        HuffmanTable(np.array([17, 1], dtype=np.uint8))
    with pytest.raises(CvrInputError, match="no symbol"):
        HuffmanTable(np.zeros(3, dtype=np.uint8))
    with pytest.raises(CvrInputError):
        HuffmanTable(np.array([-1, 1]))


def test_from_bytes_rejects_corruption():
    t = HuffmanTable.from_frequencies(np.array([5, 0, 3, 1, 1, 0, 0, 9, 2]))
    good = t.to_bytes()
    assert HuffmanTable.from_bytes(bytearray(good)) == t
    assert HuffmanTable.from_bytes(np.frombuffer(good, np.uint8)) == t
    bad = {
        "truncated": good[:-1],
        "header only": good[:2],
        "extra byte": good + b"\0",
        "version": b"\x07" + good[1:],
        "empty alphabet": b"\x01\x00\x00",
    }
    for name, blob in bad.items():
        with pytest.raises(CvrFormatError):
            HuffmanTable.from_bytes(blob)
        assert name
    # every symbol of a 2-symbol alphabet at length 1 plus a third: Kraft > 1
    over = HuffmanTable(np.array([1, 1, 0], dtype=np.uint8)).to_bytes()
    over = over[:3] + bytes([0b11100000]) + bytes([0x00, 0x00])
    with pytest.raises(CvrFormatError, match="Kraft"):
        HuffmanTable.from_bytes(over)
    # no coded symbol
    with pytest.raises(CvrFormatError, match="no symbol"):
        HuffmanTable.from_bytes(b"\x01\x00\x03\x00")
    # nonzero bitmap padding (alphabet of 3, bit 3 set)
    with pytest.raises(CvrFormatError, match="padding"):
        HuffmanTable.from_bytes(b"\x01\x00\x03\xf0\x00\x00")


def test_from_bytes_random_garbage_never_crashes():
    rng = np.random.default_rng(7)
    good = HuffmanTable.from_frequencies(rng.integers(0, 9, 512)).to_bytes()
    for _ in range(300):
        blob = bytearray(good)
        for i in rng.integers(0, len(blob), rng.integers(1, 4)):
            blob[i] = int(rng.integers(0, 256))
        try:
            t = HuffmanTable.from_bytes(bytes(blob))
        except CvrFormatError:
            continue
        assert t.max_length <= MAX_CODE_LENGTH and kraft_ok(t.lengths)


def test_input_validation():
    with pytest.raises(CvrInputError):
        code_lengths(np.array([1.5, 2.0]))
    with pytest.raises(CvrInputError):
        code_lengths(np.array([1, -2]))
    with pytest.raises(CvrInputError):
        code_lengths(np.array([1, 2]), max_length=17)
