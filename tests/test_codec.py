"""The codec end to end: error bounds, modes, edge cases (paper Sec. 2)."""

import numpy as np
import pytest
from conftest import shared_data_path
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core import codec
from core.codec import entropy, hartley, quantize
from core.errors import CvrCancelled, CvrInputError, CvrSettingsError
from core.volume import as_volume


def smooth(shape, seed=0):
    rng = np.random.default_rng(seed)
    g = np.meshgrid(*[np.linspace(0, 1, s) for s in shape], indexing="ij")
    c = rng.random((4, 3))
    return sum(np.exp(-sum((g[a] - c[i, a]) ** 2 for a in range(3)) * 20) for i in range(4))


def rows_of(cv):
    return entropy.decode_rows(
        cv.encoded.payload,
        cv.bit_offsets,
        cv.encoded.table,
        cv.encoded.row_length,
        cv.encoded.bit_lengths,
    ).astype(np.int64)


@pytest.mark.parametrize("n", [2, 3, 4, 8])
@pytest.mark.parametrize("overlap", [0, 1])
def test_bits_mode_coefficient_error_at_most_half_step(n, overlap):
    """Eq. 2 with Q = R_i / 2^c: every coefficient within Q/2, |F^Q| <= 2^c."""
    a = (smooth((13, 11, 9)) * 100).astype(np.float32)
    c = 6
    cv = codec.encode(as_volume(a), codec.EncodeSettings(block=n, bits=c, overlap=overlap))
    ids = cv.block_ids
    from core.codec import blocks

    exact = hartley.dht3(blocks.split(a.astype(np.float64) - a.min(), n, overlap, ids))
    got = codec.decode_spectra(cv)
    rows = rows_of(cv)
    steps = quantize.step_from_code(cv.step_base + rows[:, 0])
    err = np.abs(got - exact).reshape(len(ids), -1)
    assert np.all(err[:, 1:] <= steps[:, None] / 2 * (1 + 1e-9) + 1e-12)
    assert np.all(err[:, 0] <= cv.dc_step / 2 * (1 + 1e-7))
    # the stored step is rounded down to the 1/16-octave grid: at most 2^(1/16) finer
    assert np.abs(rows[:, 2:]).max() <= 2 ** (c + 1 / 16) + 0.5


def test_error_falls_6db_per_bit():
    """Reconstruction error halves per extra bit of c (high-rate theory: +6.02 dB per bit)."""
    a = (smooth((32, 32, 32), 3) * 255).astype(np.float32)
    ps = [
        codec.encode(as_volume(a), codec.EncodeSettings(block=8, bits=c)).stats["psnr_db"]
        for c in (9, 11, 13)
    ]
    slope = np.diff(ps) / 2
    assert np.all(np.abs(slope - 6.02) < 1.0), ps


@pytest.mark.parametrize("target", [30.0, 40.0, 50.0])
@pytest.mark.parametrize("n", [4, 8])
def test_psnr_target_is_met_and_not_wasted(target, n):
    a = (smooth((24, 20, 28), 1) * 200 + 10).astype(np.float32)
    cv = codec.encode(as_volume(a), codec.EncodeSettings(block=n, psnr=target))
    got = codec.psnr(a, codec.decode(cv))
    assert got >= target
    assert got < target + 1.5  # the search finds the coarsest step (1/16 octave grid)
    assert cv.stats["psnr_db"] == pytest.approx(got, abs=1e-6)


def test_constant_and_empty_volumes():
    for value in (0.0, 7.5, -3.0):
        a = np.full((9, 10, 11), value, np.float32)
        cv = codec.encode(as_volume(a), codec.EncodeSettings(block=4, bits=10))
        assert cv.empty.all()  # zero dynamic range: nothing but the offset is stored
        assert cv.encoded.payload.nbytes == 0
        np.testing.assert_array_equal(codec.decode(cv), a)


