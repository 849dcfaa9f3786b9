"""The pinhole layer projector (core.render.perspective_shear_warp._Projector) and its pieces,
against independent straightforward forms: the shift phases, the whole projection in the
old per-plane form, the bilinear kernel's closed form for one voxel, the kernel choice of
pinhole renders (core.render.pipeline.QualityPreset.pinhole_window) and the general
overlap-add of core.render.layers on the projector's transposed image layout."""

from collections import defaultdict
from types import SimpleNamespace

import numpy as np
import pytest
from phantoms import blob_phantom

from core import codec
from core.codec import blocks
from core.errors import CvrSettingsError
from core.render import layers, perspective_shear_warp, perspective_split, raycast
from core.render import pipeline as render
from core.render.fourier_projection import _dirichlet, dft_from_dht, plane_idft
from core.render.layers import LayerSettings
from core.render.perspective import look_at
from core.render.perspective_shear_warp import (
    PerspectiveFrame,
    _phases,
    _Projector,
    perspective_frame,
)
from core.render.transfer import TransferFunction
from core.volume import as_volume
from tests.test_layers import _naive as _naive_overlap
from tests.test_perspective_shear_warp import CENTRE, SHAPE, _camera
from tests.test_render import density, mse255

N = 4  # block size of every encoded volume here
EXPONENTIAL = TransferFunction("exponential", 1.0)
XRAY = TransferFunction("xray", 1.0)


def _encode(a, overlap=0):
    return codec.encode(as_volume(a), codec.EncodeSettings(block=N, psnr=80.0, overlap=overlap))


@pytest.fixture(scope="module")
def blobs():
    """The 24x20x28 blobs, stored with overlap 0 and 1 (m = 4 and 6)."""
    a = blob_phantom(SHAPE, seed=7)
    return {ov: _encode(a, ov) for ov in (0, 1)}


def _one_layer(cv, offset, plane, seed):
    """A pinhole frame for the eye at ``CENTRE + offset`` (40x36, focal 50), the own
    origins of the stored subcubes whose layer starts at ``plane`` along its axis, and
    random stored spectra for them (float32)."""
    pv = look_at(CENTRE + np.asarray(offset, float), CENTRE, 40, 36, 50.0)
    frame = perspective_frame(pv, cv.shape, 1.0, margin=4)
    own = blocks.block_origins(cv.grid, N, np.asarray(cv.block_ids)).astype(np.float64)
    own = own[own[:, frame.axis] == plane]
    spec = np.random.default_rng(seed).standard_normal((len(own), cv.m, cv.m, cv.m))
    return frame, own, spec.astype(np.float32)


# ---------------------------------------------------------------------------------------
# 1. shift phases


@pytest.mark.parametrize("S", [1, 2, 3, 8, 13])
@pytest.mark.parametrize("o", [1, 2, 3])
@pytest.mark.parametrize("half", [True, False])
def test_phases_equal_the_closed_form(S, o, half):
    """exp(-2 pi i phi w) on rfftfreq / fftfreq (o S) * o, for offsets up to 100 pixels
    (the running product must not drift) and the Nyquist bin of even o S."""
    rng = np.random.default_rng(S * 10 + o)
    phi = np.concatenate([rng.uniform(-100.0, 100.0, 9), [0.0, 0.5, -0.25, 99.75]])
    phi = phi.reshape(13, 1) + np.array([0.0, 1e-3, 0.37])  # (13, 3): any leading shape
    w = (np.fft.rfftfreq(o * S) if half else np.fft.fftfreq(o * S)) * o
    want = np.exp(-2j * np.pi * phi[..., None] * w)
    got = _phases(phi, S, o, half)
    assert got.dtype == np.complex64
    assert got.shape == phi.shape + (len(w),)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5)


def test_phases_of_a_scalar_offset():
    got = _phases(np.float64(41.3), 7, 2, half=False)
    w = np.fft.fftfreq(14) * 2
    np.testing.assert_allclose(got, np.exp(-2j * np.pi * 41.3 * w), rtol=0, atol=1e-5)


