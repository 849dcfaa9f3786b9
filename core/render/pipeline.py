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
and per pixel, as below.  :func:`render_path` names the path a view takes.

Settings: :class:`QualityPreset` (one row of :data:`QUALITY_PRESETS` per quality; the
rationale of each number and the benchmark that measures it are in docs/rendering.md)
and :class:`RenderOptions` (the preset plus the switches below), validated in
:meth:`RenderOptions.resolved`.  What a render did is reported in :class:`RenderStats`.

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
  their base plane at most :attr:`QualityPreset.max_spacing` voxels apart and the warp
  averages it down to the pixels).

Memory: one batch of subcube spectra, projections and fragments plus the image;
never the decompressed volume.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import numpy as np

from .. import codec
from ..codec import blocks
from ..errors import CvrCancelled, CvrSettingsError
from ..workers import Workers, resolve_threads, single_threaded_blas, split_work
from . import composite, fourier_projection, perspective_shear_warp, perspective_split, shear_warp
from .camera import View, is_axis_aligned
from .composite import LENS_FLOOR
from .layers import LayerSettings
from .perspective import PerspectiveView
from .perspective_split import SPLIT_DEPTH_RATIO
from .placement import Placement
from .transfer import TransferFunction

__all__ = [
    "QUALITY_PRESETS",
    "QualityPreset",
    "RenderOptions",
    "RenderResult",
    "RenderStats",
    "near_radius",
    "render",
    "render_path",
    "render_raycast",
]

#: Names :func:`render_path` returns, one per rendering path.
RENDER_PATHS = ("layers", "pinhole-layers", "split", "subcubes")
COMPOSITING = ("auto", "layers", "subcubes")


