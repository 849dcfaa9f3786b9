"""Pinhole views with the eye inside the volume: a near box ray cast, the rest in layers.

Perspective shear-warp (:mod:`core.render.perspective_shear_warp`) needs every ray to cross the
planes ``i_a = const`` of its layer axis in one order, which no axis gives when the eye is
inside the volume along all three; and a voxel plane close to the eye is magnified without
bound, so one base plane cannot serve the planes near the eye and far from it.  This module
splits the view instead:

1. **Near box.**  ``N`` is a box around the eye whose faces are the nearest depth-slab
   boundaries at least ``radius`` voxels away (:func:`near_box`; a face with fewer than
   :data:`ABSORB_PLANES` voxel planes beyond it moves out to the volume's support).  Only
   the subcubes that meet it are decoded (:func:`core.codec.decode_box`), and it is ray
   cast from the eye to where each ray leaves it (:func:`core.render.raycast.march` with
   ``s_max``): the ground truth's own sampler, where one voxel covers many pixels.  Rays
   that go on into a zone are cast half a voxel further, to the first voxel plane beyond
   the face, and the zone counts that plane at half weight: the trapezoid rule of the
   trilinear interpolant between the two, so the seam adds nothing and loses nothing (when
   the box lies outside the voxels nothing is ray cast, and the plane counts whole).
2. **Exit faces.**  Every ray leaves ``N`` through one face, ``(axis a, side)``.  From there
   it moves only further along that side of ``a``, so the rest of it lies in the half-space
   beyond the face's plane, and the eye lies outside that half-space: perspective
   shear-warp with layers along ``a``, restricted to those planes (``z_range``) and to the
   pixels that leave through the face (``pixel_mask``), renders it.  A face on the volume's
   support has nothing beyond it.
3. **Depth zones.**  Each half-space is cut into zones whose far plane is at most
   :data:`ZONE_RATIO` times as far from the eye as their near one (ends on subcube
   boundaries where that keeps a plane, so no layer of subcubes is projected twice), each
   zone on its own base plane: the voxel planes of a zone are scaled by at most that ratio,
   so its windows stay small (the base spacing is at least :data:`ZONE_MIN_SPACING` voxels of
   the zone's far plane, whatever the quality).
4. **Composite** front to back per pixel (Eqs. 29-30 on the pieces' premultiplied colour
   and opacity): the near box, then the zones in order; X-ray sums them.  Pixels already
   opaque (above ``1 - eps``) are not served by the zones behind.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from .. import codec
from ..errors import CvrSettingsError
from . import composite, raycast
from .layers import LayerSettings
from .perspective import PerspectiveView
from .perspective_shear_warp import check_kernel, render_perspective
from .transfer import TransferFunction

__all__ = [
    "ABSORB_PLANES",
    "SPLIT_DEPTH_RATIO",
    "ZONE_RATIO",
    "ZONE_MIN_SPACING",
    "near_box",
    "render_split",
]

#: :func:`core.render.pipeline.render` splits a pinhole view whose volume's far face is more than
#: this many times as far from the eye as its near face (``perspective_shear_warp.depth_ratio``; an
#: eye inside the volume: always).  CT 128x256x256 at 512^2, eyes 3 / 15 / 60 / 240 voxels in front
#: of it (far / near 103 / 18.7 / 5.3 / 2.1; `bench_render --part inside`): the split 1.07 / 0.85 /
#: 1.16 / 1.20 s at MSE 0.52 / 0.42 / 0.25 / 0.020, one base plane 17.6 / 4.61 / 2.31 / 0.95 s at
#: 17.0 / 0.52 / 0.14 / 0.019.
SPLIT_DEPTH_RATIO = 3.0

#: A near-box face with fewer voxel planes than this beyond it moves out to the volume's
#: support (those planes are ray cast with the box instead of a zone render of their own).
ABSORB_PLANES = 4

#: The far plane of a depth zone is at most this many times as far from the eye as its near
#: plane.
ZONE_RATIO = 2.0

#: Smallest base spacing of a zone, in voxels of its far plane (so a plane at its near end is
#: sampled at about ``ZONE_RATIO / ZONE_MIN_SPACING`` base pixels per voxel at most; a last
#: zone that took a thin tail a little more).
ZONE_MIN_SPACING = 0.5


#: Counts and timings of the zones' layer renders, summed into the caller's stats.
_SUMMED_STATS = ("projected", "terminated", "offscreen", "t_decode", "t_project", "t_composite")


def near_box(
    eye: np.ndarray, shape: tuple[int, int, int], radius: float, n: int = 1, slabs: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Faces ``(lo, hi)`` (3,) of the near box around ``eye`` (index space): the nearest
    depth-slab boundaries at least ``radius`` voxels from the eye (planes ``k n + e - 1/2``
    for the slab edges ``e`` of ``slabs`` slabs per subcube of size ``n``, as
    :mod:`core.render.perspective_shear_warp` cuts them, so no slab is cut by a face: a sliver of
    slab would be averaged over a whole voxel, ``composite.LENS_FLOOR``), except that a face
    with fewer than :data:`ABSORB_PLANES` voxel planes beyond it moves out to the volume's
    support ``-1`` / ``N`` (nothing beyond it).  For an eye outside the volume the box may
    lie partly or wholly outside the voxels."""
    e = np.asarray(eye, np.float64)
    N = np.asarray(shape, np.float64)
    edges = np.unique(np.linspace(0, n, slabs + 1).round())  # includes 0 and n
    up = e + radius + 0.5  # the first plane beyond hi is at least this
    down = e - radius + 0.5  # the first plane before lo is at most this - 1
    cand_hi = (np.floor(up / n)[:, None] + np.array([0, 1])[None, :]).repeat(len(edges), 1)
    cand_hi = cand_hi * n + np.tile(edges, 2)[None, :]
    hi = np.where(cand_hi >= up[:, None], cand_hi, np.inf).min(axis=1) - 0.5
    cand_lo = (np.floor(down / n)[:, None] + np.array([-1, 0])[None, :]).repeat(len(edges), 1)
    cand_lo = cand_lo * n + np.tile(edges, 2)[None, :]
    lo = np.where(cand_lo <= down[:, None], cand_lo, -np.inf).max(axis=1) - 0.5
    lo = np.where(lo + 0.5 < ABSORB_PLANES, np.minimum(lo, -1.0), lo)  # planes 0 .. lo - 1/2
    hi = np.where(N - 0.5 - hi < ABSORB_PLANES, np.maximum(hi, N), hi)
    return lo, hi


