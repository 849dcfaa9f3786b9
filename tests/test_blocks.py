"""Subcube decomposition with overlap and padding."""

import numpy as np
import pytest

from core.codec import blocks
from core.errors import CvrSettingsError


@pytest.mark.parametrize("shape", [(8, 8, 8), (7, 9, 5), (1, 1, 1), (1, 12, 12), (17, 3, 8)])
@pytest.mark.parametrize("n", [2, 3, 4, 8])
@pytest.mark.parametrize("overlap", [0, 1])
def test_split_assemble_round_trip(shape, n, overlap):
    rng = np.random.default_rng(0)
    a = rng.random(shape).astype(np.float32)
    b = blocks.split(a, n, overlap)
    assert b.shape[1:] == (n + 2 * overlap,) * 3
    assert b.shape[0] == np.prod(blocks.block_grid(shape, n))
    out = blocks.assemble(b, shape, n, overlap)
    assert np.array_equal(out, a)


def test_overlap_holds_neighbours_and_zeros_outside():
    a = np.arange(6 * 6 * 6, dtype=np.float32).reshape(6, 6, 6)
    b = blocks.split(a, 3, 1)
    grid = blocks.block_grid(a.shape, 3)
    first = b[0]
    assert np.all(first[0] == 0) and np.all(first[:, 0] == 0)  # zero padding outside
    np.testing.assert_array_equal(first[1:, 1:, 1:], a[:4, :4, :4])  # own 3^3 + one neighbour layer
    last = b[np.ravel_multi_index((1, 1, 1), grid)]
    np.testing.assert_array_equal(last[:4, :4, :4], a[2:, 2:, 2:])


def test_subset_and_batched_assembly():
    rng = np.random.default_rng(1)
    a = rng.random((10, 11, 9)).astype(np.float32)
    n = 4
    ids = np.arange(np.prod(blocks.block_grid(a.shape, n)))
    out = np.zeros_like(a)
    for part in np.array_split(ids, 3):
        blocks.assemble(blocks.split(a, n, 0, part), a.shape, n, 0, part, out)
    assert np.array_equal(out, a)


@pytest.mark.parametrize("n,ov", [(1, 0), (65, 0), (4, 2), (4.0, 0)])
def test_bad_settings(n, ov):
    with pytest.raises(CvrSettingsError):
        blocks.check_block(n, ov)


def test_assembly_writes_only_its_subcubes_even_into_a_strided_view():
    rng = np.random.default_rng(2)
    a = rng.random((9, 10, 7)).astype(np.float32)
    n, grid = 4, blocks.block_grid(a.shape, 4)
    part = np.array([0, np.prod(grid) - 1, 5])  # a whole subcube and two cut by the far faces
    base = np.full((9, 20, 7), -1.0, np.float32)
    out = base[:, ::2]  # not C-contiguous
    blocks.assemble(blocks.split(a, n, 0, part), a.shape, n, 0, part, out)
    mine = np.zeros(a.shape, bool)
    for k in part:
        o = np.array(np.unravel_index(k, grid)) * n
        mine[o[0] : o[0] + n, o[1] : o[1] + n, o[2] : o[2] + n] = True
    np.testing.assert_array_equal(out[mine], a[mine])
    assert np.all(out[~mine] == -1.0)
