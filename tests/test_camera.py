"""Tests of core.render.camera: framing, pixel <-> index maps, validation."""

from __future__ import annotations

import numpy as np
import pytest

from core.errors import CvrSettingsError
from core.render.camera import View, default_up, fit_pixel_size, orthographic_view

SHAPE = (6, 5, 4)
AXES = [np.eye(3)[a] * s for a in range(3) for s in (1.0, -1.0)]


def _phys(v):
    """Index-space vector -> the file's (x, y, z) = (i2, i1, i0)."""
    return np.asarray(v)[..., ::-1]


def _all_pixel_points(view, t):
    r, c = np.mgrid[0 : view.height, 0 : view.width]
    return view.pixel_to_point(c, r, np.full(c.shape, float(t)))


@pytest.mark.parametrize("v", AXES, ids=lambda v: str(v.tolist()))
def test_axis_aligned_pixel_centres_on_voxel_centres(v):
    view = orthographic_view(SHAPE, v)
    ax = int(np.flatnonzero(v)[0])
    others = [a for a in range(3) if a != ax]
    assert sorted((view.width, view.height)) == sorted(SHAPE[a] for a in others)
    # Every pixel centre at every integer t lands exactly on a voxel centre, and at the
    # t that reaches slice i along the axis the pixels cover that whole slice once.
    for i in range(SHAPE[ax]):
        t = i * v[ax]  # t = v . p and v = +-e_ax
        p = _all_pixel_points(view, t)
        assert np.array_equal(p, np.round(p))
        assert np.all(p[..., ax] == i)
        got = {tuple(x) for x in p.reshape(-1, 3).astype(int)}
        want = {tuple(x) for x in np.argwhere(np.ones(SHAPE, bool)) if x[ax] == i}
        assert got == want


@pytest.mark.parametrize("v", AXES, ids=lambda v: str(v.tolist()))
def test_nearly_axis_aligned_matches_axis(v):
    rng = np.random.default_rng(0)
    tilt = v + 1e-7 * rng.standard_normal(3)
    exact = orthographic_view((64, 48, 40), v)
    near = orthographic_view((64, 48, 40), tilt)
    assert (near.width, near.height) == (exact.width, exact.height)
    np.testing.assert_allclose(near.pixel_to_index, exact.pixel_to_index, atol=1e-4)


def test_row_zero_is_top_and_not_mirrored_concrete():
    # Looking along +x (index axis 2) with z (index axis 0) up, screen-right is -y.
    view = orthographic_view(SHAPE, (0, 0, 1))
    m = view.pixel_to_index
    np.testing.assert_array_equal(m[:3, 0], [0, -1, 0])  # right = -i1 = -y
    np.testing.assert_array_equal(m[:3, 1], [-1, 0, 0])  # down = -i0 = -z
    p_top = view.pixel_to_point(0, 0, 0.0)
    p_bottom = view.pixel_to_point(0, view.height - 1, 0.0)
    assert p_top[0] == SHAPE[0] - 1 and p_bottom[0] == 0


def test_handedness_random_views():
    # For a camera in a right-handed frame: right x up = -forward (towards the eye).
    rng = np.random.default_rng(1)
    for _ in range(50):
        v = rng.standard_normal(3)
        m = orthographic_view(SHAPE, v).pixel_to_index
        right, up, fwd = _phys(m[:3, 0]), -_phys(m[:3, 1]), _phys(m[:3, 2])
        np.testing.assert_allclose(np.cross(right, up), -fwd, atol=1e-12)