def _zones(
    e_a: float, face: float, end: float, ratio: float, n: int = 1
) -> list[tuple[float, float]]:
    """Half-integer plane ranges ``(near, far)`` from ``face`` to ``end`` along one axis,
    each far plane at most ``ratio`` times as far from the eye ``e_a`` as its near plane
    (rounded towards the eye, at least one voxel plane per zone) and moved back to a
    subcube boundary (``k n - 1/2``) where that keeps a plane; a last zone thinner than
    ``n`` planes joins the one before."""
    sign = 1.0 if end > face else -1.0
    out, z = [], face
    while (end - z) * sign > 0:
        z_far = e_a + sign * abs(z - e_a) * ratio
        z_far = np.floor(z_far - 0.5) + 0.5 if sign > 0 else np.ceil(z_far + 0.5) - 0.5
        snap = (np.floor if sign > 0 else np.ceil)((z_far + 0.5) / n) * n - 0.5
        if (snap - z) * sign >= 1:
            z_far = snap
        if (z_far - z) * sign < 1:
            z_far = z + sign  # at least one voxel plane
        if (z_far - end) * sign > 0:
            z_far = end
        out.append((float(z), float(z_far)))
        z = z_far
    if len(out) > 1 and abs(out[-1][1] - out[-1][0]) < n:
        out[-2:] = [(out[-2][0], out[-1][1])]
    return out


