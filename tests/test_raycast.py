"""Tests of core.render.raycast against closed forms and an independent sampler (SciPy)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import map_coordinates

import core.render.raycast as rc
from core.errors import CvrInputError, CvrSettingsError
from core.render.camera import View, orthographic_view
from core.render.perspective import look_at
from core.render.raycast import line_integrals, ray_intervals, raycast
from core.render.transfer import TransferFunction

AXES = [np.eye(3)[a] * s for a in range(3) for s in (1.0, -1.0)]
OBLIQUE = [(0.48, 0.1, 0.95), (0.25, 0.25, 0.25), (-0.3, 0.8, -0.52), (1.0, -1e-7, 2e-7)]


def _dyadic_volume(shape, seed=0):
    """Random values k/256: float32 sums of these are exact, whatever the order."""
    rng = np.random.default_rng(seed)
    return (rng.integers(0, 257, shape) / 256.0).astype(np.float32)


def _pixel_voxels(view):
    r, c = np.mgrid[0 : view.height, 0 : view.width]
    return view.pixel_to_point(c, r, np.zeros(c.shape)).round().astype(int)


def _oracle_samples(vol, view, step, kmax):
    """Trilinear samples (SciPy, zero outside) at s = k step, k in [-kmax, kmax], per pixel."""
    r, c = np.mgrid[0 : view.height, 0 : view.width]
    o = view.pixel_to_point(c, r, np.zeros(c.shape))  # t = 0 = s
    s = np.arange(-kmax, kmax + 1) * step
    p = o[..., None, :] + s[:, None] * view.view_dir  # (H, W, K, 3)
    v = map_coordinates(
        vol.astype(np.float64),
        np.moveaxis(p, -1, 0),
        order=1,
        mode="grid-constant",
        cval=0.0,
        prefilter=False,
    )
    return v  # (H, W, K), front to back


def _oracle_composite(tf, samples, step):
    """Literal Eqs. 19-20 in float64 with O_v = 1 - (1 - O(D))^step."""
    o = 1 - (1 - tf.opacity(samples.astype(np.float32)).astype(np.float64)) ** step
    c = tf.color(samples.astype(np.float32)).astype(np.float64)
    trans = np.cumprod(1 - o, axis=-1)
    trans = np.concatenate([np.ones_like(trans[..., :1]), trans[..., :-1]], axis=-1)
    rgb = (c * (o * trans)[..., None]).sum(axis=-2)
    return rgb, 1 - np.prod(1 - o, axis=-1)


@pytest.mark.parametrize("v", AXES, ids=lambda v: str(v.tolist()))
def test_axis_aligned_line_integrals_equal_numpy_sum_exactly(v):
    vol = _dyadic_volume((7, 6, 5))
    view = orthographic_view(vol.shape, v)
    img = line_integrals(vol, view)
    ax = int(np.flatnonzero(v)[0])
    p = _pixel_voxels(view)
    want = vol.sum(axis=ax, dtype=np.float64)
    idx = [p[..., a] for a in range(3) if a != ax]
    np.testing.assert_array_equal(img, want[idx[0], idx[1]].astype(np.float32))


@pytest.mark.parametrize("v", OBLIQUE)
@pytest.mark.parametrize("step", [1.0, 0.37])
def test_oblique_matches_independent_trilinear_oracle(v, step):
    vol = _dyadic_volume((9, 8, 10), seed=1)
    view = orthographic_view(vol.shape, v, pixel_size=0.8)
    kmax = int(np.ceil(30 / step))
    samples = _oracle_samples(vol, view, step, kmax)
    np.testing.assert_allclose(
        line_integrals(vol, view, step), step * samples.sum(-1), rtol=1e-5, atol=1e-5
    )
    for tf in (TransferFunction("exponential", 1.3), TransferFunction("linear", 0.9)):
        img = raycast(vol, view, tf, step=step, early_exit=0.0)
        rgb, a = _oracle_composite(tf, samples, step)
        np.testing.assert_allclose(img[..., 3], a, atol=2e-5)
        np.testing.assert_allclose(img[..., :3], rgb, atol=2e-5)


def test_uniform_slab_sum_is_thickness():
    vol = np.zeros((12, 12, 12), np.float32)
    vol[:, :, 3:8] = 1.0  # thickness 5 along axis 2
    view = orthographic_view(vol.shape, (0, 0, 1))
    np.testing.assert_array_equal(line_integrals(vol, view), 5.0)
    np.testing.assert_array_equal(line_integrals(vol, view, step=0.5), 5.0)
    np.testing.assert_allclose(line_integrals(vol, view, step=0.1), 5.0, rtol=1e-5)


def test_oblique_slab_sum_is_thickness_over_cosine():
    n = 40
    vol = np.zeros((n, n, n), np.float32)
    vol[:, :, 15:25] = 1.0
    v = np.array([0.3, 0.2, 1.0])
    view = orthographic_view(vol.shape, v, size=(9, 9))  # central rays only (slab interior)
    img = line_integrals(vol, view, step=0.25)
    u = v / np.linalg.norm(v)
    np.testing.assert_allclose(img, 10.0 / u[2], rtol=2e-3)


def test_constant_sphere_chords():
    n, radius = 48, 18.0
    g = np.arange(n) - (n - 1) / 2
    r = np.sqrt(g[:, None, None] ** 2 + g[None, :, None] ** 2 + g[None, None, :] ** 2)
    vol = np.clip(radius + 0.5 - r, 0, 1).astype(np.float32)  # anti-aliased ball
    rng = np.random.default_rng(2)
    for v in [(0, 0, 1), *rng.standard_normal((3, 3))]:
        view = orthographic_view(vol.shape, v)
        img = line_integrals(vol, view, step=0.5)
        rr, cc = np.mgrid[0 : view.height, 0 : view.width]
        p = view.pixel_to_point(cc, rr, np.zeros(cc.shape))
        centre = np.full(3, (n - 1) / 2)
        dvec = p - centre
        u = view.view_dir
        d = np.linalg.norm(dvec - (dvec @ u)[..., None] * u, axis=-1)  # ray-centre distance
        inside = d < radius - 4
        chord = 2 * np.sqrt(np.maximum(radius**2 - d**2, 0))
        err = np.abs(img - chord)[inside]
        # The voxelised ball's edge (a one-voxel ramp, then the trilinear blur) shifts the
        # chord ends by < 0.1 voxel each: about 1 % of a 36-voxel chord.
        assert err.max() < 0.35, err.max()
        assert np.all(img[d > radius + 0.5 + np.sqrt(2)] == 0)


def test_exponential_attenuation_through_slab():
    vol = np.zeros((6, 6, 20), np.float32)
    dens, length, k = 0.6, 7, 0.35
    vol[:, :, 5 : 5 + length] = dens
    tf = TransferFunction("exponential", k)
    img = raycast(vol, orthographic_view(vol.shape, (0, 0, 1)), tf, early_exit=0.0)
    np.testing.assert_allclose(img[..., 3], 1 - np.exp(-k * dens * length), rtol=1e-6)
    np.testing.assert_allclose(img[..., :3], dens * (1 - np.exp(-k * dens * length)), rtol=1e-6)
    # Finer steps: the same continuous attenuation (opacity per unit length is corrected).
    img2 = raycast(vol, orthographic_view(vol.shape, (0, 0, 1)), tf, step=0.25, early_exit=0.0)
    np.testing.assert_allclose(img2[..., 3], 1 - np.exp(-k * dens * length), rtol=1e-5)
    # Oblique rays through an extended slab: path length L / cos.
    big = np.zeros((40, 40, 40), np.float32)
    big[:, :, 15:25] = dens
    v = np.array([0.3, 0.2, 1.0])
    img3 = raycast(big, orthographic_view(big.shape, v, size=(7, 7)), tf, step=0.25, early_exit=0.0)
    path = 10 / (v[2] / np.linalg.norm(v))
    np.testing.assert_allclose(img3[..., 3], 1 - np.exp(-k * dens * path), rtol=2e-3)


@pytest.mark.parametrize("seed", [0, 1])
def test_opposite_views_are_mirror_images(seed):
    rng = np.random.default_rng(seed)
    vol = rng.random((11, 9, 13), dtype=np.float32)
    v = rng.standard_normal(3)
    up = np.cross(v, rng.standard_normal(3))
    a = line_integrals(vol, orthographic_view(vol.shape, v, up=up))
    b = line_integrals(vol, orthographic_view(vol.shape, -v, up=up))
    assert a.shape == b.shape
    np.testing.assert_allclose(a, b[:, ::-1], rtol=1e-5, atol=1e-5)


def test_mass_conservation():
    n = 40
    g = np.arange(n, dtype=np.float64)
    blob = np.exp(
        -(
            (g[:, None, None] - 18) ** 2 / 30
            + (g[None, :, None] - 21) ** 2 / 20
            + (g[None, None, :] - 19) ** 2 / 45
        )
    )
    rng = np.random.default_rng(3)
    noisy = (blob * rng.random(blob.shape)).astype(np.float32)
    smooth = blob.astype(np.float32)
    for v in rng.standard_normal((4, 3)):
        view = orthographic_view((n, n, n), v)
        assert line_integrals(smooth, view).sum(dtype=np.float64) == pytest.approx(
            smooth.sum(dtype=np.float64), rel=1e-4
        )
        assert line_integrals(noisy, view).sum(dtype=np.float64) == pytest.approx(
            noisy.sum(dtype=np.float64), rel=5e-3
        )


def test_empty_volume_and_k_zero():
    view = orthographic_view((5, 6, 7), (0.2, 0.5, 0.7))
    zeros = np.zeros((5, 6, 7), np.float32)
    assert np.all(line_integrals(zeros, view) == 0)
    for kind in ("xray", "exponential", "linear"):
        assert np.all(raycast(zeros, view, TransferFunction(kind, 2.0)) == 0)
        ones = np.ones((5, 6, 7), np.float32)
        assert np.all(raycast(ones, view, TransferFunction(kind, 0.0)) == 0)


@pytest.mark.parametrize("kind", ["exponential", "linear"])
def test_huge_k_shows_first_nonzero_voxel(kind):
    rng = np.random.default_rng(4)
    vol = rng.random((6, 7, 8), dtype=np.float32)
    vol[rng.random(vol.shape) < 0.6] = 0
    vol[:2, :2] = 0  # some empty rays
    view = orthographic_view(vol.shape, (0, 0, 1))
    img = raycast(vol, view, TransferFunction(kind, 1e30))
    assert np.isfinite(img).all()
    p = _pixel_voxels(view)
    cols = vol[p[..., 0], p[..., 1], :]
    nz = cols > 0
    first = np.where(
        nz.any(-1),
        cols[np.arange(cols.shape[0])[:, None], np.arange(cols.shape[1]), nz.argmax(-1)],
        0,
    )
    np.testing.assert_array_equal(img[..., 3], nz.any(-1).astype(np.float32))
    np.testing.assert_array_equal(img[..., 0], first)


def test_opacity_one_is_exact():
    vol = np.zeros((4, 4, 10), np.float32)
    vol[:, :, 2] = 0.3
    vol[:, :, 4] = 0.8  # linear k=2: O = 1 from D >= 0.5
    vol[:, :, 6] = 1.0
    img = raycast(vol, orthographic_view(vol.shape, (0, 0, 1)), TransferFunction("linear", 2.0))
    assert np.all(img[..., 3] == 1)
    np.testing.assert_allclose(img[..., 0], 0.3 * 0.6 + 0.4 * 0.8, rtol=1e-6)


def test_xray_raycast_is_k_times_line_integral_with_coverage_alpha():
    vol = np.random.default_rng(5).random((6, 7, 8), dtype=np.float32)
    view = orthographic_view(vol.shape, (0.3, -0.4, 0.8))
    x = line_integrals(vol, view)
    img = raycast(vol, view, TransferFunction("xray", 0.5))
    for c in range(3):
        np.testing.assert_allclose(img[..., c], 0.5 * x, rtol=1e-6)
    np.testing.assert_allclose(img[..., 3], 1 - np.exp(-0.5 * x), rtol=1e-5, atol=1e-7)


def test_early_exit_error_is_bounded():
    vol = np.random.default_rng(6).random((20, 20, 40), dtype=np.float32)
    view = orthographic_view(vol.shape, (0.1, 0.2, 1.0))
    tf = TransferFunction("exponential", 3.0)
    full = raycast(vol, view, tf, early_exit=0.0)
    fast = raycast(vol, view, tf, early_exit=1e-3)
    assert np.abs(full - fast).max() <= 1e-3
    assert np.abs(full - fast).max() > 0  # rays were actually retired early
    assert fast[..., 3].max() > 1 - 1e-3


def test_chunking_tiling_and_gather_layouts_agree(monkeypatch):
    vol = np.random.default_rng(7).random((10, 12, 9), dtype=np.float32)
    view = orthographic_view(vol.shape, (0.4, -0.7, 0.3), pixel_size=0.6)
    tf = TransferFunction("exponential", 0.7)
    ref_x, ref_c = line_integrals(vol, view), raycast(vol, view, tf)
    monkeypatch.setattr(rc, "CHUNK_RAYS", 50)
    monkeypatch.setattr(rc, "TILE", 4)
    np.testing.assert_array_equal(line_integrals(vol, view), ref_x)
    np.testing.assert_array_equal(raycast(vol, view, tf), ref_c)
    monkeypatch.setattr(rc, "PAIR_BYTES_MAX", 0)  # eight-gather layout
    np.testing.assert_array_equal(line_integrals(vol, view), ref_x)
    np.testing.assert_array_equal(raycast(vol, view, tf), ref_c)


def test_colour_table_raycast_matches_oracle():
    vol = _dyadic_volume((8, 8, 8), seed=8)
    tf = TransferFunction(
        "table", 1.2, opacity_table=[0, 0.2, 0.9], color_table=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    )
    view = orthographic_view(vol.shape, (0.6, 0.3, -0.5))
    img = raycast(vol, view, tf, early_exit=0.0)
    rgb, a = _oracle_composite(tf, _oracle_samples(vol, view, 1.0, 20), 1.0)
    np.testing.assert_allclose(img[..., :3], rgb, atol=2e-5)
    np.testing.assert_allclose(img[..., 3], a, atol=2e-5)


def test_general_affine_view_uses_index_space_length():
    vol = _dyadic_volume((8, 9, 10), seed=9)
    base = orthographic_view(vol.shape, (0.3, 0.5, 0.8))
    m = base.pixel_to_index.copy()
    m[:3, 2] *= 3.0  # t in other units: same rays, same samples
    ref = line_integrals(vol, base)
    np.testing.assert_array_equal(line_integrals(vol, View(m, base.width, base.height)), ref)
    # Non-orthogonal pixel axes still match the oracle.
    m2 = base.pixel_to_index.copy()
    m2[:3, 0] += 0.3 * m2[:3, 1]
    sk = View(m2, base.width, base.height)
    np.testing.assert_allclose(
        line_integrals(vol, sk), _oracle_samples(vol, sk, 1.0, 25).sum(-1), rtol=1e-5, atol=1e-5
    )


def test_rays_missing_the_volume_and_tiny_volumes():
    vol = np.ones((1, 1, 1), np.float32)
    view = orthographic_view(vol.shape, (0, 0, 1), size=(3, 3))
    img = line_integrals(vol, view)
    assert img[1, 1] == 1 and img.sum() == 1
    far = View(np.array([[1, 0, 0, 100], [0, 1, 0, 100], [0, 0, 1, 0], [0, 0, 0, 1.0]]), 4, 4)
    assert np.all(line_integrals(vol, far) == 0)
    assert np.all(raycast(vol, far, TransferFunction()) == 0)


def test_ray_intervals_closed_form():
    o = np.array([[0.0, 0.0, -5.0], [10.0, 0.0, 0.0], [0.5, 0.5, 0.5]])
    s_in, s_out = ray_intervals(o, np.array([0.0, 0.0, 1.0]), (2, 3, 4))
    np.testing.assert_allclose([s_in[0], s_out[0]], [4.0, 9.0])
    assert s_in[1] > s_out[1]  # parallel and outside
    np.testing.assert_allclose([s_in[2], s_out[2]], [-1.5, 3.5])


def test_large_image_memory_is_bounded():
    import tracemalloc

    vol = np.ones((4, 4, 4), np.float32)
    view = orthographic_view(vol.shape, (0.3, 0.2, 0.9), size=(1920, 1080), pixel_size=0.01)
    tracemalloc.start()
    img = line_integrals(vol, view)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert img.shape == (1080, 1920) and img.max() > 0
    assert peak < img.nbytes + 48 * 2**20, peak / 2**20


@pytest.mark.parametrize(
    "call",
    [
        lambda v: line_integrals(np.zeros((3, 3)), v),
        lambda v: line_integrals(np.full((3, 3, 3), np.nan), v),
        lambda v: line_integrals(np.zeros((3, 0, 3)), v),
        lambda v: line_integrals(np.zeros((3, 3, 3), complex), v),
    ],
)
def test_input_errors(call):
    with pytest.raises(CvrInputError):
        call(orthographic_view((3, 3, 3), (0, 0, 1)))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"step": 0},
        {"step": -1},
        {"step": np.inf},
        {"step": "a"},
        {"early_exit": 1.0},
        {"early_exit": -0.1},
        {"tf": "exponential"},
    ],
)
def test_settings_errors(kwargs):
    kwargs = {"tf": TransferFunction(), **kwargs}
    vol = np.zeros((3, 3, 3), np.float32)
    with pytest.raises(CvrSettingsError):
        raycast(vol, orthographic_view(vol.shape, (0, 0, 1)), **kwargs)


def test_far_away_t0_plane_keeps_precision():
    vol = _dyadic_volume((8, 9, 10), seed=10)
    base = orthographic_view(vol.shape, (0.3, 0.5, 0.8))
    m = base.pixel_to_index.copy()
    m[:3, 3] -= 1e6 * base.view_dir  # same rays, same sample positions (shift in step * Z)
    far = View(m, base.width, base.height)
    np.testing.assert_allclose(line_integrals(vol, far), line_integrals(vol, base), atol=2e-5)


# --------------------------------------------------------------------------- perspective


def _unit_rays(pv):
    d = pv.ray_directions()
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def test_perspective_sphere_chords():
    """Every ray from the eye through a ball has the chord 2 sqrt(R^2 - d^2)."""
    n, radius = 48, 18.0
    g = np.arange(n) - (n - 1) / 2
    r = np.sqrt(g[:, None, None] ** 2 + g[None, :, None] ** 2 + g[None, None, :] ** 2)
    vol = np.clip(radius + 0.5 - r, 0, 1).astype(np.float32)
    centre = np.full(3, (n - 1) / 2)
    for eye in ([-40.0, 30.0, 23.5], [23.5, 23.5, 110.0], [80.0, -50.0, 60.0]):
        pv = look_at(eye, centre, 40, 36, 0.8 * np.linalg.norm(centre - eye))
        img = line_integrals(vol, pv, step=0.5)
        u = _unit_rays(pv)
        dvec = centre - pv.eye
        d = np.linalg.norm(dvec - (u @ dvec)[..., None] * u, axis=-1)
        chord = 2 * np.sqrt(np.maximum(radius**2 - d**2, 0))
        inside = d < radius - 4
        assert inside.sum() > 100
        assert np.abs(img - chord)[inside].max() < 0.35
        # the trilinear interpolant reaches one voxel further per axis
        assert np.all(img[d > radius + 0.5 + np.sqrt(3)] == 0)


def test_perspective_raycast_matches_oracle():
    """Front-to-back compositing along each pixel's own ray (SciPy samples, float64)."""
    rng = np.random.default_rng(4)
    vol = rng.random((14, 12, 16)).astype(np.float32)
    pv = look_at([-20.0, 3.0, 30.0], [6.5, 5.5, 7.5], 17, 13, 14.0)
    step = 0.5
    u = _unit_rays(pv)
    s = np.arange(0, 80, step)
    p = pv.eye + s[:, None, None, None] * u[None]  # (K, H, W, 3)
    samples = map_coordinates(
        vol.astype(np.float64), np.moveaxis(p, -1, 0), order=1, mode="grid-constant", cval=0.0
    )
    samples = np.moveaxis(samples, 0, -1)  # (H, W, K) front to back
    for tf in (TransferFunction("exponential", 0.7), TransferFunction("linear", 0.3)):
        img = raycast(vol, pv, tf, step=step, early_exit=0.0)
        rgb, a = _oracle_composite(tf, samples, step)
        np.testing.assert_allclose(img[..., 3], a, atol=2e-5)
        np.testing.assert_allclose(img[..., :3], rgb, atol=2e-5)
    x = line_integrals(vol, pv, step=step)
    np.testing.assert_allclose(x, samples.sum(axis=-1) * step, rtol=1e-5, atol=1e-5)


