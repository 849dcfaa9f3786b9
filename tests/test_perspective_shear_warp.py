"""Perspective shear-warp (core.render.perspective_shear_warp) against perspective ray casting,
the per-subcube path and closed forms."""

import numpy as np
import pytest
from phantoms import blob_phantom

from core import codec
from core.errors import CvrSettingsError
from core.render import perspective_shear_warp, perspective_split, raycast
from core.render import pipeline as render
from core.render.perspective import framing_camera, look_at
from core.render.transfer import TransferFunction
from core.volume import as_volume
from tests.test_raycast import _unit_rays
from tests.test_render import XRAY, density, encode, mse255

SHAPE = (24, 20, 28)
CENTRE = (np.array(SHAPE) - 1) / 2.0
DIAG = float(np.linalg.norm(SHAPE))
#: directions from the volume's centre to the eye
EYES = [(-41.5, -5.5, 6.5), (0.5, 50.5, -23.5), (28.5, -34.5, 31.5), (0.0, 0.0, -48.5)]


def _camera(direction, distance=2.0, w=40, h=36):
    """Eye ``distance`` volume diagonals from the centre, framing the volume."""
    d = np.asarray(direction, float)
    eye = CENTRE + d / np.linalg.norm(d) * distance * DIAG
    return look_at(eye, CENTRE, w, h, 0.9 * distance * DIAG)


@pytest.fixture(scope="module")
def blobs():
    a = blob_phantom(SHAPE, seed=7)
    cv = encode(a, 4)
    return cv, density(cv)


@pytest.mark.parametrize("eye", EYES)
@pytest.mark.parametrize("distance", [1.0, 2.0])
def test_xray_matches_perspective_line_integrals(blobs, eye, distance):
    cv, dens = blobs
    pv = _camera(eye, distance)
    res = render.render(cv, pv, XRAY, quality="high")
    # eyes one diagonal away see the far face at up to 2.2 times the near face's distance;
    # beyond SPLIT_DEPTH_RATIO views are split into depth zones (core.render.perspective_split)
    ratio = perspective_shear_warp.depth_ratio(pv, SHAPE)
    want = "layers" if ratio <= perspective_split.SPLIT_DEPTH_RATIO else "split"
    assert res.stats.compositing == want
    ref = raycast.line_integrals(dens, pv, step=0.25)
    # every voxel plane lands where the camera sees it: no parallel-ray approximation, so
    # an eye one volume diagonal away is as good as a far one (measured 0.005-0.11)
    assert mse255(res.rgba[..., 0], ref) < 0.3
    assert abs(res.rgba[..., 0].sum() / ref.sum() - 1) < 0.01


def test_mass_of_single_voxels():
    """Two voxels' line integrals, summed over the image, are their mass over the pixel
    area at their depth; the peaks land on the ray caster's pixels."""
    vol = np.zeros((16, 16, 16), np.float32)
    vol[5, 6, 9], vol[12, 3, 4] = 1.0, 0.5
    cv = codec.encode(as_volume(vol), codec.EncodeSettings(block=4, psnr=90.0))
    c = np.full(3, 7.5)
    for eye in ([7.5, 7.5, -200.0], [-200.0, 7.5, 7.5], [7.5, 7.5, 60.0]):
        up = (1.0, 0.0, 0.0) if eye[0] == 7.5 else (0.0, 1.0, 0.0)
        pv = look_at(eye, c, 32, 32, 1.8 * np.linalg.norm(c - np.array(eye)), up=up)
        ref = raycast.line_integrals(density(cv), pv, step=0.1)
        img = render.render(cv, pv, XRAY, quality="high").rgba[..., 0]
        assert np.unravel_index(img.argmax(), img.shape) == np.unravel_index(
            ref.argmax(), ref.shape
        )
        np.testing.assert_allclose(img.sum(), ref.sum(), rtol=0.03)


