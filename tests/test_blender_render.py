"""Rendering inside Blender: bpy.ops.cvr.render, compositing, the render_pre handler, previews.

The checks live in tests/blender_runner.py (group ``render``) and run in one
Blender child process of their own (see tests/blender_support.py); each is
reported here as its own test.  The pure camera mapping and layer compositing of
``cvr_addon`` are tested here directly, without bpy, on synthetic matrices.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import blender_runner  # noqa: E402
from blender_support import (  # noqa: E402
    assert_run_complete,
    blender_unavailable_reason,
    check_result,
    run_checks,
)

from core.errors import CvrSettingsError
from cvr_addon import camera_map, geometry, layers, outputs  # noqa: E402

# ------------------------------------------------------------------ synthetic scenes


def rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    """Blender's XYZ Euler rotation as a 3x3 matrix (R = Rz Ry Rx)."""
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    rot_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    rot_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rot_z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rot_z @ rot_y @ rot_x


def transform(location, rot, scale=(1.0, 1.0, 1.0)) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rotation(*rot) @ np.diag(scale)
    m[:3, 3] = location
    return m


def look_at(eye, target, scale=(1.0, 1.0, 1.0)) -> np.ndarray:
    """Camera matrix_world at ``eye`` looking at ``target`` (-z forward, +y up), scaled."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    m = np.eye(4)
    m[:3, :3] = np.stack([right, up, back], axis=1) @ np.diag(scale)
    m[:3, 3] = eye
    return m


def frame(kind: str, half_w: float, half_h: float, shift=(0.0, 0.0), depth: float = 1.0):
    """Camera frame corners [tr, br, bl, tl] like view_frame(): shifted, at ``-depth``."""
    sx, sy = shift
    z = -depth
    return np.array(
        [
            [half_w + sx, half_h + sy, z],
            [half_w + sx, -half_h + sy, z],
            [-half_w + sx, -half_h + sy, z],
            [-half_w + sx, half_h + sy, z],
        ]
    )


def reference_pixels(cam_matrix, corners, kind, w, h, world):
    """``(c, r, Z)`` the way bpy_extras.object_utils.world_to_camera_view computes them."""
    cam = cam_matrix.copy()
    cam[:3, :3] /= np.linalg.norm(cam[:3, :3], axis=0)  # matrix_world.normalized()
    inv = np.linalg.inv(cam)
    out = []
    for p in np.atleast_2d(world):
        co = inv[:3, :3] @ p + inv[:3, 3]
        z = -co[2]
        f = [np.array(v, float) for v in corners[:3]]
        if kind == "PERSP":
            f = [-(v / (v[2] / z)) for v in f]
        min_x, max_x = f[2][0], f[1][0]
        min_y, max_y = f[1][1], f[0][1]
        x = (co[0] - min_x) / (max_x - min_x)
        y = (co[1] - min_y) / (max_y - min_y)
        out.append((x * w - 0.5, (1 - y) * h - 0.5, z))
    return np.array(out)


SHAPE, SPACING = (24, 28, 32), (2.0, 1.0, 1.5)
OBJ = transform((5.0, -3.0, 2.0), (0.4, -0.3, 0.8), (1.2, 0.7, 1.0))
CASES = {
    "ortho": (
        "ORTHO",
        look_at((40, -110, 45), (5, -3, 2), (2.0, 2.0, 2.0)),
        (40.0, 30.0),
        (3.0, -1.5),
        1.0,
    ),
    "ortho-wide": ("ORTHO", look_at((-90, 20, -30), (0, 0, 0)), (50.0, 20.0), (0.0, 4.0), 0.5),
    "persp": (
        "PERSP",
        look_at((30, -75, 35), (5, -3, 2), (1.0, 3.0, 0.5)),
        (0.4, 0.3),
        (0.05, -0.02),
        1.0,
    ),
    "persp-tall": ("PERSP", look_at((0, -60, 80), (0, 0, 0)), (0.2, 0.45), (0.0, 0.1), 0.7),
}


def mapping_for(case: str, w: int = 120, h: int = 90):
    kind, cam, (hw, hh), shift, depth = CASES[case]
    corners = frame(kind, hw * depth, hh * depth, (shift[0] * depth, shift[1] * depth), depth)
    m = camera_map.build_mapping(cam, corners, kind, w, h, OBJ, SHAPE, SPACING)
    return m, cam, corners, kind


def index_to_world(points: np.ndarray) -> np.ndarray:
    local = np.c_[points, np.ones(len(points))] @ camera_map.index_to_local(SHAPE, SPACING).T
    return (local @ OBJ.T)[:, :3]


@pytest.fixture
def points() -> np.ndarray:
    rng = np.random.default_rng(7)
    corners = np.array(
        [[a, b, c] for a in (-0.5, 23.5) for b in (-0.5, 27.5) for c in (-0.5, 31.5)]
    )
    return np.vstack([corners, rng.uniform(-0.5, 27.5, size=(50, 3))])


# ------------------------------------------------------------------------ camera map


def test_local_to_index_inverts_voxel_centres():
    m = camera_map.local_to_index(SHAPE, SPACING)
    for idx in [(0, 0, 0), (23, 27, 31), (6, 20, 9)]:
        local = geometry.voxel_center_local(idx, SHAPE, SPACING)
        assert m @ [*local, 1.0] == pytest.approx([*idx, 1.0])
    assert np.allclose(camera_map.index_to_local(SHAPE, SPACING) @ m, np.eye(4))


def test_box_edges_are_the_twelve_box_edges():
    verts, _faces = geometry.box_geometry(SHAPE, SPACING)
    v = np.array(verts)
    edges = geometry.box_edges()
    assert len(edges) == 12 and len(set(edges)) == 12
    lengths = sorted(round(float(np.linalg.norm(v[a] - v[b])), 6) for a, b in edges)
    dims = geometry.box_dimensions(SHAPE, SPACING)
    assert lengths == sorted([round(d, 6) for d in dims for _ in range(4)])


def test_render_size_matches_blender():
    assert camera_map.render_size(1920, 1080, 100) == (1920, 1080)
    assert camera_map.render_size(1920, 1080, 33) == (633, 356)  # integer division
    with pytest.raises(CvrSettingsError):
        camera_map.render_size(1, 1, 1)


def test_normalized_camera_matrix_drops_scale():
    cam = look_at((1, 2, 3), (0, 0, 0), (2.0, 3.0, 0.5))
    n = camera_map.normalized_camera_matrix(cam)
    assert np.allclose(n[:3, :3].T @ n[:3, :3], np.eye(3))
    assert np.allclose(n[:3, 3], [1, 2, 3])


@pytest.mark.parametrize("case", sorted(CASES))
def test_index_points_project_like_world_to_camera_view(case, points):
    """Index -> pixel through the mapping equals Blender's projection of the world point."""
    m, cam, corners, kind = mapping_for(case)
    got = m.index_to_pixel(points)
    want = reference_pixels(cam, corners, kind, m.width, m.height, index_to_world(points))
    assert np.allclose(got, want, rtol=1e-9, atol=1e-7)


