"""Layer compositing on the base plane (core.render.shear_warp) against geometry and ray casting."""

import numpy as np
import pytest
from phantoms import skewed_view

from core import codec
from core.codec import blocks
from core.errors import CvrSettingsError
from core.render import fourier_projection, perspective_shear_warp, raycast, shear_warp
from core.render import pipeline as render
from core.render.camera import View, orthographic_view
from core.render.layers import LayerSettings
from core.render.transfer import TransferFunction
from core.volume import as_volume
from tests.test_render import XRAY, density, encode, mse255, phantom

OBLIQUE = [(0.3, 0.5, 0.8), (1, 1, 1), (-0.2, 0.9, -0.4), (0.05, -0.1, 1.0)]


@pytest.mark.parametrize("view_dir", OBLIQUE + [(1, 0, 0), (0, 0, -1)])
def test_warp_maps_output_rays_onto_base_rays(view_dir):
    shape = (20, 18, 22)
    view = orthographic_view(shape, view_dir, pixel_size=0.8)
    for v in (view, skewed_view(shape)):
        fr = shear_warp.base_frame(v, shape, 4)
        rng = np.random.default_rng(1)
        c, r, t = rng.random((3, 50)) * [[v.width], [v.height], [30.0]]
        p_out = v.pixel_to_point(c, r, t)
        u, w, tau = fr.warp @ np.stack([c + 0.5, r + 0.5, np.ones_like(c)])
        Mb = fr.view.pixel_to_index
        p_base = (Mb[:3, :3] @ np.stack([u, w, t + tau])).T + Mb[:3, 3]
        np.testing.assert_allclose(p_base, p_out, atol=1e-9)
        # the base plane is i_a = const and its pixel steps follow the other two axes
        assert Mb[fr.axis, 0] == Mb[fr.axis, 1] == 0


@pytest.mark.parametrize("view_dir", OBLIQUE)
def test_subcubes_of_a_layer_share_one_sub_pixel_phase(view_dir):
    """What makes overlap-add possible: within a layer the windows differ by whole pixels
    (multiples of q), so one slice phase serves all and no resampling is needed."""
    shape, n = (24, 20, 28), 4
    fr = shear_warp.base_frame(orthographic_view(shape, view_dir), shape, n)
    grid = blocks.block_grid(shape, n)
    own = blocks.block_origins(grid, n).astype(float)
    q = (own - fr.view.pixel_to_index[:3, 3]) @ np.linalg.inv(fr.view.pixel_to_index[:3, :3]).T
    for k in np.unique(own[:, fr.axis]):
        lay = q[own[:, fr.axis] == k, :2]
        diff = (lay - lay[0]) / fr.q
        np.testing.assert_allclose(diff, np.round(diff), atol=1e-9)


def test_base_spacing_follows_the_pixel_size_level_of_detail():
    shape, n = (32, 32, 32), 8
    d = (0.3, 0.5, 0.8)
    fine = shear_warp.base_frame(orthographic_view(shape, d, pixel_size=0.5), shape, n)
    unit = shear_warp.base_frame(orthographic_view(shape, d), shape, n)
    coarse = shear_warp.base_frame(orthographic_view(shape, d, pixel_size=3.0), shape, n)
    assert fine.q == 16 and unit.q == 8 and coarse.q == 3
    assert coarse.view.width * coarse.view.height < unit.view.width * unit.view.height / 4
    # never finer than MAX_Q_PER_VOXEL base pixels per voxel
    tiny = shear_warp.base_frame(orthographic_view(shape, d, pixel_size=0.01), shape, n)
    assert tiny.q == shear_warp.MAX_Q_PER_VOXEL * n


def test_min_spacing_floors_the_base_plane_at_the_voxels_not_coarser():
    shape, n = (32, 32, 32), 8
    d = (0.3, 0.5, 0.8)
    fine = orthographic_view(shape, d, pixel_size=0.5)
    assert shear_warp.base_frame(fine, shape, n, min_spacing=1.0).q == n  # h = 1 voxel
    assert shear_warp.base_frame(fine, shape, n, min_spacing=0.0).q == 2 * n
    # pixels coarser than the floor keep their own spacing (level of detail)
    coarse = orthographic_view(shape, d, pixel_size=3.0)
    assert shear_warp.base_frame(coarse, shape, n, min_spacing=1.0).q == 3
    assert render.QUALITY_PRESETS["balanced"].min_spacing == 1.0
    assert render.QUALITY_PRESETS["high"].min_spacing == 0.0


def test_layer_slabs_per_quality_and_subcube_size():
    """balanced: at least three slabs, none thicker than 1 voxel."""
    presets = render.QUALITY_PRESETS
    assert [presets["balanced"].slabs_for(n) for n in (2, 4, 8, 16, 32, 64)] == [
        3, 4, 8, 16, 32, 64,
    ]  # fmt: skip
    assert [presets["fast"].slabs_for(n) for n in (4, 16)] == [1, 1]
    assert [presets["high"].slabs_for(n) for n in (4, 16)] == [4, 16]


