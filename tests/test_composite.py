"""Tests of core.render.composite: macro-voxel aggregates (Sec. 3.3) and Eqs. 29-30."""

from __future__ import annotations

import numpy as np
import pytest

from core.errors import CvrSettingsError
from core.render.camera import orthographic_view
from core.render.composite import (
    aggregate,
    aggregate_avg,
    composite_front_to_back,
    finish_rgba,
    open_count_table,
    windows_open,
    xray_alpha,
)
from core.render.raycast import raycast
from core.render.transfer import TransferFunction

TABLE = TransferFunction(
    "table",
    1.5,
    opacity_table=[0.0, 0.05, 0.3, 0.9, 1.0],
    color_table=[[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]],
)
TFS = {
    "exponential": TransferFunction("exponential", 2.0),
    "linear": TransferFunction("linear", 0.8),
    "table": TABLE,
}


def _per_voxel(tf, d_seq):
    """Independent oracle: Eqs. 21-22 evaluated literally for one ray (float64)."""
    o = tf.opacity(np.asarray(d_seq, np.float32)).astype(np.float64)
    c = tf.color(np.asarray(d_seq, np.float32)).astype(np.float64)
    trans = np.concatenate([[1.0], np.cumprod(1 - o)[:-1]])
    return (c * (o * trans)[:, None]).sum(axis=0), 1 - np.prod(1 - o)


@pytest.mark.parametrize("name", list(TFS))
def test_one_voxel_segments_reproduce_raycast_exactly(name):
    tf = TFS[name]
    rng = np.random.default_rng(0)
    vol = rng.random((5, 6, 7), dtype=np.float32)
    view = orthographic_view(vol.shape, (0, 0, 1))  # rays along +axis 2, one per (i0, i1)
    img = raycast(vol, view, tf, early_exit=0.0)
    # Map pixels to voxel columns with the view itself.
    r, c = np.mgrid[0 : view.height, 0 : view.width]
    p = view.pixel_to_point(c, r, np.zeros(c.shape)).round().astype(int)
    cols = vol[p[..., 0], p[..., 1], :]  # (H, W, n2), front (i2 = 0) first
    acc_rgb = np.zeros((view.height, view.width, 3), np.float32)
    acc_a = np.zeros((view.height, view.width), np.float32)
    for i in range(vol.shape[2]):
        rgb, a = aggregate(tf, cols[..., i], np.float32(1))
        composite_front_to_back(acc_rgb, acc_a, rgb, a)
    np.testing.assert_array_equal(img[..., :3], acc_rgb)
    np.testing.assert_array_equal(img[..., 3], acc_a)
    # ... and both equal the literal Eqs. 21-22.
    want_c, want_a = _per_voxel(tf, cols[2, 3])
    np.testing.assert_allclose(acc_rgb[2, 3], want_c, atol=2e-6)
    np.testing.assert_allclose(acc_a[2, 3], want_a, atol=2e-6)


@pytest.mark.parametrize("name", list(TFS))
@pytest.mark.parametrize("d", [0.0, 0.13, 0.5, 0.97, 1.0])
def test_constant_density_macro_voxel_is_exact(name, d):
    # For constant density, Eqs. 26 and 28 are exact for any n (closed form of Eqs. 21-22).
    tf = TFS[name]
    for n in (1, 2, 5, 16):
        rgb, a = aggregate(tf, np.float32(n * d), np.float32(n))
        want_c, want_a = _per_voxel(tf, [d] * n)
        np.testing.assert_allclose(a, want_a, atol=2e-6)
        np.testing.assert_allclose(rgb, want_c, atol=2e-6)


def test_exponential_sum_is_exact_eq24():
    tf = TransferFunction("exponential", 1.7)
    rng = np.random.default_rng(1)
    d = rng.random((100, 9)).astype(np.float32)
    _, a = aggregate(tf, d.sum(axis=1), np.float32(9))
    want = 1 - np.prod(1 - tf.opacity(d).astype(np.float64), axis=1)
    np.testing.assert_allclose(a, want, rtol=1e-5)
    np.testing.assert_allclose(a, 1 - np.exp(-1.7 * d.astype(np.float64).sum(axis=1)), rtol=1e-5)


