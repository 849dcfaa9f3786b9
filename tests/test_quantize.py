"""Quantization (Eqs. 2-4): steps, guarded range, error bounds, table."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.codec import quantize as qz
from core.errors import CvrSettingsError


@given(st.floats(1e-30, 1e30))
def test_step_codes_never_exceed_request(step):
    c = qz.code_for_step(step)
    s = qz.step_from_code(c)
    assert s <= step
    assert s > step * 2 ** (-1.0 / qz.STEP_CODE_SCALE) * (1 - 1e-12)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(1e-6, 1e6), st.floats(0.0, 0.45))
def test_error_bound(seed, step, dz):
    x = np.random.default_rng(seed).normal(scale=step * 20, size=500)
    q = qz.quantize(x, step, dz)
    err = np.abs(qz.dequantize(q, step) - x)
    assert err.max() <= (0.5 + dz) * step * (1 + 1e-12)
    if dz == 0:
        assert err.max() <= 0.5 * step * (1 + 1e-12)


def test_guarded_range_when_ac_share_sign():
    spec = np.zeros((1, 2, 2, 2))
    spec[0].flat[1:] = [100.0, 100.0, 100.0, 100.0, 100.0, 100.0, 100.001]
    r = qz.ac_range(spec)[0]
    assert r == pytest.approx(100.001)  # the paper's max - min alone would be 0.001
    q = qz.quantize(spec.reshape(1, -1)[:, 1:], r / 2**4)
    assert np.abs(q).max() <= 2**4


def test_constant_block_has_zero_range_and_no_nan():
    spec = np.zeros((2, 3, 3, 3))
    spec[:, 0, 0, 0] = 5
    assert np.all(qz.ac_range(spec) == 0)
    q = qz.quantize(spec, np.zeros_like(spec))  # zero step where nothing is coded
    assert not np.any(np.isnan(q.astype(float)))


def test_frequency_table():
    t = qz.frequency_table(8, 3.0)
    assert t[0, 0, 0] == 1.0 and t.max() == pytest.approx(4.0)
    assert t[1, 0, 0] == t[7, 0, 0]  # symmetric in signed frequency
    assert np.all(qz.frequency_table(5, 0.0) == 1)
    with pytest.raises(CvrSettingsError):
        qz.frequency_table(4, -1)


def test_bad_deadzone():
    with pytest.raises(CvrSettingsError):
        qz.quantize(np.ones(3), 1.0, 0.5)
