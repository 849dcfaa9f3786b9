"""The codec's stored transforms (core.codec.transforms) and the format-2 (DCT) codec end
to end: each transform against an independent implementation or a direct sum over the
voxels, the DCT's map to the renderers' DHT spectra, and Hypothesis round trips that must
meet the PSNR target on any volume."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.fft
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from core import codec
from core.codec import hartley, transforms
from core.errors import CvrFormatError, CvrSettingsError
from core.format import cvrfile
from core.render import TransferFunction, orthographic_view, raycast, render
from core.volume import as_volume


def _blocks(b: int, m: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(b, m, m, m))


@pytest.mark.parametrize("m", [1, 2, 4, 5, 8, 16])
def test_dct_matrix_is_orthonormal_and_matches_scipy(m):
    C = transforms.dct_matrix(m)
    np.testing.assert_allclose(C @ C.T, np.eye(m), atol=1e-12)
    f = _blocks(3, m)
    want = scipy.fft.dctn(f, type=2, norm="ortho", axes=(1, 2, 3))  # independent FFT-based DCT
    np.testing.assert_allclose(transforms.dct3(f), want, atol=1e-10)
    np.testing.assert_allclose(transforms.idct3(want), f, atol=1e-10)


def test_dct_to_dht_equals_a_direct_sum_over_the_voxels():
    # H(u) = 1/m^3 sum_x f(x) cas(2 pi u.x / m) of Eq. 12, term by term, for the voxels the
    # DCT coefficients stand for: the separable map must give exactly that spectrum.
    m = 4
    c = _blocks(2, m, seed=3)
    f = scipy.fft.idctn(c, type=2, norm="ortho", axes=(1, 2, 3))
    x = np.arange(m)
    u = np.stack(np.meshgrid(x, x, x, indexing="ij"), -1).reshape(-1, 3)  # frequencies
    phase = 2 * np.pi * (u @ u.T) / m  # (frequency, voxel): u . x
    cas = np.cos(phase) + np.sin(phase)
    direct = (cas @ f.reshape(2, -1).T).T.reshape(2, m, m, m) / m**3
    np.testing.assert_allclose(transforms.dct_to_dht(c), direct, atol=1e-12)
    np.testing.assert_allclose(hartley.dht3(f), direct, atol=1e-12)
    # float32 (what a render asks for) stays within float32 rounding of the spectrum
    np.testing.assert_allclose(
        transforms.dct_to_dht(c, np.float32), direct, atol=1e-5 * np.abs(direct).max()
    )


@pytest.mark.parametrize("name", transforms.TRANSFORMS)
def test_each_transform_inverts_and_keeps_its_parseval_factor(name):
    tr = transforms.transform(name)
    f = _blocks(4, 8, seed=1)
    c = tr.forward(f)
    np.testing.assert_allclose(tr.inverse(c), f, atol=1e-10)
    np.testing.assert_allclose((f**2).sum(), tr.parseval(8) * (c**2).sum(), rtol=1e-10)
    np.testing.assert_allclose(tr.to_dht(c), hartley.dht3(f), atol=1e-10)


def test_empty_batches_and_an_unknown_transform():
    assert transforms.dct3(np.zeros((0, 4, 4, 4))).shape == (0, 4, 4, 4)
    assert transforms.dct_to_dht(np.zeros((0, 4, 4, 4))).shape == (0, 4, 4, 4)
    with pytest.raises(CvrSettingsError, match="transform must be one of"):
        transforms.transform("wavelet")


def test_dct_refused_where_only_the_paper_codec_applies():
    with pytest.raises(CvrSettingsError, match="bits mode"):
        codec.EncodeSettings(bits=8, transform="dct").resolved()
    with pytest.raises(CvrSettingsError, match="overlap"):
        codec.EncodeSettings(block=4, overlap=1, transform="dct").resolved()
    assert codec.EncodeSettings(bits=8).resolved().transform == "dht"
    assert codec.EncodeSettings().resolved().transform == "dct"


_SHAPES = st.tuples(*(st.integers(1, 19),) * 3)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    shape=_SHAPES,
    block=st.sampled_from([2, 4, 8]),
    target=st.floats(20.0, 70.0),
    dtype=st.sampled_from(["uint8", "int16", "float32"]),
    seed=st.integers(0, 2**16),
)
def test_v2_round_trip_meets_the_psnr_target(shape, block, target, dtype, seed):
    rng = np.random.default_rng(seed)
    z, y, x = np.meshgrid(*(np.arange(s, dtype=np.float64) for s in shape), indexing="ij")
    smooth = np.sin(z / 3 + seed) + np.cos(x / 4) * np.sin(y / 5)
    a = smooth + 0.2 * rng.random(shape)
    if dtype == "uint8":
        a = np.round((a - a.min()) / max(np.ptp(a), 1e-9) * 255).astype(np.uint8)
    elif dtype == "int16":
        a = np.round(a * 3000).astype(np.int16)
    else:
        a = (a * 1e-3).astype(np.float32)
    cv = codec.encode(as_volume(a), codec.EncodeSettings(block=block, psnr=target))
    assert cv.transform == "dct"
    back = cvrfile.from_bytes(cvrfile.to_bytes(cv))
    out = codec.decode(back)
    got = codec.psnr(a, out)
    assert got >= target  # never missed (inf when the volume is constant or lossless)
    if np.isfinite(got):
        assert got == pytest.approx(cv.stats["psnr_db"], abs=1e-3)  # float32 output


def test_v2_psnr_lands_within_a_tenth_of_a_db_on_a_real_sized_volume():
    rng = np.random.default_rng(5)
    z, y, x = np.mgrid[0:48, 0:40, 0:56].astype(np.float64)
    a = 100 * np.exp(-((z - 24) ** 2 + (y - 20) ** 2 + (x - 28) ** 2) / 300) + rng.random(z.shape)
    for target in (35.0, 40.0, 50.0):
        cv = codec.encode(as_volume(a.astype(np.float32)), codec.EncodeSettings(psnr=target))
        got = codec.psnr(a.astype(np.float32), codec.decode(cv))
        assert target <= got <= target + 0.1


def test_v2_header_names_its_transform_and_coder():
    cv = codec.encode(as_volume(np.arange(512, dtype=np.float32).reshape(8, 8, 8)))
    blob = cvrfile.to_bytes(cv)
    assert blob[8:10] == (2).to_bytes(2, "little")  # format major 2
    h = cv.header()
    assert (h["transform"], h["coder"], h["dc_prediction"]) == ("dct", "rle-huffman", "lorenzo")
    dht = codec.encode(
        as_volume(np.arange(512, dtype=np.float32).reshape(8, 8, 8)),
        codec.EncodeSettings(transform="dht"),
    )
    assert cvrfile.to_bytes(dht)[8:10] == (1).to_bytes(2, "little")


def test_a_v2_file_whose_major_says_dht_is_refused():
    cv = codec.encode(as_volume(np.arange(512, dtype=np.float32).reshape(8, 8, 8)))
    blob = bytearray(cvrfile.to_bytes(cv))
    blob[8:10] = (1).to_bytes(2, "little")  # claims format 1; the preamble CRC is redone
    import binascii

    blob[36:40] = (binascii.crc32(bytes(blob[:36])) & 0xFFFFFFFF).to_bytes(4, "little")
    with pytest.raises(CvrFormatError, match="does not hold the dct codec"):
        cvrfile.from_bytes(bytes(blob))


@pytest.mark.parametrize("tf", ["xray", "exponential"])
def test_a_dct_file_renders_like_the_ray_caster_on_its_own_decode(tf):
    # The renderer reads the DCT coefficients (through the separable map to DHT spectra);
    # its image must match the spatial ray caster run on the voxels those coefficients
    # decode to, as closely as the same render of a DHT file does.
    z, y, x = np.mgrid[0:32, 0:32, 0:32].astype(np.float32)
    a = np.exp(-((z - 15) ** 2 + (y - 17) ** 2 + (x - 14) ** 2) / 60).astype(np.float32)
    view = orthographic_view(a.shape, view_dir=(0.3, 0.5, 0.81))
    t = TransferFunction(tf, k=0.05 if tf == "xray" else 1.0)
    errs = {}
    for name in ("dct", "dht"):
        cv = codec.encode(as_volume(a), codec.EncodeSettings(psnr=45, transform=name))
        dens = (codec.decode(cv) - cv.value_min) / cv.value_range
        ref = raycast.raycast(dens.astype(np.float32), view, t)
        img = render(cv, view, t, quality="high").rgba
        errs[name] = float(np.mean((img[..., 0] - ref[..., 0]) ** 2))
    assert errs["dct"] <= 2 * errs["dht"] + 1e-6