def test_fractional_lengths_compose():
    # (1-O)^a (1-O)^b = (1-O)^(a+b): a 2.5-voxel segment equals 1 + 1 + 0.5 composited.
    for tf in TFS.values():
        d = np.float32(0.4)
        rgb, a = aggregate(tf, d * np.float32(2.5), np.float32(2.5))
        acc_rgb, acc_a = np.zeros(3, np.float32), np.zeros((), np.float32)
        for n in (1.0, 1.0, 0.5):
            composite_front_to_back(acc_rgb, acc_a, *aggregate(tf, d * np.float32(n), n))
        np.testing.assert_allclose(acc_a, a, atol=2e-6)
        np.testing.assert_allclose(acc_rgb, rgb, atol=2e-6)


def test_xray_is_eq27_and_plain_sum():
    tf = TransferFunction("xray", 0.5)
    s = np.array([0.0, 1.0, 3.5, -0.25], np.float32)
    rgb, a = aggregate(tf, s, np.float32(4))
    np.testing.assert_array_equal(rgb, np.repeat(0.5 * s[:, None], 3, axis=1))
    np.testing.assert_array_equal(a, 0)
    acc_rgb, acc_a = np.zeros((4, 3), np.float32), np.zeros(4, np.float32)
    for _ in range(3):
        composite_front_to_back(acc_rgb, acc_a, rgb, a)
    np.testing.assert_allclose(acc_rgb, 3 * rgb)
    assert np.all(acc_a == 0)
    assert aggregate(tf, s, 1.0, compact=True)[0].shape == (4, 1)


def test_composite_two_segments_closed_form():
    acc_rgb = np.array([[0.1, 0.2, 0.3]], np.float32)
    acc_a = np.array([0.4], np.float32)
    composite_front_to_back(
        acc_rgb, acc_a, np.array([[0.5, 0.5, 0.25]], np.float32), np.float32(0.5)
    )
    np.testing.assert_allclose(acc_rgb, [[0.1 + 0.6 * 0.5, 0.2 + 0.6 * 0.5, 0.3 + 0.6 * 0.25]])
    np.testing.assert_allclose(acc_a, [0.4 + 0.6 * 0.5])


@pytest.mark.parametrize("kind", ["exponential", "linear", "table", "xray"])
@pytest.mark.parametrize("k", [0.0, 1.0, 1e30])
def test_edge_cases_are_finite(kind, k):
    if kind == "table":
        tf = TransferFunction(
            "table", k, opacity_table=TABLE.opacity_table, color_table=TABLE.color_table
        )
    else:
        tf = TransferFunction(kind, k)
    s = np.array([0.0, 0.0, -3.0, 2.0, 1e-30, 50.0, 0.5], np.float32)
    n = np.array([0.0, 3.0, 2.0, 0.0, 1e-30, 10.0, 1e-8], np.float32)
    rgb, a = aggregate(tf, s, n)
    assert np.isfinite(rgb).all() and np.isfinite(a).all()
    assert a.min() >= 0 and a.max() <= 1
    if kind != "xray":
        # n = 0 or sum D <= 0: nothing; premultiplied colour never exceeds opacity.
        assert np.all(a[[0, 1, 2, 3]] == 0) and np.all(rgb[[0, 1, 2, 3]] == 0)
        assert np.all(rgb <= a[:, None] + 1e-7)
        if k == 0:
            assert np.all(a == 0)


def test_clamping_of_avg_density():
    tf = TransferFunction("linear", 0.5)
    # D_avg = 3 is clamped to 1 -> O = 0.5 per voxel over 2 voxels.
    rgb, a = aggregate(tf, np.float32(6), np.float32(2))
    np.testing.assert_allclose(a, 0.75, rtol=1e-6)
    np.testing.assert_allclose(rgb, [0.75] * 3, rtol=1e-6)


def test_opacity_one_saturates():
    tf = TransferFunction("linear", 4.0)  # O(D) = 1 for D >= 0.25
    rgb, a = aggregate(tf, np.float32(0.6), np.float32(2))
    assert a == 1 and np.allclose(rgb, 0.3)


def test_aggregate_avg_broadcast_and_compact():
    tf = TransferFunction("exponential")
    rgb, a = aggregate_avg(tf, np.full((2, 3), 0.5, np.float32), np.float32(2), compact=True)
    assert rgb.shape == (2, 3, 1) and a.shape == (2, 3)
    rgb, _ = aggregate_avg(tf, np.full((2, 3), 0.5, np.float32), np.float32(2))
    assert rgb.shape == (2, 3, 3)


def test_aggregate_avg_refuses_xray():
    with pytest.raises(CvrSettingsError):
        aggregate_avg(TransferFunction("xray"), np.float32(0.5), np.float32(1))


