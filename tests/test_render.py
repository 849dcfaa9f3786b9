"""Compressed-domain rendering (paper Sec. 3) against the ray-casting ground truth."""

import numpy as np
import pytest
from phantoms import blob_phantom as phantom

from core import codec
from core.errors import CvrSettingsError
from core.render import pipeline as render
from core.render import raycast
from core.render.camera import View, orthographic_view
from core.render.layers import LayerSettings
from core.render.perspective import PerspectiveView
from core.render.transfer import TransferFunction
from core.volume import as_volume

XRAY = TransferFunction("xray", 1.0)


def encode(a, n, **kw):
    kw.setdefault("psnr", 80.0)
    return codec.encode(as_volume(a), codec.EncodeSettings(block=n, **kw))


def density(cv):
    return (codec.decode(cv) - cv.value_min) / cv.value_range


def mse255(img, ref):
    return float(np.mean(((img - ref) * 255.0 / ref.max()) ** 2))


@pytest.mark.parametrize("n", [2, 3, 4, 8])
@pytest.mark.parametrize("quality", ["paper", "balanced"])
@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("sign", [1, -1])
def test_axis_aligned_xray_is_exact(n, quality, axis, sign):
    a = phantom()
    cv = encode(a, n)
    d = np.zeros(3)
    d[axis] = sign
    view = orthographic_view(a.shape, d)
    ref = raycast.line_integrals(density(cv), view)
    img = render.render(cv, view, XRAY, quality=quality).rgba[..., 0]
    np.testing.assert_allclose(img, ref, atol=2e-4 * ref.max())


@pytest.mark.parametrize("n", [4, 8])
@pytest.mark.parametrize("view_dir", [(0.3, 0.5, 0.8), (1, 1, 1), (-0.2, 0.9, -0.4)])
def test_oblique_xray_conserves_mass_and_is_close(n, view_dir):
    a = phantom()
    cv = encode(a, n)
    view = orthographic_view(a.shape, view_dir)
    ref = raycast.line_integrals(density(cv), view)
    img = render.render(cv, view, XRAY).rgba[..., 0]
    assert img.sum() == pytest.approx(ref.sum(), rel=2e-3)  # Eq. 15: the mass of the volume
    assert mse255(img, ref) < 1.5
    paper = render.render(cv, view, XRAY, quality="paper").rgba[..., 0]
    assert mse255(paper, ref) > mse255(img, ref)  # the exact slice beats trilinear (Table 3)


def test_hard_edges_match_trilinear_ray_sums():
    """On a hard-edged ball the band-limited projection differs from the trilinear ray sums
    (Table 3's floor, the same for one whole-volume subcube); the default "tent" slice, the
    trilinear interpolant's own spectrum, removes that floor for oblique views."""
    a = phantom((16, 16, 16), edge=0)
    view = orthographic_view(a.shape, (0.36, 0.48, 0.8))
    cv = encode(a, 4)
    ref = raycast.line_integrals(density(cv), view)
    # per-subcube compositing: 3x-oversampled tent slices placed on the output pixels
    tent = mse255(render.render(cv, view, XRAY, compositing="subcubes").rgba[..., 0], ref)
    whole = mse255(
        render.render(encode(a, 16), view, XRAY, compositing="subcubes").rgba[..., 0], ref
    )
    assert tent < 0.5 and whole < 0.5
    # layer compositing: the cubic warp from the base plane is the residual (measured 2.76);
    # a base plane at half the pixel size brings it to the same floor (measured 0.24)
    assert mse255(render.render(cv, view, XRAY).rgba[..., 0], ref) < 3.0
    from core.render import shear_warp

    settings = LayerSettings(margin=3, slabs=1, spacing_factor=0.5)
    rgb, *_ = shear_warp.render_layers(cv, view, XRAY, settings)
    assert mse255(rgb[..., 0], ref) < 0.5
    from core.render import fourier_projection

    plan = fourier_projection.plan_projection(view, 4, 0, "exact", 3, 1, "band")
    assert plan.oversample == 1
    band = fourier_projection.plan_projection(view, 4, 0, "exact", 3, 1, "tent")
    assert band.oversample == 3 and band.band.dtype == np.float32


def test_sum_of_subcubes_equals_whole_volume_projection():
    """Eq. 15: projecting subcubes and summing equals projecting the whole volume at once."""
    a = phantom((16, 16, 16))
    view = orthographic_view(a.shape, (0.36, 0.48, 0.8))
    whole = render.render(encode(a, 16), view, XRAY, quality="high").rgba[..., 0]
    for n in (4, 8):
        parts = render.render(encode(a, n), view, XRAY, quality="high").rgba[..., 0]
        assert mse255(parts, whole) < 0.5