@pytest.mark.parametrize("case", sorted(CASES))
def test_pixel_rays_pass_through_their_pixels(case):
    """Pixel -> index along the ray, then world -> pixel again: the same pixel, Z = depth."""
    m, cam, corners, kind = mapping_for(case)
    c = np.array([0, 17, 60, 119, 42.5])
    r = np.array([0, 89, 30, 45, 7.25])
    for t in (1.0, 3.0, 250.0):
        p = m.pixel_to_point(c, r, np.full(c.shape, t))
        back = reference_pixels(cam, corners, kind, m.width, m.height, index_to_world(p))
        assert np.allclose(back[:, 0], c, atol=1e-7) and np.allclose(back[:, 1], r, atol=1e-7)
        assert np.allclose(back[:, 2], m.t_to_z(np.full(c.shape, t)), rtol=1e-9)
        assert np.allclose(m.index_to_pixel(p)[:, :2], np.c_[c, r], atol=1e-7)


def test_orthographic_matrix_conventions():
    m, cam, corners, _ = mapping_for("ortho")
    v = m.core_view()
    assert v.width == 120 and v.height == 90
    M = m.pixel_to_index
    g = m.camera_to_index
    # column 2 is the camera's -z axis (world units per unit t), column 1 points down
    assert np.allclose(M[:3, 2], g[:3, :3] @ [0, 0, -1])
    assert np.allclose(M[:3, 1], g[:3, :3] @ [0, -60.0 / 90, 0])
    assert np.allclose(M[:3, 0], g[:3, :3] @ [80.0 / 120, 0, 0])
    assert m.depth_scale == 1.0
    # ray parameter t is Blender Z: a point's t equals its camera-space depth
    p = np.array([[3.0, 4.0, 5.0]])
    world = index_to_world(p)[0]
    cam_n = camera_map.normalized_camera_matrix(cam)
    z = -(np.linalg.inv(cam_n) @ [*world, 1.0])[2]
    assert m.index_to_pixel(p)[0, 2] == pytest.approx(z)


