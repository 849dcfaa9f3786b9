"""Run-length + Huffman coding of coefficient rows (core.codec.entropy, core.codec.bitstream)."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import core.codec.entropy as entropy
from core.codec.bitstream import (
    WINDOW16_BITS,
    pack_bits,
    payload_windows,
    payload_words,
    peek_windows,
    peek_windows16,
)
from core.codec.entropy import EncodedRows, bit_offsets_from_lengths, decode_rows, encode_rows
from core.codec.huffman import HuffmanTable
from core.codec.rle import EOB, MAX_MAGNITUDE, NUM_SYMBOLS, make_symbol, tokenize_rows
from core.errors import CvrFormatError, CvrInputError

ROOT = Path(__file__).resolve().parents[1]


def roundtrip(rows, with_lengths=True):
    enc = encode_rows(rows)
    assert isinstance(enc, EncodedRows)
    assert enc.payload.dtype == np.uint8 and enc.bit_lengths.dtype == np.uint64
    assert enc.bit_lengths.shape == (rows.shape[0],) and enc.row_length == rows.shape[1]
    total = int(enc.bit_lengths.sum())
    assert enc.payload.size == (total + 7) // 8
    lens = enc.bit_lengths if with_lengths else None
    out = decode_rows(enc.payload, enc.bit_offsets, enc.table, enc.row_length, lens)
    assert out.dtype == np.int32 and out.shape == rows.shape
    np.testing.assert_array_equal(out, rows)
    return enc


HAND_ROWS = {
    "all zeros": [0] * 40,
    "nonzero at the end": [0] * 39 + [3],
    "nonzero at the start": [-7] + [0] * 39,
    "max magnitude": [MAX_MAGNITUDE, -MAX_MAGNITUDE, 1 << 30, -(1 << 30)] + [0] * 36,
    "alternating signs": [(-1) ** k * (k + 1) for k in range(40)],
    "15 zeros": [1] + [0] * 15 + [2] + [0] * 23,
    "16 zeros": [1] + [0] * 16 + [2] + [0] * 22,
    "17 zeros": [1] + [0] * 17 + [2] + [0] * 21,
    "32 zeros": [1] + [0] * 32 + [2] + [0] * 6,
    "ZRL up to the end": [0] * 8 + [5] + [0] * 31,
    "only ones": [1] * 40,
}


@pytest.mark.parametrize("name", list(HAND_ROWS))
@pytest.mark.parametrize("dtype", [np.int32, np.int64])
def test_hand_rows_single_and_batched(name, dtype):
    row = np.array([HAND_ROWS[name]], dtype=dtype)
    roundtrip(row)
    roundtrip(row, with_lengths=False)


def test_hand_rows_together_bit_exact():
    rows = np.array(list(HAND_ROWS.values()), dtype=np.int64)
    enc = roundtrip(rows)
    # each row decodes alone from its own offset
    for b in range(rows.shape[0]):
        one = decode_rows(
            enc.payload, enc.bit_offsets[b : b + 1], enc.table, 40, enc.bit_lengths[b : b + 1]
        )
        np.testing.assert_array_equal(one[0], rows[b])


@pytest.mark.parametrize("value", [0, 1, -1, 12345, -(1 << 30), MAX_MAGNITUDE])
def test_row_length_one(value):
    roundtrip(np.array([[value]] * 3, dtype=np.int64))


def test_single_symbol_alphabet():
    enc = roundtrip(np.zeros((5, 9), dtype=np.int32))
    assert int((enc.table.lengths > 0).sum()) == 1 and enc.table.lengths[EOB] == 1
    assert enc.bit_lengths.tolist() == [1] * 5


def test_empty_batch():
    enc = encode_rows(np.zeros((0, 6), dtype=np.int32))
    assert enc.payload.size == 0 and enc.bit_lengths.size == 0
    assert HuffmanTable.from_bytes(enc.table.to_bytes()) == enc.table
    out = decode_rows(enc.payload, np.zeros(0, np.uint64), enc.table, 6)
    assert out.shape == (0, 6) and out.dtype == np.int32


@st.composite
def row_batches(draw):
    b = draw(st.integers(1, 50))
    length = draw(st.integers(1, 300))
    density = draw(st.sampled_from([0.0, 0.01, 0.1, 0.5, 1.0]))
    mag = draw(st.sampled_from([1, 3, 200, 1 << 16, 1 << 30]))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    if draw(st.booleans()):
        vals = rng.integers(-mag, mag + 1, size=(b, length))
    else:  # Laplacian, decaying along the row like zig-zag spectra
        scale = mag * np.exp(-np.arange(length) / max(1.0, length / 8))
        vals = np.clip(np.round(rng.laplace(size=(b, length)) * scale), -mag, mag)
    rows = np.where(rng.random((b, length)) < density, vals, 0)
    return rows.astype(draw(st.sampled_from([np.int32, np.int64])))


@settings(max_examples=60, deadline=None)
@given(row_batches(), st.integers(0, 2**32 - 1))
def test_roundtrip_and_random_access(rows, seed):
    enc = roundtrip(rows, with_lengths=seed % 2 == 0)
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, rows.shape[0], size=rng.integers(1, 2 * rows.shape[0] + 1))
    lens = enc.bit_lengths[pick] if seed % 3 else None
    out = decode_rows(enc.payload.tobytes(), enc.bit_offsets[pick], enc.table, rows.shape[1], lens)
    np.testing.assert_array_equal(out, rows[pick])


def test_decode_from_a_byte_slice_of_the_payload():
    rng = np.random.default_rng(3)
    rows = np.where(rng.random((30, 64)) < 0.2, rng.integers(-99, 100, (30, 64)), 0)
    enc = encode_rows(rows)
    start, n = int(enc.bit_offsets[17]), int(enc.bit_lengths[17])
    chunk = enc.payload[start // 8 : (start + n + 7) // 8]
    row = decode_rows(chunk, np.array([start % 8]), enc.table, 64, np.array([n]))
    np.testing.assert_array_equal(row[0], rows[17])


@pytest.mark.parametrize("windows", [True, False])
def test_lane_iterations_equal_longest_row(monkeypatch, windows):
    """One step per token of the longest row, finished lanes dropped, whichever way the
    decoder peeks (one-gather windows, or the payload's words for large payloads)."""
    calls = []

    def counting(words, bitpos):
        calls.append(bitpos.size)
        return peek_windows(words, bitpos)

    def counting16(win, bitpos):
        calls.append(bitpos.size)
        return peek_windows16(win, bitpos)

    monkeypatch.setattr(entropy, "peek_windows", counting)
    monkeypatch.setattr(entropy, "peek_windows16", counting16)
    if not windows:
        monkeypatch.setattr(entropy, "WINDOWS_MAX_BYTES", 0)
    rng = np.random.default_rng(5)
    rows = np.zeros((200, 128), dtype=np.int32)
    rows[:, :3] = rng.integers(1, 50, (200, 3))
    rows[7] = rng.integers(1, 50, 128)  # one long row: 128 value tokens
    enc = encode_rows(rows)
    out = decode_rows(enc.payload, enc.bit_offsets, enc.table, 128, enc.bit_lengths)
    np.testing.assert_array_equal(out, rows)
    counts = tokenize_rows(rows).row_counts
    assert len(calls) == counts.max() == 128
    # finished lanes are dropped: total lane-steps equal the number of tokens
    assert sum(calls) == counts.sum()
    assert calls[0] == 200 and calls[-1] == 1


def test_shared_table():
    rng = np.random.default_rng(2)
    rows = np.where(rng.random((40, 50)) < 0.3, rng.integers(-9, 10, (40, 50)), 0)
    enc = encode_rows(rows)
    again = encode_rows(rows[::-1], table=enc.table)
    assert again.table is enc.table
    out = decode_rows(again.payload, again.bit_offsets, enc.table, 50, again.bit_lengths)
    np.testing.assert_array_equal(out, rows[::-1])
    with pytest.raises(CvrInputError, match="no code"):
        encode_rows(rows * 1000, table=enc.table)
    with pytest.raises(CvrInputError, match="symbols"):
        encode_rows(rows, table=HuffmanTable(np.array([1, 1], np.uint8)))


def test_bit_offsets_from_lengths():
    assert bit_offsets_from_lengths(np.array([3, 0, 5, 1], np.uint64)).tolist() == [0, 3, 3, 8]
    assert bit_offsets_from_lengths(np.zeros(0, np.uint64)).size == 0


@pytest.fixture(scope="module")
def sample():
    rng = np.random.default_rng(11)
    rows = np.where(rng.random((12, 80)) < 0.25, rng.integers(-500, 501, (12, 80)), 0)
    rows[:, 0] = rng.integers(1, 1000, 12)
    return rows, encode_rows(rows)


def test_truncated_payload(sample):
    rows, enc = sample
    cut = enc.payload[: enc.payload.size // 2]
    with pytest.raises(CvrFormatError, match="truncated"):
        decode_rows(cut, enc.bit_offsets, enc.table, 80, enc.bit_lengths)
    # without the lengths the first lane that leaves the payload is caught
    with pytest.raises(CvrFormatError, match="requested row"):
        decode_rows(cut, enc.bit_offsets[:6], enc.table, 80)
    with pytest.raises(CvrFormatError, match="past the payload"):
        decode_rows(cut, enc.bit_offsets[-1:], enc.table, 80)


def test_wrong_lengths_name_the_row(sample):
    rows, enc = sample
    short = enc.bit_lengths.copy()
    short[3] -= 1
    with pytest.raises(CvrFormatError, match="requested row 3 .*bit length"):
        decode_rows(enc.payload, enc.bit_offsets, enc.table, 80, short)
    long = enc.bit_lengths.copy()
    long[4] += 1
    with pytest.raises(CvrFormatError, match="requested row 4 .*before its stream ends"):
        decode_rows(enc.payload, enc.bit_offsets, enc.table, 80, long)


def test_rows_overrunning_row_length(sample):
    rows, enc = sample
    with pytest.raises(CvrFormatError, match="row_length=40"):
        decode_rows(enc.payload, enc.bit_offsets, enc.table, 40, enc.bit_lengths)


def test_invalid_code():
    # Incomplete code: EOB = '0', (0, 1) = '10'; '11' starts no code.
    lengths = np.zeros(NUM_SYMBOLS, np.uint8)
    lengths[EOB], lengths[make_symbol(0, 1)] = 1, 2
    table = HuffmanTable(lengths)
    good = bytes([0b10100000])  # (0,1) with extra bit 1 -> +1, then EOB
    out = decode_rows(good, np.array([0]), table, 4, np.array([4]))
    assert out.tolist() == [[1, 0, 0, 0]]
    with pytest.raises(CvrFormatError, match="requested row 1 .*invalid Huffman code"):
        decode_rows(bytes([0b10100000, 0xFF]), np.array([0, 8]), table, 4)
    # a code of an unused symbol (run 3, size 0) is invalid as well
    lengths[make_symbol(3, 0)] = 2
    with pytest.raises(CvrFormatError, match="invalid Huffman code"):
        decode_rows(bytes([0xFF]), np.array([0]), HuffmanTable(lengths), 4)


def test_wrong_alphabet_table(sample):
    rows, enc = sample
    with pytest.raises(CvrFormatError, match="symbols"):
        decode_rows(enc.payload, enc.bit_offsets, HuffmanTable(np.array([1, 1], np.uint8)), 80)


def test_bad_table_bytes(sample):
    rows, enc = sample
    blob = bytearray(enc.table.to_bytes())
    with pytest.raises(CvrFormatError):
        HuffmanTable.from_bytes(bytes(blob[:-2]))
    blob[0] ^= 0x40
    with pytest.raises(CvrFormatError):
        HuffmanTable.from_bytes(bytes(blob))


def test_garbage_never_escapes_as_another_error(sample):
    rows, enc = sample
    rng = np.random.default_rng(0)
    outcomes = {"error": 0, "decoded": 0}
    for trial in range(200):
        if trial % 2:
            payload = rng.integers(0, 256, enc.payload.size, dtype=np.uint8)
        else:
            payload = enc.payload.copy()
            flips = rng.integers(0, payload.size * 8, rng.integers(1, 6))
            np.bitwise_xor.at(payload, flips // 8, (128 >> (flips % 8)).astype(np.uint8))
        lens = enc.bit_lengths if trial % 4 < 2 else None
        try:
            out = decode_rows(payload, enc.bit_offsets, enc.table, 80, lens)
        except CvrFormatError:
            outcomes["error"] += 1
            continue
        outcomes["decoded"] += 1
        assert out.shape == rows.shape
    assert outcomes["error"] > 100  # most damage is detected


def test_argument_errors(sample):
    rows, enc = sample
    with pytest.raises(CvrInputError):
        decode_rows(enc.payload.astype(np.int16), enc.bit_offsets, enc.table, 80)
    with pytest.raises(CvrInputError):
        decode_rows(enc.payload, enc.bit_offsets, enc.table, 0)
    with pytest.raises(CvrInputError):
        decode_rows(enc.payload, enc.bit_offsets, enc.table, 80.0)
    with pytest.raises(CvrInputError):
        decode_rows(enc.payload, enc.bit_offsets, enc.table, 80, enc.bit_lengths[:-1])
    with pytest.raises(CvrInputError):
        decode_rows(enc.payload, np.array([-1]), enc.table, 80)
    with pytest.raises(CvrInputError):
        encode_rows(np.zeros((2, 3), dtype=np.float32))


def test_pack_bits_and_peek():
    rng = np.random.default_rng(4)
    width = rng.integers(0, 65, 500)
    vals = rng.integers(0, 2**63, 500, dtype=np.uint64) * np.uint64(2) + np.uint64(1)
    payload, total = pack_bits(vals, width)
    assert total == width.sum() and payload.size == (total + 7) // 8
    bits = np.unpackbits(payload)[:total]
    expect = "".join(
        format(int(v) & ((1 << int(w)) - 1), f"0{int(w)}b") if w else ""
        for v, w in zip(vals, width, strict=True)
    )
    assert "".join(map(str, bits)) == expect
    assert not np.unpackbits(payload)[total:].any()
    words = payload_words(payload)
    starts = np.cumsum(width) - width
    win = peek_windows(words, starts.astype(np.uint64))
    padded = np.concatenate([bits, np.zeros(64, np.uint8)])
    for s, w in zip(starts[:50], win[:50], strict=True):
        assert format(int(w), "064b") == "".join(map(str, padded[s : s + 64]))
    # one-gather windows: the first WINDOW16_BITS bits at every position, any offset mod 16
    windows = payload_windows(words)
    assert windows.size == 4 * (words.size - 1)
    pos = np.r_[starts, np.arange(64), total - 1, total].astype(np.uint64)
    keep = ~np.uint64((1 << (64 - WINDOW16_BITS)) - 1)
    np.testing.assert_array_equal(
        peek_windows16(windows, pos) & keep, peek_windows(words, pos) & keep
    )
    # past the windows: the last one (zeros), not an IndexError
    assert not peek_windows16(windows, np.array([64 * words.size + 999], np.uint64)).any()
    with pytest.raises(CvrInputError):
        pack_bits(vals[:3], np.array([1, 2, 65]))


def _strict_only(monkeypatch):
    """Decode with the checked-at-every-step loop alone (the fast loop always defers)."""
    monkeypatch.setattr(entropy, "_decode_lanes_fast", lambda *a, **k: False)


@pytest.mark.parametrize("windows", [True, False])
@pytest.mark.parametrize("stop", [None, 7])
def test_fast_loop_agrees_with_checking_every_step(sample, monkeypatch, windows, stop):
    """The decoder checks streams where lanes finish and, on damage, decodes the pass again
    checking every step: on intact and on damaged payloads (flipped bits, random bytes,
    cut short), with and without bit lengths and a stop, the outcome -- the rows, or the
    error and its message -- is the one of checking every step."""
    rows, enc = sample
    if not windows:
        monkeypatch.setattr(entropy, "WINDOWS_MAX_BYTES", 0)
    rng = np.random.default_rng(1)
    kinds = {"same": 0, "error": 0}
    for trial in range(120):
        payload = enc.payload.copy()
        if trial % 3 == 1:
            payload = rng.integers(0, 256, payload.size, dtype=np.uint8)
        elif trial % 3 == 2:
            flips = rng.integers(0, payload.size * 8, rng.integers(1, 6))
            np.bitwise_xor.at(payload, flips // 8, (128 >> (flips % 8)).astype(np.uint8))
        if trial % 10 == 9:
            payload = payload[: payload.size - int(rng.integers(1, 8))]
        lens = enc.bit_lengths if trial % 4 < 2 else None
        offs = enc.bit_offsets
        if lens is None and trial % 10 == 9:
            offs = offs[offs < 8 * payload.size]
        outcome = []
        for strict in (False, True):
            with monkeypatch.context() as mp:
                if strict:
                    _strict_only(mp)
                try:
                    outcome.append(decode_rows(payload, offs, enc.table, 80, lens, stop=stop))
                except CvrFormatError as err:
                    outcome.append(str(err))
        fast, ref = outcome
        if isinstance(ref, str):
            assert fast == ref
            kinds["error"] += 1
        else:
            np.testing.assert_array_equal(fast, ref)
            kinds["same"] += 1
    # both outcomes are exercised (a stop leaves damage past it unread)
    assert kinds["error"] > (30 if stop is None else 10) and kinds["same"] > 20


def test_benchmark_quick_smoke(capsys):
    spec = importlib.util.spec_from_file_location(
        "bench_entropy", ROOT / "benchmarks/bench_entropy.py"
    )
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    assert bench.main(["--quick", "--rows", "16", "--length", "24"]) == 0
    out = capsys.readouterr().out
    assert "bits/nz" in out and "dec MB/s" in out and out.count("\n") == 4


def test_overrun_at_the_longest_rows_is_no_end_of_block():
    """The deferred checks tell a finished lane's last token by its final position:
    overruns stay below ``_MAX_ROW_LENGTH + 16``, EOB lands at ``_EOB_ADVANCE`` or later,
    invalid codes at ``_INVALID`` or later.  At the longest row length a stream that runs
    past its row (a ZRL from just before the end) is still reported, not taken for an EOB
    that silently overwrites the next row."""
    assert entropy._EOB_ADVANCE > entropy._MAX_ROW_LENGTH + 16
    assert entropy._INVALID > entropy._EOB_ADVANCE + entropy._MAX_ROW_LENGTH
    L = entropy._MAX_ROW_LENGTH - 1
    rows = np.zeros((2, L + 16), np.int32)
    rows[0, L + 5] = 7  # row 0 runs past L
    rows[1, 0], rows[1, 100] = 3, 4
    enc = encode_rows(rows)
    with pytest.raises(CvrFormatError, match=f"requested row 0 .*row_length={L}"):
        decode_rows(enc.payload, enc.bit_offsets, enc.table, L)
    with pytest.raises(CvrInputError, match="row_length"):
        decode_rows(enc.payload, enc.bit_offsets, enc.table, L + 1)