def test_overlapped_subcubes_count_only_their_own_voxels():
    a = phantom()
    view = orthographic_view(a.shape, (0.3, 0.5, 0.8))
    img0 = render.render(encode(a, 4, overlap=0), view, XRAY).rgba[..., 0]
    img1 = render.render(encode(a, 4, overlap=1), view, XRAY).rgba[..., 0]
    # no ((n+2)/n)^3 double counting: the same mass and image up to the codec's error
    assert img1.sum() == pytest.approx(img0.sum(), rel=2e-3)
    np.testing.assert_allclose(img1, img0, atol=3e-3 * img0.max())


@pytest.mark.parametrize("kind", ["exponential", "linear"])
@pytest.mark.parametrize("view_dir", [(1, 0, 0), (0.3, 0.5, 0.8)])
def test_opacity_render_close_to_ray_casting(kind, view_dir):
    a = phantom()
    cv = encode(a, 4)
    tf = TransferFunction(kind, 1.0)
    view = orthographic_view(a.shape, view_dir)
    ref = raycast.raycast(density(cv), view, tf)
    out = render.render(cv, view, tf).rgba
    assert np.all((out[..., 3] >= 0) & (out[..., 3] <= 1))
    # colour MSE in the paper's 0..255 scaling (the macro-voxel model is approximate: Table 4)
    assert mse255(out[..., 0], ref[..., 0]) < 60
    assert np.abs(out[..., 3] - ref[..., 3]).mean() < 0.02
    # thinner macro-voxels (depth slabs) are closer along the axis (Table 4's trend)
    if view_dir == (1, 0, 0):
        fast = render.render(cv, view, tf, quality="fast").rgba
        assert mse255(out[..., 0], ref[..., 0]) < 0.5 * mse255(fast[..., 0], ref[..., 0])


def test_exponential_constant_slab_matches_closed_form():
    """Eq. 24 is exact: a constant slab's opacity is 1 - exp(-k D L) for any subcube size."""
    a = np.zeros((16, 16, 16), np.float32)
    a[4:12] = 1.0  # slab 8 voxels thick along axis 0, D = 1
    for n in (2, 4, 8):
        cv = encode(a, n)
        for k in (0.05, 0.3):
            out = render.render(
                cv, orthographic_view(a.shape, (1, 0, 0)), TransferFunction("exponential", k)
            ).rgba
            centre = out[8, 8, 3]
            assert centre == pytest.approx(1 - np.exp(-k * 8), abs=2e-4)


@pytest.mark.parametrize(
    "tf",
    [
        TransferFunction("exponential", 0.0),
        TransferFunction("exponential", 1e30),
        TransferFunction("linear", 1e30),
        TransferFunction("linear", 0.0),
        TransferFunction("xray", 1e6),
    ],
)
def test_extreme_transfer_functions_give_finite_images(tf):
    a = phantom()
    cv = encode(a, 4)
    out = render.render(cv, orthographic_view(a.shape, (0.3, 0.5, 0.8)), tf)
    assert np.isfinite(out.rgba).all()
    assert out.rgba[..., 3].min() >= 0 and out.rgba[..., 3].max() <= 1


def test_table_tf_with_opacity_zero_and_one():
    a = phantom()
    cv = encode(a, 4)
    t = np.linspace(0, 1, 16)
    view = orthographic_view(a.shape, (1, 1, 0))
    for op in (np.zeros(16), np.ones(16)):
        tf = TransferFunction("table", 1.0, opacity_table=op, color_table=np.stack([t] * 3, 1))
        out = render.render(cv, view, tf).rgba
        assert np.isfinite(out).all()
        if op[0] == 0:
            assert out.max() == 0


def test_empty_volume_renders_transparent():
    cv = encode(np.zeros((8, 9, 10), np.float32), 4)
    for tf in (XRAY, TransferFunction("exponential", 1.0)):
        out = render.render(cv, orthographic_view((8, 9, 10), (0.2, 0.3, 0.9)), tf)
        assert not out.rgba.any() and out.stats.projected == 0


def test_skips_do_not_change_the_image():
    a = np.zeros((32, 32, 32), np.float32)
    a[4:14, 6:16, 3:20] = phantom((10, 10, 17))
    cv = encode(a, 4)
    view = orthographic_view(a.shape, (0.3, 0.5, 0.8))
    tf = TransferFunction("exponential", 2.0)
    ref = render.render(
        cv, view, tf, skip_empty=False, skip_offscreen=False, early_termination=False
    )
    fast = render.render(cv, view, tf)
    assert fast.stats.projected < ref.stats.projected
    np.testing.assert_allclose(fast.rgba, ref.rgba, atol=1e-5)
    # off-screen: a window onto a corner of the volume
    small = View(view.pixel_to_index, 12, 10)
    r1 = render.render(cv, small, tf)
    r2 = render.render(cv, small, tf, skip_offscreen=False)
    assert r1.stats.offscreen > 0
    np.testing.assert_allclose(r1.rgba, r2.rgba, atol=1e-6)