def test_perspective_view_and_depth_conversion():
    m, cam, corners, _ = mapping_for("persp")
    pv = m.core_view()
    assert np.allclose(pv.eye, m.eye) and np.allclose(pv.pixel_to_ray, m.pixel_to_ray)
    cam_n = camera_map.normalized_camera_matrix(cam)
    eye_world = index_to_world(m.eye[None])[0]
    assert np.allclose(eye_world, cam_n[:3, 3])
    assert m.depth_scale == pytest.approx(1.0)  # frame at depth 1
    # The core reports perspective depth as index-space distance from the eye.
    s = np.full((m.height, m.width), 2.5)
    dist = s * m.ray_step_lengths()
    assert np.allclose(m.depth_to_z(dist), m.depth_scale * 2.5)
    assert np.isinf(m.depth_to_z(np.full((m.height, m.width), np.inf))).all()
    # core.render.perspective's own projection agrees with ours
    p = np.array([[3.0, 4.0, 5.0], [20.0, 1.0, 30.0]])
    assert np.allclose(pv.project(p)[:, :2], m.index_to_pixel(p)[:, :2])


def test_bad_inputs_are_settings_errors():
    kind, cam, _, _, _ = CASES["ortho"]
    good = frame("ORTHO", 1, 1)
    with pytest.raises(CvrSettingsError):
        camera_map.build_mapping(cam, good, "PANO", 10, 10, OBJ, SHAPE, SPACING)
    with pytest.raises(CvrSettingsError):
        camera_map.build_mapping(cam, good[:3], "ORTHO", 10, 10, OBJ, SHAPE, SPACING)
    with pytest.raises(CvrSettingsError):
        camera_map.build_mapping(
            cam, good, "ORTHO", 10, 10, np.diag([1, 0, 1, 1.0]), SHAPE, SPACING
        )
    with pytest.raises(CvrSettingsError):
        camera_map.build_mapping(
            cam, frame("PERSP", 1, 1, depth=-1), "PERSP", 10, 10, OBJ, SHAPE, SPACING
        )
    with pytest.raises(CvrSettingsError):
        camera_map.build_mapping(cam, good, "ORTHO", 10, 10, OBJ, (0, 1, 1), SPACING)


@pytest.mark.parametrize("case", ["ortho", "persp"])
def test_coarser_view_keeps_the_rays(case):
    m, *_ = mapping_for(case)
    f = 2.5
    c = m.coarser(f)
    assert (c.width, c.height) == (48, 36)
    cols, rows = np.array([0.0, 10.0, 119.0]), np.array([0.0, 44.0, 89.0])
    t = np.array([1.0, 2.0, 3.0])
    full = m.pixel_to_point(cols, rows, t)
    coarse = c.pixel_to_point((cols + 0.5) / f - 0.5, (rows + 0.5) / f - 0.5, t)
    assert np.allclose(full, coarse)
    assert c.pixel_footprint(SHAPE) == pytest.approx(f * m.pixel_footprint(SHAPE))
    with pytest.raises(CvrSettingsError):
        m.coarser(0.5)


def test_pixel_footprint():
    m, *_ = mapping_for("ortho")
    M = m.pixel_to_index
    assert m.pixel_footprint(SHAPE) == pytest.approx(
        min(np.linalg.norm(M[:3, 0]), np.linalg.norm(M[:3, 1]))
    )
    p, *_ = mapping_for("persp")
    # at the nearest box corner a pixel is narrower than at the volume centre
    centre = (np.array(SHAPE) - 1) / 2
    s_centre = p.index_to_pixel(centre[None])[0, 2] / p.depth_scale
    width_centre = s_centre * np.linalg.norm(p.pixel_to_ray[:, 0])
    assert 0 < p.pixel_footprint(SHAPE) < width_centre