@dataclass(frozen=True)
class QualityPreset:
    """One quality level: every number the renderer takes from the quality.

    Per-subcube compositing (``paper``, or ``compositing="subcubes"``) reads the
    ``subcube_*`` fields and ``scheme``; the layer paths (:mod:`core.render.shear_warp`,
    :mod:`core.render.perspective_shear_warp`, :mod:`core.render.perspective_split`) read
    the others.  docs/rendering.md gives the reason for each value and the benchmark part
    that measures it.

    Attributes
    ----------
    name : str
        Key in :data:`QUALITY_PRESETS` (``stats`` and file attributes carry it).
    description : str
        One line saying what the preset does (the add-on's tooltip).
    scheme : {"trilinear", "exact"}
        Per-subcube slice evaluation: the paper's trilinear frequency-domain
        interpolation, or the exact slice (:mod:`core.render.fourier_projection`).
    subcube_margin : int or None
        Per-subcube window margin, output pixels; None: the codec's padding Z.
    subcube_slabs : int
        Depth slabs per subcube (per-subcube compositing; X-ray takes one, and no slab
        is thinner than 2 voxels).
    subcube_kernel : {"band", "auto"}
        Per-subcube slice kernel; ``auto``: the voxel band on axis-aligned views, the
        trilinear interpolant's spectrum (``tent``) on the others.
    layers : bool
        Whether ``compositing="auto"`` takes the layer paths (else per subcube).
    layer_margin : int
        Window margin of the layer paths, base-plane pixels (the projector raises it to
        its kernel's reach).
    layer_slabs : int or None
        Depth slabs per layer of subcubes, at least; None: one per voxel layer.
    slab_voxels : float or None
        Thickest depth slab of a layer, voxels (raises ``layer_slabs``); None: no bound.
    spacing_factor : float
        Base-plane spacing per output pixel (1: the pixel's own spacing).
    min_spacing : float
        Smallest base-plane spacing of opacity renders, voxels (pinhole: voxels of the
        far face); 0: none.  X-ray renders take none.
    max_spacing : float
        Largest base-plane spacing of opacity renders, voxels; the warp averages the
        base plane down to coarser pixels.  X-ray renders take none.
    lod_ratio : float
        Orthographic layer renders project super-blocks of level ``s`` once the base
        spacing is at least ``s * lod_ratio`` voxels (:mod:`core.render.lod`); 0: never.
    oversample : int
        Slice band of the layer paths' opacity renders in multiples of the pixel grid's
        band (the image is decimated by as much); X-ray takes the pixel band, except on
        the pinhole base plane.
    kernel : {"bilinear", "tent"}
        Slice kernel of layer renders on oblique views (axis-aligned views take the
        voxel band); X-ray and the zones of a split view take ``tent``.
    bilinear_margin : int
        Largest window margin with the ``bilinear`` kernel, base-plane pixels (its
        projection reaches one voxel past the subcube).
    """

    name: str
    description: str
    scheme: str
    subcube_margin: int | None
    subcube_slabs: int
    subcube_kernel: str
    layers: bool = True
    layer_margin: int = 3
    layer_slabs: int | None = 1
    slab_voxels: float | None = None
    spacing_factor: float = 1.0
    min_spacing: float = 0.0
    max_spacing: float = 1.0
    lod_ratio: float = 0.0
    oversample: int = 1
    kernel: str = "tent"
    bilinear_margin: int = 2

    def check(self) -> QualityPreset:
        """Refuse values no path can use (``CvrSettingsError``); returns ``self``."""
        if self.scheme not in fourier_projection.SCHEMES:
            raise CvrSettingsError(f"preset scheme must be one of {fourier_projection.SCHEMES}")
        if self.subcube_kernel not in ("band", "auto") or self.kernel not in ("bilinear", "tent"):
            raise CvrSettingsError(
                "preset kernels: subcube 'band'/'auto', layers 'bilinear'/'tent'"
            )
        if self.subcube_slabs < 1 or (self.layer_slabs is not None and self.layer_slabs < 1):
            raise CvrSettingsError("preset slab counts must be at least 1")
        if not (self.spacing_factor > 0 and 0 <= self.min_spacing <= self.max_spacing):
            raise CvrSettingsError("preset spacings: factor > 0, 0 <= min_spacing <= max_spacing")
        if self.oversample < 1 or self.lod_ratio < 0 or self.bilinear_margin < 0:
            raise CvrSettingsError("preset oversample >= 1, lod_ratio >= 0, bilinear_margin >= 0")
        return self

    def slabs_for(self, n: int) -> int:
        """Depth slabs per layer of subcubes of size ``n``: ``layer_slabs`` (None: one per
        voxel layer), raised until no slab is thicker than ``slab_voxels``."""
        if self.layer_slabs is None:
            return int(n)
        if self.slab_voxels is None:
            return int(self.layer_slabs)
        return max(int(self.layer_slabs), int(np.ceil(n / self.slab_voxels - 1e-9)))

    def ortho_window(self, xray: bool) -> tuple[str, int]:
        """``(oblique kernel, window margin)`` of an orthographic layer render; X-ray keeps
        the tent and ``layer_margin``."""
        return self._window(keep_tent=xray)

    def pinhole_window(self, xray: bool, split: bool = False) -> tuple[str, int]:
        """``(kernel, window margin)`` of a pinhole layer render
        (:mod:`core.render.perspective_shear_warp`); X-ray and the depth zones of a split
        view (``split``, :mod:`core.render.perspective_split`) keep the tent and
        ``layer_margin``."""
        return self._window(keep_tent=xray or split)

    def layer_settings(
        self, n: int, path: str, xray: bool, options: RenderOptions | None = None
    ) -> LayerSettings:
        """The :class:`~core.render.layers.LayerSettings` :func:`render` gives the layer
        path ``path`` (:func:`render_path`) for subcubes of size ``n``: this preset's
        numbers, the path's kernel and margin (:meth:`ortho_window`, :meth:`pinhole_window`)
        and the skips, ``eps``, ``batch_pixels`` and ``threads`` of ``options`` (default
        :class:`RenderOptions`)."""
        opts = RenderOptions() if options is None else options
        if path == "layers":
            kernel, margin = self.ortho_window(xray)
        else:
            kernel, margin = self.pinhole_window(xray, split=path == "split")
        min_spacing, max_spacing = self.min_spacing, self.max_spacing
        oversample = self.oversample
        if xray:
            # Sums are linear, so no floor is needed to keep macro-voxels thin; the cap
            # stays: a base plane coarser than the voxels point-samples the projection,
            # while the warp's mean of a plane at the voxels is the pixel's box filter.
            # Parallel slices at twice the band buy X-ray nothing but time; the pinhole
            # base plane's scaled slices keep the preset's band (docs/rendering.md,
            # "X-ray zoomed out").
            min_spacing = 0.0
            if path != "pinhole-layers":
                oversample = 1
        return LayerSettings(
            margin=margin, slabs=self.slabs_for(n), spacing_factor=self.spacing_factor,
            min_spacing=min_spacing, max_spacing=max_spacing, oversample=oversample,
            kernel=kernel, lod_ratio=self.lod_ratio, skip_empty=opts.skip_empty,
            skip_offscreen=opts.skip_offscreen, early_termination=opts.early_termination,
            eps=opts.eps, batch_pixels=opts.batch_pixels, threads=resolve_threads(opts.threads),
        )  # fmt: skip

    def _window(self, keep_tent: bool) -> tuple[str, int]:
        """``kernel`` with ``layer_margin`` (at most ``bilinear_margin`` for the bilinear
        kernel), or the tent with ``layer_margin``."""
        kernel = "tent" if keep_tent else self.kernel
        margin = self.layer_margin
        if kernel == "bilinear":
            margin = min(margin, self.bilinear_margin)
        return kernel, margin