def test_constant_subcube_is_dc_only_no_division():
    a = np.zeros((8, 8, 8), np.float32)
    a[:4, :4, :4] = 5.0  # one constant subcube
    a[4:, 4:, 4:] = np.arange(64, dtype=np.float32).reshape(4, 4, 4)
    cv = codec.encode(as_volume(a), codec.EncodeSettings(block=4, bits=8))
    rows = rows_of(cv)
    const = rows[0]
    assert np.all(const[2:] == 0) and const[1] != 0
    assert np.isfinite(codec.decode(cv)).all()
    np.testing.assert_allclose(codec.decode(cv)[:4, :4, :4], 5.0, atol=cv.dc_step)


def test_empty_subcubes_cost_nothing_and_are_flagged():
    a = np.zeros((32, 32, 32), np.float32)
    a[3:9, 4:7, 5:11] = smooth((6, 3, 6)) * 50
    cv = codec.encode(as_volume(a), codec.EncodeSettings(block=8, psnr=40))
    from core.codec import blocks

    zero = np.abs(blocks.split(a, 8)).reshape(64, -1).max(axis=1) == 0
    assert zero.sum() == 60 and np.all(cv.empty[zero])  # every all-zero subcube is flagged
    assert cv.encoded.bit_lengths.size == 64 - cv.stats["n_empty"] <= 4


def test_hot_voxel_and_checkerboard():
    a = np.zeros((16, 16, 16), np.float32)
    a[7, 8, 9] = 1000
    cv = codec.encode(as_volume(a), codec.EncodeSettings(block=4, psnr=40))
    assert codec.psnr(a, codec.decode(cv)) >= 40
    cb = (np.indices((12, 12, 12)).sum(0) % 2).astype(np.float32) * 255
    cv = codec.encode(as_volume(cb), codec.EncodeSettings(block=4, psnr=40))
    assert codec.psnr(cb, codec.decode(cv)) >= 40


@pytest.mark.parametrize("scale", [1e-30, 1e-6, 1.0, 1e6, 1e30])
def test_huge_and_tiny_ranges(scale):
    a = (smooth((10, 12, 9), 2) * scale).astype(np.float32)
    cv = codec.encode(as_volume(a), codec.EncodeSettings(block=4, psnr=40))
    d = codec.decode(cv)
    assert np.isfinite(d).all()
    assert codec.psnr(a, d) >= 40 - 1e-6


def test_int_extremes_and_negative_values():
    a = np.array(np.random.default_rng(0).integers(-32768, 32767, (9, 9, 9)), np.int16)
    a[0, 0, 0], a[1, 1, 1] = -32768, 32767
    v = as_volume(a)
    cv = codec.encode(v, codec.EncodeSettings(block=3, bits=10))
    assert cv.value_min == -32768 and cv.value_max == 32767
    assert codec.psnr(a.astype(np.float32), codec.decode(cv)) > 40


@pytest.mark.parametrize("shape", [(1, 1, 1), (1, 9, 9), (3, 1, 7), (5, 5, 5)])
def test_tiny_shapes_and_block_larger_than_volume(shape):
    a = (smooth(shape) * 9 + np.arange(np.prod(shape)).reshape(shape)).astype(np.float32)
    cv = codec.encode(as_volume(a), codec.EncodeSettings(block=8, bits=12))
    d = codec.decode(cv)
    assert d.shape == shape
    np.testing.assert_allclose(d, a, atol=1e-3 * max(1.0, float(np.ptp(a))))


def test_nan_rejected_with_a_clear_message():
    a = np.ones((4, 4, 4), np.float32)
    a[1, 2, 3] = np.nan
    with pytest.raises(CvrInputError, match="1 NaN/Inf"):
        as_volume(a)


def test_settings_validation():
    for bad in (
        dict(block=1),
        dict(block=65),
        dict(bits=-1),
        dict(bits=3, psnr=40),
        dict(psnr=0.1),
        dict(overlap=2),
        dict(deadzone=0.5),
        dict(pad=-1),
        dict(freq_weight=-1),
        dict(zigzag="spiral"),
    ):
        with pytest.raises(CvrSettingsError):
            codec.EncodeSettings(**bad).resolved()


def test_cancel_and_progress():
    a = smooth((16, 16, 16)).astype(np.float32)
    seen = []
    codec.encode(as_volume(a), progress=lambda f, m: seen.append(f))
    assert seen[-1] == 1.0 and all(0 <= f <= 1 for f in seen)
    with pytest.raises(CvrCancelled):
        codec.encode(as_volume(a), cancel=lambda: True)