# ---------------------------------------------------------------------------------------
# 2. the projector against the straightforward per-plane form


def _reference_projection(proj, frame, spec, idx, cv, kernel):
    """The projector's images in the old, per-subcube and per-plane form (complex128).

    Only the geometry (scales, plane origins, window starts and sizes, slab ranges,
    central rays, plane weights) is taken from ``proj``."""
    a, b, c = frame.axis, frame.rows_axis, frame.cols_axis
    h, o = frame.h, proj.o
    n, ov, m = cv.settings.block, cv.settings.overlap, cv.m
    S_r, S_c = proj.size
    B = spec.shape[0]
    F = dft_from_dht(spec, (b, c, a)).astype(np.complex128)  # (B, u_r, u_c, u_a)
    E = plane_idft(m, ov, n).astype(np.complex128)  # (u_a, x)
    planes = (F.reshape(-1, m) @ E).reshape(B, m, m, n)  # each own plane's 2-D spectrum
    w_c = np.fft.rfftfreq(o * S_c) * o  # cycles per base pixel
    w_r = np.fft.fftfreq(o * S_r) * o
    out = np.zeros((B, len(proj.ranges), S_r, S_c))
    for i, k in enumerate(idx):
        G = np.zeros((len(proj.ranges), len(w_r), len(w_c)), np.complex128)
        for j, (lo, hi) in enumerate(proj.ranges):
            for x in range(lo, hi):
                s = proj.sigma[k, x]
                kc, kr = w_c * s / h, w_r * s / h  # cycles per voxel of this plane
                Dc = _dirichlet(kc, m, ov, ov, n) * (np.sinc(kc) ** 2 * s / h)[:, None]
                Dr = _dirichlet(kr, m, ov, ov, n) * (np.sinc(kr) ** 2 * s / h)[:, None]
                val = Dr @ planes[i, :, :, x] @ Dc.T  # (w_r, w_c)
                # voxel y = 0 of the plane relative to the window's first pixel centre
                phi = proj.origin[k, x] - (proj.starts[k] + 0.5)
                val = val * np.exp(-2j * np.pi * phi[1] * w_r)[:, None]
                val = val * np.exp(-2j * np.pi * phi[0] * w_c)[None, :]
                if proj.plane_w is not None:
                    val = val * proj.plane_w[k, x]
                G[j] += val
        if kernel == "tent":
            # the slice theorem along the subcube's central ray d: k . d = 0 gives the
            # a-frequency of each in-plane frequency (at the middle plane's scale)
            d = proj.dirs[k]
            s = proj.sigma[k, n // 2]
            kb, kc = w_r[:, None] * s / h, w_c[None, :] * s / h
            G *= np.sinc(-(kb * d[b] + kc * d[c]) / d[a]) ** 2
        out[i] = np.fft.irfft2(G, s=(o * S_r, o * S_c))[:, ::o, ::o] * o * o
    return out


# (direction from the centre to the eye, z_range with first_plane_half, own voxel plane of
# the layer along the frame's axis)
PROJECTION_CASES = {
    "axis2-forward": ((-10.0, 7.0, -60.0), None, 8),
    "axis1-forward": ((5.0, -30.0, 8.0), None, 4),
    "axis2-backward": ((6.0, -4.0, 60.0), None, 12),
    "zone-forward": ((-10.0, 7.0, -60.0), (5.5, 17.5), 4),  # planes 4, 5 out, 6 half
    "zone-backward": ((6.0, -4.0, 60.0), (17.5, 5.5), 16),  # 18, 19 out, 17 half
    "axis0-forward": ((-60.0, 6.0, -9.0), None, 8),
}


@pytest.mark.parametrize("case", list(PROJECTION_CASES))
@pytest.mark.parametrize("overlap", [0, 1])
@pytest.mark.parametrize("kernel", ["tent", "bilinear"])
@pytest.mark.parametrize("oversample", [1, 2])
@pytest.mark.parametrize("slabs", [1, 3, N])
def test_projector_equals_the_per_plane_form(blobs, case, overlap, kernel, oversample, slabs):
    cv = blobs[overlap]
    offset, z_range, layer = PROJECTION_CASES[case]
    pv = look_at(CENTRE + np.array(offset), CENTRE, 40, 36, 50.0)
    if z_range is None:
        frame = perspective_frame(pv, cv.shape, 1.0, margin=4)
    else:
        frame = perspective_frame(pv, cv.shape, 1.0, margin=4, axis=2, z_range=z_range)
    assert frame is not None
    ids = np.asarray(cv.block_ids)
    own = blocks.block_origins(cv.grid, N, ids).astype(np.float64)
    own = own[own[:, frame.axis] == layer]
    assert len(own) >= 4
    rng = np.random.default_rng(len(own) + slabs)
    spec = rng.standard_normal((len(own), cv.m, cv.m, cv.m)).astype(np.float32)
    proj = _Projector(frame, cv, own, slabs, 3, oversample, z_range, z_range is not None, kernel)
    if z_range is not None:  # the plane weights are exercised: out, half and whole planes
        assert proj.plane_w is not None
        assert set(np.unique(proj.plane_w)) == {0.0, 0.5, 1.0}
    idx = np.arange(len(own))
    img, starts = proj(idx, spec)
    S_r, S_c = proj.size
    assert img.shape == (len(own), len(proj.ranges), S_r, S_c) and img.dtype == np.float32
    assert len(proj.ranges) == slabs
    np.testing.assert_array_equal(starts, proj.starts[idx])
    ref = _reference_projection(proj, frame, spec, idx, cv, kernel)
    # measured 1.2e-7 .. 5.3e-7 of the largest value (float32 against float64)
    assert np.abs(img - ref).max() <= 1e-5 * np.abs(ref).max()


@pytest.mark.parametrize("kernel", ["tent", "bilinear"])
def test_projector_subset_of_a_layer_equals_the_whole(blobs, kernel):
    """Projecting some of a layer's subcubes (a batch of a layer, or what early termination
    left of it) gives their images of the whole layer's result, whatever their order."""
    cv = blobs[1]
    frame, own, spec = _one_layer(cv, [-10.0, 7.0, -60.0], 12, 3)
    proj = _Projector(frame, cv, own, 3, 3, 2, kernel=kernel)
    order = np.lexsort((own[:, frame.cols_axis], own[:, frame.rows_axis]))  # by row
    whole, st_whole = proj(order, spec[order])
    np.testing.assert_array_equal(st_whole, proj.starts[order])
    for sub in (order[[1, 4, len(own) - 1]], order[[len(own) - 1, 0, 5, 2]]):
        part, st = proj(sub, spec[sub])
        want = {tuple(proj.starts[k]): whole[np.flatnonzero(order == k)[0]] for k in sub}
        assert sorted(map(tuple, st)) == sorted(want)
        for image, start in zip(part, st, strict=True):
            np.testing.assert_allclose(
                image, want[tuple(start)], rtol=0, atol=1e-5 * np.abs(whole).max()
            )


@pytest.mark.parametrize("kernel", ["tent", "bilinear"])
def test_projector_in_any_subcube_order(blobs, kernel):
    """Subcubes passed in a shuffled order: each returned image is the reference image of
    the subcube whose window start is returned beside it (the pairs are what the
    overlap-add needs; the order of the pairs may follow the rows)."""
    cv = blobs[1]
    frame, own, spec = _one_layer(cv, [5.0, -30.0, 8.0], 4, 4)
    proj = _Projector(frame, cv, own, 3, 3, 2, kernel=kernel)
    idx = np.random.default_rng(0).permutation(len(own))
    assert np.any(np.diff(own[idx, frame.rows_axis]) < 0)  # not grouped by rows
    img, starts = proj(idx, spec[idx])
    ref = _reference_projection(proj, frame, spec[idx], idx, cv, kernel)
    want = proj.starts[idx]
    assert len(np.unique(want, axis=0)) == len(idx)  # starts identify the subcubes
    got_order = np.lexsort(starts.T[::-1])
    want_order = np.lexsort(want.T[::-1])
    np.testing.assert_array_equal(starts[got_order], want[want_order])
    err = np.abs(img[got_order] - ref[want_order]).max()
    assert err <= 1e-5 * np.abs(ref).max()


# ---------------------------------------------------------------------------------------
# 3. the bilinear kernel's closed form for one voxel


def _hot_spectrum(m, x):
    """Stored DHT spectrum (1, m, m, m) of a block holding 1 at stored voxel ``x``:
    H(u) = cas(2 pi u . x / m) / m^3 (dft_from_dht's Eq. 1 normalisation)."""
    u = np.indices((m, m, m)).reshape(3, -1).T
    th = 2 * np.pi * (u @ np.asarray(x, float)) / m
    return ((np.cos(th) + np.sin(th)) / m**3).reshape(1, m, m, m).astype(np.float32)


def _tent(u):
    return np.maximum(0.0, 1.0 - np.abs(u))


@pytest.mark.parametrize("tilt", [(0.4, 0.0), (0.0, 0.4), (0.3, -0.3)])
@pytest.mark.parametrize("q", [2.5, 3.3])
def test_bilinear_kernel_is_the_scaled_tent_of_one_voxel(tilt, q):
    """One voxel of value 1, an eye 200 voxels away with the central ray tilted by
    ``tilt`` (rows, cols per voxel along a), ``q`` base pixels per voxel on the voxel's
    plane, oversample 4.  The bilinear projection of the voxel's plane, sampled at the
    window's base pixel centres, is the plane's bilinear interpolant scaled by q about
    the point where the voxel's ray meets the base plane: tent(dr / q) tent(dc / q)
    (a density, the ``(s / h)^2`` of _layer_ops).  The tent kernel adds the sinc^2 along
    a, a smear of ``tilt`` voxels along the shear, and misses the closed form.

    Measured max deviations: bilinear 0.0042-0.0095, tent 0.053-0.073; the other planes'
    slabs below 3e-8."""
    n, ov = N, 1
    m = n + 2 * ov
    cv = SimpleNamespace(settings=SimpleNamespace(block=n, overlap=ov), m=m)
    own = np.array([[4.0, 8.0, 4.0]])
    hot = np.array([1, 2, 1])  # own voxel (rows b = 0, cols c = 1, plane x along a = 2)
    spec = _hot_spectrum(m, hot + ov)
    centre = own[0] + (n - 1) / 2.0
    D = 200.0
    eye = np.array(
        [centre[0] - tilt[0] * (D + centre[2]), centre[1] - tilt[1] * (D + centre[2]), -D]
    )
    p = own[0] + hot
    z0 = -0.5
    h = (z0 - eye[2]) / (p[2] - eye[2]) / q  # the voxel's plane is scaled by q pixels
    frame = PerspectiveFrame(eye, 2, 0, 1, z0, h, np.array([-20.0, -30.0]), (200, 200), 1)
    # where the voxel's ray meets the base plane, continuous base pixels (centres j + 1/2)
    pos = (frame.to_plane(p[None])[0] - frame.lo) / h
    err = {}
    for kernel in ("bilinear", "tent"):
        proj = _Projector(frame, cv, own, n, 2, 4, kernel=kernel)  # one plane per slab
        img, st = proj(np.arange(1), spec)
        S_r, S_c = proj.size
        ctr_c = st[0, 0] + np.arange(S_c) + 0.5
        ctr_r = st[0, 1] + np.arange(S_r) + 0.5
        closed = _tent((ctr_r - pos[1]) / q)[:, None] * _tent((ctr_c - pos[0]) / q)[None, :]
        plane = img[0, hot[2]]
        assert plane.max() > 0.5  # the footprint is inside the window
        err[kernel] = float(np.abs(plane - closed).max())
        assert np.abs(np.delete(img[0], hot[2], axis=0)).max() < 1e-6  # other planes empty
    assert err["bilinear"] < 0.015, err
    assert err["tent"] > 0.04, err
    assert err["tent"] > 3 * err["bilinear"], err


def test_kernels_agree_without_shear():
    """A central ray along a: the tent's factor along a is 1, both kernels are equal."""
    n, ov = N, 0
    cv = SimpleNamespace(settings=SimpleNamespace(block=n, overlap=ov), m=n)
    own = np.array([[4.0, 8.0, 4.0]])
    spec = np.random.default_rng(5).standard_normal((1, n, n, n)).astype(np.float32)
    eye = np.array([5.5, 9.5, -50.0])  # on the subcube's central ray
    frame = PerspectiveFrame(eye, 2, 0, 1, -0.5, 0.4, np.array([-20.0, -30.0]), (200, 200), 1)
    out = {}
    for kernel in ("tent", "bilinear"):
        proj = _Projector(frame, cv, own, 2, 5, 2, kernel=kernel)
        np.testing.assert_allclose(proj.dirs[0, :2], 0.0, atol=1e-12)
        out[kernel] = proj(np.arange(1), spec)
    (a, sa), (b, sb) = out["tent"], out["bilinear"]
    # the windows differ (different margin floors): compare where they overlap
    off = sa[0] - sb[0]
    assert np.all(off <= 0)  # the tent's window reaches at least as far
    bb = a[0][:, -off[1] : -off[1] + b.shape[2], -off[0] : -off[0] + b.shape[3]]
    np.testing.assert_allclose(bb, b[0], rtol=0, atol=1e-4 * np.abs(b).max())


# ---------------------------------------------------------------------------------------
# 4. the kernel of pinhole renders


@pytest.mark.parametrize("quality", ["fast", "balanced", "high"])
def test_pinhole_layer_window_choices(quality):
    """bilinear with at most the preset's bilinear_margin (= 2) for fast / balanced classic
    pinhole views; the tent with the quality's own margin for X-ray, split zones and high."""
    preset = render.QUALITY_PRESETS[quality]
    q_margin = preset.layer_margin
    want = {"fast": "bilinear", "balanced": "bilinear", "high": "tent"}[quality]
    kernel, margin = preset.pinhole_window(False)
    assert kernel == want
    if want == "bilinear":
        assert preset.bilinear_margin == 2
        assert margin == min(q_margin, 2)
    else:
        assert margin == q_margin
    for xray, split in ((True, False), (False, True), (True, True)):
        assert preset.pinhole_window(xray, split) == ("tent", q_margin)


def test_render_reports_the_pinhole_kernel(blobs):
    cv = blobs[0]
    pv = _camera((28.5, -34.5, 31.5))
    assert perspective_shear_warp.depth_ratio(pv, SHAPE) <= perspective_split.SPLIT_DEPTH_RATIO
    for quality, tf, want in (
        ("fast", EXPONENTIAL, "bilinear"),
        ("balanced", EXPONENTIAL, "bilinear"),
        ("high", EXPONENTIAL, "tent"),
        ("balanced", XRAY, "tent"),
        ("fast", XRAY, "tent"),
    ):
        res = render.render(cv, pv, tf, quality=quality)
        assert res.stats.compositing == "layers"
        assert res.stats.kernel == want, (quality, tf.kind)


def test_xray_forces_the_tent(blobs):
    """render_perspective: X-ray renders with the tent whatever the kernel asked for (and
    says so); opacity renders take the kernel asked for, and the two kernels differ."""
    cv = blobs[0]
    pv = _camera((28.5, -34.5, 31.5))
    out = {}
    for tf in (XRAY, EXPONENTIAL):
        for kernel in ("tent", "bilinear"):
            stats = defaultdict(float)
            out[tf.kind, kernel] = perspective_shear_warp.render_perspective(
                cv, pv, tf, LayerSettings(margin=3, slabs=3, kernel=kernel), stats=stats
            )[0]
            assert stats["kernel"] == ("tent" if tf.kind == "xray" else kernel)
    np.testing.assert_array_equal(out["xray", "bilinear"], out["xray", "tent"])
    diff = np.abs(out["exponential", "bilinear"] - out["exponential", "tent"]).max()
    assert diff > 1e-3 * out["exponential", "tent"].max()


def test_split_zones_keep_the_tent(monkeypatch):
    """An eye 6 voxels in front of the z = 0 face: the view is split and every zone is a
    tent render with the quality's margin, whatever the quality (spied on)."""
    S = (40, 36, 44)
    cv = _encode(blob_phantom(S, seed=7))
    pv = look_at([19.5, 17.5, -6.0], [19.5, 17.5, 30.0], 40, 40, 20.0)
    calls = []
    real = perspective_split.render_perspective

    def spy(cv, view, tf, settings, **kw):
        calls.append((settings.kernel, settings.margin))
        return real(cv, view, tf, settings, **kw)

    monkeypatch.setattr(perspective_split, "render_perspective", spy)
    for quality in ("balanced", "high"):
        calls.clear()
        res = render.render(cv, pv, EXPONENTIAL, quality=quality)
        assert res.stats.compositing == "split"
        assert np.isfinite(res.rgba).all()
        assert calls, "no zone was rendered"
        assert set(calls) == {("tent", render.QUALITY_PRESETS[quality].layer_margin)}


# (direction, measured MSE of balanced against ray casting): bounds 1.3x the measurement
BALANCED_MSE = {
    (28.5, -34.5, 31.5): 3.545,  # oblique eye
    (0.0, 0.0, -48.5): 2.135,  # on the z axis
    (0.5, 50.5, -23.5): 6.217,
}


@pytest.mark.parametrize("direction", list(BALANCED_MSE))
def test_balanced_pinhole_close_to_ray_casting(blobs, direction):
    """Balanced (bilinear, 3 slabs), exponential k = 1, eyes two diagonals away on the
    24x20x28 blobs against perspective ray casting at step 0.25.  Measured MSE (0..255,
    normalised by the reference's maximum): 3.545 / 2.135 / 6.217 (the tent at the same
    settings 4.866 / 1.773 / 5.555)."""
    cv = blobs[0]
    pv = _camera(direction)
    ref = raycast.raycast(density(cv), pv, EXPONENTIAL, step=0.25, early_exit=0.0)
    res = render.render(cv, pv, EXPONENTIAL, quality="balanced")
    assert res.stats.compositing == "layers" and res.stats.kernel == "bilinear"
    e = mse255(res.rgba[..., 0], ref[..., 0])
    assert e < 1.3 * BALANCED_MSE[direction], e


# ---------------------------------------------------------------------------------------
# 5. invalid kernels


def test_invalid_kernel_is_refused(blobs):
    cv = blobs[0]
    pv = _camera((0.0, 0.0, -48.5))
    for bad in ("band", "Tent", "", None):
        for tf in (EXPONENTIAL, XRAY):  # X-ray forces the tent, but not past a bad name
            with pytest.raises(CvrSettingsError):
                settings = LayerSettings(margin=3, slabs=3, kernel=bad)
                perspective_shear_warp.render_perspective(cv, pv, tf, settings)
        frame = perspective_frame(pv, cv.shape)
        own = blocks.block_origins(cv.grid, N, np.asarray(cv.block_ids)).astype(np.float64)
        with pytest.raises(CvrSettingsError):
            _Projector(frame, cv, own[own[:, 2] == 8], 3, 3, kernel=bad)


# ---------------------------------------------------------------------------------------
# 6. the general overlap-add of core.render.layers


def _projector_layout(rng, B, ns, S_r, S_c):
    """Images (B, ns, S_r, S_c) as the projector returns them: a transposed view of a
    C-contiguous (ns, S_r, B, S_c) array."""
    mem = rng.standard_normal((ns, S_r, B, S_c)).astype(np.float32)
    img = mem.transpose(2, 0, 1, 3)
    assert not img.flags.c_contiguous and img.transpose(1, 2, 0, 3).flags.c_contiguous
    return img


def _scattered_starts(rng, B, box, S_r, S_c):
    """Window starts (col, row) inside the box and across every side of it."""
    r0, r1, c0, c1 = box
    cols = rng.integers(c0 - S_c - 2, c1 + 3, B)
    rows = rng.integers(r0 - S_r - 2, r1 + 3, B)
    st = np.stack([cols, rows], axis=-1)
    # windows straddling each side and corner of the box, and one wholly inside
    st[:9] = [
        (c0 - S_c // 2, r0 + 2), (c1 - S_c // 2, r0 + 2), (c0 + 1, r0 - S_r // 2),
        (c0 + 1, r1 - S_r // 2), (c0 - 3, r0 - 3), (c1 - 3, r1 - 3), (c0 - 3, r1 - 3),
        (c1 - 3, r0 - 3), (c0 + 1, r0 + 1),
    ]  # fmt: skip
    return st.astype(np.int64)


LAYOUTS = ["projector", "contiguous", "sliced"]


@pytest.fixture(params=[True, False], ids=["add_at", "legacy"])
def add_at_impl(request, monkeypatch):
    """Both implementations of the general overlap-add: np.add.at in memory order, and the
    bincount path kept for NumPy < 1.25 (layers.FAST_ADD_AT)."""
    monkeypatch.setattr(layers, "FAST_ADD_AT", request.param, raising=False)
    return request.param


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("box", [(0, 40, 0, 46), (5, 27, 3, 33)])
def test_general_overlap_add_equals_the_plain_sum(add_at_impl, layout, box):
    """Windows partly outside the box on every side, in the projector's transposed layout,
    C-contiguous, or a strided slice; added onto what ``out`` holds."""
    rng = np.random.default_rng(len(layout))
    B, ns, S_r, S_c = 60, 3, 9, 11
    if layout == "projector":
        img = _projector_layout(rng, B, ns, S_r, S_c)
    elif layout == "contiguous":
        img = rng.standard_normal((B, ns, S_r, S_c)).astype(np.float32)
    else:  # neither layout contiguous
        big = rng.standard_normal((B, ns + 1, S_r, 2 * S_c)).astype(np.float32)
        img = big[:, 1:, :, ::2]
    starts = _scattered_starts(rng, B, box, S_r, S_c)
    r0, r1, c0, c1 = box
    base = rng.standard_normal((ns, r1 - r0, c1 - c0)).astype(np.float32)
    out = base.copy()
    layers._overlap_add(img, starts, box, out)
    np.testing.assert_allclose(out, base + _naive_overlap(img, starts, box), atol=1e-4)


@pytest.mark.parametrize("layout", ["projector", "contiguous"])
@pytest.mark.parametrize("inside", [True, False])
def test_general_overlap_add_into_a_sliced_out(add_at_impl, layout, inside):
    """``out`` a non-contiguous view of a larger array: the sums land in the view and
    nothing around it changes (windows all inside the box, or crossing its sides)."""
    rng = np.random.default_rng(11 + inside)
    B, ns, S_r, S_c = 40, 2, 7, 9
    box = (4, 30, 6, 40)
    r0, r1, c0, c1 = box
    if layout == "projector":
        img = _projector_layout(rng, B, ns, S_r, S_c)
    else:
        img = rng.standard_normal((B, ns, S_r, S_c)).astype(np.float32)
    if inside:
        starts = np.stack(
            [rng.integers(c0, c1 - S_c + 1, B), rng.integers(r0, r1 - S_r + 1, B)], axis=-1
        )
    else:
        starts = _scattered_starts(rng, B, box, S_r, S_c)
    starts = starts.astype(np.int64)
    H, W = r1 - r0, c1 - c0
    canvas = rng.standard_normal((ns + 1, H + 3, 2 * W + 1)).astype(np.float32)
    before = canvas.copy()
    out = canvas[1:, 1 : 1 + H, 1 : 1 + 2 * W : 2]  # strided columns and rows
    assert out.shape == (ns, H, W) and not out[0].flags.c_contiguous
    layers._overlap_add(img, starts, box, out)
    ref = _naive_overlap(img, starts, box)
    np.testing.assert_allclose(out, before[1:, 1 : 1 + H, 1 : 1 + 2 * W : 2] + ref, atol=1e-4)
    mask = np.ones(canvas.shape, bool)
    mask[1:, 1 : 1 + H, 1 : 1 + 2 * W : 2] = False
    np.testing.assert_array_equal(canvas[mask], before[mask])


def test_general_overlap_add_of_projector_output(add_at_impl, blobs):
    """The projector's own images (its transposed view) overlap-added onto a base plane
    box equal the per-window sum."""
    cv = blobs[1]
    frame, own, spec = _one_layer(cv, [-10.0, 7.0, -60.0], 8, 2)
    proj = _Projector(frame, cv, own, 3, 3, 1, kernel="bilinear")
    img, starts = proj(np.arange(len(own)), spec)
    assert img.transpose(1, 2, 0, 3).flags.c_contiguous
    Hb, Wb = frame.shape
    for box in ((0, Hb, 0, Wb), (3, Hb - 4, 5, Wb - 2)):
        r0, r1, c0, c1 = box
        out = np.zeros((img.shape[1], r1 - r0, c1 - c0), np.float32)
        layers._overlap_add(img, starts, box, out)
        np.testing.assert_allclose(out, _naive_overlap(img, starts, box), atol=1e-4)


def test_split_view_reports_and_checks_its_kernel():
    """A split view says which kernel its zones used and refuses a bad name even when no
    zone would render."""
    a = blob_phantom((40, 36, 44), seed=3)
    cv = codec.encode(as_volume(a), codec.EncodeSettings(block=4, psnr=80.0))
    pv = look_at(np.array([19.5, 17.5, -6.0]), [19.5, 17.5, 30.0], 40, 40, 20.0)
    res = render.render(cv, pv, TransferFunction("exponential", 1.0))
    assert res.stats.compositing == "split" and res.stats.kernel == "tent"
    with pytest.raises(CvrSettingsError, match="kernel"):
        perspective_split.render_split(
            cv, pv, TransferFunction("exponential", 1.0),
            LayerSettings(margin=3, slabs=3, kernel="cubic"), radius=4.0, stats={},
        )  # fmt: skip


@pytest.mark.parametrize("row_group_min", [1, 10**9])
def test_bilinear_rows_by_group_and_per_subcube_agree(blobs, monkeypatch, row_group_min):
    """The bilinear rows taken row group by row group (dense layers) and subcube by subcube
    (layers whose rows hold few subcubes) both equal the per-plane reference."""
    monkeypatch.setattr(perspective_shear_warp, "ROW_GROUP_MIN", row_group_min)
    cv = blobs[1]
    frame, own, spec = _one_layer(cv, [-10.0, 7.0, -60.0], 12, 6)
    proj = _Projector(frame, cv, own, 3, 3, 1, kernel="bilinear")
    idx = np.lexsort((own[:, frame.cols_axis], own[:, frame.rows_axis]))
    img, starts = proj(idx, spec[idx])
    np.testing.assert_array_equal(starts, proj.starts[idx])
    ref = _reference_projection(proj, frame, spec[idx], idx, cv, "bilinear")
    assert np.abs(img - ref).max() <= 1e-5 * np.abs(ref).max()
