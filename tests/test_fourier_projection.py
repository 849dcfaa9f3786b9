"""The separable slice of the base plane (core.render.fourier_projection) against the dense
per-point operator and numpy's inverse real FFT (an independent evaluation of the same
formula)."""

import numpy as np
import pytest
from phantoms import blob_phantom, skewed_view

from core import codec
from core.codec import blocks, hartley
from core.render import fourier_projection, shear_warp
from core.render.camera import orthographic_view
from core.volume import as_volume

OBLIQUE = [(0.3, 0.5, 0.8), (1, 1, 1), (-0.2, 0.9, -0.4), (0.05, -0.1, 1.0), (0.9, -0.3, 0.2)]


def _dense_images(plan, spec, phi):
    """The dense path: one operator row per slice point, then ``irfft2`` of the ramped slice
    on the (oversampled) grid, decimated."""
    g = fourier_projection._slice_exact(plan, spec)
    if plan.band is not None:
        g = g * plan.band
    S_r, S_c = plan.size
    o = plan.oversample
    w_r = np.fft.fftfreq(o * S_r) * o
    w_c = np.fft.rfftfreq(o * S_c) * o
    ramp = np.exp(2j * np.pi * phi[:, 1, None, None] * w_r[None, :, None])
    ramp = ramp * np.exp(2j * np.pi * phi[:, 0, None, None] * w_c[None, None, :])
    img = np.fft.irfft2(g * ramp[:, None], s=(o * S_r, o * S_c), axes=(2, 3))
    return o * o * img[:, :, ::o, ::o]


def _case(view_dir, n, overlap, slabs, kernel, shape=(20, 18, 22), oversample=1):
    vol = blob_phantom(shape, seed=3)
    cv = codec.encode(as_volume(vol), codec.EncodeSettings(block=n, overlap=overlap, psnr=45.0))
    view = orthographic_view(shape, view_dir, pixel_size=0.8)
    fr = shear_warp.base_frame(view, shape, n)
    plan = fourier_projection.plan_projection(
        fr.view, n, overlap, "exact", 3, slabs, kernel, oversample=oversample
    )
    ids = np.asarray(cv.block_ids)
    spec = codec.render_spectra(cv, ids)
    own = blocks.block_origins(cv.grid, n, ids).astype(float)
    return plan, spec, own, fr


@pytest.mark.parametrize("view_dir", OBLIQUE + [(0, 1, 0), (0, 0, -1)])
@pytest.mark.parametrize("n, overlap, slabs", [(4, 0, 1), (4, 1, 2), (8, 0, 3), (8, 1, 8)])
@pytest.mark.parametrize("kernel", ["tent", "band", "bilinear"])
def test_separable_slice_equals_dense_operator(view_dir, n, overlap, slabs, kernel):
    plan, spec, own, fr = _case(view_dir, n, overlap, slabs, kernel)
    axes = fourier_projection.separable_axes(plan)
    assert axes is not None and axes[0] == fr.axis
    img, starts = fourier_projection.project_blocks(plan, spec, own - overlap)
    T0 = plan.view.pixel_to_index[:3, 3]
    q = ((own - T0) @ plan.linv.T)[:, :2]
    ref = _dense_images(plan, spec, starts + 0.5 - q)
    assert img.dtype == np.float32 and img.shape == ref.shape
    np.testing.assert_allclose(img, ref, atol=2e-5 * np.abs(ref).max())
    # slabs are exact sub-sums: together they are the whole subcube's projection
    if slabs > 1:
        one = fourier_projection.plan_projection(plan.view, n, overlap, "exact", 3, 1, kernel, 1)
        whole, _ = fourier_projection.project_blocks(one, spec, own - overlap)
        np.testing.assert_allclose(img.sum(axis=1), whole[:, 0], atol=2e-5 * np.abs(ref).max())


def test_shared_and_per_subcube_phases_agree():
    """A batch whose subcubes share one sub-pixel phase folds the ramp into the inverse DFT;
    any other batch ramps each spectrum: both give the dense result."""
    plan, spec, own, _ = _case((0.3, 0.5, 0.8), 4, 1, 2, "tent")
    rng = np.random.default_rng(0)
    jitter = own + rng.uniform(-0.5, 0.5, own.shape)  # phases all different
    for origins in (own[:1].repeat(3, axis=0), jitter):
        img, starts = fourier_projection.project_blocks(plan, spec[:3], origins[:3] - 1)
        T0 = plan.view.pixel_to_index[:3, 3]
        q = ((origins[:3] - T0) @ plan.linv.T)[:, :2]
        ref = _dense_images(plan, spec[:3], starts + 0.5 - q)
        np.testing.assert_allclose(img, ref, atol=2e-5 * np.abs(ref).max())