QUALITY_PRESETS: dict[str, QualityPreset] = {
    p.name: p
    for p in (
        QualityPreset(
            "paper",
            "The paper's scheme: trilinear frequency-domain slices, one macro-voxel per "
            "subcube, composited per pixel",
            scheme="trilinear", subcube_margin=None, subcube_slabs=1, subcube_kernel="band",
            layers=False,
        ),
        QualityPreset(
            "fast",
            "Layers of subcubes, one macro-voxel each; base plane at the voxels, bilinear "
            "slices, coarse super-blocks when zoomed out: fastest",
            scheme="exact", subcube_margin=2, subcube_slabs=1, subcube_kernel="auto",
            layer_margin=2, layer_slabs=1, slab_voxels=None, spacing_factor=1.0,
            min_spacing=1.0, max_spacing=2.0, lod_ratio=1.0, oversample=1, kernel="bilinear",
        ),
        QualityPreset(
            "balanced",
            "Layers of subcubes, one macro-voxel per voxel layer; base plane at the voxels, "
            "bilinear slices at twice the pixel band",
            scheme="exact", subcube_margin=3, subcube_slabs=2, subcube_kernel="auto",
            layer_margin=3, layer_slabs=3, slab_voxels=1.0, spacing_factor=1.0,
            min_spacing=1.0, max_spacing=1.0, lod_ratio=2.0, oversample=2, kernel="bilinear",
        ),
        QualityPreset(
            "high",
            "One macro-voxel per voxel layer; base plane at the pixels, tent slices at "
            "twice the pixel band (no halo in air): slowest",
            scheme="exact", subcube_margin=6, subcube_slabs=4, subcube_kernel="auto",
            layer_margin=4, layer_slabs=None, slab_voxels=None, spacing_factor=1.0,
            min_spacing=0.0, max_spacing=1.0, lod_ratio=0.0, oversample=2, kernel="tent",
        ),
    )
}  # fmt: skip

# the near box a pinhole eye inside the volume is ray cast in spans this many subcubes a side
NEAR_RADIUS_BLOCKS = 2
# and at least this many voxels, so small subcubes still cover the eye's neighbourhood
NEAR_RADIUS_MIN = 8


def near_radius(n: int) -> float:
    """Near-box half-width in voxels for subcubes of size ``n``
    (:mod:`core.render.perspective_split`)."""
    return float(max(NEAR_RADIUS_MIN, NEAR_RADIUS_BLOCKS * int(n)))


# window pixels per batch: cache-sized batches are faster than larger ones and let early
# termination act sooner (`bench_render --part skips`, the batch-size row)
FRAGMENT_BUDGET = 1 << 20
# Larger images are refused up front: 134 M pixels need ~5 GiB of accumulators; tile them.
MAX_PIXELS = 1 << 27