def test_xray_alpha():
    s = np.array([-1.0, 0.0, 0.5, 2.0, 1e30], np.float32)
    np.testing.assert_allclose(xray_alpha(s, 2.0), [0, 0, 1 - np.exp(-1.0), 1 - np.exp(-4.0), 1])
    np.testing.assert_allclose(xray_alpha(2.0 * s), xray_alpha(s, 2.0))
    assert np.all(xray_alpha(s, 0.0) == 0)
    assert xray_alpha(s).dtype == np.float32


def test_finish_rgba():
    tf = TransferFunction("exponential")
    acc = np.full((2, 2, 1), 0.25, np.float32)
    out = finish_rgba(tf, acc, np.full((2, 2), 0.5, np.float32))
    assert out.shape == (2, 2, 4) and out.dtype == np.float32
    np.testing.assert_array_equal(out[..., :3], 0.25)
    np.testing.assert_array_equal(out[..., 3], 0.5)
    out = finish_rgba(
        TransferFunction("xray", 3.0),
        np.full((2, 2, 1), 2.0, np.float32),
        np.zeros((2, 2), np.float32),
    )
    np.testing.assert_allclose(out[..., 3], 1 - np.exp(-2.0))


def _naive_window_min(image, starts, size):
    """Window minima by a loop over windows, edge pixels repeated outside the image."""
    H, W = image.shape
    out = []
    for (c, r), (S_r, S_c) in zip(starts, size, strict=True):
        rows = np.clip(np.arange(r, r + S_r), 0, H - 1)
        cols = np.clip(np.arange(c, c + S_c), 0, W - 1)
        out.append(image[np.ix_(rows, cols)].min())
    return np.array(out)


@pytest.mark.parametrize("seed", range(6))
def test_windows_open_matches_a_loop(seed):
    """Early termination's window test: the summed-area count agrees with a loop over each
    window's minimum, for windows inside, across the edge and wholly outside the image, one
    size for all and one per window."""
    rng = np.random.default_rng(seed)
    H, W = (int(x) for x in rng.integers(1, 30, 2))
    image = rng.random((H, W)).astype(np.float32)
    image[rng.random((H, W)) < rng.uniform(0.3, 1.0)] = 1.0  # closed pixels
    B = 80
    starts = np.stack([rng.integers(-15, W + 15, B), rng.integers(-15, H + 15, B)], axis=1)
    size = (int(rng.integers(1, 12)), int(rng.integers(1, 12)))
    ref = _naive_window_min(image, starts, [size] * B)
    level = np.float32(0.999)
    np.testing.assert_array_equal(windows_open(image, starts, size, level), ref < level)
    sizes = rng.integers(1, 12, (B, 2))
    ref = _naive_window_min(image, starts, sizes)
    np.testing.assert_array_equal(windows_open(image, starts, sizes, level), ref < level)
    # a table kept by the caller gives the same answers without the image
    table = open_count_table(image, level)
    assert table[-1, -1] == np.count_nonzero(image < level)
    np.testing.assert_array_equal(windows_open(None, starts, sizes, level, table), ref < level)
    # both outcomes occur, so the comparison can fail
    assert (ref < level).any() and (ref >= level).any() or H * W < 4


def test_windows_open_edges():
    """No windows, an all-open and an all-closed image, a one-pixel image."""
    image = np.full((5, 7), 0.5, np.float32)
    assert windows_open(image, np.zeros((0, 2), np.int64), (3, 3), 0.999).shape == (0,)
    st = np.array([[0, 0], [-10, -10], [6, 4], [20, 20]])
    assert windows_open(image, st, (2, 2), 0.999).all()
    assert not windows_open(np.ones((5, 7), np.float32), st, (2, 2), 0.999).any()
    one = np.zeros((1, 1), np.float32)
    assert windows_open(one, st, (4, 1), 0.5).all()


@pytest.mark.parametrize("kind", ["linear", "table"])
def test_nan_path_length_with_a_floor_is_a_transparent_segment(kind):
    """A NaN length (no path) with the renderers' positive floor gives no light and no
    opacity for the averaging transfer functions, not NaN."""
    tf = TFS[kind]
    rgb, a = aggregate(
        tf, np.array([0.5, 0.5], np.float32), np.array([np.nan, 2.0], np.float32),
        compact=True, min_len=0.25, mass_min_len=0.25,
    )  # fmt: skip
    assert np.isfinite(rgb).all() and np.isfinite(a).all()
    assert rgb[0].max() == 0 and a[0] == 0 and a[1] > 0