def test_decode_spectra_subset_is_random_access():
    a = (smooth((16, 16, 16)) * 100).astype(np.float32)
    cv = codec.encode(as_volume(a), codec.EncodeSettings(block=4, psnr=50))
    allspec = codec.decode_spectra(cv)
    pick = cv.block_ids[[5, 0, 9]]
    np.testing.assert_array_equal(codec.decode_spectra(cv, pick), allspec[[5, 0, 9]])
    with pytest.raises(CvrSettingsError):
        codec.decode_spectra(cv, np.array([10**6]))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    shape=st.tuples(st.integers(1, 12), st.integers(1, 12), st.integers(1, 12)),
    n=st.integers(2, 6),
    bits=st.integers(0, 12),
    seed=st.integers(0, 2**31),
    overlap=st.integers(0, 1),
)
def test_property_decoded_within_bound(shape, n, bits, seed, overlap):
    """Parseval: per-voxel RMS error of a subcube <= sqrt(sum of (Q/2)^2) over its coefficients."""
    a = np.random.default_rng(seed).normal(size=shape).astype(np.float32) * 10
    cv = codec.encode(as_volume(a), codec.EncodeSettings(block=n, bits=bits, overlap=overlap))
    d = codec.decode(cv)
    assert np.isfinite(d).all() and d.shape == shape
    rows = rows_of(cv) if cv.encoded.bit_lengths.size else np.zeros((0, 2), np.int64)
    qmax = float(quantize.step_from_code(cv.step_base + rows[:, 0]).max()) if len(rows) else 0.0
    m = n + 2 * overlap
    # each voxel error is a sum of m^3 coefficient errors <= Q/2 each (triangle inequality)
    bound = m**3 * max(qmax, cv.dc_step) / 2 + 1e-4 * max(1.0, float(np.abs(a).max()))
    assert np.abs(d - a).max() <= bound


def test_table2_neghip_reference_mode():
    """The paper's c = 10 on hipip (66^3): high fidelity, per-subcube empties skipped."""
    a = np.load(shared_data_path("neghip", "neghip.npy")).astype(np.float32)
    cv = codec.encode(as_volume(a), codec.EncodeSettings(block=8, bits=10, overlap=1))
    assert cv.stats["psnr_db"] > 55
    assert cv.stats["n_empty"] > 0


@pytest.mark.parametrize("freq_weight", [0.0, 0.5])
@pytest.mark.parametrize("overlap", [0, 1])
def test_batch_last_spectra_are_the_same_values(freq_weight, overlap):
    """``batch_last`` (the layer projections' (m, m, m, B) memory) changes the layout only:
    the same spectra, bit for bit, with the flat and a weighted frequency table, with and
    without overlap (edge subcubes cropped), through every entry point."""
    a = (smooth((21, 18, 13), seed=3) * 50).astype(np.float32)
    s = codec.EncodeSettings(block=4, overlap=overlap, psnr=40.0, freq_weight=freq_weight)
    cv = codec.encode(as_volume(a), s)
    ids = cv.block_ids
    rows = codec.entropy_rows(cv, ids)
    m = cv.m
    for fn in (
        lambda bl: codec.spectra_from_rows(cv, rows, np.float32, 0.25, batch_last=bl),
        # float64 and a scale that does not multiply exactly: the same products, in order
        lambda bl: codec.spectra_from_rows(cv, rows, np.float64, 1 / 7.1, batch_last=bl),
        lambda bl: codec.render_spectra(cv, ids, rows=rows, dtype=np.float32, batch_last=bl),
        lambda bl: codec.render_spectra(cv, ids, rows=rows, dtype=np.float64, batch_last=bl),
    ):
        ref, got = fn(False), fn(True)
        assert got.shape == ref.shape == (len(ids), m, m, m)
        # the subcube index is innermost in memory
        assert got.strides[0] == got.itemsize and not got.flags.c_contiguous
        np.testing.assert_array_equal(got, ref)
        assert np.count_nonzero(ref) > 0
