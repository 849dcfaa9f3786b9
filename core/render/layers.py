"""The layer-compositing loop shared by orthographic and perspective rendering.

A *layer* is the set of subcubes with one grid index along the index axis ``a`` that the
rays cross in order (paper Sec. 3.3, rearranged).  For every layer, front to back:

1. drop the subcubes whose window is already opaque (early termination);
2. project the rest by the Fourier projection-slice theorem (:mod:`core.render.fourier_projection`,
   Sec. 3.1; optionally ``slabs`` depth slabs per subcube) and sum the projections into the
   layer's image by overlap-add (Eq. 15 is linear: the sum over a layer is the line
   integral through it);
3. turn each pixel's segment through the layer (or slab) into a macro-voxel with aggregate
   colour and opacity (Eqs. 24, 26-28), its path length the ray's exact length inside the
   layer, and composite it behind what is in front (Eqs. 29-30).

The images live on a *frame* the caller sets up (:class:`LayerSetup`): the base plane of
:mod:`core.render.shear_warp` for orthographic views (one projection plan, windows on a lattice),
or the perspective base plane of :mod:`core.render.perspective_shear_warp` for pinhole cameras (its
own projector, each voxel plane where the camera sees it).  Rays of the frame are
``p(t) = o + t dir`` per pixel; layer planes ``i_a = x`` are crossed at
``t = (x - o_a) * inv_da``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from ..errors import CvrCancelled
from ..workers import Workers, split_work
from . import composite
from .composite import LENS_FLOOR
from .lod import BlockSource
from .transfer import TransferFunction

__all__ = [
    "LayerSettings",
    "LayerSetup",
    "composite_layers",
    "composite_part",
    "layer_part",
    "over",
    "DECODE_AHEAD_VALUES",
    "COMPACT_BELOW",
]

#: Coefficients entropy-decoded per call when rendering (int32: 16 MiB).
DECODE_AHEAD_VALUES = 1 << 22

#: Fewest box pixels (times slabs) per row band when compositing a layer on several threads.
BAND_PIXELS = 1 << 15

#: Composite only the pixels still open when fewer than this fraction of the layer's box is:
#: gathering them costs more than it saves while most of the box is open (docs/rendering.md).
COMPACT_BELOW = 0.7


@dataclass(frozen=True)
class LayerSettings:
    """The numbers every layer path takes (:func:`core.render.shear_warp.render_layers`,
    :func:`core.render.perspective_shear_warp.render_perspective`,
    :func:`core.render.perspective_split.render_split`); a path ignores the fields it has no
    use for.  :meth:`core.render.pipeline.QualityPreset.layer_settings` builds them from a
    quality preset and the render options.

    Attributes
    ----------
    margin : int
        Window margin, base-plane pixels (raised to the kernel's reach).
    slabs : int
        Depth slabs per layer of subcubes, at most the subcube size (X-ray takes one).
    spacing_factor : float
        Base-plane spacing per output pixel (1: the pixel's own spacing).
    min_spacing : float
        Smallest base-plane spacing, voxels (pinhole: voxels of the far face); 0: none.
    max_spacing : float
        Largest base-plane spacing, voxels (the warp averages the plane down); inf: none.
    oversample : int
        Slice band in multiples of the pixel grid's band (the image is decimated by as much).
    kernel : {"bilinear", "tent"}
        Slice kernel of oblique views (orthographic axis-aligned views take the voxel
        band; X-ray takes the tent).
    lod_ratio : float
        Orthographic only: super-blocks of level ``s`` are projected once the base spacing
        is at least ``s * lod_ratio`` voxels (:mod:`core.render.lod`); 0: never.
    max_level : int
        Orthographic only: the coarsest super-block level ``lod_ratio`` may pick.
    skip_empty : bool
        Skip the subcubes the codec stored as empty.
    skip_offscreen : bool
        Skip the subcubes whose window misses the base plane.
    early_termination : bool
        Skip the subcubes whose window is already opaque (above ``1 - eps``).
    eps : float
        Early termination threshold, opacity in (0, 1).
    batch_pixels : int
        Window pixels projected per batch (the memory bound), at least 1.
    threads : int
        Worker threads for the projections, the compositing and the warp
        (:mod:`core.workers`); the image does not depend on it.
    """

    margin: int
    slabs: int
    spacing_factor: float = 1.0
    min_spacing: float = 0.0
    max_spacing: float = np.inf
    oversample: int = 1
    kernel: str = "tent"
    lod_ratio: float = 0.0
    max_level: int = 8
    skip_empty: bool = True
    skip_offscreen: bool = True
    early_termination: bool = True
    eps: float = 1e-3
    batch_pixels: int = 1 << 20
    threads: int = 1


@dataclass
class LayerSetup:
    """Everything the loop needs about where subcubes land and how rays cross layers.

    Per subcube (B, in any order): ``ids``, own origins ``own`` (B, 3, index space), window
    ``starts`` (B, 2: column, row) on the frame and ``rank``, the front-to-back layer order.
    ``windows`` gives the window size ``.size`` (rows, cols) and the depth slabs' own-voxel
    ranges ``.slab_ranges()`` (front to back); ``project(indices, spectra)`` returns the
    projections (B', slabs, S_r, S_c) and their starts of subcubes of one layer (pairs in any
    order: the pinhole projector sorts them by row).  Per frame
    pixel: the ray's support interval ``lo_t``/``hi_t`` across the two other axes (H, W),
    the crossing of plane ``i_a = x`` at ``t = (x - o_a) * inv_da`` and the index-space
    length ``step_len`` of one unit of ``t`` (scalars, or (H, W) arrays for pinhole
    cameras); ``sum_scale`` (H, W), if given, turns the projected sums into line integrals.
    ``t_range`` (scalars ``(t_lo, t_hi)``), if given, is the part of every
    ray along ``a`` that belongs to this render (a range of planes,
    :mod:`core.render.perspective_split`): slabs are cut to it, and the fringe guard
    (``composite.LENS_FLOOR``) of a slab cut shorter than a voxel is its cut length.
    ``batch_last``: ``project`` takes spectra in (m, m, m, B) memory best
    (:meth:`core.render.lod.BlockSource.spectra`).
    """

    ids: np.ndarray
    own: np.ndarray
    starts: np.ndarray
    rank: np.ndarray
    shape: tuple[int, int]
    windows: object
    project: Callable
    lo_t: np.ndarray | None
    hi_t: np.ndarray | None
    o_a: float
    inv_da: float | np.ndarray
    step_len: float | np.ndarray
    axis: int
    sum_scale: np.ndarray | None = None
    t_range: tuple[float, float] | None = None
    batch_last: bool = False


def composite_layers(
    source: BlockSource,
    tf: TransferFunction,
    setup: LayerSetup,
    *,
    terminate: bool,
    eps: float,
    batch_pixels: int,
    stats: dict,
    progress: Callable[[float, str], None] | None = None,
    cancel: Callable[[], bool] | None = None,
    threads: int = 1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Run the loop of the module docstring; returns the frame's accumulators
    ``(rgb (C, H, W), alpha (H, W), depth numerator, depth weight)``, float32.

    X-ray sums every projection into ``rgb`` (no layers needed, ``alpha`` stays 0).  The
    depth numerator and weight average each layer's mid-segment ``t`` weighted by the light
    it adds; the caller turns them into a depth image.  ``threads`` worker threads project
    a layer's pieces (:func:`~core.workers.split_work`) and composite its rows in
    bands; layers stay in front-to-back order and the image is the same for any thread
    count.
    """
    workers = Workers(threads)
    n = source.n
    xray = tf.kind == "xray"
    terminate = terminate and not xray
    C = 1 if tf.is_grey else 3
    H, W = setup.shape
    acc_rgb = np.zeros((C, H, W), np.float32)
    acc_a = np.zeros((H, W), np.float32)
    dnum = np.zeros((H, W), np.float32)
    dw = np.zeros((H, W), np.float32)
    ids = setup.ids
    if len(ids) == 0:
        return acc_rgb, acc_a, dnum, dw
    S_r, S_c = setup.windows.size
    order = np.argsort(setup.rank, kind="stable")
    ranks, first = np.unique(setup.rank[order], return_index=True)
    bounds = np.r_[first, len(ids)]
    ns = 1 if xray else len(setup.windows.slab_ranges())
    per = min(source.max_batch, max(1, batch_pixels // (S_r * S_c * ns)))
    N_a = source.shape[setup.axis]
    still_open = _OpenWindows(setup.starts, (S_r, S_c), acc_a, eps)
    ahead = _DecodeAhead(source, ids, order, bounds)
    for li, k in enumerate(ranks):
        if cancel is not None and cancel():
            raise CvrCancelled("render cancelled")
        sel = order[bounds[li] : bounds[li + 1]]
        if terminate and li > 0:
            kept = still_open(sel, li >= ahead.end, li)
            stats["terminated"] += len(sel) - len(kept)
            sel = kept
        if len(sel) == 0:
            continue
        if li >= ahead.end:
            ahead.decode_group(li, sel, still_open if terminate else None, stats)
        box = _layer_box(setup.starts, sel, (S_r, S_c), (H, W))
        if box is None:  # the whole layer is off the frame (skip_offscreen off)
            continue
        sums = _layer_sums(source, setup, sel, per, ns, box, ahead, stats, workers)
        t2 = time.perf_counter()
        r0, r1, c0, c1 = box
        if setup.sum_scale is not None:
            sums *= setup.sum_scale[r0:r1, c0:c1]
        if xray:
            acc_rgb[0, r0:r1, c0:c1] += sums[0]
        else:
            acc = (acc_rgb, acc_a, dnum, dw)
            _composite_bands(
                tf, sums, setup, abs(int(k)) * n, N_a, box, acc, eps if terminate else None,
                workers,
            )  # fmt: skip
        stats["t_composite"] += time.perf_counter() - t2
        if progress is not None:
            progress((li + 1) / len(ranks), "rendering layers")
    return acc_rgb, acc_a, dnum, dw


def layer_part(setup: LayerSetup, part: tuple[int, int]) -> LayerSetup:
    """Part ``k`` of ``K`` (``part = (k, K)``) of a frame's layers: the ``k``-th of ``K``
    runs of consecutive layers in front-to-back order, cut where the subcube counts reach
    ``k / K`` of the total (a layer is never cut).  The parts depend on ``setup`` alone, so
    every worker that builds the same setup cuts the same parts; composited apart (from
    empty accumulators) and joined front to back by :func:`over`, they give the image of
    all the layers (early termination off: a part does not know the opacity in front)."""
    k, parts = int(part[0]), int(part[1])
    order = np.argsort(setup.rank, kind="stable")
    _, first = np.unique(setup.rank[order], return_index=True)
    cuts = np.searchsorted(first, len(order) * np.arange(parts + 1) / parts, side="left")
    cuts[-1] = len(first)
    bounds = np.r_[first, len(order)]
    keep = np.sort(order[bounds[cuts[k]] : bounds[cuts[k + 1]]])
    project = setup.project

    def project_part(idx: np.ndarray, spec: np.ndarray):
        return project(keep[idx], spec)

    return replace(
        setup, ids=setup.ids[keep], own=setup.own[keep], starts=setup.starts[keep],
        rank=setup.rank[keep], project=project_part,
    )  # fmt: skip


Accumulators = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def over(front: Accumulators | None, back: Accumulators | None) -> Accumulators | None:
    """The frame accumulators of ``front`` composited over ``back`` (Eqs. 29-30: each
    part's light is dimmed by the transmittance ``1 - alpha`` in front of it; X-ray sums
    have ``alpha`` 0 and add).  ``(rgb (C, H, W), alpha, depth numerator, depth weight)``,
    float32; None is an empty part."""
    if front is None or back is None:
        return back if front is None else front
    rgb_f, a_f, dn_f, dw_f = front
    rgb_b, a_b, dn_b, dw_b = back
    T = np.float32(1) - a_f
    return (rgb_f + T * rgb_b, a_f + T * a_b, dn_f + T * dn_b, dw_f + T * dw_b)


def composite_part(
    source: BlockSource,
    tf: TransferFunction,
    setup: LayerSetup,
    s: LayerSettings,
    stats: dict,
    progress: Callable[[float, str], None] | None,
    cancel: Callable[[], bool] | None,
    part: tuple[int, int] | None = None,
    partial: Accumulators | None = None,
) -> Accumulators:
    """The frame accumulators of a layer path: ``partial`` when given (parts composited
    elsewhere and joined by :func:`over`), else :func:`composite_layers` of the layers of
    ``part`` (:func:`layer_part`; None: all of them) with the settings ``s``."""
    if partial is not None:
        return partial
    if part is not None:
        setup = layer_part(setup, part)
    return composite_layers(
        source, tf, setup, terminate=s.early_termination and part is None, eps=s.eps,
        batch_pixels=s.batch_pixels, stats=stats, progress=progress, cancel=cancel,
        threads=s.threads,
    )  # fmt: skip


class _OpenWindows:
    """Early termination: which subcubes' windows (frame starts ``st`` (B, 2: column, row),
    ``size`` (rows, cols)) still have a pixel of ``acc_a`` below ``1 - eps``."""

    def __init__(
        self, st: np.ndarray, size: tuple[int, int], acc_a: np.ndarray, eps: float
    ) -> None:
        self.st, self.size, self.acc_a, self.eps = st, size, acc_a, eps
        self.table: list = [None, -1]  # the frame's open-pixel count table, its layer

    def __call__(self, sel: np.ndarray, whole_frame: bool, li: int) -> np.ndarray:
        """The subcubes of ``sel`` still open while layer ``li`` is next; ``whole_frame``
        counts on one table of the whole frame (kept while ``li`` is unchanged)."""
        if len(sel) == 0:
            return sel
        st, (S_r, S_c), acc_a, eps = self.st, self.size, self.acc_a, self.eps
        H, W = acc_a.shape
        # Nothing under these windows is opaque yet (the front layers): every window is open,
        # without counting each one's pixels.  The box holds every pixel windows_open reads
        # (it reads the nearest edge pixel for parts of a window outside the frame).
        rows, cols = st[sel, 1], st[sel, 0]
        r0, r1 = (min(max(int(x), 0), H - 1) for x in (rows.min(), rows.max() + S_r - 1))
        c0, c1 = (min(max(int(x), 0), W - 1) for x in (cols.min(), cols.max() + S_c - 1))
        box_a = acc_a[r0 : r1 + 1, c0 : c1 + 1]
        if box_a.max() < 1.0 - eps:
            return sel
        if not whole_frame:  # one layer: a table of its box (each window lies in it once
            # clipped to the frame)
            inner = st[sel] - np.array([c0, r0])
            return sel[composite.windows_open(box_a, inner, (S_r, S_c), 1.0 - eps)]
        # where subcubes are decoded ahead: one table of the whole frame serves the layer
        # and the layers ahead (opacity changes only when a layer is composited)
        if self.table[1] != li:
            self.table[:] = composite.open_count_table(acc_a, 1.0 - eps), li
        return sel[composite.windows_open(None, st[sel], (S_r, S_c), 1.0 - eps, self.table[0])]


class _DecodeAhead:
    """The subcubes entropy-decoded for a group of layers: ``data`` from
    :meth:`BlockSource.decode`, ``pos`` (B,) each subcube's place in it (-1: not decoded) and
    ``end``, the first layer past the group.

    Entropy decoding advances all requested streams together, one token per step, so it
    runs once for a group of layers (:data:`DECODE_AHEAD_VALUES` coefficients at most), for
    the subcubes of the group that are still open now: opacity only grows, so a subcube
    closed now stays closed when its layer comes.
    """

    def __init__(
        self, source: BlockSource, ids: np.ndarray, order: np.ndarray, bounds: np.ndarray
    ) -> None:
        self.source, self.ids, self.order, self.bounds = source, ids, order, bounds
        self.stored = ~source.empty[ids]
        self.end, self.data, self.pos = 0, None, np.full(len(ids), -1, np.int64)
        self.per_group = max(1, DECODE_AHEAD_VALUES // max(1, source.values_per_block))

    def decode_group(
        self, li: int, sel: np.ndarray, still_open: _OpenWindows | None, stats: dict
    ) -> None:
        """Decode the stored subcubes of layer ``li`` (``sel``) and of the layers after it
        that fit, dropping those ``still_open`` (None: no early termination) finds closed."""
        t0 = time.perf_counter()
        order, bounds = self.order, self.bounds
        n_layers = len(bounds) - 1
        group, count, g = [], 0, li
        while g < n_layers and (g == li or count + bounds[g + 1] - bounds[g] <= self.per_group):
            cand = sel if g == li else order[bounds[g] : bounds[g + 1]]
            if still_open is not None and g > li:
                cand = still_open(cand, True, li)
            cand = cand[self.stored[cand]]
            group.append(cand)
            count += len(cand)
            g += 1
        self.end = g
        group = np.concatenate(group)
        self.data = self.source.decode(self.ids[group])
        stats["decoded"] = stats.get("decoded", 0) + len(group)
        self.pos[:] = -1
        self.pos[group] = np.arange(len(group))
        stats["t_decode"] += time.perf_counter() - t0


def _layer_box(
    st: np.ndarray, sel: np.ndarray, size: tuple[int, int], shape: tuple[int, int]
) -> tuple[int, int, int, int] | None:
    """Frame box ``(r0, r1, c0, c1)`` holding the windows of ``sel`` (None: off the frame)."""
    (S_r, S_c), (H, W) = size, shape
    r0 = int(max(0, st[sel, 1].min()))
    r1 = int(min(H, st[sel, 1].max() + S_r))
    c0 = int(max(0, st[sel, 0].min()))
    c1 = int(min(W, st[sel, 0].max() + S_c))
    if r1 <= r0 or c1 <= c0:
        return None
    return r0, r1, c0, c1


def _layer_sums(
    source: BlockSource,
    setup: LayerSetup,
    sel: np.ndarray,
    per: int,
    ns: int,
    box: tuple[int, int, int, int],
    ahead: _DecodeAhead,
    stats: dict,
    workers: Workers,
) -> np.ndarray:
    """One layer's projection sums over ``box``, float32 (slabs, r1 - r0, c1 - c0): the
    projections of ``sel``, ``per`` subcubes at a time cut into pieces
    (:func:`~core.workers.split_work`), projected by ``workers`` and added by
    overlap-add (Eq. 15) in the pieces' order."""
    r0, r1, c0, c1 = box
    sums = np.zeros((ns, r1 - r0, c1 - c0), np.float32)
    S_r, S_c = setup.windows.size

    def project(part: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
        t0 = time.perf_counter()
        pos = np.where(ahead.stored[part], ahead.pos[part], -1)
        spec = source.spectra(setup.ids[part], ahead.data, pos, setup.batch_last)
        t1 = time.perf_counter()
        img, starts = setup.project(part, spec)
        return img, starts, t1 - t0, time.perf_counter() - t1

    for s0 in range(0, len(sel), per):
        pieces = split_work(sel[s0 : s0 + per], S_r * S_c * ns)
        t0 = time.perf_counter()
        done = workers.map(project, pieces)
        wall = time.perf_counter() - t0
        # stage times in wall clock: the region's time shared by what its pieces spent
        t_spec, t_proj = sum(d[2] for d in done), sum(d[3] for d in done)
        share = wall / max(t_spec + t_proj, 1e-12)
        stats["t_decode"] += t_spec * share
        stats["t_project"] += t_proj * share
        t1 = time.perf_counter()
        for img, starts, _, _ in done:
            _overlap_add(img, starts, box, sums)
        del done
        stats["t_composite"] += time.perf_counter() - t1
        stats["projected"] += sum(len(p) for p in pieces)
    return sums


#: ``np.add.at`` has a fast path for flat indices since NumPy 1.25; before, it was many times
#: slower than ``bincount`` (the add-on runs on the NumPy Blender bundles).
FAST_ADD_AT = np.lib.NumpyVersion(np.__version__) >= "1.25.0"


def _overlap_add(
    img: np.ndarray, starts: np.ndarray, box: tuple[int, int, int, int], out: np.ndarray
) -> None:
    """Add windows ``img`` (B, S, Sr, Sc) placed at ``starts`` (B, 2: col, row) into ``out``
    (S, r1 - r0, c1 - c0), the box ``(r0, r1, c0, c1)`` of the frame, in place: one
    unbuffered ``np.add.at`` per slab over the windows in their memory order
    (:func:`_add_at`), or one ``bincount`` on NumPy before 1.25 (:data:`FAST_ADD_AT`)."""
    if img.shape[0] == 0:
        return
    if FAST_ADD_AT:
        _add_at(img, starts, box, out)
    else:
        _bincount_add(img, starts, box, out)


def _window_indices(img, starts, box):
    """Flat box index of every window pixel, int64, in the images' memory order --
    (slab, S_r, B, S_c) or (slab, S_r, S_c, B) for the fused projectors' transposed views,
    else (B, S_r, S_c) --
    the spare index ``bh * bw`` for pixels outside the box; whether every pixel is inside;
    and the values of slab ``j`` in the same order."""
    r0, r1, c0, c1 = box
    B, ns, S_r, S_c = img.shape
    bh, bw = r1 - r0, c1 - c0
    rows = starts[:, 1, None] - r0 + np.arange(S_r)[None, :]  # (B, S_r)
    cols = starts[:, 0, None] - c0 + np.arange(S_c)[None, :]  # (B, S_c)
    # every window pixel inside the box: decided on the (small) row and column ranges
    inside = bool(rows.min() >= 0 and rows.max() < bh and cols.min() >= 0 and cols.max() < bw)
    row_off = rows * bw
    mem = img.transpose(1, 2, 0, 3)
    last = img.transpose(1, 2, 3, 0)
    if mem.flags.c_contiguous:  # (slab, S_r, B, S_c)
        layout = lambda r, c: r.T[:, :, None] + c[None, :, :]  # noqa: E731
        values = mem.__getitem__
    elif last.flags.c_contiguous:  # (slab, S_r, S_c, B): batch-last projections
        layout = lambda r, c: r.T[:, None, :] + c.T[None, :, :]  # noqa: E731
        values = last.__getitem__
    else:  # (B, S_r, S_c) per slab
        layout = lambda r, c: r[:, :, None] + c[:, None, :]  # noqa: E731
        values = lambda j: np.ascontiguousarray(img[:, j])  # noqa: E731
    flat = layout(row_off, cols)
    if not inside:
        ok_r, ok_c = (rows >= 0) & (rows < bh), (cols >= 0) & (cols < bw)
        ok = layout(ok_r.astype(np.int8), ok_c.astype(np.int8)) == 2
        flat = np.where(ok, flat, bh * bw)
    return flat.ravel(), inside, values


def _add_at(img, starts, box, out) -> None:
    """:func:`_overlap_add` by ``np.add.at`` with flat indices and values contiguous in one
    order (its fast path, quicker than ``bincount``).  Float32 only: float64 values leave
    the fast path."""
    r0, r1, c0, c1 = box
    bh, bw = r1 - r0, c1 - c0
    if img.dtype != np.float32:
        img = img.astype(np.float32)
    flat, inside, values = _window_indices(img, starts, box)
    tmp = None
    for j in range(img.shape[1]):
        target = out[j]
        if inside and target.flags.c_contiguous:
            np.add.at(target.reshape(-1), flat, values(j).ravel())
            continue
        # parts of windows outside the box go to one spare element
        if tmp is None:
            tmp = np.zeros(bh * bw + 1, np.float32)
        else:
            tmp[:] = 0
        np.add.at(tmp, flat, values(j).ravel())
        target += tmp[:-1].reshape(bh, bw)


def _bincount_add(img, starts, box, out) -> None:
    """:func:`_overlap_add` by one ``bincount`` per slab (any starts)."""
    r0, r1, c0, c1 = box
    bh, bw = r1 - r0, c1 - c0
    flat, inside, values = _window_indices(img, starts, box)
    for j in range(img.shape[1]):
        out[j] += np.bincount(flat, weights=values(j).ravel(), minlength=bh * bw + 1)[:-1].reshape(
            bh, bw
        )


def _composite_bands(
    tf: TransferFunction,
    sums: np.ndarray,
    setup: LayerSetup,
    a_first: int,
    N_a: int,
    box: tuple[int, int, int, int],
    acc: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    eps: float | None,
    workers: Workers,
) -> None:
    """:func:`_composite_layer` over ``box``, its rows cut into bands that ``workers``
    composite at once (each pixel's arithmetic is its own, so the bands do not change the
    image); ``acc`` is ``(rgb, alpha, depth numerator, depth weight)`` of the frame."""
    r0, r1, c0, c1 = box
    rows = max(1, BAND_PIXELS // max(1, (c1 - c0) * sums.shape[0]))
    bands = workers.bands(r1 - r0, rows)
    compact = None
    if eps is not None:  # one choice for the whole box, whatever the bands
        compact = _compact(acc[1][r0:r1, c0:c1] < np.float32(1.0 - eps))
        if compact is None:
            return

    def one(band: tuple[int, int]) -> None:
        b0, b1 = band
        _composite_layer(
            tf, sums[:, b0:b1], setup.windows, a_first, N_a, setup, (r0 + b0, r0 + b1, c0, c1),
            *acc, eps, compact,
        )  # fmt: skip

    workers.map(one, bands)


def _compact(open_: np.ndarray) -> bool | None:
    """Whether a box whose open pixels are ``open_`` is composited on those alone (fewer
    than :data:`COMPACT_BELOW` of it open); None: no pixel is open."""
    n_open = int(np.count_nonzero(open_))
    if n_open == 0:
        return None
    return n_open < COMPACT_BELOW * open_.size


def _composite_layer(
    tf, sums, plan, a_first, N_a, setup, box, acc_rgb, acc_a, dnum, dw, eps: float | None = None,
    compact: bool | None = None,
) -> None:  # fmt: skip
    """Composite one layer's slabs (front to back) over the frame accumulators (Eqs. 24-30).

    With ``eps`` (early termination on), pixels whose accumulated opacity is already above
    ``1 - eps`` are finished, as a ray caster stops its ray: when they are many
    (:func:`_compact`, or ``compact`` as the caller decided it for a larger box) they take
    no more light (at most ``eps`` of it) and the others are gathered and composited alone.
    """
    r0, r1, c0, c1 = box
    Wf = acc_a.shape[1]
    C = acc_rgb.shape[0]
    idx = None
    if eps is not None and compact is not False:
        open_ = acc_a[r0:r1, c0:c1] < np.float32(1.0 - eps)
        if compact is None:
            compact = _compact(open_)
            if compact is None:
                return
        if compact:
            rr, cc = np.nonzero(open_)
            if rr.size == 0:
                return
            idx = (rr + r0) * Wf + (cc + c0)
            loc = rr * (c1 - c0) + cc

    def take(x):
        """The layer's pixels of a per-pixel array (or the scalar itself)."""
        if np.ndim(x) == 0:
            return np.float32(x)
        return x[r0:r1, c0:c1] if idx is None else x.reshape(-1)[idx]

    lt, ht = take(setup.lo_t), take(setup.hi_t)
    inv_da, step_len = take(setup.inv_da), take(setup.step_len)
    if idx is None:
        A = acc_a[r0:r1, c0:c1]
        out_rgb = acc_rgb[:, r0:r1, c0:c1]
        out_dnum, out_dw = dnum[r0:r1, c0:c1], dw[r0:r1, c0:c1]
    else:
        A = acc_a.reshape(-1)[idx]
        out_rgb = np.zeros((C, idx.size), np.float32)
        out_dnum = np.zeros(idx.size, np.float32)
        out_dw = np.zeros(idx.size, np.float32)
    o_a = np.float32(setup.o_a)
    # the middle of infinite t ranges (no support) is NaN and replaced; one errstate for
    # the slab loop (it also silences invalid-value warnings of the aggregates)
    with np.errstate(invalid="ignore"):
        _composite_slabs(
            tf, sums, plan, a_first, N_a, setup, o_a, lt, ht, inv_da, step_len, A, out_rgb,
            out_dnum, out_dw, None if idx is None else loc,
        )  # fmt: skip
    if idx is not None:
        acc_a.reshape(-1)[idx] = A
        acc_rgb.reshape(C, -1)[:, idx] += out_rgb
        dnum.reshape(-1)[idx] += out_dnum
        dw.reshape(-1)[idx] += out_dw


def _composite_slabs(
    tf, sums, plan, a_first, N_a, setup, o_a, lt, ht, inv_da, step_len, A, out_rgb, out_dnum,
    out_dw, loc,
) -> None:  # fmt: skip
    """The slab loop of :func:`_composite_layer` over its pixels (all of the box, or the
    box's flat indices ``loc``), accumulating into ``A`` and the ``out_*`` arrays."""
    C = out_rgb.shape[0]
    for j, (s_lo, s_hi) in enumerate(plan.slab_ranges()):
        if a_first + s_lo >= N_a:
            continue  # a slab of padding only
        # the slab's voxels span [a_first + s_lo - 1/2, a_first + s_hi - 1/2] along a
        ta = (np.float32(a_first + s_lo - 0.5) - o_a) * inv_da
        tb = (np.float32(min(a_first + s_hi, N_a) - 0.5) - o_a) * inv_da
        t1, t2 = np.minimum(ta, tb), np.maximum(ta, tb)
        floor = LENS_FLOOR
        if setup.t_range is not None:  # the slab's part in this render's planes
            t1 = np.maximum(t1, np.float32(setup.t_range[0]))
            t2 = np.minimum(t2, np.float32(setup.t_range[1]))
            # a genuinely short slab (half a plane at a seam) is no fringe sliver
            floor = np.minimum(np.float32(LENS_FLOOR), np.maximum(t2 - t1, 0) * step_len)
        t_in = np.maximum(lt, t1)
        t_out = np.minimum(ht, t2)
        dt = np.subtract(t_out, t_in)
        np.maximum(dt, np.float32(0), out=dt)
        np.multiply(dt, step_len, out=dt)  # index-space path length (the sign is kept)
        sj = sums[j] if loc is None else sums[j].reshape(-1)[loc]
        rgb, w = composite.aggregate(tf, sj, dt, compact=True, min_len=floor, mass_min_len=floor)
        T = np.float32(1) - A
        w *= T  # the light the slab adds (Eqs. 29-30)
        rgb *= T[..., None]  # aggregate's own arrays
        out_rgb += rgb[..., 0] if C == 1 else np.moveaxis(rgb, -1, 0)
        mid = np.add(t_in, t_out)
        mid *= np.float32(0.5)
        # fringe rays (dt = 0, lit by the tent's spread and LENS_FLOOR): the slab's middle
        np.copyto(mid, np.float32(0.5) * (t1 + t2), where=dt <= 0)
        mid *= w
        out_dnum += mid
        out_dw += w
        A += w
