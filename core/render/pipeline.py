"""Render a CompressedVolume without reconstructing it (paper Sec. 3; Fig. 2).

Per batch of non-empty subcubes (in front-to-back order): entropy-decode and
dequantize their spectra, project them with the Fourier projection-slice
theorem (:mod:`core.render.fourier_projection`), turn each pixel's projection sum into a
macro-voxel colour and opacity (Eqs. 24, 26-28, :mod:`core.render.composite`) using the
ray's actual path length through the subcube, and composite front to back
(Eqs. 29-30).  X-ray images are the plain sum of the projections (Eqs. 15, 17).

Orthographic views are composited by layers on a base plane and warped to the image
(:mod:`core.render.shear_warp`, the default), pinhole cameras likewise on a perspective base plane
(:mod:`core.render.perspective_shear_warp`), or, for an eye inside or next to the volume, split
into a near box ray cast from the few subcubes decoded around the eye and depth zones of
layers beyond it (:mod:`core.render.perspective_split`); quality ``paper`` composites per subcube
and per pixel, as below.

Work the image does not need is skipped, each switch measurable on its own:

* ``skip_empty``: subcubes flagged empty by the codec are never touched (they have
  no stream; turning the switch off projects their zero spectra, for measurement);
* ``skip_offscreen``: subcubes whose window misses the image are dropped before
  decoding;
* ``early_termination``: before a batch is decoded, subcubes whose whole window is
  already opaque beyond ``1 - eps`` are dropped (everything behind them there is
  invisible);
* level of detail: the slice only holds the frequencies the pixel grid can show,
  so coarse pixels cost fewer frequencies (always on; see fourier_projection), and
  orthographic layer renders whose base plane is coarse enough project super-blocks of
  box-filtered subcubes instead (:mod:`core.render.lod`: X-ray and ``fast``; opacity renders keep
  their base plane at most ``LAYER_MAX_SPACING`` voxels apart and the warp averages it
  down to the pixels).

Memory: one batch of subcube spectra, projections and fragments plus the image;
never the decompressed volume.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..codec import blocks
from ..codec import volume_codec as codec
from ..errors import CvrCancelled, CvrSettingsError
from . import composite, fourier_projection, perspective_shear_warp, perspective_split, shear_warp
from .camera import View, is_axis_aligned
from .composite import LENS_FLOOR
from .perspective import PerspectiveView
from .perspective_split import SPLIT_DEPTH_RATIO
from .placement import Placement
from .transfer import TransferFunction

__all__ = ["QUALITIES", "RenderResult", "render", "render_raycast"]

QUALITIES = {
    # name: (projection scheme, window margin in pixels, depth slabs per subcube, kernel)
    # "auto" kernel: the trilinear interpolant's spectrum ("tent") unless the view is
    # axis-aligned with pixels no smaller than voxels, where the voxel band is exact.
    "paper": ("trilinear", None, 1, "band"),
    "fast": ("exact", 2, 1, "auto"),
    "balanced": ("exact", 3, 2, "auto"),
    "high": ("exact", 6, 4, "auto"),
}

# Orthographic views (except "paper") use layer compositing on the base plane
# (core.render.shear_warp; pinhole cameras: core.render.perspective_shear_warp): name -> (window
# margin px, depth slabs per layer (None: one per voxel), base spacing / output pixel, smallest base
# spacing in voxels).  Measured on a 256x256x128 CT at 512^2 (0.62-0.69 voxel per pixel), n = 8,
# exponential, view (0.3,0.5,0.81), MSE (0..255) against ray casting / time (decode + ray cast 1.51
# s), base spacing at the pixel: 1 slab 2.14 / 0.37 s, 2: 1.19 / 0.49 s, 4: 0.50 / 0.65 s, 8: 0.30 /
# 1.19 s (`bench_render --part speed`, "Layer compositing levers", before balanced took 3 slabs).
# Three slabs keep the dense CT head (93x64x64, 1 voxel per pixel) below the paper's Table 4 figure
# at n = 8: MSE 8.37 / 12.6 (2 slabs) -> 3.68 / 5.64 (3) -> 1.65 / 2.44 (4) on <0.48 0.1 0.95> /
# (0.3,0.5,0.81), at 46-50 / 52-55 / 52-54 ms (ray cast 63-69 ms); on the large CT 3 slabs cost
# 0.48-0.52 s against 0.42-0.47 s for 2 (MSE 0.78 / 0.07) -- a one-off interleaved script calling
# shear_warp.render_layers, medians of 5 and 3 runs.  At this zoom the margin is set by the
# 1.5-voxel floor in core.render.shear_warp (4 px), so margins 2 and 3 give the same image. A base
# plane no finer than the voxels (smallest spacing 1, the classic shear-warp plane; the warp's cubic
# interpolation brings it to finer pixels) trades accuracy for speed on the large CT (`--part
# speed`, levers "pixel spacing" against "default"): 3 slabs 0.64 -> 0.41 s and 0.47 -> 0.31 s at
# MSE 0.78 -> 1.21 and 0.07 -> 0.93 on (0.3,0.5,0.81) / <0.48 0.1 0.95> (the near-axis view, whose
# ray-cast image carries the most detail beyond the voxel band, loses 13x, still far below the
# paper's 7.07); 1 slab 0.41-0.43 -> 0.30-0.35 s at 2.14 / 0.17 -> 2.08 / 0.63.  With the floor,
# more slabs no longer help the near-axis view (1 / 3 / 8 slabs: 0.63 / 0.93 / 1.19); 3 slabs stay
# for the dense CT head at voxel-sized pixels, where the floor does not act.  Pinhole cameras floor
# the far face's voxels (one-off script, same CT, eyes 2.1 and 3 diagonals, 3 slabs, medians of 3):
# at 512^2 (spacing 0.62-0.67 -> 0.70-0.77) 0.93-0.97 -> 0.77-0.81 s at MSE 0.41 / 0.47 -> 0.64 /
# 0.54 (decode + ray cast 1.07-1.25 s); magnified at 1536^2 (spacing 0.25, the quarter-voxel cap, ->
# 0.70-0.77) 4.2-4.6 -> 1.2 s at MSE 0.17 / 0.47 -> 0.80 / 0.55 (decode + ray cast 4.9-5.7 s).  It
# is off for X-ray (11-15 % faster for X-ray MSE 0.0002 / 0.0014 -> 0.0011 / 0.0133, a one-off
# script).  ``high`` keeps the pixel's spacing.
LAYER_QUALITIES = {
    "fast": (2, 1, 1.0, 1.0),
    "balanced": (3, 3, 1.0, 1.0),  # 3 slabs at least, see LAYER_SLAB_VOXELS (4 at n = 8)
    # a base plane finer than the output pixels (factor < 1) tracks point-sampled hard edges
    # more closely (hard-edged ball, X-ray: 2.76 -> 0.24 at 0.5) but does not keep sums
    # reliably: a hot voxel's X-ray sum is off by 22 % on one of two views at 0.75 (within
    # 1.4 % at 1.0 and 0.5; `bench_render --part layers`), not understood yet, so no preset
    # uses it
    "high": (4, None, 1.0, 0.0),
}

# Balanced keeps its depth slabs at most 2 voxels thick (3 at n <= 4, 4 at n = 8, 8 at
# n = 16, 16 at n = 32; sessions 5-6: 8/3 voxels, 3 at n = 8): the macro-voxel colour of a
# thick slab is what departs from voxel compositing on hard edges.  Session 5, 8/3 voxels:
# Table 4 on the CT head (93x64x64, one voxel per pixel, exponential / linear), 3 slabs ->
# 6 and 12: n = 16 37.7 / 41.4, 13.2 / 14.1 and 24.3 / 26.1 -> 11.4 / 13.7,
# 3.6 / 4.0 and 5.6 / 6.1 on <0.5 0 1>, <0.48 0.1 0.95> and (0.3,0.5,0.81) (the paper: 16.8-
# 19.4); n = 32 134.6 / 142.4, 57.2 / 59.6, 54.5 / 55.6 -> 11.3 / 13.5, 3.5 / 3.9, 5.8 / 6.1
# (the paper: 25.8-28.3), for 0-5 % more time there; on the 256x256x128 CT at 512^2 n = 16
# takes 14 % longer (0.316 -> 0.359 s and 0.291 -> 0.339 s, MSE 1.42 -> 1.30 and 0.73 ->
# 0.94), medians of 5 interleaved, a one-off script calling shear_warp.render_layers.
# Session 7, 2 voxels (`python -m benchmarks.bench_render`, `bench_scaling --part zoom`,
# one run each): Table 4 n = 8 1.65-4.61, at or below the paper at every n; MNI T1 zoomed
# out to 2 / 4.5 / 9 voxels per pixel 49 / 41 / 34 -> 22.4 / 19.4 / 17.9 against the 4x4
# supersampled ray caster; the smooth 256x256x128 CT at 512^2 0.35 / 0.32 s at MSE 1.28 /
# 1.02, where the levers' 3 slabs gave 0.35 / 0.28 s at 1.21 / 0.93 in the same run.
LAYER_SLAB_VOXELS = {"fast": None, "balanced": 2.0, "high": None}  # None: no bound

# Opacity renders keep the base plane at most this many voxels apart, however coarse the
# output pixels, and the warp averages it down to them.
LAYER_MAX_SPACING = {"fast": 2.0, "balanced": 1.0, "high": 1.0}

# Orthographic layer renders use coarse super-blocks (core.render.lod) of level s once the base
# spacing is at least s * ratio voxels; 0: never.
LAYER_LOD_RATIO = {"fast": 1.0, "balanced": 2.0, "high": 0.0}


def layer_slabs(quality: str, n: int) -> int:
    """Depth slabs per layer of subcubes for a layer-compositing ``quality`` and subcube size
    ``n``: ``LAYER_QUALITIES``' count (None: one per voxel layer), raised until no slab is
    thicker than ``LAYER_SLAB_VOXELS`` (``fast`` one, ``balanced`` at least three and none
    thicker than 2 voxels, ``high`` one per voxel layer)."""
    slabs = LAYER_QUALITIES[quality][1]
    if slabs is None:
        return int(n)
    thickest = LAYER_SLAB_VOXELS[quality]
    if thickest is None:
        return int(slabs)
    return max(int(slabs), int(np.ceil(n / thickest - 1e-9)))


# Slice band of the layer paths (orthographic and pinhole): the slice spans this many times
# the pixel grid's band and the image is decimated.  At 1 the tent spectrum is cut at the
# band and rings: air pixels next to dense subcubes, empty in ray casting, get faint light
# (a stepped halo when composited over a scene).  CT head (93x64x64), exponential k = 2,
# three orthographic views at about 1 voxel per pixel (one-off script): pixels lit where
# ray casting is empty 318-606 at 1, 0-13 at 2; MSE with 8 slabs 1.57-2.63 -> 0.92-1.40,
# X-ray 0.10-0.58 -> 0.10-0.52.  On the 256x256x128 CT at 512^2 (3 slabs) it costs 2.0-2.2x
# (0.50-0.56 -> 1.01-1.24 s), so only ``high`` uses it.  Pinhole cameras on 24x20x28 blobs
# (four eyes at 1, 2 and 16 volume diagonals): X-ray of the near-axis eye 1.75-2.2 ->
# 0.02-0.04 at 2.
LAYER_OVERSAMPLE = {"fast": 1, "balanced": 1, "high": 2}

# Slice kernel of orthographic layer renders on oblique views (core.render.fourier_projection;
# axis-aligned views take the voxel band).  ``bilinear`` (each voxel plane resampled
# bilinearly where the rays cross it, classic shear-warp's sampling) is separable, which
# lets the projection skip the row spectrum.  MSE against ray casting, ``tent`` ->
# ``bilinear`` (one-off scripts; margins as before): the 256x256x128 CT at 512^2 1.28 / 1.02
# -> 0.96 / 1.01, the CT head (n = 8, exponential) 1.65 / 2.44 -> 1.65 / 2.09 and n = 4
# 1.80 / 1.66 -> 1.81 / 1.41, X-ray 0.58 / 0.128 -> 0.58 / 0.124; dense 32^3 blobs with 4
# slabs 1.24 / 3.79 -> 1.28 / 3.69, but with one slab per voxel 1.18 / 2.12 -> 1.44 / 3.85,
# so ``high`` (one slab per voxel) keeps the tent, as does X-ray (Table 3 measures the
# tent's exact line integrals of the trilinear interpolant).  Pinhole cameras take the same
# kernels, except in the zones of split views (pinhole_layer_window).
LAYER_KERNEL = {"fast": "bilinear", "balanced": "bilinear", "high": "tent"}

# Window margin (base pixels) of orthographic opacity renders with the bilinear kernel, at
# most (the quality's own margin is the other bound): its projection reaches one voxel past
# the subcube, so one pixel more holds the ringing (core.render.shear_warp.WINDOW_REACH).  Windows
# 19x21 -> 17x19 on the 256x256x128 CT at 512^2, 0.85x the time, MSE 0.96 / 1.01 -> 0.81 /
# 0.67; Table 4 on the CT head (n = 4..32, exponential and linear) within 0.96-1.09x, the
# most n = 4 on <0.48 0.1 0.95>, 1.80 -> 1.96 (one-off scripts).  X-ray keeps the
# quality's margin (its CT head MSE rose 0.58 -> 0.65 with it); pinhole cameras:
# pinhole_layer_window.
BILINEAR_MARGIN = 2


def pinhole_layer_window(quality: str, xray: bool, split: bool = False) -> tuple[str, int]:
    """``(kernel, window margin)`` of a pinhole layer render at ``quality``
    (:mod:`core.render.perspective_shear_warp`): :data:`LAYER_KERNEL` and :data:`BILINEAR_MARGIN`
    as for orthographic views, except that X-ray and the depth zones of a split view
    (``split``, :mod:`core.render.perspective_split`) keep the tent and the quality's margin.

    Measured against perspective ray casting, ``tent`` -> ``bilinear``, the same code
    (session 9, a one-off script calling :func:`render` with each kernel, medians of 5
    interleaved runs): the 256x256x128 CT at 512^2, ``bench_render``'s two framing cameras,
    MSE 0.748 / 0.512 -> 0.581 / 0.385 at 0.71x / 0.77x the time (the bilinear rows take
    the grouped path, :meth:`core.render.perspective_shear_warp._Projector._rows_by_group`, and
    the windows shrink from 25x27 to 23x25 on the first); dense blobs are mixed: 24x20x28
    (n = 4, four eyes 2 diagonals away, ``tests/test_perspective_shear_warp``'s) 2.86 /
    2.15 / 0.99 / 0.29 -> 2.94 / 2.41 / 0.72 / 0.35, 40x36x44 (eyes on the z axis, 60
    voxels in front, 90 / 37 degrees wide, and an oblique one) 0.310 / 0.154 / 0.262 ->
    0.303 / 0.138 / 0.276.  ``high`` keeps the tent for hard-edged data.  The zones of a
    split view lost with it: the 40x36x44 blobs, the eye 6 / 20 voxels in front of a face,
    0.81 / 1.09 -> 1.08 / 1.13 (rays up to 45 degrees off the zone axis), so they keep the
    tent.  The margin binds only where the kernel's floor in the projector, ``ceil(reach
    sigma / h) + 1`` base pixels (``WINDOW_REACH``), is below it: on those CT cameras both
    margins give the same windows, and the smaller one trims the base plane by 2 pixels a
    side.
    """
    return _layer_window(quality, keep_tent=xray or split)


def ortho_layer_window(quality: str, xray: bool) -> tuple[str, int]:
    """``(oblique kernel, window margin)`` of an orthographic layer render at ``quality``
    (:data:`LAYER_KERNEL`, :data:`BILINEAR_MARGIN`); X-ray keeps the tent and the quality's
    margin."""
    return _layer_window(quality, keep_tent=xray)


def _layer_window(quality: str, keep_tent: bool) -> tuple[str, int]:
    """The quality's kernel and margin (:data:`LAYER_KERNEL`; the bilinear kernel's margin
    at most :data:`BILINEAR_MARGIN`), or the tent with the quality's margin."""
    margin = LAYER_QUALITIES[quality][0]
    kernel = "tent" if keep_tent else LAYER_KERNEL[quality]
    if kernel == "bilinear":
        margin = min(margin, BILINEAR_MARGIN)
    return kernel, margin


