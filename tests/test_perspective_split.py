"""Pinhole eyes inside the volume (core.render.perspective_split) and the pieces it is built from:
region decoding, ray casting up to a per-pixel distance, layer renders of a range of planes
for some pixels, against ray casting, closed forms and the unsplit renderer."""

import numpy as np
import pytest
from phantoms import blob_phantom

from core import codec
from core.render import perspective_shear_warp, perspective_split, raycast
from core.render import pipeline as render
from core.render.layers import LayerSettings
from core.render.perspective import look_at
from core.render.transfer import TransferFunction
from core.volume import as_volume
from tests.test_render import XRAY, density, encode, mse255

SHAPE = (40, 36, 44)
EXP = TransferFunction("exponential", 1.0)


@pytest.fixture(scope="module")
def blobs():
    a = blob_phantom(SHAPE, seed=3)
    cv = encode(a, 4)
    return cv, density(cv)


# ------------------------------------------------------------------ decode_box


@pytest.mark.parametrize(
    "lo, hi",
    [
        ((0, 0, 0), SHAPE),
        ((3, 5, 2), (19, 29, 11)),
        ((-4, 0, 30), (5, 90, 44)),
        ((9, 9, 9), (10, 10, 10)),
    ],
)
def test_decode_box_is_the_decoded_region(blobs, lo, hi):
    cv, dens = blobs
    box = codec.decode_box(cv, np.array(lo), np.array(hi))
    lo_c = np.clip(lo, 0, SHAPE)
    hi_c = np.clip(hi, lo_c, SHAPE)
    ref = dens[lo_c[0] : hi_c[0], lo_c[1] : hi_c[1], lo_c[2] : hi_c[2]]
    assert box.shape == ref.shape and box.dtype == np.float32
    np.testing.assert_allclose(box, ref, atol=2e-6)


def test_decode_box_of_empty_subcubes_and_outside_is_zero():
    a = np.zeros((16, 16, 16), np.float32)
    a[12:, 12:, 12:] = 5.0
    cv = codec.encode(as_volume(a), codec.EncodeSettings(block=4, overlap=0, psnr=60.0))
    assert cv.empty.sum() > 0
    assert not codec.decode_box(cv, np.zeros(3, int), np.full(3, 8)).any()
    assert codec.decode_box(cv, np.full(3, 20), np.full(3, 30)).size == 0
    far = codec.decode_box(cv, np.full(3, 12), np.full(3, 16))
    np.testing.assert_allclose(far, 1.0, atol=1e-2)  # 60 dB of the range


# ------------------------------------------------------------------ ray casting to s_max


def _uniform(side=32, value=0.5):
    return np.full((side,) * 3, value, np.float32)


@pytest.mark.parametrize("length", [3.0, 7.25, 10.5, 12.9])
def test_march_to_s_max_is_the_exponential_slab_closed_form(length):
    """Uniform density D from the eye at the centre: opacity 1 - exp(-k D L) for a stop at L
    voxels, whatever its fraction (the last sample takes the remainder)."""
    d = _uniform()
    e = np.array([15.5, 15.5, 15.5])
    pv = look_at(e, e + [0.2, 0.1, 1.0], 9, 7, 6.0)
    s_max = np.full((7, 9), length, np.float32)
    rgb, a, dep = raycast.march(d, pv, EXP, 1.0, 0.0, s_max=s_max, depth=True)
    # the first sample sits at the eye and stands for [0, 1/2], the last for up to L
    want = 1 - np.exp(-0.5 * length)
    np.testing.assert_allclose(a, want, rtol=2e-5)
    np.testing.assert_allclose(rgb[..., 0], 0.5 * want, rtol=2e-5)
    assert np.all((dep > 0) & (dep < length))