def test_perspective_eye_inside_sees_only_what_is_in_front():
    vol = np.ones((10, 10, 40), np.float32)
    eye = [4.5, 4.5, 15.0]  # inside, looking along +axis 2: 39 - 15 = 24 voxels ahead
    pv = look_at(eye, [4.5, 4.5, 30.0], 3, 3, 100.0)
    img = line_integrals(vol, pv, step=0.25)
    # Riemann sum from the eye (s = 0, 0.25, ...): 97 samples of 1 up to the last voxel
    # (s = 24), the first standing for [0, 1/8] only (the ray starts at the eye), then the
    # trilinear ramp to zero one voxel later (0.75, 0.5, 0.25); nothing behind the eye
    # counts: 24.5, the exact integral
    np.testing.assert_allclose(img[1, 1], 0.25 * (96.5 + 1.5), rtol=1e-6)
    assert abs(line_integrals(vol, pv)[1, 1] - 24.5) < 1e-5  # whole steps: the same


def test_narrow_perspective_approaches_orthographic():
    """A far eye with a long lens: rays almost parallel, through (nearly) voxel columns."""
    rng = np.random.default_rng(5)
    vol = rng.random((12, 12, 12)).astype(np.float32)
    pv = look_at([5.5, 5.5, -1e5], [5.5, 5.5, 5.5], 12, 12, 1e5)
    b = line_integrals(vol, pv, step=0.25)
    u = _unit_rays(pv)
    hit = pv.eye + ((5.5 - pv.eye[2]) / u[..., 2])[..., None] * u  # where rays cross z = 5.5
    ij = hit[..., :2].round().astype(int)
    assert np.abs(hit[..., :2] - ij).max() < 1e-3  # pixel centres on voxel columns
    # off-column by < 1e-3 voxel: the random volume changes by up to that per sample
    np.testing.assert_allclose(b, vol.sum(axis=2)[ij[..., 0], ij[..., 1]], atol=1e-2)