@dataclass(frozen=True)
class RenderOptions:
    """Everything :func:`render` takes besides the data, view and transfer function.

    Attributes
    ----------
    quality : str or QualityPreset
        A key of :data:`QUALITY_PRESETS` or a preset of one's own
        (``dataclasses.replace(QUALITY_PRESETS["balanced"], ...)``); :meth:`resolved`
        turns a name into its preset.
    skip_empty, skip_offscreen, early_termination : bool
        The skips of the module docstring (on by default).
    eps : float
        Early termination threshold, opacity in (0, 1): a subcube is skipped where the
        accumulated opacity of its whole window exceeds ``1 - eps``.
    batch_pixels : int
        Window pixels per batch (the memory bound), at least 1.
    compositing : {"auto", "layers", "subcubes"}
        ``layers``: macro-voxels are the rays' segments through layers of subcubes,
        composited on a base plane and warped (see :func:`render_path`).  ``subcubes``:
        the paper's per-subcube macro-voxels composited per pixel (Eqs. 29-30 over each
        ray's subcubes).  ``auto``: what the preset says (:attr:`QualityPreset.layers`).
    threads : int or None
        Worker threads (:mod:`core.workers`): projections, compositing and the warp
        of independent pieces run at once; the image does not depend on the count.  None:
        ``$CVR_THREADS`` if set, else ``os.cpu_count()``; :meth:`resolved` makes it an int.
    """

    quality: str | QualityPreset = "balanced"
    skip_empty: bool = True
    skip_offscreen: bool = True
    early_termination: bool = True
    eps: float = 1e-3
    batch_pixels: int = FRAGMENT_BUDGET
    compositing: str = "auto"
    threads: int | None = None

    def resolved(self) -> RenderOptions:
        """Validate (``CvrSettingsError``) and return the options with ``quality`` a
        :class:`QualityPreset` and ``threads`` a count
        (:func:`~core.workers.resolve_threads`)."""
        q = self.quality
        if isinstance(q, QualityPreset):
            preset = q.check()
        elif isinstance(q, str) and q in QUALITY_PRESETS:
            preset = QUALITY_PRESETS[q]
        else:
            raise CvrSettingsError(f"quality must be one of {tuple(QUALITY_PRESETS)}, got {q!r}")
        if not 0 < self.eps < 1:
            raise CvrSettingsError(f"eps must be in (0, 1), got {self.eps}")
        if not (isinstance(self.batch_pixels, int | np.integer) and self.batch_pixels >= 1):
            raise CvrSettingsError(
                f"batch_pixels must be a positive integer, got {self.batch_pixels!r}"
            )
        if self.compositing not in COMPOSITING:
            raise CvrSettingsError(
                f"compositing must be 'auto', 'layers' or 'subcubes', got {self.compositing!r}"
            )
        if self.compositing == "layers" and not preset.layers:
            raise CvrSettingsError(
                f"quality {preset.name!r} composites per subcube, as the paper does"
            )
        return replace(self, quality=preset, threads=resolve_threads(self.threads))

    @property
    def preset(self) -> QualityPreset:
        """The quality's preset (validated by :meth:`resolved`, not here)."""
        q = self.quality
        return q if isinstance(q, QualityPreset) else QUALITY_PRESETS[q]


@dataclass
class RenderStats:
    """What a render did: subcube counts per skip, stage timings and the path's geometry.

    Counts are subcubes; times are seconds of wall clock.  Fields a path does not report
    stay None (and :meth:`to_dict` leaves them out).

    Attributes
    ----------
    subcubes, empty : int
        Subcubes of the grid, and those the codec flagged empty.
    offscreen, terminated, projected : int
        Subcubes dropped off the image, dropped behind opaque pixels (early termination),
        and projected.
    decoded : int or None
        Subcubes entropy-decoded on the layer paths (shared by super-blocks).
    t_decode, t_project, t_composite, seconds : float
        Decoding, projection and compositing (+ warp) time, and the whole render (wall
        clock; with several threads a stage's share of the wall time its pieces ran in).
    cpu_seconds : float
        Processor time of the whole process during the render, all threads (seconds).
    threads : int or None
        Worker threads the render ran on (None: the ray caster).
    compositing : str or None
        ``subcubes``, ``layers`` or ``split`` (None: the ray caster).
    scheme, kernel : str or None
        Slice evaluation and kernel (:mod:`core.render.fourier_projection`).
    window : list of 2 int or None
        Projection window (rows, columns), pixels of the output (subcubes) or base plane.
    plans : int or None
        Projection plans (window shapes) used.
    margin : int or None
        Window margin of the layer path, base-plane pixels.
    level : int or None
        Level of detail of orthographic layer renders (1: the stored subcubes).
    base : list of 2 int or None
        Base-plane size (rows, columns) of the layer paths.
    spacing : float or None
        Base-plane spacing, voxels (pinhole: at the base plane).
    q : int or None
        Base-plane pixels per (super-)block of orthographic layer renders.
    layer_axis : int or None
        Array axis the layers of a pinhole render are stacked along.
    near_radius, near_voxels, t_near, zones : float, int, float, int or None
        Split views: near-box half-width (voxels), voxels decoded for it, its ray-cast
        time (s), and depth zones rendered.
    extra : dict
        Anything else a path reported, by its key.
    """

    subcubes: int = 0
    empty: int = 0
    offscreen: int = 0
    terminated: int = 0
    projected: int = 0
    decoded: int | None = None
    t_decode: float = 0.0
    t_project: float = 0.0
    t_composite: float = 0.0
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    threads: int | None = None
    compositing: str | None = None
    scheme: str | None = None
    kernel: str | None = None
    window: list[int] | None = None
    plans: int | None = None
    margin: int | None = None
    level: int | None = None
    base: list[int] | None = None
    spacing: float | None = None
    q: int | None = None
    layer_axis: int | None = None
    near_radius: float | None = None
    near_voxels: int | None = None
    t_near: float | None = None
    zones: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RenderStats:
        """The stats of a path's dict (the render modules fill one in place)."""
        names = {f.name for f in fields(cls)} - {"extra"}
        known = {k: v for k, v in d.items() if k in names}
        return cls(**known, extra={k: v for k, v in d.items() if k not in names})

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of the reported fields (None left out) for JSON and EXR attributes."""
        out = {k: v for k, v in asdict(self).items() if k != "extra" and v is not None}
        out.update(self.extra)
        return out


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
    stats : RenderStats
        Timings (seconds) and subcube counts for each skip.
    """

    rgba: np.ndarray
    depth: np.ndarray
    stats: RenderStats = field(default_factory=RenderStats)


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
    # fragments arrive sorted by pixel, then front to back (_batch_fragments)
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