@pytest.mark.parametrize("view_dir", OBLIQUE[:3])
@pytest.mark.parametrize("oversample", [2, 3])
@pytest.mark.parametrize("kernel", ["tent", "bilinear"])
def test_oversampled_separable_slice_equals_dense_operator(view_dir, oversample, kernel):
    """The slice at o times the band, the image on the o times finer grid, decimated (the
    bilinear kernel: only the pixel centres' rows and columns are computed)."""
    plan, spec, own, fr = _case(view_dir, 4, 1, 2, kernel, oversample=oversample)
    assert fourier_projection.separable_axes(plan) is not None
    for origins in (own, own[:1].repeat(4, axis=0)):  # per-subcube and shared phases
        img, starts = fourier_projection.project_blocks(plan, spec[: len(origins)], origins - 1)
        T0 = plan.view.pixel_to_index[:3, 3]
        q = ((origins - T0) @ plan.linv.T)[:, :2]
        ref = _dense_images(plan, spec[: len(origins)], starts + 0.5 - q)
        np.testing.assert_allclose(img, ref, atol=2e-5 * np.abs(ref).max())


def test_bilinear_weights_fold_into_the_two_factors():
    """The bilinear kernel is sinc^2 over the two in-plane axes of the slab axis, a product
    of a column and a row factor: the separable slice folds it (no (w_c, w_r) weights
    left); the tent's factor along the slab axis is not separable and stays."""
    for kernel in ("bilinear", "tent"):
        plan, *_ = _case((0.3, 0.5, 0.8), 4, 0, 2, kernel)
        a, r, c = fourier_projection.separable_axes(plan)
        k = plan.k_points
        sinc2 = np.sinc(k[..., r]) ** 2 * np.sinc(k[..., c]) ** 2
        if kernel == "tent":
            sinc2 = sinc2 * np.sinc(k[..., a]) ** 2
        np.testing.assert_allclose(plan.band, sinc2, rtol=1e-6)
        ops = fourier_projection._separable_ops(plan, (a, r, c))
        assert (ops["band"] is None) == (kernel == "bilinear")


@pytest.mark.parametrize("view_dir", [(0.3, 0.5, 0.8), (1, 1, 1), (-0.2, 0.9, -0.4)])
def test_bilinear_kernel_resamples_each_voxel_plane_bilinearly(view_dir):
    """Closed form: one hot voxel projects under the bilinear kernel to the bilinear tent
    (1 - |dc|)(1 - |dr|) around where the ray through it crosses the base plane, of total
    1 / |d_a| per unit base area.  The image is band-limited (4x oversampled here), so it
    matches to a few per cent of the peak; the tent kernel, which also smears the voxel
    along the shear, does not (measured 1.5-3.4 % against 10-39 %)."""
    shape, n = (12, 12, 12), 4
    view = orthographic_view(shape, view_dir)
    fr = shear_warp.base_frame(view, shape, n)
    blk = np.zeros((1, n, n, n))
    blk[0, 1, 2, 3] = 1.0
    origin = np.array([[4.0, 4.0, 4.0]])
    errs = {}
    for kernel in ("bilinear", "tent"):
        plan = fourier_projection.plan_projection(fr.view, n, 0, "exact", 3, 1, kernel, 4)
        img, st = fourier_projection.project_blocks(plan, hartley.dht3(blk), origin)
        M = plan.view.pixel_to_index
        q = ((origin[0] + [1, 2, 3] - M[:3, 3]) @ plan.linv.T)[:2]
        S_r, S_c = plan.size
        h = fr.spacing
        dc = (st[0, 0] + np.arange(S_c) + 0.5 - q[0]) * h
        dr = (st[0, 1] + np.arange(S_r) + 0.5 - q[1]) * h
        tent = np.outer(np.maximum(0, 1 - np.abs(dr)), np.maximum(0, 1 - np.abs(dc)))
        d = M[:3, 2] / np.linalg.norm(M[:3, 2])
        a = img[0, 0].astype(np.float64)
        np.testing.assert_allclose(a.sum() * h * h * np.abs(d).max(), 1.0, rtol=1e-4)
        errs[kernel] = np.abs(a / a.sum() - tent / tent.sum()).max() / (tent / tent.sum()).max()
    assert errs["bilinear"] < 0.05 < errs["tent"]