@pytest.mark.parametrize("eye", EYES)
@pytest.mark.parametrize("kind", ["exponential", "linear"])
def test_opacity_close_to_perspective_ray_casting(blobs, eye, kind):
    cv, dens = blobs
    pv = _camera(eye)
    tf = TransferFunction(kind, 1.0 if kind == "exponential" else 0.4)
    ref = raycast.raycast(dens, pv, tf, step=0.25, early_exit=0.0)
    lay = render.render(cv, pv, tf, quality="high")
    sub = render.render(cv, pv, tf, quality="high", compositing="subcubes")
    assert lay.stats.compositing == "layers" and sub.stats.compositing == "subcubes"
    e_lay = mse255(lay.rgba[..., 0], ref[..., 0])
    e_sub = mse255(sub.rgba[..., 0], ref[..., 0])
    assert np.isfinite(lay.rgba).all()
    # measured: exponential 0.43-12.0 against 6.5-23.7 per subcube, linear 0.18-3.0 against
    # 3.9-10.2; dense, hard-edged blobs seen along their short axis are the hardest case
    assert e_lay < 13.0, e_lay
    assert e_lay < e_sub, (e_lay, e_sub)


def test_layer_axis_needs_the_eye_outside_the_support():
    pv = _camera(EYES[0])
    assert perspective_shear_warp.layer_axis(pv, SHAPE) == 0
    beside = look_at([11.5, 9.5, -35.0], CENTRE, 8, 8, 10.0)  # inside along 0 and 1
    assert perspective_shear_warp.layer_axis(beside, SHAPE) == 2
    inside = look_at([11.5, 9.5, 14.0], [11.5, 9.5, 27.0], 8, 8, 10.0)
    assert perspective_shear_warp.layer_axis(inside, SHAPE) is None


def test_base_plane_rays_meet_the_output_rays(blobs):
    """The warp's projective map: the output pixel's ray meets the base plane where the
    base pixel's own ray leaves the eye."""
    pv = _camera(EYES[2])
    fr = perspective_shear_warp.perspective_frame(pv, SHAPE)
    P = fr.pixel_points()
    assert np.allclose(P[..., fr.axis], fr.z0)
    # a base pixel centre projects (through the eye) onto an output point, and that point's
    # ray meets the base plane at the same centre
    pts = P[::5, ::7].reshape(-1, 3)
    back = fr.to_plane(pv.eye + (pts - pv.eye) * 1.7)  # any point along the same ray
    np.testing.assert_allclose(back, pts[:, [fr.cols_axis, fr.rows_axis]], atol=1e-9)


def test_min_spacing_is_met_on_the_far_face():
    """Planes shrink away from the eye: the floor holds for the far face's voxels."""
    pv = framing_camera(SHAPE, EYES[0], 1.0, 200)  # pixels much finer than the voxels
    fine = perspective_shear_warp.perspective_frame(pv, SHAPE)
    fr = perspective_shear_warp.perspective_frame(pv, SHAPE, min_spacing=1.0)
    a = fr.axis
    far = SHAPE[a] - 0.5 if fr.forward > 0 else -0.5
    sigma_far = (fr.z0 - fr.eye[a]) / (far - fr.eye[a])
    assert fine.h < fr.h
    np.testing.assert_allclose(fr.h, sigma_far, rtol=1e-12)


def test_eye_inside_the_volume_is_split_not_refused(blobs):
    """No layer axis: the default (and ``layers``) split the view
    (core.render.perspective_split); per-subcube compositing is still there on request."""
    cv, _ = blobs
    inside = look_at([11.5, 9.5, 14.0], [11.5, 9.5, 27.0], 16, 16, 12.0)
    tf = TransferFunction("exponential", 1.0)
    for kw in ({}, {"compositing": "layers"}):
        res = render.render(cv, inside, tf, **kw)
        assert res.stats.compositing == "split"
        assert np.isfinite(res.rgba).all()
    assert render.render(cv, inside, tf, compositing="subcubes").stats.compositing == "subcubes"


def test_wide_field_of_view_has_no_nan():
    """Pixels whose rays point away from the volume (or along the layers) see nothing."""
    a = blob_phantom(SHAPE, seed=2)
    cv = encode(a, 4)
    pv = look_at([-3.0, 9.5, 13.5], CENTRE, 64, 64, 6.0, up=(0.0, 1.0, 0.0))  # ~160 degrees
    for tf in (XRAY, TransferFunction("exponential", 2.0), TransferFunction("linear", 0.5)):
        res = render.render(cv, pv, tf)
        assert res.stats.compositing == "split"  # the eye 3 voxels from the volume
        assert np.isfinite(res.rgba).all()
        assert np.all((res.rgba[..., 3] >= 0) & (res.rgba[..., 3] <= 1))
        d = res.depth[np.isfinite(res.depth)]
        assert np.all(d >= 0)