def _resolve(options: RenderOptions | None, kwargs: dict[str, Any]) -> RenderOptions:
    """``options`` with the keyword arguments applied over it, resolved."""
    if options is None:
        options = RenderOptions(**kwargs)
    elif kwargs:
        options = replace(options, **kwargs)
    return options.resolved()


def render_path(
    shape_or_cv: codec.CompressedVolume | tuple[int, int, int],
    view: View | PerspectiveView,
    tf: TransferFunction | None = None,
    options: RenderOptions | None = None,
) -> str:
    """The path :func:`render` takes for this volume (or its shape, array-index order) and
    view: one of :data:`RENDER_PATHS`.

    ``layers``: orthographic layers on a base plane (:mod:`core.render.shear_warp`);
    ``pinhole-layers``: a pinhole camera whose volume's far face is at most
    ``perspective_split.SPLIT_DEPTH_RATIO`` times as far as its near face
    (:mod:`core.render.perspective_shear_warp`); ``split``: an eye inside or next to the
    volume, a near box ray cast and depth zones of layers (:mod:`core.render.perspective_split`);
    ``subcubes``: per-subcube compositing.  ``tf`` does not change the path (X-ray takes
    the same ones); it is accepted so callers state the render they mean.
    """
    opts = (options or RenderOptions()).resolved()
    c = opts.compositing
    if not (c == "layers" or (c == "auto" and opts.preset.layers)):
        return "subcubes"
    if isinstance(view, View):
        return "layers"
    shape = tuple(int(s) for s in getattr(shape_or_cv, "shape", shape_or_cv))
    if perspective_shear_warp.depth_ratio(view, shape) <= SPLIT_DEPTH_RATIO:
        return "pinhole-layers"
    return "split"