def test_march_with_a_nan_s_max_is_unlimited(blobs):
    _, dens = blobs
    pv = look_at([20.0, 18.0, 21.0], [30.0, 25.0, 40.0], 24, 20, 15.0)
    tf = TransferFunction("exponential", 3.0)
    rgb, a, dep = raycast.march(dens, pv, tf, 1.0, 1e-4, s_max=np.full((20, 24), np.nan))
    ref = raycast.raycast(dens, pv, tf)
    np.testing.assert_allclose(rgb[..., 0], ref[..., 0], atol=1e-6)
    np.testing.assert_allclose(a, ref[..., 3], atol=1e-6)
    assert dep is None


def test_line_integrals_to_s_max(blobs):
    d = _uniform(value=0.25)
    pv = look_at([15.5, 15.5, 15.5], [15.5, 15.5, 40.0], 5, 5, 4.0)
    s_max = np.linspace(2.0, 9.7, 25, dtype=np.float32).reshape(5, 5)
    got = raycast.line_integrals(d, pv, s_max=s_max)
    np.testing.assert_allclose(got, 0.25 * s_max, rtol=2e-5)
    _, dens = blobs
    pv = look_at([20.0, 18.0, 21.0], [30.0, 25.0, 40.0], 16, 12, 10.0)
    full = raycast.line_integrals(dens, pv)
    np.testing.assert_allclose(raycast.line_integrals(dens, pv, s_max=np.full((12, 16), 1e9)), full)


# ------------------------------------------------------------------ pieces of a layer render


@pytest.mark.parametrize("n", [1, 4, 8])
def test_zones_cover_the_half_space_within_the_ratio(n):
    cases = ((10.3, 18.5, 199.5), (150.0, 120.5, -0.5), (0.0, 8.5, 9.5), (10.0, 18.5, 63.5))
    for e_a, face, end in cases:
        zones = perspective_split._zones(e_a, face, end, 2.0, n)
        assert zones[0][0] == face and zones[-1][1] == end
        for (_, a1), (b0, _) in zip(zones[:-1], zones[1:], strict=True):
            assert a1 == b0  # contiguous
            assert (a1 + 0.5) % n == 0  # inner ends on subcube boundaries
        for i, (z0, z1) in enumerate(zones):
            assert (z0 - 0.5) % 1 == 0 and (z1 - 0.5) % 1 == 0
            assert abs(z1 - z0) >= 1
            if i < len(zones) - 2 or len(zones) == 1:  # the last may have taken a thin tail
                assert abs(z1 - e_a) <= 2.0 * abs(z0 - e_a)


def test_near_box_faces():
    lo, hi = perspective_split.near_box(np.array([3.2, 20.0, 30.7]), (40, 36, 44), 8.0)
    np.testing.assert_array_equal(lo, [-5.5, 11.5, 22.5])  # at least 8 from the eye
    np.testing.assert_array_equal(hi, [11.5, 28.5, 39.5])
    lo, hi = perspective_split.near_box(np.array([35.0, 18.0, 30.5]), (40, 36, 44), 8.0)
    assert hi[0] >= 40  # past the last voxel plane: nothing beyond
    assert hi[2] == 38.5  # planes 39..43 beyond it: kept
    lo, hi = perspective_split.near_box(np.array([20.0, 3.5, 20.0]), (40, 36, 44), 1.0)
    assert lo[1] == -1.0  # 1.5: planes 0 and 1 only beyond it, absorbed