# Half-width (voxels) of the near box a pinhole eye inside the volume is ray cast in
# (core.render.perspective_split): NEAR_RADIUS_BLOCKS subcubes, at least NEAR_RADIUS_MIN voxels.
# The two eyes of `bench_render --part inside` (n = 8, balanced; a one-off script setting
# NEAR_RADIUS_BLOCKS, medians of 3): 1 / 2 / 3 subcubes 1.09 / 0.69 / 0.64 s at MSE 1.06 /
# 0.56 / 0.08 and 1.06 / 0.83 / 0.98 s at 0.036 / 0.013 / 0.009.
NEAR_RADIUS_BLOCKS = 2
NEAR_RADIUS_MIN = 8


def near_radius(n: int) -> float:
    """Near-box half-width in voxels for subcubes of size ``n``."""
    return float(max(NEAR_RADIUS_MIN, NEAR_RADIUS_BLOCKS * int(n)))


# window pixels per batch: 2^20 measured 1.26-1.58x faster than 2^22 (cache-sized batches)
# with peak memory 184-191 MiB instead of ~500, and lets early termination act sooner
FRAGMENT_BUDGET = 1 << 20
# Larger images are refused up front: 134 M pixels need ~5 GiB of accumulators; tile them.
MAX_PIXELS = 1 << 27