def test_kernel_and_window_margin_per_quality_and_transfer_function():
    """Oblique opacity renders at ``fast`` and ``balanced`` take the bilinear kernel with its
    tight window (2 base pixels past the voxels at one voxel per pixel); X-ray and ``high``
    keep the tent and its 1.5-voxel reach; axis-aligned views take the voxel band."""
    a = phantom((24, 24, 24))
    cv = encode(a, 8)
    exp = TransferFunction("exponential", 1.0)
    oblique = orthographic_view(a.shape, (0.3, 0.5, 0.8))
    seen = {}
    for name, view, tf, q in (
        ("balanced", oblique, exp, "balanced"), ("fast", oblique, exp, "fast"),
        ("xray", oblique, XRAY, "balanced"), ("high", oblique, exp, "high"),
        ("axis", orthographic_view(a.shape, (0, 0, 1)), exp, "balanced"),
    ):  # fmt: skip
        st = render.render(cv, view, tf, quality=q).stats
        seen[name] = (st.kernel, st.margin)
    assert seen == {
        "balanced": ("bilinear", 2), "fast": ("bilinear", 2), "xray": ("tent", 3),
        "high": ("tent", 4), "axis": ("band", 3),
    }  # fmt: skip


def test_render_passes_the_balanced_slabs_on(monkeypatch):
    seen = []
    real = shear_warp.render_layers

    def spy(cv, view, tf, settings, **kw):
        seen.append(settings.slabs)
        return real(cv, view, tf, settings, **kw)

    monkeypatch.setattr(shear_warp, "render_layers", spy)
    a = np.zeros((32, 32, 32), np.float32)
    a[8:24, 8:24, 8:24] = 1.0
    cv = codec.encode(as_volume(a), codec.EncodeSettings(block=16))
    view = orthographic_view(a.shape, (0.3, 0.5, 0.8))
    render.render(cv, view, TransferFunction("exponential", 1.0))
    assert seen == [16]


@pytest.mark.parametrize("view_dir", [(0.3, 0.5, 0.8), (0.05, -0.1, 1.0)])
def test_voxel_spaced_base_plane_on_fine_pixels_is_as_good_as_voxel_sized_pixels(view_dir):
    """Pixels of half a voxel with the base plane floored at one voxel (then the cubic warp):
    against ray casting it is as close as a render at one voxel per pixel, and the X-ray
    keeps the mass.  (Hard-edged phantom, measured: X-ray 0.03 / 0.99 against 0.04 / 1.31
    at voxel-sized pixels, exponential 3.9 / 9.9 against 4.4 / 10.4; the pixel-spaced base
    plane gets 0.006 / 0.02 and 3.1 / 3.4: it follows the trilinear interpolant's detail
    beyond the voxel grid's band, which the floor gives up.)"""
    a = phantom((24, 24, 24), edge=0.7)
    cv = encode(a, 4)
    fine = orthographic_view(a.shape, view_dir, pixel_size=0.5)
    unit = orthographic_view(a.shape, view_dir, pixel_size=1.0)
    for tf in (XRAY, TransferFunction("exponential", 1.0)):
        err = {}
        for name, view, floor in (("floor", fine, 1.0), ("unit", unit, 0.0)):
            ref = raycast.raycast(density(cv), view, tf)[..., 0]
            settings = LayerSettings(margin=3, slabs=3, min_spacing=floor)
            rgb, _, _ = shear_warp.render_layers(cv, view, tf, settings)
            err[name] = mse255(rgb[..., 0], ref)
            if tf.kind == "xray":
                ps = view.pixel_to_index[:3, 0] @ view.pixel_to_index[:3, 0]
                assert abs(rgb.sum() * ps / density(cv).sum() - 1) < 0.01
        assert err["floor"] < 1.25 * err["unit"] + 0.05, err


def test_base_image_too_large_is_refused_before_allocating():
    shape = (4096, 4096, 4096)
    v = orthographic_view(shape, (0.3, 0.5, 0.8), pixel_size=0.3, size=(60000, 60000))
    with pytest.raises(CvrSettingsError, match="base-plane image"):
        shear_warp.base_frame(v, shape, 8)


def test_volume_outside_the_image_renders_transparent_without_work():
    a = phantom()
    cv = encode(a, 4)
    v = orthographic_view(a.shape, (0.3, 0.5, 0.8))
    M = v.pixel_to_index.copy()
    M[:3, 3] += 500 * M[:3, 0]  # look 500 pixels to the side
    out = render.render(cv, View(M, v.width, v.height), TransferFunction("exponential", 1.0))
    assert not out.rgba.any() and out.stats.projected == 0


