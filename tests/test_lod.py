"""Coarse levels of detail (core.render.lod) and the minifying warp (core.render.shear_warp)."""

from collections import defaultdict

import numpy as np
import pytest
from phantoms import blob_phantom as phantom

from core import codec
from core.codec import blocks, hartley, zigzag
from core.errors import CvrInputError, CvrSettingsError
from core.render import fourier_projection, lod, raycast, shear_warp
from core.render import pipeline as render
from core.render.camera import orthographic_view
from core.render.layers import LayerSettings
from core.render.transfer import TransferFunction
from core.volume import as_volume
from tests.test_render import XRAY, density, mse255

EXP = TransferFunction("exponential", 1.0)


def _encode(a, n=8, overlap=0, transform=None):
    return codec.encode(
        as_volume(a), codec.EncodeSettings(block=n, overlap=overlap, transform=transform)
    )


def _box_mean(dens: np.ndarray, shape_blocks, s: int) -> np.ndarray:
    """The independent reference: zero-pad, then average s^3 cubes in space."""
    P = np.zeros(tuple(np.asarray(shape_blocks) * s))
    P[: dens.shape[0], : dens.shape[1], : dens.shape[2]] = dens
    g0, g1, g2 = (x // s for x in P.shape)
    return P.reshape(g0, s, g1, s, g2, s).mean(axis=(1, 3, 5))


@pytest.mark.parametrize("overlap", [0, 1])
@pytest.mark.parametrize("s", [2, 4, 8])
def test_super_blocks_are_the_box_filtered_decoded_volume(s, overlap, monkeypatch):
    """With every zig-zag position read (no prefix), exactly the spatial box filter."""
    monkeypatch.setattr(lod, "PREFIX_RANKS", 100.0)
    rng = np.random.default_rng(s + overlap)
    a = (rng.random((37, 29, 45)) * 100).astype(np.float32)
    a[:, :, 30:] = 0  # some empty subcubes
    cv = _encode(a, 8, overlap)
    dens = density(cv)
    src = lod.coarse_blocks(cv, s)
    assert src.scale == s and src.n == 8 and src.overlap == 0 and src.voxels
    assert src.shape == tuple(-(-np.asarray(a.shape) // s))
    ids = src.block_ids
    got = src.spectra(ids, src.decode(ids), np.arange(len(ids))) / s
    full = np.zeros(tuple(np.asarray(src.grid) * 8))
    for b, o in zip(got, blocks.block_origins(src.grid, 8, ids), strict=True):
        full[o[0] : o[0] + 8, o[1] : o[1] + 8, o[2] : o[2] + 8] = b
    ref = _box_mean(dens, np.asarray(src.grid) * 8, s)
    np.testing.assert_allclose(full, ref, atol=2e-6 * max(1.0, np.abs(ref).max()))
    # a super-block is empty exactly when every subcube under it is
    fine = cv.empty.reshape(cv.grid)
    for J in np.argwhere(src.empty.reshape(src.grid)):
        assert fine[tuple(slice(j * s, (j + 1) * s) for j in J)].all()


@pytest.mark.parametrize("overlap", [0, 1])
def test_prefix_matrix_and_coefficients_match_the_full_path(overlap):
    """The prefix route (dequantize the first zig-zag positions, one real matrix) equals
    the full route (scatter the spectrum, :func:`lod.box_filter`) on those positions."""
    rng = np.random.default_rng(5)
    a = (rng.random((32, 24, 40)) * 50).astype(np.float32)
    cv = _encode(a, 8, overlap, "dht")
    m, n = cv.m, 8
    rows = codec.entropy_rows(cv)
    P = lod.prefix_length(m)
    assert 0 < P < m**3
    assert lod.prefix_length(m, "paper") == m**3
    order = zigzag.coefficient_order(m)
    full = codec.spectra_from_rows(cv, rows, np.float64, 0.5).reshape(len(rows), -1)
    vals = codec.prefix_coefficients(cv, rows, P, 0.5)
    np.testing.assert_allclose(vals, full[:, order[:P]], rtol=1e-6, atol=1e-7)
    cut = np.zeros_like(full)
    cut[:, order[:P]] = full[:, order[:P]]
    for s in (2, 4):
        ref = lod.box_filter(cut.reshape(-1, m, m, m), overlap, n, s).reshape(len(rows), -1)
        got = vals @ lod._prefix_box(m, overlap, n, s, "ranked", P)
        np.testing.assert_allclose(got, ref, atol=1e-5 * np.abs(ref).max())


def test_dct_prefix_matrix_gives_the_box_means_of_the_inverse_dct():
    """DCT files: the prefix (``u + v + w`` up to the band) times the matrix equals the box
    means, in space, of the inverse DCT of those coefficients alone (an independent route)."""
    rng = np.random.default_rng(6)
    a = (rng.random((32, 24, 40)) * 50).astype(np.float32)
    cv = _encode(a, 8, 0, "dct")
    m, n = cv.m, 8
    rows = codec.entropy_rows(cv)
    P = lod.prefix_length(m, "paper", "dct")
    assert P == lod.prefix_length(m)  # the same band as the DHT's prefix, the same count
    order = zigzag.coefficient_order(m, "paper")
    vals = codec.prefix_coefficients(cv, rows, P, 0.5)
    cut = np.zeros((len(rows), m**3))
    cut[:, order[:P]] = vals
    vox = codec.transforms.idct3(cut.reshape(-1, m, m, m))
    for s in (2, 4):
        t = n // s
        ref = vox.reshape(-1, t, s, t, s, t, s).mean(axis=(2, 4, 6)).reshape(len(rows), -1)
        got = vals @ lod._prefix_box(m, 0, n, s, "paper", P, "dct")
        np.testing.assert_allclose(got, ref, atol=1e-5 * np.abs(ref).max())


def test_default_prefix_keeps_a_smooth_volume_and_edge_subcubes_exact():
    """Interior subcubes of a smooth volume lose little to the prefix; subcubes crossing
    the volume's faces are read whole (their noise outside the volume is cropped)."""
    g = np.mgrid[0:40, 0:36, 0:44].astype(np.float32)
    a = 100 * np.exp(-(((g[0] - 20) / 9) ** 2 + ((g[1] - 17) / 8) ** 2 + ((g[2] - 22) / 10) ** 2))
    cv = _encode(a)
    dens = density(cv)
    src = lod.coarse_blocks(cv, 2)
    ids = src.block_ids
    got = src.spectra(ids, src.decode(ids), np.arange(len(ids))) / 2
    full = np.zeros(tuple(np.asarray(src.grid) * 8))
    for b, o in zip(got, blocks.block_origins(src.grid, 8, ids), strict=True):
        full[o[0] : o[0] + 8, o[1] : o[1] + 8, o[2] : o[2] + 8] = b
    ref = _box_mean(dens, np.asarray(src.grid) * 8, 2)
    rel = np.sqrt(np.mean((full - ref) ** 2) / np.mean(ref**2))
    assert rel < 0.03, rel  # measured 0.021: what the prefix drops is the blocks' own edges
    # the subcubes crossing the far faces (axis 1 from 32, axis 2 from 40) are exact
    edge = np.zeros(full.shape, bool)
    edge[:, 16:, :] = edge[:, :, 20:] = True
    np.testing.assert_allclose(full[edge], ref[edge], atol=1e-5)


def test_decoder_stop_reads_only_the_prefix():
    rng = np.random.default_rng(6)
    a = (rng.random((24, 24, 24)) * 50).astype(np.float32)
    cv = _encode(a)
    rows = codec.entropy_rows(cv)
    for stop in (1, 2, 30, cv.encoded.row_length, 10**6):
        part = codec.entropy_rows(cv, stop=stop)
        k = min(stop, rows.shape[1])
        np.testing.assert_array_equal(part[:, :k], rows[:, :k])
        assert not part[:, k:].any()
    for bad in (0, True, 2.5):
        with pytest.raises(CvrInputError, match="stop"):
            codec.entropy_rows(cv, stop=bad)


def test_box_filter_matches_the_inverse_transform():
    rng = np.random.default_rng(3)
    h = rng.normal(size=(6, 10, 10, 10))
    vox = hartley.idht3(h)[:, 1:9, 1:9, 1:9]
    ref = vox.reshape(6, 4, 2, 4, 2, 4, 2).mean(axis=(2, 4, 6))
    np.testing.assert_allclose(lod.box_filter(h, 1, 8, 2), ref, atol=1e-4)


def test_empty_positions_give_zero_blocks_and_batches_keep_order():
    a = np.zeros((32, 32, 32), np.float32)
    a[2:14, 3:30, 5:9] = 7.0
    cv = _encode(a)
    src = lod.coarse_blocks(cv, 2)
    ids = np.arange(src.empty.size)
    stored = ids[~src.empty]
    dec = src.decode(stored)
    pos = np.full(len(ids), -1)
    pos[~src.empty] = np.arange(len(stored))
    allb = src.spectra(ids, dec, pos)
    assert not allb[src.empty].any()
    part = stored[::-1]  # any order, any subset of the decoded group
    # Batches of another size may take another BLAS kernel: equal to float32 rounding.
    tol = 64 * np.finfo(np.float32).eps * float(np.abs(allb).max())
    got = src.spectra(part, dec, np.arange(len(stored))[::-1])
    np.testing.assert_allclose(got, allb[part], rtol=0, atol=tol)


def test_level_choice_and_slabs():
    assert lod.choose_level(2.67, 8, 1.0, 8) == 2
    assert lod.choose_level(4.0, 8, 1.0, 8) == 4
    assert lod.choose_level(9.0, 8, 1.0, 4) == 4  # capped
    assert lod.choose_level(9.0, 4, 1.0, 8) == 4  # must divide n
    assert lod.choose_level(1.9, 8, 1.0, 8) == 1
    assert lod.choose_level(9.0, 8, 0.0, 8) == 1  # ratio 0: never
    assert [lod.coarse_slabs(3, 8, s) for s in (2, 4)] == [8, 8]
    assert [lod.coarse_slabs(1, 8, s) for s in (2, 4, 8)] == [2, 4, 8]
    assert lod.coarse_slabs(6, 16, 2) == 16
    with pytest.raises(CvrSettingsError, match="power of two"):
        lod.coarse_blocks(_encode(np.ones((16, 16, 16), np.float32)), 3)


def test_coarse_view_keeps_pixels_rays_and_t():
    shape = (40, 30, 50)
    view = orthographic_view(shape, (0.3, 0.5, 0.8), pixel_size=2.5)
    cview = lod.coarse_view(view, 4)
    c, r, t = np.array([3.0, 10.5]), np.array([7.0, 2.0]), np.array([5.0, 40.0])
    fine = view.pixel_to_point(c, r, t)
    coarse = cview.pixel_to_point(c, r, t)
    np.testing.assert_allclose(fine, 4 * coarse + 1.5, atol=1e-9)  # i = s y + (s - 1)/2


@pytest.mark.parametrize("view_dir", [(0.3, 0.5, 0.8), (-0.6, 0.2, 0.7)])
def test_voxel_blocks_project_like_their_spectra(view_dir):
    rng = np.random.default_rng(4)
    f = rng.random((5, 8, 8, 8))
    view = orthographic_view((40, 40, 40), view_dir, size=(64, 64), pixel_size=1.3)
    fr = shear_warp.base_frame(view, (40, 40, 40), 8, 1.0, margin=4)
    org = rng.integers(0, 30, (5, 3)).astype(float)
    for slabs in (1, 3):
        plans = [
            fourier_projection.plan_projection(fr.view, 8, 0, "exact", 3, slabs, "tent", 1)
            for _ in range(2)
        ]
        a, sa = fourier_projection.project_blocks(plans[0], hartley.dht3(f), org)
        b, sb = fourier_projection.project_blocks(plans[1], f, org, voxels=True)
        np.testing.assert_array_equal(sa, sb)
        np.testing.assert_allclose(b, a, atol=1e-5 * np.abs(a).max())
    with pytest.raises(CvrSettingsError, match="overlap"):
        p1 = fourier_projection.plan_projection(fr.view, 8, 1, "exact", 3, 1, "tent", 1)
        fourier_projection.project_blocks(p1, f, org, voxels=True)


def _zoomed_out(a, ps, view_dir=(0.3, 0.5, 0.8)):
    size = int(np.ceil(np.linalg.norm(a.shape) / ps))
    return orthographic_view(a.shape, view_dir, size=(size, size), pixel_size=ps)


@pytest.mark.parametrize("view_dir", [(0.3, 0.5, 0.8), (0.9, -0.2, 0.3)])
def test_coarse_xray_keeps_the_mass_and_the_antialiased_image(view_dir):
    """X-ray sums are linear, so a coarse level changes only the detail finer than its
    voxels: the mass is kept and the image stays about as close to a 4x4-supersampled ray
    casting as the stored subcubes' render (on this small hard-edged phantom; on MNI and a
    256^3 phantom at 4.5 and 9 voxels per pixel, levels of half the base spacing halved the
    error: 0.24 / 1.62 -> 0.13 / 0.65 and 1.23 / 6.42 -> 0.62 / 2.85)."""
    a = phantom((64, 56, 72), edge=0.7)
    cv = _encode(a)
    dens = density(cv)
    for ps, levels in ((4.0, (1, 2)), (8.0, (1, 2, 4))):
        view = _zoomed_out(a, ps, view_dir)
        ref = raycast.supersampled(dens, view, XRAY)[..., 0]
        err = {}
        for level in levels:
            settings = LayerSettings(
                margin=3, slabs=1, lod_ratio=2.0 if level > 1 else 0.0, max_level=level
            )
            rgb, _, _ = shear_warp.render_layers(
                cv, view, XRAY, settings, stats=(st := defaultdict(float))
            )
            assert st["level"] == level
            mass = rgb.sum() * ps * ps / dens.sum()
            assert abs(mass - 1) < 0.02, (level, mass)
            err[level] = mse255(rgb[..., 0], ref)
        assert max(err.values()) < 1.5 * err[1] + 0.05, (ps, err)


def test_render_uses_coarse_levels_for_fast_only():
    a = phantom((48, 48, 48), edge=0.7)
    cv = _encode(a)
    view = _zoomed_out(a, 4.0)
    for tf in (XRAY, EXP):
        assert render.render(cv, view, tf, quality="fast").stats.level == 2
        bal = render.render(cv, view, tf).stats
        assert bal.level == 1 and bal.spacing == pytest.approx(1.0)


def test_xray_zoomed_out_on_a_voxel_plane_is_the_box_filtered_projection():
    """X-ray sums are linear, yet a base plane at the pixels (and a coarse level) samples
    the projection at the pixel centres; the default keeps the plane at the voxels and the
    warp box-filters it, as the supersampled ray casting does (the CT head at 4 voxels per
    pixel: MSE 3.95 with the plane at the pixels, 0.11 by default; ``python -m benchmarks
    accuracy``)."""
    a = phantom((48, 48, 48), edge=0.7)
    cv = _encode(a)
    view = _zoomed_out(a, 4.0)
    ref = raycast.supersampled(density(cv), view, XRAY)[..., 0]
    err = {}
    for q in ("fast", "balanced"):
        img = render.render(cv, view, XRAY, quality=q).rgba[..., 0]
        err[q] = float(np.mean(((img - ref) * 255.0 / ref.max()) ** 2))
    assert err["balanced"] < 0.5 * err["fast"] and err["balanced"] < 0.5, err


def test_opacity_on_a_voxel_plane_averaged_down_beats_a_pixel_spaced_plane():
    """Opacity is not linear in density: averaging density over a coarse pixel before
    compositing (a base plane at the pixel) darkens and thickens opaque edges.  Against a
    4x4-supersampled ray casting, the voxel-spaced plane that the warp averages down is
    closer (measured on MNI at 4.5 / 9 voxels per pixel: MSE 318 / 750 -> 41 / 34)."""
    a = phantom((48, 48, 48), edge=0.7) * 4.0
    cv = _encode(a)
    dens = density(cv)
    view = _zoomed_out(a, 4.0)
    ref = raycast.supersampled(dens, view, EXP)
    err = {}
    for name, cap in (("pixel", np.inf), ("voxel", 1.0)):
        settings = LayerSettings(margin=3, slabs=3, min_spacing=1.0, max_spacing=cap)
        rgb, al, _ = shear_warp.render_layers(
            cv, view, EXP, settings, stats=(st := defaultdict(float))
        )
        assert st["spacing"] == (pytest.approx(1.0) if cap == 1.0 else 4.0)
        err[name] = mse255(rgb[..., 0], ref[..., 0])
    assert err["voxel"] < 0.5 * err["pixel"], err


def test_minifying_warp_is_a_box_filter():
    """A base image of 1-pixel stripes seen through output pixels 4 base pixels wide:
    point sampling aliases to 0 or 1, the minifying warp gives the mean, 1/2."""
    Hb, Wb = 64, 64
    base = np.zeros((1, Hb, Wb), np.float32)
    base[0, :, ::2] = 1.0
    alpha = base[0].copy()
    depth = np.where(alpha > 0, 5.0, np.nan).astype(np.float32)
    y, x = np.mgrid[0:12, 0:12] + 0.5
    u, v = 8 + 4.0 * x, 8 + 4.0 * y  # output pixel centres, 4 base pixels apart
    assert shear_warp.minify_samples(u, v) == (4, 4)
    rgb, a, d = shear_warp.resample_base(base, alpha, depth, u, v, xray=False, minify=True)
    np.testing.assert_allclose(a, 0.5, atol=1e-6)
    np.testing.assert_allclose(rgb[..., 0], 0.5, atol=1e-6)
    np.testing.assert_allclose(d, 5.0, atol=1e-5)
    # without minify (a plane finer than the pixels on request): point samples alias
    _, a_pt, _ = shear_warp.resample_base(base, alpha, depth, u + 0.5, v, xray=False)
    assert set(np.round(np.unique(a_pt), 6)) == {1.0}  # every sample on an even column
    # no minification at one base pixel per output pixel: the plain samples
    assert shear_warp.minify_samples(u / 4, v / 4) == (1, 1)


def test_minified_render_edges_stay_finite_and_premultiplied():
    a = np.zeros((40, 40, 40), np.float32)
    a[10:30, 10:30, 10:30] = 1e6  # opaque cube, huge range
    cv = _encode(a)
    for q in ("fast", "balanced"):
        res = render.render(cv, _zoomed_out(a, 5.0), EXP, quality=q)
        rgba = res.rgba
        assert np.isfinite(rgba).all()
        assert (rgba[..., 3] <= 1 + 1e-6).all() and (rgba[..., :3] <= rgba[..., 3:] + 1e-6).all()
        assert np.isfinite(res.depth[rgba[..., 3] > 0.01]).all()


def test_far_pinhole_camera_caps_the_plane_and_averages_down():
    """A pinhole camera whose pixels are several voxels wide: opacity is composited on a
    plane of one far-face voxel (capped) and averaged down, closer to a supersampled
    perspective ray casting than the plane at the pixel."""
    from core.render import perspective_shear_warp
    from core.render.perspective import framing_camera

    a = phantom((40, 36, 44), edge=0.7) * 4.0
    cv = _encode(a)
    dens = density(cv)
    pv = framing_camera(a.shape, (0.4, 0.5, 0.8), 3.0, 16)  # about 5 voxels per pixel
    ref = raycast.supersampled(dens, pv, EXP, 4)
    fr = perspective_shear_warp.perspective_frame(pv, a.shape, min_spacing=1.0, max_spacing=1.0)
    assert fr.capped
    err = {}
    for name, cap in (("pixel", np.inf), ("voxel", 1.0)):
        st = defaultdict(float)
        settings = LayerSettings(margin=3, slabs=3, min_spacing=1.0, max_spacing=cap)
        rgb, al, depth = perspective_shear_warp.render_perspective(cv, pv, EXP, settings, stats=st)
        assert np.isfinite(rgb).all() and np.isfinite(depth[al > 0.01]).all()
        err[name] = mse255(rgb[..., 0], ref[..., 0])
    assert err["voxel"] < 0.7 * err["pixel"], err


@pytest.mark.parametrize(
    "tf",
    [
        TransferFunction("linear", 0.3),
        EXP,
        TransferFunction("table", 1.0, opacity_table=np.array([0, 0.05, 0.3, 0.8])),
    ],
    ids=["linear", "exponential", "table"],
)
def test_coarse_opacity_keeps_the_light_of_fine_voxels(tf):
    """Opacity at a coarse level: sums and path lengths both in fine voxels (with path
    lengths in coarse voxels all three cases fail these bounds, checked on a mutated copy),
    and depth slabs as thin as the fine level's."""
    a = phantom((64, 56, 72), edge=0.7) * 4.0
    cv = _encode(a)
    dens = density(cv)
    view = _zoomed_out(a, 4.0)
    ref = raycast.supersampled(dens, view, tf)[..., 0]
    out = {}
    for level in (1, 2):
        settings = LayerSettings(
            margin=3, slabs=3, min_spacing=1.0, max_spacing=2.0,
            lod_ratio=1.0 if level > 1 else 0.0, max_level=level,
        )  # fmt: skip
        rgb, _, _ = shear_warp.render_layers(
            cv, view, tf, settings, stats=(st := defaultdict(float))
        )
        assert st["level"] == level
        out[level] = (mse255(rgb[..., 0], ref), float(rgb[..., 0].sum() / ref.sum()))
    assert 0.85 < out[2][1] < 1.1, out
    assert out[2][0] < 3.0 * out[1][0] + 10.0, out


def test_capped_plane_stays_within_its_pixel_budget(monkeypatch):
    """A large volume far away: the cap would make a plane of its voxels; the budget raises
    the spacing until the plane fits, and the plane stays capped (averaged down) while it is
    still finer than the pixels."""
    shape, n = (64, 512, 512), 8
    view = orthographic_view(shape, (0.3, 0.5, 0.8), size=(48, 48), pixel_size=16.0)
    free = shear_warp.base_frame(view, shape, n, min_spacing=1.0)
    full = shear_warp.base_frame(view, shape, n, min_spacing=1.0, max_spacing=1.0)
    assert full.q == n and full.capped and not free.capped
    monkeypatch.setattr(shear_warp, "CAPPED_BASE_PIXELS", 100_000)
    fr = shear_warp.base_frame(view, shape, n, min_spacing=1.0, max_spacing=1.0)
    assert fr.view.width * fr.view.height <= 100_000 < full.view.width * full.view.height
    assert free.q < fr.q < n and fr.capped
    monkeypatch.setattr(shear_warp, "CAPPED_BASE_PIXELS", 10)  # nothing fits: the pixel plane
    fr = shear_warp.base_frame(view, shape, n, min_spacing=1.0, max_spacing=1.0)
    assert fr.q == free.q and not fr.capped