def test_plane_ranges_of_a_layer_render_add_up(blobs):
    """X-ray sums are linear: the renders of two complementary plane ranges, and of two
    complementary pixel masks, add up to the whole render."""
    cv, _ = blobs
    pv = look_at([19.5, 17.5, -30.0], [19.5, 17.5, 22.0], 32, 28, 40.0)
    settings = LayerSettings(margin=4, slabs=1)
    whole, _, _ = perspective_shear_warp.render_perspective(cv, pv, XRAY, settings)
    parts = [
        perspective_shear_warp.render_perspective(cv, pv, XRAY, settings, axis=2, z_range=r)[0]
        for r in ((-0.5, 17.5), (17.5, 43.5))
    ]
    assert parts[0].sum() > 0.2 * whole.sum() and parts[1].sum() > 0.2 * whole.sum()
    # each range on its own base plane: the same sums, sampled differently (measured: whole
    # 1.86 from the line integrals, the two parts 2.12)
    assert abs((parts[0] + parts[1]).sum() / whole.sum() - 1) < 2e-3
    ref = raycast.line_integrals(density(cv), pv)[..., None]
    assert mse255(parts[0] + parts[1], ref) < 1.3 * mse255(whole, ref) + 0.1
    mask = np.zeros((28, 32), bool)
    mask[:, :13] = True
    halves = [
        perspective_shear_warp.render_perspective(
            cv, pv, XRAY, settings, axis=2, z_range=(-0.5, 43.5), pixel_mask=m
        )[0]
        for m in (mask, ~mask)
    ]
    assert not halves[0][~mask].any() and not halves[1][mask].any()
    np.testing.assert_allclose(halves[0] + halves[1], whole, atol=2e-3 * whole.max())


# ------------------------------------------------------------------ whole renders

INSIDE_EYES = [
    ([20.0, 18.0, 6.0], [20.0, 18.0, 40.0]),  # near a face, looking across
    ([21.3, 16.7, 23.2], [5.0, 30.0, 10.0]),  # the middle, oblique
    ([3.5, 3.5, 3.5], [30.0, 20.0, 25.0]),  # a tile centre near a corner
    ([20.0, 18.0, 22.0], [20.0, 18.0, 60.0]),  # exactly along an axis (odd image size)
]


@pytest.mark.parametrize("eye, target", INSIDE_EYES)
def test_eye_inside_matches_ray_casting(blobs, eye, target):
    cv, dens = blobs
    pv = look_at(np.array(eye), np.array(target), 49, 41, 30.0)
    assert perspective_shear_warp.layer_axis(pv, SHAPE) is None
    ref = raycast.raycast(dens, pv, EXP)
    res = render.render(cv, pv, EXP)
    assert res.stats.compositing == "split"
    assert np.isfinite(res.rgba).all()
    # measured 0.02-3.2 on these small, wide-angle views (the near box is the ray caster's
    # own; the zones are layer renders); the 128x256x256 CT at 512^2 gives 0.03-1.9
    assert mse255(res.rgba[..., 0], ref[..., 0]) < 5.0
    np.testing.assert_allclose(res.rgba[..., 3].mean(), ref[..., 3].mean(), rtol=0.03)
    seen = res.rgba[..., 3] > 0.05
    assert np.isfinite(res.depth[seen]).all() and (res.depth[seen] > 0).all()
    x = render.render(cv, pv, XRAY).rgba[..., 0]
    xref = raycast.line_integrals(dens, pv)
    assert mse255(x, xref) < 3.0  # measured 0.15-1.8
    assert abs(x.sum() / xref.sum() - 1) < 0.02


def test_eye_inside_qualities_and_opaque_settings(blobs):
    """Every quality, an opaque k and a colour table, without NaN; opaque renders need
    little more than the near box."""
    cv, dens = blobs
    pv = look_at(np.array([21.3, 16.7, 23.2]), np.array([5.0, 30.0, 10.0]), 40, 32, 25.0)
    for q in ("fast", "balanced", "high"):
        res = render.render(cv, pv, EXP, quality=q)
        assert np.isfinite(res.rgba).all() and res.stats.compositing == "split"
    opaque = TransferFunction("exponential", 200.0)
    res = render.render(cv, pv, opaque)
    ref = raycast.raycast(dens, pv, opaque)
    assert mse255(res.rgba[..., 0], ref[..., 0]) < 2.0
    # opaque near the eye: the zones behind serve fewer pixels and project fewer subcubes
    faint = render.render(cv, pv, TransferFunction("exponential", 0.02)).stats.projected
    assert res.stats.projected < 0.5 * faint
    colour = np.stack([np.linspace(0, 1, 8), np.linspace(1, 0, 8), np.full(8, 0.5)], axis=1)
    table = TransferFunction("table", 1.0, opacity_table=np.linspace(0, 0.5, 8), color_table=colour)
    out = render.render(cv, pv, table)
    ref = raycast.raycast(dens, pv, table)
    assert np.isfinite(out.rgba).all()
    assert mse255(out.rgba[..., :3], ref[..., :3]) < 2.0


