"""Layer compositing on a base plane, then one 2-D warp (orthographic views).

The renderer's default path for orthographic views.  It keeps the paper's pipeline --
per-subcube Fourier projections (Sec. 3.1, :mod:`core.render.fourier_projection`) turned into
macro-voxels with aggregate colour and opacity (Eqs. 24, 26-28) and composited front to
back (Eqs. 29-30) -- but changes *where* the projections are placed and *which* ray
segments are the macro-voxels, after the shear-warp factorization of viewing
(Lacroute & Levoy 1994):

1. **Base plane.**  Let ``a`` be the index axis most parallel to the view direction
   ``d`` and ``b < c`` the other two.  The base plane is ``i_a = 0``; its pixel
   ``(u, v)`` (centre at ``u = j + 1/2``) is the ray ``p(t) = O + u h e_c + v h e_b + t d``
   with spacing ``h = n / q`` voxels, ``q`` a whole number of base pixels per subcube.
   Every subcube of one *layer* (the subcubes with the same grid index along ``a``) then
   projects at the same sub-pixel phase, shifted by whole multiples of ``q`` pixels, so
   their Fourier projections (one batched slice + inverse FFT) are summed into the layer's
   image by integer overlap-add, without resampling.
2. **Layer macro-voxels.**  A ray's segment through a layer (optionally split into
   ``slabs`` thinner sub-layers along ``a``, exact sub-sums of the same coefficients) is
   one macro-voxel: its projection sum is the sum of the layer's subcube projections
   (Eq. 15 is linear), and its path length ``n`` of Eqs. 26/28 is the exact index-space
   length of the ray inside the layer (the voxels' extent ``[-1/2, N - 1/2]`` along
   ``a``) and the interpolation support ``[-1, N]`` across it: along ``a`` the voxel
   extent makes axis-aligned views equal the per-subcube model, and across it the support
   keeps the rays that graze a CT touching the volume's faces.  Unlike the paper's
   per-subcube macro-voxels, every ray's segments tile it by position along ``a``: no
   sliver segments at subcube corners, and the partition of the ray does not depend on
   which subcube owns which voxel.
3. **Composite** the layers front to back on the base plane (Eqs. 29-30, dense images,
   float32) and **warp** the premultiplied result to the output pixel grid with one
   Keys cubic (or bilinear) resample (an affine map for orthographic views).  The base
   spacing ``h`` is at most the output pixel size (times a quality factor), so the warp
   adds no more blur than the pixel grid itself; pixels larger than voxels make ``h``
   larger and every subcube's slice smaller (level of detail), and once ``h`` is at least
   twice a coarse level's voxels the layers are made of super-blocks (:mod:`core.render.lod`).
   ``max_spacing`` caps ``h`` for opacity: the opacity of a density averaged over a coarse
   pixel is not the average opacity (Eqs. 24-28 are not linear), so an opaque edge seen
   through coarse pixels is composited on a plane of voxel spacing and the warp averages it
   down (``results/scaling``, part ``zoom``).  ``min_spacing`` raises the target (``h`` is
   the largest ``n / q`` at most ``max(factor * pixel, min_spacing)``; with ``min_spacing =
   1``, as the ``fast`` and ``balanced`` presets use for opacity, ``h >= 1`` exactly):
   pixels finer than the voxels then share a base plane at the voxel spacing, the classic
   shear-warp plane, and the warp interpolates between its pixels.

X-ray images need no layers: all subcube projections are summed into one base image.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .. import codec
from ..codec import blocks
from ..errors import CvrSettingsError
from ..workers import Workers
from . import composite, fourier_projection, layers, lod
from .camera import View, is_axis_aligned
from .transfer import TransferFunction

__all__ = [
    "BaseFrame",
    "base_frame",
    "render_layers",
    "resample_base",
    "warp_kernel_is_cubic",
    "BILINEAR_MAGNIFICATION",
    "MAX_BASE_PIXELS",
    "MAX_Q_PER_VOXEL",
]

#: Opacity images magnified more than this (output pixels per base pixel) are warped with
#: bilinear weights (see :func:`warp_kernel_is_cubic`).  On the 256x256x128 CT at 512^2
#: (1.45-1.6 output pixels per base pixel) the warp stays cubic.
BILINEAR_MAGNIFICATION = 2.0
#: Output pixels the warp resamples per block (bounds its temporaries: about 160 bytes each,
#: measured with tracemalloc; the full-size position arrays u, v, tau are made once).
WARP_BLOCK_PIXELS = 1 << 18
#: Fewest output pixels per block when the warp runs on several threads.
WARP_BAND_PIXELS = 1 << 14
#: At most this many warp samples per output pixel and axis when minifying.
MAX_MINIFY = 32
#: Base planes that ``max_spacing`` made finer than the output pixels are kept to about this
#: many pixels (their spacing is raised until they fit; about 40 bytes each while rendering):
#: every benchmark view fits (the 1024^3 phantom at 3.6 voxels per pixel: 2.4M).
CAPPED_BASE_PIXELS = 1 << 22
#: Base-plane images larger than this are refused (they would need ~40 bytes per pixel).
MAX_BASE_PIXELS = 1 << 26
#: Base pixels per voxel are capped at this (finer detail than a quarter voxel only
#: resolves the trilinear interpolant's own smoothness; the warp's interpolation covers it).
MAX_Q_PER_VOXEL = 4


@dataclass(frozen=True)
class BaseFrame:
    """The base plane of one orthographic view.

    Attributes
    ----------
    view : View
        The base-plane image as a view: column step ``h e_c``, row step ``h e_b``, ray
        step ``d`` (the output view's ``M[:3, 2]``, so ``t`` keeps the output's units).
    axis : int
        ``a``, the index axis most parallel to ``d``; ``b, c`` are ``rows_axis, cols_axis``.
    q : int
        Base pixels per subcube side.
    spacing : float
        ``h = n / q``, the base pixel size in voxels.
    warp : ndarray, float64, (3, 3)
        Maps output ``[c + 1/2, r + 1/2, 1]`` to base ``(u, v, tau)``: the output ray
        through that pixel is the base ray through ``(u, v)``, and output ``t`` equals
        base ``t - tau``.
    capped : bool
        ``max_spacing`` made the plane finer than the output pixels: the warp averages it
        down (:func:`resample_base` with ``minify``).
    """

    view: View
    axis: int
    rows_axis: int
    cols_axis: int
    q: int
    spacing: float
    warp: np.ndarray
    capped: bool = False

    @property
    def shape(self) -> tuple[int, int]:
        return self.view.height, self.view.width


def base_frame(
    view: View,
    shape: tuple[int, int, int],
    n: int,
    spacing_factor: float = 1.0,
    margin: int = 4,
    min_spacing: float = 0.0,
    max_spacing: float = np.inf,
) -> BaseFrame | None:
    """Choose the base plane, its spacing and the region the output image needs.

    The spacing ``h = n / q`` is the largest that is at most ``min(max(spacing_factor * s,
    min_spacing), max_spacing)``, ``s`` the output pixel's smallest extent on the base plane
    (in voxels), with at most :data:`MAX_Q_PER_VOXEL` base pixels per voxel.  ``max_spacing``
    keeps opacity renders of pixels coarser than voxels on a plane no coarser than
    ``max_spacing`` voxels (the warp then averages it down, :func:`resample_base`).
    ``min_spacing = 1`` is the classic shear-warp base plane when pixels are finer than
    voxels: every voxel plane is sampled at its own spacing (in the base plane's sheared
    coordinates a plane's projection is band-limited to the voxel grid's band) and the warp
    interpolates up to the pixels.
    The base image covers the volume's interpolation support ``[-1, N]`` and the output
    image's footprint (their intersection, plus ``margin`` pixels).  Returns ``None`` when
    the two do not meet.
    """
    M = view.pixel_to_index
    d = M[:3, 2]
    a = int(np.argmax(np.abs(d)))
    b, c = (x for x in range(3) if x != a)
    axes = (a, b, c)
    q, q_free, capped = _base_q(M, axes, n, spacing_factor, min_spacing, max_spacing)
    lo0, hi0, p00 = _base_footprint(view, shape, axes)
    fit = _fit_base(lo0, hi0, p00, n, q, q_free, margin, capped)
    if fit is None:
        return None
    lo, W, H, q = fit
    h = n / q
    capped = capped and q > q_free
    if W * H > MAX_BASE_PIXELS:
        raise CvrSettingsError(
            f"the base-plane image would be {W}x{H} pixels (limit {MAX_BASE_PIXELS}); "
            "use a coarser output pixel or render in tiles"
        )
    Mb = np.zeros((4, 4))
    Mb[3, 3] = 1.0
    Mb[c, 0] = h
    Mb[b, 1] = h
    Mb[:3, 2] = d
    Mb[c, 3] = lo[0]
    Mb[b, 3] = lo[1]
    bview = View(Mb, W, H)
    inv = np.linalg.inv(Mb[:3, :3])
    # output pixel (x, y) -> point p0 = M @ [x, y, 0, 1] -> base (u, v, tau) = inv (p0 - O)
    A = inv @ np.column_stack([M[:3, 0], M[:3, 1], M[:3, 3] - Mb[:3, 3]])
    return BaseFrame(
        view=bview, axis=a, rows_axis=b, cols_axis=c, q=q, spacing=h, warp=A, capped=capped
    )


def _base_q(
    M: np.ndarray,
    axes: tuple[int, int, int],
    n: int,
    spacing_factor: float,
    min_spacing: float,
    max_spacing: float,
) -> tuple[int, int, bool]:
    """Base pixels per subcube ``q`` (spacing ``h = n / q`` voxels), the ``q_free`` the
    spacing would have without ``max_spacing``, and whether that cap applies."""
    a, b, c = axes
    d = M[:3, 2]
    # Output pixel steps projected along d onto the base plane (voxels, axes b and c).
    J = np.array(
        [[M[c, k] - M[a, k] / d[a] * d[c], M[b, k] - M[a, k] / d[a] * d[b]] for k in (0, 1)]
    ).T  # columns: one output pixel right / down, rows: base c, b
    smin = float(np.linalg.svd(J, compute_uv=False).min())
    h_free = max(spacing_factor * smin, min_spacing)
    capped = h_free > max_spacing
    h_target = max(min(h_free, max_spacing), 1.0 / MAX_Q_PER_VOXEL)
    q = int(np.clip(np.ceil(n / h_target - 1e-9), 1, MAX_Q_PER_VOXEL * n))
    q_free = int(np.clip(np.ceil(n / max(h_free, 1.0 / MAX_Q_PER_VOXEL) - 1e-9), 1, q))
    return q, q_free, capped


def _to_plane(p: np.ndarray, d: np.ndarray, axes: tuple[int, int, int]) -> np.ndarray:
    """Index points (..., 3) -> ``(c, b)`` (..., 2): their projection along ``d`` on ``i_a = 0``."""
    a, b, c = axes
    p = np.asarray(p, np.float64)
    s = p[..., a] / d[a]
    return np.stack([p[..., c] - s * d[c], p[..., b] - s * d[b]], axis=-1)


def _base_footprint(
    view: View, shape: tuple[int, int, int], axes: tuple[int, int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """On the base plane ``(c, b)`` (voxels): the low and high corners of the intersection of
    the support ``[-1, N]`` with the output image, and the first output pixel centre."""
    M = view.pixel_to_index
    d = M[:3, 2]
    lo_v = np.full(3, -1.0)
    hi_v = np.asarray(shape, np.float64)
    corners = np.array(np.meshgrid(*zip(lo_v, hi_v, strict=True), indexing="ij")).reshape(3, -1).T
    vol = _to_plane(corners, d, axes)
    img_c = np.array([[0, 0], [view.width, 0], [0, view.height], [view.width, view.height]], float)
    out_pts = img_c[:, 0, None] * M[:3, 0] + img_c[:, 1, None] * M[:3, 1] + M[:3, 3]
    out = _to_plane(out_pts, d, axes)
    lo0 = np.maximum(vol.min(axis=0), out.min(axis=0))
    hi0 = np.minimum(vol.max(axis=0), out.max(axis=0))
    p00 = _to_plane(0.5 * M[:3, 0] + 0.5 * M[:3, 1] + M[:3, 3], d, axes)
    return lo0, hi0, p00


def _fit_base(
    lo0: np.ndarray,
    hi0: np.ndarray,
    p00: np.ndarray,
    n: int,
    q: int,
    q_free: int,
    margin: int,
    capped: bool,
) -> tuple[np.ndarray, int, int, int] | None:
    """The base image's first corner ``lo`` (c, b; voxels), its width, height and the final
    ``q``; None when the footprint is empty."""
    while True:
        h = n / q
        lo, hi = lo0 - margin * h, hi0 + margin * h
        if np.any(hi <= lo):
            return None
        # Put the first output pixel centre on a base pixel centre: with h equal to the output
        # pixel (axis-aligned views) the warp then samples the base image without interpolation.
        lo = p00 - h * (np.ceil((p00 - lo) / h - 0.5) + 0.5)
        W, H = (int(np.ceil((hi[i] - lo[i]) / h)) for i in range(2))
        # A plane the cap made finer than the pixels stays within CAPPED_BASE_PIXELS: a large
        # volume far away is averaged on a coarser plane rather than one of its voxels.
        if not capped or W * H <= CAPPED_BASE_PIXELS or q <= q_free:
            return lo, W, H, q
        q -= 1


def _support_t(frame: BaseFrame, shape) -> tuple[np.ndarray, np.ndarray]:
    """Per base pixel, the ``t`` interval where its ray is inside the support ``[-1, N]``
    along b and c (module docstring, item 2)."""
    M = frame.view.pixel_to_index
    d = M[:3, 2]
    H, W = frame.shape
    lo_t = np.full((H, W), -np.inf)
    hi_t = np.full((H, W), np.inf)
    for ax, k, size in ((frame.cols_axis, 0, W), (frame.rows_axis, 1, H)):
        p = M[ax, 3] + (np.arange(size) + 0.5) * M[ax, k]  # coordinate at t = 0
        lo_b, hi_b = -1.0, float(shape[ax])
        if d[ax] == 0:
            inside = (p > lo_b) & (p < hi_b)
            t1 = np.where(inside, -np.inf, np.inf)
            t2 = np.where(inside, np.inf, -np.inf)
        else:
            t1 = (lo_b - p) / d[ax]
            t2 = (hi_b - p) / d[ax]
            t1, t2 = np.minimum(t1, t2), np.maximum(t1, t2)
        sl = (None, slice(None)) if k == 0 else (slice(None), None)
        np.maximum(lo_t, t1[sl], out=lo_t)
        np.minimum(hi_t, t2[sl], out=hi_t)
    return lo_t.astype(np.float32), hi_t.astype(np.float32)


#: How far (voxels) past a subcube's projected voxel centres its window reaches, before
#: the one pixel more that holds the band-limited image's ringing: the ``bilinear``
#: kernel's projection has compact support one voxel past them, the ``tent``'s up to two
#: (the plane's bilinear spread and its smear along the shear); 1.5 voxels are enough
#: there.  Opacity with ``bilinear`` takes the tight window, smaller and no less accurate;
#: X-ray keeps 1.5 voxels, its sums being exact (docs/rendering.md, "Window").
WINDOW_REACH = {"bilinear": 1.0, "tent": 1.5, "band": 1.5, "xray": 1.5}


def _reach(kernel: str, xray: bool) -> float:
    """Window reach (voxels) of :data:`WINDOW_REACH` for a kernel and transfer function."""
    return WINDOW_REACH.get("xray" if xray else kernel, 1.5)


def render_layers(
    cv: codec.CompressedVolume,
    view: View,
    tf: TransferFunction,
    settings: layers.LayerSettings,
    *,
    progress: Callable[[float, str], None] | None = None,
    cancel: Callable[[], bool] | None = None,
    stats: dict | None = None,
    part: tuple[int, int] | None = None,
    partial: layers.Accumulators | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | layers.Accumulators | None:
    """Render an orthographic view by layer compositing on the base plane (module docstring).

    The slices take the voxel band on axis-aligned views and ``settings.kernel`` on the
    others (:mod:`core.render.fourier_projection`).

    ``settings.lod_ratio > 0`` renders coarse super-blocks (:mod:`core.render.lod`) of the
    largest level ``s <= settings.max_level`` with ``s * lod_ratio`` at most the base spacing
    (voxels); 0: never.  ``stats["level"]`` is that level; ``stats["spacing"]`` stays in fine
    voxels, while ``q`` and ``window`` count base pixels per super-block and per window.

    Returns ``(rgb, alpha, depth)`` on the output grid: premultiplied colour (H, W, C) with
    C = 1 for grey transfer functions, opacity (H, W), depth (H, W; ray parameter ``t`` of
    the output view, ``inf`` where nothing is seen).  ``rgb`` is ``k`` times the line
    integral for X-ray.  ``stats``, when given, is updated in place: the counters and
    timings of :func:`core.render.pipeline.render` (``offscreen``, ``terminated``, ``projected``,
    ``t_decode``, ``t_project``, ``t_composite``; a ``defaultdict(float)`` will do) plus the
    base plane's size, spacing and ``q``.

    ``part = (k, K)`` composites only part ``k`` of ``K`` of the layers
    (:func:`core.render.layers.layer_part`) and returns its base-plane accumulators (None
    when the image misses the volume) instead of an image; ``partial`` warps accumulators
    so made (joined by :func:`core.render.layers.over`) instead of compositing.
    """
    s = settings
    n = cv.settings.block
    Hout, Wout = view.height, view.width
    C = 1 if tf.is_grey else 3
    if stats is None:
        stats = defaultdict(float)
    stats["compositing"] = "layers"
    xray = tf.kind == "xray"
    slabs = 1 if xray else min(s.slabs, n)
    spacing = _Spacing(s.spacing_factor, max(2, s.margin) + 1, s.min_spacing, s.max_spacing)
    source, view, frame, level = _level_and_frame(cv, view, spacing, s.lod_ratio, s.max_level)
    stats["level"] = level
    if level > 1 and not xray:
        slabs = lod.coarse_slabs(slabs, n, level)
    if frame is None:
        if part is not None:
            return None
        z = np.zeros((Hout, Wout), np.float32)
        stats.update(window=[0, 0], base=[0, 0], spacing=None, q=None, plans=0)
        return np.zeros((Hout, Wout, C), np.float32), z, np.full_like(z, np.inf)
    plan, kernel, margin = _layer_plan(
        frame, view, n, source.overlap, s.margin, slabs, s.kernel, s.oversample, xray
    )
    Hb, Wb = frame.shape
    S_r, S_c = plan.size
    stats.update(
        window=[S_r, S_c], base=[Hb, Wb], spacing=frame.spacing * level, q=frame.q, plans=1,
        scheme="exact", kernel=kernel, margin=margin,
    )  # fmt: skip
    ids, own, st = _placed_subcubes(source, frame, plan, s.skip_empty, s.skip_offscreen, stats)
    setup = _base_setup(frame, plan, source, ids, own, st, xray, level)
    acc = layers.composite_part(source, tf, setup, s, stats, progress, cancel, part, partial)
    if part is not None:
        return acc
    acc_rgb, acc_a, dnum, dw = acc
    t2 = time.perf_counter()
    rgb, alpha, depth = _warp(frame, view, acc_rgb, acc_a, dnum, dw, xray, threads=s.threads)
    stats["t_composite"] += time.perf_counter() - t2
    if xray:
        rgb *= np.float32(tf.k)
    return rgb, alpha, depth


def _layer_plan(
    frame: BaseFrame,
    view: View,
    n: int,
    ov: int,
    margin: int,
    slabs: int,
    oblique_kernel: str,
    oversample: int,
    xray: bool,
) -> tuple[fourier_projection.ProjectionPlan, str, int]:
    """The projection plan on the base plane, the kernel it uses (the voxel band on
    axis-aligned views, ``oblique_kernel`` on the others) and its window margin (base
    pixels)."""
    if oblique_kernel not in fourier_projection.KERNELS:
        raise CvrSettingsError(
            f"kernel must be one of {fourier_projection.KERNELS}, got {oblique_kernel!r}"
        )
    kernel = "band" if is_axis_aligned(view) else oblique_kernel
    margin = max(2, margin, int(np.ceil(_reach(kernel, xray) / frame.spacing)) + 1)
    plan = fourier_projection.plan_projection(
        frame.view, n, ov, "exact", margin, slabs, kernel, oversample=oversample
    )
    return plan, kernel, margin


def _base_setup(
    frame: BaseFrame,
    plan: fourier_projection.ProjectionPlan,
    source: lod.BlockSource,
    ids: np.ndarray,
    own: np.ndarray,
    st: np.ndarray,
    xray: bool,
    level: int,
) -> layers.LayerSetup:
    """The layer loop's :class:`~core.render.layers.LayerSetup` on the base plane."""
    n, ov, a = source.n, source.overlap, frame.axis
    d = frame.view.pixel_to_index[:3, 2]
    # layers front to back: rank = grid index along a, negated when the view runs towards -a
    rank = (own[:, a] // n).astype(np.int64) * (1 if d[a] > 0 else -1)
    lo_t = hi_t = None
    if not xray:
        lo_t, hi_t = _support_t(frame, source.shape)

    def project(part: np.ndarray, spec: np.ndarray):
        return fourier_projection.project_blocks(plan, spec, own[part] - ov, voxels=source.voxels)

    return layers.LayerSetup(
        ids=ids, own=own, starts=st, rank=rank, shape=frame.shape, windows=plan, project=project,
        lo_t=lo_t, hi_t=hi_t, o_a=0.0, inv_da=1.0 / d[a],
        step_len=float(np.linalg.norm(d)) * level,  # path lengths in fine voxels
        axis=a, batch_last=not source.voxels and fourier_projection.fused_layers(plan),
    )  # fmt: skip


@dataclass(frozen=True)
class _Spacing:
    """The :func:`base_frame` arguments that fix the base plane's spacing and margin."""

    factor: float
    margin: int
    min_spacing: float
    max_spacing: float


def _level_and_frame(
    cv: codec.CompressedVolume, view: View, spacing: _Spacing, lod_ratio: float, max_level: int
) -> tuple[lod.BlockSource, View, BaseFrame | None, int]:
    """The blocks to project (stored subcubes or a coarse level's super-blocks), the view and
    base frame in their index frame (None: the image misses the volume) and the level."""
    n = cv.settings.block
    frame = base_frame(
        view, cv.shape, n, spacing.factor, margin=spacing.margin,
        min_spacing=spacing.min_spacing, max_spacing=spacing.max_spacing,
    )  # fmt: skip
    source, level = lod.stored_blocks(cv), 1
    if frame is not None:
        level = lod.choose_level(frame.spacing, n, lod_ratio, max_level)
    if level > 1:
        # the same render in the index frame of the coarse voxels (side `level`)
        source = lod.coarse_blocks(cv, level)
        view = lod.coarse_view(view, level)
        frame = base_frame(
            view, source.shape, n, spacing.factor, margin=spacing.margin,
            min_spacing=spacing.min_spacing / level, max_spacing=spacing.max_spacing / level,
        )  # fmt: skip
    return source, view, frame, level


def _placed_subcubes(
    source: lod.BlockSource,
    frame: BaseFrame,
    plan: fourier_projection.ProjectionPlan,
    skip_empty: bool,
    skip_offscreen: bool,
    stats: dict,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Block ids (B,), own origins (B, 3; index space, float64) and window starts on the base
    plane (B, 2: column, row) of the blocks to render, those off the plane dropped."""
    n = source.n
    Hb, Wb = frame.shape
    S_r, S_c = plan.size
    ids = np.arange(source.empty.size) if not skip_empty else source.block_ids
    own = blocks.block_origins(source.grid, n, ids).astype(np.float64)
    T0 = frame.view.pixel_to_index[:3, 3]
    q_px = ((own - T0) @ plan.linv.T)[:, :2]
    st = fourier_projection.window_starts(plan, q_px)
    if skip_offscreen and len(ids):
        on = (st[:, 0] < Wb) & (st[:, 0] + S_c > 0) & (st[:, 1] < Hb) & (st[:, 1] + S_r > 0)
        stats["offscreen"] = int(np.count_nonzero(~on))
        ids, own, st = ids[on], own[on], st[on]
    return ids, own, st


def _keys_weights(f: np.ndarray) -> list[np.ndarray]:
    """Keys cubic convolution weights (a = -1/2) for taps -1, 0, 1, 2 at fraction ``f``."""
    f2 = f * f
    f3 = f2 * f
    return [
        -0.5 * f3 + f2 - 0.5 * f,
        1.5 * f3 - 2.5 * f2 + 1.0,
        -1.5 * f3 + 2.0 * f2 + 0.5 * f,
        0.5 * f3 - 0.5 * f2,
    ]


def _warp(
    frame: BaseFrame,
    view: View,
    acc_rgb,
    acc_a,
    dnum,
    dw,
    xray: bool,
    cubic: bool | None = None,
    threads: int = 1,
):
    """Resample the base-plane result onto the output pixel grid (Keys cubic or bilinear;
    ``None``: :func:`warp_kernel_is_cubic`), bands of rows on ``threads`` threads."""
    H, W = view.height, view.width
    A = frame.warp
    x = np.arange(W, dtype=np.float64) + 0.5
    y = np.arange(H, dtype=np.float64) + 0.5
    u = A[0, 0] * x[None, :] + A[0, 1] * y[:, None] + A[0, 2]
    v = A[1, 0] * x[None, :] + A[1, 1] * y[:, None] + A[1, 2]
    tau = A[2, 0] * x[None, :] + A[2, 1] * y[:, None] + A[2, 2]
    base_depth = None
    if not xray:
        base_depth = composite.mean_depth(dnum, dw, np.nan)
    rgb, alpha, depth = resample_base(
        acc_rgb, acc_a, base_depth, u, v, xray, cubic, minify=frame.capped, threads=threads
    )
    return rgb, alpha, np.where(alpha > 0, depth - tau, np.inf).astype(np.float32)


def warp_kernel_is_cubic(u: np.ndarray, v: np.ndarray, xray: bool) -> bool:
    """The warp's kernel: Keys cubic, except for opacity images magnified more than
    :data:`BILINEAR_MAGNIFICATION` times along either image axis, where bilinear weights
    are used.  The magnification along an axis is one over the median length (in base
    pixels) of one output-pixel step along the image's central row or column.

    Keys' negative lobes overshoot at the silhouette of an opaque volume; once clipped to
    premultiplied bounds (colour in ``[0, alpha]``) the overshoot is left as dark specks of
    low opacity and no colour, spread over several output pixels when one base pixel covers
    many.  Bilinear weights are non-negative, so colour / alpha stays a mix of its
    neighbours'.  X-ray images have no such bound and keep the cubic."""
    if xray or u.size < 4:
        return True
    medians = [m for m in _median_steps(u, v) if m is not None]
    if not medians:
        return True
    return min(medians) * BILINEAR_MAGNIFICATION >= 1.0


def _median_steps(u: np.ndarray, v: np.ndarray) -> list[float | None]:
    """Median length (base pixels) of one output-pixel step along the image's central row
    and along its central column (``None`` where no step is finite)."""
    H, W = u.shape
    r, c = H // 2, W // 2
    out = []
    for du, dv in ((np.diff(u[r]), np.diff(v[r])), (np.diff(u[:, c]), np.diff(v[:, c]))):
        step = np.hypot(du, dv)
        step = step[np.isfinite(step)]
        out.append(float(np.median(step)) if step.size else None)
    return out


def resample_base(
    acc_rgb: np.ndarray,
    acc_a: np.ndarray | None,
    base_depth: np.ndarray | None,
    u: np.ndarray,
    v: np.ndarray,
    xray: bool,
    cubic: bool | None = None,
    minify: bool = False,
    threads: int = 1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample base-plane images at continuous base-pixel positions ``(u, v)`` (H, W; pixel
    ``j``'s centre at ``j + 1/2``; NaN: outside).

    Colour and opacity by Keys cubic (or bilinear; ``None`` chooses by
    :func:`warp_kernel_is_cubic`) interpolation, clipped to premultiplied bounds;
    ``base_depth`` (NaN where nothing is seen) bilinearly over the neighbours that see
    something (interpolating the opacity-weighted sums instead would divide overshooting
    lobes by tiny weights at edges).  Returns ``(rgb (H, W, C), alpha, depth)``; for
    ``xray`` the opacity and depth inputs may be ``None`` (alpha 0, depth ``inf``).  The
    output is made in blocks of rows (:data:`WARP_BLOCK_PIXELS`), so the temporaries stay
    small for large images.  With ``minify``, an output pixel that spans more than one base
    pixel (:func:`minify_samples`) is the mean of that many bilinear samples over its
    footprint (a base plane made finer than the pixels on purpose); without, every output
    pixel is a point sample.  ``threads`` worker threads resample the blocks of rows (each
    output pixel is computed alone: the image does not depend on it).
    """
    workers = Workers(threads)
    kx, ky = minify_samples(u, v) if minify else (1, 1)
    src = _padded_sources(acc_rgb, acc_a, base_depth, xray)
    if kx * ky == 1:
        return _resample_points(src, acc_rgb.shape, u, v, xray, cubic, workers)
    # Minification: the mean of kx x ky bilinear samples spread over each output pixel's
    # footprint (a box filter of the base image), colour and opacity alike; depth is the
    # opacity-weighted mean of the samples' depths.
    dudx, dudy, dvdx, dvdy = (
        np.nan_to_num(np.gradient(w, axis=ax), nan=0.0) if w.shape[ax] > 1 else np.zeros_like(w)
        for w in (u, v) for ax in (1, 0)
    )  # fmt: skip
    rgb = np.zeros((*u.shape, acc_rgb.shape[0]), np.float32)
    alpha = np.zeros(u.shape, np.float32)
    num = np.zeros(u.shape, np.float32)
    den = np.zeros(u.shape, np.float32)
    for i in range(kx):
        ox = (i + 0.5) / kx - 0.5
        for j in range(ky):
            oy = (j + 0.5) / ky - 0.5
            us = u + ox * dudx + oy * dudy
            vs = v + ox * dvdx + oy * dvdy
            r, a, d = _resample_points(src, acc_rgb.shape, us, vs, xray, False, workers)
            rgb += r
            alpha += a
            seen = np.isfinite(d) & (a > 0)
            num += a * np.where(seen, d, np.float32(0))
            den += np.where(seen, a, np.float32(0))
    k = np.float32(kx * ky)
    rgb /= k
    alpha /= k
    with np.errstate(invalid="ignore", divide="ignore"):
        depth = np.where(den > 0, num / np.maximum(den, np.float32(1e-30)), np.float32(np.inf))
    return rgb, alpha, depth.astype(np.float32)


def minify_samples(u: np.ndarray, v: np.ndarray) -> tuple[int, int]:
    """Samples per output pixel along its columns and rows for :func:`resample_base`: the
    median length (base pixels) of one output-pixel step along the image's central row /
    column, rounded, at most :data:`MAX_MINIFY` (1, 1 up to 1.5 base pixels per output pixel:
    point samples, cubic or bilinear by :func:`warp_kernel_is_cubic`)."""
    kx, ky = (
        1 if m is None else int(min(MAX_MINIFY, max(1, np.floor(m + 0.5))))
        for m in _median_steps(u, v)
    )
    return kx, ky


def _padded_sources(acc_rgb, acc_a, base_depth, xray):
    """The base images as :func:`_resample_block` reads them: ``(src, bd, live)``."""
    Hb, Wb = acc_rgb.shape[1:]
    C = acc_rgb.shape[0]
    npl = C + (0 if xray else 1)
    # One zero-bordered copy per plane (border 2), flattened: every tap of every output
    # pixel that lands on the base image reads inside it without bounds checks, and each
    # tap is one contiguous 1-D gather and product per plane.
    Hp, Wp = Hb + 4, Wb + 4
    src = np.zeros((npl, Hp, Wp), np.float32)
    src[:C, 2:-2, 2:-2] = acc_rgb
    if not xray:
        src[C, 2:-2, 2:-2] = acc_a
    # Output pixels whose 4x4 taps (offsets -1..2 from the floor) all read zeros are zero:
    # `live` marks the floors with a nonzero tap (most of a framed volume's corners are not).
    nz = np.any(src != 0, axis=0)
    live = nz.copy()
    for d in (-1, 1, 2):
        live[:, max(0, -d) : Wp - max(0, d)] |= nz[:, max(0, d) : Wp - max(0, -d)]
    nz = live.copy()
    for d in (-1, 1, 2):
        live[max(0, -d) : Hp - max(0, d)] |= nz[max(0, d) : Hp - max(0, -d)]
    src = src.reshape(npl, -1)
    bd = None
    if not xray:
        # depth (0 where nothing is seen) and whether it is seen (1 / 0), for products
        seen = np.zeros((Hp, Wp), np.float32)
        seen[2:-2, 2:-2] = ~np.isnan(base_depth)
        val = np.zeros((Hp, Wp), np.float32)
        val[2:-2, 2:-2] = np.where(np.isnan(base_depth), np.float32(0), base_depth)
        bd = (val.ravel(), seen.ravel())
    return src, bd, live.ravel()


def _resample_points(sources, base_shape, u, v, xray, cubic, workers: Workers | None = None):
    """Point samples of :func:`resample_base` at ``(u, v)`` from :func:`_padded_sources`
    of images of ``base_shape`` (C, Hb, Wb), blocks of rows spread over ``workers``."""
    src, bd, live = sources
    C, Hb, Wb = base_shape
    H, W = u.shape
    if cubic is None:
        cubic = warp_kernel_is_cubic(u, v, xray)
    rgb = np.zeros((H, W, C), np.float32)
    alpha = np.zeros((H, W), np.float32)
    depth = np.full((H, W), np.inf, np.float32)
    workers = workers or Workers(1)
    step = max(1, WARP_BLOCK_PIXELS // max(W, 1))
    if workers.threads > 1:  # at least one block per thread, none under WARP_BAND_PIXELS
        step = min(step, max(1, -(-H // workers.threads), WARP_BAND_PIXELS // max(W, 1)))

    def block(r0: int) -> None:
        r1 = min(H, r0 + step)
        _resample_block(src, bd, live, (Hb, Wb), u[r0:r1], v[r0:r1], C, cubic,
                        rgb[r0:r1], alpha[r0:r1], depth[r0:r1])  # fmt: skip

    workers.map(block, range(0, H, step))
    return rgb, alpha, depth


def _resample_block(src, bd, live, base_shape, u, v, C, cubic, rgb_out, alpha_out, depth_out):
    """One block of rows of :func:`resample_base`, written into the ``*_out`` views (left
    as they are, zero colour and opacity and infinite depth, where every tap reads zero)."""
    Hb, Wb = base_shape
    Wp = Wb + 4
    npl = src.shape[0]
    fx = (u - 0.5).ravel()
    fy = (v - 0.5).ravel()
    with np.errstate(invalid="ignore"):
        inside = (fx > -1) & (fx < Wb) & (fy > -1) & (fy < Hb)
    sel = np.flatnonzero(inside)
    fx = fx[sel]
    fy = fy[sel]
    x0 = np.floor(fx)
    y0 = np.floor(fy)
    idx0 = (y0.astype(np.int64) + 2) * Wp + (x0.astype(np.int64) + 2)
    keep = live[idx0]
    sel, fx, fy, x0, y0, idx0 = sel[keep], fx[keep], fy[keep], x0[keep], y0[keep], idx0[keep]
    if sel.size == 0:
        return
    wx = (fx - x0).astype(np.float32)
    wy = (fy - y0).astype(np.float32)
    if cubic:
        taps, kx, ky = (-1, 0, 1, 2), _keys_weights(wx), _keys_weights(wy)
    else:
        taps, kx, ky = (0, 1), [1 - wx, wx], [1 - wy, wy]
    # per plane, per tap: one gather and one product (row sums, then rows times ky)
    acc = np.empty((npl, sel.size), np.float32)
    row = np.empty((npl, sel.size), np.float32)
    val = np.empty(sel.size, np.float32)
    for iy, dy in enumerate(taps):
        for ix, dx in enumerate(taps):
            idx = idx0 + (dy * Wp + dx)
            for p in range(npl):
                src[p].take(idx, out=val, mode="clip")  # idx is inside: no checks
                if ix == 0:
                    np.multiply(val, kx[ix], out=row[p])
                else:
                    val *= kx[ix]
                    row[p] += val
        row *= ky[iy]
        if iy == 0:
            acc, row = row, acc
        else:
            acc += row
    rgb_flat = rgb_out.reshape(-1, C)
    if bd is None:  # X-ray: colour only
        rgb_flat[sel] = acc[:C].T
        return
    a = np.clip(acc[C], 0.0, 1.0)  # interpolation may overshoot [0, 1] slightly
    # premultiplied colour: 0 <= C <= alpha
    rgb_flat[sel] = np.clip(acc[:C].T, 0.0, a[:, None])
    alpha_out.reshape(-1)[sel] = a
    bd_val, bd_ok = bd
    num = np.zeros(sel.size, np.float32)
    den = np.zeros(sel.size, np.float32)
    for dy, wgt_y in ((0, 1 - wy), (1, wy)):
        for dx, wgt_x in ((0, 1 - wx), (1, wx)):
            idx = idx0 + (dy * Wp + dx)
            w = wgt_x * wgt_y
            w += np.float32(1e-6)
            w *= bd_ok.take(idx, mode="clip")  # 0 where the neighbour sees nothing
            den += w
            w *= bd_val.take(idx, mode="clip")
            num += w
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.where((den > 0) & (a > 0), num / np.maximum(den, 1e-30), np.inf)
    depth_out.reshape(-1)[sel] = d