def _one_layer(own, fr):
    """The subcubes of the first layer on the base plane: one batch of a real render, which
    shares one sub-pixel phase."""
    return own[:, fr.axis] == own[0, fr.axis]


@pytest.mark.parametrize("view_dir", [(0.3, 0.5, 0.8), (-0.2, 0.9, -0.4), (0.9, -0.3, 0.2)])
@pytest.mark.parametrize(
    "n, overlap, slabs, oversample", [(4, 0, 1, 1), (4, 1, 2, 2), (8, 0, 8, 1), (8, 1, 3, 3)]
)
def test_fused_layer_projection_equals_the_dense_operator(
    view_dir, n, overlap, slabs, oversample, monkeypatch
):
    """One layer's batch with the separable bilinear weights takes the fused path (rows
    straight to pixels, only the pixel centres of an oversampled grid): the dense result."""
    plan, spec, own, fr = _case(view_dir, n, overlap, slabs, "bilinear", oversample=oversample)
    sel = _one_layer(own, fr)
    calls = []
    real = fourier_projection._project_fused
    monkeypatch.setattr(
        fourier_projection, "_project_fused", lambda *a: calls.append(1) or real(*a)
    )
    img, starts = fourier_projection.project_blocks(plan, spec[sel], own[sel] - overlap)
    assert calls, "the fused path was not taken"
    T0 = plan.view.pixel_to_index[:3, 3]
    q = ((own[sel] - T0) @ plan.linv.T)[:, :2]
    ref = _dense_images(plan, spec[sel], starts + 0.5 - q)
    np.testing.assert_allclose(img, ref, atol=2e-5 * np.abs(ref).max())


@pytest.mark.parametrize("kernel", ["bilinear", "tent"])
@pytest.mark.parametrize("layer", [False, True])
def test_voxel_blocks_project_like_their_spectra(kernel, layer):
    """Blocks without overlap given as voxel values (coarse levels) meet the slice's phases
    directly: the same images as their DHT spectra, on the fused path (one layer, bilinear)
    and on the others."""
    plan, spec, own, fr = _case((0.3, 0.5, 0.8), 4, 0, 2, kernel)
    sel = _one_layer(own, fr) if layer else slice(None)
    vox = hartley.idht3(spec[sel])
    a, starts = fourier_projection.project_blocks(plan, spec[sel], own[sel])
    b, _ = fourier_projection.project_blocks(plan, vox, own[sel], voxels=True)
    np.testing.assert_allclose(b, a, atol=2e-5 * np.abs(a).max())
    q = ((own[sel] - plan.view.pixel_to_index[:3, 3]) @ plan.linv.T)[:, :2]
    ref = _dense_images(plan, spec[sel], starts + 0.5 - q)
    np.testing.assert_allclose(b, ref, atol=2e-5 * np.abs(ref).max())


def test_general_views_are_not_separable():
    """Only views whose pixel rows and columns follow index axes take the separable path."""
    shape = (20, 18, 22)
    for view in (skewed_view(shape), orthographic_view(shape, (0.3, 0.5, 0.8))):
        plan = fourier_projection.plan_projection(view, 4, 1, "exact", 3, 1, "tent", 1)
        assert fourier_projection.separable_axes(plan) is None
    base = shear_warp.base_frame(orthographic_view(shape, (0.3, 0.5, 0.8)), shape, 4)
    plan = fourier_projection.plan_projection(base.view, 4, 1, "trilinear", 3, 1, "tent", 1)
    assert fourier_projection.separable_axes(plan) is None


def test_constant_and_zero_spectra():
    """Zero spectra project to zero; a constant subcube projects to its path lengths."""
    plan, spec, own, _ = _case((1, 1, 1), 4, 0, 2, "tent")
    zero, _ = fourier_projection.project_blocks(plan, np.zeros_like(spec[:2]), own[:2])
    assert np.all(zero == 0)
    const = hartley.dht3(np.ones((1, 4, 4, 4)))  # a subcube of ones
    img, _ = fourier_projection.project_blocks(plan, const, own[:1])
    # a block of ones holds 64 voxels of mass; base pixels have area h^2 on the plane
    # i_a = const, which rays along the unit view d cross at cos = |d_a|: the line integrals
    # summed over the plane give 64 / |d_a|
    M = plan.view.pixel_to_index
    h = np.abs(M[:3, 0]).max()
    d = M[:3, 2] / np.linalg.norm(M[:3, 2])
    np.testing.assert_allclose(img.sum() * h * h, 64.0 / np.abs(d).max(), rtol=1e-4)
