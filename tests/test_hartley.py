"""The DHT of Eq. 12 against a direct-sum oracle, and its DFT relation."""

import numpy as np
import pytest

from core.codec.hartley import dht3, dht_to_dft, idht3


def direct_dht(f: np.ndarray) -> np.ndarray:
    """Eq. 12 by brute force (S = 1/N^3), an independent oracle."""
    m = f.shape[0]
    x = np.arange(m)
    u = np.arange(m)
    th = (2 * np.pi / m) * (
        np.einsum("u,x->ux", u, x)[:, None, None, :, None, None]
        + np.einsum("v,y->vy", u, x)[None, :, None, None, :, None]
        + np.einsum("w,z->wz", u, x)[None, None, :, None, None, :]
    )
    cas = np.cos(th) + np.sin(th)
    return np.einsum("uvwxyz,xyz->uvw", cas, f) / m**3


@pytest.mark.parametrize("m", [2, 3, 4, 5])
def test_dht_matches_direct_sum(m):
    rng = np.random.default_rng(m)
    f = rng.normal(size=(m, m, m))
    np.testing.assert_allclose(dht3(f[None])[0], direct_dht(f), atol=1e-12)


@pytest.mark.parametrize("m", [4, 7, 10])
def test_inverse_and_parseval(m):
    rng = np.random.default_rng(1)
    f = rng.normal(size=(3, m, m, m))
    h = dht3(f)
    np.testing.assert_allclose(idht3(h), f, atol=1e-12)
    # ||f||^2 = m^3 ||H||^2 with S = 1/m^3 forward.
    np.testing.assert_allclose((f**2).sum(axis=(1, 2, 3)), m**3 * (h**2).sum(axis=(1, 2, 3)))


@pytest.mark.parametrize("m", [4, 5])
def test_dht_to_dft_is_eq1(m):
    rng = np.random.default_rng(2)
    f = rng.normal(size=(2, m, m, m))
    F = np.fft.fftn(f, axes=(1, 2, 3)) / m**3  # Eq. 1
    np.testing.assert_allclose(dht_to_dft(dht3(f)), F, atol=1e-13)


def test_constant_block_is_dc_only():
    f = np.full((1, 6, 6, 6), 3.5)
    h = dht3(f)
    assert h[0, 0, 0, 0] == pytest.approx(3.5)
    h[0, 0, 0, 0] = 0
    assert np.abs(h).max() < 1e-14