def test_resample_is_bilinear_and_aligned():
    h, w, f = 6, 8, 3.0
    cc, rr = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    coarse = np.zeros((h, w, 4), np.float32)
    coarse[..., 0] = 2 * cc + 0.5 * rr  # linear: bilinear interpolation is exact inside
    coarse[..., 3] = 1.0
    z = (10 + cc).astype(np.float32)
    rgba, zz = layers.resample(coarse, z, 24, 18, f, f)
    C, R = np.meshgrid(np.arange(24, dtype=float), np.arange(18, dtype=float))
    x, y = (C + 0.5) / f - 0.5, (R + 0.5) / f - 0.5
    inside = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    assert np.allclose(rgba[..., 0][inside], (2 * x + 0.5 * y)[inside], atol=1e-5)
    assert np.allclose(zz[inside], (10 + x)[inside], atol=1e-5)
    # depth is alpha-weighted: an empty neighbour does not pull it, nothing seen is inf
    coarse[:, :4, 3] = 0.0
    coarse[:, :4, 0] = 0.0
    z2 = np.where(coarse[..., 3] > 0, z, np.inf).astype(np.float32)
    rgba, zz = layers.resample(coarse, z2, 24, 18, f, f)
    assert np.isinf(zz[:, :9]).all()
    seen = rgba[..., 3] > 0
    assert np.all(zz[seen] >= 14 - 1e-5)


# ------------------------------------------------------------------- layers and paths


def _layer(value: float, alpha: float, z: float, shape=(2, 3)) -> layers.Layer:
    rgba = np.zeros((*shape, 4), np.float32)
    rgba[..., :3] = value * alpha
    rgba[..., 3] = alpha
    zz = np.full(shape, z if alpha > 0 else np.inf, np.float32)
    return layers.Layer("x", rgba, zz, 0.0)


def test_composite_orders_layers_by_depth():
    near, far = _layer(1.0, 0.5, 10.0), _layer(0.2, 1.0, 30.0)
    for order in ([near, far], [far, near]):
        rgba, z = layers.composite(order)
        assert np.allclose(rgba[..., 0], 0.5 + 0.5 * 0.2)
        assert np.allclose(rgba[..., 3], 1.0)
        # opacity-weighted depth: weights 0.5 (near) and 0.5 (far)
        assert np.allclose(z, (0.5 * 10 + 0.5 * 30) / 1.0)
    empty = _layer(0.0, 0.0, 0.0)
    rgba, z = layers.composite([empty, far])
    assert np.allclose(rgba, far.rgba) and np.allclose(z, 30.0)
    rgba, z = layers.composite([empty, empty])
    assert np.all(rgba == 0) and np.isinf(z).all()
    assert np.all(layers.exr_depth(z) == layers.EMPTY_Z)


def test_composite_per_pixel_order():
    a = _layer(1.0, 1.0, 10.0)
    b = _layer(0.0, 1.0, 20.0)
    a.z[0, 0] = 50.0  # behind b at this pixel only
    rgba, _ = layers.composite([a, b])
    assert rgba[0, 0, 0] == pytest.approx(0.0) and rgba[1, 1, 0] == pytest.approx(1.0)


@pytest.fixture(scope="module")
def small_cv():
    from core import codec, volume

    idx = np.indices(SHAPE, dtype=np.float32)
    r2 = sum((idx[a] - c) ** 2 for a, c in enumerate((12, 14, 16)))
    data = (100 * np.exp(-r2 / 30.0)).astype(np.float32)
    return codec.encode(volume.as_volume(data, spacing=SPACING), codec.EncodeSettings(block=4))