@pytest.mark.parametrize("kind", ["exponential", "linear"])
@pytest.mark.parametrize("view_dir", [(0.3, 0.5, 0.8), (1, 1, 1)])
def test_thin_layer_macro_voxels_beat_per_subcube_ones_off_axis(kind, view_dir):
    """Table 4's error is the macro-voxel model: it falls with the layers' thickness, and
    one-voxel layers (which tile every ray, with no sliver segments at subcube corners)
    beat the paper's per-subcube macro-voxels by far on dense blobs."""
    a = phantom((32, 32, 32))
    cv = encode(a, 8)
    tf = TransferFunction(kind, 1.0)
    view = orthographic_view(a.shape, view_dir)
    ref = raycast.raycast(density(cv), view, tf)[..., 0]
    err = []
    for slabs in (2, 4, 8):
        rgb, *_ = shear_warp.render_layers(cv, view, tf, LayerSettings(margin=3, slabs=slabs))
        err.append(mse255(rgb[..., 0], ref))
    assert err[2] < err[1] < err[0]
    sub = render.render(cv, view, tf, compositing="subcubes").rgba[..., 0]
    assert err[2] < 0.35 * mse255(sub, ref)
    high = render.render(cv, view, tf, quality="high")
    assert high.stats.compositing == "layers"
    assert mse255(high.rgba[..., 0], ref) < 4.0


def test_skewed_anisotropic_view_matches_ray_casting():
    a = phantom((24, 24, 24))
    cv = encode(a, 4)
    v = skewed_view(a.shape)
    ref = raycast.raycast(density(cv), v, XRAY)[..., 0]
    assert mse255(render.render(cv, v, XRAY).rgba[..., 0], ref) < 0.2  # measured 0.09
    tf = TransferFunction("exponential", 1.0)
    ref = raycast.raycast(density(cv), v, tf)[..., 0]
    lay = mse255(render.render(cv, v, tf).rgba[..., 0], ref)
    sub = mse255(render.render(cv, v, tf, compositing="subcubes").rgba[..., 0], ref)
    assert lay < 0.5 * sub  # measured 6.3 against 32


def test_finer_quality_is_closer_to_ray_casting():
    a = phantom((24, 24, 24), edge=0.7)
    cv = encode(a, 8)
    tf = TransferFunction("exponential", 1.0)
    view = orthographic_view(a.shape, (0.3, 0.5, 0.8))
    ref = raycast.raycast(density(cv), view, tf)[..., 0]
    err = [mse255(render.render(cv, view, tf, quality=q).rgba[..., 0], ref) for q in
           ("fast", "balanced", "high")]  # fmt: skip
    assert err[2] < err[1] < err[0]


def test_layer_compositing_needs_an_orthographic_non_paper_render():
    a = phantom()
    cv = encode(a, 4)
    v = orthographic_view(a.shape, (0.3, 0.5, 0.8))
    with pytest.raises(CvrSettingsError, match="paper"):
        render.render(cv, v, XRAY, quality="paper", compositing="layers")
    with pytest.raises(CvrSettingsError, match="compositing must be"):
        render.render(cv, v, XRAY, compositing="tiles")


def test_keys_cubic_reproduces_linear_ramps_and_bilinear_is_selectable():
    """The warp's interpolators are exact on affine images (away from the border)."""
    shape = (20, 18, 22)
    v = orthographic_view(shape, (0.3, 0.5, 0.8), pixel_size=0.7)
    fr = shear_warp.base_frame(v, shape, 4)
    Hb, Wb = fr.shape
    jj, ii = np.meshgrid(np.arange(Wb) + 0.5, np.arange(Hb) + 0.5)
    ramp = (0.01 * jj + 0.02 * ii).astype(np.float32)[None]
    A = fr.warp
    x = np.arange(v.width) + 0.5
    y = np.arange(v.height) + 0.5
    u = A[0, 0] * x[None, :] + A[0, 1] * y[:, None] + A[0, 2]
    w = A[1, 0] * x[None, :] + A[1, 1] * y[:, None] + A[1, 2]
    inner = (u > 3) & (u < Wb - 3) & (w > 3) & (w < Hb - 3)
    assert inner.mean() > 0.2
    for cubic in (True, False):
        rgb, *_ = shear_warp._warp(fr, v, ramp, None, None, None, True, cubic=cubic)
        np.testing.assert_allclose(rgb[..., 0][inner], (0.01 * u + 0.02 * w)[inner], atol=1e-5)


def test_plan_oversample_is_validated():
    v = orthographic_view((8, 8, 8), (0.3, 0.5, 0.8))
    assert fourier_projection.plan_projection(v, 4, 0, kernel="tent", oversample=1).oversample == 1
    with pytest.raises(CvrSettingsError, match="oversample"):
        fourier_projection.plan_projection(v, 4, 0, kernel="tent", oversample=0)