@pytest.mark.parametrize("gap", [9.5, 20.0, 40.0])
def test_eye_outside_with_the_near_box_off_the_volume(blobs, gap):
    """The near box lies (partly or wholly) outside the voxels: nothing to ray cast there,
    the zones do everything (X-ray and opacity)."""
    cv, dens = blobs
    pv = look_at(np.array([19.5, 17.5, -gap]), [19.5, 17.5, 30.0], 33, 33, 25.0)
    for tf, ref in ((XRAY, raycast.line_integrals(dens, pv)), (EXP, None)):
        res = render.render(cv, pv, tf)
        assert np.isfinite(res.rgba).all()
        if ref is not None:  # measured 1.5 / 3.1 / 2.5, the classic path 0.4 / 2.6 / 2.5
            assert mse255(res.rgba[..., 0], ref) < 4.0
            assert abs(res.rgba[..., 0].sum() / ref.sum() - 1) < 0.01


@pytest.mark.parametrize("gap", [1.5, 6.0])
def test_eye_next_to_the_volume_is_split_and_matches_ray_casting(blobs, gap):
    """An eye just outside a face: one base plane would magnify the near planes 30-100
    times against the far ones (depth_ratio), so the view is split; it is at least as close
    to ray casting as the classic layer path (measured 1.06 / 0.60 against 49 / 0.65 at gaps
    of 1.5 / 6 voxels)."""
    cv, dens = blobs
    eye = np.array([19.5, 17.5, -gap])
    pv = look_at(eye, [19.5, 17.5, 30.0], 40, 40, 20.0)
    assert perspective_shear_warp.depth_ratio(pv, SHAPE) > perspective_split.SPLIT_DEPTH_RATIO
    res = render.render(cv, pv, EXP)
    assert res.stats.compositing == "split"
    ref = raycast.raycast(dens, pv, EXP)
    settings = LayerSettings(margin=3, slabs=3)
    classic = perspective_shear_warp.render_perspective(cv, pv, EXP, settings)
    err = mse255(res.rgba[..., 0], ref[..., 0])
    assert err < 2.0
    assert err < 1.2 * mse255(classic[0][..., 0], ref[..., 0]) + 0.1


def test_depth_ratio():
    pv = look_at([19.5, 17.5, -44.5], [19.5, 17.5, 30.0], 8, 8, 10.0)
    assert perspective_shear_warp.depth_ratio(pv, SHAPE) == pytest.approx(88.0 / 44.0)
    inside = look_at([19.5, 17.5, 20.0], [19.5, 17.5, 30.0], 8, 8, 10.0)
    assert perspective_shear_warp.depth_ratio(inside, SHAPE) == np.inf


@pytest.mark.parametrize("n, slabs", [(1, 1), (4, 3), (8, 4), (8, 1)])
def test_near_box_faces_fall_on_slab_boundaries(n, slabs):
    """A face inside a depth slab would leave a sliver of it (half a voxel) to the zone,
    averaged over a whole voxel (LENS_FLOOR): dark bands (measured MSE 13 against 0.6 on
    the 256^2 CT when the face fell mid-slab)."""
    edges = set(np.linspace(0, n, slabs + 1).round().astype(int) % n)
    for e in np.linspace(20.0, 23.0, 13):
        eye = np.array([60.0, 61.3, e])
        lo, hi = perspective_split.near_box(eye, (200, 200, 200), 9.0, n, slabs)
        assert np.all(hi - eye >= 9.0) and np.all(eye - lo >= 9.0)
        for f in (*lo, *hi):
            assert int(round(f + 0.5)) % n in edges
        assert np.all(hi - eye < 9.0 + n + 1) and np.all(eye - lo < 9.0 + n + 1)