def render_split(
    cv: codec.CompressedVolume,
    view: PerspectiveView,
    tf: TransferFunction,
    settings: LayerSettings,
    *,
    radius: float,
    progress: Callable[[float, str], None] | None = None,
    cancel: Callable[[], bool] | None = None,
    stats: dict | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render a pinhole view of any eye position by the split of the module docstring.

    Returns ``(rgb (H, W, C), alpha (H, W), depth (H, W))`` like
    :func:`core.render.perspective_shear_warp.render_perspective` (premultiplied colour, ``k``
    applied for X-ray; depth the distance from the eye, ``inf`` where nothing is seen).
    ``radius`` is the near box's half-width in voxels; ``settings`` are those of the layer
    renders of the zones (their base spacing at least :data:`ZONE_MIN_SPACING`), whose
    ``slabs``, ``eps`` and ``early_termination`` the near box also follows.
    """
    check_kernel(settings.kernel)
    if not radius >= 1.0:
        raise CvrSettingsError(f"the near box's radius must be at least 1 voxel, got {radius}")
    if stats is None:
        stats = {}
    xray = tf.kind == "xray"
    eps = settings.eps
    e = np.asarray(view.eye, np.float64)
    shape = tuple(int(s) for s in cv.shape)
    last = np.asarray(shape, np.float64) - 0.5  # the last voxel plane's far side
    lo, hi = near_box(e, shape, radius, cv.settings.block, 1 if xray else int(settings.slabs))
    t0 = time.perf_counter()
    d = view.ray_directions()  # (H, W, 3), not normalised
    faces, t_stop, meets = _exit_faces(e, d, lo, hi, last, cv.settings.block)
    rgb, alpha, dnum, dw, near_voxels = _render_near_box(
        cv, view, tf, e, d, (lo, hi), t_stop, radius, eps, meets
    )
    stats["t_near"] = stats.get("t_near", 0.0) + time.perf_counter() - t0
    stats["near_voxels"] = near_voxels
    # 3. the zones beyond each face
    total = max(1, sum(len(z) for _, _, z, _ in faces))
    done = 0
    zone_spacing = max(settings.min_spacing, ZONE_MIN_SPACING)
    zone_settings = replace(
        settings, min_spacing=zone_spacing, max_spacing=max(settings.max_spacing, zone_spacing)
    )
    zones_run = 0
    for a, mask, zones, seam in faces:
        for zi, z_range in enumerate(zones):
            opaque_skip = not xray and settings.early_termination
            served = mask & (alpha < 1.0 - eps) if opaque_skip else mask
            done += 1
            if not served.any():
                continue
            sub_stats = dict.fromkeys(_SUMMED_STATS, 0)
            z_rgb, z_a, z_d = render_perspective(
                cv, view, tf, zone_settings, cancel=cancel, stats=sub_stats, axis=a,
                z_range=z_range, pixel_mask=served, first_plane_half=seam and zi == 0,
            )  # fmt: skip
            zones_run += 1
            for k in _SUMMED_STATS:
                stats[k] = stats.get(k, 0) + sub_stats[k]
            _add_zone(rgb, alpha, dnum, dw, z_rgb, z_a, z_d, xray)
            if progress is not None:
                progress(done / total, "rendering zones")
    stats.update(
        compositing="split", near_radius=float(radius), zones=zones_run,
        kernel="tent" if xray else settings.kernel,
    )  # fmt: skip
    return rgb, alpha, composite.mean_depth(dnum, dw).astype(np.float32)


def _exit_faces(
    e: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray, last: np.ndarray, n: int
) -> tuple[list, np.ndarray, bool]:
    """Item 2 of the module docstring: per face with voxel planes beyond it ``(axis, pixel
    mask (H, W), zones, seam)``; each ray's stop ``t_stop`` (H, W, ray units) for the near
    box; whether the box ``[lo, hi]`` overlaps the voxels.  ``d`` (H, W, 3): ray directions."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t_face = np.where(d > 0, (hi - e) / d, np.where(d < 0, (lo - e) / d, np.inf))
    exit_axis = np.argmin(t_face, axis=-1)
    t_exit = np.take_along_axis(t_face, exit_axis[..., None], axis=-1)[..., 0]
    # 2. the faces with voxel planes beyond them, the pixels that leave through each, and
    # where their near segment stops: at the first plane beyond the face (item 1)
    t_stop = np.maximum(t_exit, 0.0)
    meets = bool(np.all(hi > -0.5) and np.all(lo < last))  # the box overlaps the voxels
    faces = []
    for a in range(3):
        for side, face, end in ((1, hi[a], last[a]), (-1, lo[a], -0.5)):
            start = max(face, -0.5) if side > 0 else min(face, last[a])  # in the volume
            if (end - start) * side <= 0:
                continue  # nothing beyond this face
            mask = (exit_axis == a) & (np.sign(d[..., a]) == side) & np.isfinite(t_exit)
            if not mask.any():
                continue
            # the face lies among the voxels and the box is ray cast: the half-weight plane
            seam = meets and start == face
            if seam:
                with np.errstate(divide="ignore", invalid="ignore"):
                    t_plane = (face + 0.5 * side - e[a]) / d[..., a]
                t_stop = np.where(mask, t_plane, t_stop)
            zones = _zones(e[a], start, end, ZONE_RATIO, n)
            faces.append((a, mask, zones, seam))
    return faces, t_stop, meets


def _render_near_box(
    cv: codec.CompressedVolume,
    view: PerspectiveView,
    tf: TransferFunction,
    e: np.ndarray,
    d: np.ndarray,
    box: tuple[np.ndarray, np.ndarray],
    t_stop: np.ndarray,
    radius: float,
    eps: float,
    meets: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Item 1: decode the near box's voxels and ray cast every pixel to ``t_stop``; returns
    ``rgb (H, W, C)``, ``alpha``, the depth sums ``dnum``, ``dw`` (float32) and the voxel
    count decoded."""
    lo, hi = box
    xray = tf.kind == "xray"
    H, W = view.height, view.width
    C = 1 if tf.is_grey else 3
    shape = tuple(int(s) for s in cv.shape)
    last = np.asarray(shape, np.float64) - 0.5
    # Past a face the rays run on half a voxel, and sideways by up to half a voxel times (box
    # half-width / radius); one more voxel for the interpolant
    pad = 1 + int(np.ceil(0.5 * (radius + cv.settings.block + 1) / radius))
    v_lo = np.floor(np.maximum(lo, -0.5)).astype(np.int64) - pad
    v_hi = np.ceil(np.minimum(hi, last)).astype(np.int64) + pad + 1
    v_lo, v_hi = np.maximum(v_lo, 0), np.minimum(v_hi, shape)
    rgb = np.zeros((H, W, C), np.float32)
    alpha = np.zeros((H, W), np.float32)
    dnum = np.zeros((H, W), np.float32)  # light-weighted depth sums (composite.mean_depth)
    dw = np.zeros((H, W), np.float32)
    near_voxels = 0
    if meets and np.all(v_hi > v_lo):
        dens = codec.decode_box(cv, v_lo, v_hi)
        near_voxels = int(dens.size)
        sub = PerspectiveView(e - v_lo, view.pixel_to_ray, W, H)
        s_max = (t_stop * np.linalg.norm(d, axis=-1)).astype(np.float32)
        if xray:
            rgb[..., 0] = raycast.line_integrals(dens, sub, s_max=s_max) * np.float32(tf.k)
        else:
            rgb, alpha, n_d = raycast.march(dens, sub, tf, 1.0, eps, s_max=s_max, depth=True)
            seen = np.isfinite(n_d)
            dnum[seen] = alpha[seen] * n_d[seen]
            dw[seen] = alpha[seen]
    return rgb, alpha, dnum, dw, near_voxels


def _add_zone(
    rgb: np.ndarray,
    alpha: np.ndarray,
    dnum: np.ndarray,
    dw: np.ndarray,
    z_rgb: np.ndarray,
    z_a: np.ndarray,
    z_d: np.ndarray,
    xray: bool,
) -> None:
    """Composite one zone's image behind the image so far (Eqs. 29-30), in place; X-ray adds."""
    if xray:
        rgb += z_rgb
        return
    wgt = (np.float32(1) - alpha) * z_a  # the light the zone adds, for its depth
    seen = np.isfinite(z_d) & (wgt > 0)
    dnum[seen] += wgt[seen] * z_d[seen]
    dw[seen] += wgt[seen]
    composite.composite_front_to_back(rgb, alpha, z_rgb, z_a)  # Eqs. 29-30