def test_depth_is_the_distance_to_what_is_seen():
    a = np.zeros(SHAPE, np.float32)
    a[:, :, 16:18] = 1.0  # an opaque wall around i2 = 16.5
    cv = encode(a, 4)
    pv = look_at([11.5, 9.5, -30.0], [11.5, 9.5, 16.5], 24, 24, 30.0)
    res = render.render(cv, pv, TransferFunction("exponential", 20.0))
    seen = res.rgba[..., 3] > 0.5
    assert seen.sum() > 100
    u = _unit_rays(pv)
    dist = (16.5 - pv.eye[2]) / u[..., 2]  # distance from the eye to the wall's mid-plane
    np.testing.assert_allclose(res.depth[seen], dist[seen], atol=cv.settings.block + 1)
    assert np.isinf(res.depth[res.rgba[..., 3] == 0]).all()


def test_skips_do_not_change_the_image(blobs):
    cv, _ = blobs
    pv = _camera(EYES[2])
    tf = TransferFunction("exponential", 1.0)
    base = render.render(cv, pv, tf).rgba
    for kw in ({"skip_empty": False}, {"skip_offscreen": False}, {"batch_pixels": 5000}):
        np.testing.assert_allclose(render.render(cv, pv, tf, **kw).rgba, base, atol=1e-5)
    off = render.render(cv, pv, tf, early_termination=False).rgba
    assert np.abs(off - base).max() < 2e-3  # early termination gives up at most eps = 1e-3


def test_far_eye_approaches_the_orthographic_error(blobs):
    """A far eye with a long lens: nearly parallel rays, close to perspective ray casting."""
    cv, dens = blobs
    pv = _camera(EYES[3], 500.0)
    ref = raycast.line_integrals(dens, pv, step=0.25)
    assert mse255(render.render(cv, pv, XRAY, quality="high").rgba[..., 0], ref) < 0.1


def test_a_volume_small_in_the_image_is_rendered(blobs):
    """A far volume covering a few pixels of a large image, between the sample pixels the
    frame measures its spacing at, still gets a base plane and matches the ray caster."""
    cv, dens = blobs
    d = np.asarray(EYES[2], float)
    d /= np.linalg.norm(d)
    side = np.cross(d, (1.0, 0.0, 0.0))
    side /= np.linalg.norm(side)
    shift = 55.0 * side  # camera and target moved sideways: the volume lands off-centre
    eye = CENTRE + d * 20 * DIAG + shift
    pv = look_at(eye, CENTRE + shift, 400, 300, 4.5 * DIAG)
    ref = raycast.line_integrals(dens, pv, step=0.25)
    rows, cols = np.nonzero(ref)
    assert 0 < rows.size < 300  # about a 10 x 10 pixel spot of 120,000 pixels
    grid_c = np.linspace(0.5, 399.5, 17)
    grid_r = np.linspace(0.5, 299.5, 17)
    hits = np.any(np.abs(cols[:, None] + 0.5 - grid_c) < 0.5, axis=1) & np.any(
        np.abs(rows[:, None] + 0.5 - grid_r) < 0.5, axis=1
    )
    assert not hits.any()  # no sample pixel of the 17 x 17 grid sees the volume
    img = render.render(cv, pv, XRAY, quality="high").rgba[..., 0]
    assert img.sum() > 0
    assert abs(img.sum() / ref.sum() - 1) < 0.02
    assert mse255(img, ref) < 0.5


@pytest.mark.parametrize(
    "eye, words",
    [((3.5, 3.5, 3.5), "centre"), ((12.0, 10.0, 14.0), "projection window")],
)
def test_eye_inside_that_per_subcube_compositing_cannot_place_is_refused_clearly(blobs, eye, words):
    """Inside the volume the per-subcube fallback either has no direction (the eye at a tile's
    centre) or would need enormous windows next to the eye (measured 10037 x 112279 pixels):
    a clear error before anything large is allocated, not NaN images or a MemoryError."""
    cv, _ = blobs
    e = np.array(eye)
    pv = look_at(e, e + np.array([1.0, 0.3, 0.2]), 64, 48, 40.0)
    tf = TransferFunction("exponential", 1.0)
    with pytest.raises(CvrSettingsError, match=words):
        render.render(cv, pv, tf, compositing="subcubes")
    res = render.render(cv, pv, tf)  # the default splits the view instead
    assert res.stats.compositing == "split" and np.isfinite(res.rgba).all()
