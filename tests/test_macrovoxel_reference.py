"""The spatial macro-voxel reference (tests/macrovoxel_reference.py) against closed forms."""

from __future__ import annotations

import numpy as np
import pytest
from macrovoxel_reference import (
    composite_segments,
    macrovoxel_render,
    segment_table,
)

from core.render.camera import View, orthographic_view
from core.render.raycast import line_integrals, raycast
from core.render.transfer import TransferFunction

TFS = {
    "exponential": TransferFunction("exponential", 3.0),
    "linear": TransferFunction("linear", 0.7),
    "table": TransferFunction(
        "table",
        1.5,
        opacity_table=[0.0, 0.1, 0.6, 0.2, 1.0],
        color_table=[[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]],
    ),
}
AXES = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
OBLIQUE = [(0.3, 0.5, 0.81), (1, 1, 1), (-0.7, 0.2, 0.4)]
SHAPE = (13, 10, 11)  # no side a multiple of the subcube sizes used


@pytest.fixture(scope="module")
def density():
    rng = np.random.default_rng(7)
    d = rng.random(SHAPE).astype(np.float32)
    d[:, :3] *= 0.1  # some nearly empty space and a sharp step
    return d


@pytest.mark.parametrize("name", list(TFS))
@pytest.mark.parametrize("axis", AXES)
def test_n1_axis_views_are_the_ray_caster(density, name, axis):
    # Axis-aligned views sample voxel centres one voxel apart: every sample is its own
    # macro-voxel, and Eqs. 26/28 with n = 1 are the per-voxel Eqs. 19-20.
    tf = TFS[name]
    view = orthographic_view(SHAPE, axis)
    ref = raycast(density, view, tf, early_exit=0.0)
    got = macrovoxel_render(density, view, tf, 1)
    np.testing.assert_allclose(got, ref, rtol=0, atol=2e-6)


@pytest.mark.parametrize("name", list(TFS))
def test_n1_half_pixel_offset_is_the_ray_caster(density, name):
    # Samples between voxel centres (pixel grid shifted by half a voxel), still one per cell.
    tf = TFS[name]
    v = orthographic_view(SHAPE, (0, 1, 0))
    m = v.pixel_to_index.copy()
    m[:3, 3] += 0.5 * m[:3, 0] + 0.25 * m[:3, 1]
    view = View(m, v.width, v.height)
    np.testing.assert_allclose(
        macrovoxel_render(density, view, tf, 1),
        raycast(density, view, tf, early_exit=0.0),
        atol=2e-6,
    )


@pytest.mark.parametrize("n", [1, 2, 4, 32])
@pytest.mark.parametrize("direction", AXES[:3] + OBLIQUE)
def test_xray_is_the_line_integral(density, n, direction):
    tf = TransferFunction("xray", 0.5)
    view = orthographic_view(SHAPE, direction, pixel_size=0.8)
    got = macrovoxel_render(density, view, tf, n)
    want = 0.5 * line_integrals(density, view)
    np.testing.assert_allclose(got[..., 0], want, rtol=2e-5, atol=2e-5)


@pytest.mark.parametrize("n", [2, 3, 4, 8, 32])
@pytest.mark.parametrize("direction", AXES + OBLIQUE)
def test_exponential_opacity_is_exact(density, n, direction):
    # Eq. 24: O_sub = 1 - exp(-k sum D) exactly, so the accumulated alpha is the ray caster's.
    tf = TFS["exponential"]
    view = orthographic_view(SHAPE, direction)
    got = macrovoxel_render(density, view, tf, n)
    ref = raycast(density, view, tf, early_exit=0.0)
    np.testing.assert_allclose(got[..., 3], ref[..., 3], atol=1e-5)


@pytest.mark.parametrize("n", [2, 4, 5, 32])
@pytest.mark.parametrize("axis", AXES)
def test_exponential_constant_density_equals_ray_caster(n, axis):
    # Constant density: D_avg is every sample's value, so Eq. 28 is exact as well.
    d = np.full(SHAPE, 0.37, np.float32)
    tf = TFS["exponential"]
    view = orthographic_view(SHAPE, axis)
    np.testing.assert_allclose(
        macrovoxel_render(d, view, tf, n), raycast(d, view, tf, early_exit=0.0), atol=2e-6
    )