@pytest.mark.parametrize("kind", ["xray", "exponential"])
def test_warp_in_row_blocks_equals_one_block(monkeypatch, kind):
    """The warp resamples the output in blocks of rows (bounded temporaries): any block size,
    down to a single row, gives the same image, opacity and depth."""
    a = phantom((20, 18, 22))
    cv = encode(a, 4)
    view = orthographic_view(a.shape, (0.3, 0.5, 0.8), pixel_size=0.7)
    tf = TransferFunction(kind, 1.0)
    one = render.render(cv, view, tf)
    for block in (1, 2 * view.width + 5, 3 * view.width):  # one row, 2 rows + a partial end
        monkeypatch.setattr(shear_warp, "WARP_BLOCK_PIXELS", block)
        got = render.render(cv, view, tf)
        np.testing.assert_array_equal(got.rgba, one.rgba)
        np.testing.assert_array_equal(got.depth, one.depth)


def test_render_floors_the_base_plane_for_opacity_only():
    """``render`` passes the presets' floor: balanced opacity on half-voxel pixels gets a
    voxel-spaced base plane, X-ray and ``high`` the pixel's spacing; a pinhole camera's
    floor is one voxel of the far face."""
    from core.render.perspective import framing_camera

    a = phantom((24, 24, 24))
    cv = encode(a, 4)
    view = orthographic_view(a.shape, (0.3, 0.5, 0.8), pixel_size=0.5)
    tf = TransferFunction("exponential", 1.0)
    assert render.render(cv, view, tf).stats.spacing == 1.0
    assert render.render(cv, view, tf, quality="fast").stats.spacing == 1.0
    assert render.render(cv, view, tf, quality="high").stats.spacing == 0.5
    assert render.render(cv, view, XRAY).stats.spacing == 0.5
    pv = framing_camera(a.shape, (0.3, 0.5, 0.8), 2.0, 160)  # pixels far finer than voxels
    fr = perspective_shear_warp.perspective_frame(pv, a.shape)
    far = a.shape[fr.axis] - 0.5 if fr.forward > 0 else -0.5
    sigma_far = (fr.z0 - fr.eye[fr.axis]) / (far - fr.eye[fr.axis])
    assert fr.h < 0.5 * sigma_far  # the pixels alone would give a finer plane
    np.testing.assert_allclose(render.render(cv, pv, tf).stats.spacing, sigma_far)
    assert render.render(cv, pv, XRAY).stats.spacing == fr.h


def test_magnified_warp_keeps_colour_a_mix_of_its_neighbours():
    """An opaque edge magnified 20x: Keys cubic's negative lobes, clipped to premultiplied
    bounds, leave pixels with opacity and no colour (dark specks at a volume's silhouette);
    the automatic choice warps such images bilinearly, so colour / alpha stays within the
    neighbours' 0.1 .. 0.9."""
    Hb, Wb = 8, 12
    a = np.zeros((Hb, Wb), np.float32)
    a[:, 6:] = 1.0
    a[:, 5] = 0.05
    c = a * np.where(np.arange(Wb) >= 6, 0.9, 0.1)[None, :].astype(np.float32)
    u, v = np.meshgrid(np.linspace(2.0, 10.0, 161), [4.5])  # 0.05 base pixel per pixel
    depth = np.ones((Hb, Wb), np.float32)
    assert not shear_warp.warp_kernel_is_cubic(u, v, False)
    assert shear_warp.warp_kernel_is_cubic(u, v, True)  # X-ray sums keep the cubic
    ratios = {}
    for cubic in (None, True):
        rgb, alpha, _ = shear_warp.resample_base(c[None], a, depth, u, v, False, cubic)
        seen = alpha > 1e-3
        ratios[cubic] = (rgb[..., 0][seen] / alpha[seen]).min()
    assert ratios[None] >= 0.1 - 1e-6
    assert ratios[True] < 0.05  # what the automatic choice avoids


def test_warp_kernel_stays_cubic_near_one_base_pixel_per_pixel():
    x = np.arange(40) * 0.7 + 0.3  # 0.7 base pixel per output pixel (1.4x magnified)
    u, v = np.meshgrid(x, x[:30] * 0.9)
    assert shear_warp.warp_kernel_is_cubic(u, v, False)
    u2, v2 = np.meshgrid(np.arange(40) * 0.3, np.arange(30) * 0.3)  # 3.3x
    assert not shear_warp.warp_kernel_is_cubic(u2, v2, False)
    nan = np.full((5, 5), np.nan)
    assert shear_warp.warp_kernel_is_cubic(nan, nan, False)  # nothing to judge: default
