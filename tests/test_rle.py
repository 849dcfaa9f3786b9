"""Run-length tokens (core.codec.rle): exact token sequences, inverse, value bits, errors."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from core.codec.rle import (
    EOB,
    MAX_MAGNITUDE,
    NUM_SYMBOLS,
    ZRL,
    Tokens,
    bits_to_value,
    detokenize_rows,
    make_symbol,
    size_category,
    symbol_advance,
    symbol_run,
    symbol_size,
    tokenize_rows,
    valid_symbol_mask,
    value_to_bits,
)
from core.errors import CvrFormatError, CvrInputError


def tokens_of(row):
    t = tokenize_rows(np.asarray([row]))
    pairs = zip(t.symbols, t.extra, strict=True)
    return [(int(symbol_run(s)), int(symbol_size(s)), int(e)) for s, e in pairs]


def test_symbol_layout():
    assert NUM_SYMBOLS == 512
    assert EOB == 0 and ZRL == 15 << 5
    assert symbol_run(np.array([ZRL]))[0] == 15 and symbol_size(np.array([ZRL]))[0] == 0
    sym = make_symbol(np.array([3, 15]), np.array([7, 31]))
    assert sym.tolist() == [3 * 32 + 7, 15 * 32 + 31]
    ok = valid_symbol_mask()
    assert ok.sum() == 16 * 31 + 2
    assert ok[EOB] and ok[ZRL] and not ok[make_symbol(1, 0)]
    adv = symbol_advance(np.array([EOB, ZRL, make_symbol(0, 1), make_symbol(15, 31)]))
    assert adv.tolist() == [0, 16, 1, 16]


def test_size_category_exact_at_powers_of_two():
    k = np.arange(31, dtype=np.int64)
    p = np.int64(1) << k
    assert size_category(p).tolist() == (k + 1).tolist()
    assert size_category(p - 1).tolist() == k.tolist()
    assert size_category(-p).tolist() == (k + 1).tolist()
    assert size_category(np.array([MAX_MAGNITUDE, -MAX_MAGNITUDE])).tolist() == [31, 31]
    assert size_category(np.array([0]))[0] == 0


def test_value_bits_ones_complement():
    v = np.array([1, -1, 2, 3, -2, -3, 5, -5, MAX_MAGNITUDE, -MAX_MAGNITUDE])
    s = size_category(v)
    b = value_to_bits(v, s)
    # JPEG: -1 -> '0', -2 -> '01', -3 -> '00', -5 -> '010'
    assert b[:8].tolist() == [1, 0, 2, 3, 1, 0, 5, 2]
    assert (b < (np.int64(1) << s.astype(np.int64))).all()
    assert bits_to_value(b, s).tolist() == v.tolist()


def test_tokens_of_hand_rows():
    assert tokens_of([0, 0, 0]) == [(0, 0, 0)]  # just EOB
    assert tokens_of([0, 0, 5]) == [(2, 3, 5)]  # last column nonzero: no EOB
    assert tokens_of([7]) == [(0, 3, 7)]
    assert tokens_of([0]) == [(0, 0, 0)]
    assert tokens_of([-1, 0, 2, 0]) == [(0, 1, 0), (1, 2, 2), (0, 0, 0)]
    # runs of 15, 16, 17 and 32 zeros before a value
    assert tokens_of([0] * 15 + [1]) == [(15, 1, 1)]
    assert tokens_of([0] * 16 + [1]) == [(15, 0, 0), (0, 1, 1)]
    assert tokens_of([0] * 17 + [1]) == [(15, 0, 0), (1, 1, 1)]
    assert tokens_of([0] * 32 + [1]) == [(15, 0, 0), (15, 0, 0), (0, 1, 1)]
    # trailing zeros are one EOB, never ZRLs
    assert tokens_of([1] + [0] * 40) == [(0, 1, 1), (0, 0, 0)]


def test_row_counts_and_batch_order():
    rows = np.array([[0, 0, 0, 0], [1, 2, 3, 4], [0, 0, 0, 9], [0, 3, 0, 0]])
    t = tokenize_rows(rows)
    assert t.row_counts.tolist() == [1, 4, 1, 2]
    assert t.symbols.dtype == np.uint16 and t.extra.dtype == np.uint32
    assert t.symbols[0] == EOB and t.symbols[-1] == EOB


@pytest.mark.parametrize("dtype", [np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint64])
def test_integer_dtypes(dtype):
    rows = np.array([[0, 1, 0, 7], [0, 0, 0, 0]], dtype=dtype)
    assert (detokenize_rows(tokenize_rows(rows), 4) == rows.astype(np.int64)).all()


def test_input_errors():
    with pytest.raises(CvrInputError, match="2-D"):
        tokenize_rows(np.zeros(5, dtype=np.int32))
    with pytest.raises(CvrInputError, match="integer"):
        tokenize_rows(np.zeros((2, 2)))
    with pytest.raises(CvrInputError, match="column"):
        tokenize_rows(np.zeros((2, 0), dtype=np.int32))
    with pytest.raises(CvrInputError, match="quantization"):
        tokenize_rows(np.array([[1 << 31]], dtype=np.int64))
    with pytest.raises(CvrInputError):
        tokenize_rows(np.array([[-(1 << 31)]], dtype=np.int64))
    with pytest.raises(CvrInputError):
        tokenize_rows(np.array([[1 << 63]], dtype=np.uint64))


def test_empty_batch():
    t = tokenize_rows(np.zeros((0, 7), dtype=np.int32))
    assert t.symbols.size == 0 and t.row_counts.size == 0
    assert detokenize_rows(t, 7).shape == (0, 7)


def test_detokenize_rejects_bad_tokens():
    def toks(symbols, extra=None, counts=None):
        s = np.asarray(symbols, dtype=np.uint16)
        e = np.zeros(s.size, np.uint32) if extra is None else np.asarray(extra, np.uint32)
        return Tokens(s, e, np.array([s.size] if counts is None else counts))

    with pytest.raises(CvrFormatError, match="overrun"):
        detokenize_rows(toks([ZRL]), 15)
    with pytest.raises(CvrFormatError, match="after its EOB"):
        detokenize_rows(toks([EOB, make_symbol(0, 1)], [0, 1]), 8)
    with pytest.raises(CvrFormatError, match="without EOB"):
        detokenize_rows(toks([make_symbol(0, 1)], [1]), 8)
    with pytest.raises(CvrFormatError, match="undefined"):
        detokenize_rows(toks([make_symbol(3, 0)]), 8)
    with pytest.raises(CvrFormatError, match="add up"):
        detokenize_rows(toks([EOB], counts=[2]), 8)
    # an exactly filling ZRL needs no EOB
    assert detokenize_rows(toks([ZRL]), 16).tolist() == [[0] * 16]


@st.composite
def row_batches(draw):
    b = draw(st.integers(0, 20))
    length = draw(st.integers(1, 120))
    density = draw(st.sampled_from([0.0, 0.05, 0.3, 1.0]))
    mag = draw(st.sampled_from([1, 100, MAX_MAGNITUDE]))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    vals = rng.integers(-mag, mag + 1, size=(b, length))
    return np.where(rng.random((b, length)) < density, vals, 0)


@settings(max_examples=60, deadline=None)
@given(row_batches())
def test_tokenize_inverse(rows):
    t = tokenize_rows(rows)
    assert (detokenize_rows(t, rows.shape[1]) == rows).all()
    # token count matches the definition
    nz = np.count_nonzero(rows, axis=1)
    assert (t.row_counts >= np.maximum(nz, 1)).all()


@settings(max_examples=30, deadline=None)
@given(hnp.arrays(np.int32, hnp.array_shapes(min_dims=2, max_dims=2, max_side=40)))
def test_tokenize_inverse_arbitrary_int32(rows):
    rows = np.where(rows == np.iinfo(np.int32).min, 0, rows)
    assert (detokenize_rows(tokenize_rows(rows), rows.shape[1]) == rows).all()