def test_orthonormal_frame_and_unit_direction():
    rng = np.random.default_rng(2)
    for _ in range(20):
        v = rng.standard_normal(3) * 7
        view = orthographic_view(SHAPE, v, pixel_size=1.0)
        a = view.pixel_to_index[:3, :3]
        np.testing.assert_allclose(a.T @ a, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(view.view_dir, v / np.linalg.norm(v), atol=1e-15)
        assert view.step_length == pytest.approx(1.0)


def _box_corners(shape):
    n = np.asarray(shape, float)
    return np.array(
        [
            [-0.5 + b0 * n[0], -0.5 + b1 * n[1], -0.5 + b2 * n[2]]
            for b0 in (0, 1)
            for b1 in (0, 1)
            for b2 in (0, 1)
        ]
    )


@pytest.mark.parametrize("ps", [1.0, 0.7, 2.5])
def test_random_views_frame_box_tightly(ps):
    rng = np.random.default_rng(3)
    shape = (37, 20, 11)
    corners = _box_corners(shape)
    for _ in range(30):
        v = rng.standard_normal(3)
        view = orthographic_view(shape, v, pixel_size=ps)
        crt = view.index_to_pixel(corners)
        # pixel (c, r) spans [c - 0.5, c + 0.5]: the image spans [-0.5, W - 0.5].
        tol = 1e-3
        assert crt[:, 0].min() >= -0.5 - tol and crt[:, 0].max() <= view.width - 0.5 + tol
        assert crt[:, 1].min() >= -0.5 - tol and crt[:, 1].max() <= view.height - 0.5 + tol
        # ... and one pixel less would not hold it.
        assert np.ptp(crt[:, 0]) > view.width - 1 and np.ptp(crt[:, 1]) > view.height - 1
        # centred: the volume centre projects to the image centre
        c = view.index_to_pixel((np.asarray(shape) - 1) / 2.0)
        np.testing.assert_allclose(c[:2], [(view.width - 1) / 2, (view.height - 1) / 2], atol=1e-9)


def test_t_zero_plane_through_index_origin():
    rng = np.random.default_rng(4)
    for _ in range(10):
        view = orthographic_view(SHAPE, rng.standard_normal(3))
        assert view.index_to_pixel([0.0, 0.0, 0.0])[2] == pytest.approx(0.0, abs=1e-12)


def test_pixel_size_and_size_override():
    v1 = orthographic_view((40, 30, 20), (1, 0, 0))
    v2 = orthographic_view((40, 30, 20), (1, 0, 0), pixel_size=2.0)
    assert (v2.width, v2.height) == (-(-v1.width // 2), -(-v1.height // 2))
    v3 = orthographic_view((40, 30, 20), (1, 0, 0), size=(100, 7))
    assert (v3.width, v3.height) == (100, 7)
    c = v3.index_to_pixel([19.5, 14.5, 9.5])
    np.testing.assert_allclose(c[:2], [49.5, 3.0], atol=1e-12)


def test_user_up_is_orthogonalised():
    view = orthographic_view(SHAPE, (0, 0, 1), up=(0, 1, 0.3))
    np.testing.assert_allclose(-view.pixel_to_index[:3, 1], [0, 1, 0], atol=1e-15)


def test_default_up_rule():
    np.testing.assert_array_equal(default_up((0, 0, 1)), [1, 0, 0])
    np.testing.assert_array_equal(default_up((0, 1, 0)), [1, 0, 0])
    np.testing.assert_array_equal(default_up((-1, 0, 0)), [0, 1, 0])
    np.testing.assert_array_equal(default_up((0.95, 0.3, 0.1)), [0, 1, 0])
    np.testing.assert_array_equal(default_up((0.85, 0.5, 0.2)), [1, 0, 0])


def test_general_affine_inverse_roundtrip():
    rng = np.random.default_rng(5)
    m = np.eye(4)
    m[:3, :3] = rng.standard_normal((3, 3))  # non-orthogonal, non-unit direction
    m[:3, 3] = rng.standard_normal(3) * 10
    view = View(m, 13, 9)
    c, r, t = rng.uniform(-3, 15, 50), rng.uniform(-3, 12, 50), rng.standard_normal(50)
    p = view.pixel_to_point(c, r, t)
    np.testing.assert_allclose(p, (m[:3, :3] @ np.stack([c + 0.5, r + 0.5, t]) + m[:3, 3:]).T)
    np.testing.assert_allclose(view.index_to_pixel(p), np.stack([c, r, t], axis=1), atol=1e-9)
    o = view.ray_origins(slice(2, 5))
    rr, cc = np.mgrid[2:5, 0:13]
    np.testing.assert_allclose(o, view.pixel_to_point(cc, rr, np.zeros(cc.shape)), atol=1e-12)
    assert view.step_length == pytest.approx(np.linalg.norm(m[:3, 2]))
    np.testing.assert_allclose(view.direction, m[:3, 2])


def test_view_matrix_is_read_only_copy():
    m = np.eye(4)
    view = View(m, 4, 4)
    m[0, 0] = 5
    assert view.pixel_to_index[0, 0] == 1
    with pytest.raises(ValueError):
        view.pixel_to_index[0, 0] = 3


@pytest.mark.parametrize(
    "m, w, h",
    [
        (np.eye(3), 4, 4),
        (np.full((4, 4), np.nan), 4, 4),
        (np.diag([1.0, 1.0, 0.0, 1.0]), 4, 4),
        (np.array([[1, 1, 0, 0], [1, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), 4, 4),
        (np.vstack([np.eye(4)[:3], [0, 0, 1, 1]]), 4, 4),
        (np.eye(4), 0, 4),
        (np.eye(4), 4, -1),
        (np.eye(4), True, 4),
        (np.eye(4), 2.5, 4),
        ("abc", 4, 4),
    ],
)
def test_view_validation(m, w, h):
    with pytest.raises(CvrSettingsError):
        View(m, w, h)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"view_dir": (0, 0, 0)},
        {"view_dir": (np.nan, 0, 1)},
        {"view_dir": (np.inf, 0, 1)},
        {"view_dir": (1, 0)},
        {"view_dir": (0, 0, 1), "up": (0, 0, -3)},
        {"view_dir": (0, 0, 1), "up": (1e-9, 0, 1)},
        {"view_dir": (0, 0, 1), "up": (0, 0, 0)},
        {"view_dir": (0, 0, 1), "pixel_size": 0},
        {"view_dir": (0, 0, 1), "pixel_size": np.nan},
        {"view_dir": (0, 0, 1), "size": (0, 3)},
        {"view_dir": (0, 0, 1), "shape": (4, 0, 4)},
        {"view_dir": (0, 0, 1), "shape": (4, 4)},
    ],
)
def test_orthographic_view_errors(kwargs):
    kwargs = dict(kwargs)
    shape = kwargs.pop("shape", SHAPE)
    with pytest.raises(CvrSettingsError):
        orthographic_view(shape, **kwargs)


def test_index_to_pixel_shape_error():
    with pytest.raises(CvrSettingsError):
        orthographic_view(SHAPE, (0, 0, 1)).index_to_pixel(np.zeros((4, 2)))


def _box_in_pixels(view: View, shape) -> np.ndarray:
    """The voxel-extent box's 8 corners in pixel-edge coordinates (0..W, 0..H)."""
    corners = np.array(np.meshgrid(*[(-0.5, n - 0.5) for n in shape], indexing="ij"))
    crt = view.index_to_pixel(corners.reshape(3, -1).T)
    return crt[:, :2] + 0.5


@pytest.mark.parametrize("size", [(64, 48), (48, 64), (512, 512), (7, 300)])
@pytest.mark.parametrize("view_dir", [(1, 0, 0), (0.3, 0.5, 0.81), (-0.6, 0.2, 0.7)])
def test_fit_pixel_size_frames_the_whole_volume(size, view_dir):
    """With a size and no pixel size the volume fills the image along its tighter side."""
    shape = (128, 40, 90)
    ps = fit_pixel_size(shape, view_dir, size)
    view = orthographic_view(shape, view_dir, size=size, pixel_size=ps)
    xy = _box_in_pixels(view, shape)
    w, h = size
    assert xy[:, 0].min() >= -1e-6 and xy[:, 0].max() <= w + 1e-6
    assert xy[:, 1].min() >= -1e-6 and xy[:, 1].max() <= h + 1e-6
    span = max(np.ptp(xy[:, 0]) / w, np.ptp(xy[:, 1]) / h)
    assert span == pytest.approx(1.0, abs=1e-6)  # touches both edges of one side


def test_fit_pixel_size_refuses_a_bad_size():
    with pytest.raises(CvrSettingsError, match="size"):
        fit_pixel_size((8, 8, 8), (1, 0, 0), (0, 10))