def test_render_volume_depth_and_attributes(small_cv):
    from core.render import transfer

    m, *_ = mapping_for("ortho", 48, 36)
    exp = layers.VolumeJob("v", small_cv, m, transfer.TransferFunction("exponential", 2.0))
    lay = layers.render_volume(exp)
    seen = lay.rgba[..., 3] > 0.5
    assert seen.any() and np.isinf(lay.z[lay.rgba[..., 3] == 0]).all()
    # depth within the ball (an ellipsoid in world space, ~8 voxels of up to 2.4 world
    # units in radius: rays off its axis meet its middle off the centre's depth), and the
    # opaque ball's front is seen: in front of the centre on average
    z_centre = m.index_to_pixel(np.array([[12.0, 14.0, 16.0]]))[0, 2]
    assert np.all(np.abs(lay.z[seen] - z_centre) < 20.0)
    assert np.median(lay.z[seen]) < z_centre
    xray = layers.VolumeJob("v", small_cv, m, transfer.TransferFunction("xray", 0.01))
    lx = layers.render_volume(xray)
    # X-ray has no depth: the volume's centre stands in
    assert np.allclose(lx.z[lx.rgba[..., 3] > 0], xray.centre_z)
    attrs = layers.exr_attributes([exp], [lay], 1.5, frame=7)
    assert attrs["cvr.camera"] == "ORTHO" and attrs["cvr.frame"] == 7
    assert np.array_equal(attrs["cvr.pixel_to_index"], m.pixel_to_index)
    assert json.loads(attrs["cvr.volumes"])[0]["shape"] == list(SHAPE)
    assert json.loads(attrs["cvr.render_size"]) == list(lay.size)
    rgba, z, got = layers.render_all([exp, xray])
    assert rgba.shape == (36, 48, 4) and len(got) == 2


def test_magnified_views_resample_only_high_and_ray_casting(small_cv):
    """Pixels narrower than a voxel: ray casting and ``HIGH`` render a coarser view of
    one-voxel pixels (then resample); ``FAST`` and ``BALANCED`` Fourier renders stay at full
    size (the core floors their base plane itself); ``min_footprint=None`` never resamples."""
    from core.render import transfer

    m, *_ = mapping_for("ortho", 480, 360)
    assert m.pixel_footprint(SHAPE) < 1.0
    tf = transfer.TransferFunction("exponential", 1.0)

    def size(**kw):
        rm = layers.VolumeJob("v", small_cv, m, tf, **kw).render_mapping()
        return rm.width, rm.height

    assert size(quality="BALANCED") == size(quality="FAST") == (480, 360)
    assert size(quality="BALANCED", min_footprint=None) == (480, 360)
    for kw in ({"quality": "HIGH"}, {"method": "RAYCAST"}):
        w, h = size(**kw)
        assert w < 480 and h < 360, kw
    assert size(quality="HIGH", min_footprint=None) == (480, 360)


def test_a_pinhole_eye_inside_the_volume_is_still_resampled(small_cv):
    """Inside the volume the core splits the view (core.render.perspective_split), its near box ray
    cast at the pixels' resolution: the add-on keeps resampling that magnified view."""
    from core.render import transfer

    centre = index_to_world(np.array([[12.0, 14.0, 16.0]]))[0]
    cam = look_at(tuple(centre), tuple(centre + np.array([1.0, 0.2, 0.1])))
    corners = frame("PERSP", 0.4, 0.3, (0.0, 0.0), 1.0)
    m = camera_map.build_mapping(cam, corners, "PERSP", 480, 360, OBJ, SHAPE, SPACING)
    assert m.pixel_footprint(SHAPE) < 1.0
    job = layers.VolumeJob("v", small_cv, m, transfer.TransferFunction("exponential", 1.0))
    assert not job.core_handles_magnification()
    rm = job.render_mapping()
    assert rm.width < 480 and rm.height < 360
    outside, *_ = mapping_for("persp", 480, 360)  # the eye outside: the layer path
    assert layers.VolumeJob("v", small_cv, outside, job.tf).core_handles_magnification()


def test_a_pinhole_eye_right_next_to_the_volume_is_resampled_like_one_inside(small_cv):
    """An eye just outside a face: the volume's far face is many times as far as its near
    face, so the core splits the view (perspective_split.SPLIT_DEPTH_RATIO) and the add-on
    resamples it, as for an eye inside; the same camera backed off takes the layer path."""
    from core.render import perspective_shear_warp, perspective_split, transfer

    tf = transfer.TransferFunction("exponential", 1.0)
    corners = frame("PERSP", 0.4, 0.3, (0.0, 0.0), 1.0)
    target = index_to_world(np.array([[12.0, 14.0, 16.0]]))[0]
    ratios = []
    for gap, full_size in ((1.5, False), (400.0, True)):
        eye = index_to_world(np.array([[-gap, 14.0, 16.0]]))[0]
        cam = look_at(tuple(eye), tuple(target))
        m = camera_map.build_mapping(cam, corners, "PERSP", 480, 360, OBJ, SHAPE, SPACING)
        ratio = perspective_shear_warp.depth_ratio(m.core_view(), small_cv.shape)
        ratios.append(ratio)
        job = layers.VolumeJob("v", small_cv, m, tf)
        assert job.core_handles_magnification() is full_size, (gap, ratio)
    assert ratios[0] > perspective_split.SPLIT_DEPTH_RATIO >= ratios[1]