def test_early_termination_on_an_opaque_volume():
    a = np.full((24, 24, 24), 100.0, np.float32)
    a[0, 0, 0] = 0.0
    cv = encode(a, 4)
    view = orthographic_view(a.shape, (1, 0.1, 0.05))
    tf = TransferFunction("exponential", 50.0)
    eps = 1e-3
    on = render.render(cv, view, tf, eps=eps, batch_pixels=4000)
    off = render.render(cv, view, tf, early_termination=False, batch_pixels=4000)
    assert on.stats.terminated > 0
    assert np.abs(on.rgba - off.rgba).max() <= eps


def test_batch_size_does_not_change_the_result():
    a = phantom()
    cv = encode(a, 4)
    view = orthographic_view(a.shape, (0.3, 0.5, 0.8))
    tf = TransferFunction("linear", 1.0)
    r1 = render.render(cv, view, tf, batch_pixels=1 << 22, early_termination=False)
    r2 = render.render(cv, view, tf, batch_pixels=500, early_termination=False)
    np.testing.assert_allclose(r1.rgba, r2.rgba, atol=1e-5)


def test_pixel_larger_than_voxel_keeps_mass():
    a = phantom()
    cv = encode(a, 4)
    fine = orthographic_view(a.shape, (0.3, 0.5, 0.8))
    coarse = orthographic_view(a.shape, (0.3, 0.5, 0.8), pixel_size=2.5)
    m_fine = render.render(cv, fine, XRAY).rgba[..., 0].sum()
    m_coarse = render.render(cv, coarse, XRAY).rgba[..., 0].sum() * 2.5**2
    # band limiting at the coarse pixels' Nyquist rings slightly past the framed box
    assert m_coarse == pytest.approx(m_fine, rel=1e-2)


def _perspective_line_integrals(dens, pv, step=0.25):
    from scipy.ndimage import map_coordinates

    d = pv.ray_directions()
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    far = np.linalg.norm(pv.eye) + 2 * max(dens.shape)
    s = np.arange(0, far, step)
    out = np.zeros(d.shape[:2])
    for si in s:
        p = pv.eye + si * d
        out += map_coordinates(dens, p.reshape(-1, 3).T, order=1, cval=0.0).reshape(out.shape)
    return out * step


def test_perspective_xray_close_to_perspective_ray_sums():
    a = phantom((16, 16, 16))
    cv = encode(a, 4)
    dens = density(cv)
    eye = np.array([-40.0, 7.5, 7.5])
    # camera looking along +axis 0; 48x48 pixels, 0.8 voxel per pixel at distance 47.5
    f = 47.5 / 0.8
    K = np.array([[0, 0, -24], [0, 1, 0], [1, 0, 0]], float)  # columns: right, down, centre
    K = np.array([[0.0, 0.0, f], [0.0, 1.0, -24.0], [1.0, 0.0, -24.0]])
    pv = PerspectiveView(eye, K, 48, 48)
    img = render.render(cv, pv, XRAY).rgba[..., 0]
    ref = _perspective_line_integrals(dens, pv)
    assert img.sum() > 0
    assert mse255(img, ref) < 25


def test_bad_arguments():
    cv = encode(phantom(), 4)
    view = orthographic_view(cv.shape, (1, 0, 0))
    with pytest.raises(CvrSettingsError, match="quality"):
        render.render(cv, view, XRAY, quality="ultra")
    with pytest.raises(CvrSettingsError, match="eps"):
        render.render(cv, view, XRAY, eps=0)
    with pytest.raises(CvrSettingsError, match="View"):
        render.render(cv, "front", XRAY)


@pytest.mark.parametrize("view_dir", [(1, 0, 0), (0.6, 0.64, 0.48)])
def test_depth_is_where_the_volume_is_seen(view_dir):
    a = np.zeros((24, 24, 24), np.float32)
    a[10:12] = 1.0  # a thin opaque slab around i0 = 10.5
    cv = encode(a, 4)
    view = orthographic_view(a.shape, view_dir)
    res = render.render(cv, view, TransferFunction("exponential", 20.0))
    seen = res.rgba[..., 3] > 0.5
    assert seen.sum() > 20
    # ray parameter of the slab's mid-plane at each seen pixel
    r, c = np.nonzero(seen)
    o = view.pixel_to_point(c, r, np.zeros_like(c, dtype=float))
    d = view.pixel_to_index[:3, 2]
    t_slab = (10.5 - o[:, 0]) / d[0]
    # depth resolution is the macro-voxel: a segment mid-point, within about n voxels
    np.testing.assert_allclose(res.depth[seen], t_slab, atol=cv.settings.block + 1)
    assert np.isinf(res.depth[res.rgba[..., 3] == 0]).all()


def test_magnified_views_have_no_lattice_artefacts():
    """Pixels smaller than voxels: the slice stops at the voxel band (no replica dots)."""
    a = phantom()
    cv = encode(a, 4)
    view = orthographic_view(a.shape, (0.3, 0.5, 0.8), pixel_size=0.25)
    ref = raycast.line_integrals(density(cv), view)
    img = render.render(cv, view, XRAY).rgba[..., 0]
    assert mse255(img, ref) < 3.0
    assert img.sum() * 0.25**2 == pytest.approx(ref.sum() * 0.25**2, rel=5e-3)