def test_one_macro_voxel_is_the_closed_form(density):
    # n >= max(shape): one segment per ray inside the voxel box; Eqs. 26/28 on the ray's mean
    # density.  A zero border makes the interpolant's outer shell empty, so the sum is the
    # whole line integral and the length the number of samples in [-1/2, N - 1/2).
    d = np.zeros(SHAPE, np.float32)
    d[1:-1, 1:-1, 1:-1] = density[1:-1, 1:-1, 1:-1]
    tf = TFS["linear"]
    view = orthographic_view(SHAPE, (0.3, 0.5, 0.81))
    got = macrovoxel_render(d, view, tf, 64)
    x = line_integrals(d, view).reshape(-1)
    o = view.ray_origins().reshape(-1, 3)
    u = view.view_dir
    t = np.stack([(-0.5 - o) / u, (np.array(SHAPE) - 0.5 - o) / u])
    s_in, s_out = t.min(axis=0).max(axis=1), t.max(axis=0).min(axis=1)
    cnt = np.maximum(np.ceil(s_out) - np.ceil(s_in), 0)  # integers s in [s_in, s_out)
    p = np.flatnonzero(cnt > 0)
    assert p.size > 50
    d_avg = np.clip(x[p] / cnt[p], 0, 1)
    o_sub = 1 - (1 - np.minimum(1, 0.7 * d_avg)) ** cnt[p]
    np.testing.assert_allclose(got[..., 3].reshape(-1)[p], o_sub, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(got[..., 0].reshape(-1)[p], d_avg * o_sub, rtol=1e-4, atol=1e-5)


def test_segment_table_sums_to_the_line_integral(density):
    view = orthographic_view(SHAPE, (1, 1, 1))
    tab = segment_table(density, view, 4)
    x = np.bincount(tab["pix"], weights=tab["sum"], minlength=view.width * view.height)
    np.testing.assert_allclose(x, line_integrals(density, view).reshape(-1), rtol=1e-5, atol=1e-5)
    assert tab["length"].min() >= 1.0
    assert np.all(np.diff(tab["depth"])[np.diff(tab["pix"]) == 0] > 0)  # front to back


def test_smaller_subcubes_are_closer_to_ray_casting(density):
    # Table 4's trend on a smooth volume: the aggregate approximation improves as n shrinks.
    x = np.linspace(0, 1, SHAPE[0])[:, None, None]
    smooth = (
        0.5
        + 0.5
        * np.sin(3 * x + np.linspace(0, 2, SHAPE[1])[None, :, None])
        * np.cos(np.linspace(0, 3, SHAPE[2]))[None, None, :]
    ).astype(np.float32)
    tf = TFS["linear"]
    view = orthographic_view(SHAPE, (0.3, 0.5, 0.81))
    ref = raycast(smooth, view, tf, early_exit=0.0)
    errs = [float(np.mean((macrovoxel_render(smooth, view, tf, n) - ref) ** 2)) for n in (1, 4, 16)]
    assert errs[0] < errs[1] < errs[2]


@pytest.mark.parametrize("direction", [(0, 1, 0)] + OBLIQUE)
def test_table_composite_is_the_marching_composite(density, direction):
    # Sorting segments by subcube centre depth is the order along the ray (parallel views).
    tf = TFS["table"]
    view = orthographic_view(SHAPE, direction)
    tab = segment_table(density, view, 4)
    got = composite_segments(tf, tab["pix"], tab["sum"], tab["length"], (view.height, view.width))
    np.testing.assert_allclose(got, macrovoxel_render(density, view, tf, 4), atol=2e-6)


@pytest.mark.parametrize("direction", [(0, 1, 0)] + OBLIQUE)
def test_voxel_attribution_conserves_mass_and_length(density, direction):
    view = orthographic_view(SHAPE, direction)
    a = segment_table(density, view, 4, attribution="voxel")
    npix = view.width * view.height
    x = np.bincount(a["pix"], weights=a["sum"], minlength=npix)
    np.testing.assert_allclose(x, line_integrals(density, view).reshape(-1), rtol=1e-5, atol=1e-5)
    ones = np.ones(SHAPE, np.float32)
    length = np.bincount(a["pix"], weights=a["length"], minlength=npix)
    np.testing.assert_allclose(length, line_integrals(ones, view).reshape(-1), rtol=1e-5, atol=1e-5)
    assert (a["block"] >= 0).all()


@pytest.mark.parametrize("direction", [(0, 1, 0), (0, 0, -1)] + OBLIQUE)
@pytest.mark.parametrize("n, slabs", [(4, 2), (4, 4), (6, 3)])
def test_slabs_are_thinner_macro_voxels(density, direction, n, slabs):
    # Depth slabs (the renderer's option): the table composite is the marching one; one-voxel
    # slabs on an axis view make every sample its own segment, i.e. the ray caster.
    tf = TFS["linear"]
    view = orthographic_view(SHAPE, direction)
    got = macrovoxel_render(density, view, tf, n, slabs=slabs)
    tab = segment_table(density, view, n, slabs=slabs)
    np.testing.assert_allclose(
        composite_segments(tf, tab["pix"], tab["sum"], tab["length"], (view.height, view.width)),
        got,
        atol=2e-6,
    )
    if slabs == n and direction in AXES:
        np.testing.assert_allclose(got, raycast(density, view, tf, early_exit=0.0), atol=2e-6)
    own = segment_table(density, view, n, attribution="voxel", slabs=slabs)
    x = np.bincount(own["pix"], weights=own["sum"], minlength=view.width * view.height)
    np.testing.assert_allclose(x, line_integrals(density, view).reshape(-1), rtol=1e-5, atol=1e-5)