def test_opacity_inside_does_not_depend_on_where_the_face_falls(blobs):
    """A faint opacity (the zones matter): the half-weight plane at the seam is a slab of
    half a voxel, composited as such (not averaged over LENS_FLOOR's whole voxel).
    Measured 0.23-0.85 for these eyes; with the floor applied there, 3.4-9.2."""
    cv, dens = blobs
    faint = TransferFunction("exponential", 0.1)
    errs = []
    for z in (19.0, 19.5, 20.0, 20.5, 21.0, 22.5):
        pv = look_at(np.array([20.0, 18.0, z]), [20.0, 18.0, 60.0], 33, 33, 30.0)
        ref = raycast.raycast(dens, pv, faint)
        res = render.render(cv, pv, faint)
        assert res.stats.compositing == "split"
        errs.append(mse255(res.rgba[..., 0], ref[..., 0]))
    assert max(errs) < 1.5, errs


def _end_heavy(shape=(40, 36, 44)):
    """Density concentrated at both ends of axis 2 (planes 0 and 43 hold the most)."""
    z = np.arange(shape[2], dtype=np.float32)
    prof = np.exp(-z / 6.0) + np.exp(-(shape[2] - 1 - z) / 6.0)
    return np.broadcast_to(prof, shape).astype(np.float32).copy()


@pytest.mark.parametrize("eye_z, target_z", [(-9.0, 30.0), (-12.0, 30.0), (52.0, 10.0)])
def test_eye_outside_with_a_face_on_the_volume_keeps_the_first_plane(eye_z, target_z):
    """The near box ends exactly on the volume's support (-1/2 or N - 1/2) and is not ray
    cast: the first plane beyond counts whole, not at half weight (it lost half of plane
    0: sums 0.953 of the line integrals, MSE 93).  Both directions along the axis."""
    a = _end_heavy()
    cv = codec.encode(as_volume(a), codec.EncodeSettings(block=4, psnr=60.0))
    dens = density(cv)
    pv = look_at(np.array([19.5, 17.5, eye_z]), [19.5, 17.5, target_z], 25, 25, 40.0)
    res = render.render(cv, pv, XRAY)
    assert res.stats.compositing == "split"
    got = res.rgba[..., 0]
    ref = raycast.line_integrals(dens, pv, step=0.05)
    assert abs(got.sum() / ref.sum() - 1) < 0.005
    assert mse255(got, ref) < 15.0  # measured 3.9-5.7 (the layers on this steep profile)


@pytest.mark.parametrize("forward", [1, -1])
def test_the_seam_is_exact_in_both_directions(forward):
    """A step in density right behind the near box's face, the eye looking along +z or -z
    (mirrored): the near box is ray cast to the first plane beyond the face, which the zone
    counts at half weight, so near the axis (where the layers are exact too) the X-ray sums
    are the trilinear interpolant's line integrals (a fine-step ray cast): measured
    0.9997-1.0000 of the reference.  Stopping at the face and counting that plane whole
    gave 25.125 / 25."""
    a = np.zeros((40, 36, 44), np.float32)
    eye_z, face = 10.0, 19.5  # n = 4, radius 8, X-ray (one slab): faces on subcube bounds
    a[:, :, 20:] = 1.0
    if forward < 0:
        a = a[:, :, ::-1].copy()
        eye_z, face = 43.0 - eye_z, 43.0 - face
    cv = codec.encode(as_volume(a), codec.EncodeSettings(block=4, psnr=70.0))
    dens = density(cv)
    pv = look_at(np.array([19.5, 17.5, eye_z]), [19.5, 17.5, eye_z + 30.0 * forward], 21, 21, 60.0)
    lo, hi = perspective_split.near_box(pv.eye, a.shape, 8.0, 4, 1)
    assert (hi if forward > 0 else lo)[2] == face
    got = render.render(cv, pv, XRAY).rgba[..., 0]
    ref = raycast.line_integrals(dens, pv, step=0.02)
    np.testing.assert_allclose(got[9:12, 9:12], ref[9:12, 9:12], rtol=1e-3)