def test_render_all_cancel_and_empty(small_cv):
    from core.errors import CvrCancelled, CvrInputError
    from core.render import transfer

    m, *_ = mapping_for("ortho", 16, 12)
    job = layers.VolumeJob("v", small_cv, m, transfer.TransferFunction("exponential", 1.0))
    with pytest.raises(CvrCancelled):
        layers.render_all([job], cancel=lambda: True)
    with pytest.raises(CvrInputError):
        layers.render_all([])
    with pytest.raises(CvrSettingsError):
        layers.VolumeJob("v", small_cv, m, job.tf, method="MAGIC")
    # perspective ray casting is the ground truth of the perspective Fourier layer
    p, *_ = mapping_for("persp", 16, 12)
    ray = layers.render_volume(layers.VolumeJob("v", small_cv, p, job.tf, method="RAYCAST"))
    fou = layers.render_volume(layers.VolumeJob("v", small_cv, p, job.tf, method="FOURIER"))
    assert np.isfinite(ray.rgba).all() and ray.rgba[..., 3].max() > 0.05
    assert np.abs(ray.rgba - fou.rgba).max() < 0.25 * ray.rgba.max()


def test_output_paths(tmp_path):
    blend = str(tmp_path / "scenes" / "shot.blend")
    assert outputs.resolve_path("//cvr_render.exr", blend) == tmp_path / "scenes" / "cvr_render.exr"
    assert outputs.resolve_path("", "", str(tmp_path)) == tmp_path / "cvr_render.exr"
    assert outputs.resolve_path("//a/b.exr", "", str(tmp_path)) == tmp_path / "a" / "b.exr"
    p = tmp_path / "f_####.exr"
    assert outputs.frame_path(p, 7).name == "f_0007.exr"
    assert outputs.frame_path(tmp_path / "f.exr", 7).name == "f.exr"
    assert outputs.png_path_for(tmp_path / "x.exr") == tmp_path / "x.png"


# ---------------------------------------------------------------- preview grid (DC)