@dataclass
class RenderResult:
    """A rendered image.

    Attributes
    ----------
    rgba : ndarray, float32, (H, W, 4)
        Premultiplied colour and alpha; row 0 is the top scanline.
    depth : ndarray, float32, (H, W)
        Opacity-weighted mean ray parameter ``t`` (units of the view's ``M[:3, 2]``)
        where the volume is seen; ``inf`` where the pixel is empty.
    stats : dict
        Timings (seconds) and subcube counts for each skip.
    """

    rgba: np.ndarray
    depth: np.ndarray
    stats: dict = field(default_factory=dict)


def _path_lengths(
    origins: np.ndarray, dirs: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Index-space length and mid-point depth of rays inside axis-aligned boxes (slab test).

    ``origins``/``dirs`` (B, S_r, S_c, 3) or broadcastable; ``lo``/``hi`` (B, 3) box corners.
    The depth is the ray parameter at the middle of the segment times ``|dir|`` for
    unit-free directions (perspective: distance from the eye) -- the caller decides.
    Returns (length, mid parameter), float32, shape (B, S_r, S_c).
    """
    shape = np.broadcast_shapes(origins.shape, dirs.shape)[:-1]
    t_in = np.full(shape, -np.inf, np.float32)
    t_out = np.full(shape, np.inf, np.float32)
    lo = lo.astype(np.float32)
    hi = hi.astype(np.float32)
    for a in range(3):
        p0 = origins[..., a]
        da = dirs[..., a]
        lo_a = lo[:, a, None, None]
        hi_a = hi[:, a, None, None]
        par = np.abs(da) < 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.where(par, np.float32(0), np.float32(1) / np.where(par, 1, da))
            t1 = (lo_a - p0) * inv
            t2 = (hi_a - p0) * inv
        if np.any(par):
            inside = (p0 >= lo_a) & (p0 < hi_a)
            t1 = np.where(par, np.where(inside, -np.inf, np.inf), t1)
            t2 = np.where(par, np.where(inside, np.inf, -np.inf), t2)
        np.maximum(t_in, np.minimum(t1, t2), out=t_in)
        np.minimum(t_out, np.maximum(t1, t2), out=t_out)
    dt = np.maximum(t_out - t_in, np.float32(0))
    length = dt * np.linalg.norm(dirs, axis=-1)
    mid = np.where(dt > 0, np.float32(0.5) * (t_in + t_out), np.float32(0))
    return length.astype(np.float32), mid.astype(np.float32)


def _composite_batch(
    tf: TransferFunction,
    pix: np.ndarray,
    sums: np.ndarray,
    lens: np.ndarray,
    mids: np.ndarray,
    npix: int,
):
    """Front-to-back composite of fragments given in front-to-back order per pixel.

    Returns per-pixel (rgb (npix, C), alpha (npix,), depth numerator, weight) for the batch.
    """
    # Eqs. 24, 26, 28 from each fragment's sum and path length (fringe guard: LENS_FLOOR)
    rgb, a = composite.aggregate(tf, sums, lens, compact=tf.is_grey, min_len=LENS_FLOOR)
    # fragments arrive sorted by pixel, then front to back (see render())
    # Eqs. 29-30 per pixel: transmittance before each fragment = prod (1 - O) of those in front,
    # computed as a segmented exclusive cumulative sum of log(1 - O).
    logt = np.log(np.maximum(1.0 - a.astype(np.float64), 1e-300))
    cum = np.cumsum(logt)
    first = np.r_[True, pix[1:] != pix[:-1]]
    seg_start = np.maximum.accumulate(np.where(first, np.arange(len(pix)), 0))
    before = cum - logt - (cum[seg_start] - logt[seg_start])
    T = np.exp(before)
    w = T * a
    out_rgb = np.stack(
        [np.bincount(pix, weights=T * rgb[:, ch], minlength=npix) for ch in range(rgb.shape[1])],
        axis=1,
    )
    total_log = np.bincount(pix, weights=logt, minlength=npix)
    out_a = -np.expm1(total_log)
    dnum = np.bincount(pix, weights=w * mids, minlength=npix)
    dw = np.bincount(pix, weights=w, minlength=npix)
    return out_rgb, out_a, dnum, dw


def render(
    cv: codec.CompressedVolume,
    view: View | PerspectiveView,
    tf: TransferFunction,
    *,
    quality: str = "balanced",
    skip_empty: bool = True,
    skip_offscreen: bool = True,
    early_termination: bool = True,
    eps: float = 1e-3,
    batch_pixels: int = FRAGMENT_BUDGET,
    compositing: str = "auto",
    progress: Callable[[float, str], None] | None = None,
    cancel: Callable[[], bool] | None = None,
) -> RenderResult:
    """Render straight from the compressed subcube spectra (the ``fourier`` method).

    Parameters
    ----------
    cv : CompressedVolume
    view : View or PerspectiveView
        Orthographic (exact case) or pinhole view in array-index space.
    tf : TransferFunction
        ``xray`` (Eqs. 17/27), ``exponential`` (Eq. 24), ``linear`` or ``table`` (Eqs. 26, 28).
    quality : {"paper", "fast", "balanced", "high"}
        ``paper`` is the paper's trilinear frequency-domain interpolation with per-subcube
        compositing; the others evaluate the slice exactly, with growing window margins,
        depth slabs and (layer compositing) finer base planes: LAYER_QUALITIES and
        :func:`layer_slabs` for layer compositing, QUALITIES for per-subcube compositing.
    skip_empty, skip_offscreen, early_termination : bool
        The skips of the module docstring (on by default).
    eps : float
        Early termination threshold: a subcube is skipped where the accumulated
        opacity of its whole window exceeds ``1 - eps``.
    batch_pixels : int
        Window pixels per batch (memory bound).
    compositing : {"auto", "layers", "subcubes"}
        ``layers``: macro-voxels are the rays' segments through layers of subcubes,
        composited on a base plane and warped (:mod:`core.render.shear_warp`, orthographic;
        :mod:`core.render.perspective_shear_warp`, pinhole cameras whose volume's far face is at
        most ``perspective_split.SPLIT_DEPTH_RATIO`` times as far as its near face; an eye inside
        or next to the volume: :mod:`core.render.perspective_split`, a near box ray cast from the
        decoded subcubes around the eye and depth zones of layers beyond it).
        ``subcubes``: the paper's per-subcube macro-voxels composited per pixel (Eqs. 29-30
        over each ray's subcubes).  ``auto``: ``layers`` except for quality ``paper``,
        which follows the paper.

    Returns
    -------
    RenderResult
        ``depth`` is the ray parameter ``t`` for orthographic views and the distance from
        the eye (index-space length) for perspective views.
    """
    t_start = time.perf_counter()
    if quality not in QUALITIES:
        raise CvrSettingsError(f"quality must be one of {tuple(QUALITIES)}, got {quality!r}")
    if not 0 < eps < 1:
        raise CvrSettingsError(f"eps must be in (0, 1), got {eps}")
    if not isinstance(view, View | PerspectiveView):
        raise CvrSettingsError(f"view must be a View or PerspectiveView, got {type(view).__name__}")
    if view.width * view.height > MAX_PIXELS:
        raise CvrSettingsError(
            f"image of {view.width}x{view.height} pixels exceeds the limit of {MAX_PIXELS} "
            "pixels (about 40 bytes per pixel of accumulators); render it in tiles"
        )
    if compositing not in ("auto", "layers", "subcubes"):
        raise CvrSettingsError(
            f"compositing must be 'auto', 'layers' or 'subcubes', got {compositing!r}"
        )
    if compositing == "layers" and quality == "paper":
        raise CvrSettingsError("quality 'paper' composites per subcube, as the paper does")
    layered = compositing == "layers" or (compositing == "auto" and quality in LAYER_QUALITIES)
    out = None
    if layered:
        margin, _, factor, min_spacing = LAYER_QUALITIES[quality]
        slabs = layer_slabs(quality, cv.settings.block)
        stats = _new_stats(cv)
        common = dict(
            margin=margin, slabs=slabs, skip_empty=skip_empty, skip_offscreen=skip_offscreen,
            early_termination=early_termination, eps=eps, batch_pixels=batch_pixels,
            progress=progress, cancel=cancel, stats=stats,
        )  # fmt: skip
        max_spacing = LAYER_MAX_SPACING[quality]
        if tf.kind == "xray":
            min_spacing = 0.0  # the floor's 11-15 % are not worth X-ray's exact sums
            max_spacing = np.inf  # sums are linear: averaging them is exact
        if isinstance(view, View):
            kernel, common["margin"] = ortho_layer_window(quality, tf.kind == "xray")
            out = shear_warp.render_layers(
                cv, view, tf, spacing_factor=factor, min_spacing=min_spacing,
                max_spacing=max_spacing, oversample=LAYER_OVERSAMPLE[quality],
                oblique_kernel=kernel, lod_ratio=LAYER_LOD_RATIO[quality],
                **common,
            )  # fmt: skip
        elif perspective_shear_warp.depth_ratio(view, cv.shape) <= SPLIT_DEPTH_RATIO:
            kernel, common["margin"] = pinhole_layer_window(quality, tf.kind == "xray")
            out = perspective_shear_warp.render_perspective(
                cv, view, tf, spacing_factor=factor, min_spacing=min_spacing,
                max_spacing=max_spacing, oversample=LAYER_OVERSAMPLE[quality], kernel=kernel,
                **common,
            )  # fmt: skip
        else:  # the eye inside or next to the volume: a near box ray cast, zones of layers
            kernel, common["margin"] = pinhole_layer_window(quality, tf.kind == "xray", True)
            out = perspective_split.render_split(
                cv, view, tf, radius=near_radius(cv.settings.block), spacing_factor=factor,
                min_spacing=min_spacing, max_spacing=max_spacing,
                oversample=LAYER_OVERSAMPLE[quality], kernel=kernel, **common,
            )  # fmt: skip
    if out is not None:
        rgb, alpha, depth = out
        if tf.kind == "xray":
            alpha = composite.xray_alpha(rgb[..., 0], 1.0)
        rgba = composite.finish_rgba(tf, rgb, alpha.astype(np.float32))
        stats["seconds"] = time.perf_counter() - t_start
        return RenderResult(rgba=rgba, depth=depth, stats=stats)
    scheme, margin, slabs, kernel = QUALITIES[quality]
    n, ov = cv.settings.block, cv.settings.overlap
    pad = cv.settings.pad if margin is None else margin
    # Depth slabs only matter where occlusion does; X-ray sums need one slab.
    # Slabs thinner than 2 voxels measured worse (n = 4: 4 slabs 29.5 vs 2 slabs 13.0 MSE).
    slabs = 1 if tf.kind == "xray" else min(slabs, max(1, n // 2))
    if kernel == "auto":
        kernel = "band" if is_axis_aligned(view) else "tent"
    geo = Placement(view, cv, scheme, pad, slabs, kernel)
    H, W = view.height, view.width
    npix = H * W
    C = 1 if tf.is_grey else 3
    acc_rgb = np.zeros((npix, C), np.float64)
    acc_a = np.zeros(npix, np.float64)
    dnum = np.zeros(npix)
    dw = np.zeros(npix)
    any_plan = next(iter(geo.plans.values()))
    stats = _new_stats(cv)
    stats.update(
        {
            "scheme": scheme,
            "window": list(any_plan.size),
            "plans": len(geo.plans),
            "compositing": "subcubes",
        }
    )
    ids = np.arange(cv.empty.size) if not skip_empty else cv.block_ids
    if skip_offscreen and len(ids):
        st, sz = geo.starts(ids)
        on = (st[:, 0] < W) & (st[:, 0] + sz[:, 1] > 0) & (st[:, 1] < H) & (st[:, 1] + sz[:, 0] > 0)
        if geo.persp:  # behind the eye
            centres = blocks.block_origins(cv.grid, n, ids) + (n - 1) / 2.0
            on &= ((centres - view.eye) @ np.linalg.inv(view.pixel_to_ray).T)[:, 2] > 0
        stats["offscreen"] = int(np.count_nonzero(~on))
        ids = ids[on]
    ids = geo.order(ids)
    # work per subcube: its (oversampled) window for every depth slab
    per_block = int(np.prod(any_plan.size)) * any_plan.oversample**2 * max(1, slabs)
    per = max(1, batch_pixels // per_block)
    vol_lo = np.full(3, -0.5)
    vol_hi = np.asarray(cv.shape, dtype=np.float64) - 0.5
    opaque = tf.kind != "xray"
    for s in range(0, len(ids), per):
        if cancel is not None and cancel():
            raise CvrCancelled("render cancelled")
        b = ids[s : s + per]
        if early_termination and opaque and s > 0:
            b = _drop_occluded(geo, b, acc_a.reshape(H, W), eps, stats)
            if len(b) == 0:
                continue
        t0 = time.perf_counter()
        spec = codec.render_spectra(cv, b)
        t1 = time.perf_counter()
        keys = geo.keys(b)
        q = geo.own_origin_px(b, keys)
        frags = []
        for key in np.unique(keys):
            sel = np.flatnonzero(keys == key)
            plan = geo.plans[int(key)]
            local = blocks.block_origins(cv.grid, n, b[sel]) - ov
            img, st, cov = fourier_projection.project_blocks(
                plan, spec[sel], local, with_coverage=True, own_origin_px=q[sel]
            )
            frags.append((sel, img, st, cov, plan))
        del spec
        t2 = time.perf_counter()
        parts = []
        for sel, img, st, cov, size in frags:
            parts.append(_fragments(geo, tf, b[sel], sel, img, st, cov, size, W, H, vol_lo, vol_hi))
        rank, pix, sums, lens, mids = (np.concatenate([p[i] for p in parts]) for i in range(5))
        if tf.kind != "xray" and rank.size:
            # one sort by (pixel, front-to-back rank): the keys are unique, so no stable sort
            key = pix.astype(np.int64) * (int(rank.max()) + 1) + rank
            order = np.argsort(key)
            rank, pix, sums, lens, mids = (
                rank[order],
                pix[order],
                sums[order],
                lens[order],
                mids[order],
            )
        if tf.kind == "xray":
            acc_rgb[:, 0] += np.bincount(pix, weights=sums, minlength=npix)
        else:
            brgb, ba, bdn, bdw = _composite_batch(tf, pix, sums, lens, mids, npix)
            # The batch lies behind everything composited so far (visibility order).
            tr = 1.0 - acc_a
            acc_rgb += tr[:, None] * brgb
            dnum += tr * bdn
            dw += tr * bdw
            acc_a += tr * ba
        stats["projected"] += len(b)
        stats["t_decode"] += t1 - t0
        stats["t_project"] += t2 - t1
        stats["t_composite"] += time.perf_counter() - t2
        if progress is not None:
            progress(min(1.0, (s + len(b)) / max(1, len(ids))), "rendering subcubes")

    if tf.kind == "xray":
        acc_rgb *= tf.k
        alpha = composite.xray_alpha(acc_rgb[:, 0], 1.0)
    else:
        alpha = acc_a
    rgba = composite.finish_rgba(
        tf, acc_rgb.astype(np.float32).reshape(H, W, C), alpha.astype(np.float32).reshape(H, W)
    )
    if tf.kind == "xray":
        depth = np.full((H, W), np.inf, np.float32)
    else:
        depth = composite.mean_depth(dnum, dw).reshape(H, W).astype(np.float32)
    stats["seconds"] = time.perf_counter() - t_start
    return RenderResult(rgba=rgba, depth=depth, stats=stats)


def _new_stats(cv: codec.CompressedVolume) -> dict:
    """The statistics every render reports: subcube counts per skip and stage timings (s)."""
    return {
        "subcubes": int(cv.empty.size),
        "empty": int(np.count_nonzero(cv.empty)),
        "offscreen": 0,
        "terminated": 0,
        "projected": 0,
        "t_decode": 0.0,
        "t_project": 0.0,
        "t_composite": 0.0,
    }


def _drop_occluded(
    geo: Placement, b: np.ndarray, acc_a: np.ndarray, eps: float, stats: dict
) -> np.ndarray:
    """Drop subcubes whose whole window is already opaque beyond ``1 - eps``."""
    st, sz = geo.starts(b)
    keep = composite.windows_open(acc_a, st, sz, 1.0 - eps)
    stats["terminated"] += int(np.count_nonzero(~keep))
    return b[keep]


def _fragments(
    geo: Placement,
    tf: TransferFunction,
    ids: np.ndarray,
    rank: np.ndarray,
    img: np.ndarray,
    st: np.ndarray,
    cov: np.ndarray,
    plan: fourier_projection.ProjectionPlan,
    W: int,
    H: int,
    vol_lo: np.ndarray,
    vol_hi: np.ndarray,
):
    """(rank, pixel, sum D, path length n, depth) of every window pixel that contributes.

    ``img``/``cov`` are (B, slabs, S_r, S_c); the rank orders fragments front to back:
    subcube rank first, then the slab (slabs are listed front to back by the plan).
    """
    S_r, S_c = plan.size
    n = geo.n
    ranges = plan.slab_ranges()
    ns = len(ranges)
    cols = st[:, 0, None, None] + np.arange(S_c)[None, None, :]
    rows = st[:, 1, None, None] + np.arange(S_r)[None, :, None]
    inside = (cols >= 0) & (cols < W) & (rows >= 0) & (rows < H)
    pix = rows * W + cols
    B = len(ids)
    if tf.kind == "xray":
        total = img.sum(axis=1)
        rk = np.broadcast_to(rank[:, None, None], (B, S_r, S_c))
        z = np.zeros(int(inside.sum()), np.float32)
        return rk[inside], pix[inside], total[inside], z, z
    own = blocks.block_origins(geo.cv.grid, n, ids).astype(np.float64)
    org, dirs = geo.rays(st, plan.size, own)
    if geo.persp:
        mid_c = np.linalg.norm(own + (n - 1) / 2.0 - geo.view.eye, axis=1)
    else:
        mid_c = geo.view.index_to_pixel(own + (n - 1) / 2.0)[:, 2]
    out = []
    ax = plan.slab_axis
    for j, (a, b) in enumerate(ranges):
        lo = own - 0.5
        hi = own + n - 0.5
        lo[:, ax] = own[:, ax] + a - 0.5
        hi[:, ax] = own[:, ax] + b - 0.5
        # boxes relative to the subcube (rays are too), clipped to the volume
        glen, mids = _path_lengths(
            org, dirs, np.maximum(lo, vol_lo) - own, np.minimum(hi, vol_hi) - own
        )
        # Eq. 26's n: the path length in the same band-limited model as the projection sums
        # (the projected indicator), so D_avg = sum D / n is consistent even where band
        # limiting spreads mass past the footprint; tiny coverage falls back to geometry.
        lens = np.where(cov[:, j] > 0.25, cov[:, j], glen)
        mids = np.where(glen > 0, mids, mid_c[:, None, None].astype(np.float32))
        sel = inside & (lens > 0)
        rk = np.broadcast_to((rank * ns + j)[:, None, None], (B, S_r, S_c))
        out.append((rk[sel], pix[sel], img[:, j][sel], lens[sel], mids[sel]))
    return tuple(np.concatenate([o[i] for o in out]) for i in range(5))


def render_raycast(
    cv: codec.CompressedVolume,
    view: View | PerspectiveView,
    tf: TransferFunction,
    samples: int = 1,
    **kwargs,
) -> RenderResult:
    """Ground truth for comparison: decode the whole volume, then voxel ray casting (Eqs. 19-20),
    orthographic or pinhole (:func:`core.render.raycast.raycast`; with ``samples > 1``,
    :func:`core.render.raycast.supersampled`: ``samples x samples`` rays per pixel, averaged, the
    antialiased image for pixels wider than voxels).  ``depth`` is not computed (``inf``)."""
    from . import raycast

    t0 = time.perf_counter()
    vol = codec.decode(cv)
    if cv.value_range > np.finfo(np.float32).max / 2:  # vol - min would overflow float32
        dens = ((vol - np.float64(cv.value_min)) / cv.value_range).astype(np.float32)
    else:
        dens = vol - np.float32(cv.value_min)
        if cv.value_range > 0:
            dens *= np.float32(1.0 / cv.value_range)
    t1 = time.perf_counter()
    if samples == 1:
        rgba = raycast.raycast(dens, view, tf, **kwargs)
    else:
        rgba = raycast.supersampled(dens, view, tf, samples, **kwargs)
    return RenderResult(
        rgba=rgba,
        depth=np.full(rgba.shape[:2], np.inf, np.float32),
        stats={"t_decode": t1 - t0, "seconds": time.perf_counter() - t0},
    )