def render(
    cv: codec.CompressedVolume,
    view: View | PerspectiveView,
    tf: TransferFunction,
    options: RenderOptions | None = None,
    *,
    progress: Callable[[float, str], None] | None = None,
    cancel: Callable[[], bool] | None = None,
    partial: tuple | None = None,
    **kwargs: Any,
) -> RenderResult:
    """Render straight from the compressed subcube spectra (the ``fourier`` method).

    Parameters
    ----------
    cv : CompressedVolume
    view : View or PerspectiveView
        Orthographic (exact case) or pinhole view in array-index space.
    tf : TransferFunction
        ``xray`` (Eqs. 17/27), ``exponential`` (Eq. 24), ``linear`` or ``table`` (Eqs. 26, 28).
    options : RenderOptions, optional
        Quality preset and skips (defaults: :class:`RenderOptions`).
    progress, cancel : callables, optional
        ``progress(fraction, message)`` as batches finish; ``cancel()`` true stops the
        render with ``CvrCancelled``.
    **kwargs
        Fields of :class:`RenderOptions` (``quality="fast"``, ``eps=...``), applied over
        ``options``.
    partial : tuple, optional
        Base-plane accumulators of all the layers, composited elsewhere by
        :func:`render_part` and joined by :func:`core.render.layers.over`: only the warp
        and the colour finish are done here (layer paths only).

    Returns
    -------
    RenderResult
        ``depth`` is the ray parameter ``t`` for orthographic views and the distance from
        the eye (index-space length) for perspective views; ``stats`` a
        :class:`RenderStats`.
    """
    t_start, cpu_start = time.perf_counter(), time.process_time()
    opts = _resolve(options, kwargs)
    if not isinstance(view, View | PerspectiveView):
        raise CvrSettingsError(f"view must be a View or PerspectiveView, got {type(view).__name__}")
    if view.width * view.height > MAX_PIXELS:
        raise CvrSettingsError(
            f"image of {view.width}x{view.height} pixels exceeds the limit of {MAX_PIXELS} "
            "pixels (about 40 bytes per pixel of accumulators); render it in tiles"
        )
    path = render_path(cv, view, tf, opts)
    if partial is not None and path not in PART_PATHS:
        raise CvrSettingsError(f"the {path!r} path cannot be cut into parts of layers")
    stats = _new_stats(cv)
    stats["threads"] = opts.threads
    with single_threaded_blas(opts.threads):
        if path == "subcubes":
            rgba, depth = _render_subcubes(cv, view, tf, opts, stats, progress, cancel)
        else:
            layers_out = _render_layers(
                cv, view, tf, opts, path, stats, progress, cancel, partial=partial
            )
            rgba, depth = _finish_layers(tf, *layers_out)
    stats["seconds"] = time.perf_counter() - t_start
    stats["cpu_seconds"] = time.process_time() - cpu_start
    return RenderResult(rgba=rgba, depth=depth, stats=RenderStats.from_dict(stats))


