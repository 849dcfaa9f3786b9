"""3-D zig-zag order (paper Sec. 2)."""

import numpy as np
import pytest

from core.codec.zigzag import coefficient_order, frequency_rank, zigzag_3d


@pytest.mark.parametrize("m", [1, 2, 3, 4, 5, 8, 10, 17])
def test_is_a_permutation_sorted_by_plane(m):
    zz = zigzag_3d(m)
    assert zz.shape == (m**3, 3)
    flat = np.ravel_multi_index(zz.T, (m, m, m))
    assert np.array_equal(np.sort(flat), np.arange(m**3))
    K = zz.sum(axis=1)
    assert np.all(np.diff(K) >= 0)  # (u1+v1+w1) < (u2+v2+w2) comes first


def test_plane_follows_a_2d_zigzag():
    zz = zigzag_3d(6)
    K = zz.sum(axis=1)
    for k in range(1, 9):
        pl = zz[K == k]
        d = pl[:, 0] + pl[:, 1]
        assert np.all(np.diff(d) >= 0)
        for dd in np.unique(d):
            u = pl[d == dd, 0]
            step = np.diff(u)
            # one direction per diagonal, alternating with the diagonal's parity
            assert np.all(step == (1 if (dd + k) % 2 == 0 else -1)) or len(u) == 1


def test_small_case_by_hand():
    zz = [tuple(p) for p in zigzag_3d(2)]
    assert zz[0] == (0, 0, 0)
    assert set(zz[1:4]) == {(1, 0, 0), (0, 1, 0), (0, 0, 1)}
    assert zz[-1] == (1, 1, 1)


@pytest.mark.parametrize("m", [2, 3, 4, 5, 8, 9])
def test_frequency_rank_orders_signed_frequency(m):
    r = frequency_rank(m)
    assert np.array_equal(np.sort(r), np.arange(m))
    f = np.abs(np.fft.fftfreq(m) * m)
    assert np.all(np.diff(f[np.argsort(r)]) >= 0)


@pytest.mark.parametrize("mode", ["ranked", "paper"])
def test_coefficient_order_permutation(mode):
    o = coefficient_order(6, mode)
    assert o[0] == 0
    assert np.array_equal(np.sort(o), np.arange(216))