def test_dc_grid_is_the_mean_of_each_decoded_subcube():
    from core import codec, volume
    from cvr_addon import preview_grid

    rng = np.random.default_rng(3)
    data = rng.uniform(0, 100, size=(13, 10, 18)).astype(np.float32)
    data[:4] = 0  # some empty subcubes
    cv = codec.encode(volume.as_volume(data), codec.EncodeSettings(block=4, psnr=40))
    grid = preview_grid.dc_grid(cv)
    assert grid.shape == tuple(cv.grid)
    dec = codec.decode(cv) - cv.value_min
    pad = np.zeros(tuple(4 * g for g in cv.grid), np.float32)
    pad[: dec.shape[0], : dec.shape[1], : dec.shape[2]] = dec
    g0, g1, g2 = cv.grid
    means = np.clip(pad.reshape(g0, 4, g1, 4, g2, 4).mean(axis=(1, 3, 5)) / cv.value_range, 0, 1)
    # Whole subcubes: exactly the mean of the decoded voxels.  Subcubes cut by the volume's
    # edge: the stored cube also holds the (zero-padded, then quantized) voxels beyond it.
    full = tuple(slice(0, s // 4) for s in data.shape)
    assert np.allclose(grid[full], means[full], atol=1e-5)
    assert np.abs(grid - means).max() < 0.01
    assert np.all(grid[0] == 0)


@pytest.mark.parametrize("overlap", [0, 1])
@pytest.mark.parametrize("cells", [2, 4])
def test_mean_grid_is_the_box_mean_of_the_decoded_volume(cells, overlap):
    """Finer proxies: box means of (n / cells)^3 decoded voxels, from the coefficients."""
    from core import codec, volume
    from cvr_addon import preview_grid

    rng = np.random.default_rng(4)
    data = rng.uniform(0, 100, size=(13, 10, 18)).astype(np.float32)
    data[:4] = 0
    settings = codec.EncodeSettings(
        block=4, psnr=40, overlap=overlap, transform="dht" if overlap else None
    )
    cv = codec.encode(volume.as_volume(data), settings)
    grid = preview_grid.mean_grid(cv, cells)
    assert grid.shape == tuple(cells * g for g in cv.grid) and grid.dtype == np.float32
    side = 4 // cells
    assert preview_grid.cell_voxels(4, grid.shape, cv.shape) == side
    dec = codec.decode(cv) - cv.value_min
    pad = np.zeros(tuple(4 * g for g in cv.grid), np.float32)
    pad[: dec.shape[0], : dec.shape[1], : dec.shape[2]] = dec
    G = grid.shape
    ref = pad.reshape(G[0], side, G[1], side, G[2], side).mean(axis=(1, 3, 5))
    ref = np.clip(ref / cv.value_range, 0, 1)
    assert np.abs(grid - ref).max() < 1e-4
    empty = cv.empty.reshape(tuple(cv.grid))
    for axis in range(3):
        empty = np.repeat(empty, cells, axis=axis)
    assert (empty.any() or overlap) and np.all(grid[empty] == 0)  # empty ones stay empty
    np.testing.assert_allclose(
        preview_grid.mean_grid(cv, 1), preview_grid.dc_grid(cv), atol=0, rtol=0
    )


def test_cells_per_block_stays_within_the_cell_budget():
    from cvr_addon import preview_grid

    assert preview_grid.cells_per_block((32, 32, 32), 8) == 2  # 256^3: 64^3 cells
    assert preview_grid.cells_per_block((12, 8, 8), 8) == 4  # the CT head quarter
    assert preview_grid.cells_per_block((64, 64, 64), 8) == 1  # 512^3: one per subcube
    assert preview_grid.cells_per_block((2, 2, 2), 4) == 4  # never finer than a voxel
    assert preview_grid.cells_per_block((3, 3, 3), 6, limit=10**6) == 2  # powers of two
    for grid, n in [((32, 32, 32), 8), ((12, 8, 8), 8), ((5, 7, 9), 16)]:
        c = preview_grid.cells_per_block(grid, n)
        assert np.prod(grid) * c**3 <= preview_grid.PROXY_CELLS and n % c == 0


def test_preview_transform_centres_cells_on_their_subcubes():
    from cvr_addon import preview_grid

    shape, spacing, n = (13, 10, 18), (2.0, 1.0, 0.5), 4
    centres = preview_grid.cell_centres_local((4, 3, 5), shape, spacing, n)
    # cell (a0, a1, a2) spans voxels a*n .. a*n+n-1: its centre voxel is a*n + (n-1)/2
    for a in [(0, 0, 0), (3, 2, 4), (1, 2, 3)]:
        idx = [ai * n + (n - 1) / 2 for ai in a]
        assert centres[a] == pytest.approx(geometry.voxel_center_local(idx, shape, spacing))
    m = preview_grid.preview_transform(shape, spacing, n)
    assert m @ [2, 1, 3, 1] == pytest.approx(
        [*centres[3, 1, 2], 1.0]
    )  # vdb (x, y, z) = (a2, a1, a0)
    assert preview_grid.vdb_array(np.zeros((4, 3, 5))).shape == (5, 3, 4)


# ------------------------------------------------------------------ inside Blender


@pytest.fixture(scope="module")
def blender_run(tmp_path_factory):
    reason = blender_unavailable_reason()
    if reason:
        pytest.skip(reason)
    from cvr_addon import build as addon_build

    try:
        addon_build.find_blender_ext()
    except addon_build.BuildError as e:
        pytest.skip(str(e))
    zip_path = addon_build.build(tmp_path_factory.mktemp("dist"))
    return run_checks(list(blender_runner.RENDER_ORDER), zip_path)


@pytest.mark.blender
def test_blender_render_runner_exit_status(blender_run):
    assert_run_complete(blender_run, blender_runner.RENDER_ORDER)
    assert blender_run.seconds < 90, f"the Blender render checks took {blender_run.seconds:.0f} s"


@pytest.mark.blender
@pytest.mark.parametrize("name", blender_runner.RENDER_ORDER)
def test_in_blender(blender_run, name):
    check_result(blender_run, name)