def _finish_layers(
    tf: TransferFunction, rgb: np.ndarray, alpha: np.ndarray, depth: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """RGBA (H, W, 4) and depth of a layer path's warped colour, opacity and depth."""
    if tf.kind == "xray":
        alpha = composite.xray_alpha(rgb[..., 0], 1.0)
    return composite.finish_rgba(tf, rgb, alpha.astype(np.float32)), depth


#: The paths a render can be cut into depth-ordered parts of layers (:func:`render_part`).
PART_PATHS = ("layers", "pinhole-layers")


def render_part(
    cv: codec.CompressedVolume,
    view: View | PerspectiveView,
    tf: TransferFunction,
    options: RenderOptions,
    part: tuple[int, int],
) -> tuple[tuple | None, dict]:
    """Part ``k`` of ``K`` (``part = (k, K)``) of a layer render: the base-plane accumulators
    of its run of layers (:func:`core.render.layers.layer_part`; premultiplied colour
    (C, Hb, Wb), opacity, light-weighted depth numerator and weight, float32; None when it
    sees nothing) and its stats.  Joined front to back by :func:`core.render.layers.over`
    and handed to :func:`render` as ``partial``, the parts give the image of the whole
    render with ``early_termination`` off.  Only the :data:`PART_PATHS` can be cut."""
    opts = options.resolved()
    path = render_path(cv, view, tf, opts)
    if path not in PART_PATHS:
        raise CvrSettingsError(
            f"this view takes the {path!r} path, which cannot be cut into parts of layers "
            f"(only {', '.join(PART_PATHS)} can: orthographic or pinhole views outside the "
            "volume, quality fast, balanced or high)"
        )
    stats = _new_stats(cv)
    with single_threaded_blas(opts.threads):
        acc = _render_layers(cv, view, tf, opts, path, stats, None, None, part=part)
    return acc, stats


def _render_layers(
    cv: codec.CompressedVolume,
    view: View | PerspectiveView,
    tf: TransferFunction,
    opts: RenderOptions,
    path: str,
    stats: dict,
    progress: Callable[[float, str], None] | None,
    cancel: Callable[[], bool] | None,
    part: tuple[int, int] | None = None,
    partial: tuple | None = None,
) -> tuple:
    """``(rgb, alpha, depth)`` of a layer path (:func:`render_path`) with the preset's
    numbers (:meth:`QualityPreset.layer_settings`); ``stats`` is filled in place.  ``part``
    and ``partial``: :func:`core.render.shear_warp.render_layers` (the two
    :data:`PART_PATHS` only)."""
    n = cv.settings.block
    settings = opts.preset.layer_settings(n, path, tf.kind == "xray", opts)
    cut = {"part": part, "partial": partial}
    if path == "layers":
        return shear_warp.render_layers(
            cv, view, tf, settings, progress=progress, cancel=cancel, stats=stats, **cut
        )
    if path == "pinhole-layers":
        return perspective_shear_warp.render_perspective(
            cv, view, tf, settings, progress=progress, cancel=cancel, stats=stats, **cut
        )
    if part is not None or partial is not None:
        raise CvrSettingsError(f"the {path!r} path cannot be cut into parts of layers")
    return perspective_split.render_split(
        cv, view, tf, settings, radius=near_radius(n), progress=progress, cancel=cancel,
        stats=stats,
    )  # fmt: skip


@dataclass
class _Accumulators:
    """Per-pixel sums of the per-subcube path (flat, ``H * W`` pixels): premultiplied
    colour (C channels), opacity, and the light-weighted depth numerator and weight."""

    rgb: np.ndarray
    a: np.ndarray
    dnum: np.ndarray
    dw: np.ndarray

    @classmethod
    def zeros(cls, npix: int, channels: int) -> _Accumulators:
        return cls(
            np.zeros((npix, channels), np.float64), np.zeros(npix, np.float64),
            np.zeros(npix), np.zeros(npix),
        )  # fmt: skip


def _render_subcubes(
    cv: codec.CompressedVolume,
    view: View | PerspectiveView,
    tf: TransferFunction,
    opts: RenderOptions,
    stats: dict,
    progress: Callable[[float, str], None] | None,
    cancel: Callable[[], bool] | None,
) -> tuple[np.ndarray, np.ndarray]:
    """``(rgba, depth)`` by per-subcube compositing (paper Fig. 2): batches of subcubes in
    front-to-back order, each decoded, projected and composited behind the image so far."""
    p = opts.preset
    n = cv.settings.block
    pad = cv.settings.pad if p.subcube_margin is None else p.subcube_margin
    # depth slabs only matter where occlusion does, and none thinner than 2 voxels
    slabs = 1 if tf.kind == "xray" else min(p.subcube_slabs, max(1, n // 2))
    kernel = p.subcube_kernel
    if kernel == "auto":
        kernel = "band" if is_axis_aligned(view) else "tent"
    geo = Placement(view, cv, p.scheme, pad, slabs, kernel)
    H, W = view.height, view.width
    C = 1 if tf.is_grey else 3
    any_plan = next(iter(geo.plans.values()))
    stats.update(
        scheme=p.scheme, window=list(any_plan.size), plans=len(geo.plans), compositing="subcubes"
    )
    ids = _visible_ids(geo, opts, stats)
    # work per subcube: its (oversampled) window for every depth slab
    per_block = int(np.prod(any_plan.size)) * any_plan.oversample**2 * max(1, slabs)
    per = max(1, opts.batch_pixels // per_block)
    acc = _Accumulators.zeros(H * W, C)
    workers = Workers(opts.threads)
    for s in range(0, len(ids), per):
        if cancel is not None and cancel():
            raise CvrCancelled("render cancelled")
        b = ids[s : s + per]
        if opts.early_termination and tf.kind != "xray" and s > 0:
            b = _drop_occluded(geo, b, acc.a.reshape(H, W), opts.eps, stats)
            if len(b) == 0:
                continue
        _render_batch(geo, tf, b, acc, stats, workers)
        if progress is not None:
            progress(min(1.0, (s + len(b)) / max(1, len(ids))), "rendering subcubes")
    if tf.kind == "xray":
        acc.rgb *= tf.k
        alpha = composite.xray_alpha(acc.rgb[:, 0], 1.0)
        depth = np.full((H, W), np.inf, np.float32)
    else:
        alpha = acc.a
        depth = composite.mean_depth(acc.dnum, acc.dw).reshape(H, W).astype(np.float32)
    rgba = composite.finish_rgba(
        tf, acc.rgb.astype(np.float32).reshape(H, W, C), alpha.astype(np.float32).reshape(H, W)
    )
    return rgba, depth


def _visible_ids(geo: Placement, opts: RenderOptions, stats: dict) -> np.ndarray:
    """The subcubes to render, front to back: the stored ones (all with ``skip_empty``
    off) less those whose window misses the image or that lie behind the eye."""
    cv, view = geo.cv, geo.view
    ids = np.arange(cv.empty.size) if not opts.skip_empty else cv.block_ids
    if opts.skip_offscreen and len(ids):
        W, H = view.width, view.height
        st, sz = geo.starts(ids)
        on = (st[:, 0] < W) & (st[:, 0] + sz[:, 1] > 0) & (st[:, 1] < H) & (st[:, 1] + sz[:, 0] > 0)
        if geo.persp:  # behind the eye
            centres = blocks.block_origins(cv.grid, geo.n, ids) + (geo.n - 1) / 2.0
            on &= ((centres - view.eye) @ np.linalg.inv(view.pixel_to_ray).T)[:, 2] > 0
        stats["offscreen"] = int(np.count_nonzero(~on))
        ids = ids[on]
    return geo.order(ids)


def _render_batch(
    geo: Placement,
    tf: TransferFunction,
    b: np.ndarray,
    acc: _Accumulators,
    stats: dict,
    workers: Workers | None = None,
) -> None:
    """Decode, project and composite one batch of subcubes ``b`` (front to back) behind
    everything in ``acc`` (Eqs. 29-30; X-ray: the plain sum of Eq. 17), in place; the
    projections of pieces of each plan's subcubes run on ``workers``."""
    cv, view = geo.cv, geo.view
    H, W = view.height, view.width
    t0 = time.perf_counter()
    spec = codec.render_spectra(cv, b)
    t1 = time.perf_counter()
    keys = geo.keys(b)
    q = geo.own_origin_px(b, keys)
    jobs = []
    for key in np.unique(keys):
        plan = geo.plans[int(key)]
        per_block = int(np.prod(plan.size)) * plan.oversample**2 * len(plan.slab_ranges())
        jobs += [(sel, plan) for sel in split_work(np.flatnonzero(keys == key), per_block)]

    def project(job: tuple[np.ndarray, fourier_projection.ProjectionPlan]) -> tuple:
        sel, plan = job
        local = blocks.block_origins(cv.grid, geo.n, b[sel]) - cv.settings.overlap
        img, st, cov = fourier_projection.project_blocks(
            plan, spec[sel], local, with_coverage=True, own_origin_px=q[sel]
        )
        return sel, img, st, cov, plan

    frags = (workers or Workers(1)).map(project, jobs)
    spec = None  # the batch's spectra are projected: free them before compositing
    t2 = time.perf_counter()
    rank, pix, sums, lens, mids = _batch_fragments(geo, tf, b, frags, W, H)
    if tf.kind == "xray":
        acc.rgb[:, 0] += np.bincount(pix, weights=sums, minlength=H * W)
    else:
        brgb, ba, bdn, bdw = _composite_batch(tf, pix, sums, lens, mids, H * W)
        # the batch lies behind everything composited so far (visibility order)
        tr = 1.0 - acc.a
        acc.dnum += tr * bdn
        acc.dw += tr * bdw
        composite.composite_front_to_back(acc.rgb, acc.a, brgb, ba)
    stats["projected"] += len(b)
    stats["t_decode"] += t1 - t0
    stats["t_project"] += t2 - t1
    stats["t_composite"] += time.perf_counter() - t2


def _batch_fragments(
    geo: Placement, tf: TransferFunction, b: np.ndarray, frags: list, W: int, H: int
) -> tuple[np.ndarray, ...]:
    """(rank, pixel, sum D, path length, depth) of a batch's projected windows, sorted by
    pixel and then front to back (opacity renders; X-ray sums need no order)."""
    vol_lo = np.full(3, -0.5)
    vol_hi = np.asarray(geo.cv.shape, dtype=np.float64) - 0.5
    parts = []
    for sel, img, st, cov, plan in frags:
        parts.append(_fragments(geo, tf, b[sel], sel, img, st, cov, plan, W, H, vol_lo, vol_hi))
    rank, pix, sums, lens, mids = (np.concatenate([p[i] for p in parts]) for i in range(5))
    if tf.kind != "xray" and rank.size:
        # one sort by (pixel, front-to-back rank): the keys are unique, so no stable sort
        key = pix.astype(np.int64) * (int(rank.max()) + 1) + rank
        order = np.argsort(key)
        rank, pix, sums, lens, mids = (x[order] for x in (rank, pix, sums, lens, mids))
    return rank, pix, sums, lens, mids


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
        stats=RenderStats(t_decode=t1 - t0, seconds=time.perf_counter() - t0),
    )