def _manual_supersample(dens, view, tf, k):
    """The independent construction: one k-times finer image, then k x k means."""
    if isinstance(view, View):
        M = view.pixel_to_index.copy()
        M[:3, :2] /= k
        fine = View(M, view.width * k, view.height * k)
    else:
        K = view.pixel_to_ray.copy()
        K[:, :2] /= k
        fine = type(view)(view.eye, K, view.width * k, view.height * k)
    img = rc.raycast(dens, fine, tf)
    return img.reshape(view.height, k, view.width, k, -1).mean(axis=(1, 3))


@pytest.mark.parametrize("kind", ["xray", "exponential"])
def test_supersampled_is_the_mean_of_a_finer_image_in_any_band_size(kind, monkeypatch):
    from core.render.perspective import framing_camera

    rng = np.random.default_rng(3)
    dens = rng.random((20, 18, 22)).astype(np.float32)
    tf = TransferFunction(kind, 1.0)
    for view in (
        orthographic_view(dens.shape, (0.3, 0.5, 0.8), size=(9, 7), pixel_size=3.0),
        framing_camera(dens.shape, (0.4, -0.5, 0.8), 2.0, 8),
    ):
        ref = _manual_supersample(dens, view, tf, 3)
        monkeypatch.setattr(rc, "SUPERSAMPLE_BAND_PIXELS", 50)  # bands of one row
        np.testing.assert_allclose(rc.supersampled(dens, view, tf, 3), ref, atol=1e-5)
        monkeypatch.setattr(rc, "SUPERSAMPLE_BAND_PIXELS", 1 << 22)
        np.testing.assert_allclose(rc.supersampled(dens, view, tf, 3), ref, atol=1e-5)
        np.testing.assert_array_equal(
            rc.supersampled(dens, view, tf, 1), rc.raycast(dens, view, tf)
        )


def test_supersampled_uniform_slab_and_bad_samples():
    """A slab seen face-on through pixels 4 voxels wide: every sample sees the same
    thickness, so the antialiased image equals the single-ray one; bad counts are refused."""
    dens = np.zeros((16, 16, 16), np.float32)
    dens[4:12] = 0.5
    view = orthographic_view(dens.shape, (1, 0, 0), size=(3, 3), pixel_size=4.0)
    tf = TransferFunction("exponential", 1.0)
    one = rc.raycast(dens, view, tf)
    np.testing.assert_allclose(rc.supersampled(dens, view, tf, 4)[1, 1], one[1, 1], atol=1e-6)
    for bad in (0, 17, True, 2.0):
        with pytest.raises(CvrSettingsError, match="samples"):
            rc.supersampled(dens, view, tf, bad)
